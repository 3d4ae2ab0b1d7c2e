//! Frames and sign conventions (SPEC section 2). Every vector in this crate
//! names its frame.
//!
//! - **Camera C**: x right, y down (image rows), z along the optical axis
//!   (towards the ground when level). A normalised image point is
//!   `x = (X/Z, Y/Z, 1) = K^-1 (u, v, 1)`.
//! - **Body B**: FRD (forward, right, down), as ArduPilot.
//! - **World W**: NED.
//! - `r_cam_body`: rotation body -> camera (the fixed mount), `v_cam = r_cam_body * v_body`.
//! - `q_ned_body`: attitude, rotation body -> NED, `v_ned = q_ned_body * v_body`.
//! - `v_cam`, `omega_cam`: the camera's **own** linear and angular velocity in C
//!   (true sign). A static world point X (in C) then moves as
//!   `dX/dt = -omega_cam x X - v_cam`.
//!
//! The thesis writes `dX/dt = w^ X + v` [3.10]; its `v`, `w` are therefore
//! `v = -v_cam`, `w = -omega_cam`. The public API of this crate always takes
//! and returns true-sign quantities; the source convention appears only
//! inside the formulas, named `v_src`, `w_src`.

use nalgebra::{Matrix3, Quaternion, Unit, UnitQuaternion, Vector3};

use crate::CoreError;

/// Skew-symmetric matrix: `skew(a) * b == a.cross(&b)` (the thesis's `a^`).
#[inline]
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// Builds the attitude from a raw quaternion (w, x, y, z) as an autopilot sends
/// it. The source's quaternions arrive unnormalised (ch. 4.1): normalise first.
pub fn attitude_from_wxyz(w: f64, x: f64, y: f64, z: f64) -> Result<UnitQuaternion<f64>, CoreError> {
    let q = Quaternion::new(w, x, y, z);
    let norm = q.norm();
    if !norm.is_finite() || norm < 1e-6 {
        return Err(CoreError::BadQuaternion { norm });
    }
    Ok(UnitQuaternion::from_quaternion(q))
}

/// Plane normal in C for the level ground: world down seen from the camera,
/// `n = R_cb R(q)^T e_z` (SPEC section 4, [4.1]-[4.2]), normalised.
pub fn ground_normal_cam(q_ned_body: &UnitQuaternion<f64>, r_cam_body: &UnitQuaternion<f64>) -> Unit<Vector3<f64>> {
    let down_body = q_ned_body.inverse_transform_vector(&Vector3::z());
    Unit::new_normalize(r_cam_body.transform_vector(&down_body))
}

/// Rotates a camera-frame vector into the body frame.
#[inline]
pub fn cam_to_body(r_cam_body: &UnitQuaternion<f64>, v_cam: &Vector3<f64>) -> Vector3<f64> {
    r_cam_body.inverse_transform_vector(v_cam)
}

/// Rotates a body-frame vector into NED.
#[inline]
pub fn body_to_ned(q_ned_body: &UnitQuaternion<f64>, v_body: &Vector3<f64>) -> Vector3<f64> {
    q_ned_body.transform_vector(v_body)
}

/// Velocity of the IMU from the camera's velocity by the lever arm [3.19]:
/// `v_imu = v_cam - omega x T1`, with `T1` the camera origin relative to the
/// IMU. All three vectors in one frame (rigid body: `v_cam = v_imu + omega x T1`).
#[inline]
pub fn imu_velocity(v_cam: &Vector3<f64>, omega: &Vector3<f64>, lever: &Vector3<f64>) -> Vector3<f64> {
    v_cam - omega.cross(lever)
}

/// The mount of the camera on the airframe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraMount {
    /// Rotation body -> camera. For a camera looking straight down with image
    /// rows along the body's forward axis reversed this is the identity of C
    /// aligned with FRD; see [`CameraMount::nadir`].
    pub r_cam_body: UnitQuaternion<f64>,
    /// T1: camera origin relative to the IMU, in body axes, metres.
    pub lever_body: Vector3<f64>,
}

impl CameraMount {
    /// A nadir camera whose x axis points to body right and y axis to body
    /// back (image top towards the nose): C = (right, back, down) of FRD.
    pub fn nadir(lever_body: Vector3<f64>) -> Self {
        // Columns: camera axes expressed in body: x_c = +y_b, y_c = -x_b, z_c = +z_b.
        let m = Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let r = nalgebra::Rotation3::from_matrix_unchecked(m);
        Self { r_cam_body: UnitQuaternion::from_rotation_matrix(&r), lever_body }
    }

    /// The lever arm T1 expressed in camera axes.
    pub fn lever_cam(&self) -> Vector3<f64> {
        self.r_cam_body.transform_vector(&self.lever_body)
    }

    /// A camera physically rotated away from [`CameraMount::nadir`] by
    /// `rpy` = (roll, pitch, yaw) radians about the body's axes (FRD; the
    /// rotation `R_d = Rz(yaw) Ry(pitch) Rx(roll)` applied to the camera's
    /// axes in body): `R_cb = R_cb,nadir R_d^T`.
    pub fn nadir_rotated(lever_body: Vector3<f64>, rpy: Vector3<f64>) -> Self {
        let mut m = Self::nadir(lever_body);
        let d = UnitQuaternion::from_euler_angles(rpy.x, rpy.y, rpy.z);
        m.r_cam_body *= d.inverse();
        m
    }

    /// The camera's rotation away from the nominal nadir mount, (roll,
    /// pitch, yaw) radians about the body's axes: the inverse of
    /// [`CameraMount::nadir_rotated`].
    pub fn rotation_from_nadir(&self) -> Vector3<f64> {
        let d = (Self::nadir(Vector3::zeros()).r_cam_body.inverse() * self.r_cam_body).inverse();
        let (r, p, y) = d.euler_angles();
        Vector3::new(r, p, y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skew_is_cross() {
        let a = Vector3::new(0.3, -1.2, 2.0);
        let b = Vector3::new(-0.7, 0.1, 0.4);
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-15);
    }

    #[test]
    fn level_attitude_gives_optical_axis_normal() {
        let q = UnitQuaternion::identity();
        let m = CameraMount::nadir(Vector3::zeros());
        let n = ground_normal_cam(&q, &m.r_cam_body);
        assert!((n.into_inner() - Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn unnormalised_quaternion_is_normalised() {
        // 10 deg roll, scaled by 3: the normal must not change with the scale.
        let h = 10f64.to_radians() / 2.0;
        let q1 = attitude_from_wxyz(h.cos(), h.sin(), 0.0, 0.0).unwrap();
        let q3 = attitude_from_wxyz(3.0 * h.cos(), 3.0 * h.sin(), 0.0, 0.0).unwrap();
        let r = UnitQuaternion::identity();
        let n1 = ground_normal_cam(&q1, &r);
        let n3 = ground_normal_cam(&q3, &r);
        assert!((n1.into_inner() - n3.into_inner()).norm() < 1e-12);
        // Roll right by 10 deg: the right wing goes down, so world down seen
        // from the body tilts towards +y (right).
        assert!((n1.y - 10f64.to_radians().sin()).abs() < 1e-12, "{n1:?}");
        assert!(attitude_from_wxyz(0.0, 0.0, 0.0, 0.0).is_err());
        assert!(attitude_from_wxyz(f64::NAN, 0.0, 0.0, 1.0).is_err());
    }

    #[test]
    fn quaternion_matrix_matches_spec_row2_col3() {
        // SPEC: R(q)[1][2] = 2(q_y q_z - q_w q_x) (the source's matrix has a typo there).
        let q = attitude_from_wxyz(0.9, 0.2, -0.3, 0.25).unwrap();
        let (w, x, y, z) = (q.w, q.i, q.j, q.k);
        let r = q.to_rotation_matrix();
        assert!((r[(1, 2)] - 2.0 * (y * z - w * x)).abs() < 1e-12);
        assert!((r[(0, 1)] - 2.0 * (x * y - w * z)).abs() < 1e-12);
        assert!((r[(2, 1)] - 2.0 * (w * x + y * z)).abs() < 1e-12);
    }

    #[test]
    fn rotated_mount_round_trips() {
        let rpy = Vector3::new(0.03, -0.04, 0.05);
        let m = CameraMount::nadir_rotated(Vector3::zeros(), rpy);
        assert!((m.rotation_from_nadir() - rpy).norm() < 1e-12);
        // A positive pitch (right-handed about body y) turns the optical
        // axis (body down) towards body forward.
        let p = CameraMount::nadir_rotated(Vector3::zeros(), Vector3::new(0.0, 0.1, 0.0));
        let axis_body = p.r_cam_body.inverse_transform_vector(&Vector3::z());
        assert!(axis_body.x > 0.09, "{axis_body:?}");
        assert!(CameraMount::nadir(Vector3::zeros()).rotation_from_nadir().norm() < 1e-12);
    }

    #[test]
    fn nadir_mount_axes() {
        let m = CameraMount::nadir(Vector3::new(0.02, 0.0, 0.205));
        // Body forward appears as camera -y (towards the image top).
        let fwd_cam = m.r_cam_body.transform_vector(&Vector3::x());
        assert!((fwd_cam - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        assert!((m.lever_cam() - Vector3::new(0.0, -0.02, 0.205)).norm() < 1e-12);
        let v = Vector3::new(0.1, 0.2, 0.3);
        assert!((cam_to_body(&m.r_cam_body, &m.r_cam_body.transform_vector(&v)) - v).norm() < 1e-12);
    }
}
