//! Simulated devices on the real interfaces: an autopilot writing MAVLink
//! bytes into the link's byte stream, an MB1242 answering on the
//! embedded-hal I2C trait, a camera handing frames to the loop.

use std::cell::Cell;
use std::rc::Rc;

use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, NoAcknowledgeSource, Operation};
use flowvel_core::rng::Rng;
use flowvel_core::{CameraMount, Intrinsics};
use flowvel_mavlink::mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavState, MavType, ATTITUDE_DATA,
    ATTITUDE_QUATERNION_DATA, COMMAND_ACK_DATA, GPS_GLOBAL_ORIGIN_DATA, HEARTBEAT_DATA, RAW_IMU_DATA, SYSTEM_TIME_DATA,
    TIMESYNC_DATA,
};
use flowvel_mavlink::telemetry::euler_from_quat;
use flowvel_mavlink::{Encoder, MemEnd, Parser, Transport};
use flowvel_msgs::{Clock, Micros, SimClock};
use flowvel_runtime::{Frame, FrameSource};
use flowvel_vision::image::GrayImage;
use nalgebra::{UnitQuaternion, Vector3};

use crate::ardupilot::{Acceptance, ApParams, ArduPilotModel};
use crate::scene::Scene;
use crate::trajectory::{Trajectory, Truth};

/// The EKF origin the HIL sends (latitude, longitude deg, altitude m): a
/// field near Heidelberg, where the thesis was written.
pub const DEFAULT_ORIGIN: [f64; 3] = [49.41, 8.67, 110.0];

/// The simulated world every device looks at.
#[derive(Debug)]
pub struct World {
    pub traj: Trajectory,
    pub scene: Scene,
    pub mount: CameraMount,
    /// Sonar origin relative to the camera, camera axes, and its cone.
    pub sonar_offset_cam: Vector3<f64>,
    pub sonar_cone: f64,
}

fn secs(t_us: Micros) -> f64 {
    t_us as f64 * 1e-6
}

impl World {
    pub fn truth(&self, t_us: Micros) -> Truth {
        self.traj.at(secs(t_us))
    }
    /// Camera centre and rotation camera -> NED at `t`.
    pub fn camera_pose(&self, t_us: Micros) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let s = self.truth(t_us);
        let c = s.p_ned + s.q.transform_vector(&self.mount.lever_body);
        (c, s.q * self.mount.r_cam_body.inverse())
    }
}

/// IMU and attitude errors (SPEC section 6 plus bias random walk).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuNoise {
    /// White noise per raw sample (1 kHz, before the autopilot's filter).
    pub accel_sigma: f64,
    pub gyro_sigma: f64,
    /// Initial biases.
    pub accel_bias: [f64; 3],
    pub gyro_bias: [f64; 3],
    /// Bias random walk, per sqrt(second).
    pub accel_walk: f64,
    pub gyro_walk: f64,
    /// Attitude error per axis (radians); drives the plane-normal error.
    pub attitude_sigma: f64,
    /// Multirotor vibration on the raw 1 kHz IMU, RMS per axis: accel m/s²,
    /// gyro rad/s, at the blade-pass frequency (Hz), before the autopilot's
    /// low-pass filter (INS_ACCEL_FILTER / INS_GYRO_FILTER, Hz).
    pub vibration_accel: f64,
    pub vibration_gyro: f64,
    pub vibration_hz: f64,
    pub imu_filter_hz: f64,
}

impl Default for ImuNoise {
    fn default() -> Self {
        Self {
            accel_sigma: 0.02,
            gyro_sigma: 0.0015,
            accel_bias: [0.03, -0.02, 0.04],
            gyro_bias: [0.0005, -0.0003, 0.0002],
            accel_walk: 0.002,
            gyro_walk: 0.0001,
            attitude_sigma: 0.00065,
            vibration_accel: 5.0,
            vibration_gyro: 0.1,
            vibration_hz: 150.0,
            imu_filter_hz: 20.0,
        }
    }
}

/// A 2nd-order Butterworth low-pass (bilinear transform), as ArduPilot's
/// `LowPassFilter2p` on the raw gyro and accelerometer.
#[derive(Debug, Clone, Copy, Default)]
struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
    z: [f64; 2],
}

impl Biquad {
    fn lowpass(fc: f64, fs: f64) -> Self {
        let k = (std::f64::consts::PI * fc / fs).tan();
        let q = std::f64::consts::FRAC_1_SQRT_2;
        let norm = 1.0 / (1.0 + k / q + k * k);
        let b0 = k * k * norm;
        Self { b: [b0, 2.0 * b0, b0], a: [2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm], z: [0.0; 2] }
    }
    /// No filter (0 Hz in the configuration): y = x.
    fn passthrough() -> Self {
        Self { b: [1.0, 0.0, 0.0], a: [0.0, 0.0], z: [0.0; 2] }
    }
    /// Transposed direct form II.
    fn step(&mut self, x: f64) -> f64 {
        let y = self.b[0] * x + self.z[0];
        self.z[0] = self.b[1] * x - self.a[0] * y + self.z[1];
        self.z[1] = self.b[2] * x - self.a[1] * y;
        y
    }
    /// Starts at a steady input (no power-on transient).
    fn settle(&mut self, x: f64) {
        for _ in 0..2000 {
            self.step(x);
        }
    }
}

/// The IMU as the autopilot sees it: the sensor at 1 kHz (truth, bias,
/// white noise, vibration at the blade-pass frequency), ArduPilot's 20 Hz
/// low-pass, and RAW_IMU a snapshot of the filtered value when it is sent
/// (GCS_Common.cpp `send_raw_imu` reads `get_accel()/get_gyro()`): the
/// vibration residual aliases into a slow wobble, and the filter delays
/// the IMU by about 11 ms against the camera.
#[derive(Debug, Clone)]
struct ImuSim {
    t_us: Option<u64>,
    filters: [Biquad; 6],
    out_accel: Vector3<f64>,
    out_gyro: Vector3<f64>,
    phase: f64,
    axis_phase: [f64; 6],
}

impl ImuSim {
    const STEP_US: u64 = 1000;

    fn new(fc: f64, rng: &mut Rng) -> Self {
        // 0 (or less): the autopilot does not filter, as the loop assumes
        // (`imu_filter_delay_us(0)` = 0).
        let f = if fc > 0.0 {
            Biquad::lowpass(fc.clamp(1.0, 400.0), 1e6 / Self::STEP_US as f64)
        } else {
            Biquad::passthrough()
        };
        let axis_phase = [0; 6].map(|_: i32| rng.uniform() * std::f64::consts::TAU);
        Self {
            t_us: None,
            filters: [f; 6],
            out_accel: Vector3::zeros(),
            out_gyro: Vector3::zeros(),
            phase: 0.0,
            axis_phase,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Stream {
    id: u32,
    period_us: u64,
    next_us: u64,
}

/// An armed ArduPilot copter's HEARTBEAT (the simulated and the replay autopilot send it).
pub fn autopilot_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// What the simulated autopilot received from us.
#[derive(Debug, Clone, Default)]
pub struct AutopilotLog {
    pub heartbeats: u64,
    pub interval_requests: u64,
    pub timesync_answered: u64,
    pub vision_speed: u64,
    pub odometry: u64,
    pub optical_flow: u64,
    pub distance_sensor: u64,
    pub origin: u64,
    /// The last estimate message decoded.
    pub last_estimate: Option<MavMessage>,
    pub bad_frames: u64,
    /// Arrival times (our clock) of estimates EKF3 would use (ODOMETRY,
    /// VISION_SPEED_ESTIMATE, OPTICAL_FLOW with quality > 0 that passed the
    /// rules) and of DISTANCE_SENSOR messages: the fault reports read them.
    pub accepted_estimates_us: Vec<Micros>,
    pub ranges_us: Vec<Micros>,
    /// OPTICAL_FLOW as ArduPilot's EKF reads it: the raw rate minus the
    /// autopilot's own mean gyro over the time since the previous message
    /// (AP_OpticalFlow_MAV::update, NavEKF3 writeOptFlowMeas), times the
    /// true height, against the true body velocity: squared error sum, count.
    pub flow_velocity_sq: f64,
    pub flow_velocity_n: u64,
}

/// An ArduPilot-like autopilot: streams RAW_IMU, ATTITUDE_QUATERNION,
/// ATTITUDE, HEARTBEAT, SYSTEM_TIME as real MAVLink bytes; answers TIMESYNC
/// and SET_MESSAGE_INTERVAL; decodes what we send.
pub struct SimAutopilot {
    world: Rc<World>,
    end: MemEnd,
    enc: Encoder,
    parser: Parser,
    rng: Rng,
    /// The autopilot booted this long before our clock's zero.
    pub boot_offset_us: u64,
    streams: [Stream; 5],
    pub noise: ImuNoise,
    accel_bias: Vector3<f64>,
    gyro_bias: Vector3<f64>,
    last_bias_us: u64,
    /// Every how many messages to inject a burst of garbage (0 = never).
    pub garbage_every: u32,
    sent: u64,
    pub log: AutopilotLog,
    imu: ImuSim,
    /// ArduPilot's acceptance rules applied to everything we send.
    pub model: ArduPilotModel,
    /// Fault: the link is cut both ways.
    pub link_down: bool,
    /// Fault: the IMU stream (RAW_IMU) stopped.
    pub imu_stopped: bool,
    /// The EKF origin once set (1e-7 deg, 1e-7 deg, mm).
    origin: Option<[i32; 3]>,
    last_flow_us: Option<Micros>,
    rx: [u8; 512],
}

impl std::fmt::Debug for SimAutopilot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimAutopilot").field("log", &self.log).finish()
    }
}

const RAW_IMU: u32 = 27;
const ATTITUDE: u32 = 30;
const ATTITUDE_QUATERNION: u32 = 31;
const HEARTBEAT: u32 = 0;
const SYSTEM_TIME: u32 = 2;

impl SimAutopilot {
    /// Streams start at ArduPilot-ish defaults (slow) until we request more.
    pub fn new(world: Rc<World>, end: MemEnd, noise: ImuNoise, seed: u64) -> Self {
        let s = |id, hz: f64| Stream { id, period_us: (1e6 / hz) as u64, next_us: 0 };
        let mut rng = Rng::stream(seed, 0xA0);
        let imu = ImuSim::new(noise.imu_filter_hz, &mut rng);
        Self {
            world,
            end,
            enc: Encoder::new(1, 1),
            parser: Parser::new(),
            rng,
            imu,
            boot_offset_us: 12_345_678,
            streams: [
                s(RAW_IMU, 10.0),
                s(ATTITUDE_QUATERNION, 10.0),
                s(ATTITUDE, 10.0),
                s(HEARTBEAT, 1.0),
                s(SYSTEM_TIME, 1.0),
            ],
            noise,
            accel_bias: noise.accel_bias.into(),
            gyro_bias: noise.gyro_bias.into(),
            last_bias_us: 0,
            garbage_every: 0,
            sent: 0,
            log: AutopilotLog::default(),
            model: ArduPilotModel::new(ApParams::default()),
            link_down: false,
            imu_stopped: false,
            origin: None,
            last_flow_us: None,
            rx: [0; 512],
        }
    }

    /// A new connection (our process restarted and opened the port again).
    pub fn reconnect(&mut self, end: MemEnd) {
        self.end = end;
        self.parser = Parser::new();
    }

    fn boot_us(&self, t: Micros) -> u64 {
        t + self.boot_offset_us
    }

    fn send(&mut self, m: &MavMessage) {
        if self.link_down {
            return;
        }
        self.sent += 1;
        if self.garbage_every > 0 && self.sent % u64::from(self.garbage_every) == 0 {
            let n = 1 + self.rng.below(20);
            let mut junk = [0u8; 20];
            for b in junk.iter_mut().take(n) {
                *b = self.rng.next_u64() as u8;
            }
            let _ = self.end.write_frame(&junk[..n]);
        }
        let f = self.enc.encode(m);
        // A full UART buffer drops the frame, as a real one would.
        let _ = self.end.write_frame(f);
    }

    /// Runs the raw IMU at 1 kHz up to `t` through the autopilot's filter.
    fn advance_imu(&mut self, t: Micros) {
        let n = self.noise;
        let (va, vg) = (n.vibration_accel * std::f64::consts::SQRT_2, n.vibration_gyro * std::f64::consts::SQRT_2);
        let mut t_s = match self.imu.t_us {
            Some(t0) => t0,
            None => {
                // Start settled on the first truth: no filter transient at boot.
                let tr = self.world.truth(t);
                let f = tr.specific_force_body() + self.accel_bias;
                let w = tr.omega_body + self.gyro_bias;
                for k in 0..3 {
                    self.imu.filters[k].settle(f[k]);
                    self.imu.filters[k + 3].settle(w[k]);
                }
                self.imu.out_accel = f;
                self.imu.out_gyro = w;
                t
            }
        };
        while t_s + ImuSim::STEP_US <= t {
            t_s += ImuSim::STEP_US;
            let tr = self.world.truth(t_s);
            let ts = secs(t_s);
            // Blade-pass frequency wandering +-10 % with the throttle.
            let f_bp = n.vibration_hz * (1.0 + 0.1 * (std::f64::consts::TAU * 0.2 * ts).sin());
            self.imu.phase =
                (self.imu.phase + std::f64::consts::TAU * f_bp * ImuSim::STEP_US as f64 * 1e-6) % std::f64::consts::TAU;
            let raw_f = tr.specific_force_body() + self.accel_bias + self.gauss3(n.accel_sigma);
            let raw_w = tr.omega_body + self.gyro_bias + self.gauss3(n.gyro_sigma);
            for k in 0..3 {
                let va_k = va * (self.imu.phase + self.imu.axis_phase[k]).sin();
                let vg_k = vg * (self.imu.phase + self.imu.axis_phase[k + 3]).sin();
                self.imu.out_accel[k] = self.imu.filters[k].step(raw_f[k] + va_k);
                self.imu.out_gyro[k] = self.imu.filters[k + 3].step(raw_w[k] + vg_k);
            }
        }
        self.imu.t_us = Some(t_s);
    }

    fn gauss3(&mut self, s: f64) -> Vector3<f64> {
        Vector3::new(self.rng.gauss(s), self.rng.gauss(s), self.rng.gauss(s))
    }

    fn message(&mut self, id: u32, t: Micros) -> MavMessage {
        let truth = self.world.truth(t);
        let dt = secs(t.saturating_sub(self.last_bias_us));
        if dt > 0.0 {
            self.last_bias_us = t;
            let da = self.gauss3(self.noise.accel_walk * dt.sqrt());
            let dg = self.gauss3(self.noise.gyro_walk * dt.sqrt());
            self.accel_bias += da;
            self.gyro_bias += dg;
        }
        let boot = self.boot_us(t);
        let att = |me: &mut Self| {
            let e = me.gauss3(me.noise.attitude_sigma);
            let q = truth.q * UnitQuaternion::from_scaled_axis(e);
            let w = truth.omega_body + me.gyro_bias + me.gauss3(me.noise.gyro_sigma);
            (q, w)
        };
        match id {
            RAW_IMU => {
                self.advance_imu(t);
                let (f, w) = (self.imu.out_accel, self.imu.out_gyro);
                let mg = |a: f64| (a / flowvel_mavlink::telemetry::G0 * 1000.0).round().clamp(-32768.0, 32767.0) as i16;
                let mr = |g: f64| (g * 1000.0).round().clamp(-32768.0, 32767.0) as i16;
                MavMessage::RAW_IMU(RAW_IMU_DATA {
                    time_usec: boot,
                    xacc: mg(f.x),
                    yacc: mg(f.y),
                    zacc: mg(f.z),
                    xgyro: mr(w.x),
                    ygyro: mr(w.y),
                    zgyro: mr(w.z),
                    ..Default::default()
                })
            }
            ATTITUDE_QUATERNION => {
                let (q, w) = att(self);
                MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                    time_boot_ms: (boot / 1000) as u32,
                    q1: q.w as f32,
                    q2: q.i as f32,
                    q3: q.j as f32,
                    q4: q.k as f32,
                    rollspeed: w.x as f32,
                    pitchspeed: w.y as f32,
                    yawspeed: w.z as f32,
                    ..Default::default()
                })
            }
            ATTITUDE => {
                let (q, w) = att(self);
                let e = euler_from_quat([q.w, q.i, q.j, q.k]);
                MavMessage::ATTITUDE(ATTITUDE_DATA {
                    time_boot_ms: (boot / 1000) as u32,
                    roll: e[0] as f32,
                    pitch: e[1] as f32,
                    yaw: e[2] as f32,
                    rollspeed: w.x as f32,
                    pitchspeed: w.y as f32,
                    yawspeed: w.z as f32,
                })
            }
            SYSTEM_TIME => MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
                time_unix_usec: 1_765_000_000_000_000 + boot,
                time_boot_ms: (boot / 1000) as u32,
            }),
            _ => autopilot_heartbeat(),
        }
    }

    /// Emits every message due up to `now`, in time order.
    pub fn run_until(&mut self, now: Micros) {
        while let Some(k) =
            (0..self.streams.len()).filter(|&k| self.streams[k].next_us <= now).min_by_key(|&k| self.streams[k].next_us)
        {
            let (id, t) = (self.streams[k].id, self.streams[k].next_us);
            self.streams[k].next_us += self.streams[k].period_us.max(1);
            if id == RAW_IMU && self.imu_stopped {
                continue;
            }
            let m = self.message(id, t);
            self.send(&m);
        }
    }

    /// Reads what the loop sent: answers time sync and interval requests.
    pub fn read_incoming(&mut self, now: Micros) {
        loop {
            let want = self.rx.len().min(self.parser.free());
            let n = self.end.read_nb(&mut self.rx[..want]).unwrap_or(0);
            if n == 0 {
                break;
            }
            if self.link_down {
                continue; // cut: the bytes never arrive
            }
            self.parser.push(&self.rx[..n]);
            while let Some((h, m)) = self.parser.next_message() {
                let verdict = self.model.on_message(now, h.system_id as u8, h.component_id, &m);
                self.handle(m, now, verdict);
            }
        }
        self.model.tick(now);
        self.log.bad_frames = self.parser.stats().bad_frames();
    }

    fn handle(&mut self, m: MavMessage, now: Micros, verdict: Acceptance) {
        let used = verdict == Acceptance::Accepted;
        if used
            && matches!(m, MavMessage::ODOMETRY(_) | MavMessage::VISION_SPEED_ESTIMATE(_) | MavMessage::OPTICAL_FLOW(_))
        {
            self.log.accepted_estimates_us.push(now);
        }
        match &m {
            MavMessage::HEARTBEAT(_) => self.log.heartbeats += 1,
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                self.log.timesync_answered += 1;
                let r = MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: self.boot_us(now) as i64 * 1000,
                    ts1: t.ts1,
                    ..Default::default()
                });
                self.send(&r);
            }
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                self.log.interval_requests += 1;
                let id = c.param1 as u32;
                let us = c.param2;
                let mut result = MavResult::MAV_RESULT_DENIED;
                if let Some(s) = self.streams.iter_mut().find(|s| s.id == id) {
                    // Like many boards: intervals below 5 ms are not honoured.
                    if us > 0.0 {
                        s.period_us = (us as u64).max(5000);
                        s.next_us = s.next_us.min(now + s.period_us);
                        result = MavResult::MAV_RESULT_ACCEPTED;
                    }
                }
                let ack =
                    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command: c.command, result, ..Default::default() });
                self.send(&ack);
            }
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_REQUEST_MESSAGE && c.param1 as u32 == 49 => {
                // GCS_MAVLINK::handle_command_request_message: MSG_ORIGIN,
                // sent only when the EKF has an origin.
                if let Some([lat, lon, alt]) = self.origin {
                    let r = MavMessage::GPS_GLOBAL_ORIGIN(GPS_GLOBAL_ORIGIN_DATA {
                        latitude: lat,
                        longitude: lon,
                        altitude: alt,
                        time_usec: self.boot_us(now),
                    });
                    self.send(&r);
                }
            }
            MavMessage::VISION_SPEED_ESTIMATE(_) => {
                self.log.vision_speed += 1;
                self.log.last_estimate = Some(m);
            }
            MavMessage::ODOMETRY(_) => {
                self.log.odometry += 1;
                self.log.last_estimate = Some(m);
            }
            MavMessage::OPTICAL_FLOW(f) => {
                if let Some(t0) = self.last_flow_us.filter(|_| used && now > 0) {
                    // The autopilot's gyro over its window (true rates: its
                    // bias is learned by the EKF), sampled every millisecond.
                    // A flow sample stands for its window: compare with the
                    // window's mean true body velocity over the mean height.
                    let n = ((now - t0) / 1000).max(1);
                    let (mut w, mut vb, mut h) = (Vector3::zeros(), Vector3::zeros(), 0.0);
                    for k in 0..n {
                        let tr = self.world.truth(t0 + k * 1000 + 500);
                        w += tr.omega_body;
                        vb += tr.q.inverse_transform_vector(&tr.v_ned);
                        h += -tr.p_ned.z;
                    }
                    let nf = n as f64;
                    let (w, vb, h) = (w / nf, vb / nf, h / nf);
                    // flow_x = p - v_right/h, flow_y = q + v_forward/h.
                    let v_right = -(f64::from(f.flow_rate_x) - w.x) * h;
                    let v_fwd = (f64::from(f.flow_rate_y) - w.y) * h;
                    self.log.flow_velocity_sq += (v_right - vb.y).powi(2) + (v_fwd - vb.x).powi(2);
                    self.log.flow_velocity_n += 1;
                }
                self.last_flow_us = Some(now);
                self.log.optical_flow += 1;
                self.log.last_estimate = Some(m);
            }
            MavMessage::DISTANCE_SENSOR(_) => {
                self.log.distance_sensor += 1;
                self.log.ranges_us.push(now);
            }
            #[allow(deprecated)]
            MavMessage::SET_GPS_GLOBAL_ORIGIN(o) => {
                self.log.origin += 1;
                if used {
                    self.origin = Some([o.latitude, o.longitude, o.altitude]);
                }
            }
            _ => {}
        }
    }
}

/// The simulated bus error: the part NACKs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Nack;

impl embedded_hal::i2c::Error for Nack {
    fn kind(&self) -> ErrorKind {
        ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address)
    }
}

/// An MB1242 on the I2C trait: 0x51 starts a reading of the nearest echo
/// inside the beam; while ranging (70 ms) it NACKs; then two bytes, cm.
pub struct SimSonar {
    world: Rc<World>,
    clock: SimClock,
    pub address: u8,
    ranging_since: Option<Micros>,
    value_cm: Option<u16>,
    rng: Rng,
    /// Range noise, cm (on top of the 1 cm quantisation).
    pub noise_cm: f64,
    /// Probability of a spurious NACK per transaction.
    pub nack_probability: f64,
    pub transactions: u64,
    /// Injected fault, shared with the HIL (which may rebuild the driver).
    pub fault: Rc<Cell<SonarFault>>,
}

/// A sonar fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SonarFault {
    #[default]
    None,
    /// The part answers nothing (NACKs every transaction).
    Dead,
    /// No echo inside the cone: it reads its maximum, 765 cm.
    OutOfRange,
}

impl std::fmt::Debug for SimSonar {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimSonar").field("transactions", &self.transactions).finish()
    }
}

const RANGING_US: u64 = 70_000;

impl SimSonar {
    pub fn new(world: Rc<World>, clock: SimClock, seed: u64) -> Self {
        Self {
            world,
            clock,
            address: flowvel_sonar::DEFAULT_ADDRESS,
            ranging_since: None,
            value_cm: None,
            rng: Rng::stream(seed, 0x50),
            noise_cm: 0.5,
            nack_probability: 0.0,
            transactions: 0,
            fault: Rc::new(Cell::new(SonarFault::None)),
        }
    }

    fn measure(&mut self, t: Micros) -> u16 {
        if self.fault.get() == SonarFault::OutOfRange {
            return 765;
        }
        let (c, r) = self.world.camera_pose(t);
        let o = c + r.transform_vector(&self.world.sonar_offset_cam);
        let axis = r.transform_vector(&Vector3::z());
        match self.world.scene.nearest_echo(&o, &axis, self.world.sonar_cone, secs(t)) {
            Some(m) => (m * 100.0 + self.rng.gauss(self.noise_cm)).round().clamp(20.0, 765.0) as u16,
            None => 765,
        }
    }
}

impl ErrorType for SimSonar {
    type Error = Nack;
}

impl I2c for SimSonar {
    fn transaction(&mut self, address: u8, ops: &mut [Operation<'_>]) -> Result<(), Nack> {
        self.transactions += 1;
        let now = self.clock.now_us();
        if address != self.address || self.fault.get() == SonarFault::Dead {
            return Err(Nack);
        }
        if self.ranging_since.is_some_and(|t| now.saturating_sub(t) < RANGING_US) {
            return Err(Nack); // busy ranging: ignores the bus
        }
        if self.nack_probability > 0.0 && self.rng.uniform() < self.nack_probability {
            return Err(Nack);
        }
        for op in ops.iter_mut() {
            match op {
                Operation::Write(bytes) => {
                    if bytes.first() == Some(&flowvel_sonar::RANGE_COMMAND) {
                        self.ranging_since = Some(now);
                        self.value_cm = Some(self.measure(now));
                    }
                }
                Operation::Read(buf) => {
                    // Before the first range command the bytes are not a range.
                    let v = self.value_cm.unwrap_or(0);
                    let b = v.to_be_bytes();
                    for (i, x) in buf.iter_mut().enumerate() {
                        *x = b.get(i).copied().unwrap_or(0);
                    }
                }
            }
        }
        Ok(())
    }
}

/// Camera model settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    pub fps: f64,
    /// From start of exposure to the buffer reaching the loop.
    pub latency_us: u64,
    /// Rolling shutter: time between the first and the last row.
    pub readout_us: u64,
    /// Exposure time for motion blur (0 = instantaneous).
    pub exposure_us: u64,
    /// Pixel noise, grey levels.
    pub noise: f64,
    /// Brightness wobble amplitude (0.1 = +-10 %) and period, s.
    pub gain_wobble: (f64, f64),
}

/// A camera fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CameraFault {
    #[default]
    None,
    /// No frames at all (the pipeline stalled).
    Stalled,
    /// The last image delivered again with new timestamps (a stuck buffer).
    Frozen,
    /// Black frames (lens covered, exposure failed).
    Black,
}

/// Renders frames from the pose at exposure time; holds one frame (the
/// bounded queue): a frame not taken before the next is dropped and counted.
pub struct SimCamera {
    world: Rc<World>,
    pub intrinsics: Intrinsics,
    pub model: CameraModel,
    rays: Vec<Vector3<f64>>,
    img: GrayImage,
    pending: Option<(Micros, Micros)>,
    next_exposure_us: Micros,
    rng: Rng,
    pub rendered: u64,
    pub dropped: u64,
    pub fault: CameraFault,
}

impl std::fmt::Debug for SimCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimCamera").field("rendered", &self.rendered).field("dropped", &self.dropped).finish()
    }
}

impl SimCamera {
    pub fn new(world: Rc<World>, intrinsics: Intrinsics, model: CameraModel, seed: u64) -> Self {
        let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
        let mut rays = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                let x = intrinsics.normalise(u as f64, v as f64);
                rays.push(Vector3::new(x.x, x.y, 1.0).normalize());
            }
        }
        Self {
            world,
            intrinsics,
            model,
            rays,
            img: GrayImage::new(w, h),
            pending: None,
            next_exposure_us: 100_000,
            rng: Rng::stream(seed, 0xCA),
            rendered: 0,
            dropped: 0,
            fault: CameraFault::None,
        }
    }

    pub fn interval_us(&self) -> u64 {
        (1e6 / self.model.fps).round() as u64
    }

    pub fn image(&self) -> &GrayImage {
        &self.img
    }

    /// Renders the frame exposed at `t` into the buffer.
    pub fn render(&mut self, t: Micros) {
        let (w, h) = (self.img.width, self.img.height);
        // Enough sub-exposures that the blur is a smear, not copies: one
        // per pixel and a half of motion (at the true speed over the
        // ground), 2 to 8.
        let subs: u64 = if self.model.exposure_us > 0 {
            let tr = self.world.truth(t);
            let h = (-tr.p_ned.z).max(0.2);
            let px_per_s = tr.v_ned.xy().norm() / h * self.intrinsics.fx + tr.omega_body.norm() * self.intrinsics.fx;
            ((px_per_s * self.model.exposure_us as f64 * 1e-6 / 1.5).ceil() as u64).clamp(2, 8)
        } else {
            1
        };
        let gain = 1.0
            + self.model.gain_wobble.0
                * (2.0 * std::f64::consts::PI * secs(t) / self.model.gain_wobble.1.max(0.1)).sin();
        let mut acc = vec![0f32; if subs > 1 { w * h } else { 0 }];
        for s in 0..subs {
            let ts = t + if subs > 1 { self.model.exposure_us * s / (subs - 1) } else { 0 };
            for row in 0..h {
                let tr = ts + self.model.readout_us * row as u64 / h.max(1) as u64;
                let (c, r) = self.world.camera_pose(tr);
                let m = r.to_rotation_matrix().into_inner();
                let tsec = secs(tr);
                for col in 0..w {
                    let i = row * w + col;
                    let d = m * self.rays[i];
                    let v = match self.world.scene.cast(&c, &d, tsec) {
                        Some(hit) => self.world.scene.shade(&hit, tsec),
                        None => 0.0,
                    };
                    if subs > 1 {
                        acc[i] += v / subs as f32;
                    } else {
                        self.img.data[i] = (v * gain as f32 + self.noise()).round().clamp(0.0, 255.0) as u8;
                    }
                }
            }
        }
        if subs > 1 {
            for i in 0..w * h {
                self.img.data[i] = (acc[i] * gain as f32 + self.noise()).round().clamp(0.0, 255.0) as u8;
            }
        }
        self.rendered += 1;
    }

    #[inline]
    fn noise(&mut self) -> f32 {
        if self.model.noise <= 0.0 {
            return 0.0;
        }
        // Sum of two uniforms: triangular, cheap, std = noise.
        let u = self.rng.uniform() + self.rng.uniform() - 1.0;
        (u * self.model.noise * 6f64.sqrt()) as f32
    }

    /// Exposes every frame due by `now`; only the newest is rendered, the
    /// ones the loop never took are dropped.
    pub fn run_until(&mut self, now: Micros) {
        let iv = self.interval_us();
        if self.fault == CameraFault::Stalled {
            // Nothing is exposed or delivered while the pipeline is stuck.
            while self.next_exposure_us + self.model.latency_us <= now {
                self.next_exposure_us += iv;
            }
            return;
        }
        let mut newest = None;
        while self.next_exposure_us + self.model.latency_us <= now {
            if self.pending.is_some() || newest.is_some() {
                self.dropped += 1;
                self.pending = None;
            }
            newest = Some(self.next_exposure_us);
            self.next_exposure_us += iv;
        }
        if let Some(t) = newest {
            // The frame carries the stamp the Pi's unicam gives it: the
            // start of the first row's readout, the end of its exposure.
            let stamp = t + self.model.exposure_us;
            match self.fault {
                CameraFault::None | CameraFault::Stalled => self.render(t),
                CameraFault::Frozen => {}
                CameraFault::Black => self.img.data.fill(0),
            }
            self.pending = Some((stamp, t + self.model.latency_us));
        }
    }
}

impl FrameSource for SimCamera {
    fn take(&mut self) -> Option<Frame<'_>> {
        let (t_exposure_us, t_arrival_us) = self.pending.take()?;
        Some(Frame { t_exposure_us, t_arrival_us, view: self.img.view() })
    }
    fn dropped(&self) -> u64 {
        self.dropped
    }
}
