//! One optical fix from two frames: tracks to normalised motions at the
//! interval's midpoint, rejection or plain solve, rotation into NED.

use flowvel_core::frames::{ground_normal_cam, imu_velocity};
use flowvel_core::{
    solve_velocity, CameraMount, CoreError, FeatureMotion, Geometry, Intrinsics, Plane, RejectConfig, RejectStats,
    Rejector, SolveConfig,
};
use flowvel_vision::features::Track;
use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};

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
}

/// Why there was no fix.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FixError {
    #[error("only {tracked} tracks, need {need}")]
    TooFewTracks { tracked: usize, need: usize },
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
}

/// Workspace of the per-frame solve, sized at start.
#[derive(Debug)]
pub struct FixSolver {
    pub intrinsics: Intrinsics,
    pub mount: CameraMount,
    pub solve: SolveConfig,
    rejector: Option<Rejector>,
    motions: Vec<FeatureMotion>,
    /// Floor of the velocity standard deviation per axis (m/s): the
    /// residual-based covariance knows nothing of height or gyro errors.
    pub sigma_floor: f64,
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
            sigma_floor: 0.02,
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

    /// The fix from this interval's tracks.
    pub fn fix(&mut self, tracks: &[Track], l: &Latched) -> Result<OpticalFix, FixError> {
        let dt = (l.t1_us.saturating_sub(l.t0_us)) as f64 * 1e-6;
        if dt <= 0.0 {
            return Err(FixError::Core(CoreError::NonFinite { what: "frame interval" }));
        }
        self.motions.clear();
        for t in tracks.iter().filter(|t| t.status.is_tracked()) {
            if self.motions.len() == self.motions.capacity() {
                break;
            }
            let a = self.intrinsics.normalise(f64::from(t.prev[0]), f64::from(t.prev[1]));
            let b = self.intrinsics.normalise(f64::from(t.next[0]), f64::from(t.next[1]));
            // Central difference: position at the midpoint, where the mean
            // velocity and mean rate of the interval apply.
            let x: Vector2<f64> = (a + b) * 0.5;
            let xdot = (b - a) / dt;
            self.motions.push(FeatureMotion { x, xdot });
        }
        let tracked = self.motions.len();
        let need = self.solve.min_points.max(3);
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
                let (v, st) = r.solve_backward(&self.motions, &g)?;
                self.last_reject = Some(st);
                v
            }
            (None, _) => solve_velocity(&self.motions, &g, &self.solve)?,
        };
        // C -> body -> NED for the IMU velocity.
        let r_ned_cam = l.q_mid.to_rotation_matrix().into_inner()
            * self.mount.r_cam_body.inverse().to_rotation_matrix().into_inner();
        let v_imu = imu_velocity(&sol.v_cam, &g.omega_cam, &g.lever_cam);
        let v_ned = r_ned_cam * v_imu;
        let floor = Matrix3::identity() * self.sigma_floor.powi(2);
        let cov_ned = r_ned_cam * sol.cov * r_ned_cam.transpose() + floor;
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
        })
    }

    /// Predicted pixel position after `dt` for a point at pixel `p`, from the
    /// forward model [8.4] (two Euler sub-steps).
    pub fn predict(&self, p: [f32; 2], v_cam: &Vector3<f64>, g: &Geometry, dt: f64) -> [f32; 2] {
        let mut x = self.intrinsics.normalise(f64::from(p[0]), f64::from(p[1]));
        let h = dt / 2.0;
        for _ in 0..2 {
            let xd = flowvel_core::solve::image_motion(x, v_cam, &g.omega_cam, &g.plane);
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
