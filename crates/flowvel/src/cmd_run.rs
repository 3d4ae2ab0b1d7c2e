//! `flowvel run --config FILE`: the flight loop on the Pi with the real
//! parts: the camera (libcamera backend), the sonar on I2C, the autopilot on
//! its UART. One thread; the camera's frame pacing drives the loop. The
//! status LED (`board.status_led_gpio`, `pi` builds) follows the loop's
//! health once per frame; SIGTERM/SIGINT end the run cleanly, so the LED
//! goes off when the service stops.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use crate::config::Config;

#[derive(Debug, Args)]
pub struct RunArgs {
    #[arg(long, default_value = "/etc/flowvel/flowvel.toml")]
    pub config: PathBuf,
    /// Stop after this many seconds (0 = run until killed).
    #[arg(long, default_value_t = 0.0)]
    pub seconds: f64,
    #[command(flatten)]
    pub record: crate::recording::RecordArgs,
}

#[cfg(all(target_os = "linux", feature = "libcamera"))]
pub fn run(a: &RunArgs) -> Result<()> {
    use flowvel_mavlink::Connection;
    use flowvel_msgs::{Clock, MonotonicClock};
    use flowvel_runtime::{Frame, FrameSource, Runtime};
    use flowvel_vision::image::GrayView;

    let cfg = Config::load(&a.config)?;
    let mut rt_cfg = cfg.runtime()?;
    let (counter, why) = crate::config::start_reset_counter(&cfg.autopilot.state_file);
    if let Some(w) = why {
        eprintln!("note: {w}");
    }
    rt_cfg.publish.reset_counter_start = counter;
    // Before any thread starts (libcamera's inherit the mask): the signals
    // wait in a signalfd the loop polls, instead of killing the process.
    let mut stop_signals = nix::sys::signal::SigSet::empty();
    stop_signals.add(nix::sys::signal::Signal::SIGTERM);
    stop_signals.add(nix::sys::signal::Signal::SIGINT);
    stop_signals.thread_block()?;
    let signals = nix::sys::signalfd::SignalFd::with_flags(
        &stop_signals,
        nix::sys::signalfd::SfdFlags::SFD_NONBLOCK | nix::sys::signalfd::SfdFlags::SFD_CLOEXEC,
    )?;
    // After the signal mask: the writer thread inherits it.
    let recorder = match a.record.options() {
        Some(o) => {
            let text = std::fs::read_to_string(&a.config).unwrap_or_default();
            let meta = [
                ("source", "run".to_string()),
                ("version", env!("CARGO_PKG_VERSION").to_string()),
                ("config", text),
                ("camera_rotation", cfg.camera.rotation.to_string()),
            ];
            Some(std::rc::Rc::new(flowvel_record::Recorder::start(&o, &meta)?))
        }
        None => None,
    };
    let clock = MonotonicClock::new();
    // Our clock's zero on CLOCK_MONOTONIC, which the sensor timestamps use.
    let mono0 = nix::time::clock_gettime(nix::time::ClockId::CLOCK_MONOTONIC)?;
    let mono0_ns = mono0.tv_sec() as i128 * 1_000_000_000 + mono0.tv_nsec() as i128 - clock.now_us() as i128 * 1000;
    let conn = Connection::open(&cfg.autopilot.connection)?;
    let sonar = if cfg.sonar.enabled {
        let driver = crate::sonar_bus::Driver::parse(&cfg.sonar.driver).unwrap_or(crate::sonar_bus::Driver::Linux);
        let bus = crate::sonar_bus::SonarBus::open(driver, &cfg.sonar.bus)?;
        let bus = flowvel_record::RecI2c::new(bus, recorder.clone());
        Some(flowvel_sonar::MaxSonar::new(bus, cfg.sonar.address, clock.now_us()))
    } else {
        None
    };
    let mut led = crate::led::open(cfg.board.status_led_gpio);
    let conn = flowvel_record::RecTransport::new(conn, recorder.clone());
    let mut rt = Runtime::new(rt_cfg, clock, conn, sonar)?;
    struct One<'a>(Option<Frame<'a>>);
    impl FrameSource for One<'_> {
        fn take(&mut self) -> Option<Frame<'_>> {
            self.0.take()
        }
        fn dropped(&self) -> u64 {
            0
        }
    }
    let mut bad = 0u64;
    let mut stopped_by = None;
    let stats = crate::camera::capture(&cfg, a.seconds, |f| {
        let t_exp = ((f.sensor_timestamp_ns as i128 - mono0_ns) / 1000).max(0) as u64;
        match GrayView::new(f.y, f.width as usize, f.height as usize, f.stride as usize) {
            Ok(view) => {
                let now = rt.now_us();
                let mut src = One(Some(Frame { t_exposure_us: t_exp, t_arrival_us: now, view }));
                let rec = recorder.as_deref();
                if let Some(r) = rec {
                    r.set_now(now);
                }
                let out = rt.step(&mut flowvel_record::RecFrames { inner: &mut src, rec });
                if let (Some(r), Some(o)) = (rec, &out) {
                    r.outcome(&rt, o, t_exp);
                }
            }
            Err(_) => bad += 1,
        }
        if let Some(l) = led.as_mut() {
            l.update(&rt.health(), rt.counters.fixes, rt.now_us());
        }
        stopped_by = signals.read_signal().ok().flatten().map(|s| s.ssi_signo);
        stopped_by.is_none()
    })?;
    drop(led);
    if let Some(r) = recorder.as_deref() {
        crate::recording::print_recording(&r.finish());
    }
    if let Some(s) = stopped_by {
        eprintln!("stopped by signal {s}");
    }
    let c = rt.counters;
    eprintln!(
        "camera: {stats}; frames {}, fixes {}, overruns {}, dropped by camera {}, bad frames {bad}",
        c.frames, c.fixes, c.overruns, stats.dropped
    );
    Ok(())
}

#[cfg(not(all(target_os = "linux", feature = "libcamera")))]
pub fn run(a: &RunArgs) -> Result<()> {
    // Validate the config anyway, so `run` on a dev machine still says something useful.
    let cfg = Config::load(&a.config)?;
    cfg.runtime()?;
    anyhow::bail!(
        "camera backend not compiled in: this binary cannot fly. Build with `--features libcamera` on Linux \
         (scripts/build-pi.sh --sysroot DIR); `flowvel hil` flies the same loop in simulation"
    )
}
