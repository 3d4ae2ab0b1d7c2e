#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The sensor's 180 deg rotation (`camera.rotation`, default 180) against
//! the rolling shutter: in the binned mode a frame is read over 23 ms, so at
//! 1 m forward flight moving the ground down the image (with the readout)
//! keeps nothing in view from one frame to the next above about 19 m/s,
//! while up the image (against it) the same motion takes fewer rows.

use flowvel_hil::scenario::LegSection;
use flowvel_hil::trajectory::Trajectory;
use flowvel_hil::{Hil, HilOptions, Scenario};

/// A binned 41 fps dash at 1 m to `top` m/s with the image turned by
/// `rotation`: (frames, fixes) while the true speed is above `above` m/s.
fn dash(top: f64, rotation: u32, above: f64) -> (usize, usize) {
    let mut s = Scenario::load("fast").unwrap();
    s.camera.fps = 41.0;
    s.camera.rotation = rotation;
    s.trajectory.start = [0.0, 0.0, 1.0];
    s.texture.metres_per_pixel = (1.0 / s.camera.mode.focal_px(s.camera.width)).min(0.004);
    s.trajectory.accel = 12.0;
    s.trajectory.initial_hold_s = 0.5;
    s.trajectory.final_hold_s = 0.2;
    s.trajectory.legs = vec![LegSection { to: [200.0, 0.0, 1.0], speed: top, yaw_deg: None, hold_s: 0.0 }];
    // The speed ramps as a half cosine: near its top the airframe is level
    // again, and then it cruises for a second.
    s.duration_s = 0.5 + top * std::f64::consts::PI / (2.0 * 12.0) + 1.0;
    s.pipeline.max_speed_m_s = 1.25 * top;
    s.validate().unwrap();
    let log = Hil::build(&s, &HilOptions::default()).unwrap().run(&mut |_| {});
    let truth = Trajectory::from_plan(&s.plan());
    let speed = |t: f64| truth.at(t).v_ned.xy().norm();
    let fast: Vec<_> = log.frames.iter().filter(|f| speed(f.t_s) > above).collect();
    (fast.len(), fast.iter().filter(|f| f.fix).count())
}

#[test]
fn against_the_readout_the_binned_mode_holds_26_m_s_at_1_m_with_it_not() {
    // 24-26 m/s at 1 m: 310-340 px a frame. With the readout that is more
    // than 800 rows of the 480; against it, about 200.
    let (n, fixes) = dash(26.0, 180, 24.0);
    assert!(n >= 40 && fixes as f64 >= 0.8 * n as f64, "rotation 180: {fixes} fixes of {n} frames above 24 m/s");
    eprintln!("rotation 180: {fixes} fixes of {n} frames above 24 m/s");
    let (n0, fixes0) = dash(26.0, 0, 24.0);
    eprintln!("rotation 0: {fixes0} fixes of {n0} frames above 24 m/s");
    assert!(n0 >= 40 && fixes0 as f64 <= 0.1 * n0 as f64, "rotation 0: {fixes0} fixes of {n0} frames above 24 m/s");
}
