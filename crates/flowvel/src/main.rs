//! flowvel: optical velocity over ground for a small drone without GPS.
//!
//! Subcommands are tools around the same library code that flies: `solve`
//! for one velocity solve, `study` for the thesis's simulation studies.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd_hil;
mod cmd_solve;
mod cmd_track;
mod csvin;
mod plot;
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
    /// Track through an image sequence as the loop does (CSV tracks on stdout, timing to --json).
    TrackSeq(cmd_track::TrackSeqArgs),
    /// Fly a simulated scenario through the real loop (default: the thesis's square).
    Hil(cmd_hil::HilArgs),
    /// Measure the largest speed still measured within 10 % per height and camera mode.
    Vmax(cmd_hil::VmaxArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Solve(a) => cmd_solve::run(a),
        Command::Study(a) => study::run(a),
        Command::Track(a) => cmd_track::track(a),
        Command::TrackSeq(a) => cmd_track::track_seq(a),
        Command::Hil(a) => cmd_hil::run(a),
        Command::Vmax(a) => cmd_hil::vmax(a),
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
