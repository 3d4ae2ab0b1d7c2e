#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Mount calibration through the real loop (issue 15 item 2): the HIL's
//! airframe has a different mount from the configured one.

use flowvel_hil::calib::fly_observing;
use flowvel_hil::sim::runtime_config;
use flowvel_hil::{FlightLog, HilOptions, Scenario};
use flowvel_runtime::mount_cal::{calibrate, CalConfig, MountCalibration, MountObs};

fn fly(s: &Scenario, opts: &HilOptions) -> (Vec<MountObs>, FlightLog) {
    let mut obs = Vec::new();
    let log = fly_observing(s, opts, &mut |o| obs.push(o), &mut |_| {}).unwrap();
    (obs, log)
}

fn calibrated(s: &Scenario, opts: &HilOptions) -> (MountCalibration, FlightLog) {
    let (obs, log) = fly(s, opts);
    let configured = runtime_config(s, opts).unwrap().mount;
    (calibrate(&obs, &configured, &CalConfig::default()).unwrap(), log)
}

#[test]
fn perturbed_mount_is_recovered_and_improves_the_velocity() {
    let s = Scenario::load("mountcal").unwrap();
    // 12 of the scenario's 20 s keep the test short; `flowvel calibrate mount` flies all of it.
    let opts = HilOptions { duration_s: Some(12.0), ..HilOptions::default() };
    let (cal, before) = calibrated(&s, &opts);
    let truth = s.true_mount();
    let configured = runtime_config(&s, &opts).unwrap().mount;
    let angle = (cal.mount.r_cam_body.inverse() * truth.r_cam_body).angle().to_degrees();
    let angle0 = (configured.r_cam_body.inverse() * truth.r_cam_body).angle().to_degrees();
    let dl = (cal.mount.lever_body - truth.lever_body) * 1e3;
    println!("calibration {cal:#?}");
    println!("rotation error {angle:.3} deg (configured {angle0:.2}), T1 error {dl:.1} mm");
    assert!(angle0 > 2.0 && (truth.lever_body - configured.lever_body).amax() >= 0.03);
    assert!(angle <= 0.3, "rotation off by {angle:.3} deg");
    for k in 0..3 {
        assert!(cal.lever_observed[k], "axis {k} has rotation across it");
        assert!(dl[k].abs() <= 5.0, "T1 axis {k} off by {:.1} mm", dl[k]);
        assert!(cal.lever_sigma_m[k] < 0.003);
    }
    // The same flight with the calibrated mount in the configuration.
    let with = HilOptions { mount: Some(cal.mount), ..opts.clone() };
    let (_, after) = fly(&s, &with);
    let (b, a) = (before.summary().rms_m_s, after.summary().rms_m_s);
    println!(
        "velocity RMS configured mount: north {:.4} east {:.4} down {:.4} horizontal {:.4} m/s",
        b.north, b.east, b.down, b.horizontal
    );
    println!(
        "velocity RMS calibrated mount: north {:.4} east {:.4} down {:.4} horizontal {:.4} m/s",
        a.north, a.east, a.down, a.horizontal
    );
    assert!(a.horizontal < 0.8 * b.horizontal, "horizontal RMS {:.4} -> {:.4}", b.horizontal, a.horizontal);
}

#[test]
fn a_flight_without_rotation_is_refused() {
    let s = Scenario::load("mountcal-level").unwrap();
    let opts = HilOptions { duration_s: Some(8.0), ..HilOptions::default() };
    let (obs, _) = fly(&s, &opts);
    assert!(obs.len() > 100, "{} observations", obs.len());
    let configured = runtime_config(&s, &opts).unwrap().mount;
    let e = calibrate(&obs, &configured, &CalConfig::default()).unwrap_err().to_string();
    println!("{e}");
    assert!(e.contains("not enough rotation"), "{e}");
    assert!(e.contains("missing: roll, pitch, yaw"), "{e}");
}
