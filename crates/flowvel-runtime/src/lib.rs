//! flowvel-runtime: the fixed-budget single-threaded loop (SPEC section 9).
//!
//! One [`Runtime::step`]: drain the autopilot link (IMU, attitude, time
//! sync), schedule the sonar (start, read 80 ms later), and if a frame is
//! waiting process it within the frame interval: pyramid, track (from
//! IMU-predicted positions), solve, top-up detection only if the budget
//! allows, publish the latency-compensated estimate. Everything is sized at
//! start; nothing allocates per frame. The same code runs on the Pi (real
//! clock, UART, I2C, camera) and in the HIL (simulated clock and devices).

pub mod pipeline;
pub mod state;
pub mod timing;

use std::time::Instant;

use embedded_hal::i2c::I2c;
use flowvel_core::frames::ground_normal_cam;
use flowvel_core::{CameraMount, Intrinsics, RejectConfig, SolveConfig, SonarMount};
use flowvel_mavlink::{AutopilotLink, LinkConfig, OutputMode, Telemetry, Transport};
use flowvel_msgs::{Clock, Estimate, Micros, RangeSample};
use flowvel_sonar::{MaxSonar, Reading};
use flowvel_vision::features::{FeatureSet, FeatureSetParams};
use flowvel_vision::image::GrayView;
use flowvel_vision::VisionError;
use nalgebra::Vector3;
use serde::Serialize;

pub use pipeline::{FixError, FixSolver, Latched, OpticalFix};
pub use state::InertialHistory;
pub use timing::{Histogram, Stage, StageTimes, Summary};

/// A frame as the source delivers it.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Start of exposure on our clock (the sensor's timestamp, not arrival).
    pub t_exposure_us: Micros,
    /// When the buffer reached us.
    pub t_arrival_us: Micros,
    pub view: GrayView<'a>,
}

/// A camera: hands out the newest frame; frames never taken are dropped
/// and counted by the source (a bounded queue, never a backlog).
pub trait FrameSource {
    fn take(&mut self) -> Option<Frame<'_>>;
    fn dropped(&self) -> u64;
}

/// Everything the loop needs to know, fixed at start.
#[derive(Debug, Clone)]
pub struct RuntimeConfig {
    pub intrinsics: Intrinsics,
    pub mount: CameraMount,
    pub sonar_mount: SonarMount,
    pub features: FeatureSetParams,
    /// `None`: plain least squares over every track (no rejection).
    pub reject: Option<RejectConfig>,
    pub solve: SolveConfig,
    pub output: OutputMode,
    /// The frame budget: the camera's frame interval, µs.
    pub frame_interval_us: u64,
    /// Top-up detection runs only while the frame has used less than this
    /// share of its budget; otherwise it is deferred to a later frame.
    pub detect_fraction: f64,
    /// Top up only once the feature count fell below this share of
    /// `features.max_features` (hysteresis: a few lost features do not cost a
    /// detection every frame; 1.0 tops up whenever one is missing).
    pub topup_below: f64,
    /// Compute time is multiplied by this in the budget and timing (1 on
    /// the target; >1 in the HIL to stand in for a slower CPU).
    pub cpu_scale: f64,
    /// Whether compute takes time on the loop's clock (true on the target
    /// and in timing-faithful HIL runs). False makes a simulated run
    /// deterministic: budgets always hold and the publish time is the
    /// clock's; timing figures are still measured and reported.
    pub compute_takes_time: bool,
    /// Added to each frame's sensor timestamp to get the instant it stands
    /// for: half the exposure plus half the rolling-shutter readout.
    pub exposure_offset_us: u64,
    /// Predict each feature's position from the IMU before tracking.
    pub predict: bool,
    /// Forward rejection from the IMU-predicted velocity (else backward, robust).
    pub forward_reject: bool,
    /// Pyramid levels above the base built and tracked first while the
    /// prediction is fresh (a fix less than 250 ms old); the full
    /// `features.lk.max_level` otherwise. The prediction leaves sub-pixel
    /// residuals, so coarse levels only cost time; points that do not
    /// converge near their prediction (another plane, a mover) fall back to
    /// every level (`features.fallback_radius`), counted in `retracked`.
    pub predicted_levels: usize,
    pub imu_stale_us: u64,
    pub sonar_stale_us: u64,
    /// More than this many frame intervals between two frames: start over.
    pub max_gap_frames: u64,
    pub link: LinkConfig,
}

/// Status of one input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InputStatus {
    Ok,
    Stale,
    Lost,
    NotConfigured,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Health {
    pub imu: InputStatus,
    pub attitude: InputStatus,
    pub sonar: InputStatus,
    pub camera: InputStatus,
    pub autopilot: InputStatus,
}

/// Why a frame gave no fix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoFix {
    /// The first frame (or the first after a gap): nothing to track from.
    First,
    StaleImu,
    StaleAttitude,
    NoHeight,
    TooFewTracks,
    SolveFailed,
    WrongFrameSize,
}

/// Counters of every decision, since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counters {
    pub frames: u64,
    pub fixes: u64,
    pub first_frames: u64,
    pub stale_imu: u64,
    pub stale_attitude: u64,
    pub no_height: u64,
    pub too_few_tracks: u64,
    pub solve_failed: u64,
    pub wrong_frame_size: u64,
    /// Frames whose processing took longer than the frame interval.
    pub overruns: u64,
    pub detect_runs: u64,
    pub detect_deferred: u64,
    pub features_added: u64,
    pub publish_refused: u64,
    pub ranges: u64,
    pub sonar_errors: u64,
    pub resets: u64,
    /// Feature tracks that fell back from the predicted levels to all levels.
    pub retracked: u64,
}

/// The outcome of one processed frame (large but `Copy`, returned by value
/// once per frame; boxing would allocate per frame).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FrameOutcome {
    Fix { fix: OpticalFix, estimate: Estimate },
    NoFix(NoFix),
}

#[derive(Debug, Clone, Copy)]
struct Fused {
    v_fix: Vector3<f64>,
    t_fix: Micros,
    v_int_fix: Vector3<f64>,
}

/// The loop. Generic over the clock, the autopilot byte stream and the
/// sonar's I2C bus, so the HIL plugs simulated devices into the same code.
pub struct Runtime<C: Clock, T: Transport, I: I2c> {
    cfg: RuntimeConfig,
    clock: C,
    link: AutopilotLink<T>,
    sonar: Option<MaxSonar<I>>,
    hist: InertialHistory,
    fs: FeatureSet,
    solver: FixSolver,
    last_range: Option<RangeSample>,
    new_range: bool,
    last_quaternion_us: Option<Micros>,
    prev_exposure: Option<Micros>,
    fused: Option<Fused>,
    p_ned: Vector3<f64>,
    p_var: f64,
    last_pub_us: Option<Micros>,
    last_frame_us: Option<Micros>,
    last_estimate: Option<Estimate>,
    last_compute_us: u64,
    reset_counter: u8,
    pub times: StageTimes,
    pub counters: Counters,
}

impl<C: Clock, T: Transport, I: I2c> std::fmt::Debug for Runtime<C, T, I> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runtime").field("counters", &self.counters).finish()
    }
}

/// Starting the loop can fail only on its configuration.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Vision(#[from] VisionError),
    #[error("camera intrinsics: {0}")]
    Camera(flowvel_core::CoreError),
    #[error("bad runtime configuration: {0}")]
    Config(&'static str),
}

impl<C: Clock, T: Transport, I: I2c> Runtime<C, T, I> {
    pub fn new(cfg: RuntimeConfig, clock: C, transport: T, sonar: Option<MaxSonar<I>>) -> Result<Self, StartError> {
        cfg.intrinsics.validate().map_err(StartError::Camera)?;
        if cfg.frame_interval_us == 0 {
            return Err(StartError::Config("frame interval must be positive"));
        }
        if !(cfg.cpu_scale.is_finite() && cfg.cpu_scale > 0.0) {
            return Err(StartError::Config("cpu_scale must be positive"));
        }
        if !(0.0..=1.0).contains(&cfg.topup_below) {
            return Err(StartError::Config("topup_below must be within 0..1"));
        }
        if !(0.0..=1.0).contains(&cfg.detect_fraction) {
            return Err(StartError::Config("detect_fraction must be within 0..1"));
        }
        let (w, h) = (cfg.intrinsics.width as usize, cfg.intrinsics.height as usize);
        let fs = FeatureSet::new(w, h, cfg.features)?;
        let mut solver =
            FixSolver::new(cfg.intrinsics, cfg.mount, cfg.solve, cfg.reject, cfg.features.max_features * 2);
        solver.forward = cfg.forward_reject;
        let link = AutopilotLink::new(transport, cfg.link.clone());
        Ok(Self {
            cfg,
            clock,
            link,
            sonar,
            hist: InertialHistory::new(),
            fs,
            solver,
            last_range: None,
            new_range: false,
            last_quaternion_us: None,
            prev_exposure: None,
            fused: None,
            p_ned: Vector3::zeros(),
            p_var: 0.0,
            last_pub_us: None,
            last_frame_us: None,
            last_estimate: None,
            last_compute_us: 0,
            reset_counter: 0,
            times: StageTimes::default(),
            counters: Counters::default(),
        })
    }

    /// The loop's clock now.
    pub fn now_us(&self) -> Micros {
        self.clock.now_us()
    }
    pub fn config(&self) -> &RuntimeConfig {
        &self.cfg
    }
    pub fn link(&self) -> &AutopilotLink<T> {
        &self.link
    }
    pub fn history(&self) -> &InertialHistory {
        &self.hist
    }
    pub fn features(&self) -> &FeatureSet {
        &self.fs
    }
    pub fn solver(&self) -> &FixSolver {
        &self.solver
    }
    pub fn last_estimate(&self) -> Option<&Estimate> {
        self.last_estimate.as_ref()
    }
    pub fn last_range(&self) -> Option<RangeSample> {
        self.last_range
    }
    pub fn sonar(&self) -> Option<&MaxSonar<I>> {
        self.sonar.as_ref()
    }
    /// Scaled compute time of the last [`Runtime::step`], µs (the HIL
    /// advances its clock by this in timing-faithful mode).
    pub fn last_compute_us(&self) -> u64 {
        self.last_compute_us
    }

    fn scaled(&self, since: Instant) -> u64 {
        (since.elapsed().as_secs_f64() * 1e6 * self.cfg.cpu_scale) as u64
    }

    /// Compute time as the loop's clock sees it (zero in deterministic runs).
    fn on_clock(&self, since: Instant) -> u64 {
        if self.cfg.compute_takes_time {
            self.scaled(since)
        } else {
            0
        }
    }

    /// Drains the link and runs the sonar's schedule.
    pub fn poll_inputs(&mut self) {
        let now = self.clock.now_us();
        let Self { link, hist, last_quaternion_us, .. } = self;
        link.poll(now, |t| match t {
            Telemetry::Imu(s) => hist.push_imu(&s),
            Telemetry::AttitudeQuaternion(a) => {
                *last_quaternion_us = Some(now);
                hist.push_attitude(&a);
            }
            // Euler attitude only while the quaternion stream is absent.
            Telemetry::Attitude(a) if last_quaternion_us.is_none_or(|t| now.saturating_sub(t) > 200_000) => {
                hist.push_attitude(&a)
            }
            _ => {}
        });
        self.link.tick(now);
        if let Some(s) = &mut self.sonar {
            match s.poll(now) {
                Ok(Some(Reading::Range(r) | Reading::BelowMinimum(r))) => {
                    self.counters.ranges += 1;
                    self.last_range = Some(RangeSample { t_us: r.stamp_us, range_m: r.range_m() });
                    self.new_range = true;
                }
                Ok(_) => {}
                Err(_) => self.counters.sonar_errors += 1,
            }
        }
    }

    /// Input health now.
    pub fn health(&self) -> Health {
        let now = self.clock.now_us();
        let age = |t: Option<Micros>, stale: u64, lost: u64| match t {
            None => InputStatus::Lost,
            Some(t) if now.saturating_sub(t) <= stale => InputStatus::Ok,
            Some(t) if now.saturating_sub(t) <= lost => InputStatus::Stale,
            Some(_) => InputStatus::Lost,
        };
        let st = self.cfg.imu_stale_us;
        Health {
            imu: age(self.hist.last_imu_us(), st, 10 * st),
            attitude: age(self.hist.last_attitude_us(), st, 10 * st),
            sonar: match &self.sonar {
                None => InputStatus::NotConfigured,
                Some(s) if s.is_dead(now) => InputStatus::Lost,
                Some(_) => age(self.last_range.map(|r| r.t_us), self.cfg.sonar_stale_us, 3 * self.cfg.sonar_stale_us),
            },
            camera: age(self.last_frame_us, 3 * self.cfg.frame_interval_us, 30 * self.cfg.frame_interval_us),
            autopilot: age(self.link.stats().last_heartbeat_us, 3_000_000, 10_000_000),
        }
    }

    /// Fused NED velocity at `t`: last fix plus the IMU's change since.
    fn fused_at(&self, t: Micros) -> Option<Vector3<f64>> {
        let f = self.fused?;
        if t.saturating_sub(f.t_fix) > 1_000_000 {
            return None;
        }
        let v = self.hist.v_int_at(t)?;
        Some(f.v_fix + (v - f.v_int_fix))
    }

    fn distance_at(&self, t: Micros, q: &nalgebra::UnitQuaternion<f64>) -> Option<f64> {
        let r = self.last_range?;
        let now = self.clock.now_us();
        if now.saturating_sub(r.t_us) > self.cfg.sonar_stale_us {
            return None;
        }
        let qr = self.hist.attitude_at(r.t_us).unwrap_or(*q);
        let n = ground_normal_cam(&qr, &self.cfg.mount.r_cam_body);
        let d_r = self.cfg.sonar_mount.camera_distance(r.range_m, &n).ok()?;
        // Carry the height from the reading to `t` with the vertical velocity.
        let v_down = self.fused_at(t).map_or(0.0, |v| v.z);
        let dt = (t as f64 - r.t_us as f64) * 1e-6;
        let d = d_r - v_down * dt;
        (d > 0.05).then_some(d)
    }

    /// One pass of the loop: inputs, then the newest frame if there is one.
    pub fn step(&mut self, frames: &mut impl FrameSource) -> Option<FrameOutcome> {
        let start = Instant::now();
        self.poll_inputs();
        let out = frames.take().map(|f| self.process_frame(&f, start));
        self.last_compute_us = self.on_clock(start);
        out
    }

    fn no_fix(&mut self, why: NoFix) -> FrameOutcome {
        let c = &mut self.counters;
        match why {
            NoFix::First => c.first_frames += 1,
            NoFix::StaleImu => c.stale_imu += 1,
            NoFix::StaleAttitude => c.stale_attitude += 1,
            NoFix::NoHeight => c.no_height += 1,
            NoFix::TooFewTracks => c.too_few_tracks += 1,
            NoFix::SolveFailed => c.solve_failed += 1,
            NoFix::WrongFrameSize => c.wrong_frame_size += 1,
        }
        FrameOutcome::NoFix(why)
    }

    fn process_frame(&mut self, f: &Frame<'_>, start: Instant) -> FrameOutcome {
        self.counters.frames += 1;
        // Stages that do not run this frame (detection, solve) show 0, not the last value.
        self.times.last_us = [0; 7];
        let now = self.clock.now_us();
        self.last_frame_us = Some(f.t_exposure_us + self.cfg.exposure_offset_us);
        self.times.record(Stage::Wait, now.saturating_sub(f.t_arrival_us));

        let t = Instant::now();
        let predicted = self.cfg.predict && self.fused.is_some_and(|x| now.saturating_sub(x.t_fix) < 250_000);
        let levels = if predicted { self.cfg.predicted_levels } else { self.cfg.features.lk.max_level };
        if self.fs.load_frame_levels(&f.view, levels).is_err() {
            return self.no_fix(NoFix::WrongFrameSize);
        }
        self.times.record(Stage::Pyramid, self.scaled(t));

        let t1 = f.t_exposure_us + self.cfg.exposure_offset_us;
        let t0 = match self.prev_exposure {
            Some(t0) if t1 > t0 && t1 - t0 <= self.cfg.max_gap_frames * self.cfg.frame_interval_us => Some(t0),
            Some(_) => {
                self.fs.reset();
                self.counters.resets += 1;
                None
            }
            None => None,
        };
        let outcome = match t0 {
            None => Err(NoFix::First),
            Some(t0) => self.fix_interval(t0, t1),
        };

        // Top up only within budget; tracking never waits for detection.
        let t = Instant::now();
        let budget = self.cfg.frame_interval_us as f64 * self.cfg.detect_fraction;
        let want = (self.fs.features().len() as f64) < self.cfg.topup_below * self.cfg.features.max_features as f64;
        if !want {
            // Enough features: nothing to detect this frame.
        } else if (self.on_clock(start) as f64) < budget {
            if let Ok(n) = self.fs.top_up(self.cfg.features.max_features) {
                self.counters.features_added += n as u64;
            }
            self.counters.detect_runs += 1;
            self.times.record(Stage::Detect, self.scaled(t));
        } else {
            self.counters.detect_deferred += 1;
        }
        self.fs.advance();
        self.prev_exposure = Some(t1);

        let t = Instant::now();
        let outcome = match outcome {
            Ok(fix) => self.publish(fix, start),
            Err(why) => self.no_fix(why),
        };
        self.times.record(Stage::Publish, self.scaled(t));
        let total = self.scaled(start);
        self.times.record(Stage::Total, total);
        if total > self.cfg.frame_interval_us {
            self.counters.overruns += 1;
        }
        outcome
    }

    fn fix_interval(&mut self, t0: Micros, t1: Micros) -> Result<OpticalFix, NoFix> {
        let now = self.clock.now_us();
        let fresh = |t: Option<Micros>, stale: u64| t.is_some_and(|t| now.saturating_sub(t) <= stale);
        // Tracking runs even without inputs, so features survive a short outage.
        let inputs_ok = fresh(self.hist.last_imu_us(), self.cfg.imu_stale_us);
        let att_ok = fresh(self.hist.last_attitude_us(), self.cfg.imu_stale_us);
        let t_mid = t0 + (t1 - t0) / 2;
        let q_mid = self.hist.attitude_at(t_mid);
        let omega =
            self.hist.mean_gyro(t0, t1).or_else(|| self.hist.attitude_rates_at(t_mid)).unwrap_or_else(Vector3::zeros);
        let distance = q_mid.and_then(|q| self.distance_at(t_mid, &q));
        let v_ned_pred = self.fused_at(t_mid);

        let latched = q_mid.map(|q| {
            let r_cam_ned = self.cfg.mount.r_cam_body.to_rotation_matrix() * q.inverse().to_rotation_matrix();
            let omega_cam = self.cfg.mount.r_cam_body.transform_vector(&omega);
            Latched {
                t0_us: t0,
                t1_us: t1,
                q_mid: q,
                omega_body: omega,
                distance_m: distance.unwrap_or(1.0),
                v_cam_pred: v_ned_pred.map(|v| r_cam_ned * v + omega_cam.cross(&self.cfg.mount.lever_cam())),
            }
        });

        let t = Instant::now();
        let dt = (t1 - t0) as f64 * 1e-6;
        let geom = match (&latched, self.cfg.predict, distance) {
            (Some(l), true, Some(_)) => self.solver.geometry(l).ok().map(|g| (g, l.v_cam_pred)),
            _ => None,
        };
        let tracked = match geom {
            Some((g, v)) => {
                let v = v.unwrap_or_else(Vector3::zeros);
                let solver = &self.solver;
                self.fs.track(|p| solver.predict(p, &v, &g, dt)).map(|t| t.len())
            }
            None => self.fs.track(|p| p).map(|t| t.len()),
        };
        self.times.record(Stage::Track, self.scaled(t));
        self.counters.retracked += self.fs.last_retracked() as u64;
        if tracked.is_err() {
            return Err(NoFix::TooFewTracks);
        }
        if !inputs_ok {
            return Err(NoFix::StaleImu);
        }
        let Some(latched) = latched.filter(|_| att_ok) else {
            return Err(NoFix::StaleAttitude);
        };
        if distance.is_none() {
            return Err(NoFix::NoHeight);
        }
        let t = Instant::now();
        let r = self.solver.fix(self.fs.tracks(), &latched);
        self.times.record(Stage::Solve, self.scaled(t));
        match r {
            Ok(fix) => Ok(fix),
            Err(FixError::TooFewTracks { .. }) => Err(NoFix::TooFewTracks),
            Err(FixError::Core(_)) => Err(NoFix::SolveFailed),
        }
    }

    /// Latency compensation and sending: the fix (valid at mid-interval)
    /// plus the IMU's velocity change since then gives the velocity now.
    fn publish(&mut self, fix: OpticalFix, start: Instant) -> FrameOutcome {
        let t_pub = self.clock.now_us() + self.on_clock(start);
        let v_int_fix = self.hist.v_int_at(fix.t_mid_us);
        let v_int_now =
            self.hist.v_int_at(t_pub).or_else(|| self.hist.last_imu_us().and_then(|t| self.hist.v_int_at(t)));
        let v_now = match (v_int_fix, v_int_now) {
            (Some(a), Some(b)) => fix.v_ned + (b - a),
            _ => fix.v_ned,
        };
        if let Some(v) = v_int_fix {
            self.fused = Some(Fused { v_fix: fix.v_ned, t_fix: fix.t_mid_us, v_int_fix: v });
        }
        self.counters.fixes += 1;
        let q = self.hist.attitude_at(t_pub).or_else(|| self.hist.attitude_at(fix.t_mid_us));
        let q = q.unwrap_or_else(nalgebra::UnitQuaternion::identity);
        let rates = self.hist.mean_gyro(fix.t_mid_us, t_pub).unwrap_or_else(Vector3::zeros);
        let v_body = q.inverse_transform_vector(&v_now);
        if let Some(tp) = self.last_pub_us {
            let dt = (t_pub.saturating_sub(tp)) as f64 * 1e-6;
            self.p_ned += v_now * dt;
            self.p_var += fix.cov_ned.trace() / 3.0 * dt * dt + 1e-4 * dt;
        }
        self.last_pub_us = Some(t_pub);
        let d = fix.distance_m;
        let e = Estimate {
            t_us: t_pub,
            t_exposure_us: fix.t_mid_us,
            v_ned: v_now.into(),
            cov_ned: fix.cov_ned.as_slice().try_into().unwrap_or([0.0; 9]),
            v_body: v_body.into(),
            p_ned: self.p_ned.into(),
            p_var: self.p_var,
            q_wxyz: [q.w, q.i, q.j, q.k],
            rates_body: rates.into(),
            distance_m: d,
            flow_rate_xy: [rates.x - v_body.y / d, rates.y + v_body.x / d],
            quality: fix.quality,
            reset_counter: self.reset_counter,
        };
        let dt_frame = self.cfg.frame_interval_us as f64 * 1e-6;
        if self.link.send_estimate(&e, self.cfg.output, self.cfg.intrinsics.fx, dt_frame).is_err() {
            self.counters.publish_refused += 1;
            return FrameOutcome::NoFix(NoFix::SolveFailed);
        }
        if self.cfg.output == OutputMode::OpticalFlow && self.new_range {
            if let Some(r) = self.last_range {
                let _ = self.link.send_range(&r);
            }
            self.new_range = false;
        }
        self.last_estimate = Some(e);
        FrameOutcome::Fix { fix, estimate: e }
    }
}
