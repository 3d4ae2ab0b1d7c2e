//! The tracked feature set: ids and ages across frames, lost points
//! dropped, and an even spread kept by topping up per grid cell (the
//! velocity solve is biased by an off-centre spread, SPEC section 5, fig. 5.6).
//!
//! One frame is `load_frame` (pyramid of the new frame), `track` (the
//! features of the previous frame into it), `top_up` (new corners only in
//! cells short of their share, and there only where the image is new; the
//! caller decides when the budget allows) and `advance` (the new pyramid
//! becomes the previous one: a swap).

use crate::detect::{Detector, Rect, ShiTomasiParams};
use crate::lk::{LkParams, LkStatus, Tracker};
use crate::pyramid::Pyramid;
use crate::{GrayView, VisionError};

/// Settings of the feature set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureSetParams {
    /// Features kept at most (and aimed for).
    pub max_features: usize,
    /// Grid for the even spread: columns and rows.
    pub grid_cols: usize,
    pub grid_rows: usize,
    pub lk: LkParams,
    pub detect: ShiTomasiParams,
    /// Tracks whose mean absolute window difference exceeds this (grey
    /// levels, 0..255) are dropped as [`LkStatus::LargeResidual`]: LK itself
    /// happily "tracks" into a black frame.
    pub max_residual: f32,
    /// When a frame is loaded with fewer levels than `lk.max_level` (the
    /// positions are predicted), a point is accepted from those levels only
    /// if LK converged within this many pixels (times 2^levels) of its
    /// prediction; the others are tracked again through every level, which
    /// are then built. A prediction that is off by more than this (a point
    /// on another plane, a mover) costs a second search; when both searches
    /// converge, the better match (lower residual) is kept. On flat or
    /// repetitive texture LK can still settle on a false match near a wrong
    /// prediction (2 of 40 points 13 px off, `tests/fallback.rs`, with one
    /// coarse level): the solve's outlier rejection sees those.
    pub fallback_radius: f32,
    /// Top up incrementally (see [`FeatureSet::top_up`]): score only the
    /// strips that entered the view since the last top-up and the
    /// neighbourhoods of features lost inside it, not whole cells.
    pub incremental: bool,
    /// After an incremental top-up the short cells are scored in full while
    /// fewer than this share of `max_features` remain (0: never).
    pub full_below: f32,
}

impl Default for FeatureSetParams {
    fn default() -> Self {
        Self {
            max_features: 100,
            grid_cols: 4,
            grid_rows: 3,
            lk: LkParams::default(),
            detect: ShiTomasiParams::default(),
            max_residual: 40.0,
            fallback_radius: 2.0,
            incremental: true,
            full_below: 0.5,
        }
    }
}

/// One feature followed from the previous frame into the current one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    pub id: u64,
    /// Frames this feature has been tracked so far (0: detected in the previous frame).
    pub age: u32,
    pub prev: [f32; 2],
    pub next: [f32; 2],
    pub status: LkStatus,
    /// Mean absolute intensity difference over the window.
    pub error: f32,
}

/// A feature of the current frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feature {
    pub id: u64,
    pub age: u32,
    pub pos: [f32; 2],
    /// Displacement over the last frame, pixels (zero when new): a
    /// constant-velocity prediction for the next one.
    pub flow: [f32; 2],
}

/// What the last [`FeatureSet::top_up`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TopUpReport {
    /// Whether only the new parts of the image were scored.
    pub incremental: bool,
    /// Whether the short cells were scored in full (first frame, motion
    /// unknown, or fewer than `full_below` features after the incremental pass).
    pub full: bool,
    /// Pixels scored (with the detector's margins).
    pub scored_px: usize,
    pub added: usize,
    /// Whether short cells were left for the next call (a full pass capped
    /// by [`FeatureSet::set_full_pass_cells`]).
    pub partial: bool,
    /// Whether the entering strips were cut to [`FeatureSet::set_strip_cap`].
    pub strips_capped: bool,
}

/// Strips are this much wider than the estimated entry, pixels: for the
/// error of the motion estimate and its extrapolation to the image corners.
const STRIP_MARGIN: usize = 2;

/// The workspace of the whole front end for one frame size.
#[derive(Debug, Clone)]
pub struct FeatureSet {
    params: FeatureSetParams,
    /// Features kept at most (`params.max_features` unless a loop short of
    /// time lowered it, [`FeatureSet::set_target`]).
    target: usize,
    /// Short cells a full pass scores at most per call, and the cell the
    /// next capped pass starts at (so a cell without corners cannot hold
    /// the others back).
    full_cells: usize,
    full_from: usize,
    /// Pixels the entering strips of one incremental top-up score at most
    /// ([`FeatureSet::set_strip_cap`]).
    strip_cap: usize,
    width: usize,
    height: usize,
    prev: Pyramid,
    next: Pyramid,
    has_prev: bool,
    loaded: bool,
    tracker: Tracker,
    detector: Detector,
    feats: Vec<Feature>,
    pts: Vec<[f32; 2]>,
    guess: Vec<[f32; 2]>,
    /// The predictions, kept for the fallback test.
    guess0: Vec<[f32; 2]>,
    /// Points tracked again through every level, and their scratch buffers.
    retry: Vec<usize>,
    sub_pts: Vec<[f32; 2]>,
    sub_next: Vec<[f32; 2]>,
    sub_status: Vec<LkStatus>,
    sub_err: Vec<f32>,
    /// Levels the loaded frame was built with (`0..=loaded_level`).
    loaded_level: usize,
    retried: usize,
    status: Vec<LkStatus>,
    err: Vec<f32>,
    tracks: Vec<Track>,
    new_pts: Vec<[f32; 2]>,
    cell_count: Vec<usize>,
    next_id: u64,
    /// Exposure times the caller stamped on the previous and the loaded frame.
    prev_t: Option<u64>,
    next_t: Option<u64>,
    /// Pixels of new image that entered across the left, right, top and
    /// bottom edges since the last top-up (summed per frame from the motion
    /// of the tracks).
    enter: [f32; 4],
    /// Where features were lost inside the image since the last top-up,
    /// moved along with the image every frame.
    holes: Vec<[f32; 2]>,
    /// The loaded frame's motion from the previous one is known (`track`).
    motion_known: bool,
    /// A top-up ran on the loaded frame.
    synced: bool,
    /// Some frame since the last top-up has no motion estimate (or there
    /// was no top-up yet): the next one scores whole cells.
    stale: bool,
    /// Residuals of the motion fit (and a copy to take the median of).
    resid: Vec<f32>,
    resid_sorted: Vec<f32>,
    /// Cells of the hole grid (side `hole_cell`) to score.
    hole_grid: Vec<bool>,
    hole_cell: usize,
    hole_cols: usize,
    regions: Vec<Rect>,
    cell_regions: Vec<Rect>,
    report: TopUpReport,
}

impl FeatureSet {
    pub fn new(width: usize, height: usize, params: FeatureSetParams) -> Result<Self, VisionError> {
        if params.max_features == 0 || params.grid_cols == 0 || params.grid_rows == 0 {
            return Err(VisionError::BadParameter("max_features and grid must be positive"));
        }
        if params.fallback_radius.is_nan() || params.fallback_radius < 0.0 {
            return Err(VisionError::BadParameter("fallback_radius must be a non-negative number of pixels"));
        }
        if !(0.0..=1.0).contains(&params.full_below) {
            return Err(VisionError::BadParameter("full_below must be within 0..1"));
        }
        let n = params.max_features;
        let detect = ShiTomasiParams { max_corners: params.detect.max_corners.max(n), ..params.detect };
        let hole_cell = (params.detect.min_distance.ceil() as usize).clamp(8, 64);
        let (hole_cols, hole_rows) = (width.div_ceil(hole_cell), height.div_ceil(hole_cell));
        Ok(Self {
            params,
            target: n,
            full_cells: usize::MAX,
            full_from: 0,
            strip_cap: usize::MAX,
            width,
            height,
            prev: Pyramid::new(width, height, params.lk.max_level)?,
            next: Pyramid::new(width, height, params.lk.max_level)?,
            has_prev: false,
            loaded: false,
            tracker: Tracker::new(params.lk, n)?,
            detector: Detector::new(width, height, detect, 2 * n)?,
            feats: Vec::with_capacity(n),
            pts: Vec::with_capacity(n),
            guess: Vec::with_capacity(n),
            guess0: Vec::with_capacity(n),
            retry: Vec::with_capacity(n),
            sub_pts: Vec::with_capacity(n),
            sub_next: Vec::with_capacity(n),
            sub_status: Vec::with_capacity(n),
            sub_err: Vec::with_capacity(n),
            loaded_level: params.lk.max_level,
            retried: 0,
            status: Vec::with_capacity(n),
            err: Vec::with_capacity(n),
            tracks: Vec::with_capacity(n),
            new_pts: Vec::with_capacity(n),
            cell_count: vec![0; params.grid_cols * params.grid_rows],
            next_id: 0,
            prev_t: None,
            next_t: None,
            enter: [0.0; 4],
            holes: Vec::with_capacity(2 * n),
            motion_known: false,
            synced: false,
            stale: true,
            resid: Vec::with_capacity(n),
            resid_sorted: Vec::with_capacity(n),
            hole_grid: vec![false; hole_cols * hole_rows],
            hole_cell,
            hole_cols,
            regions: Vec::with_capacity(4 + hole_cols * hole_rows),
            cell_regions: Vec::with_capacity(4 + hole_cols * hole_rows),
            report: TopUpReport::default(),
        })
    }

    /// Smooths each frame's base image before tracking (see
    /// [`Pyramid::with_prefilter`]); detection then sees the smoothed image too.
    pub fn with_prefilter(mut self, on: bool) -> Self {
        self.prev = self.prev.with_prefilter(on);
        self.next = self.next.with_prefilter(on);
        self
    }

    pub fn params(&self) -> &FeatureSetParams {
        &self.params
    }

    /// Features in the current frame.
    pub fn features(&self) -> &[Feature] {
        &self.feats
    }

    /// The tracks of the last `track` call.
    pub fn tracks(&self) -> &[Track] {
        &self.tracks
    }

    /// The pyramid of the newest frame.
    pub fn current_pyramid(&self) -> &Pyramid {
        &self.next
    }

    /// Builds the pyramid of a new frame.
    pub fn load_frame(&mut self, frame: &GrayView<'_>) -> Result<(), VisionError> {
        self.load_frame_levels(frame, self.params.lk.max_level)
    }

    /// Builds the new frame's pyramid only up to `max_level` and tracks with
    /// at most that many levels into it: for frames whose feature positions
    /// are predicted well (IMU prediction), where coarse levels add nothing.
    pub fn load_frame_levels(&mut self, frame: &GrayView<'_>, max_level: usize) -> Result<(), VisionError> {
        let l = max_level.min(self.params.lk.max_level);
        self.next.build_images(frame, l)?;
        self.loaded_level = l;
        self.loaded = true;
        self.next_t = None;
        self.motion_known = false;
        self.synced = false;
        Ok(())
    }

    /// Stamps the loaded frame with its time (e.g. its exposure, µs). The
    /// stamps travel with the images through [`FeatureSet::advance`], so a
    /// caller reads the interval of exactly the two images it tracked
    /// between from [`FeatureSet::frame_times`], never from a separate copy.
    pub fn stamp(&mut self, t_us: u64) {
        if self.loaded {
            self.next_t = Some(t_us);
        }
    }

    /// The previous frame's stamp, while there is a previous frame.
    pub fn previous_time(&self) -> Option<u64> {
        self.prev_t.filter(|_| self.has_prev)
    }

    /// `(previous, loaded)` frame stamps, when both frames were stamped.
    pub fn frame_times(&self) -> Option<(u64, u64)> {
        match (self.has_prev && self.loaded, self.prev_t, self.next_t) {
            (true, Some(a), Some(b)) => Some((a, b)),
            _ => None,
        }
    }

    /// Pixels scored by the last [`FeatureSet::top_up`] (0 when it found
    /// nothing to do): its work, for cost models.
    pub fn last_top_up_px(&self) -> usize {
        self.report.scored_px
    }

    /// Tracks the features into the loaded frame, starting each search at
    /// `predict(position)` (the identity, or a position predicted from the
    /// gyro and velocity). Lost features are dropped; the rest age by one.
    pub fn track(&mut self, predict: impl Fn([f32; 2]) -> [f32; 2]) -> Result<&[Track], VisionError> {
        self.track_with(|f| predict(f.pos))
    }

    /// As [`FeatureSet::track`], the prediction made from the whole feature
    /// (e.g. its position plus its last flow).
    pub fn track_with(&mut self, predict: impl Fn(&Feature) -> [f32; 2]) -> Result<&[Track], VisionError> {
        self.tracks.clear();
        self.retried = 0;
        if !(self.has_prev && self.loaded) || self.feats.is_empty() {
            return Ok(&self.tracks);
        }
        self.pts.clear();
        self.guess.clear();
        self.guess0.clear();
        self.status.clear();
        self.err.clear();
        for f in &self.feats {
            let g = predict(f);
            self.pts.push(f.pos);
            self.guess.push(g);
            self.guess0.push(g);
            self.status.push(LkStatus::Tracked);
            self.err.push(0.0);
        }
        let full = self.params.lk.max_level;
        let first = self.loaded_level.min(full);
        self.tracker.set_max_level(first);
        self.tracker.track(&self.prev, &self.next, &self.pts, &mut self.guess, &mut self.status, &mut self.err)?;
        if first < full {
            self.retrack_far(first, full)?;
        }
        let (w, h) = (self.width as f32, self.height as f32);
        let mut keep = 0;
        for i in 0..self.feats.len() {
            let f = self.feats[i];
            let q = self.guess[i];
            let mut st = self.status[i];
            // Points whose window centre left the image are lost, as OpenCV's status.
            if st.is_tracked() && !(q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= w - 1.0 && q[1] <= h - 1.0) {
                st = LkStatus::OutOfImage;
            }
            if st.is_tracked() && (self.err[i].is_nan() || self.err[i] > self.params.max_residual) {
                st = LkStatus::LargeResidual;
            }
            self.tracks.push(Track { id: f.id, age: f.age, prev: f.pos, next: q, status: st, error: self.err[i] });
            if st.is_tracked() {
                let flow = [q[0] - f.pos[0], q[1] - f.pos[1]];
                self.feats[keep] = Feature { id: f.id, age: f.age + 1, pos: q, flow };
                keep += 1;
            }
        }
        self.feats.truncate(keep);
        self.note_motion();
        Ok(&self.tracks)
    }

    /// The image motion from the previous frame to the loaded one: an
    /// affine map fitted to the tracks by least squares, refitted without
    /// those more than max(0.5 px, 3 x the median residual) off it (movers,
    /// false matches). Fewer than 6 tracks (or all on a line): the mean
    /// translation. `None` without tracks.
    fn fit_motion(&mut self) -> Option<[f64; 6]> {
        let first = fit_affine(&self.tracks, |_| true)?;
        self.resid.clear();
        self.resid_sorted.clear();
        for t in &self.tracks {
            let r = if t.status.is_tracked() {
                let q = apply(&first, t.prev);
                (q[0] - f64::from(t.next[0])).hypot(q[1] - f64::from(t.next[1])) as f32
            } else {
                f32::INFINITY
            };
            self.resid.push(r);
            if r.is_finite() {
                self.resid_sorted.push(r);
            }
        }
        let mid = self.resid_sorted.len() / 2;
        let med = *self.resid_sorted.select_nth_unstable_by(mid, f32::total_cmp).1;
        let tol = (3.0 * med).max(0.5);
        let resid = &self.resid;
        Some(fit_affine(&self.tracks, |i| resid[i] <= tol).unwrap_or(first))
    }

    /// Adds the last frame's motion to what entered the view and moves the
    /// holes along; marks the features lost inside the image as new holes.
    fn note_motion(&mut self) {
        let Some(m) = self.fit_motion() else {
            return;
        };
        self.motion_known = true;
        let (w1, h1) = ((self.width - 1) as f64, (self.height - 1) as f64);
        // The previous frame's corners in the new one: what lies beyond its edges is new.
        let (c00, c10, c01, c11) = (
            apply(&m, [0.0, 0.0]),
            apply(&m, [w1 as f32, 0.0]),
            apply(&m, [0.0, h1 as f32]),
            apply(&m, [w1 as f32, h1 as f32]),
        );
        let depth = [c00[0].max(c01[0]), w1 - c10[0].min(c11[0]), c00[1].max(c10[1]), h1 - c01[1].min(c11[1])];
        for (e, d) in self.enter.iter_mut().zip(depth) {
            // A NaN from a degenerate fit makes the strip the whole side.
            let d = if d.is_nan() { f64::from(u16::MAX) } else { d.max(0.0) };
            *e = (*e + d as f32).min(f32::from(u16::MAX));
        }
        let md = f64::from(self.params.detect.min_distance);
        let inside = |q: [f64; 2]| q[0] > -md && q[1] > -md && q[0] < w1 + md && q[1] < h1 + md;
        let mut keep = 0;
        for i in 0..self.holes.len() {
            let q = apply(&m, self.holes[i]);
            if inside(q) {
                self.holes[keep] = [q[0] as f32, q[1] as f32];
                keep += 1;
            }
        }
        self.holes.truncate(keep);
        for t in &self.tracks {
            // Features that left the image leave nothing worth filling behind.
            if t.status.is_tracked() || t.status == LkStatus::OutOfImage {
                continue;
            }
            let q = apply(&m, t.prev);
            if !inside(q) {
                continue;
            }
            if self.holes.len() == self.holes.capacity() {
                // Too many losses to keep track of: score whole cells next time.
                self.stale = true;
                break;
            }
            self.holes.push([q[0] as f32, q[1] as f32]);
        }
    }

    /// The fallback of [`FeatureSetParams::fallback_radius`]: points that did
    /// not converge near their prediction on levels `0..=first` are tracked
    /// again from the prediction through all levels.
    fn retrack_far(&mut self, first: usize, full: usize) -> Result<(), VisionError> {
        let radius = self.params.fallback_radius * (1u32 << first.min(16)) as f32;
        self.retry.clear();
        // A point predicted out of view, or within half a window of its
        // edge, is not searched again: its window reaches past the image,
        // where the border fill and not the scene decides the match, and a
        // search through every level ends where the first one did or
        // outside (dash200: 88 % of the retries, each one a 4-level search
        // of up to 30 iterations a level, at speed 1-2 a frame).
        let half = (self.params.lk.window / 2) as f32;
        let (w1, h1) = ((self.width - 1) as f32 - half, (self.height - 1) as f32 - half);
        for i in 0..self.pts.len() {
            let (q, g) = (self.guess[i], self.guess0[i]);
            if !(g[0] >= half && g[1] >= half && g[0] <= w1 && g[1] <= h1) {
                continue;
            }
            let d2 = (q[0] - g[0]).powi(2) + (q[1] - g[1]).powi(2);
            // NaN distances fail the test too.
            if !(self.status[i] == LkStatus::Tracked && d2 <= radius * radius) {
                self.retry.push(i);
            }
        }
        self.retried = self.retry.len();
        if self.retry.is_empty() {
            return Ok(());
        }
        self.prev.extend_to(full);
        self.next.extend_to(full);
        self.sub_pts.clear();
        self.sub_next.clear();
        self.sub_status.clear();
        self.sub_err.clear();
        for &i in &self.retry {
            self.sub_pts.push(self.pts[i]);
            self.sub_next.push(self.guess0[i]);
            self.sub_status.push(LkStatus::Tracked);
            self.sub_err.push(0.0);
        }
        self.tracker.set_max_level(full);
        self.tracker.track(
            &self.prev,
            &self.next,
            &self.sub_pts,
            &mut self.sub_next,
            &mut self.sub_status,
            &mut self.sub_err,
        )?;
        for (k, &i) in self.retry.iter().enumerate() {
            // Two LK minima for one point when the fine levels converged,
            // only far from the prediction: keep the better match.
            let (s1, e1, s2, e2) = (self.status[i], self.err[i], self.sub_status[k], self.sub_err[k]);
            let keep_first = match (s1 == LkStatus::Tracked, s2.is_tracked()) {
                (true, true) => e1 <= e2 || e2.is_nan(),
                (true, false) => true,
                _ => false,
            };
            if keep_first {
                continue;
            }
            self.guess[i] = self.sub_next[k];
            self.status[i] = self.sub_status[k];
            self.err[i] = self.sub_err[k];
        }
        Ok(())
    }

    /// Features of the last [`FeatureSet::track`] that were tracked again
    /// through every level (see [`FeatureSetParams::fallback_radius`]).
    pub fn last_retracked(&self) -> usize {
        self.retried
    }

    fn cell_of(&self, p: [f32; 2]) -> usize {
        let cx = ((p[0].max(0.0) / self.width as f32 * self.params.grid_cols as f32) as usize)
            .min(self.params.grid_cols - 1);
        let cy = ((p[1].max(0.0) / self.height as f32 * self.params.grid_rows as f32) as usize)
            .min(self.params.grid_rows - 1);
        cy * self.params.grid_cols + cx
    }

    fn cell_rect(&self, c: usize) -> Rect {
        let (cx, cy) = (c % self.params.grid_cols, c / self.params.grid_cols);
        let (gc, gr) = (self.params.grid_cols, self.params.grid_rows);
        Rect {
            x0: cx * self.width / gc,
            y0: cy * self.height / gr,
            x1: (cx + 1) * self.width / gc,
            y1: (cy + 1) * self.height / gr,
        }
    }

    /// Detects up to `budget` new features in the loaded frame, only in grid
    /// cells holding fewer than their share (`max_features / cells`, rounded
    /// up), at least `min_distance` from every feature. Returns how many
    /// were added.
    ///
    /// Where it looks (with `incremental`, the default): only at what is new
    /// since the last top-up, the parts of the short cells inside
    ///  - the strips that entered the view, per edge the sum over the frames
    ///    since of how far the previous frame's corners moved inwards (from
    ///    the affine motion of the tracks), widened by the detector's
    ///    `border` (the band it could not report from) and 2 px;
    ///  - squares of side 2 (`min_distance` + 1) around the features lost
    ///    inside the image (moved along with the image since), in cells of
    ///    about `min_distance` (the discs their presence kept free).
    ///
    /// Each call is the detector's goodFeaturesToTrack rule restricted to
    /// those regions. Whole short cells are scored instead when the motion
    /// of some frame since the last top-up is unknown (the first frame,
    /// after [`FeatureSet::reset`], a frame not tracked or without tracks)
    /// and, after the incremental pass, while fewer than `full_below` x
    /// `max_features` features remain (the ground was not new but became
    /// trackable, or many features were lost at once). Corners passed over
    /// once stay passed over until they enter a hole or a full pass: a
    /// corner not taken because its cell had its share, or below the quality
    /// threshold of a strip with a stronger corner, is not looked at again
    /// while it drifts across the image. The strips and holes are used up by
    /// every call, also when there is no room.
    pub fn top_up(&mut self, budget: usize) -> Result<usize, VisionError> {
        self.report = TopUpReport::default();
        self.regions.clear();
        if !self.loaded {
            return Ok(0);
        }
        let incremental = self.params.incremental && self.motion_known && !self.stale;
        let room = self.target.saturating_sub(self.feats.len()).min(budget);
        let mut added = 0;
        if room > 0 && incremental {
            self.build_regions();
            added += self.top_up_cells(room, true)?;
            self.report.incremental = true;
        }
        let few = (self.feats.len() as f32) < self.params.full_below * self.target as f32;
        if room > added && (!incremental || few) {
            added += self.top_up_cells(room - added, false)?;
            self.report.full = true;
        }
        self.report.added = added;
        self.enter = [0.0; 4];
        self.holes.clear();
        // Cells a capped full pass did not reach get theirs next call.
        self.stale = self.report.partial;
        self.synced = true;
        Ok(added)
    }

    /// How many features to keep, at most `max_features` and at least 1:
    /// a loop short of time tracks fewer (tracking and solving cost per
    /// feature). Features beyond a lowered target are dropped evenly over
    /// the list (old and new, everywhere in the image), not by position,
    /// so the spread of what remains is kept.
    pub fn set_target(&mut self, n: usize) {
        self.target = n.clamp(1, self.params.max_features);
        let len = self.feats.len();
        if len <= self.target {
            return;
        }
        let excess = len - self.target;
        let mut keep = 0;
        for i in 0..len {
            // Drop index i when it is the next of `excess` evenly spaced ones.
            let dropped_before = i * excess / len;
            let dropped_after = (i + 1) * excess / len;
            if dropped_after == dropped_before {
                self.feats[keep] = self.feats[i];
                keep += 1;
            }
        }
        self.feats.truncate(keep);
    }

    /// Caps the units one full pass scores (at least 1; `usize::MAX`, the
    /// default, for all): a full pass costs per pixel, and on a slow core
    /// the whole image is several frame intervals, so a loop short of time
    /// spreads it over frames. Capped, the unit is a quarter of a short cell
    /// ([`FeatureSet::pass_unit_px`]), visited across the cells before the
    /// next quarter of any: a whole cell of a 640x480 grid of 4x3 is about
    /// 1.1 ms on a Pi-class core (`dash200` at --cpu-scale 8), most of the
    /// time a starving frame has left. Until every short unit had its turn
    /// the next call scores whole regions again.
    pub fn set_full_pass_cells(&mut self, k: usize) {
        self.full_cells = k.max(1);
    }

    /// Caps the pixels the entering strips of the next incremental top-ups
    /// score (`usize::MAX`, the default: no cap). The strips of the frames
    /// since the last top-up add up, so a top-up deferred for time costs
    /// more when it runs, and one a starving loop cannot defer may not fit
    /// the frame. Cut, each strip keeps the rows at its edge, which entered
    /// last and stay in view longest, at least its border band plus a few
    /// rows; the corners of the cut rows are passed over (found again only
    /// by a hole or a full pass).
    pub fn set_strip_cap(&mut self, px: usize) {
        self.strip_cap = px;
    }

    /// Pixels of one unit of a capped full pass (a quarter grid cell, see
    /// [`FeatureSet::set_full_pass_cells`]).
    pub fn pass_unit_px(&self) -> usize {
        (self.width / self.params.grid_cols / 2) * (self.height / self.params.grid_rows / 2)
    }

    /// The current target (see [`FeatureSet::set_target`]).
    pub fn target(&self) -> usize {
        self.target
    }

    /// What the last [`FeatureSet::top_up`] did.
    pub fn last_top_up(&self) -> TopUpReport {
        self.report
    }

    /// The regions the last incremental top-up looked in (strips and holes,
    /// before they were cut into cells; empty after a full one).
    pub fn last_regions(&self) -> &[Rect] {
        &self.regions
    }

    /// The strips (top and bottom across the whole width, left and right
    /// between them) and the hole cells, merged into runs along each row of
    /// the hole grid and cut to the inside of the strips: no pixel in two
    /// regions.
    fn build_regions(&mut self) {
        let (w, h) = (self.width, self.height);
        let bd = self.params.detect.border;
        let strip = |d: f32, lim: usize| {
            if d > 0.25 {
                (d.ceil() as usize).saturating_add(bd + STRIP_MARGIN).min(lim)
            } else {
                0
            }
        };
        let mut top = strip(self.enter[2], h);
        let mut bottom = strip(self.enter[3], h - top);
        let mut left = strip(self.enter[0], w);
        let mut right = strip(self.enter[1], w - left);
        let area = (top + bottom) * w + (left + right) * (h - top - bottom);
        if area > self.strip_cap {
            let keep = self.strip_cap as f64 / area as f64;
            // Never thinner than the band the detector cannot report from, plus 4 rows.
            let cut = |d: usize| d.min(((d as f64 * keep) as usize).max(bd + STRIP_MARGIN + 4));
            (top, bottom, left, right) = (cut(top), cut(bottom), cut(left), cut(right));
            self.report.strips_capped = true;
        }
        let inner = Rect { x0: left, y0: top, x1: w - right, y1: h - bottom };
        for r in [
            Rect { x0: 0, y0: 0, x1: w, y1: top },
            Rect { x0: 0, y0: h - bottom, x1: w, y1: h },
            Rect { x0: 0, y0: top, x1: left, y1: h - bottom },
            Rect { x0: w - right, y0: top, x1: w, y1: h - bottom },
        ] {
            if !r.is_empty() {
                self.regions.push(r);
            }
        }
        if self.holes.is_empty() || inner.is_empty() {
            return;
        }
        let (hc, cols) = (self.hole_cell, self.hole_cols);
        let rows = self.hole_grid.len() / cols;
        let r = self.params.detect.min_distance + 1.0;
        for p in &self.holes {
            let span = |a: f32, n: usize| {
                let lo = ((a - r).max(0.0) as usize / hc).min(n - 1);
                let hi = ((a + r).max(0.0) as usize / hc).min(n - 1);
                lo..=hi
            };
            for gy in span(p[1], rows) {
                for gx in span(p[0], cols) {
                    self.hole_grid[gy * cols + gx] = true;
                }
            }
        }
        for gy in 0..rows {
            let mut gx = 0;
            while gx < cols {
                if !self.hole_grid[gy * cols + gx] {
                    gx += 1;
                    continue;
                }
                let start = gx;
                while gx < cols && self.hole_grid[gy * cols + gx] {
                    self.hole_grid[gy * cols + gx] = false;
                    gx += 1;
                }
                let run = Rect { x0: start * hc, y0: gy * hc, x1: (gx * hc).min(w), y1: ((gy + 1) * hc).min(h) };
                let q = run.intersect(&inner);
                if !q.is_empty() && self.regions.len() < self.regions.capacity() {
                    self.regions.push(q);
                }
            }
        }
    }

    /// Detects in every cell short of its share, in the part of it inside
    /// the incremental regions (`within_regions`) or in all of it.
    fn top_up_cells(&mut self, room: usize, within_regions: bool) -> Result<usize, VisionError> {
        let cells = self.cell_count.len();
        let share = self.target.div_ceil(cells);
        self.cell_count.fill(0);
        for i in 0..self.feats.len() {
            let c = self.cell_of(self.feats[i].pos);
            self.cell_count[c] += 1;
        }
        self.pts.clear();
        self.pts.extend(self.feats.iter().map(|f| f.pos));
        let mut added = 0;
        // A capped full pass scores quarter cells, unit u being quarter
        // u / cells of cell u % cells (see `set_full_pass_cells`).
        let quarters = !within_regions && self.full_cells != usize::MAX;
        let units = if quarters { 4 * cells } else { cells };
        let (mut scored, start) = (0, if within_regions { 0 } else { self.full_from % units });
        for k in 0..units {
            let u = (start + k) % units;
            let c = u % cells;
            if added >= room {
                break;
            }
            let missing = share.saturating_sub(self.cell_count[c]).min(room - added);
            if missing == 0 {
                continue;
            }
            if !within_regions {
                if scored == self.full_cells {
                    self.report.partial = true;
                    self.full_from = u;
                    break;
                }
                scored += 1;
            }
            let rect = if quarters { quarter(self.cell_rect(c), u / cells) } else { self.cell_rect(c) };
            self.cell_regions.clear();
            if within_regions {
                for r in &self.regions {
                    let q = r.intersect(&rect);
                    if !q.is_empty() {
                        self.cell_regions.push(q);
                    }
                }
                // Nothing new in this cell (an empty list would mean the whole image).
                if self.cell_regions.is_empty() {
                    continue;
                }
            } else {
                self.cell_regions.push(rect);
            }
            self.new_pts.clear();
            let n =
                self.detector.detect(self.next.level(0), &self.cell_regions, &self.pts, missing, &mut self.new_pts)?;
            self.report.scored_px += self.detector.last_scored();
            for k in 0..n {
                let p = self.new_pts[k];
                self.feats.push(Feature { id: self.next_id, age: 0, pos: p, flow: [0.0; 2] });
                self.pts.push(p);
                self.next_id += 1;
            }
            self.cell_count[c] += n;
            added += n;
        }
        Ok(added)
    }

    /// The loaded frame becomes the previous one.
    pub fn advance(&mut self) {
        if self.loaded {
            // A frame whose motion is unknown and that was not topped up
            // breaks the sum of what entered the view.
            if !(self.motion_known || self.synced) {
                self.stale = true;
            }
            std::mem::swap(&mut self.prev, &mut self.next);
            self.prev_t = self.next_t.take();
            self.has_prev = true;
            self.loaded = false;
        }
    }

    /// Forgets every feature (e.g. after a long gap between frames).
    pub fn reset(&mut self) {
        self.feats.clear();
        self.tracks.clear();
        self.has_prev = false;
        self.prev_t = None;
        self.holes.clear();
        self.enter = [0.0; 4];
        self.stale = true;
    }
}

/// Quarter `q` (0-3: top left, top right, bottom left, bottom right) of `r`.
fn quarter(r: Rect, q: usize) -> Rect {
    let (mx, my) = ((r.x0 + r.x1) / 2, (r.y0 + r.y1) / 2);
    let (x0, x1) = if q % 2 == 0 { (r.x0, mx) } else { (mx, r.x1) };
    let (y0, y1) = if q / 2 == 0 { (r.y0, my) } else { (my, r.y1) };
    Rect { x0, y0, x1, y1 }
}

fn apply(m: &[f64; 6], p: [f32; 2]) -> [f64; 2] {
    let (x, y) = (f64::from(p[0]), f64::from(p[1]));
    [m[0] * x + m[1] * y + m[2], m[3] * x + m[4] * y + m[5]]
}

/// Least-squares affine map `prev -> next` of the tracked tracks with
/// `keep(index)`, as `[a00, a01, tx, a10, a11, ty]` (centred sums: a
/// 2 x 2 solve); the mean translation with fewer than 6 tracks or when
/// they lie on a line.
fn fit_affine(tracks: &[Track], keep: impl Fn(usize) -> bool) -> Option<[f64; 6]> {
    let used = || tracks.iter().enumerate().filter(|(i, t)| t.status.is_tracked() && keep(*i)).map(|(_, t)| t);
    let (mut n, mut mp, mut mq) = (0usize, [0f64; 2], [0f64; 2]);
    for t in used() {
        n += 1;
        for k in 0..2 {
            mp[k] += f64::from(t.prev[k]);
            mq[k] += f64::from(t.next[k]);
        }
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    let (mp, mq) = ([mp[0] / nf, mp[1] / nf], [mq[0] / nf, mq[1] / nf]);
    let shift = [1.0, 0.0, mq[0] - mp[0], 0.0, 1.0, mq[1] - mp[1]];
    if n < 6 {
        return Some(shift);
    }
    let (mut sxx, mut sxy, mut syy, mut c) = (0f64, 0f64, 0f64, [0f64; 4]);
    for t in used() {
        let (dx, dy) = (f64::from(t.prev[0]) - mp[0], f64::from(t.prev[1]) - mp[1]);
        let (ex, ey) = (f64::from(t.next[0]) - mq[0], f64::from(t.next[1]) - mq[1]);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
        c[0] += ex * dx;
        c[1] += ex * dy;
        c[2] += ey * dx;
        c[3] += ey * dy;
    }
    let det = sxx * syy - sxy * sxy;
    // On a line (or NaN): no affine map to be had.
    if det.is_nan() || det <= 1e-6 * (sxx + syy) * (sxx + syy) {
        return Some(shift);
    }
    let a00 = (c[0] * syy - c[1] * sxy) / det;
    let a01 = (c[1] * sxx - c[0] * sxy) / det;
    let a10 = (c[2] * syy - c[3] * sxy) / det;
    let a11 = (c[3] * sxx - c[2] * sxy) / det;
    Some([a00, a01, mq[0] - a00 * mp[0] - a01 * mp[1], a10, a11, mq[1] - a10 * mp[0] - a11 * mp[1]])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tracks(m: [f64; 6], outliers: usize) -> Vec<Track> {
        (0..40)
            .map(|i| {
                let p = [(i * 37 % 300) as f32 + 0.5, (i * 53 % 220) as f32 + 0.25];
                let mut q = apply(&m, p);
                if i < outliers {
                    q = [q[0] + 7.0, q[1] - 5.0];
                }
                let status = if i == 39 { LkStatus::LargeResidual } else { LkStatus::Tracked };
                Track { id: i as u64, age: 1, prev: p, next: [q[0] as f32, q[1] as f32], status, error: 0.0 }
            })
            .collect()
    }

    #[test]
    fn motion_fit_recovers_an_affine_map_despite_outliers() {
        // 0.3 deg of yaw about the centre of a 320 x 240 image, then (-4, -2.5) px.
        let (c, s) = (0.3f64.to_radians().cos(), 0.3f64.to_radians().sin());
        let m = [c, -s, 159.5 - c * 159.5 + s * 119.5 - 4.0, s, c, 119.5 - s * 159.5 - c * 119.5 - 2.5];
        let exact = fit_affine(&tracks(m, 0), |_| true).unwrap();
        for (a, b) in exact.iter().zip(&m) {
            assert!((a - b).abs() < 1e-4, "{exact:?} vs {m:?}");
        }
        let mut fs = FeatureSet::new(320, 240, FeatureSetParams::default()).unwrap();
        fs.tracks = tracks(m, 6);
        let first = fit_affine(&fs.tracks, |_| true).unwrap();
        let robust = fs.fit_motion().unwrap();
        let off = |f: &[f64; 6]| {
            let (q, t) = (apply(f, [0.0, 0.0]), apply(&m, [0.0, 0.0]));
            (q[0] - t[0]).hypot(q[1] - t[1])
        };
        assert!(off(&robust) < 1e-3 && off(&first) > 0.5, "corner off by {} (plain fit {})", off(&robust), off(&first));
        // Few tracks: the mean shift.
        let few: Vec<Track> = tracks(m, 0).into_iter().take(3).collect();
        let t = fit_affine(&few, |_| true).unwrap();
        assert_eq!((t[0], t[1], t[3], t[4]), (1.0, 0.0, 0.0, 1.0));
        assert!(fit_affine(&[], |_| true).is_none());
    }
}
