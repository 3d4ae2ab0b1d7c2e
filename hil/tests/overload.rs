#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The overloaded loop (issue: at 200 fps on a Pi-class core it published 5
//! to 9500 m/s): with the compute time from the cost model the run is the
//! same on every machine, so CI can assert that overload costs frames, never
//! correctness.

use flowvel_hil::{Hil, HilOptions, Scenario};

fn fly_modelled(s: &Scenario, scale: f64, duration_s: Option<f64>) -> flowvel_hil::FlightSummary {
    let opts = HilOptions { cpu_scale: Some(scale), modelled: true, duration_s, ..Default::default() };
    Hil::build(s, &opts).unwrap().run(&mut |_| {}).summary()
}

/// The whole modelled x8 `dash200` flight, flown once for the tests that
/// read it (it is deterministic: `modelled_timing_is_deterministic`).
fn dash200_x8() -> &'static flowvel_hil::FlightSummary {
    static R: std::sync::OnceLock<flowvel_hil::FlightSummary> = std::sync::OnceLock::new();
    R.get_or_init(|| fly_modelled(&Scenario::load("dash200").unwrap(), 8.0, None))
}

/// Issue 16's budget: on a Pi-class core (x8) the cropped 200 fps dash at
/// 1 m and 6 m/s keeps every frame and overruns at most 1 % of them. Before
/// the proportional governor it dropped 12 and overran 29; before the
/// unpredicted frames were fitted to the budget its second frame tracked 67
/// features through every level (7.5 ms of 4.85) and dropped one.
#[test]
fn a_pi_class_core_keeps_every_frame_of_the_200_fps_dash() {
    let r = dash200_x8();
    let ctx = format!("{:?} max {:?} no_fix {:?}", r.rms_m_s, r.max_err_m_s, r.no_fix);
    assert_eq!(r.dropped, 0, "{ctx}");
    assert!(r.overruns as f64 <= 0.01 * r.frames as f64, "{} overruns of {} frames ({ctx})", r.overruns, r.frames);
    assert!(r.fixes as f64 >= 0.95 * r.frames as f64, "{} fixes of {} frames ({ctx})", r.fixes, r.frames);
    assert!(r.rms_m_s.horizontal < 0.04 && r.max_err_m_s.horizontal <= 0.2, "{ctx}");
    assert!(r.v_max_m_s >= 5.9, "v_max {} ({ctx})", r.v_max_m_s);
}

#[test]
fn an_overloaded_core_drops_frames_not_accuracy() {
    let s = Scenario::load("dash200").unwrap();
    for scale in [16.0, 20.0] {
        let r = fly_modelled(&s, scale, Some(6.0));
        let ctx = format!("scale {scale}: {:?} max {:?} no_fix {:?}", r.rms_m_s, r.max_err_m_s, r.no_fix);
        assert!(r.dropped > 0 && r.overruns > 0, "the case must overload: {ctx}");
        assert!(r.max_err_m_s.horizontal <= 0.5, "{ctx}");
        assert!(r.max_err_m_s.down <= 0.5, "{ctx}");
        assert!(r.fixes as f64 >= 0.5 * r.frames as f64, "fixes still flow: {} of {} ({ctx})", r.fixes, r.frames);
        // The dash reaches 6 m/s; the estimate follows it within 10 %.
        assert!(r.v_max_m_s >= 5.9, "v_max {} ({ctx})", r.v_max_m_s);
        // Down to the floor, no lower.
        assert_eq!(r.feature_target_min, flowvel_runtime::LoadBudget::default().min_features, "{ctx}");
    }
}

#[test]
fn modelled_timing_is_deterministic() {
    let s = Scenario::load("dash200").unwrap();
    let opts = HilOptions { cpu_scale: Some(8.0), modelled: true, duration_s: Some(2.0), ..Default::default() };
    let a = Hil::build(&s, &opts).unwrap().run(&mut |_| {}).summary();
    let b = Hil::build(&s, &opts).unwrap().run(&mut |_| {}).summary();
    assert_eq!((a.frames, a.fixes, a.dropped, a.overruns), (b.frames, b.fixes, b.dropped, b.overruns));
    assert_eq!(a.max_err_m_s, b.max_err_m_s);
    assert_eq!(a.time_ms["total"], b.time_ms["total"]);
}

#[test]
fn short_of_time_the_loop_keeps_fewer_features_never_when_time_is_free() {
    let s = Scenario::load("dash200").unwrap();
    let r = dash200_x8();
    assert!(r.target_cuts > 0, "the target must come down: {r:?}");
    // Down to what fits (25 features at x8), never below the floor.
    let floor = flowvel_runtime::LoadBudget::default().min_features;
    assert!(r.feature_target_min >= floor && r.feature_target_min < 50, "{r:?}");
    // The top-ups score what is new, not the image (640x480), and some of
    // them are cut short for time.
    let dt = r.detection;
    assert!(dt.top_ups > 50 && dt.scored_px > 0 && dt.strips_capped > 0, "{dt:?}");
    assert!(dt.scored_px < dt.top_ups * 640 * 480 / 4, "{dt:?}");
    // A top-up is charged for the pixels it scores, gradients included (the
    // first cost model also charged a whole-image gradient pass the detector
    // no longer makes: 7.3 ms x 8 a top-up, more than a frame). Capped to
    // what fits, it stays inside the 5 ms frame.
    let detect = &r.time_ms["detect"];
    assert!(detect.median < 0.85 * 5.0 && detect.max <= 5.0, "{detect:?}");
    // A deterministic run's compute takes no time: the target stays, and
    // no top-up is cut short.
    let opts = HilOptions { duration_s: Some(3.0), ..Default::default() };
    let d = Hil::build(&s, &opts).unwrap().run(&mut |_| {}).summary();
    assert_eq!((d.target_cuts, d.feature_target_min), (0, 100), "{d:?}");
    assert!(d.detection.top_ups > 0 && d.detection.strips_capped == 0, "{:?}", d.detection);
}

#[test]
fn the_prediction_follows_the_rolling_shutter_at_40_px_a_frame() {
    // 6 m/s at 1 m in the cropped mode moves the image 40 px a frame: a
    // prediction that ignored the readout was 7 % (3-4 px) off, past the
    // fine levels' radius, and 8-13 features a frame were tracked again
    // through every level (13015 over the first 8 s before the fix, 8 a frame).
    let s = Scenario::load("dash200").unwrap();
    let opts = HilOptions { duration_s: Some(5.0), ..Default::default() };
    let r = Hil::build(&s, &opts).unwrap().run(&mut |_| {}).summary();
    let per_frame = r.retracked as f64 / r.frames as f64;
    assert!(per_frame < 1.5, "{per_frame:.2} retried a frame ({} of {} frames)", r.retracked, r.frames);
    assert!(r.rms_m_s.horizontal < 0.04, "{:?}", r.rms_m_s);
}
