//! One optical fix from two frames: tracks to normalised motions at the
//! interval's midpoint, rejection or plain solve, rotation into NED.

use flowvel_core::frames::{ground_normal_cam, imu_velocity};
use flowvel_core::{
    solve_velocity, CameraMount, CoreError, FeatureMotion, Geometry, Intrinsics, Plane, Prior, RejectConfig,
    RejectStats, Rejector, SolveConfig,
};
use flowvel_vision::features::Track;
use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};

/// The image motion of a point at `x` from the camera's own rotation
/// `omega_cam` (true sign) alone: the rotation part of [8.4],
/// `w^ x - (e_z^T (w^ x)) x` with `w = -omega_cam` (no plane needed).
fn rotational_flow(x: Vector2<f64>, omega_cam: &Vector3<f64>) -> Vector2<f64> {
    let xr = Vector3::new(x.x, x.y, 1.0);
    let wx = (-omega_cam).cross(&xr);
    Vector2::new(wx.x - xr.x * wx.z, wx.y - xr.y * wx.z)
}

/// A fix for the interval between two exposures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OpticalFix {
    /// Midpoint of the interval: the time the mean velocity is valid at.
    pub t_mid_us: u64,
    /// IMU velocity in NED, m/s.
    pub v_ned: Vector3<f64>,
    pub cov_ned: Matrix3<f64>,
    /// Camera velocity in C (true sign).
    pub v_cam: Vector3<f64>,
    pub used: usize,
    pub tracked: usize,
    /// Plane distance used, m.
    pub distance_m: f64,
    /// 0-255.
    pub quality: u8,
    /// Another motion fitted nearly as well as the one used: the frame
    /// alone could not tell the ground (such a fix never re-seeds the filter).
    pub ambiguous: bool,
}

/// Why there was no fix.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FixError {
    #[error("only {tracked} tracks, need {need}")]
    TooFewTracks { tracked: usize, need: usize },
    /// The points' layout cannot carry a fix: the error model predicts a
    /// spread above the limit from the geometry of A alone.
    #[error("the points' layout predicts {sigma:.3} m/s of spread (limit {limit})")]
    Degenerate { sigma: f64, limit: f64 },
    /// The fix's own covariance (residual scatter included) is too wide to
    /// be worth sending: an autopilot's gate would refuse it, and it would
    /// seed or drag the filter.
    #[error("the fix's standard deviation {sigma:.3} m/s exceeds the limit {limit}")]
    Uncertain { sigma: f64, limit: f64 },
    #[error(transparent)]
    Core(#[from] CoreError),
}

/// The inputs latched for one interval.
#[derive(Debug, Clone, Copy)]
pub struct Latched {
    pub t0_us: u64,
    pub t1_us: u64,
    /// Attitude (body to NED) at the midpoint.
    pub q_mid: UnitQuaternion<f64>,
    /// Mean body rate over the interval.
    pub omega_body: Vector3<f64>,
    /// Camera-plane distance at the midpoint, m.
    pub distance_m: f64,
    /// Predicted camera velocity in C for forward rejection, if trusted.
    pub v_cam_pred: Option<Vector3<f64>>,
    /// Its covariance in C: with it the prediction chooses among the robust
    /// start's hypotheses when the consensus disagrees (movers, planes).
    pub v_cam_pred_cov: Option<Matrix3<f64>>,
}

/// The row timing of the two frames of an interval (rolling shutter).
#[derive(Debug, Clone, Copy)]
pub struct RowTimes {
    pub camera: crate::CameraTiming,
    pub stamp0_us: u64,
    pub stamp1_us: u64,
    pub height: f64,
}

/// Workspace of the per-frame solve, sized at start.
#[derive(Debug)]
pub struct FixSolver {
    pub intrinsics: Intrinsics,
    pub mount: CameraMount,
    pub solve: SolveConfig,
    rejector: Option<Rejector>,
    motions: Vec<FeatureMotion>,
    /// Index in the track list of each motion (for the recorder's annotations).
    motion_track: Vec<u16>,
    /// Floor of the velocity standard deviation per axis (m/s): the
    /// residual-based covariance knows nothing of height or gyro errors.
    pub sigma_floor: f64,
    /// Relative error of the speed from the height (sonar resolution and
    /// cone, SPEC section 6): a standard deviation of this share of |v|.
    pub relative_sigma: f64,
    /// Fewest tracks and fewest points after rejection.
    pub min_points: usize,
    /// Tracking noise per point, px, for the predicted spread.
    pub pixel_sigma: f64,
    /// Largest predicted spread (m/s, the largest axis) a fix may have.
    pub max_sigma: f64,
    /// Forward rejection (reference = the IMU-predicted velocity) instead of
    /// the backward robust start. Backward is the default: a biased
    /// prediction cannot lock itself in.
    pub forward: bool,
    /// What the rejector decided on the last fix (`None` without rejection).
    pub last_reject: Option<RejectStats>,
}

impl FixSolver {
    pub fn new(
        intrinsics: Intrinsics,
        mount: CameraMount,
        solve: SolveConfig,
        reject: Option<RejectConfig>,
        capacity: usize,
    ) -> Self {
        Self {
            intrinsics,
            mount,
            solve,
            rejector: reject.map(|c| Rejector::new(capacity, c)),
            motions: Vec::with_capacity(capacity),
            motion_track: Vec::with_capacity(capacity),
            sigma_floor: 0.02,
            relative_sigma: 0.01,
            min_points: 8,
            pixel_sigma: 0.15,
            max_sigma: 0.5,
            forward: false,
            last_reject: None,
        }
    }

    pub fn rejecting(&self) -> bool {
        self.rejector.is_some()
    }

    /// Geometry of the interval in C.
    pub fn geometry(&self, l: &Latched) -> Result<Geometry, CoreError> {
        let n = ground_normal_cam(&l.q_mid, &self.mount.r_cam_body);
        Ok(Geometry {
            plane: Plane::new(n.into_inner(), l.distance_m)?,
            omega_cam: self.mount.r_cam_body.transform_vector(&l.omega_body),
            lever_cam: self.mount.lever_cam(),
        })
    }

    /// The fix from this interval's tracks. With `rows` (rolling-shutter
    /// compensation) every feature's motion is taken over its own interval,
    /// from its row's time in the first frame to its row's time in the
    /// second, and the rotation over that interval (from the gyro
    /// history) replaces the interval's mean rate for it: SPEC section 4
    /// holds per feature, the solve then sees one common rate.
    /// The last solve's points: for each, its index in the track list and,
    /// with rejection on, whether the solve kept it.
    pub fn last_points(&self) -> (&[u16], Option<&[bool]>) {
        let inl = self.rejector.as_ref().map(|r| r.inliers()).filter(|m| m.len() >= self.motion_track.len());
        (&self.motion_track, inl.map(|m| &m[..self.motion_track.len()]))
    }

    pub fn fix(
        &mut self,
        tracks: &[Track],
        l: &Latched,
        rows: Option<(&RowTimes, &crate::state::InertialHistory)>,
    ) -> Result<OpticalFix, FixError> {
        let dt = (l.t1_us.saturating_sub(l.t0_us)) as f64 * 1e-6;
        if dt <= 0.0 {
            return Err(FixError::Core(CoreError::NonFinite { what: "frame interval" }));
        }
        let omega_cam = self.mount.r_cam_body.transform_vector(&l.omega_body);
        self.motions.clear();
        self.motion_track.clear();
        for (k, t) in tracks.iter().enumerate().filter(|(_, t)| t.status.is_tracked()) {
            if self.motions.len() == self.motions.capacity() {
                break;
            }
            let a = self.intrinsics.normalise(f64::from(t.prev[0]), f64::from(t.prev[1]));
            let b = self.intrinsics.normalise(f64::from(t.next[0]), f64::from(t.next[1]));
            // Central difference: position at the midpoint, where the mean
            // velocity and mean rate of the interval apply.
            let x: Vector2<f64> = (a + b) * 0.5;
            let xdot = match rows {
                None => (b - a) / dt,
                Some((r, hist)) => {
                    let t0 = r.camera.row_time(r.stamp0_us, f64::from(t.prev[1]), r.height);
                    let t1 = r.camera.row_time(r.stamp1_us, f64::from(t.next[1]), r.height);
                    let dt_i = (t1 - t0) * 1e-6;
                    if dt_i.is_nan() || dt_i <= 0.25 * dt {
                        continue;
                    }
                    let xd = (b - a) / dt_i;
                    // This feature's own rotation, expressed as a change of
                    // its flow so the common rate in the solve removes it.
                    let w_i = hist
                        .mean_gyro(t0.max(0.0) as u64, t1.max(0.0) as u64)
                        .map_or(omega_cam, |w| self.mount.r_cam_body.transform_vector(&w));
                    xd - (rotational_flow(x, &w_i) - rotational_flow(x, &omega_cam))
                }
            };
            self.motions.push(FeatureMotion { x, xdot });
            self.motion_track.push(k.min(usize::from(u16::MAX)) as u16);
        }
        let tracked = self.motions.len();
        let need = self.min_points.max(self.solve.min_points).max(3);
        if tracked < need {
            return Err(FixError::TooFewTracks { tracked, need });
        }
        let g = self.geometry(l)?;
        let sol = match (&mut self.rejector, l.v_cam_pred) {
            (Some(r), Some(pred)) if self.forward => {
                let (v, st) = r.solve_forward(&self.motions, &g, &pred)?;
                self.last_reject = Some(st);
                v
            }
            (Some(r), _) => {
                let prior = match (l.v_cam_pred, l.v_cam_pred_cov) {
                    (Some(v_cam), Some(cov)) => Some(Prior { v_cam, cov }),
                    _ => None,
                };
                let (v, st) = r.solve_with_prior(&self.motions, &g, prior.as_ref(), 0.2)?;
                self.last_reject = Some(st);
                v
            }
            (None, _) => solve_velocity(&self.motions, &g, &self.solve)?,
        };
        if sol.used < need {
            return Err(FixError::TooFewTracks { tracked: sol.used, need });
        }
        // The error model (SPEC section 5): noise on B per unit is
        // d * |xdot noise|, xdot from two positions of pixel_sigma each.
        let sigma_b = l.distance_m * self.pixel_sigma * std::f64::consts::SQRT_2 / (self.intrinsics.fx * dt);
        let geometry_var = sigma_b * sigma_b;
        let worst = sol.ata_inv.symmetric_eigenvalues().max().max(0.0);
        let predicted = (worst * geometry_var).sqrt();
        if predicted.is_nan() || predicted > self.max_sigma {
            return Err(FixError::Degenerate { sigma: predicted, limit: self.max_sigma });
        }
        // The residual's own scale, floored by the error model: a few points
        // that fit each other say little about the noise.
        let dof = (3 * sol.used).saturating_sub(3).max(1) as f64;
        let s2 = (sol.residual_norm * sol.residual_norm / dof).max(geometry_var);
        let cov_cam = sol.ata_inv * s2;
        // C -> body -> NED for the IMU velocity.
        let r_ned_cam = l.q_mid.to_rotation_matrix().into_inner()
            * self.mount.r_cam_body.inverse().to_rotation_matrix().into_inner();
        let v_imu = imu_velocity(&sol.v_cam, &g.omega_cam, &g.lever_cam);
        let v_ned = r_ned_cam * v_imu;
        let floor = Matrix3::identity() * (self.sigma_floor.powi(2) + (self.relative_sigma * v_ned.norm()).powi(2));
        let cov_ned = r_ned_cam * cov_cam * r_ned_cam.transpose() + floor;
        let sigma_worst = cov_ned.symmetric_eigenvalues().max().max(0.0).sqrt();
        if sigma_worst.is_nan() || sigma_worst > self.max_sigma {
            return Err(FixError::Uncertain { sigma: sigma_worst, limit: self.max_sigma });
        }
        let sigma = (cov_ned.trace() / 3.0).sqrt();
        let share = (sol.used as f64 / 30.0).min(1.0);
        let quality = (255.0 * share * (-sigma / 0.2).exp()).clamp(1.0, 255.0) as u8;
        Ok(OpticalFix {
            t_mid_us: l.t0_us + (l.t1_us - l.t0_us) / 2,
            v_ned,
            cov_ned,
            v_cam: sol.v_cam,
            used: sol.used,
            tracked,
            distance_m: l.distance_m,
            quality,
            ambiguous: self.last_reject.is_some_and(|s| s.ambiguous),
        })
    }

    /// [`FixSolver::predict`] for a rolling shutter that reads each row
    /// `rs_per_row` s after the one above (0: a global shutter). A point
    /// that moves down the image by dy rows is seen rs dy later in the next
    /// frame than where it was in this one, so its interval is longer
    /// (shorter moving up): dt' = dt + rs dy with dy = r dt' for an image
    /// speed of r rows/s, so dt' = dt / (1 - rs r). At 40 px a frame over a
    /// 480-row, 4.7 ms readout that is 7 % of the flow, past the fine
    /// levels' acceptance radius; at 200 px a frame in the binned mode a
    /// third. One fixed-point pass after the closed form takes up the
    /// curvature.
    pub fn predict_rolling(
        &self,
        p: [f32; 2],
        v_cam: &Vector3<f64>,
        g: &Geometry,
        dt: f64,
        rs_per_row: f64,
    ) -> [f32; 2] {
        let q = self.predict(p, v_cam, g, dt);
        if rs_per_row == 0.0 || dt <= 0.0 {
            return q;
        }
        let r = f64::from(q[1] - p[1]) / dt;
        let q = self.predict(p, v_cam, g, dt / (1.0 - rs_per_row * r).clamp(0.5, 2.0));
        let dt_row = (dt + rs_per_row * f64::from(q[1] - p[1])).clamp(0.5 * dt, 2.0 * dt);
        self.predict(p, v_cam, g, dt_row)
    }

    /// Predicted pixel position after `dt` for a point at pixel `p`, from the
    /// forward model [8.4] in Euler sub-steps of at most about 8 px (at
    /// least two, at most 32): the field changes along a long path (a
    /// tilted plane's depth, the perspective), and at 150 px a frame two
    /// steps were 4 % off.
    pub fn predict(&self, p: [f32; 2], v_cam: &Vector3<f64>, g: &Geometry, dt: f64) -> [f32; 2] {
        let mut x = self.intrinsics.normalise(f64::from(p[0]), f64::from(p[1]));
        let xd0 = flowvel_core::solve::image_motion(x, v_cam, &g.omega_cam, &g.plane);
        let px = xd0.norm() * dt.abs() * self.intrinsics.fx;
        let n = if px.is_finite() { (px / 8.0).ceil().clamp(2.0, 32.0) as usize } else { 2 };
        let h = dt / n as f64;
        for k in 0..n {
            let xd = if k == 0 { xd0 } else { flowvel_core::solve::image_motion(x, v_cam, &g.omega_cam, &g.plane) };
            x += xd * h;
        }
        let q = self.intrinsics.project(x);
        if q.x.is_finite() && q.y.is_finite() {
            [q.x as f32, q.y as f32]
        } else {
            p
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use flowvel_core::rng::Rng;
    use flowvel_core::solve::image_motion;
    use flowvel_vision::lk::LkStatus;

    /// The cropped IMX219 mode at 200 fps, 1 m over level ground.
    fn solver() -> FixSolver {
        let k = Intrinsics::pinhole(1357.0, 640, 480).unwrap();
        FixSolver::new(k, CameraMount::nadir(Vector3::zeros()), SolveConfig::default(), None, 200)
    }

    fn latched(dt_us: u64) -> Latched {
        Latched {
            t0_us: 1_000_000,
            t1_us: 1_000_000 + dt_us,
            q_mid: UnitQuaternion::identity(),
            omega_body: Vector3::zeros(),
            distance_m: 1.0,
            v_cam_pred: None,
            v_cam_pred_cov: None,
        }
    }

    /// Tracks of static ground points seen from a camera moving at `v_cam`,
    /// at the pixels `pts`, with 0.1 px of tracking noise.
    fn tracks(s: &FixSolver, pts: &[[f64; 2]], v_cam: Vector3<f64>, dt: f64) -> Vec<Track> {
        let plane = Plane::level(1.0).unwrap();
        let mut rng = Rng::new(7);
        pts.iter()
            .enumerate()
            .map(|(i, p)| {
                let x0 = s.intrinsics.normalise(p[0], p[1]);
                // Midpoint rule for the motion over the interval.
                let xm = x0 + image_motion(x0, &v_cam, &Vector3::zeros(), &plane) * (dt / 2.0);
                let x1 = x0 + image_motion(xm, &v_cam, &Vector3::zeros(), &plane) * dt;
                let q = s.intrinsics.project(x1);
                Track {
                    id: i as u64,
                    age: 3,
                    prev: [(p[0] + rng.gauss(0.1)) as f32, (p[1] + rng.gauss(0.1)) as f32],
                    next: [(q.x + rng.gauss(0.1)) as f32, (q.y + rng.gauss(0.1)) as f32],
                    status: LkStatus::Tracked,
                    error: 1.0,
                }
            })
            .collect()
    }

    #[test]
    fn bunched_points_are_no_fix() {
        // Twelve points in a 20 px blob in a corner: v_z is nearly
        // unobservable, and 0.1 px of noise moves it by metres per second.
        let mut s = solver();
        let v = Vector3::new(4.0, 1.0, 0.0);
        let blob: Vec<[f64; 2]> =
            (0..12).map(|i| [590.0 + (i % 4) as f64 * 6.0, 430.0 + (i / 4) as f64 * 8.0]).collect();
        let t = tracks(&s, &blob, v, 0.005);
        let r = s.fix(&t, &latched(5000), None);
        assert!(matches!(r, Err(FixError::Degenerate { .. })), "{r:?}");
        // The guard is what refuses it: without it the same tracks give a
        // velocity far off the truth.
        s.max_sigma = f64::INFINITY;
        let wild = s.fix(&t, &latched(5000), None).unwrap();
        assert!((wild.v_cam - v).norm() > 0.5, "without the guard: {}", wild.v_cam);
    }

    #[test]
    fn spread_points_give_an_accurate_fix() {
        let mut s = solver();
        let v = Vector3::new(4.0, 1.0, 0.3);
        let grid: Vec<[f64; 2]> =
            (0..40).map(|i| [40.0 + (i % 8) as f64 * 80.0, 40.0 + (i / 8) as f64 * 100.0]).collect();
        let fix = s.fix(&tracks(&s, &grid, v, 0.005), &latched(5000), None).unwrap();
        assert!((fix.v_cam - v).norm() < 0.1, "{}", fix.v_cam);
        // Its covariance is honest about the error (within 4 sigma per axis).
        for k in 0..3 {
            assert!((fix.v_cam[k] - v[k]).abs() < 4.0 * (fix.cov_ned[(k, k)]).sqrt() + 1e-9, "{fix:?}");
        }
    }

    #[test]
    fn too_few_points_are_no_fix() {
        let mut s = solver();
        let few: Vec<[f64; 2]> = (0..6).map(|i| [50.0 + i as f64 * 100.0, 100.0 + i as f64 * 50.0]).collect();
        let r = s.fix(&tracks(&s, &few, Vector3::new(1.0, 0.0, 0.0), 0.005), &latched(5000), None);
        assert!(matches!(r, Err(FixError::TooFewTracks { tracked: 6, need: 8 })), "{r:?}");
    }
}

#[cfg(test)]
mod rolling_shutter {
    use super::*;
    use crate::state::{InertialHistory, GRAVITY};
    use crate::CameraTiming;
    use flowvel_core::rng::Rng;
    use flowvel_msgs::{AttitudeSample, ImuSample, ImuSource};
    use flowvel_vision::lk::LkStatus;

    /// The binned IMX219 mode at 640x480: 23.25 ms of readout in a 33 ms frame.
    const READOUT_US: f64 = 23_250.0;
    const CAM: CameraTiming =
        CameraTiming { readout_us: READOUT_US, exposure_us: 1500.0, stamp_at_readout: true, per_row: true };

    fn history(omega: Vector3<f64>) -> InertialHistory {
        let mut h = InertialHistory::new();
        for k in 0..=400u64 {
            let t = k * 2500;
            h.push_attitude(&AttitudeSample { t_us: t, q_wxyz: [1.0, 0.0, 0.0, 0.0], rates_body: omega.into() });
            h.push_imu(&ImuSample {
                t_us: t,
                accel_body: [0.0, 0.0, -GRAVITY],
                gyro_body: omega.into(),
                source: ImuSource::RawImu,
            });
        }
        h
    }

    /// Where a ground point `p` (camera axes at t = 0, 1 m below) shows up
    /// in a rolling-shutter frame stamped `stamp`: the row it is read on
    /// depends on when, so iterate. The camera moves at `v` and turns at
    /// `w` (camera axes, true sign, small angles).
    fn observe(k: &Intrinsics, p: Vector3<f64>, v: Vector3<f64>, w: Vector3<f64>, stamp: u64) -> [f64; 2] {
        let mut row = 240.0;
        let mut px = [0.0; 2];
        for _ in 0..8 {
            let t = CAM.row_time(stamp, row, 480.0) * 1e-6;
            let r = nalgebra::Rotation3::from_scaled_axis(w * t);
            let x = r.inverse() * (p - v * t);
            let q = k.project(Vector2::new(x.x / x.z, x.y / x.z));
            px = [q.x, q.y];
            row = q.y;
        }
        px
    }

    fn tracks(v: Vector3<f64>, w: Vector3<f64>) -> (Vec<Track>, Intrinsics) {
        let k = Intrinsics::pinhole(530.0, 640, 480).unwrap();
        let mut rng = Rng::new(3);
        let mut out = Vec::new();
        for i in 0..60 {
            let u = 40.0 + (i % 10) as f64 * 62.0;
            let r = 30.0 + (i / 10) as f64 * 80.0;
            let x = k.normalise(u, r);
            let p = Vector3::new(x.x, x.y, 1.0);
            let a = observe(&k, p, v, w, 100_000);
            let b = observe(&k, p, v, w, 133_333);
            let mut n = |c: f64| (c + rng.gauss(0.05)) as f32;
            out.push(Track {
                id: i,
                age: 2,
                prev: [n(a[0]), n(a[1])],
                next: [n(b[0]), n(b[1])],
                status: LkStatus::Tracked,
                error: 1.0,
            });
        }
        (out, k)
    }

    fn solve(tr: &[Track], k: Intrinsics, w: Vector3<f64>, per_row: bool) -> Vector3<f64> {
        let mut s = FixSolver::new(k, CameraMount::nadir(Vector3::zeros()), SolveConfig::default(), None, 200);
        let h = history(CameraMount::nadir(Vector3::zeros()).r_cam_body.inverse_transform_vector(&w));
        let t0 = CAM.frame_time(100_000, 480.0);
        let t1 = CAM.frame_time(133_333, 480.0);
        let l = Latched {
            t0_us: t0,
            t1_us: t1,
            q_mid: UnitQuaternion::identity(),
            omega_body: CameraMount::nadir(Vector3::zeros()).r_cam_body.inverse_transform_vector(&w),
            distance_m: 1.0,
            v_cam_pred: None,
            v_cam_pred_cov: None,
        };
        let rows = RowTimes { camera: CAM, stamp0_us: 100_000, stamp1_us: 133_333, height: 480.0 };
        let r = if per_row { Some((&rows, &h)) } else { None };
        s.fix(tr, &l, r).unwrap().v_cam
    }

    #[test]
    fn a_pure_translation_under_a_long_readout() {
        // 4 m/s forward (image up: -y in the camera) at 1 m: 70 px per frame.
        let v = Vector3::new(1.0, -4.0, 0.0);
        let (tr, k) = tracks(v, Vector3::zeros());
        let with = solve(&tr, k, Vector3::zeros(), true);
        let without = solve(&tr, k, Vector3::zeros(), false);
        assert!((with - v).norm() < 0.01, "compensated: {with}");
        assert!((without - v).norm() > 0.1, "uncompensated: {without}");
    }

    #[test]
    fn a_pure_rotation_under_a_long_readout() {
        // 1.5 rad/s about the camera's x and 1 rad/s about its optical axis,
        // the camera at rest: no velocity.
        let w = Vector3::new(1.5, 0.0, 1.0);
        let (tr, k) = tracks(Vector3::zeros(), w);
        let with = solve(&tr, k, w, true);
        let without = solve(&tr, k, w, false);
        assert!(with.norm() < 0.01, "compensated: {with}");
        assert!(without.norm() > 0.05, "uncompensated: {without}");
    }
}
