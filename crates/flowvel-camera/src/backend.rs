//! The libcamera side (compiled with the `libcamera` feature only).
//!
//! One code path for the Pi and for libcamera's virtual test camera; what
//! differs is taken from the camera, not assumed:
//! - the configuration: we ask for YUV420 at the requested size with the
//!   explicit IMX219 sensor mode, and read back what `validate` left (the
//!   virtual camera ignores the sensor mode, gives the sizes of its YAML and
//!   NV12 only; both formats start with the Y plane, which is all we read);
//! - the buffers: the allocator's dma-bufs (what the Pi's unicam/ISP import),
//!   or, when it has nothing to allocate from (no dma-heap or udmabuf, as on
//!   CI machines) or when asked, memfd buffers of our own, which a pipeline
//!   that fills buffers on the CPU maps (the virtual camera does). Both run
//!   through the same generic loop;
//! - pacing: a sensor completes a request per frame, the virtual camera at
//!   once; requeues go through [`Pacer`], a no-op for a sensor;
//! - timestamps: the request's SensorTimestamp and sequence (libcamera 0.4's
//!   virtual camera fills no per-buffer metadata). The Pi's unicam stamps
//!   the frame start and the virtual camera its steady clock, both
//!   CLOCK_MONOTONIC.

use std::any::Any;
use std::os::fd::OwnedFd;
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

use libcamera::camera::{ActiveCamera, CameraConfigurationStatus, Orientation};
use libcamera::camera_manager::CameraManager;
use libcamera::control::ControlList;
use libcamera::controls;
use libcamera::framebuffer::{AsFrameBuffer, FrameBufferPlane, OwnedFrameBuffer};
use libcamera::framebuffer_allocator::FrameBufferAllocator;
use libcamera::framebuffer_map::MemoryMappedFrameBuffer;
use libcamera::geometry::{Rectangle, Size};
use libcamera::pixel_format::PixelFormat;
use libcamera::request::{Request, RequestStatus, ReuseFlag};
use libcamera::stream::{Stream, StreamRole};

use crate::buffers::PlaneLayout;
use crate::pacing::Pacer;
use crate::{BufferMemory, CameraError, CaptureStats, Fourcc, Frame, IntervalStats, StreamRequest};

/// No frame for this long is a dead camera.
const FRAME_TIMEOUT: Duration = Duration::from_secs(2);

fn be(e: impl std::fmt::Display) -> CameraError {
    CameraError::Backend(e.to_string())
}

/// What the camera configured.
#[derive(Debug, Clone, Copy)]
struct Configured {
    width: u32,
    height: u32,
    stride: u32,
    format: Fourcc,
    adjusted: bool,
    layout: PlaneLayout,
    buffer_count: u32,
}

pub fn capture(
    req: &StreamRequest,
    seconds: f64,
    on_frame: impl FnMut(&Frame<'_>) -> bool,
) -> Result<CaptureStats, CameraError> {
    let mgr = CameraManager::new().map_err(be)?;
    let cameras = mgr.cameras();
    let cam = cameras.get(0).ok_or(CameraError::NoCamera)?;
    let mut cam = cam.acquire().map_err(be)?;
    let mut cfgs = cam.generate_configuration(&[StreamRole::VideoRecording]).ok_or(CameraError::NoCamera)?;
    {
        let mut sc = cfgs.get_mut(0).ok_or(CameraError::NoCamera)?;
        sc.set_pixel_format(PixelFormat::new(Fourcc::YUV420.to_u32(), 0));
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
    // Relative to the camera's mounting (its Rotation property); the Pi's
    // pipeline turns the image with the sensor's flips, which reverse the
    // readout (rpi/common/pipeline_base.cpp, RPiCameraConfiguration::validate
    // and PipelineHandlerBase::configure), so row 0 stays the first read.
    let wanted = if req.rotate_180 { Orientation::Rotate180 } else { Orientation::Rotate0 };
    cfgs.set_orientation(wanted);
    let adjusted = match cfgs.validate() {
        CameraConfigurationStatus::Invalid => {
            return Err(CameraError::Unsupported { width: req.width, height: req.height, fps: req.fps, mode: req.mode })
        }
        CameraConfigurationStatus::Valid => false,
        CameraConfigurationStatus::Adjusted => true,
    };
    if cfgs.orientation() != wanted {
        return Err(CameraError::Orientation {
            requested: if req.rotate_180 { "turned 180 deg" } else { "unturned" },
            offered: format!("{:?}", cfgs.orientation()),
            fallback: if req.rotate_180 { 0 } else { 180 },
        });
    }
    let got = {
        let sc = cfgs.get(0).ok_or(CameraError::NoCamera)?;
        let format = Fourcc::from_u32(sc.get_pixel_format().fourcc());
        let s = sc.get_size();
        let stride = sc.get_stride();
        if !format.is_y_first_420() {
            return Err(CameraError::Backend(format!(
                "the camera offers {format} at {}x{}, not YUV420 or NV12",
                s.width, s.height
            )));
        }
        let layout = PlaneLayout::for_420(format, stride, s.height, sc.get_frame_size()).ok_or_else(|| {
            CameraError::Backend(format!("{format} {}x{} stride {stride}: too large", s.width, s.height))
        })?;
        Configured {
            width: s.width,
            height: s.height,
            stride,
            format,
            adjusted,
            layout,
            buffer_count: sc.get_buffer_count().max(req.buffers).max(2),
        }
    };
    cam.configure(&mut cfgs).map_err(be)?;
    let stream = cfgs.get(0).and_then(|c| c.stream()).ok_or(CameraError::NoCamera)?;
    let memfd = |why: Option<String>| -> Result<_, CameraError> {
        memfd_buffers(&got).map_err(|e| match why {
            Some(w) => CameraError::Backend(format!("{w}; memfd buffers: {e}")),
            None => CameraError::Backend(format!("memfd buffers: {e}")),
        })
    };
    match req.memory {
        BufferMemory::Memfd => {
            let b = memfd(None)?;
            stream_frames(&mut cam, &stream, b, BufferMemory::Memfd, req, &got, seconds, on_frame)
        }
        BufferMemory::Allocator | BufferMemory::Auto => {
            // The allocator lives as long as its buffers (they hold it).
            let mut alloc = FrameBufferAllocator::new(&cam);
            match alloc.alloc(&stream) {
                Ok(b) => {
                    let b = b.into_iter().map(MemoryMappedFrameBuffer::new).collect::<Result<Vec<_>, _>>().map_err(be)?;
                    stream_frames(&mut cam, &stream, b, BufferMemory::Allocator, req, &got, seconds, on_frame)
                }
                Err(e) if req.memory == BufferMemory::Auto => {
                    let b = memfd(Some(format!("the camera's allocator failed ({e})")))?;
                    stream_frames(&mut cam, &stream, b, BufferMemory::Memfd, req, &got, seconds, on_frame)
                }
                Err(e) => Err(CameraError::Backend(format!(
                    "the camera's allocator failed ({e}); camera.buffer_memory = \"auto\" or \"memfd\" uses memfd buffers"
                ))),
            }
        }
    }
}

/// `got.buffer_count` memfd-backed buffers with the planes of `got.layout`.
/// libcamera keeps its own dup of each plane's fd (libcamera-rs 0.7 does not
/// close the fds it passes, a few per capture; buffers are made once).
fn memfd_buffers(got: &Configured) -> std::io::Result<Vec<MemoryMappedFrameBuffer<OwnedFrameBuffer>>> {
    let size = got.layout.size_in_pages(4096).ok_or_else(|| std::io::Error::other("frame size overflows"))?;
    (0..got.buffer_count)
        .map(|i| {
            let fd = nix::sys::memfd::memfd_create(c"flowvel-frame", nix::sys::memfd::MFdFlags::MFD_CLOEXEC)?;
            let file = std::fs::File::from(fd);
            file.set_len(u64::from(size))?;
            let fd = OwnedFd::from(file);
            let planes = got.layout.planes[..got.layout.count]
                .iter()
                .map(|&(offset, length)| Ok(FrameBufferPlane { fd: fd.try_clone()?, offset, length }))
                .collect::<std::io::Result<Vec<_>>>()?;
            let fb = OwnedFrameBuffer::new(planes, Some(u64::from(i)))?;
            MemoryMappedFrameBuffer::new(fb).map_err(std::io::Error::other)
        })
        .collect()
}

/// The capture loop, the same for every kind of buffer.
#[allow(clippy::too_many_arguments)]
fn stream_frames<T: AsFrameBuffer + Any>(
    cam: &mut ActiveCamera<'_>,
    stream: &Stream,
    buffers: Vec<MemoryMappedFrameBuffer<T>>,
    memory: BufferMemory,
    req: &StreamRequest,
    got: &Configured,
    seconds: f64,
    mut on_frame: impl FnMut(&Frame<'_>) -> bool,
) -> Result<CaptureStats, CameraError> {
    let n = buffers.len();
    // Requests waiting for the pacer; never more than the buffers, so pushing never allocates.
    let mut pending: Vec<Request> = Vec::with_capacity(n);
    for b in buffers {
        let mut r = cam.create_request(None).ok_or_else(|| CameraError::Backend("cannot create a request".into()))?;
        r.add_buffer(stream, b).map_err(be)?;
        pending.push(r);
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
    let mut stats = CaptureStats {
        width: got.width,
        height: got.height,
        stride: got.stride,
        format: got.format,
        adjusted: got.adjusted,
        memory,
        ..CaptureStats::default()
    };
    let result = run_loop::<T>(cam, stream, &rx, &mut pending, got, req.fps, seconds, &mut stats, &mut on_frame);
    let stopped = cam.stop().map_err(be);
    // Stop cancels what was queued; those requests (and their buffers) drop here.
    drop(pending);
    result.and(stopped).map(|()| stats)
}

#[allow(clippy::too_many_arguments)]
fn run_loop<T: AsFrameBuffer + Any>(
    cam: &mut ActiveCamera<'_>,
    stream: &Stream,
    rx: &std::sync::mpsc::Receiver<Request>,
    pending: &mut Vec<Request>,
    got: &Configured,
    fps: f64,
    seconds: f64,
    stats: &mut CaptureStats,
    mut on_frame: impl FnMut(&Frame<'_>) -> bool,
) -> Result<(), CameraError> {
    let n = pending.capacity();
    let mut pacer = Pacer::new(fps, n as u32);
    let mut iv = IntervalStats::default();
    let mut last_ts: Option<u64> = None;
    let t0 = Instant::now();
    let ns = |t: Instant| t.duration_since(t0).as_nanos() as u64;
    let deadline = (seconds > 0.0).then(|| t0 + Duration::from_secs_f64(seconds));
    let mut last_frame = t0;
    loop {
        let now = Instant::now();
        if deadline.is_some_and(|d| now >= d) {
            break;
        }
        while !pending.is_empty() && pacer.try_take(ns(now)) {
            if let Some(r) = pending.pop() {
                cam.queue_request(r).map_err(|(_, e)| be(e))?;
            }
        }
        let mut wait = FRAME_TIMEOUT.saturating_sub(now.duration_since(last_frame));
        if !pending.is_empty() {
            wait = wait.min(Duration::from_nanos(pacer.wait_ns(ns(now)).max(100_000)));
        }
        if let Some(d) = deadline {
            wait = wait.min(d.saturating_duration_since(now));
        }
        let mut newest = match rx.recv_timeout(wait) {
            Ok(r) => r,
            Err(RecvTimeoutError::Timeout) if last_frame.elapsed() < FRAME_TIMEOUT => continue,
            Err(RecvTimeoutError::Timeout) => return Err(CameraError::Timeout(FRAME_TIMEOUT.as_secs_f64())),
            Err(RecvTimeoutError::Disconnected) => return Err(CameraError::Backend("the camera stopped".into())),
        };
        last_frame = Instant::now();
        // Only the newest frame is worth processing: the older ones go back.
        // At most `n` (every buffer) per pass, so the drain ends even when
        // requeued requests complete at once.
        for _ in 0..n {
            let Ok(r) = rx.try_recv() else { break };
            let mut old = std::mem::replace(&mut newest, r);
            stats.dropped += 1;
            old.reuse(ReuseFlag::REUSE_BUFFERS);
            pending.push(old);
        }
        let ts = newest.metadata().get::<controls::SensorTimestamp>().ok().map(|t| t.0.max(0) as u64);
        let keep_going = match (newest.status(), ts) {
            (RequestStatus::Complete, Some(ts)) => {
                let fb: &MemoryMappedFrameBuffer<T> = newest
                    .buffer(stream)
                    .ok_or_else(|| CameraError::Backend("a request came back without our buffer".into()))?;
                let planes = fb.data();
                let y = planes.first().ok_or_else(|| CameraError::Backend("frame without a Y plane".into()))?;
                if last_ts.is_some_and(|l| ts <= l) {
                    stats.not_rising += 1;
                }
                last_ts = Some(ts);
                stats.frames += 1;
                iv.add(ts);
                let (width, height, stride) = (got.width, got.height, got.stride);
                on_frame(&Frame { sensor_timestamp_ns: ts, sequence: newest.sequence(), y, width, height, stride })
            }
            _ => {
                stats.bad += 1;
                true
            }
        };
        newest.reuse(ReuseFlag::REUSE_BUFFERS);
        pending.push(newest);
        if !keep_going {
            break;
        }
    }
    stats.mean_interval_ms = iv.mean_ms();
    stats.jitter_ms = iv.jitter_ms();
    Ok(())
}
