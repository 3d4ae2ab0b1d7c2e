//! Mount calibration (SPEC section 11, [4.6]-[4.8]): the camera's rotation
//! relative to the body (`R_cb`) and the lever arm T1 (camera origin
//! relative to the IMU, body axes) from a stretch of flight or hand-turning
//! with rotations over textured ground. Natural ground features replace the
//! thesis's ArUco marker: the ground plane's distance and normal come from
//! the sonar and the attitude, as in the velocity solve (SPEC section 4).
//!
//! Conventions as in [`flowvel_core::frames`]: camera C = (x right, y down,
//! z optical axis), body FRD, `v_c`, `omega_c` the camera's own velocities
//! (true sign); the source's `v = -v_c`, `w = -omega_c` appear only inside
//! the motion field.
//!
//! Two stages, both plain least squares over the whole recording:
//!
//! 1. **Rotation.** Per frame the motion field of SPEC section 3 [8.4],
//!    `xdot = (v - v_z x)(n^T x)/d + w^ x - (e_z^T (w^ x)) x`, is linear in
//!    `v` and `w` for the known plane, so each frame gives a visual rotation
//!    rate `omega_vis` (in C) with its covariance. The gyro's rate `g` (body)
//!    relates to it by `omega_vis = R_cb (g - b)` (`b` the gyro bias). With
//!    `R_cb = exp(delta^) R0` around the configured `R0`, linearised:
//!    `omega_vis - R0 g = -(R0 g)^ delta - R0 b`, weighted by the frames'
//!    covariances; three Gauss-Newton rounds. The rotation about an axis is
//!    seen only while the rate has components across it: it needs rotation
//!    about at least two axes.
//! 2. **Lever arm** [4.6]-[4.8]. With the rotation known, each frame's
//!    velocity solve [3.16]-[3.18] gives the camera's velocity, in body axes
//!    `v_cam = v_imu + omega x T1` ([3.19] read backwards). The IMU's
//!    velocity is not measured but the accelerometer's integral is: in NED
//!    `v_imu(t) = c_w + v_int(t) + a (t - t_w)`, an unknown constant `c_w`
//!    per window of about a second and one unknown drift `a` (accelerometer
//!    bias), so `[omega_i^] T1 + R_i^T (c_w + a (t_i - t_w)) = v_cam,i -
//!    R_i^T v_int,i`, solved for T1, `a` and every `c_w` together. T1 along
//!    an axis appears only through rotation about the other two axes (x:
//!    pitch or yaw; y: roll or yaw; z: roll or pitch); an axis whose
//!    uncertainty stays above the limit is reported as not observable and
//!    keeps its configured value.
//!
//! Uncertainties are the least-squares covariances scaled by the residuals
//! (`s^2 (A^T W A)^-1`, SPEC section 5).

use embedded_hal::i2c::I2c;
use flowvel_core::frames::{ground_normal_cam, skew};
use flowvel_core::{solve_velocity, CameraMount, FeatureMotion, Geometry, Plane, SolveConfig};
use flowvel_mavlink::Transport;
use flowvel_msgs::{Clock, Micros};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix6, UnitQuaternion, Vector2, Vector3, Vector6};
use serde::Serialize;

use crate::{FrameOutcome, Runtime};

/// What the calibration needs from one processed frame pair, in the
/// configured camera's own frame (the image defines C; only `R_cb` is in
/// question).
#[derive(Debug, Clone, PartialEq)]
pub struct MountObs {
    /// The interval's frame times (middle rows), µs.
    pub t0_us: Micros,
    pub t1_us: Micros,
    /// Tracked points, normalised coordinates at the interval's midpoint and
    /// their rate over the common interval: each point's own row timing
    /// (rolling shutter) is folded in as the loop does, its own interval and
    /// the gyro's rotation difference to the common interval removed.
    pub points: Vec<FeatureMotion>,
    /// Mean gyro rate over the interval, body, rad/s.
    pub gyro_body: Vector3<f64>,
    /// Attitude (body -> NED) at the midpoint.
    pub q_ned_body: UnitQuaternion<f64>,
    /// The loop's camera-to-ground distance at the midpoint, m.
    pub distance_m: f64,
    /// The accelerometer's free-running NED velocity integral at the
    /// midpoint (only differences mean anything), m/s.
    pub v_int_ned: Vector3<f64>,
}

impl MountObs {
    /// Midpoint of the interval, µs.
    pub fn t_mid_us(&self) -> Micros {
        self.t0_us + (self.t1_us.saturating_sub(self.t0_us)) / 2
    }
}

/// The image motion of a point at `x` from the camera's own rotation
/// `omega_cam` (true sign) alone: the rotation part of [8.4].
fn rotational_flow(x: &Vector2<f64>, omega_cam: &Vector3<f64>) -> Vector2<f64> {
    let xr = Vector3::new(x.x, x.y, 1.0);
    let wx = (-omega_cam).cross(&xr);
    Vector2::new(wx.x - xr.x * wx.z, wx.y - xr.y * wx.z)
}

/// Fewest points for a frame to count.
const MIN_POINTS: usize = 12;

/// The observation of the frame the loop just processed: call after every
/// [`Runtime::step`] with what it returned. Only frames that gave a fix are
/// used (their tracks, interval, height and inputs are all valid); `None`
/// otherwise.
pub fn observe<C: Clock, T: Transport, I: I2c>(
    rt: &Runtime<C, T, I>,
    outcome: Option<&FrameOutcome>,
) -> Option<MountObs> {
    let Some(FrameOutcome::Fix { fix, .. }) = outcome else {
        return None;
    };
    let cfg = rt.config();
    // After the step the newest frame is the previous one of the feature set.
    let t1 = rt.features().previous_time()?;
    let t_mid = fix.t_mid_us;
    if t1 <= t_mid {
        return None;
    }
    let t0 = t_mid.checked_sub(t1 - t_mid)?;
    let hist = rt.history();
    let gyro = hist.mean_gyro(t0, t1)?;
    let q = hist.attitude_at(t_mid)?;
    let v_int = hist.v_int_at(t_mid)?;
    let dt = (t1 - t0) as f64 * 1e-6;
    let k = &cfg.intrinsics;
    let h = f64::from(k.height).max(1.0);
    let readout = cfg.camera.readout_us;
    let omega_cam = cfg.mount.r_cam_body.transform_vector(&gyro);
    let mut points = Vec::with_capacity(rt.features().tracks().len());
    for t in rt.features().tracks().iter().filter(|t| t.status.is_tracked()) {
        let a = k.normalise(f64::from(t.prev[0]), f64::from(t.prev[1]));
        let b = k.normalise(f64::from(t.next[0]), f64::from(t.next[1]));
        let x = (a + b) * 0.5;
        let xdot = if readout > 0.0 {
            // Row times relative to the frames' middle rows (CameraTiming::row_time).
            let row = |r: f32| readout * ((f64::from(r) / h).clamp(0.0, 1.0) - 0.5);
            let ta = t0 as f64 + row(t.prev[1]);
            let tb = t1 as f64 + row(t.next[1]);
            let dt_i = (tb - ta) * 1e-6;
            if dt_i.is_nan() || dt_i <= 0.25 * dt {
                continue;
            }
            let w_i = hist
                .mean_gyro(ta.max(0.0) as Micros, tb.max(0.0) as Micros)
                .map_or(omega_cam, |w| cfg.mount.r_cam_body.transform_vector(&w));
            (b - a) / dt_i - (rotational_flow(&x, &w_i) - rotational_flow(&x, &omega_cam))
        } else {
            (b - a) / dt
        };
        let p = FeatureMotion { x, xdot };
        if p.is_finite() {
            points.push(p);
        }
    }
    (points.len() >= MIN_POINTS && fix.distance_m > 0.0).then_some(MountObs {
        t0_us: t0,
        t1_us: t1,
        points,
        gyro_body: gyro,
        q_ned_body: q,
        distance_m: fix.distance_m,
        v_int_ned: v_int,
    })
}

/// Limits of the calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalConfig {
    /// An axis counts as turned about when its body rate's RMS reaches this, deg/s.
    pub min_rate_rms_deg_s: f64,
    /// Largest accepted standard deviation of the rotation, per axis, deg.
    pub max_rotation_sigma_deg: f64,
    /// Largest standard deviation of a T1 component for it to count as observed, m.
    pub max_lever_sigma_m: f64,
    /// Length of the windows over which the IMU's velocity offset is one unknown, s.
    pub window_s: f64,
    /// Every this many windows share one unknown drift (slope) of the IMU
    /// velocity model: 1 = a constant and a slope per window.
    pub drift_windows: usize,
    /// Model the IMU's velocity within a window with the accelerometer's
    /// integral (plus the window's constant and slope) instead of a constant
    /// and a slope alone. Off by default: in the HIL the integral carries an
    /// error that follows the body rate (worth about 8 mm of T1, the same
    /// for any mount), while the rocking in the hover leaves the IMU's own
    /// velocity smooth within a second. On for recordings with fast
    /// translation (a hand moving the drone about).
    pub use_accel: bool,
    /// Fewest frames with a visual rate.
    pub min_frames: usize,
    /// Floor of a frame's visual-rate standard deviation, rad/s, and of its
    /// velocity's, m/s (model errors the residuals do not show).
    pub rate_floor: f64,
    pub velocity_floor: f64,
}

impl Default for CalConfig {
    fn default() -> Self {
        Self {
            min_rate_rms_deg_s: 5.0,
            max_rotation_sigma_deg: 0.1,
            max_lever_sigma_m: 0.003,
            window_s: 1.0,
            drift_windows: 1,
            use_accel: false,
            min_frames: 60,
            rate_floor: 0.002,
            velocity_floor: 0.005,
        }
    }
}

/// How much the recording turned.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Excitation {
    /// RMS body rate per axis (roll, pitch, yaw), deg/s.
    pub rate_rms_deg_s: [f64; 3],
    /// Rotation swept per axis, the integral of |rate|, deg.
    pub swept_deg: [f64; 3],
    /// Frames with observations and the time they span, s.
    pub frames: usize,
    pub duration_s: f64,
}

/// The calibrated mount with its uncertainties.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MountCalibration {
    /// The calibrated mount (T1 components that were not observable keep the configured value).
    #[serde(skip)]
    pub mount: CameraMount,
    /// The camera's rotation away from the nominal nadir mount, [roll,
    /// pitch, yaw] about body axes, deg (`CameraMount::nadir_rotated`).
    pub rotation_deg: [f64; 3],
    /// Standard deviations of the rotation about body x, y, z, deg.
    pub rotation_sigma_deg: [f64; 3],
    /// T1, body FRD, m.
    pub lever_m: [f64; 3],
    pub lever_sigma_m: [f64; 3],
    /// Whether each T1 component was determined (else: the configured value).
    pub lever_observed: [bool; 3],
    /// The gyro bias fitted alongside the rotation, body, rad/s.
    pub gyro_bias: [f64; 3],
    /// RMS residual of the rotation fit, deg/s, and of the lever-arm fit, m/s.
    pub rate_residual_deg_s: f64,
    pub velocity_residual_m_s: f64,
    /// Frames that entered the rotation and the lever-arm fits.
    pub frames_rotation: usize,
    pub frames_lever: usize,
    pub excitation: Excitation,
}

/// Why no calibration came out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalError {
    #[error("only {frames} frames with usable tracks, need {need}: fly longer over textured ground")]
    TooFewFrames { frames: usize, need: usize },
    #[error("not enough rotation to calibrate the mount: {0}")]
    NotEnoughRotation(String),
    #[error("the calibration's least squares failed: {0}")]
    Numerical(&'static str),
}

const AXES: [&str; 3] = ["roll", "pitch", "yaw"];

/// The excitation of a recording: RMS body rate and swept rotation per axis.
pub fn excitation(obs: &[MountObs]) -> Excitation {
    let mut sq = [0.0; 3];
    let mut swept = [0.0; 3];
    let mut time = 0.0;
    for o in obs {
        let dt = o.t1_us.saturating_sub(o.t0_us) as f64 * 1e-6;
        for k in 0..3 {
            sq[k] += o.gyro_body[k].powi(2) * dt;
            swept[k] += o.gyro_body[k].abs().to_degrees() * dt;
        }
        time += dt;
    }
    let span = match (obs.first(), obs.last()) {
        (Some(a), Some(b)) => b.t1_us.saturating_sub(a.t0_us) as f64 * 1e-6,
        _ => 0.0,
    };
    Excitation {
        rate_rms_deg_s: sq.map(|s| (s / f64::max(time, 1e-9)).sqrt().to_degrees()),
        swept_deg: swept,
        frames: obs.len(),
        duration_s: span,
    }
}

/// The camera's own rotation rate (C, true sign) and velocity from one
/// frame's motion field [8.4] with both free, for the plane of normal `n`
/// (C) at distance `d`: `(omega_cam, cov(omega_cam))`. One round of
/// trimming drops points whose residual exceeds 4x the median.
pub fn visual_rate(points: &[FeatureMotion], n: &Vector3<f64>, d: f64) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    if points.len() < MIN_POINTS || d.is_nan() || d <= 0.0 {
        return None;
    }
    // Columns: v_src (3), w_src (3); rows: the two image axes per point.
    let row = |p: &FeatureMotion| -> Option<[[f64; 7]; 2]> {
        let (x, y) = (p.x.x, p.x.y);
        let rho = (n.x * x + n.y * y + n.z) / d;
        if rho.is_nan() || rho <= 1e-3 {
            return None;
        }
        // The rotation part, column by column (source convention w).
        let r: [Vector2<f64>; 3] = [0, 1, 2].map(|k| rotational_flow(&p.x, &(-Vector3::ith(k, 1.0))));
        Some([
            [rho, 0.0, -x * rho, r[0].x, r[1].x, r[2].x, p.xdot.x],
            [0.0, rho, -y * rho, r[0].y, r[1].y, r[2].y, p.xdot.y],
        ])
    };
    let rows: Vec<[[f64; 7]; 2]> = points.iter().filter_map(row).collect();
    let solve = |keep: &[bool]| -> Option<(Vector6<f64>, Matrix6<f64>, Vec<f64>)> {
        let m = keep.iter().filter(|k| **k).count();
        if m < MIN_POINTS {
            return None;
        }
        let mut a = DMatrix::<f64>::zeros(2 * m, 6);
        let mut b = DVector::<f64>::zeros(2 * m);
        for (i, (r, _)) in rows.iter().zip(keep).filter(|(_, k)| **k).enumerate() {
            for (j, rr) in r.iter().enumerate() {
                for c in 0..6 {
                    a[(2 * i + j, c)] = rr[c];
                }
                b[2 * i + j] = rr[6];
            }
        }
        let svd = a.clone().svd(true, true);
        let sol = svd.solve(&b, 1e-12).ok()?;
        let res = &b - &a * &sol;
        let per_point: Vec<f64> = rows
            .iter()
            .map(|r| {
                let e = |rr: &[f64; 7]| rr[6] - (0..6).map(|c| rr[c] * sol[c]).sum::<f64>();
                (e(&r[0]).powi(2) + e(&r[1]).powi(2)).sqrt()
            })
            .collect();
        let s2 = res.norm_squared() / (2 * m).saturating_sub(6).max(1) as f64;
        let ata = a.transpose() * &a;
        let inv = ata.try_inverse()?;
        let cov = Matrix6::from_fn(|r, c| inv[(r, c)] * s2);
        Some((Vector6::from_fn(|r, _| sol[r]), cov, per_point))
    };
    let all = vec![true; rows.len()];
    let (_, _, resid) = solve(&all)?;
    let mut sorted = resid.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    let keep: Vec<bool> = resid.iter().map(|r| *r <= 4.0 * median + 1e-12).collect();
    let (sol, cov, _) = solve(&keep)?;
    let omega = -Vector3::new(sol[3], sol[4], sol[5]);
    let c = cov.fixed_view::<3, 3>(3, 3).into_owned();
    (omega.iter().all(|x| x.is_finite()) && c.iter().all(|x| x.is_finite())).then_some((omega, c))
}

/// The velocity solve [3.16]-[3.18] for one frame with one round of
/// trimming: points whose residual `|(n^T x) x^ v - d x^ (xdot - w^ x)|`
/// exceeds 4x the median are left out and the solve repeated (tracks that
/// slipped bias a plain least squares; the loop's own rejection is not
/// reachable from here).
pub fn trimmed_velocity(points: &[FeatureMotion], g: &Geometry) -> Option<flowvel_core::OpticalVelocity> {
    let cfg = SolveConfig::default();
    let first = solve_velocity(points, g, &cfg).ok()?;
    let n = g.plane.normal.into_inner();
    let d = g.plane.distance;
    let (v_src, w_src) = (-first.v_cam, -g.omega_cam);
    let resid: Vec<f64> = points
        .iter()
        .map(|p| {
            let x = p.ray();
            let c = Vector3::new(p.xdot.x, p.xdot.y, 0.0) - w_src.cross(&x);
            (x.cross(&v_src) * n.dot(&x) - x.cross(&c) * d).norm()
        })
        .collect();
    let mut sorted: Vec<f64> = resid.iter().copied().filter(|r| r.is_finite()).collect();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied()?;
    let mask: Vec<bool> = resid.iter().map(|r| *r <= 4.0 * median + 1e-12).collect();
    flowvel_core::solve_velocity_masked(points, Some(&mask), g, &cfg).ok()
}

/// Small rotation vector to a rotation.
fn exp(delta: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*delta)
}

/// What the rotation stage found.
struct RotationFit {
    r_cam_body: UnitQuaternion<f64>,
    gyro_bias: Vector3<f64>,
    /// Covariance of the small rotation in C, rad^2.
    cov: Matrix3<f64>,
    /// RMS residual, rad/s.
    rms: f64,
    frames: usize,
}

/// Stage 1: `R_cb` and the gyro bias from the visual rates against the gyro's.
fn fit_rotation(obs: &[MountObs], r0: &UnitQuaternion<f64>, cfg: &CalConfig) -> Result<RotationFit, CalError> {
    let mut r = *r0;
    let mut bias = Vector3::zeros();
    let mut cov = Matrix3::identity();
    let mut rms = 0.0;
    let mut used = 0;
    for round in 0..2 {
        // The plane normal depends on R_cb: the rates again with the better one.
        let rates: Vec<(Vector3<f64>, Matrix3<f64>, Vector3<f64>)> = obs
            .iter()
            .filter_map(|o| {
                let n = ground_normal_cam(&o.q_ned_body, &r).into_inner();
                let (w, c) = visual_rate(&o.points, &n, o.distance_m)?;
                Some((w, c, o.gyro_body))
            })
            .collect();
        used = rates.len();
        if used < cfg.min_frames {
            return Err(CalError::TooFewFrames { frames: used, need: cfg.min_frames });
        }
        let floor = Matrix3::identity() * cfg.rate_floor.powi(2);
        let weights: Vec<Matrix3<f64>> =
            rates.iter().map(|(_, c, _)| (c + floor).try_inverse().unwrap_or(Matrix3::zeros())).collect();
        for _ in 0..3 {
            let mut nn = Matrix6::zeros();
            let mut rhs = Vector6::zeros();
            for ((w, _, g), wt) in rates.iter().zip(&weights) {
                let rg = r.transform_vector(g);
                let res = w - rg;
                let mut j = nalgebra::Matrix3x6::zeros();
                j.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&rg)));
                j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-r.to_rotation_matrix().into_inner()));
                nn += j.transpose() * wt * j;
                rhs += j.transpose() * wt * res;
            }
            let inv = nn.try_inverse().ok_or(CalError::Numerical("rotation normal equations singular"))?;
            let x = inv * rhs;
            let delta = Vector3::new(x[0], x[1], x[2]);
            bias = Vector3::new(x[3], x[4], x[5]);
            r = exp(&delta) * r;
            // Residuals at the new estimate give the scale of the covariance.
            let mut chi2 = 0.0;
            let mut sq = 0.0;
            let mut series = DVector::<f64>::zeros(3 * used);
            for (i, ((w, _, g), wt)) in rates.iter().zip(&weights).enumerate() {
                let e = w - r.transform_vector(&(g - bias));
                chi2 += (e.transpose() * wt * e)[0];
                sq += e.norm_squared();
                series.fixed_rows_mut::<3>(3 * i).copy_from(&e);
            }
            let dof = (3 * used).saturating_sub(6).max(1) as f64;
            let full = inv * (chi2 / dof * inflation(&series, |_| 0));
            cov = full.fixed_view::<3, 3>(0, 0).into_owned();
            rms = (sq / (3 * used) as f64).sqrt();
            if round == 1 && delta.norm() < 1e-9 {
                break;
            }
        }
    }
    Ok(RotationFit { r_cam_body: r, gyro_bias: bias, cov, rms, frames: used })
}

/// Stage 2: T1 from the velocities with the rotation known. `fixed[k]`:
/// component k held at `nominal[k]`. Returns (T1, sigma per axis (0 where
/// fixed), residual RMS, frames used).
fn fit_lever(
    obs: &[MountObs],
    r: &UnitQuaternion<f64>,
    bias: &Vector3<f64>,
    nominal: &Vector3<f64>,
    fixed: [bool; 3],
    cfg: &CalConfig,
) -> Result<(Vector3<f64>, [f64; 3], f64, usize), CalError> {
    struct Row {
        t: f64,
        win: usize,
        q: UnitQuaternion<f64>,
        omega: Vector3<f64>,
        v_body: Vector3<f64>,
        v_int: Vector3<f64>,
        weight: f64,
    }
    let mut rows = Vec::with_capacity(obs.len());
    let mut win = 0usize;
    let mut win_start: Option<f64> = None;
    let mut last_t: Option<f64> = None;
    for o in obs {
        let t = o.t_mid_us() as f64 * 1e-6;
        let omega = o.gyro_body - bias;
        let n = ground_normal_cam(&o.q_ned_body, r).into_inner();
        let Ok(plane) = Plane::new(n, o.distance_m) else { continue };
        let g = Geometry { plane, omega_cam: r.transform_vector(&omega), lever_cam: Vector3::zeros() };
        let Some(sol) = trimmed_velocity(&o.points, &g) else { continue };
        let dof = (3 * sol.used).saturating_sub(3).max(1) as f64;
        let var = (sol.ata_inv * (sol.residual_norm.powi(2) / dof)).trace() / 3.0;
        let v_body = r.inverse_transform_vector(&sol.v_cam);
        if !(v_body.iter().all(|x| x.is_finite()) && var.is_finite()) {
            continue;
        }
        let new_win = match (win_start, last_t) {
            (Some(s), Some(l)) => t - s >= cfg.window_s || t - l > 0.2,
            _ => true,
        };
        if new_win {
            if win_start.is_some() {
                win += 1;
            }
            win_start = Some(t);
        }
        last_t = Some(t);
        rows.push(Row {
            t,
            win,
            q: o.q_ned_body,
            omega,
            v_body,
            v_int: if cfg.use_accel { o.v_int_ned } else { Vector3::zeros() },
            weight: 1.0 / (var + cfg.velocity_floor.powi(2)).sqrt(),
        });
    }
    let wins = win + 1;
    // Window centres, and windows with too few frames left out.
    let mut count = vec![0usize; wins];
    let mut centre = vec![0.0; wins];
    for r in &rows {
        count[r.win] += 1;
        centre[r.win] += r.t;
    }
    for (c, n) in centre.iter_mut().zip(&count) {
        *c /= (*n).max(1) as f64;
    }
    let live: Vec<usize> = {
        let mut k = 0;
        count
            .iter()
            .map(|&n| {
                if n >= 5 {
                    k += 1;
                    k - 1
                } else {
                    usize::MAX
                }
            })
            .collect()
    };
    let n_live = live.iter().filter(|&&x| x != usize::MAX).count();
    let free: Vec<usize> = (0..3).filter(|k| !fixed[*k]).collect();
    let per = cfg.drift_windows.max(1);
    let n_drift = n_live.div_ceil(per).max(1);
    let c_win = free.len() + 3 * n_drift;
    let cols = c_win + 3 * n_live;
    let used: Vec<&Row> = rows.iter().filter(|r| live[r.win] != usize::MAX).collect();
    if used.len() < cfg.min_frames || 3 * used.len() <= cols {
        return Err(CalError::TooFewFrames { frames: used.len(), need: cfg.min_frames });
    }
    let mut a = DMatrix::<f64>::zeros(3 * used.len(), cols);
    let mut b = DVector::<f64>::zeros(3 * used.len());
    for (i, r) in used.iter().enumerate() {
        let w = r.weight;
        let sk = skew(&r.omega);
        let rt = r.q.inverse().to_rotation_matrix().into_inner();
        // The fixed components' part goes to the right-hand side.
        let mut fixed_part = Vector3::zeros();
        for k in 0..3 {
            if fixed[k] {
                fixed_part += sk.column(k) * nominal[k];
            }
        }
        let rhs = r.v_body - rt * r.v_int - fixed_part;
        let c0 = c_win + 3 * live[r.win];
        let cd = free.len() + 3 * (live[r.win] / per);
        for j in 0..3 {
            for (c, &k) in free.iter().enumerate() {
                a[(3 * i + j, c)] = w * sk[(j, k)];
            }
            for k in 0..3 {
                a[(3 * i + j, cd + k)] = w * rt[(j, k)] * (r.t - centre[r.win]);
                a[(3 * i + j, c0 + k)] = w * rt[(j, k)];
            }
            b[3 * i + j] = w * rhs[j];
        }
    }
    let ata = a.transpose() * &a;
    let inv = ata.try_inverse().ok_or(CalError::Numerical("lever-arm normal equations singular"))?;
    let x = &inv * (a.transpose() * &b);
    let res = &b - &a * &x;
    let dof = (3 * used.len()).saturating_sub(cols).max(1) as f64;
    let s2 = res.norm_squared() / dof * inflation(&res, |i| used[i / 3].win);
    let mut lever = *nominal;
    let mut sigma = [0.0; 3];
    for (c, &k) in free.iter().enumerate() {
        lever[k] = x[c];
        sigma[k] = (inv[(c, c)] * s2).max(0.0).sqrt();
    }
    // The residual in m/s, without the weights.
    let mut sq = 0.0;
    for (i, r) in used.iter().enumerate() {
        for j in 0..3 {
            sq += (res[3 * i + j] / r.weight).powi(2);
        }
    }
    let rms = (sq / (3 * used.len()) as f64).sqrt();
    Ok((lever, sigma, rms, used.len()))
}

/// The variance inflation for residuals correlated from frame to frame
/// (neighbouring frames share tracks): `(1 + rho) / (1 - rho)` with `rho`
/// the lag-one autocorrelation of each residual component within a window
/// (`group(row)`), the effective-sample-size correction; at least 1.
fn inflation(res: &DVector<f64>, group: impl Fn(usize) -> usize) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for i in 0..res.len() {
        den += res[i] * res[i];
        if i + 3 < res.len() && group(i) == group(i + 3) {
            num += res[i] * res[i + 3];
        }
    }
    let rho = if den > 0.0 { (num / den).clamp(0.0, 0.95) } else { 0.0 };
    (1.0 + rho) / (1.0 - rho)
}

/// Which rotations make T1 along axis `k` visible.
fn lever_needs(k: usize) -> &'static str {
    ["pitch or yaw", "roll or yaw", "roll or pitch"][k]
}

fn excitation_text(e: &Excitation) -> String {
    format!(
        "body rate RMS roll {:.1}, pitch {:.1}, yaw {:.1} deg/s over {:.1} s ({} frames)",
        e.rate_rms_deg_s[0], e.rate_rms_deg_s[1], e.rate_rms_deg_s[2], e.duration_s, e.frames
    )
}

/// Calibrates the mount from a recording's observations against the
/// configured `nominal` mount (SPEC section 11, [4.6]-[4.8], and the
/// rotation from the visual against the gyro's rate). Refuses, naming the
/// axes, when the recording turned too little for the rotation or for any
/// T1 component.
pub fn calibrate(obs: &[MountObs], nominal: &CameraMount, cfg: &CalConfig) -> Result<MountCalibration, CalError> {
    let ex = excitation(obs);
    if obs.len() < cfg.min_frames {
        return Err(CalError::TooFewFrames { frames: obs.len(), need: cfg.min_frames });
    }
    let turned: Vec<bool> = ex.rate_rms_deg_s.iter().map(|r| *r >= cfg.min_rate_rms_deg_s).collect();
    let lacking: Vec<&str> = (0..3).filter(|k| !turned[*k]).map(|k| AXES[k]).collect();
    if turned.iter().filter(|t| **t).count() < 2 {
        return Err(CalError::NotEnoughRotation(format!(
            "{}; the rotation needs turns about at least two axes of >= {} deg/s RMS (missing: {}); \
             turn the drone by hand or rock it in the hover, +-20-30 deg/s about roll, pitch and yaw",
            excitation_text(&ex),
            cfg.min_rate_rms_deg_s,
            lacking.join(", ")
        )));
    }
    let RotationFit { r_cam_body: r, gyro_bias: bias, cov: cov_c, rms: rate_rms, frames: frames_rotation } =
        fit_rotation(obs, &nominal.r_cam_body, cfg)?;
    // The small rotation delta_c (C axes) in body axes: exp(delta_c^) R =
    // R exp((R^T delta_c)^), so cov_b = R^T cov_c R (its sign, the camera's
    // rotation in body being the inverse, does not change the sigmas).
    let rb = r.inverse().to_rotation_matrix().into_inner();
    let cov_b = rb * cov_c * rb.transpose();
    let rot_sigma = [0, 1, 2].map(|k| cov_b[(k, k)].max(0.0).sqrt().to_degrees());
    if let Some(k) = (0..3).find(|k| rot_sigma[*k].is_nan() || rot_sigma[*k] > cfg.max_rotation_sigma_deg) {
        return Err(CalError::NotEnoughRotation(format!(
            "the camera's rotation about body {} is uncertain to {:.2} deg (limit {}); {}; turn more about the other axes",
            AXES[k],
            rot_sigma[k],
            cfg.max_rotation_sigma_deg,
            excitation_text(&ex)
        )));
    }
    let mut fixed = [false; 3];
    let (mut lever, mut sigma, mut v_rms, mut frames_lever) =
        fit_lever(obs, &r, &bias, &nominal.lever_body, fixed, cfg)?;
    let unobserved: Vec<usize> = (0..3).filter(|k| sigma[*k].is_nan() || sigma[*k] > cfg.max_lever_sigma_m).collect();
    if unobserved.len() == 3 {
        return Err(CalError::NotEnoughRotation(format!(
            "T1 is uncertain to ({:.1}, {:.1}, {:.1}) mm (limit {:.1} mm); {}; T1 along x needs {}, along y {}, along z {}",
            sigma[0] * 1e3,
            sigma[1] * 1e3,
            sigma[2] * 1e3,
            cfg.max_lever_sigma_m * 1e3,
            excitation_text(&ex),
            lever_needs(0),
            lever_needs(1),
            lever_needs(2)
        )));
    }
    if !unobserved.is_empty() {
        for k in &unobserved {
            fixed[*k] = true;
        }
        (lever, sigma, v_rms, frames_lever) = fit_lever(obs, &r, &bias, &nominal.lever_body, fixed, cfg)?;
    }
    let mount = CameraMount { r_cam_body: r, lever_body: lever };
    Ok(MountCalibration {
        mount,
        rotation_deg: mount.rotation_from_nadir().map(f64::to_degrees).into(),
        rotation_sigma_deg: rot_sigma,
        lever_m: lever.into(),
        lever_sigma_m: sigma,
        lever_observed: fixed.map(|f| !f),
        gyro_bias: bias.into(),
        rate_residual_deg_s: rate_rms.to_degrees(),
        velocity_residual_m_s: v_rms,
        frames_rotation,
        frames_lever,
        excitation: ex,
    })
}

impl MountCalibration {
    /// What the recording could not determine, as sentences (empty: everything).
    pub fn caveats(&self) -> Vec<String> {
        (0..3)
            .filter(|k| !self.lever_observed[*k])
            .map(|k| {
                format!(
                    "T1 {} not observable (needs {} rotation): kept at the configured value",
                    ["x", "y", "z"][k],
                    lever_needs(k)
                )
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact observations: a camera on a rigid body rotating and moving
    /// over the level ground plane, points projected at two instants.
    fn synthetic(truth: &CameraMount, rates: impl Fn(f64) -> Vector3<f64>, frames: usize) -> Vec<MountObs> {
        let dt = 1.0 / 30.0;
        let mut out = Vec::new();
        let mut q = UnitQuaternion::<f64>::identity();
        let mut p_imu = Vector3::new(0.0, 0.0, -1.0);
        let v_imu_ned = |t: f64| Vector3::new(0.2 * (0.3 * t).sin(), 0.1, 0.05 * (0.5 * t).cos());
        // Integrate finely; observe every frame.
        let sub = 40;
        let h = dt / sub as f64;
        let mut t = 0.0;
        let mut v_int = Vector3::zeros();
        let grid: Vec<Vector2<f64>> =
            (0..64).map(|i| Vector2::new(((i % 8) as f64 - 3.5) * 0.1, ((i / 8) as f64 - 3.5) * 0.08)).collect();
        let cam_pose = |q: &UnitQuaternion<f64>, p: &Vector3<f64>| {
            let c = p + q.transform_vector(&truth.lever_body);
            (c, *q * truth.r_cam_body.inverse())
        };
        for _ in 0..frames {
            let (c0, r0) = cam_pose(&q, &p_imu);
            // Ground points seen at the grid at the first instant.
            let world: Vec<Vector3<f64>> = grid
                .iter()
                .map(|x| {
                    let ray = r0.transform_vector(&Vector3::new(x.x, x.y, 1.0));
                    let s = -c0.z / ray.z;
                    c0 + ray * s
                })
                .collect();
            let t0 = t;
            let q_start = q;
            let mut theta = Vector3::zeros();
            let v_int0 = v_int;
            for _ in 0..sub {
                let w = rates(t + 0.5 * h);
                theta += w * h;
                q *= UnitQuaternion::from_scaled_axis(w * h);
                p_imu += (v_imu_ned(t) + v_imu_ned(t + h)) * (0.5 * h);
                v_int += v_imu_ned(t + h) - v_imu_ned(t);
                t += h;
            }
            let (c1, r1) = cam_pose(&q, &p_imu);
            let project = |c: &Vector3<f64>, r: &UnitQuaternion<f64>, x: &Vector3<f64>| {
                let pc = r.inverse_transform_vector(&(x - c));
                Vector2::new(pc.x / pc.z, pc.y / pc.z)
            };
            let points = world
                .iter()
                .map(|x| {
                    let a = project(&c0, &r0, x);
                    let b = project(&c1, &r1, x);
                    FeatureMotion { x: (a + b) * 0.5, xdot: (b - a) / dt }
                })
                .collect();
            // Attitude and height at the midpoint; the camera-plane distance
            // is the camera's height (the plane's normal distance).
            let qm = q_start.slerp(&q, 0.5);
            let d = -0.5 * (c0.z + c1.z);
            out.push(MountObs {
                t0_us: (t0 * 1e6).round() as u64,
                t1_us: (t * 1e6).round() as u64,
                points,
                gyro_body: theta / dt,
                q_ned_body: qm,
                distance_m: d,
                v_int_ned: 0.5 * (v_int0 + v_int) + Vector3::new(0.3, -0.2, 0.1),
            });
        }
        out
    }

    fn rocking(t: f64) -> Vector3<f64> {
        Vector3::new(0.45 * (2.4 * t).cos(), 0.4 * (1.9 * t + 0.5).cos(), 0.35 * (1.5 * t + 1.0).cos())
    }

    #[test]
    fn visual_rate_matches_the_motion_field() {
        let truth = CameraMount::nadir_rotated(Vector3::new(0.04, -0.03, 0.06), Vector3::new(0.03, -0.04, 0.05));
        let obs = synthetic(&truth, rocking, 10);
        for o in &obs {
            let n = ground_normal_cam(&o.q_ned_body, &truth.r_cam_body).into_inner();
            let (w, _) = visual_rate(&o.points, &n, o.distance_m).unwrap();
            let expect = truth.r_cam_body.transform_vector(&o.gyro_body);
            assert!((w - expect).norm() < 3e-3 * (1.0 + expect.norm()), "{w} vs {expect}");
        }
    }

    #[test]
    fn exact_data_recovers_the_mount() {
        let truth = CameraMount::nadir_rotated(Vector3::new(0.09, -0.04, 0.07), Vector3::new(0.04, -0.035, 0.05));
        let nominal = CameraMount::nadir(Vector3::new(0.05, 0.0, 0.03));
        let obs = synthetic(&truth, rocking, 300);
        let cal = calibrate(&obs, &nominal, &CalConfig::default()).unwrap();
        let err = (cal.mount.r_cam_body.inverse() * truth.r_cam_body).angle().to_degrees();
        assert!(err < 0.05, "rotation off by {err} deg: {cal:?}");
        let dl = cal.mount.lever_body - truth.lever_body;
        assert!(dl.amax() < 1e-3, "T1 off by {dl}: {cal:?}");
        assert!(cal.lever_observed.iter().all(|o| *o));
    }

    #[test]
    fn no_rotation_is_refused_with_the_axes() {
        let truth = CameraMount::nadir(Vector3::new(0.05, 0.0, 0.03));
        let obs = synthetic(&truth, |_| Vector3::new(0.0, 0.0, 0.01), 120);
        let e = calibrate(&obs, &truth, &CalConfig::default()).unwrap_err().to_string();
        assert!(e.contains("not enough rotation") && e.contains("roll, pitch, yaw"), "{e}");
        // Yaw alone shows the camera's yaw axis but not its rotation about
        // it, nor T1 along z: refused too, naming the missing axes.
        let obs = synthetic(&truth, |t| Vector3::new(0.0, 0.0, 0.5 * (2.0 * t).cos()), 120);
        let e = calibrate(&obs, &truth, &CalConfig::default()).unwrap_err().to_string();
        assert!(e.contains("missing: roll, pitch"), "{e}");
    }
}
