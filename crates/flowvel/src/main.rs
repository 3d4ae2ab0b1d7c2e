//! flowvel: optical velocity over ground for a small drone without GPS.
//!
//! Subcommands are tools around the same library code that flies: `solve`
//! for one velocity solve, `study` for the thesis's simulation studies.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod cmd_solve;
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
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Solve(a) => cmd_solve::run(a),
        Command::Study(a) => study::run(a),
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
