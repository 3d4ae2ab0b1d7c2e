//! `flowvel capture`: frames from the camera through the flight code's
//! backend, as PGM files (the Y plane) with their sequence and
//! SensorTimestamp in `frames.csv`. For focus and exposure checks on the
//! drone, and for CI, which plays rendered ground frames through
//! libcamera's virtual camera and tracks them (scripts/libcamera-virtual.sh).

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use crate::config::Config;

#[derive(Debug, Args)]
pub struct CaptureArgs {
    /// Flight configuration (camera section); default: the documented default.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Stop after this many frames.
    #[arg(long, default_value_t = 30)]
    pub frames: u64,
    /// ... or after this many seconds.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Write NNNNNN.pgm (by sequence) and frames.csv here; without it only the summary.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(a: &CaptureArgs) -> Result<()> {
    anyhow::ensure!(a.seconds.is_finite() && a.seconds > 0.0, "--seconds must be positive, got {}", a.seconds);
    anyhow::ensure!(a.frames > 0, "--frames must be at least 1");
    let cfg = match &a.config {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    if let Some(d) = &a.out {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let mut csv = String::from("sequence,sensor_timestamp_ns,width,height,file\n");
    let mut error: Option<anyhow::Error> = None;
    let mut n = 0u64;
    let stats = crate::camera::capture(&cfg, a.seconds, |f| {
        n += 1;
        if let Some(d) = &a.out {
            let name = format!("{:06}.pgm", f.sequence);
            let w = f.width as usize;
            let mut pgm = format!("P5\n{} {}\n255\n", f.width, f.height).into_bytes();
            for row in f.y.chunks(f.stride as usize).take(f.height as usize) {
                pgm.extend_from_slice(row.get(..w).unwrap_or(row));
            }
            if let Err(e) = std::fs::write(d.join(&name), &pgm) {
                error = Some(anyhow::anyhow!("writing {}: {e}", d.join(&name).display()));
                return false;
            }
            let _ = writeln!(csv, "{},{},{},{},{name}", f.sequence, f.sensor_timestamp_ns, f.width, f.height);
        }
        n < a.frames
    })?;
    if let Some(e) = error {
        return Err(e);
    }
    if let Some(d) = &a.out {
        let p = d.join("frames.csv");
        std::fs::write(&p, csv).with_context(|| format!("writing {}", p.display()))?;
    }
    outln!("{stats}");
    for p in crate::camera::problems(&cfg, &stats) {
        eprintln!("warning: {p}");
    }
    anyhow::ensure!(stats.frames > 0, "no frames");
    Ok(())
}
