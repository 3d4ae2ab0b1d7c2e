//! `flowvel calibrate mount`: T1 and the camera's rotation from a stretch
//! of flight with rotations over textured ground (SPEC section 11,
//! [4.6]-[4.8]; the estimator is `flowvel_runtime::mount_cal`).
//!
//! The input is a stream of [`MountObs`], one per processed frame. Today it
//! comes from a HIL scenario flown through the real loop
//! ([`observations_from_scenario`]); a recording replayed through the loop
//! only has to produce the same stream and call [`report_and_write`].

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use flowvel_core::CameraMount;
use flowvel_hil::{HilOptions, Scenario};
use flowvel_runtime::mount_cal::{calibrate, CalConfig, MountCalibration, MountObs};
use serde::Serialize;

use crate::config::MountCfg;

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    pub what: CalibrateCmd,
}

#[derive(Debug, clap::Subcommand)]
pub enum CalibrateCmd {
    /// Estimate T1 and the camera's rotation relative to the body from a flight turned about
    /// roll, pitch and yaw (by hand, or rocked in the hover) over textured ground; the visual
    /// rotation rate against the gyro's, the camera's velocity against the IMU's.
    Mount(MountArgs),
}

#[derive(Debug, clap::Args)]
pub struct MountArgs {
    /// A recording (MCAP from `--record`, or a plain folder) replayed through the loop.
    #[arg(required_unless_present = "scenario", conflicts_with = "scenario")]
    pub recording: Option<PathBuf>,
    /// Or a HIL scenario (built-in name or file) flown through the real loop with a deterministic clock.
    #[arg(long)]
    pub scenario: Option<String>,
    /// For a recording: change a setting of its scenario or configuration (as `flowvel replay --set`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Overrides the scenario's duration, s.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Writes the result (values, sigmas, excitation, configured mount) as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Writes the calibrated mount into the [mount] table of this flight config (created if
    /// absent; every other line is kept).
    #[arg(long)]
    pub write_config: Option<PathBuf>,
    #[arg(long)]
    pub quiet: bool,
}

/// Flies `s` through the loop and collects its observations; returns them
/// with the mount the loop was configured with.
pub fn observations_from_scenario(
    s: &Scenario,
    opts: &HilOptions,
    quiet: bool,
) -> Result<(Vec<MountObs>, CameraMount)> {
    let cfg = flowvel_hil::sim::runtime_config(s, opts).with_context(|| format!("scenario `{}`", s.name))?;
    let mut obs = Vec::new();
    let pb = crate::cmd_hil::progress_bar(quiet, &s.name);
    flowvel_hil::calib::fly_observing(s, opts, &mut |o| obs.push(o), &mut |f| pb.set_position((f * 1000.0) as u64))
        .with_context(|| format!("flying scenario `{}`", s.name))?;
    pb.finish_and_clear();
    Ok((obs, cfg.mount))
}

/// What `--json` writes.
#[derive(Debug, Serialize)]
struct JsonOut<'a> {
    source: &'a str,
    calibration: &'a MountCalibration,
    configured: MountCfg,
    calibrated: MountCfg,
    /// The simulation's true mount, when the source is a HIL scenario.
    truth: Option<MountCfg>,
    caveats: Vec<String>,
}

/// Prints the calibration against the configured mount (and the truth if
/// known), writes `--json` and `--write-config`. The mounts are the
/// delivered image's; `rotation` (the sensor's, deg) comes off their yaw
/// for the `[mount]` fields, which describe the camera as mounted.
pub fn report_and_write(
    source: &str,
    obs: &[MountObs],
    configured: &CameraMount,
    rotation: u32,
    truth: Option<&CameraMount>,
    json: Option<&Path>,
    write_config: Option<&Path>,
) -> Result<MountCalibration> {
    let cal =
        calibrate(obs, configured, &CalConfig::default()).with_context(|| format!("calibrating from {source}"))?;
    let e = &cal.excitation;
    outln!("mount calibration from {source}: {} frames over {:.1} s", e.frames, e.duration_s);
    outln!(
        "  excitation       body rate RMS roll {:.1}  pitch {:.1}  yaw {:.1} deg/s; swept {:.0} {:.0} {:.0} deg",
        e.rate_rms_deg_s[0],
        e.rate_rms_deg_s[1],
        e.rate_rms_deg_s[2],
        e.swept_deg[0],
        e.swept_deg[1],
        e.swept_deg[2]
    );
    let fields = |m: &CameraMount| MountCfg::from_mount(m).turned(-f64::from(rotation));
    let cfg0 = fields(configured);
    let cfg1 = fields(&cal.mount);
    // As the [mount] fields: roll, pitch, yaw (yaw positive turns the image clockwise).
    let rot = |m: &MountCfg| [m.camera_roll_deg, m.camera_pitch_deg, m.camera_yaw_deg];
    let (r0, r1) = (rot(&cfg0), rot(&cfg1));
    for k in 0..3 {
        let axis = ["x", "y", "z"][k];
        let seen = if cal.lever_observed[k] { "" } else { "  (not observable: configured value kept)" };
        outln!(
            "  T1 {axis}             {:+7.1} +- {:.1} mm   configured {:+7.1}  change {:+6.1} mm{seen}",
            cal.lever_m[k] * 1e3,
            cal.lever_sigma_m[k] * 1e3,
            configured.lever_body[k] * 1e3,
            (cal.lever_m[k] - configured.lever_body[k]) * 1e3
        );
    }
    for (k, name) in ["roll", "pitch", "yaw"].iter().enumerate() {
        outln!(
            "  camera {name:<6}    {:+7.2} +- {:.2} deg  configured {:+7.2}  change {:+6.2} deg",
            r1[k],
            cal.rotation_sigma_deg[k],
            r0[k],
            r1[k] - r0[k]
        );
    }
    outln!(
        "  residuals        rate {:.2} deg/s RMS over {} frames; velocity {:.4} m/s RMS over {} frames; gyro bias {:.2} {:.2} {:.2} mrad/s",
        cal.rate_residual_deg_s,
        cal.frames_rotation,
        cal.velocity_residual_m_s,
        cal.frames_lever,
        cal.gyro_bias[0] * 1e3,
        cal.gyro_bias[1] * 1e3,
        cal.gyro_bias[2] * 1e3
    );
    if let Some(t) = truth {
        let rt = rot(&fields(t));
        let angle = (cal.mount.r_cam_body.inverse() * t.r_cam_body).angle().to_degrees();
        let dl = (cal.mount.lever_body - t.lever_body) * 1e3;
        outln!(
            "  truth (sim)      T1 {:+.1} {:+.1} {:+.1} mm, rotation {:+.2} {:+.2} {:+.2} deg: T1 off by {:+.1} {:+.1} {:+.1} mm, rotation by {:.3} deg",
            t.lever_body.x * 1e3,
            t.lever_body.y * 1e3,
            t.lever_body.z * 1e3,
            rt[0],
            rt[1],
            rt[2],
            dl.x,
            dl.y,
            dl.z,
            angle
        );
    }
    for c in cal.caveats() {
        outln!("  note: {c}");
    }
    outln!(
        "  [mount] lever_arm_m = [{:.4}, {:.4}, {:.4}], camera_roll_deg = {:.2}, camera_pitch_deg = {:.2}, camera_yaw_deg = {:.2}",
        cfg1.lever_arm_m[0],
        cfg1.lever_arm_m[1],
        cfg1.lever_arm_m[2],
        cfg1.camera_roll_deg,
        cfg1.camera_pitch_deg,
        cfg1.camera_yaw_deg
    );
    if let Some(p) = json {
        let out = JsonOut {
            source,
            calibration: &cal,
            configured: cfg0,
            calibrated: cfg1.clone(),
            truth: truth.map(fields),
            caveats: cal.caveats(),
        };
        let text = serde_json::to_string_pretty(&out)?;
        std::fs::write(p, text + "\n").with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = write_config {
        write_mount(p, &cfg1)?;
        outln!("wrote [mount] of {}", p.display());
    }
    Ok(cal)
}

/// Sets the `[mount]` fields of a flight config, keeping every other line.
pub fn write_mount(p: &Path, m: &MountCfg) -> Result<()> {
    let text = if p.exists() {
        std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?
    } else {
        String::new()
    };
    let keys = [
        ("lever_arm_m", format!("[{:.4}, {:.4}, {:.4}]", m.lever_arm_m[0], m.lever_arm_m[1], m.lever_arm_m[2])),
        ("camera_yaw_deg", format!("{:.3}", m.camera_yaw_deg)),
        ("camera_roll_deg", format!("{:.3}", m.camera_roll_deg)),
        ("camera_pitch_deg", format!("{:.3}", m.camera_pitch_deg)),
    ];
    let out = crate::intrinsics::set_table_keys(&text, "mount", &keys)?;
    crate::config::Config::parse(&out).with_context(|| format!("{} after the edit", p.display()))?;
    std::fs::write(p, out).with_context(|| format!("writing {}", p.display()))
}

/// The observations of a recording replayed through the loop it asks for.
fn from_recording(p: &Path, m: &MountArgs) -> Result<()> {
    let rec = crate::cmd_replay::read_input(p)?;
    let args = crate::cmd_replay::ReplayArgs {
        input: p.to_path_buf(),
        json: None,
        report: None,
        plot_format: crate::plot::Format::Svg,
        record: crate::recording::RecordArgs { record: None, record_frames: 1, record_png: false, live: None },
        config: None,
        set: m.set.clone(),
        export_folder: None,
        quiet: m.quiet,
    };
    let crate::cmd_replay::LoopSetup { cfg, scenario, rotation, .. } = crate::cmd_replay::loop_config(&rec, &args)?;
    let configured = cfg.mount;
    let mut obs = Vec::new();
    let pb = crate::cmd_hil::progress_bar(m.quiet, "replay");
    let opts = flowvel_hil::replay::ReplayOptions { scenario: scenario.clone(), ..Default::default() };
    flowvel_hil::replay::replay_observing(
        &rec,
        cfg,
        &opts,
        &mut |f| pb.set_position((f * 1000.0) as u64),
        &mut |rt, out| {
            if let Some(o) = flowvel_runtime::mount_cal::observe(rt, out) {
                obs.push(o);
            }
        },
    )?;
    pb.finish_and_clear();
    let truth = scenario.as_ref().map(Scenario::true_mount);
    report_and_write(
        &format!("recording {}", p.display()),
        &obs,
        &configured,
        rotation,
        truth.as_ref(),
        m.json.as_deref(),
        m.write_config.as_deref(),
    )?;
    Ok(())
}

pub fn run(a: &CalibrateArgs) -> Result<()> {
    match &a.what {
        CalibrateCmd::Mount(m) => {
            if let Some(d) = m.duration {
                anyhow::ensure!(d.is_finite() && d > 0.0, "--duration must be a positive number of seconds, got {d}");
            }
            if let Some(p) = &m.recording {
                return from_recording(p, m);
            }
            let Some(name) = &m.scenario else { anyhow::bail!("give a RECORDING or --scenario NAME") };
            let s = Scenario::load(name)?;
            let opts = HilOptions { duration_s: m.duration, ..HilOptions::default() };
            let (obs, configured) = observations_from_scenario(&s, &opts, m.quiet)?;
            let truth = s.true_mount();
            report_and_write(
                &format!("scenario `{}`", s.name),
                &obs,
                &configured,
                s.camera.rotation,
                Some(&truth),
                m.json.as_deref(),
                m.write_config.as_deref(),
            )?;
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mount_fields_round_trip_and_keep_the_file() {
        let m = CameraMount::nadir_rotated([0.09, -0.03, 0.07].into(), [0.026, -0.035, 0.017].into());
        let f = MountCfg::from_mount(&m);
        let back = f.mount();
        assert!((back.r_cam_body.inverse() * m.r_cam_body).angle() < 1e-12);
        // The old yaw-only meaning: image rotation about the optical axis.
        let yaw = MountCfg { camera_yaw_deg: 10.0, ..MountCfg::default() }.mount();
        let r = nalgebra::UnitQuaternion::from_axis_angle(&nalgebra::Vector3::z_axis(), 10f64.to_radians())
            * CameraMount::nadir(yaw.lever_body).r_cam_body;
        assert!((yaw.r_cam_body.inverse() * r).angle() < 1e-12);
        let dir = std::env::temp_dir().join(format!("flowvel-cal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("flowvel.toml");
        std::fs::write(&p, crate::config::DEFAULT_TOML).unwrap();
        write_mount(&p, &f).unwrap();
        let c = crate::config::Config::load(&p).unwrap();
        assert!((c.mount.lever_arm_m[0] - 0.09).abs() < 1e-9);
        assert!((c.mount.mount().r_cam_body.inverse() * m.r_cam_body).angle() < 1e-4);
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.contains("# T1: camera origin relative to the IMU"), "comments kept");
        assert_eq!(c.pipeline, crate::config::Config::parse(crate::config::DEFAULT_TOML).unwrap().pipeline);
        std::fs::remove_dir_all(&dir).ok();
    }
}
