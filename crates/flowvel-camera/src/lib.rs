//! flowvel-camera: the Pi Camera v2 (IMX219) frame source on libcamera.
//!
//! With the cargo feature `libcamera` (libcamera >= 0.4, libclang at build
//! time) it configures a YUV420 stream at the requested size and rate,
//! chooses the sensor mode explicitly (full-FOV 2x2-binned vs cropped
//! high-rate, SPEC section 12), fixes exposure and gain for flight, and
//! hands each frame's Y plane (zero-copy, from the mapped buffer) with its
//! SensorTimestamp. Only the newest completed frame is delivered; older ones
//! go back to the camera and are counted as dropped (a bounded queue, never
//! a backlog). What the camera actually configured (size, format, stride)
//! is reported, not assumed, and where its allocator has nothing to
//! allocate from the backend brings memfd buffers of its own: both let it
//! run against libcamera's virtual test camera in CI (see `backend.rs`).
//! Without the feature every entry point returns
//! [`CameraError::NotCompiled`], so the binary can say so clearly.
//!
//! The sensor modes and their geometry ([`SensorMode`]) need no libcamera:
//! the flight config and the HIL use them on any machine.

use std::fmt;

mod mode;
pub use mode::{Binning, SensorMode, ACTIVE_AREA, FOCAL_FULL_PX, PIXEL_RATE_HZ, VBLANK_MIN_LINES};

/// What to ask the camera for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamRequest {
    pub mode: SensorMode,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// Fixed exposure, µs (0 = automatic).
    pub exposure_us: u32,
    /// Fixed analogue gain (0 = automatic).
    pub gain: f64,
    /// Buffers in flight.
    pub buffers: u32,
    /// Where the frame buffers come from (see [`BufferMemory`]).
    pub memory: BufferMemory,
    /// The image turned 180 deg, by the sensor's flips (libcamera's
    /// `Orientation::Rotate180`): the readout starts at the other edge of the
    /// view, so row 0 of each frame is still read first. A camera that
    /// cannot flip fails with [`CameraError::Orientation`].
    pub rotate_180: bool,
}

impl StreamRequest {
    pub fn new(mode: SensorMode, width: u32, height: u32, fps: f64) -> Self {
        Self {
            mode,
            width,
            height,
            fps,
            exposure_us: 0,
            gain: 0.0,
            buffers: 4,
            memory: BufferMemory::Auto,
            rotate_180: false,
        }
    }
    pub fn with_rotation_180(mut self, rotate_180: bool) -> Self {
        self.rotate_180 = rotate_180;
        self
    }
    pub fn with_memory(mut self, memory: BufferMemory) -> Self {
        self.memory = memory;
        self
    }
    /// From the config's mode name ("binned" or "cropped"; anything else is binned).
    pub fn from_mode(mode: &str, width: u32, height: u32, fps: f64) -> Self {
        Self::new(SensorMode::parse(mode).unwrap_or(SensorMode::Binned), width, height, fps)
    }
    pub fn with_exposure(mut self, exposure_us: u32, gain: f64) -> Self {
        self.exposure_us = exposure_us;
        self.gain = gain;
        self
    }
}

/// One frame: the Y (grey) plane, borrowed from the camera's buffer.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// libcamera's SensorTimestamp of the request, ns on CLOCK_MONOTONIC:
    /// on the Pi unicam's frame start (start of readout), on the virtual
    /// camera its steady clock when the frame was made.
    pub sensor_timestamp_ns: u64,
    pub sequence: u32,
    pub y: &'a [u8],
    pub width: u32,
    pub height: u32,
    pub stride: u32,
}

/// What a capture run saw. Size, format and stride are what the camera
/// configured (it may adjust the request: the virtual camera ignores the
/// sensor mode and gives the sizes of its YAML, NV12 only).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CaptureStats {
    pub frames: u64,
    pub dropped: u64,
    pub mean_interval_ms: f64,
    /// Standard deviation of the timestamp intervals.
    pub jitter_ms: f64,
    pub width: u32,
    pub height: u32,
    pub stride: u32,
    /// Pixel format delivered (YUV420 or NV12; both start with the Y plane).
    pub format: Fourcc,
    /// The camera changed the requested configuration (size, format or sensor mode).
    pub adjusted: bool,
    /// The buffers actually used (never `Auto`).
    pub memory: BufferMemory,
    /// Frames whose SensorTimestamp did not rise over the previous frame's.
    pub not_rising: u64,
    /// Frames without a SensorTimestamp, or completed as cancelled (not delivered).
    pub bad: u64,
}

impl fmt::Display for CaptureStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let fps = if self.mean_interval_ms > 0.0 { 1000.0 / self.mean_interval_ms } else { 0.0 };
        write!(
            f,
            "{}x{} {} (stride {}{}, {} buffers): {} frames at {:.1} fps, timestamp jitter {:.3} ms, {} dropped",
            self.width,
            self.height,
            self.format,
            self.stride,
            if self.adjusted { ", adjusted by the camera" } else { "" },
            self.memory.name(),
            self.frames,
            fps,
            self.jitter_ms,
            self.dropped
        )?;
        if self.not_rising > 0 || self.bad > 0 {
            write!(f, ", {} timestamps not rising, {} bad", self.not_rising, self.bad)?;
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("camera backend not compiled in: build with `--features libcamera` on the Pi")]
    NotCompiled,
    #[error("no camera found (is the ribbon in, camera_auto_detect=1 set, and the user in group video?)")]
    NoCamera,
    #[error("camera: {0}")]
    Backend(String),
    #[error("requested {width}x{height} at {fps} fps is not possible in the {mode:?} mode")]
    Unsupported { width: u32, height: u32, fps: f64, mode: SensorMode },
    #[error("no frame within {0} s")]
    Timeout(f64),
    #[error(
        "the camera cannot give the image {requested} (it offers {offered}; the Pi turns it with the sensor's flips): \
         set camera.rotation = {fallback} and keep mount.camera_yaw_deg as the camera is mounted"
    )]
    Orientation { requested: &'static str, offered: String, fallback: u32 },
}

/// Running interval statistics (Welford).
#[derive(Debug, Clone, Copy, Default)]
pub struct IntervalStats {
    last_ns: Option<u64>,
    n: u64,
    mean: f64,
    m2: f64,
}

impl IntervalStats {
    pub fn add(&mut self, t_ns: u64) {
        if let Some(l) = self.last_ns {
            let d = t_ns.saturating_sub(l) as f64 * 1e-6;
            self.n += 1;
            let delta = d - self.mean;
            self.mean += delta / self.n as f64;
            self.m2 += delta * (d - self.mean);
        }
        self.last_ns = Some(t_ns);
    }
    pub fn mean_ms(&self) -> f64 {
        self.mean
    }
    pub fn jitter_ms(&self) -> f64 {
        if self.n < 2 {
            0.0
        } else {
            (self.m2 / (self.n - 1) as f64).sqrt()
        }
    }
}

#[cfg(feature = "libcamera")]
mod backend;
mod buffers;
// The pacer runs only in the backend; its tests run everywhere.
#[cfg_attr(not(feature = "libcamera"), allow(dead_code))]
mod pacing;

pub use buffers::{BufferMemory, Fourcc};

/// Captures frames and calls `on_frame` with each newest one until it
/// returns false or `seconds` pass (0 = no limit).
pub fn capture(
    req: &StreamRequest,
    seconds: f64,
    on_frame: impl FnMut(&Frame<'_>) -> bool,
) -> Result<CaptureStats, CameraError> {
    validate(req)?;
    #[cfg(feature = "libcamera")]
    {
        backend::capture(req, seconds, on_frame)
    }
    #[cfg(not(feature = "libcamera"))]
    {
        let _ = (seconds, on_frame);
        Err(CameraError::NotCompiled)
    }
}

/// Opens the camera for a short capture and reports rate and jitter (the doctor).
pub fn probe(req: &StreamRequest, seconds: f64) -> Result<CaptureStats, CameraError> {
    capture(req, seconds, |_| true)
}

fn validate(req: &StreamRequest) -> Result<(), CameraError> {
    let ((w, h), _) = req.mode.geometry();
    if !(req.fps > 0.0 && req.fps <= req.mode.max_fps())
        || req.width > w
        || req.height > h
        || req.width == 0
        || req.height == 0
    {
        return Err(CameraError::Unsupported { width: req.width, height: req.height, fps: req.fps, mode: req.mode });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_and_requests() {
        let r = StreamRequest::from_mode("cropped", 640, 480, 200.0);
        assert_eq!(r.mode, SensorMode::Cropped);
        assert!(validate(&r).is_ok());
        let r = StreamRequest::from_mode("binned", 640, 480, 60.0);
        assert!(matches!(validate(&r), Err(CameraError::Unsupported { .. })));
        #[cfg(not(feature = "libcamera"))]
        assert!(matches!(
            probe(&StreamRequest::from_mode("binned", 640, 480, 30.0), 0.1),
            Err(CameraError::NotCompiled)
        ));
    }

    #[test]
    fn interval_statistics() {
        let mut s = IntervalStats::default();
        for (k, j) in [0u64, 1, 0, 1, 0].iter().enumerate() {
            s.add(k as u64 * 33_000_000 + j * 1_000_000);
        }
        assert!((s.mean_ms() - 33.0).abs() < 1e-9);
        assert!(s.jitter_ms() > 1.0);
    }
}
