//! flowvel: optical velocity over ground for a small drone without GPS.
//!
//! Subcommands are tools around the same library code that flies: `solve`
//! for one velocity solve, `study` for the thesis's simulation studies.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

// First: the output macros are used by every module below.
#[macro_use]
mod out;
mod board;
mod camera;
mod cmd_calibrate;
mod cmd_capture;
mod cmd_doctor;
mod cmd_hil;
mod cmd_replay;
mod cmd_run;
mod cmd_solve;
mod cmd_track;
mod config;
mod csvin;
mod intrinsics;
mod led;
mod plot;
mod recording;
mod sonar_bus;
mod study;

#[derive(Debug, Parser)]
#[command(name = "flowvel", version, about = "Optical velocity over ground for a small drone without GPS")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Solve the velocity from tracked points (CSV x,y,dx,dy on stdin; normalised coordinates).
    Solve(cmd_solve::SolveArgs),
    /// Run a simulation study of the thesis (or --list them).
    Study(study::StudyArgs),
    /// Track corners from one image into another (CSV x0,y0,x1,y1,status,error on stdout).
    Track(cmd_track::TrackArgs),
    /// Track through an image sequence as the loop does: detect, track, top up once fewer than
    /// --topup-below remain (CSV tracks on stdout, timing to --json).
    TrackSeq(cmd_track::TrackSeqArgs),
    /// Fly a simulated scenario through the real loop (default: the thesis's square).
    Hil(cmd_hil::HilArgs),
    /// Replay a recording (MCAP from --record, or a plain folder) through the same loop.
    ///
    /// On a simulated clock driven by the recording's timestamps; with truth in the
    /// recording it reports what `flowvel hil` does. A deterministic HIL recording
    /// replays to the same estimates; `--set KEY=VALUE` changes a parameter.
    Replay(cmd_replay::ReplayArgs),
    /// Measure the largest speed still measured within 10 % per height and camera mode.
    Vmax(cmd_hil::VmaxArgs),
    /// Fly: the loop with the real camera, sonar and autopilot (needs the libcamera backend).
    Run(cmd_run::RunArgs),
    /// Check the wiring: autopilot link, sonar, camera, board, rates and values; ArduPilot parameters.
    ///
    /// The autopilot's parameters for the output mode are read back and each is reported OK,
    /// CHANGE or ABSENT, with the firmware version. Exit status: 0 all fine; 1 bad argument or
    /// configuration; 2 a required part (autopilot, configured sonar or camera, board) is
    /// missing; 3 the parts answered but a required ArduPilot parameter is CHANGE or ABSENT.
    Doctor(cmd_doctor::DoctorArgs),
    /// Capture frames through the flight code's camera backend (PGM files + frames.csv).
    Capture(cmd_capture::CaptureArgs),
    /// Validate a configuration file, or print the documented default.
    Config(ConfigArgs),
    /// Calibrate the camera's mount (T1 and rotation) from a flight with rotations.
    Calibrate(cmd_calibrate::CalibrateArgs),
}

#[derive(Debug, clap::Args)]
struct ConfigArgs {
    #[command(subcommand)]
    what: ConfigCmd,
}

#[derive(Debug, Subcommand)]
enum ConfigCmd {
    /// Validate FILE: every problem is listed with its field.
    Check { file: std::path::PathBuf },
    /// Print the documented default configuration.
    Default,
    /// Read a camera calibration (OpenCV FileStorage YAML/JSON, ROS camera_info, Kalibr camchain),
    /// scale it to the stream, print or --write the [camera] fields.
    ImportIntrinsics(intrinsics::ImportArgs),
}

fn config_cmd(a: &ConfigArgs) -> anyhow::Result<()> {
    match &a.what {
        ConfigCmd::Check { file } => {
            let c = config::Config::load(file)?;
            c.runtime()?;
            outln!(
                "{}: ok (output {}, camera {} {}x{} at {} fps)",
                file.display(),
                c.autopilot.output,
                c.camera.mode,
                c.camera.width,
                c.camera.height,
                c.camera.fps
            );
            Ok(())
        }
        ConfigCmd::Default => {
            out!("{}", config::DEFAULT_TOML);
            Ok(())
        }
        ConfigCmd::ImportIntrinsics(a) => intrinsics::import_cmd(a),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Solve(a) => cmd_solve::run(a),
        Command::Study(a) => study::run(a),
        Command::Track(a) => cmd_track::track(a),
        Command::TrackSeq(a) => cmd_track::track_seq(a),
        Command::Hil(a) => cmd_hil::run(a),
        Command::Replay(a) => cmd_replay::run(a),
        Command::Vmax(a) => cmd_hil::vmax(a),
        Command::Doctor(a) => match cmd_doctor::run(a) {
            Ok(cmd_doctor::Verdict::Ok) => Ok(()),
            Ok(cmd_doctor::Verdict::MissingPart) => return ExitCode::from(2),
            Ok(cmd_doctor::Verdict::Parameters) => return ExitCode::from(3),
            Err(e) => Err(e),
        },
        Command::Config(a) => config_cmd(a),
        Command::Run(a) => cmd_run::run(a),
        Command::Capture(a) => cmd_capture::run(a),
        Command::Calibrate(a) => cmd_calibrate::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line, naming the problem and its cause chain.
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
