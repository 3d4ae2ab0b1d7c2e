//! `flowvel doctor`: for the person wiring the drone. Opens the autopilot
//! link, the sonar bus and the camera, sends our heartbeat and the
//! message-interval requests, and reports what answered, at what rate, with
//! the last values in SI units, and the ArduPilot parameters the output
//! mode needs (read back from the autopilot and checked when it answers),
//! and on a `pi` build the board (model, SoC, the I2C clock the sonar
//! needs, the UART). Exits 2 when a required part is missing, 3 when a
//! required parameter needs a change or is absent.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Result;
use clap::Args;
use flowvel_mavlink::required::{self, Checked};
use flowvel_mavlink::{
    message_name, AutopilotLink, Connection, OutputMode, ParamReader, ReaderConfig, Required, Status, Telemetry,
    Transport,
};
use flowvel_msgs::{Clock, MonotonicClock};
use serde::Serialize;

use crate::config::Config;

#[derive(Debug, Args)]
pub struct DoctorArgs {
    /// Flight configuration (TOML); without it only --autopilot is checked.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Autopilot connection, overriding the config's (e.g. serial:/dev/serial0:921600, tcpout:127.0.0.1:5760).
    #[arg(long)]
    pub autopilot: Option<String>,
    /// How long to listen, seconds.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Print one JSON object instead of the text report.
    #[arg(long)]
    pub json: bool,
    /// Check only these parts (comma-separated); default: all.
    #[arg(long, value_enum, value_delimiter = ',')]
    pub only: Vec<Part>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Part {
    Autopilot,
    Sonar,
    Camera,
    Board,
}

#[derive(Debug, Default, Serialize)]
struct ImuOut {
    accel_m_s2: Option<[f64; 3]>,
    gyro_rad_s: Option<[f64; 3]>,
}

#[derive(Debug, Default, Serialize)]
struct AutopilotOut {
    configured: bool,
    ok: bool,
    address: String,
    connected: bool,
    heartbeat: bool,
    system_id: Option<u8>,
    armed: bool,
    rates_hz: BTreeMap<String, f64>,
    requested_hz: BTreeMap<String, f64>,
    attitude_quaternion: Option<[f64; 4]>,
    attitude_rpy_rad: Option<[f64; 3]>,
    body_rates_rad_s: Option<[f64; 3]>,
    imu: ImuOut,
    bad_frames: u64,
    garbage_bytes: u64,
    interval_requests: u64,
    commands_acked: u64,
    timesync_round_trips: u64,
    clock_offset_us: Option<i64>,
    /// From AUTOPILOT_VERSION, "4.6.2"; None when it did not answer.
    firmware_version: Option<String>,
    params: ParamStats,
    error: Option<String>,
}

/// How the parameter read went.
#[derive(Debug, Default, Serialize)]
struct ParamStats {
    /// The autopilot answered its heartbeat, so its parameters were asked for.
    read: bool,
    requests_sent: u64,
    answers: u64,
    unsolicited: u64,
    garbled: u64,
}

#[derive(Debug, Default, Serialize)]
struct SonarOut {
    configured: bool,
    ok: bool,
    bus: String,
    address: u8,
    readings: u32,
    last_range_m: Option<f64>,
    nacks: u32,
    error: Option<String>,
}

/// The camera as configured by the camera itself (it may adjust the request).
#[derive(Debug, Default, Serialize)]
struct CameraOut {
    configured: bool,
    ok: bool,
    mode: String,
    summary: Option<String>,
    frames: u64,
    width: u32,
    height: u32,
    stride: u32,
    format: String,
    adjusted: bool,
    buffer_memory: String,
    fps: f64,
    jitter_ms: f64,
    dropped: u64,
    timestamps_not_rising: u64,
    problems: Vec<String>,
    error: Option<String>,
}

/// One required parameter: `current` and `status` only when read back.
#[derive(Debug, Serialize)]
struct Param {
    name: &'static str,
    current: Option<f64>,
    required: String,
    /// "OK", "CHANGE" or "ABSENT"; null when the autopilot was not asked.
    status: Option<&'static str>,
    why: String,
    /// Firmware the row is for: "all", "< 4.7", ">= 4.7".
    firmware: String,
}

impl Param {
    fn new(r: &Required, current: Option<f32>, status: Option<Status>) -> Self {
        Self {
            name: r.name,
            // Parameters travel as f32: 0.1 reads back as 0.1, not 0.10000000149.
            current: current.map(|v| (f64::from(v) * 1e6).round() / 1e6),
            required: r.want.to_string(),
            status: status.map(Status::name),
            why: r.why.clone(),
            firmware: r.firmware.to_string(),
        }
    }
}

#[derive(Debug, Serialize)]
struct Report {
    ok: bool,
    autopilot: AutopilotOut,
    sonar: SonarOut,
    camera: CameraOut,
    board: crate::board::BoardReport,
    output_mode: &'static str,
    ardupilot_note: &'static str,
    /// Every required parameter was read back and is fine (true when not read).
    params_ok: bool,
    ardupilot_params: Vec<Param>,
}

/// Doctor's verdict, mapped to the exit status in main.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Ok,
    /// A required part did not answer (exit 2).
    MissingPart,
    /// Parts answered, but a required parameter is CHANGE or ABSENT (exit 3).
    Parameters,
}

/// Extra time the parameter read may take past --seconds (4 rounds of 0.5 s, and slack).
const PARAM_GRACE: Duration = Duration::from_secs(3);

fn check_autopilot(addr: &str, cfg: &Config, seconds: f64, rows: &[Required]) -> (AutopilotOut, Vec<Checked>) {
    let mut out = AutopilotOut { configured: true, address: addr.to_string(), ..Default::default() };
    let conn = match Connection::open(addr) {
        Ok(c) => c,
        Err(e) => {
            out.error = Some(e.to_string());
            return (out, Vec::new());
        }
    };
    let link_cfg = cfg.link();
    for (id, hz) in &link_cfg.requests {
        out.requested_hz.insert(message_name(*id).to_string(), *hz);
    }
    let mut link = AutopilotLink::new(conn, link_cfg);
    let clock = MonotonicClock::new();
    let end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut last_q = None;
    let mut last_rpy = None;
    let mut rates_q = None;
    let mut rates_e = None;
    let mut imu = None;
    // Both names of a renamed parameter: the version may not be known yet.
    let mut reader = ParamReader::new(rows.iter().map(|r| r.name), ReaderConfig::default());
    // Listen at least --seconds, and until the parameter read ends (bounded).
    loop {
        let t = Instant::now();
        let reading = link.autopilot().is_some() && !reader.done();
        if t >= end + PARAM_GRACE || (t >= end && !reading) {
            break;
        }
        let now = clock.now_us();
        link.poll(now, |t| match t {
            Telemetry::AttitudeQuaternion(a) => {
                last_q = Some(a.q_wxyz);
                rates_q = Some(a.rates_body);
            }
            Telemetry::Attitude(a) => {
                last_rpy = Some(flowvel_mavlink::telemetry::euler_from_quat(a.q_wxyz));
                rates_e = Some(a.rates_body);
            }
            Telemetry::Imu(s) => imu = Some(s),
            other => reader.on_telemetry(&other),
        });
        link.tick(now);
        reader.tick(&mut link, now);
        std::thread::sleep(Duration::from_micros(500));
    }
    let st = link.stats();
    out.connected = link.transport().is_connected();
    out.heartbeat = st.autopilot_heartbeats > 0;
    out.system_id = link.autopilot().map(|a| a.0);
    out.armed = st.armed;
    for r in link.rates() {
        out.rates_hz.insert(message_name(r.id).to_string(), r.mean_hz());
    }
    out.attitude_quaternion = last_q;
    out.attitude_rpy_rad = last_rpy;
    out.body_rates_rad_s = rates_q.or(rates_e);
    out.imu = ImuOut { accel_m_s2: imu.map(|s| s.accel_body), gyro_rad_s: imu.map(|s| s.gyro_body) };
    out.bad_frames = st.parser.bad_frames();
    out.garbage_bytes = st.parser.garbage_bytes;
    out.interval_requests = st.interval_requests;
    out.commands_acked = st.commands_acked;
    out.timesync_round_trips = link.timesync().round_trips;
    out.clock_offset_us = link.timesync().offset_us();
    out.error = link.transport().last_error.clone().filter(|_| !out.heartbeat);
    out.ok = out.heartbeat && (last_q.is_some() || last_rpy.is_some()) && imu.is_some();
    let version = reader.version();
    out.firmware_version = version.map(|v| v.to_string());
    let rs = reader.stats();
    out.params = ParamStats {
        read: out.heartbeat,
        requests_sent: rs.requests_sent,
        answers: rs.answers,
        unsolicited: rs.unsolicited,
        garbled: rs.garbled,
    };
    let checked = if out.heartbeat { required::check(rows, version, |n| reader.value(n)) } else { Vec::new() };
    (out, checked)
}

#[cfg(target_os = "linux")]
fn check_sonar(cfg: &Config, seconds: f64) -> SonarOut {
    use flowvel_sonar::{MaxSonar, Reading};
    let s = &cfg.sonar;
    let mut out = SonarOut { configured: true, bus: s.bus.clone(), address: s.address, ..Default::default() };
    let driver = crate::sonar_bus::Driver::parse(&s.driver).unwrap_or(crate::sonar_bus::Driver::Linux);
    let bus = match crate::sonar_bus::SonarBus::open(driver, &s.bus) {
        Ok(b) => b,
        Err(e) => {
            out.error = Some(format!("cannot open the bus: {e:#}"));
            return out;
        }
    };
    let clock = MonotonicClock::new();
    let mut sonar = MaxSonar::new(bus, s.address, clock.now_us());
    let end = Instant::now() + Duration::from_secs_f64(seconds.min(3.0));
    while Instant::now() < end {
        if let Ok(Some(Reading::Range(r) | Reading::BelowMinimum(r))) = sonar.poll(clock.now_us()) {
            out.last_range_m = Some(r.range_m());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let st = sonar.stats();
    out.readings = st.ranges + st.below_minimum + st.no_echo;
    out.nacks = st.nacks;
    out.ok = out.readings > 0 && !sonar.is_dead(clock.now_us());
    if !out.ok && out.error.is_none() {
        out.error = Some(format!(
            "no reading from {:#04x} on {} ({} NACKs): check wiring, address and the 50 kHz bus clock",
            s.address, s.bus, st.nacks
        ));
    }
    out
}

#[cfg(not(target_os = "linux"))]
fn check_sonar(cfg: &Config, _seconds: f64) -> SonarOut {
    SonarOut {
        configured: true,
        bus: cfg.sonar.bus.clone(),
        address: cfg.sonar.address,
        error: Some("I2C needs Linux".into()),
        ..Default::default()
    }
}

fn check_camera(cfg: &Config, seconds: f64) -> CameraOut {
    let mut out = CameraOut { configured: true, mode: cfg.camera.mode.clone(), ..Default::default() };
    match crate::camera::probe(cfg, seconds.min(3.0)) {
        Ok(st) => {
            out.summary = Some(st.to_string());
            out.frames = st.frames;
            (out.width, out.height, out.stride) = (st.width, st.height, st.stride);
            out.format = st.format.to_string();
            out.adjusted = st.adjusted;
            out.buffer_memory = st.memory.name().into();
            out.fps = if st.mean_interval_ms > 0.0 { 1000.0 / st.mean_interval_ms } else { 0.0 };
            out.jitter_ms = st.jitter_ms;
            out.dropped = st.dropped;
            out.timestamps_not_rising = st.not_rising;
            out.problems = crate::camera::problems(cfg, &st);
            out.ok = out.problems.is_empty();
        }
        Err(e) => out.error = Some(format!("{e:#}")),
    }
    out
}

pub fn run(a: &DoctorArgs) -> Result<Verdict> {
    anyhow::ensure!(a.seconds.is_finite() && a.seconds > 0.0, "--seconds must be positive, got {}", a.seconds);
    let cfg = match &a.config {
        Some(p) => Some(Config::load(p)?),
        None => None,
    };
    let base = cfg.clone().unwrap_or_default();
    let want = |p: Part| a.only.is_empty() || a.only.contains(&p);
    let skipped = || Some("skipped (--only)".to_string());
    let addr = a.autopilot.clone().or_else(|| cfg.as_ref().map(|c| c.autopilot.connection.clone()));
    if let Some(addr) = &addr {
        flowvel_mavlink::Address::parse(addr)?;
    }
    let mode = OutputMode::parse(&base.autopilot.output).unwrap_or(OutputMode::Odometry);
    let rows = mode.required_params(base.flow_limits());
    let (autopilot, checked) = match &addr {
        _ if !want(Part::Autopilot) => (AutopilotOut { error: skipped(), ..Default::default() }, Vec::new()),
        Some(addr) => check_autopilot(addr, &base, a.seconds, &rows),
        None => (
            AutopilotOut { error: Some("not configured (give --autopilot or --config)".into()), ..Default::default() },
            Vec::new(),
        ),
    };
    let sonar = match &cfg {
        _ if !want(Part::Sonar) => SonarOut { error: skipped(), ..Default::default() },
        Some(c) if c.sonar.enabled => check_sonar(c, a.seconds),
        _ => SonarOut { error: Some("not configured".into()), ..Default::default() },
    };
    let camera = match &cfg {
        _ if !want(Part::Camera) => CameraOut { error: skipped(), ..Default::default() },
        Some(c) if c.camera.enabled => check_camera(c, a.seconds),
        _ => CameraOut { error: Some("not configured".into()), ..Default::default() },
    };
    let board = if want(Part::Board) {
        crate::board::report(&base)
    } else {
        crate::board::BoardReport { ok: true, note: skipped(), ..Default::default() }
    };
    // Required: the autopilot (unless skipped); the sonar and camera when
    // configured; the board checks where this build can make them.
    let ok = (autopilot.ok || !want(Part::Autopilot))
        && (!sonar.configured || sonar.ok)
        && (!camera.configured || camera.ok)
        && board.ok;
    // Read back: the rows for the firmware found, checked. Not read: the
    // whole table (both names of a renamed parameter) without values.
    let params_read = autopilot.params.read;
    let params_ok = checked.iter().all(|c| c.status == Status::Ok);
    let ardupilot_params = if params_read {
        checked.iter().map(|c| Param::new(&c.required, c.current, Some(c.status))).collect()
    } else {
        rows.iter().map(|r| Param::new(r, None, None)).collect()
    };
    let report = Report {
        ok,
        autopilot,
        sonar,
        camera,
        board,
        output_mode: mode.name(),
        ardupilot_note: mode.ardupilot_note(),
        params_ok,
        ardupilot_params,
    };
    if a.json {
        outln!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_text(&report);
    }
    Ok(match (ok, params_ok) {
        (false, _) => Verdict::MissingPart,
        (true, false) => Verdict::Parameters,
        (true, true) => Verdict::Ok,
    })
}

fn mark(ok: bool, configured: bool) -> &'static str {
    match (configured, ok) {
        (false, _) => "--",
        (true, true) => "OK",
        (true, false) => "FAIL",
    }
}

fn print_text(r: &Report) {
    let a = &r.autopilot;
    outln!("[{}] autopilot {}", mark(a.ok, a.configured), a.address);
    if a.configured {
        outln!(
            "      heartbeat {} (system {:?}, armed {}), bad frames {}, interval requests {} ({} acked), time sync {} round trips, offset {:?} us",
            a.heartbeat, a.system_id, a.armed, a.bad_frames, a.interval_requests, a.commands_acked, a.timesync_round_trips, a.clock_offset_us
        );
        for (name, hz) in &a.rates_hz {
            let req = a.requested_hz.get(name).copied().unwrap_or(0.0);
            let short = req > 0.0 && *hz < 0.9 * req;
            outln!(
                "      {name:<20} {hz:>7.1} Hz{}",
                if req > 0.0 {
                    format!(" (requested {req:.0}){}", if short { "  SHORT" } else { "" })
                } else {
                    String::new()
                }
            );
        }
        if let Some(q) = a.attitude_quaternion {
            outln!("      attitude q [w,x,y,z] {q:.4?}");
        }
        if let Some(e) = a.attitude_rpy_rad {
            outln!("      attitude roll/pitch/yaw [rad] {e:.4?}");
        }
        if let Some(w) = a.body_rates_rad_s {
            outln!("      body rates [rad/s] {w:.4?}");
        }
        if let (Some(f), Some(g)) = (a.imu.accel_m_s2, a.imu.gyro_rad_s) {
            outln!("      IMU accel [m/s2] {f:.3?}  gyro [rad/s] {g:.4?}");
        }
    }
    if let Some(e) = &a.error {
        outln!("      {e}");
    }
    let s = &r.sonar;
    outln!("[{}] sonar {} {:#04x}", mark(s.ok, s.configured), s.bus, s.address);
    if s.configured {
        outln!("      readings {}, last range {:?} m, NACKs {}", s.readings, s.last_range_m, s.nacks);
    }
    if let Some(e) = &s.error {
        outln!("      {e}");
    }
    let c = &r.camera;
    outln!("[{}] camera {}", mark(c.ok, c.configured), c.mode);
    if let Some(s) = &c.summary {
        outln!("      {s}");
    }
    for p in &c.problems {
        outln!("      {p}");
    }
    if let Some(e) = &c.error {
        outln!("      {e}");
    }
    let b = &r.board;
    match (&b.model, &b.soc) {
        (Some(m), Some(s)) => outln!("[{}] board {m} ({s})", mark(b.ok, true)),
        _ => outln!("[{}] board", mark(b.ok, b.available)),
    }
    for c in &b.checks {
        let m = match c.status {
            crate::board::Status::Ok => "ok",
            crate::board::Status::Warn => "WARN",
            crate::board::Status::Fail => "FAIL",
        };
        outln!("      {m:<4} {}: {}", c.name, c.detail);
    }
    if let Some(n) = &b.note {
        outln!("      {n}");
    }
    match &a.firmware_version {
        Some(v) => outln!("firmware ArduPilot {v}"),
        None if a.params.read => {
            outln!("firmware version unknown (no AUTOPILOT_VERSION): both names of renamed parameters tried")
        }
        None => {}
    }
    outln!("ArduPilot parameters for output mode {} ({}):", r.output_mode, r.ardupilot_note);
    let fmt_current = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| v.to_string());
    outln!("      {:<16} {:>8} {:>8} {:<6} {:<6} why", "NAME", "current", "required", "", "fw");
    for p in &r.ardupilot_params {
        outln!(
            "      {:<16} {:>8} {:>8} {:<6} {:<6} {}",
            p.name,
            fmt_current(p.current),
            p.required,
            p.status.unwrap_or(""),
            p.firmware,
            p.why
        );
    }
    if a.params.read {
        outln!(
            "      {} requests, {} answers, {} garbled, {} unasked",
            a.params.requests_sent,
            a.params.answers,
            a.params.garbled,
            a.params.unsolicited
        );
    }
    outln!("{}", if r.ok { "all required parts answered" } else { "a required part is missing (see FAIL above)" });
    if !r.params_ok {
        outln!("a required ArduPilot parameter needs a change or is absent (see CHANGE/ABSENT above)");
    }
}
