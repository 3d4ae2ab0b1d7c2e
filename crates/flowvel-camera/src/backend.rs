//! The libcamera side (compiled with the `libcamera` feature only).

use std::time::{Duration, Instant};

use libcamera::camera::CameraConfigurationStatus;
use libcamera::camera_manager::CameraManager;
use libcamera::control::ControlList;
use libcamera::controls;
use libcamera::framebuffer_allocator::{FrameBuffer, FrameBufferAllocator};
use libcamera::framebuffer_map::MemoryMappedFrameBuffer;
use libcamera::geometry::{Rectangle, Size};
use libcamera::pixel_format::PixelFormat;
use libcamera::request::ReuseFlag;
use libcamera::stream::StreamRole;

use crate::{CameraError, CaptureStats, Frame, IntervalStats, StreamRequest};

/// Planar YUV 4:2:0 ('YU12'): the Y plane first, full resolution.
const YUV420: PixelFormat = PixelFormat::new(u32::from_le_bytes([b'Y', b'U', b'1', b'2']), 0);

fn be(e: impl std::fmt::Display) -> CameraError {
    CameraError::Backend(e.to_string())
}

pub fn capture(
    req: &StreamRequest,
    seconds: f64,
    mut on_frame: impl FnMut(&Frame<'_>) -> bool,
) -> Result<CaptureStats, CameraError> {
    let mgr = CameraManager::new().map_err(be)?;
    let cameras = mgr.cameras();
    let cam = cameras.get(0).ok_or(CameraError::NoCamera)?;
    let mut cam = cam.acquire().map_err(be)?;
    let mut cfgs = cam.generate_configuration(&[StreamRole::VideoRecording]).ok_or(CameraError::NoCamera)?;
    {
        let mut sc = cfgs.get_mut(0).ok_or(CameraError::NoCamera)?;
        sc.set_pixel_format(YUV420);
        sc.set_size(Size { width: req.width, height: req.height });
        sc.set_buffer_count(req.buffers.max(2));
    }
    // The sensor mode, explicitly: libcamera would otherwise pick by rate and crop.
    let ((ow, oh), (x, y, w, h)) = req.mode.geometry();
    let mut sensor = cfgs.sensor_configuration().unwrap_or_default();
    sensor.set_bit_depth(10);
    sensor.set_output_size(ow, oh);
    sensor.set_analog_crop(Rectangle { x, y, width: w, height: h });
    sensor.set_binning(2, 2);
    cfgs.set_sensor_configuration(sensor);
    match cfgs.validate() {
        CameraConfigurationStatus::Invalid => {
            return Err(CameraError::Unsupported { width: req.width, height: req.height, fps: req.fps, mode: req.mode })
        }
        CameraConfigurationStatus::Valid | CameraConfigurationStatus::Adjusted => {}
    }
    let (width, height, stride) = {
        let sc = cfgs.get(0).ok_or(CameraError::NoCamera)?;
        if sc.get_pixel_format() != YUV420 {
            return Err(CameraError::Backend("the camera cannot deliver YUV420".into()));
        }
        let s = sc.get_size();
        (s.width, s.height, sc.get_stride())
    };
    cam.configure(&mut cfgs).map_err(be)?;
    let stream = cfgs.get(0).and_then(|c| c.stream()).ok_or(CameraError::NoCamera)?;
    let mut alloc = FrameBufferAllocator::new(&cam);
    let buffers = alloc.alloc(&stream).map_err(be)?;
    let mut reqs = Vec::new();
    for b in buffers {
        let mapped = MemoryMappedFrameBuffer::new(b).map_err(be)?;
        let mut r = cam.create_request(None).ok_or_else(|| CameraError::Backend("cannot create a request".into()))?;
        r.add_buffer(&stream, mapped).map_err(be)?;
        reqs.push(r);
    }
    let rx = cam.subscribe_request_completed();
    let mut ctrl = ControlList::new();
    let frame_us = (1e6 / req.fps).round() as i64;
    ctrl.set(controls::FrameDurationLimits([frame_us, frame_us])).map_err(be)?;
    if req.exposure_us > 0 {
        ctrl.set(controls::AeEnable(false)).map_err(be)?;
        ctrl.set(controls::ExposureTime(req.exposure_us as i32)).map_err(be)?;
    }
    if req.gain > 0.0 {
        ctrl.set(controls::AnalogueGain(req.gain as f32)).map_err(be)?;
    }
    cam.start(Some(&ctrl)).map_err(be)?;
    for r in reqs {
        cam.queue_request(r).map_err(|(_, e)| be(e))?;
    }
    let mut stats = CaptureStats { width, height, stride, ..CaptureStats::default() };
    let mut iv = IntervalStats::default();
    let t0 = Instant::now();
    let deadline = (seconds > 0.0).then(|| t0 + Duration::from_secs_f64(seconds));
    loop {
        if deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        let mut newest = match rx.recv_timeout(Duration::from_secs(2)) {
            Ok(r) => r,
            Err(_) => return Err(CameraError::Timeout(2.0)),
        };
        // Only the newest frame is worth processing: re-queue the others now.
        while let Ok(r) = rx.try_recv() {
            let mut old = std::mem::replace(&mut newest, r);
            stats.dropped += 1;
            old.reuse(ReuseFlag::REUSE_BUFFERS);
            cam.queue_request(old).map_err(|(_, e)| be(e))?;
        }
        let ts = newest.metadata().get::<controls::SensorTimestamp>().map(|t| t.0.max(0) as u64).unwrap_or(0);
        let keep_going = {
            let fb: &MemoryMappedFrameBuffer<FrameBuffer> =
                newest.buffer(&stream).ok_or_else(|| CameraError::Backend("request without our buffer".into()))?;
            let planes = fb.data();
            let y = planes.first().ok_or_else(|| CameraError::Backend("frame without a Y plane".into()))?;
            stats.frames += 1;
            iv.add(ts);
            on_frame(&Frame { sensor_timestamp_ns: ts, sequence: newest.sequence(), y, width, height, stride })
        };
        newest.reuse(ReuseFlag::REUSE_BUFFERS);
        cam.queue_request(newest).map_err(|(_, e)| be(e))?;
        if !keep_going {
            break;
        }
    }
    cam.stop().map_err(be)?;
    stats.mean_interval_ms = iv.mean_ms();
    stats.jitter_ms = iv.jitter_ms();
    Ok(stats)
}
