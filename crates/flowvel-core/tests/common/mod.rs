#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Independent synthetic data: 3-D points on a plane moved rigidly and
//! projected, derivatives by the quotient rule. Deliberately not the [8.4]
//! formula the crate implements.
#![allow(dead_code)]

use flowvel_core::rng::Rng;
use flowvel_core::{FeatureMotion, Plane};
use nalgebra::{Vector2, Vector3};

/// A static point X (in C) seen by a camera moving with v_cam, omega_cam.
pub fn observe(xw: &Vector3<f64>, v_cam: &Vector3<f64>, omega_cam: &Vector3<f64>) -> FeatureMotion {
    let xdot3 = -omega_cam.cross(xw) - v_cam;
    let z = xw.z;
    let x = Vector2::new(xw.x / z, xw.y / z);
    let xdot = Vector2::new((xdot3.x * z - xw.x * xdot3.z) / (z * z), (xdot3.y * z - xw.y * xdot3.z) / (z * z));
    FeatureMotion { x, xdot }
}

/// The 3-D point where the ray through normalised (u, v) meets the plane.
pub fn on_plane(u: f64, v: f64, plane: &Plane) -> Option<Vector3<f64>> {
    let ray = Vector3::new(u, v, 1.0);
    let t = plane.distance / plane.normal.dot(&ray);
    (t > 0.0 && t.is_finite()).then(|| ray * t)
}

/// `count` static points uniform over an image of half-widths (hx, hy).
pub fn scene(
    rng: &mut Rng,
    plane: &Plane,
    v: &Vector3<f64>,
    w: &Vector3<f64>,
    count: usize,
    hx: f64,
    hy: f64,
) -> Vec<FeatureMotion> {
    let mut out = Vec::with_capacity(count);
    while out.len() < count {
        let (u, vv) = (rng.range(-hx, hx), rng.range(-hy, hy));
        if let Some(xw) = on_plane(u, vv, plane) {
            out.push(observe(&xw, v, w));
        }
    }
    out
}

pub fn random_unit_within(rng: &mut Rng, max_tilt: f64) -> Vector3<f64> {
    let tilt = rng.range(0.0, max_tilt);
    let az = rng.range(0.0, std::f64::consts::TAU);
    Vector3::new(tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos())
}

pub fn random_vec(rng: &mut Rng, scale: f64) -> Vector3<f64> {
    Vector3::new(rng.range(-scale, scale), rng.range(-scale, scale), rng.range(-scale, scale))
}
