//! `flowvel track` (one image pair) and `flowvel track-seq` (a sequence the
//! way the loop runs it: detect, track, top up).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use flowvel_vision::features::{FeatureSet, FeatureSetParams, Track};
use flowvel_vision::io::load_gray;
use flowvel_vision::{Detector, LkParams, LkStatus, Pyramid, ShiTomasiParams, Tracker};
use serde::Serialize;

use crate::csvin::read_columns;

/// Front-end settings shared by both commands.
#[derive(Debug, Args, Clone)]
pub struct FrontArgs {
    /// Most corners to detect.
    #[arg(long, default_value_t = 100)]
    max_corners: usize,
    /// Minimum distance between corners, pixels.
    #[arg(long, default_value_t = 10.0)]
    min_distance: f32,
    /// Corner quality relative to the best corner.
    #[arg(long, default_value_t = 0.01)]
    quality: f32,
    /// LK window side, pixels (odd).
    #[arg(long, default_value_t = 21)]
    window: usize,
    /// Pyramid levels above the base (OpenCV's maxLevel).
    #[arg(long, default_value_t = 3)]
    levels: usize,
    /// LK iterations per level.
    #[arg(long, default_value_t = 30)]
    iterations: usize,
    /// LK stopping step, pixels.
    #[arg(long, default_value_t = 0.01)]
    epsilon: f32,
    /// Gaussian weight of the LK window at the finest level, sigma in pixels;
    /// 0 for a uniform window (OpenCV's model). Default: a quarter of the window.
    #[arg(long)]
    sigma: Option<f32>,
    /// Brightness model between the frames: none, gain, bias or gain+bias.
    #[arg(long, default_value = "none")]
    photometric: String,
    /// Smooth the base image by a 3x3 binomial before tracking (reduces pixel locking).
    #[arg(long)]
    prefilter: bool,
}

impl FrontArgs {
    fn lk(&self) -> LkParams {
        LkParams {
            max_iterations: self.iterations,
            epsilon: self.epsilon,
            // check() has rejected an unknown photometric model.
            ..LkParams::configured(self.window, self.levels, self.sigma, &self.photometric).unwrap_or_default()
        }
    }

    fn detect(&self) -> ShiTomasiParams {
        ShiTomasiParams {
            max_corners: self.max_corners,
            quality: self.quality,
            min_distance: self.min_distance,
            ..ShiTomasiParams::default()
        }
    }

    fn check(&self) -> Result<()> {
        if self.max_corners == 0 {
            bail!("--max-corners must be at least 1");
        }
        if !(self.quality > 0.0 && self.quality < 1.0) {
            bail!("--quality {} must be between 0 and 1", self.quality);
        }
        if self.window < 3 || self.window % 2 == 0 {
            bail!("--window {} must be odd and at least 3", self.window);
        }
        if !LkParams::PHOTOMETRIC.contains(&self.photometric.as_str()) {
            bail!("--photometric {:?}: one of {}", self.photometric, LkParams::PHOTOMETRIC.join(", "));
        }
        if let Some(s) = self.sigma {
            if !LkParams::sigma_in_range(self.window, f64::from(s)) {
                bail!("--sigma {s} must be between 0 (uniform window) and the window ({})", self.window);
            }
        }
        if !(self.min_distance >= 0.0 && self.epsilon >= 0.0) {
            bail!("--min-distance and --epsilon must not be negative");
        }
        Ok(())
    }
}

#[derive(Debug, Args)]
pub struct TrackArgs {
    /// First image (PNG, JPEG, PGM; converted to grey).
    prev: PathBuf,
    /// Second image, same size.
    next: PathBuf,
    /// CSV with header x,y of points to track (pixels, origin at the top-left pixel centre);
    /// without it corners are detected in PREV.
    #[arg(long)]
    points: Option<PathBuf>,
    #[command(flatten)]
    front: FrontArgs,
}

pub fn track(args: &TrackArgs) -> Result<()> {
    args.front.check()?;
    let a = load_gray(&args.prev)?;
    let b = load_gray(&args.next)?;
    if (a.width, a.height) != (b.width, b.height) {
        bail!(
            "{} is {}x{} but {} is {}x{}",
            args.prev.display(),
            a.width,
            a.height,
            args.next.display(),
            b.width,
            b.height
        );
    }
    let levels = args.front.levels;
    let mut pa = Pyramid::new(a.width, a.height, levels)?.with_prefilter(args.front.prefilter);
    let mut pb = Pyramid::new(b.width, b.height, levels)?.with_prefilter(args.front.prefilter);
    pa.build(&a.view())?;
    pb.build(&b.view())?;
    let pts: Vec<[f32; 2]> = match &args.points {
        Some(f) => {
            let text = std::fs::read_to_string(f).with_context(|| format!("reading {}", f.display()))?;
            read_columns(&text, &["x", "y"])
                .with_context(|| f.display().to_string())?
                .iter()
                .map(|r| [r[0] as f32, r[1] as f32])
                .collect()
        }
        None => {
            // Corners on the unfiltered image, as goodFeaturesToTrack sees it.
            let mut praw = Pyramid::new(a.width, a.height, 0)?;
            praw.build(&a.view())?;
            let mut d = Detector::new(a.width, a.height, args.front.detect(), args.front.max_corners)?;
            let mut out = Vec::new();
            d.detect(praw.level(0), &[], &[], args.front.max_corners, &mut out)?;
            out
        }
    };
    let mut t = Tracker::new(args.front.lk(), pts.len())?;
    let mut next = pts.clone();
    let mut st = vec![LkStatus::Tracked; pts.len()];
    let mut err = vec![0f32; pts.len()];
    t.track(&pa, &pb, &pts, &mut next, &mut st, &mut err)?;
    let mut s = String::from("x0,y0,x1,y1,status,error\n");
    for i in 0..pts.len() {
        let ok = st[i].is_tracked();
        let _ = writeln!(s, "{},{},{},{},{},{}", pts[i][0], pts[i][1], next[i][0], next[i][1], u8::from(ok), err[i]);
    }
    out!("{s}");
    Ok(())
}

#[derive(Debug, Args)]
pub struct TrackSeqArgs {
    /// Folder of frames, processed in file-name order.
    dir: PathBuf,
    /// Write the timing summary as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Track every point from its last position through all pyramid levels
    /// (OpenCV's calcOpticalFlowPyrLK workload). By default each point
    /// starts at its position plus its last flow (new points: the mean flow)
    /// on level 0 only, and falls back to all levels when it does not
    /// converge near that prediction, as the flight loop does with the IMU.
    #[arg(long)]
    no_predict: bool,
    /// With the prediction: pyramid levels above the base tracked first
    /// (a point not converging within 2^N * 2 px of its prediction falls
    /// back to all levels).
    #[arg(long, default_value_t = 1)]
    first_level: usize,
    /// Top up (detect new corners) only once fewer than this share of
    /// --max-corners features is left, as the loop does (its
    /// `topup_below`): a few lost features do not cost a detection every
    /// frame. 1 tops up whenever one is missing.
    #[arg(long, default_value_t = 0.9)]
    topup_below: f64,
    /// Score the whole of every cell short of features at each top-up,
    /// instead of only the strips that entered the view and the
    /// neighbourhoods of lost features (for comparison).
    #[arg(long)]
    full_topup: bool,
    #[command(flatten)]
    front: FrontArgs,
}

#[derive(Debug, Serialize)]
pub struct Summary3 {
    pub median: f64,
    pub p90: f64,
    pub max: f64,
}

impl Summary3 {
    pub fn of(v: &[f64]) -> Self {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        if s.is_empty() {
            return Self { median: 0.0, p90: 0.0, max: 0.0 };
        }
        let q = |f: f64| s[((s.len() - 1) as f64 * f).round() as usize];
        Self { median: q(0.5), p90: q(0.9), max: s[s.len() - 1] }
    }
}

#[derive(Debug, Serialize)]
struct SeqTimes {
    pyramid: Summary3,
    detect: Summary3,
    /// Detection in the frames with a top-up only.
    detect_when_run: Summary3,
    track: Summary3,
    total: Summary3,
}

/// Per frame (1..), in order: for statistics over repeated runs.
#[derive(Debug, Serialize)]
struct PerFrame {
    pyramid: Vec<f64>,
    track: Vec<f64>,
    detect: Vec<f64>,
    total: Vec<f64>,
    top_up: Vec<bool>,
}

#[derive(Debug, Serialize)]
struct TopUps {
    /// Frames with a top-up.
    frames: usize,
    /// Of those, frames that scored whole cells.
    full: usize,
    /// Pixels scored per top-up, mean.
    mean_scored_px: f64,
}

#[derive(Debug, Serialize)]
struct SeqSummary {
    frames: usize,
    time_ms: SeqTimes,
    mean_features: f64,
    /// Features tracked into each frame (frames 1..).
    tracked: Summary3,
    /// The smallest number tracked into a frame.
    min_tracked: usize,
    top_ups: TopUps,
    /// Times in ms and whether a top-up ran.
    per_frame: PerFrame,
    /// Whether points started at a constant-flow prediction on level 0.
    predicted: bool,
    /// Share of point tracks that fell back to every pyramid level.
    retracked_share: f64,
}

fn frames_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg" | "pgm" | "pnm"))
        })
        .collect();
    v.sort();
    if v.len() < 2 {
        bail!("{} holds {} image(s); need at least 2", dir.display(), v.len());
    }
    Ok(v)
}

pub fn track_seq(args: &TrackSeqArgs) -> Result<()> {
    args.front.check()?;
    if !(0.0..=1.0).contains(&args.topup_below) {
        bail!("--topup-below {} must be within 0..1", args.topup_below);
    }
    let files = frames_in(&args.dir)?;
    let first = load_gray(&files[0])?;
    let (w, h) = (first.width, first.height);
    let params = FeatureSetParams {
        max_features: args.front.max_corners,
        lk: args.front.lk(),
        detect: args.front.detect(),
        incremental: !args.full_topup,
        ..FeatureSetParams::default()
    };
    let mut fs = FeatureSet::new(w, h, params)?.with_prefilter(args.front.prefilter);
    let mut out = String::from("frame,id,x0,y0,x1,y1,status\n");
    let (mut tp, mut td, mut tt, mut tot) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut feats, mut retracked, mut rows_total) = (0usize, 0usize, 0usize);
    let mut rows: Vec<Track> = Vec::with_capacity(args.front.max_corners);
    let first_level = if args.no_predict { params.lk.max_level } else { args.first_level.min(params.lk.max_level) };
    let mut mean_flow = [0f32; 2];
    let (mut tracked, mut n_topup, mut n_full, mut scored) = (Vec::new(), 0usize, 0usize, 0usize);
    let (mut tdr, mut topped_at) = (Vec::new(), Vec::new());
    for (k, f) in files.iter().enumerate() {
        // Decoding is outside the timed work.
        let img = if k == 0 { first.clone() } else { load_gray(f)? };
        if (img.width, img.height) != (w, h) {
            bail!("{} is {}x{}, the sequence is {w}x{h}", f.display(), img.width, img.height);
        }
        let t0 = Instant::now();
        fs.load_frame_levels(&img.view(), first_level)?;
        let t1 = Instant::now();
        let tracks = if args.no_predict {
            fs.track(|p| p)?
        } else {
            let m = mean_flow;
            fs.track_with(|f| {
                let d = if f.age > 0 { f.flow } else { m };
                [f.pos[0] + d[0], f.pos[1] + d[1]]
            })?
        };
        let t2 = Instant::now();
        // The CSV rows are kept outside the timed work.
        rows.clear();
        rows.extend_from_slice(tracks);
        let t2b = Instant::now();
        retracked += fs.last_retracked();
        rows_total += rows.len();
        // The loop's hysteresis: detect once enough features are gone.
        let topped = (fs.features().len() as f64) < args.topup_below * args.front.max_corners as f64;
        if topped {
            fs.top_up(args.front.max_corners)?;
            let r = fs.last_top_up();
            n_topup += 1;
            n_full += usize::from(r.full);
            scored += r.scored_px;
        }
        // The next frame's prediction for new features: the mean flow of the tracked ones.
        let (mut sum, mut n) = ([0f32; 2], 0u32);
        for f in fs.features().iter().filter(|f| f.age > 0) {
            sum = [sum[0] + f.flow[0], sum[1] + f.flow[1]];
            n += 1;
        }
        if n > 0 {
            mean_flow = [sum[0] / n as f32, sum[1] / n as f32];
        }
        let t3 = Instant::now();
        fs.advance();
        feats += fs.features().len();
        if k > 0 {
            for t in &rows {
                let _ = writeln!(
                    out,
                    "{},{},{},{},{},{},{}",
                    k - 1,
                    t.id,
                    t.prev[0],
                    t.prev[1],
                    t.next[0],
                    t.next[1],
                    u8::from(t.status.is_tracked())
                );
            }
        }
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        // The first frame has nothing to track: its full detection is not a steady-state frame.
        if k > 0 {
            tracked.push(rows.iter().filter(|t| t.status.is_tracked()).count() as f64);
            tp.push(ms(t0, t1));
            tt.push(ms(t1, t2));
            td.push(ms(t2b, t3));
            if topped {
                tdr.push(ms(t2b, t3));
            }
            topped_at.push(topped);
            tot.push(ms(t0, t2) + ms(t2b, t3));
        }
    }
    out!("{out}");
    let summary = SeqSummary {
        frames: files.len(),
        time_ms: SeqTimes {
            pyramid: Summary3::of(&tp),
            detect: Summary3::of(&td),
            detect_when_run: Summary3::of(&tdr),
            track: Summary3::of(&tt),
            total: Summary3::of(&tot),
        },
        mean_features: feats as f64 / files.len() as f64,
        tracked: Summary3::of(&tracked),
        min_tracked: tracked.iter().fold(f64::INFINITY, |a, &b| a.min(b)) as usize,
        top_ups: TopUps { frames: n_topup, full: n_full, mean_scored_px: scored as f64 / n_topup.max(1) as f64 },
        per_frame: PerFrame {
            pyramid: tp.clone(),
            track: tt.clone(),
            detect: td.clone(),
            total: tot.clone(),
            top_up: topped_at,
        },
        predicted: !args.no_predict,
        retracked_share: retracked as f64 / rows_total.max(1) as f64,
    };
    if let Some(j) = &args.json {
        std::fs::write(j, serde_json::to_string_pretty(&summary)?)
            .with_context(|| format!("writing {}", j.display()))?;
    }
    eprintln!(
        "{} frames, {:.1} features on average, {} to {} tracked into a frame (median {}); {} top-ups ({} of whole cells, {:.0} px scored on average); per frame (median): pyramid {:.3} ms, track {:.3} ms, detect {:.3} ms, total {:.3} ms; {}",
        summary.frames, summary.mean_features, summary.min_tracked, summary.tracked.max, summary.tracked.median,
        summary.top_ups.frames, summary.top_ups.full, summary.top_ups.mean_scored_px,
        summary.time_ms.pyramid.median, summary.time_ms.track.median, summary.time_ms.detect.median, summary.time_ms.total.median,
        if summary.predicted { format!("predicted, {:.1} % of tracks fell back to all levels", 100.0 * summary.retracked_share) } else { "no prediction, all levels".to_string() }
    );
    Ok(())
}
