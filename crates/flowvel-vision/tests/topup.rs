//! The incremental top-up on a procedural ground under a camera that
//! translates and yaws, so features leave the view every frame: it looks
//! only at the strips that entered and the holes of lost features, finds
//! there what the reference goodFeaturesToTrack finds restricted to the same
//! mask, keeps the minimum distance, and falls back to whole cells when the
//! motion is unknown. No files needed.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use flowvel_vision::detect::{Rect, ShiTomasiParams};
use flowvel_vision::{reference, FeatureSet, FeatureSetParams, GrayImage, LkStatus};

const W: usize = 320;
const H: usize = 240;
/// Camera step per frame in its own axes (the image moves the other way), pixels.
const STEP: [f64; 2] = [4.0, 2.5];
const YAW: f64 = 0.3 * std::f64::consts::PI / 180.0;

fn hash(x: i64, y: i64, seed: u64) -> f64 {
    let mut v = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F) ^ seed;
    v ^= v >> 29;
    v = v.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    v ^= v >> 32;
    (v >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth value noise of cell `c` pixels.
fn noise(x: f64, y: f64, c: f64, seed: u64) -> f64 {
    let (gx, gy) = (x / c, y / c);
    let (ix, iy) = (gx.floor(), gy.floor());
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (fx, fy) = (s(gx - ix), s(gy - iy));
    let (ix, iy) = (ix as i64, iy as i64);
    let h = |dx: i64, dy: i64| hash(ix + dx, iy + dy, seed);
    (1.0 - fy) * ((1.0 - fx) * h(0, 0) + fx * h(1, 0)) + fy * ((1.0 - fx) * h(0, 1) + fx * h(1, 1))
}

/// Ground brightness at ground point (x, y): octaves of 3 to 40 px.
fn ground(x: f64, y: f64) -> f64 {
    let mut v = 0.0f64;
    for (k, c) in [40.0f64, 17.0, 7.0, 3.0].iter().enumerate() {
        v += c.powf(0.6) * (noise(x, y, *c, k as u64) - 0.5);
    }
    (128.0 + 12.0 * v).clamp(0.0, 255.0)
}

/// Camera centre (ground pixels) and heading of frame k.
fn pose(k: usize) -> ([f64; 2], f64) {
    let (mut p, mut psi) = ([1000.0, 700.0], 0.0f64);
    for _ in 0..k {
        let (c, s) = (psi.cos(), psi.sin());
        p = [p[0] + c * STEP[0] - s * STEP[1], p[1] + s * STEP[0] + c * STEP[1]];
        psi += YAW;
    }
    (p, psi)
}

fn ctr() -> [f64; 2] {
    [(W - 1) as f64 / 2.0, (H - 1) as f64 / 2.0]
}

fn frame(k: usize, flat: Option<Rect>) -> GrayImage {
    let (p, psi) = pose(k);
    let (c, s, o) = (psi.cos(), psi.sin(), ctr());
    GrayImage::from_fn(W, H, |x, y| {
        if flat.is_some_and(|r| r.contains([x as f32, y as f32])) {
            return 0;
        }
        let (u, v) = (x as f64 - o[0], y as f64 - o[1]);
        ground(p[0] + c * u - s * v, p[1] + s * u + c * v).round() as u8
    })
}

/// Where pixel q of frame k is in frame j.
fn map(k: usize, j: usize, q: [f64; 2]) -> [f64; 2] {
    let ((p0, a0), (p1, a1), o) = (pose(k), pose(j), ctr());
    let (u, v) = (q[0] - o[0], q[1] - o[1]);
    let g = [p0[0] + a0.cos() * u - a0.sin() * v, p0[1] + a0.sin() * u + a0.cos() * v];
    let (d0, d1) = (g[0] - p1[0], g[1] - p1[1]);
    [o[0] + a1.cos() * d0 + a1.sin() * d1, o[1] - a1.sin() * d0 + a1.cos() * d1]
}

/// How far new image entered across the right and bottom edges from frame k to j.
fn true_entry(k: usize, j: usize) -> [f64; 2] {
    let (w1, h1) = ((W - 1) as f64, (H - 1) as f64);
    let right = w1 - map(k, j, [w1, 0.0])[0].min(map(k, j, [w1, h1])[0]);
    let bottom = h1 - map(k, j, [0.0, h1])[1].min(map(k, j, [w1, h1])[1]);
    [right, bottom]
}

fn params(full_below: f32) -> FeatureSetParams {
    FeatureSetParams { max_features: 60, full_below, ..FeatureSetParams::default() }
}

/// Tracks frame k into the set (start: the true motion, as an IMU would give).
fn track(fs: &mut FeatureSet, k: usize, img: &GrayImage) {
    fs.load_frame(&img.view()).unwrap();
    fs.track(|p| {
        let q = map(k - 1, k, [f64::from(p[0]), f64::from(p[1])]);
        [q[0] as f32, q[1] as f32]
    })
    .unwrap();
}

fn cell_rect(c: usize, p: &FeatureSetParams) -> Rect {
    let (cx, cy) = (c % p.grid_cols, c / p.grid_cols);
    Rect {
        x0: cx * W / p.grid_cols,
        y0: cy * H / p.grid_rows,
        x1: (cx + 1) * W / p.grid_cols,
        y1: (cy + 1) * H / p.grid_rows,
    }
}

/// The documented policy with the reference detector: in each cell short
/// of its share, goodFeaturesToTrack restricted to the regions inside the
/// cell and away from every feature so far.
fn reference_top_up(fs: &FeatureSet, before: &[[f32; 2]], regions: &[Rect]) -> Vec<[f32; 2]> {
    let p = *fs.params();
    let l = fs.current_pyramid().level(0);
    let (gx, gy) = reference::scharr(&GrayImage { data: l.tight_img(), width: W, height: H });
    let dp = ShiTomasiParams { max_corners: p.detect.max_corners.max(p.max_features), ..p.detect };
    let score = reference::min_eigen(&gx, &gy, W, H, dp.block);
    let cells = p.grid_cols * p.grid_rows;
    let share = p.max_features.div_ceil(cells);
    let mut count = vec![0usize; cells];
    for q in before {
        let cx = ((q[0].max(0.0) / W as f32 * p.grid_cols as f32) as usize).min(p.grid_cols - 1);
        let cy = ((q[1].max(0.0) / H as f32 * p.grid_rows as f32) as usize).min(p.grid_rows - 1);
        count[cy * p.grid_cols + cx] += 1;
    }
    let room = p.max_features - before.len();
    let mut all = before.to_vec();
    let mut added = Vec::new();
    for c in 0..cells {
        let missing = share.saturating_sub(count[c]).min(room - added.len());
        if missing == 0 {
            continue;
        }
        let cell = cell_rect(c, &p);
        let rs: Vec<Rect> = regions.iter().map(|r| r.intersect(&cell)).filter(|r| !r.is_empty()).collect();
        if rs.is_empty() {
            continue;
        }
        let mask = reference::region_mask(W, H, &rs, &all, dp.min_distance);
        let got = reference::good_features(&score, W, H, &mask, &dp, missing);
        all.extend_from_slice(&got);
        added.extend_from_slice(&got);
    }
    added
}

/// Every `every` frames a top-up; checks each against the reference and the strips against the true motion.
fn run(every: usize) {
    let p = params(0.0);
    let mut fs = FeatureSet::new(W, H, p).unwrap();
    fs.load_frame(&frame(0, None).view()).unwrap();
    fs.top_up(60).unwrap();
    let r = fs.last_top_up();
    assert!(r.full && !r.incremental && r.added > 40, "{r:?}");
    fs.advance();
    let (mut last, mut checked) = (0, 0);
    for k in 1..=12 {
        track(&mut fs, k, &frame(k, None));
        if k % every != 0 {
            fs.advance();
            continue;
        }
        let before: Vec<[f32; 2]> = fs.features().iter().map(|f| f.pos).collect();
        fs.top_up(60).unwrap();
        let r = fs.last_top_up();
        assert!(r.incremental && !r.full, "frame {k}: {r:?}");
        let regions = fs.last_regions().to_vec();
        // The strips cover what entered since the last top-up, plus the band the detector could not report from.
        let [right, bottom] = true_entry(last, k);
        let need = |d: f64| (d + p.detect.border as f64).ceil() as usize;
        assert!(regions.iter().any(|q| q.x1 == W && q.x0 + need(right) <= W && q.y1 - q.y0 > H / 2), "{regions:?}");
        assert!(regions.iter().any(|q| q.y1 == H && q.y0 + need(bottom) <= H && q.x1 - q.x0 == W), "{regions:?}");
        // And not much more: a strip is at most 3 px wider than needed.
        for q in regions.iter().filter(|q| q.x1 == W || q.y1 == H) {
            assert!(q.x1 - q.x0 <= need(right) + 3 || q.y1 - q.y0 <= need(bottom) + 3, "{q:?}");
        }
        assert!(r.scored_px < W * H / 3, "frame {k}: {} px scored", r.scored_px);
        let new: Vec<[f32; 2]> = fs.features()[before.len()..].iter().map(|f| f.pos).collect();
        assert_eq!(new.len(), r.added);
        assert_eq!(new, reference_top_up(&fs, &before, &regions), "frame {k}");
        for (i, q) in new.iter().enumerate() {
            assert!(regions.iter().any(|g| g.contains(*q)), "{q:?} outside the regions");
            for o in before.iter().chain(&new[..i]) {
                assert!((o[0] - q[0]).hypot(o[1] - q[1]) >= p.detect.min_distance, "{q:?} near {o:?}");
            }
        }
        checked += r.added;
        last = k;
        fs.advance();
    }
    assert!(checked >= 10, "only {checked} new features checked");
}

#[test]
fn incremental_top_up_every_frame_is_the_reference_on_the_new_strips() {
    run(1);
}

#[test]
fn strips_add_up_over_frames_without_a_top_up() {
    run(3);
}

/// A cap on the strips: a top-up after four frames without one scores no
/// more than the cap (plus the detector's margins), keeps each strip's
/// rows at the image edge, is still the reference on what it scored, and
/// says it was cut; without the cap the same top-up scores the whole sum.
#[test]
fn capped_strips_keep_their_edge_rows_and_stay_the_reference() {
    let p = params(0.0);
    let mut scored = [0usize; 2];
    for (i, cap) in [usize::MAX, 6000].into_iter().enumerate() {
        let mut fs = FeatureSet::new(W, H, p).unwrap();
        fs.load_frame(&frame(0, None).view()).unwrap();
        fs.top_up(60).unwrap();
        fs.advance();
        for k in 1..=4 {
            track(&mut fs, k, &frame(k, None));
            if k < 4 {
                fs.advance();
            }
        }
        fs.set_strip_cap(cap);
        let before: Vec<[f32; 2]> = fs.features().iter().map(|f| f.pos).collect();
        fs.top_up(60).unwrap();
        let r = fs.last_top_up();
        let regions = fs.last_regions().to_vec();
        let strips: Vec<Rect> = regions.iter().copied().filter(|q| q.x1 == W || q.y1 == H).collect();
        let area: usize = strips.iter().map(|q| q.area()).sum();
        assert_eq!(r.strips_capped, cap != usize::MAX, "{r:?}");
        if cap != usize::MAX {
            assert!(area <= cap, "strips {area} px over the cap {cap}: {strips:?}");
            // Every strip still reaches its edge and is more than the border band.
            assert!(strips.iter().all(|q| q.x1 - q.x0 > p.detect.border || q.y1 - q.y0 > p.detect.border));
        }
        let new: Vec<[f32; 2]> = fs.features()[before.len()..].iter().map(|f| f.pos).collect();
        assert_eq!(new, reference_top_up(&fs, &before, &regions));
        scored[i] = r.scored_px;
    }
    assert!(scored[1] < scored[0], "capped {} px, uncapped {} px", scored[1], scored[0]);
}

#[test]
fn lost_features_leave_holes_that_are_scored() {
    // LK wanders off a black patch to where it half matches: a tight
    // residual bound makes those tracks lost rather than wrong.
    let p = FeatureSetParams { max_residual: 5.0, ..params(0.0) };
    let mut fs = FeatureSet::new(W, H, p).unwrap();
    fs.load_frame(&frame(0, None).view()).unwrap();
    fs.top_up(60).unwrap();
    fs.advance();
    // Frame 1 is black in the middle: the features there are lost inside the image.
    let flat = Rect { x0: 80, y0: 60, x1: 240, y1: 180 };
    track(&mut fs, 1, &frame(1, Some(flat)));
    let lost: Vec<[f32; 2]> = fs
        .tracks()
        .iter()
        .filter(|t| !t.status.is_tracked() && t.status != LkStatus::OutOfImage)
        .map(|t| {
            let q = map(0, 1, [f64::from(t.prev[0]), f64::from(t.prev[1])]);
            [q[0] as f32, q[1] as f32]
        })
        .collect();
    assert!(lost.len() >= 3, "{} lost in the black patch", lost.len());
    fs.top_up(60).unwrap();
    let r = fs.last_top_up();
    assert!(r.incremental && !r.full, "{r:?}");
    let regions = fs.last_regions();
    for q in &lost {
        // The whole disc a lost feature kept free is looked at again.
        for d in [[0.0, 0.0], [-10.0, 0.0], [10.0, 0.0], [0.0, -10.0], [0.0, 10.0]] {
            let e = [q[0] + d[0], q[1] + d[1]];
            if e[0] >= 0.0 && e[1] >= 0.0 && e[0] < W as f32 && e[1] < H as f32 {
                assert!(regions.iter().any(|g| g.contains(e)), "{e:?} (around lost {q:?}) not scored: {regions:?}");
            }
        }
    }
    for (i, a) in regions.iter().enumerate() {
        for b in &regions[i + 1..] {
            assert!(a.intersect(b).is_empty(), "{a:?} overlaps {b:?}");
        }
    }
}

#[test]
fn unknown_motion_scores_whole_cells() {
    let mut fs = FeatureSet::new(W, H, params(0.0)).unwrap();
    fs.load_frame(&frame(0, None).view()).unwrap();
    fs.top_up(60).unwrap();
    fs.advance();
    track(&mut fs, 1, &frame(1, None));
    fs.top_up(60).unwrap();
    assert!(fs.last_top_up().incremental);
    fs.advance();
    // A frame loaded but not tracked: what entered with it is unknown.
    fs.load_frame(&frame(2, None).view()).unwrap();
    fs.advance();
    fs.load_frame(&frame(3, None).view()).unwrap();
    fs.track(|p| p).unwrap();
    fs.top_up(60).unwrap();
    let r = fs.last_top_up();
    assert!(r.full && !r.incremental, "{r:?}");
    fs.advance();
    // After a reset too.
    fs.reset();
    fs.load_frame(&frame(4, None).view()).unwrap();
    fs.track(|p| p).unwrap();
    fs.top_up(60).unwrap();
    assert!(fs.last_top_up().full);
    // And when asked for.
    let mut full = FeatureSet::new(W, H, FeatureSetParams { incremental: false, ..params(0.0) }).unwrap();
    full.load_frame(&frame(0, None).view()).unwrap();
    full.top_up(60).unwrap();
    full.advance();
    track(&mut full, 1, &frame(1, None));
    full.top_up(60).unwrap();
    assert!(full.last_top_up().full && !full.last_top_up().incremental);
}

#[test]
fn few_features_after_the_strips_fall_back_to_whole_cells() {
    // A black patch in frame 1 loses features where nothing can be found again.
    let black = Some(Rect { x0: 80, y0: 60, x1: 240, y1: 180 });
    let run = |full_below: f32| {
        let mut fs = FeatureSet::new(W, H, params(full_below)).unwrap();
        fs.load_frame(&frame(0, None).view()).unwrap();
        fs.top_up(60).unwrap();
        fs.advance();
        track(&mut fs, 1, &frame(1, black));
        fs.top_up(60).unwrap();
        (fs.last_top_up(), fs.features().len())
    };
    // full_below 1: any shortfall after the incremental pass scores the short cells in full.
    let (r, n) = run(1.0);
    assert!(r.incremental && r.full && n < 60, "{r:?}, {n} features");
    assert!(r.scored_px > W * H / 4, "{r:?}");
    // full_below 0: never.
    let (r, _) = run(0.0);
    assert!(r.incremental && !r.full, "{r:?}");
    assert!(FeatureSet::new(W, H, params(1.5)).is_err());
}

/// Capped, a full pass scores quarter cells, a few a call, across the cells
/// before the next quarter of any, and ends with every cell holding what one
/// uncapped pass gave it, the minimum distance kept between all.
#[test]
fn a_capped_full_pass_spreads_quarter_cells_over_calls_and_fills_every_cell() {
    let img = frame(0, None);
    let p = params(0.0);
    let mut one = FeatureSet::new(W, H, p).unwrap();
    one.load_frame(&img.view()).unwrap();
    one.top_up(60).unwrap();
    let per_cell = |fs: &FeatureSet| {
        let mut n = vec![0usize; p.grid_cols * p.grid_rows];
        for f in fs.features() {
            let c = (0..n.len()).find(|&c| cell_rect(c, &p).contains(f.pos)).unwrap();
            n[c] += 1;
        }
        n
    };
    assert!(!one.last_top_up().partial && one.features().len() >= 50, "{}", one.features().len());

    let mut capped = FeatureSet::new(W, H, p).unwrap();
    capped.set_full_pass_cells(2);
    capped.load_frame(&img.view()).unwrap();
    let unit = capped.pass_unit_px();
    assert_eq!(unit, (W / p.grid_cols / 2) * (H / p.grid_rows / 2));
    let mut calls = 0;
    loop {
        capped.top_up(60).unwrap();
        calls += 1;
        let r = capped.last_top_up();
        // Two quarters and the detector's margins: well under one cell.
        assert!(r.full && r.scored_px <= 2 * 2 * unit, "call {calls}: {r:?}");
        if calls == 1 {
            // The first two units are in two different cells.
            let n = per_cell(&capped);
            assert_eq!(n.iter().filter(|&&k| k > 0).count(), 2, "{n:?}");
        }
        if !r.partial {
            break;
        }
        assert!(calls < 24, "never finished");
    }
    // 12 cells of rich texture, each filled from its first quarter: six calls.
    assert_eq!(calls, 6);
    assert_eq!(per_cell(&capped), per_cell(&one));
    let f = capped.features();
    let md = p.detect.min_distance;
    for (i, a) in f.iter().enumerate() {
        for b in &f[i + 1..] {
            let d = (a.pos[0] - b.pos[0]).hypot(a.pos[1] - b.pos[1]);
            assert!(d >= md, "{:?} {:?} {d}", a.pos, b.pos);
        }
    }
}

#[test]
fn a_lowered_target_drops_features_evenly_and_caps_the_top_up() {
    let mut fs = FeatureSet::new(W, H, params(0.0)).unwrap();
    fs.load_frame(&frame(0, None).view()).unwrap();
    fs.top_up(60).unwrap();
    let before: Vec<u64> = fs.features().iter().map(|f| f.id).collect();
    assert!(before.len() >= 50);
    fs.set_target(30);
    assert_eq!((fs.target(), fs.features().len()), (30, 30));
    // Dropped evenly over the list: the kept ids still span it.
    let kept: Vec<u64> = fs.features().iter().map(|f| f.id).collect();
    assert!(kept.windows(2).all(|w| w[0] < w[1]));
    assert!(kept[0] <= before[1] && *kept.last().unwrap() >= before[before.len() - 2], "{kept:?}");
    fs.advance();
    track(&mut fs, 1, &frame(1, None));
    fs.top_up(60).unwrap();
    assert!(fs.features().len() <= 30, "{}", fs.features().len());
    // Raised again, it fills up; never above max_features, never below 1.
    fs.set_target(1000);
    assert_eq!(fs.target(), 60);
    fs.set_target(0);
    assert_eq!(fs.target(), 1);
}
