#![allow(clippy::unwrap_used, clippy::expect_used)]
mod common;

use common::*;
use flowvel_core::frames::imu_velocity;
use flowvel_core::rng::Rng;
use flowvel_core::{solve_velocity, CoreError, FeatureMotion, Geometry, Plane, SolveConfig};
use nalgebra::Vector3;

#[test]
fn noise_free_recovery_random_motions_planes_tilts_levers() {
    let mut rng = Rng::new(2024);
    let cfg = SolveConfig::default();
    for case in 0..500 {
        let n = random_unit_within(&mut rng, 55f64.to_radians());
        let plane = Plane::new(n * rng.range(0.5, 3.0), rng.range(0.2, 7.65)).unwrap();
        let v = random_vec(&mut rng, 10.0);
        // Up to 10 rad/s: high rotation rates are exact in the instantaneous model.
        let w = random_vec(&mut rng, 10.0);
        let lever = random_vec(&mut rng, 0.3);
        let count = 3 + rng.below(300);
        let pts = scene(&mut rng, &plane, &v, &w, count, 0.6, 0.45);
        let g = Geometry { plane, omega_cam: w, lever_cam: lever };
        let sol = solve_velocity(&pts, &g, &cfg).unwrap_or_else(|e| panic!("case {case}: {e}"));
        let tol = 1e-9 * (1.0 + v.norm());
        assert!((sol.v_cam - v).norm() < tol, "case {case}: {} vs {}", sol.v_cam, v);
        let v_imu = v - w.cross(&lever);
        assert!((sol.v_imu - v_imu).norm() < tol, "case {case}");
        assert!(sol.residual_norm < 1e-9 * (1.0 + v.norm()) * (count as f64).sqrt());
        assert_eq!(sol.used, count);
    }
}

/// Hand-computed: level camera 2 m above ground moving forward-right-down.
/// Point straight below (x = 0): X = (0, 0, 2), dX/dt = -v_cam, so
/// xdot = (-v_x/2, -v_y/2). Point (0.5, 0): X = (1, 0, 2),
/// xdot_x = (-v_x * 2 - 1 * (-v_z)) / 4.
#[test]
fn convention_pinned_by_hand() {
    let v_cam = Vector3::new(1.0, 0.5, 0.2);
    let pts = [
        FeatureMotion::new(0.0, 0.0, -0.5, -0.25),
        FeatureMotion::new(0.5, 0.0, (-2.0 + 0.2) / 4.0, -0.25),
        FeatureMotion::new(0.0, 0.5, -0.5, (-1.0 + 0.2) / 4.0),
        FeatureMotion::new(-0.5, -0.5, (-2.0 - 0.2) / 4.0, (-1.0 - 0.2) / 4.0),
    ];
    let g = Geometry { plane: Plane::level(2.0).unwrap(), omega_cam: Vector3::zeros(), lever_cam: Vector3::zeros() };
    let sol = solve_velocity(&pts, &g, &SolveConfig::default()).unwrap();
    assert!((sol.v_cam - v_cam).norm() < 1e-12, "{}", sol.v_cam);
    // Pure yaw of +1 rad/s (about +z, camera x towards y): a point at
    // (0.5, 0) moves to +y in the image: xdot = -omega x x = (0, -0.5)?
    // dX/dt = -w x X = -(0,0,1) x (1,0,2) = -(0,1,0): the world point moves to
    // -y as the camera turns towards +y.
    let w = Vector3::new(0.0, 0.0, 1.0);
    let p = common::observe(&Vector3::new(1.0, 0.0, 2.0), &Vector3::zeros(), &w);
    assert!((p.xdot.y + 0.5).abs() < 1e-12 && p.xdot.x.abs() < 1e-12);
    let lever = Vector3::new(0.0, 0.0, 0.2);
    assert!((imu_velocity(&v_cam, &w, &lever) - (v_cam - w.cross(&lever))).norm() == 0.0);
}

#[test]
fn degenerate_inputs_are_typed_errors() {
    let g = Geometry { plane: Plane::level(1.0).unwrap(), omega_cam: Vector3::zeros(), lever_cam: Vector3::zeros() };
    let cfg = SolveConfig::default();
    let two = [FeatureMotion::new(0.1, 0.1, 0.0, 0.0), FeatureMotion::new(-0.1, 0.2, 0.1, 0.0)];
    assert!(matches!(solve_velocity(&two, &g, &cfg), Err(CoreError::TooFewPoints { got: 2, need: 3 })));
    let same = [FeatureMotion::new(0.1, 0.1, 0.3, 0.0); 10];
    assert!(matches!(solve_velocity(&same, &g, &cfg), Err(CoreError::Degenerate { .. })));
    let mut nan = vec![FeatureMotion::new(0.1, 0.1, 0.3, 0.0); 2];
    nan.push(FeatureMotion::new(f64::NAN, 0.0, 0.0, 0.0));
    assert!(matches!(solve_velocity(&nan, &g, &cfg), Err(CoreError::TooFewPoints { got: 2, .. })));
    let bad_w = Geometry { omega_cam: Vector3::new(f64::INFINITY, 0.0, 0.0), ..g };
    assert!(matches!(solve_velocity(&same, &bad_w, &cfg), Err(CoreError::NonFinite { .. })));
    let tilted = Geometry { plane: Plane::new(Vector3::new(1.0, 0.0, 0.3), 1.0).unwrap(), ..g };
    assert!(matches!(solve_velocity(&same, &tilted, &cfg), Err(CoreError::TiltTooLarge { .. })));
}

#[test]
fn error_model_tracks_noise() {
    // With noise the covariance must be of the right order and the bound must bound.
    let mut rng = Rng::new(5);
    let plane = Plane::level(1.5).unwrap();
    let v = Vector3::new(1.0, -0.5, 0.3);
    let w = Vector3::new(0.2, -0.1, 0.3);
    let g = Geometry { plane, omega_cam: w, lever_cam: Vector3::zeros() };
    let sigma = 2e-3;
    let mut errs = Vec::new();
    let mut var_pred = 0.0;
    for _ in 0..400 {
        let mut pts = scene(&mut rng, &plane, &v, &w, 100, 0.6, 0.45);
        for p in &mut pts {
            p.xdot.x += rng.gauss(sigma);
            p.xdot.y += rng.gauss(sigma);
        }
        let sol = solve_velocity(&pts, &g, &SolveConfig::default()).unwrap();
        let e = sol.v_cam - v;
        assert!(e.norm() <= sol.bound * 1.0001, "bound {} < error {}", sol.bound, e.norm());
        errs.push(e);
        var_pred += sol.cov.trace();
    }
    let var_meas = errs.iter().map(|e| e.norm_squared()).sum::<f64>() / errs.len() as f64;
    var_pred /= errs.len() as f64;
    // SPEC's s^2 divides by 3l-3 where 2l-3 would be unbiased: expect 0.5..1.5 of the truth.
    let ratio = var_pred / var_meas;
    assert!((0.4..1.5).contains(&ratio), "predicted/measured variance {ratio}");
}
