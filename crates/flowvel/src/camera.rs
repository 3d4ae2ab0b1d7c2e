//! The camera as the binary wires it: the libcamera backend when built with
//! `--features libcamera` (crate flowvel-camera), otherwise its clear error.

use anyhow::Result;
use flowvel_camera::{BufferMemory, CaptureStats, Frame, StreamRequest};

use crate::config::Config;

/// What to ask the camera for, from the config.
pub fn request(cfg: &Config) -> StreamRequest {
    let mode = cfg.mode().unwrap_or(flowvel_camera::SensorMode::Binned);
    let c = &cfg.camera;
    StreamRequest::new(mode, c.width, c.height, c.fps)
        .with_exposure(c.exposure_us, c.gain)
        .with_memory(BufferMemory::parse(&c.buffer_memory).unwrap_or_default())
        .with_rotation_180(c.rotation == 180)
}

/// Opens the camera, captures for `seconds`, and reports what it configured and delivered.
pub fn probe(cfg: &Config, seconds: f64) -> Result<CaptureStats> {
    Ok(flowvel_camera::probe(&request(cfg), seconds)?)
}

/// Captures until `on_frame` returns false or `seconds` pass.
pub fn capture(cfg: &Config, seconds: f64, on_frame: impl FnMut(&Frame<'_>) -> bool) -> Result<CaptureStats> {
    Ok(flowvel_camera::capture(&request(cfg), seconds, on_frame)?)
}

/// Why the frames are unusable for the loop as configured (the camera may
/// adjust the request: the virtual camera gives the sizes of its YAML).
pub fn problems(cfg: &Config, st: &CaptureStats) -> Vec<String> {
    let mut p = Vec::new();
    if st.frames == 0 {
        p.push("no frames".into());
    }
    if (st.width, st.height) != (cfg.camera.width, cfg.camera.height) {
        p.push(format!(
            "the camera gives {}x{}, the config asks for {}x{}: the loop would reject every frame",
            st.width, st.height, cfg.camera.width, cfg.camera.height
        ));
    }
    if st.not_rising > 0 {
        p.push(format!("{} frame timestamps did not rise", st.not_rising));
    }
    p
}
