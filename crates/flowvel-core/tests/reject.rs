#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::*;
use flowvel_core::rng::Rng;
use flowvel_core::{
    solve_velocity, solve_velocity_masked, FeatureMotion, Geometry, Plane, Prior, RejectConfig, Rejector, SolveConfig,
};
use nalgebra::Vector3;

const SIGMA: f64 = 3e-3; // flow noise, 1/s (about 0.05 px at 30 fps, f = 500 px)

fn noisy(rng: &mut Rng, pts: &mut [FeatureMotion]) {
    noisy_by(rng, pts, SIGMA);
}

fn noisy_by(rng: &mut Rng, pts: &mut [FeatureMotion], sigma: f64) {
    for p in pts {
        p.xdot.x += rng.gauss(sigma);
        p.xdot.y += rng.gauss(sigma);
    }
}

/// A mover: a static point plus the image motion of its own velocity on the ground.
fn movers(rng: &mut Rng, plane: &Plane, v: &Vector3<f64>, w: &Vector3<f64>, count: usize) -> Vec<FeatureMotion> {
    let mut out = scene(rng, plane, v, w, count, 0.6, 0.45);
    for p in &mut out {
        // Objects moving at 0.5-2 m/s in a random ground direction, seen from d.
        let s = rng.range(0.5, 2.0);
        let a = rng.range(0.0, std::f64::consts::TAU);
        p.xdot.x += s * a.cos() / plane.distance;
        p.xdot.y += s * a.sin() / plane.distance;
    }
    out
}

struct Case {
    clean_err: f64,
    reject_err: f64,
    plain_err: f64,
    mover_kept: usize,
}

fn run(seed: u64, mover_share: f64, second_plane_share: f64) -> Case {
    let mut rng = Rng::new(seed);
    let plane = Plane::level(1.0).unwrap();
    let roof = Plane::level(0.6).unwrap();
    let v = Vector3::new(1.5, -0.8, 0.2);
    let w = Vector3::new(0.3, -0.2, 0.5);
    let total = 100;
    let n_mov = (total as f64 * mover_share) as usize;
    let n_roof = (total as f64 * second_plane_share) as usize;
    let n_ok = total - n_mov - n_roof;
    let mut good = scene(&mut rng, &plane, &v, &w, n_ok, 0.6, 0.45);
    noisy(&mut rng, &mut good);
    let mut bad = movers(&mut rng, &plane, &v, &w, n_mov);
    // The roof covers the image's left part only, away from the sonar's spot.
    let mut roof_pts = scene(&mut rng, &roof, &v, &w, n_roof, 0.6, 0.45);
    for p in &mut roof_pts {
        p.x.x = -0.6 + 0.3 * (p.x.x + 0.6) / 1.2;
        if let Some(xw) = on_plane(p.x.x, p.x.y, &roof) {
            *p = observe(&xw, &v, &w);
        }
    }
    bad.extend(roof_pts);
    noisy(&mut rng, &mut bad);
    let g = Geometry { plane, omega_cam: w, lever_cam: Vector3::new(0.0, -0.02, 0.2) };
    let cfg = SolveConfig::default();
    let clean = solve_velocity(&good, &g, &cfg).unwrap();
    // Interleave so that the outliers are not a contiguous block.
    let mut all = Vec::new();
    let mut is_bad = Vec::new();
    let (mut i, mut j) = (0, 0);
    while i < good.len() || j < bad.len() {
        if i < good.len() && (j >= bad.len() || rng.uniform() < 0.6) {
            all.push(good[i]);
            is_bad.push(false);
            i += 1;
        } else {
            all.push(bad[j]);
            is_bad.push(true);
            j += 1;
        }
    }
    let plain = solve_velocity(&all, &g, &cfg).unwrap();
    let mut rej = Rejector::new(256, RejectConfig::default());
    let (sol, stats) = rej.solve_backward(&all, &g).unwrap();
    assert_eq!(stats.input, all.len());
    assert_eq!(stats.used, rej.inliers().iter().filter(|&&b| b).count());
    let mover_kept = rej.inliers().iter().zip(&is_bad).filter(|(k, b)| **k && **b).count();
    Case {
        clean_err: (clean.v_cam - v).norm(),
        reject_err: (sol.v_cam - v).norm(),
        plain_err: (plain.v_cam - v).norm(),
        mover_kept,
    }
}

#[test]
fn thirty_percent_movers_within_2x_of_clean() {
    let mut worst = 0.0f64;
    let (mut sum_clean, mut sum_rej) = (0.0, 0.0);
    for seed in 0..40 {
        let c = run(seed, 0.3, 0.0);
        sum_clean += c.clean_err;
        sum_rej += c.reject_err;
        worst = worst.max(c.reject_err / c.clean_err.max(1e-4));
        assert!(c.plain_err > 5.0 * c.reject_err, "seed {seed}: plain {} rej {}", c.plain_err, c.reject_err);
        assert!(c.mover_kept <= 2, "seed {seed}: {} movers kept", c.mover_kept);
    }
    assert!(sum_rej <= 2.0 * sum_clean, "mean error {sum_rej} vs clean {sum_clean}");
    assert!(worst < 4.0, "worst ratio {worst}");
}

#[test]
fn second_plane_is_separated() {
    for seed in 0..30 {
        let c = run(100 + seed, 0.0, 0.3);
        assert!(c.reject_err <= 2.0 * c.clean_err.max(2e-3), "seed {seed}: {} vs {}", c.reject_err, c.clean_err);
        assert!(c.plain_err > 3.0 * c.reject_err, "seed {seed}");
    }
}

#[test]
fn movers_and_second_plane_together() {
    let (mut sum_clean, mut sum_rej) = (0.0, 0.0);
    for seed in 0..30 {
        let c = run(200 + seed, 0.25, 0.2);
        sum_clean += c.clean_err;
        sum_rej += c.reject_err;
    }
    assert!(sum_rej <= 2.0 * sum_clean, "{sum_rej} vs {sum_clean}");
}

#[test]
fn forward_reference_from_imu() {
    let mut rng = Rng::new(77);
    let plane = Plane::level(2.0).unwrap();
    let v = Vector3::new(-1.0, 2.0, 0.0);
    let w = Vector3::new(0.0, 0.0, 0.4);
    let mut pts = scene(&mut rng, &plane, &v, &w, 60, 0.6, 0.45);
    pts.extend(movers(&mut rng, &plane, &v, &w, 40));
    noisy(&mut rng, &mut pts);
    let g = Geometry { plane, omega_cam: w, lever_cam: Vector3::zeros() };
    let mut rej = Rejector::new(128, RejectConfig::default());
    // The IMU's velocity has drifted by 10 %.
    let (sol, stats) = rej.solve_forward(&pts, &g, &(v * 1.1)).unwrap();
    assert!((sol.v_cam - v).norm() < 0.02, "{}", sol.v_cam);
    assert!(stats.used >= 50 && stats.used <= 62, "{stats:?}");
    let mask: Vec<bool> = (0..100).map(|i| i < 60).collect();
    let clean = solve_velocity_masked(&pts, Some(&mask), &g, &SolveConfig::default()).unwrap();
    assert!((sol.v_cam - v).norm() < 2.0 * (clean.v_cam - v).norm().max(2e-3));
}

#[test]
fn noise_free_with_outliers_is_exact() {
    let mut rng = Rng::new(9);
    let plane = Plane::new(Vector3::new(0.2, -0.1, 1.0), 1.3).unwrap();
    let v = Vector3::new(0.7, 0.1, -0.3);
    let w = Vector3::new(1.0, -2.0, 3.0);
    let mut pts = scene(&mut rng, &plane, &v, &w, 70, 0.6, 0.45);
    pts.extend(movers(&mut rng, &plane, &v, &w, 30));
    let g = Geometry { plane, omega_cam: w, lever_cam: Vector3::zeros() };
    let mut rej = Rejector::new(100, RejectConfig::default());
    let (sol, stats) = rej.solve_backward(&pts, &g).unwrap();
    assert!((sol.v_cam - v).norm() < 1e-9, "{}", sol.v_cam);
    assert_eq!(stats.used, 70, "{stats:?}");
    assert!(rej.inliers()[..70].iter().all(|&b| b));
}

/// 40 ground points and a crowd of 60 moving together at 1.2 m/s: the frame
/// alone takes the crowd; a prior near the ground's motion takes the ground.
#[test]
fn a_crowd_holding_the_majority_loses_to_a_prior() {
    let mut rng = Rng::new(5);
    let plane = Plane::level(2.0).unwrap();
    let v = Vector3::new(0.0, -1.0, 0.0);
    let w = Vector3::zeros();
    let mut pts = scene(&mut rng, &plane, &v, &w, 40, 0.6, 0.45);
    let crowd_v = Vector3::new(-1.2, 0.0, 0.0);
    for p in scene(&mut rng, &plane, &v, &w, 60, 0.6, 0.45) {
        let mut p = p;
        p.xdot += crowd_v.xy() * (1.0 / plane.distance);
        pts.push(p);
    }
    noisy(&mut rng, &mut pts);
    let g = Geometry { plane, omega_cam: w, lever_cam: Vector3::zeros() };
    let mut rej = Rejector::new(128, RejectConfig::default());
    let (alone, st) = rej.solve_backward(&pts, &g).unwrap();
    assert!(st.ambiguous, "two motions with 40 and 60 % support: {st:?}");
    assert!((alone.v_cam - v).norm() > 0.5, "the frame alone follows the crowd: {}", alone.v_cam);
    let prior =
        Prior { v_cam: v + Vector3::new(0.03, -0.02, 0.0), cov: nalgebra::Matrix3::identity() * 0.05f64.powi(2) };
    let (sol, st) = rej.solve_with_prior(&pts, &g, Some(&prior), 0.2).unwrap();
    assert!(st.chose_alternative, "{st:?}");
    assert!((sol.v_cam - v).norm() < 0.03, "{}", sol.v_cam);
    assert!(st.used >= 30 && st.used <= 42, "{st:?}");
    // A prior that agrees with nobody leaves the consensus to the caller's gate.
    let lost = Prior { v_cam: Vector3::new(3.0, 3.0, 0.0), cov: nalgebra::Matrix3::identity() * 0.01 };
    let (s2, st2) = rej.solve_with_prior(&pts, &g, Some(&lost), 0.2).unwrap();
    assert!(!st2.chose_alternative);
    assert!((s2.v_cam - alone.v_cam).norm() < 0.05);
}

/// At rest with few features (the first second of a flight on a slow core)
/// two-point hypotheses that climb or sink a little fit the quarter of the
/// features around their focus of expansion as well as the consensus does:
/// that support is the consensus's own, not a second motion, so the frame
/// is not ambiguous (the filter seeds only from unambiguous fixes).
#[test]
fn at_rest_a_climbing_hypothesis_is_not_a_second_motion() {
    let plane = Plane::level(1.0).unwrap();
    let g = Geometry { plane, omega_cam: Vector3::zeros(), lever_cam: Vector3::zeros() };
    let mut rej = Rejector::new(64, RejectConfig::default());
    let mut ambiguous = 0;
    for seed in 0..40 {
        let mut rng = Rng::new(seed);
        // The cropped 200 fps mode (f = 1357 px, 640 x 480) and 0.1 px of
        // tracking noise a frame: 0.015 /s.
        let mut pts = scene(&mut rng, &plane, &Vector3::zeros(), &Vector3::zeros(), 24, 0.236, 0.177);
        noisy_by(&mut rng, &mut pts, 0.015);
        let (sol, st) = rej.solve_backward(&pts, &g).unwrap();
        assert!(sol.v_cam.xy().norm() < 0.05, "seed {seed}: {}", sol.v_cam);
        ambiguous += usize::from(st.ambiguous);
    }
    assert!(ambiguous <= 2, "{ambiguous} of 40 frames at rest were ambiguous");
}
