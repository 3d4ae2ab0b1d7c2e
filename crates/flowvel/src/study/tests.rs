//! The thesis's qualitative findings, pinned with fixed seeds (SPEC 10).
//! Each assertion could fail: it compares figures the simulation produces.

use std::path::PathBuf;

use nalgebra::Vector3;

use super::sim::{Noise, Sampling};
use super::velocity::{feature_rows, height_rows, ranking, sensitivity_rows, SOURCES};
use super::{Ctx, SweepRow};

fn ctx(runs: usize, sampling: Sampling) -> Ctx {
    Ctx::new(PathBuf::from("/nonexistent"), runs, 11, Noise::thesis(sampling))
}

fn bias(r: &SweepRow) -> Vector3<f64> {
    r.est.mean - r.truth
}

/// Least-squares slope of one bias component over the swept value.
fn slope(rows: &[SweepRow], c: usize) -> f64 {
    let n = rows.len() as f64;
    let mx = rows.iter().map(|r| r.value).sum::<f64>() / n;
    let my = rows.iter().map(|r| bias(r)[c]).sum::<f64>() / n;
    let sxy: f64 = rows.iter().map(|r| (r.value - mx) * (bias(r)[c] - my)).sum();
    let sxx: f64 = rows.iter().map(|r| (r.value - mx).powi(2)).sum();
    sxy / sxx
}

#[test]
fn twenty_features_reach_the_final_systematic_error() {
    let mut c = ctx(2000, Sampling::PerFrame);
    let rows = feature_rows(&mut c).unwrap();
    let at = |n: f64| rows.iter().find(|r| r.value == n).unwrap();
    let (b20, b200) = (bias(at(20.0)).norm(), bias(at(200.0)).norm());
    assert!((b20 - b200).abs() <= 0.2 * b200, "bias at 20: {b20}, at 200: {b200}");
    // The spread keeps shrinking like 1/sqrt(n): 20 features are not as precise.
    let (s20, s200) = (at(20.0).est.std.norm(), at(200.0).est.std.norm());
    assert!(s20 > 2.0 * s200 && s20 < 4.5 * s200, "std 20: {s20}, 200: {s200}");
}

#[test]
fn vz_bias_stays_and_xy_bias_goes_without_roll_pitch_rate() {
    let mut c = ctx(1500, Sampling::PerFrame);
    let with_rate = height_rows(&mut c, 1.0, Vector3::new(1.0, 1.0, 1.0), 1).unwrap();
    let no_xy = height_rows(&mut c, 1.0, Vector3::new(0.0, 0.0, 1.0), 2).unwrap();
    for r in &no_xy {
        let b = bias(r);
        let se = r.est.std / (r.est.n as f64).sqrt();
        assert!(b.z < -5.0 * se.z, "v_z bias must stay at d={}: {b}", r.value);
        assert!(b.x.abs() < 4.0 * se.x + 1e-3 && b.y.abs() < 4.0 * se.y + 1e-3, "x/y bias at d={}: {b}", r.value);
    }
    // With w_x = w_y = 1 the x/y bias grows with height, x and y mirrored.
    let (sx, sy) = (slope(&with_rate, 0), slope(&with_rate, 1));
    assert!(sx < -1e-3 && sy > 1e-3, "slopes {sx} {sy}");
    assert!(slope(&no_xy, 0).abs() < 0.2 * sx.abs() && slope(&no_xy, 1).abs() < 0.2 * sy.abs());
}

#[test]
fn ten_times_the_image_area_turns_the_x_slope() {
    let mut c = ctx(1500, Sampling::PerFrame);
    let w = Vector3::new(1.0, 1.0, 1.0);
    let normal = height_rows(&mut c, 1.0, w, 3).unwrap();
    let wide = height_rows(&mut c, 10.0, w, 4).unwrap();
    let (sx, sxw) = (slope(&normal, 0), slope(&wide, 0));
    assert!(sx < 0.0 && sxw > 0.0, "x slope {sx} -> {sxw}");
    // The y slope flattens strongly; with the 4:3 image it does not cross zero
    // at 10x (see the closing note of the study issue).
    let (sy, syw) = (slope(&normal, 1), slope(&wide, 1));
    assert!(syw.abs() < 0.35 * sy.abs(), "y slope {sy} -> {syw}");
}

#[test]
fn error_ranking_optical_first_normal_last() {
    let mut c = ctx(300, Sampling::PerFeature);
    let all = sensitivity_rows(&mut c).unwrap();
    let rk = ranking(&all);
    // Per-feature draws: the thesis's table 5.1 order at the ends.
    let pf = rk.rms_at_max[1];
    let (opt, normal) = (pf[0], pf[4]);
    for (i, v) in pf.iter().enumerate().skip(1).take(3) {
        assert!(opt > *v && *v > normal, "{} = {v}, optical {opt}, normal {normal}", SOURCES[i]);
    }
    // One draw per frame (the physical model) ranks the per-frame sensors
    // above the per-feature optical error; pinned so a change is noticed.
    let pfr = rk.rms_at_max[0];
    assert!(pfr[3] > pfr[0] && pfr[2] > pfr[0] && pfr[1] > pfr[0], "{pfr:?}");
}
