//! `flowvel study`: the simulation studies of the thesis (SPEC section 10)
//! and the ones beyond it. Each writes a CSV and a PNG into `--out`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

pub mod beyond;
pub mod classify;
pub mod moments;
pub mod sim;
pub mod velocity;

#[cfg(test)]
mod tests;

use sim::{Noise, Sampling, Setup, Stat3};

#[derive(Debug, Args)]
pub struct StudyArgs {
    /// Study to run (see --list), or `all`.
    #[arg(required_unless_present = "list")]
    name: Option<String>,
    /// List the studies and exit.
    #[arg(long)]
    list: bool,
    /// Output folder for the CSV files and the figures.
    #[arg(long, default_value = "out/study")]
    out: PathBuf,
    /// Repetitions per swept value.
    #[arg(long, default_value_t = 400)]
    runs: usize,
    /// Seed of everything random (features, noise).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// How the non-optical sensor errors are drawn.
    #[arg(long, value_enum, default_value_t = Sampling::PerFrame)]
    sampling: Sampling,
    /// Optical noise (normalised units and 1/s); default the thesis's 0.056.
    #[arg(long)]
    optical: Option<f64>,
    /// Figures as SVG (needs no font) or PNG (needs a TrueType font).
    #[arg(long, value_enum, default_value_t = crate::plot::Format::Svg)]
    plot_format: crate::plot::Format,
}

/// What every study gets.
#[derive(Debug)]
pub struct Ctx {
    pub out: PathBuf,
    pub runs: usize,
    pub seed: u64,
    pub noise: Noise,
    /// How figures are written.
    pub figures: crate::plot::Format,
    progress: ProgressBar,
}

impl Ctx {
    pub fn new(out: PathBuf, runs: usize, seed: u64, noise: Noise) -> Self {
        Self { out, runs, seed, noise, figures: crate::plot::Format::Svg, progress: ProgressBar::hidden() }
    }

    /// Starts a progress bar of `total` steps (hidden when stderr is not a terminal).
    pub fn start(&mut self, what: &str, total: u64) {
        let pb = ProgressBar::new(total);
        if let Ok(style) =
            ProgressStyle::with_template("{prefix:>14} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}")
        {
            pb.set_style(style.progress_chars("=> "));
        }
        pb.set_prefix(what.to_string());
        self.progress = pb;
    }

    pub fn tick(&self, n: u64) {
        self.progress.inc(n);
    }

    pub fn done(&self) {
        self.progress.finish_and_clear();
    }

    pub fn path(&self, file: &str) -> PathBuf {
        self.out.join(file)
    }

    /// The file of figure `stem`, with the extension of the figure format.
    pub fn figure(&self, stem: &str) -> PathBuf {
        self.out.join(format!("{stem}.{}", self.figures.ext()))
    }
}

/// A study in the registry.
pub struct Study {
    pub name: &'static str,
    pub title: &'static str,
    pub run: fn(&mut Ctx) -> Result<Vec<PathBuf>>,
}

pub const STUDIES: &[Study] = &[
    Study { name: "5.1", title: "estimate vs number of features", run: velocity::features },
    Study { name: "5.2", title: "tilt 0-180 deg in the x-z plane", run: velocity::tilt },
    Study { name: "5.3", title: "height 0.2-7.65 m", run: velocity::height },
    Study { name: "5.4", title: "height with 10x image area", run: velocity::height_wide },
    Study { name: "5.5", title: "height with w_x = w_y = 0", run: velocity::height_no_xy_rate },
    Study { name: "5.6", title: "feature spread shifted towards a corner", run: velocity::spread },
    Study {
        name: "5.7-5.11",
        title: "sensitivity to each error 0-0.1 (optical, angular rate, height, lever arm, normal)",
        run: velocity::sensitivity,
    },
    Study { name: "5.12", title: "numerical bound [3.39] vs number of features", run: velocity::bound },
    Study {
        name: "5.13-5.14",
        title: "plane classification, three planes at 1/2/3 m, 1 and 10 m/s",
        run: classify::planes,
    },
    Study { name: "5.15-5.16", title: "moving-point classification at 1 and 10 m/s", run: classify::movers },
    Study {
        name: "5.17",
        title: "at v_max over planes at 1 and 2 m with movers, 20 % usable",
        run: classify::vmax_mixed,
    },
    Study {
        name: "3.6-3.8",
        title: "moments of one/two Gaussians and uniform noise vs sample size",
        run: moments::moments,
    },
    Study {
        name: "robust-lut",
        title: "beyond the thesis: robust rejection and the bias lookup table on the 5.1/5.3/5.6 sweeps",
        run: beyond::robust_lut,
    },
];

pub fn run(args: &StudyArgs) -> Result<()> {
    if args.list {
        for s in STUDIES {
            outln!("{:<12} {}", s.name, s.title);
        }
        outln!("{:<12} every study above", "all");
        return Ok(());
    }
    let Some(name) = args.name.as_deref() else { bail!("name a study (see --list)") };
    if args.runs < 2 {
        bail!("--runs {} is too few for a standard deviation (need 2 or more)", args.runs);
    }
    let mut noise = Noise::thesis(args.sampling);
    if let Some(o) = args.optical {
        if !(o.is_finite() && o >= 0.0) {
            bail!("--optical {o} must be a non-negative number");
        }
        noise.optical = o;
    }
    let chosen: Vec<&Study> = if name == "all" {
        STUDIES.iter().collect()
    } else {
        match STUDIES.iter().find(|s| s.name == name) {
            Some(s) => vec![s],
            None => bail!("unknown study '{name}' (see flowvel study --list)"),
        }
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let mut ctx = Ctx::new(args.out.clone(), args.runs, args.seed, noise);
    ctx.figures = args.plot_format;
    for s in chosen {
        eprintln!("study {}: {}", s.name, s.title);
        let files = (s.run)(&mut ctx)?;
        ctx.done();
        for f in files {
            outln!("{}", f.display());
        }
    }
    Ok(())
}

/// One swept value's outcome.
#[derive(Debug, Clone)]
pub struct SweepRow {
    pub value: f64,
    /// Statistics of the IMU-velocity estimate over the successful runs.
    pub est: Stat3,
    pub truth: nalgebra::Vector3<f64>,
    pub bound_mean: f64,
    pub used_mean: f64,
    pub failed: usize,
}

/// Runs `ctx.runs` noisy trials per value in parallel, seeded per
/// (value, run): the same answer on any number of threads.
pub fn sweep(
    ctx: &Ctx,
    values: &[f64],
    stream: u64,
    make: impl Fn(f64) -> (Setup, Noise) + Sync,
) -> Result<Vec<SweepRow>> {
    let mut rows = Vec::with_capacity(values.len());
    for (vi, &value) in values.iter().enumerate() {
        let (setup, noise) = make(value);
        let truth = setup.truth()?;
        let trials: Vec<Option<sim::Trial>> = (0..ctx.runs)
            .into_par_iter()
            .map(|r| {
                let mut rng = flowvel_core::rng::Rng::stream(
                    ctx.seed ^ stream.wrapping_mul(0x9E37_79B9),
                    (vi * ctx.runs + r) as u64,
                );
                sim::trial(&setup, &truth, &noise, &mut rng).ok()
            })
            .collect();
        ctx.tick(ctx.runs as u64);
        let ok: Vec<&sim::Trial> = trials.iter().flatten().collect();
        let est = Stat3::of(&ok.iter().map(|t| t.v_imu).collect::<Vec<_>>());
        let nf = ok.len().max(1) as f64;
        rows.push(SweepRow {
            value,
            est,
            truth: setup.v_imu,
            bound_mean: ok.iter().map(|t| t.bound).sum::<f64>() / nf,
            used_mean: ok.iter().map(|t| t.used as f64).sum::<f64>() / nf,
            failed: trials.len() - ok.len(),
        });
    }
    Ok(rows)
}

/// Writes sweep rows as CSV: value, runs, per component mean and std of the
/// estimate and its truth, then the mean bound and points used.
pub fn write_sweep_csv(path: &Path, xname: &str, rows: &[SweepRow]) -> Result<()> {
    let mut s = format!("{xname},runs_ok,runs_failed,used_mean,mean_vx,std_vx,mean_vy,std_vy,mean_vz,std_vz,true_vx,true_vy,true_vz,bound_mean\n");
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{:.1},{},{},{},{},{},{},{},{},{},{}",
            r.value,
            r.est.n,
            r.failed,
            r.used_mean,
            num(r.est.mean.x),
            num(r.est.std.x),
            num(r.est.mean.y),
            num(r.est.std.y),
            num(r.est.mean.z),
            num(r.est.std.z),
            r.truth.x,
            r.truth.y,
            r.truth.z,
            num(r.bound_mean)
        );
    }
    std::fs::write(path, s).with_context(|| format!("writing {}", path.display()))
}

/// A number for CSV: empty where undefined (no successful run).
pub fn num(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.6e}")
    } else {
        String::new()
    }
}

/// The three-panel figure of a sweep: estimate mean +- std per component, truth dashed.
pub fn sweep_panels(rows: &[SweepRow], xlabel: &str, logx: bool) -> Vec<crate::plot::Panel> {
    use crate::plot::{LinePanel, Panel, Series, COLORS};
    (0..3)
        .map(|c| {
            let axis = ["x", "y", "z"][c];
            Panel::Lines(LinePanel {
                title: format!("v_{axis} (IMU, camera axes)"),
                xlabel: xlabel.to_string(),
                ylabel: format!("v_{axis} [m/s]"),
                logx,
                series: vec![
                    Series::new(
                        "estimate, mean +- std",
                        COLORS[c],
                        rows.iter().map(|r| (r.value, r.est.mean[c], r.est.std[c])).collect(),
                    ),
                    Series::new("truth", COLORS[6], rows.iter().map(|r| (r.value, r.truth[c], 0.0)).collect()).dashed(),
                ],
            })
        })
        .collect()
}
