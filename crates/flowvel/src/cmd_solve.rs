//! `flowvel solve`: one velocity solve from tracked points on stdin.

use std::io::Read;

use anyhow::{Context, Result};
use clap::Args;
use flowvel_core::{solve_velocity, FeatureMotion, Geometry, Plane, RejectConfig, Rejector, SolveConfig};
use nalgebra::Vector3;
use serde::Serialize;

use crate::csvin::{parse_vec3, read_columns};

#[derive(Debug, Args)]
pub struct SolveArgs {
    /// Plane normal in the camera frame, pointing towards the plane (need not be unit).
    #[arg(long, value_parser = parse_vec3, default_value = "0,0,1", allow_hyphen_values = true)]
    normal: [f64; 3],
    /// Distance of the camera to the plane, metres.
    #[arg(long)]
    distance: f64,
    /// The camera's own angular velocity in the camera frame, rad/s, true sign.
    #[arg(long, value_parser = parse_vec3, default_value = "0,0,0", allow_hyphen_values = true)]
    omega: [f64; 3],
    /// Camera origin relative to the IMU, in camera axes, metres.
    #[arg(long, value_parser = parse_vec3, default_value = "0,0,0", allow_hyphen_values = true)]
    lever: [f64; 3],
    /// Reject moving points and other planes before the solve (backward, robust start).
    #[arg(long)]
    reject: bool,
    /// Flow noise in 1/s for the rejection tests; estimated from the data when absent.
    #[arg(long)]
    flow_sigma: Option<f64>,
    /// Largest accepted tilt between optical axis and plane normal, degrees.
    #[arg(long, default_value_t = 85.0)]
    max_tilt: f64,
}

#[derive(Debug, Serialize)]
struct SolveOut {
    v_cam: [f64; 3],
    v_imu: [f64; 3],
    sigma_min: f64,
    bound: f64,
    cov: [f64; 9],
    used: usize,
    rejected: usize,
}

pub fn run(args: &SolveArgs) -> Result<()> {
    let mut text = String::new();
    std::io::stdin().read_to_string(&mut text).context("reading stdin")?;
    let out = solve_text(&text, args)?;
    outln!("{}", serde_json::to_string(&out)?);
    Ok(())
}

fn solve_text(text: &str, args: &SolveArgs) -> Result<SolveOut> {
    let rows = read_columns(text, &["x", "y", "dx", "dy"])?;
    let points: Vec<FeatureMotion> = rows.iter().map(|r| FeatureMotion::new(r[0], r[1], r[2], r[3])).collect();
    let plane = Plane::new(Vector3::from(args.normal), args.distance)?;
    let g = Geometry { plane, omega_cam: Vector3::from(args.omega), lever_cam: Vector3::from(args.lever) };
    if !(args.max_tilt.is_finite() && (0.0..=90.0).contains(&args.max_tilt)) {
        anyhow::bail!("--max-tilt {} must be between 0 and 90 degrees", args.max_tilt);
    }
    let solve = SolveConfig { max_tilt: args.max_tilt.to_radians(), ..SolveConfig::default() };
    let (sol, rejected) = if args.reject {
        if let Some(s) = args.flow_sigma {
            if !(s.is_finite() && s > 0.0) {
                anyhow::bail!("--flow-sigma {s} must be positive");
            }
        }
        let cfg = RejectConfig { solve, flow_sigma: args.flow_sigma, ..RejectConfig::default() };
        let mut rej = Rejector::new(points.len(), cfg);
        let (sol, stats) = rej.solve_backward(&points, &g)?;
        (sol, stats.rejected())
    } else {
        let sol = solve_velocity(&points, &g, &solve)?;
        (sol, points.len() - sol.used)
    };
    let mut cov = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            cov[3 * r + c] = sol.cov[(r, c)];
        }
    }
    Ok(SolveOut {
        v_cam: sol.v_cam.into(),
        v_imu: sol.v_imu.into(),
        sigma_min: sol.sigma_min,
        bound: sol.bound,
        cov,
        used: sol.used,
        rejected,
    })
}
