//! Shi-Tomasi corners (SPEC section 8, [3.1]-[3.4]) with budgeted top-up.
//!
//! Score: the smaller eigenvalue of the structure tensor averaged over a
//! `block x block` window of the pyramid's Scharr gradients, in
//! (intensity / pixel)^2. Then, as OpenCV's goodFeaturesToTrack: a quality
//! threshold relative to the best score, 3x3 non-maximum suppression,
//! strongest first with a minimum distance (also to the points already
//! tracked: the disc mask), at most `max_corners`. Unlike OpenCV the score
//! is computed only inside the grid cells asked for, so a top-up costs what
//! its cells cost, and an absolute floor keeps sensor noise in a
//! featureless frame from becoming corners.

use crate::pyramid::Level;
use crate::VisionError;

/// Detector settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiTomasiParams {
    pub max_corners: usize,
    /// Keep corners scoring at least this fraction of the best one.
    pub quality: f32,
    /// Minimum distance between corners (and to tracked points), pixels.
    pub min_distance: f32,
    /// Side of the summation window (odd).
    pub block: usize,
    /// Absolute floor of the score, (intensity/pixel)^2: white noise of
    /// sigma 2 scores about 1.
    pub min_score: f32,
    /// Corners closer than this to the image edge are not reported, pixels.
    pub border: usize,
}

impl Default for ShiTomasiParams {
    fn default() -> Self {
        Self { max_corners: 100, quality: 0.01, min_distance: 10.0, block: 3, min_score: 2.0, border: 3 }
    }
}

/// A rectangle of pixels, `x0..x1` by `y0..y1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x0: usize,
    pub y0: usize,
    pub x1: usize,
    pub y1: usize,
}

/// Detector workspace sized for one frame size.
#[derive(Debug, Clone)]
pub struct Detector {
    params: ShiTomasiParams,
    width: usize,
    height: usize,
    score: Vec<f32>,
    prod: [Vec<f32>; 3],
    cand: Vec<(f32, u32)>,
    cell: f32,
    grid_w: usize,
    grid_h: usize,
    head: Vec<i32>,
    next: Vec<i32>,
    pts: Vec<[f32; 2]>,
}

impl Detector {
    /// `capacity`: most points (tracked + new) the minimum-distance grid holds.
    pub fn new(width: usize, height: usize, params: ShiTomasiParams, capacity: usize) -> Result<Self, VisionError> {
        if params.block < 1 || params.block % 2 == 0 || params.block > 15 {
            return Err(VisionError::BadParameter("block must be odd, 1..15"));
        }
        if !(params.quality > 0.0 && params.quality < 1.0) {
            return Err(VisionError::BadParameter("quality must be in (0, 1)"));
        }
        if params.min_distance.is_nan() || params.min_distance < 0.0 || !params.min_score.is_finite() {
            return Err(VisionError::BadParameter("min_distance and min_score"));
        }
        let cell = params.min_distance.max(1.0);
        let grid_w = (width as f32 / cell).ceil() as usize + 1;
        let grid_h = (height as f32 / cell).ceil() as usize + 1;
        let cap = capacity.max(params.max_corners) + 1;
        Ok(Self {
            params,
            width,
            height,
            score: vec![0.0; width * height],
            prod: [vec![0.0; width * params.block], vec![0.0; width * params.block], vec![0.0; width * params.block]],
            cand: Vec::with_capacity(width * height / 4),
            cell,
            grid_w,
            grid_h,
            head: vec![-1; grid_w * grid_h],
            next: vec![-1; cap],
            pts: Vec::with_capacity(cap),
        })
    }

    pub fn params(&self) -> &ShiTomasiParams {
        &self.params
    }

    /// The score map of the last call (valid inside the rectangles scored).
    pub fn score(&self) -> &[f32] {
        &self.score
    }

    /// Scores the block-summed minimum eigenvalue inside `r` (clipped).
    fn score_rect(&mut self, l: &Level, r: Rect) {
        let (w, h) = (l.width, l.height);
        let b = self.params.block;
        let rad = b / 2;
        let norm = 1.0 / (32.0 * 32.0 * (b * b) as f32);
        let (x0, x1) = (r.x0, r.x1.min(w));
        let (y0, y1) = (r.y0, r.y1.min(h));
        if x0 >= x1 || y0 >= y1 {
            return;
        }
        // Columns needed for the horizontal box sum, clamped to the image.
        let cx0 = x0.saturating_sub(rad);
        let cx1 = (x1 + rad).min(w);
        let span = cx1 - cx0;
        for y in y0..y1 {
            // Horizontal sums are recomputed per output row over its block rows:
            // simple, cache-friendly, vectorised.
            for p in &mut self.prod {
                p[..span].fill(0.0);
            }
            for dy in 0..b {
                let sy = (y + dy).saturating_sub(rad).min(h - 1);
                let gx = &l.gx_row(sy)[cx0..cx1];
                let gy = &l.gy_row(sy)[cx0..cx1];
                let [pa, pb, pc] = &mut self.prod;
                for (((a, bb), c), (&u, &v)) in
                    pa[..span].iter_mut().zip(pb[..span].iter_mut()).zip(pc[..span].iter_mut()).zip(gx.iter().zip(gy))
                {
                    let (u, v) = (f32::from(u), f32::from(v));
                    *a += u * u;
                    *bb += u * v;
                    *c += v * v;
                }
            }
            let row = &mut self.score[y * w..(y + 1) * w];
            let [pa, pb, pc] = &self.prod;
            for x in x0..x1 {
                let (mut a, mut bb, mut c) = (0f32, 0f32, 0f32);
                for dx in 0..b {
                    let sx = (x + dx).saturating_sub(rad).clamp(cx0, cx1 - 1) - cx0;
                    a += pa[sx];
                    bb += pb[sx];
                    c += pc[sx];
                }
                let (a, bb, c) = (a * norm, bb * norm, c * norm);
                let t = 0.5 * (a + c);
                let d = (0.25 * (a - c) * (a - c) + bb * bb).sqrt();
                row[x] = t - d;
            }
        }
    }

    fn grid_cell(&self, p: [f32; 2]) -> usize {
        let gx = ((p[0].max(0.0) / self.cell) as usize).min(self.grid_w - 1);
        let gy = ((p[1].max(0.0) / self.cell) as usize).min(self.grid_h - 1);
        gy * self.grid_w + gx
    }

    fn too_close(&self, p: [f32; 2]) -> bool {
        let md2 = self.params.min_distance * self.params.min_distance;
        if md2 <= 0.0 {
            return false;
        }
        let c = self.grid_cell(p);
        let (cx, cy) = ((c % self.grid_w) as isize, (c / self.grid_w) as isize);
        for gy in (cy - 1).max(0)..=(cy + 1).min(self.grid_h as isize - 1) {
            for gx in (cx - 1).max(0)..=(cx + 1).min(self.grid_w as isize - 1) {
                let mut k = self.head[gy as usize * self.grid_w + gx as usize];
                while k >= 0 {
                    let q = self.pts[k as usize];
                    if (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) < md2 {
                        return true;
                    }
                    k = self.next[k as usize];
                }
            }
        }
        false
    }

    fn insert(&mut self, p: [f32; 2]) -> bool {
        let k = self.pts.len();
        if k >= self.next.len() {
            return false;
        }
        let c = self.grid_cell(p);
        self.pts.push(p);
        self.next[k] = self.head[c];
        self.head[c] = k as i32;
        true
    }

    /// Finds up to `max_new` corners (at most `max_corners`) inside `regions`
    /// (all of the image when empty), at least `min_distance` from each other
    /// and from `existing`; appends them to `out`, strongest first. Returns
    /// how many were added.
    pub fn detect(
        &mut self,
        l: &Level,
        regions: &[Rect],
        existing: &[[f32; 2]],
        max_new: usize,
        out: &mut Vec<[f32; 2]>,
    ) -> Result<usize, VisionError> {
        if !l.has_gradients() {
            return Err(VisionError::BadParameter("level without gradients: call Pyramid::ensure_gradients first"));
        }
        if l.width != self.width || l.height != self.height {
            return Err(VisionError::SizeMismatch {
                width: l.width,
                height: l.height,
                expected_width: self.width,
                expected_height: self.height,
            });
        }
        let full = [Rect { x0: 0, y0: 0, x1: self.width, y1: self.height }];
        let regions = if regions.is_empty() { &full[..] } else { regions };
        let bd = self.params.border.max(1);
        // Score each region with a one-pixel margin for the suppression.
        let mut best = 0f32;
        for r in regions {
            let m = Rect {
                x0: r.x0.saturating_sub(1),
                y0: r.y0.saturating_sub(1),
                x1: (r.x1 + 1).min(self.width),
                y1: (r.y1 + 1).min(self.height),
            };
            self.score_rect(l, m);
            for y in r.y0.max(bd)..r.y1.min(self.height.saturating_sub(bd)) {
                let row = &self.score[y * self.width..(y + 1) * self.width];
                for &s in &row[r.x0.max(bd)..r.x1.min(self.width.saturating_sub(bd)).max(r.x0.max(bd))] {
                    best = best.max(s);
                }
            }
        }
        let thr = (best * self.params.quality).max(self.params.min_score);
        self.cand.clear();
        let w = self.width;
        for r in regions {
            for y in r.y0.max(bd)..r.y1.min(self.height.saturating_sub(bd)) {
                for x in r.x0.max(bd)..r.x1.min(w.saturating_sub(bd)) {
                    let s = self.score[y * w + x];
                    if s < thr {
                        continue;
                    }
                    // 3x3 maximum (ties keep the first in raster order, as a dilate compare keeps all).
                    let up = &self.score[(y - 1) * w + x - 1..][..3];
                    let dn = &self.score[(y + 1) * w + x - 1..][..3];
                    let (l_, r_) = (self.score[y * w + x - 1], self.score[y * w + x + 1]);
                    if up.iter().chain(dn).any(|&v| v > s) || l_ > s || r_ > s {
                        continue;
                    }
                    if self.cand.len() < self.cand.capacity() {
                        self.cand.push((s, (y * w + x) as u32));
                    }
                }
            }
        }
        // Strongest first; only the head of the list is usually needed.
        let want = max_new.min(self.params.max_corners);
        let head = (want * 8).max(64).min(self.cand.len());
        let order = |a: &(f32, u32), b: &(f32, u32)| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1));
        if head < self.cand.len() && head > 0 {
            self.cand.select_nth_unstable_by(head - 1, order);
            self.cand[..head].sort_unstable_by(order);
        } else {
            self.cand.sort_unstable_by(order);
        }
        // Minimum distance: tracked points first (the disc mask), then new ones.
        self.head.fill(-1);
        self.pts.clear();
        for &p in existing {
            if p[0].is_finite() && p[1].is_finite() {
                self.insert(p);
            }
        }
        let mut added = 0;
        let mut i = 0;
        while added < want && i < self.cand.len() {
            if i == head && head < self.cand.len() {
                // Ran out of the sorted head: sort the rest too.
                self.cand[head..].sort_unstable_by(order);
            }
            let idx = self.cand[i].1 as usize;
            let p = [(idx % w) as f32, (idx / w) as f32];
            i += 1;
            if self.too_close(p) {
                continue;
            }
            if !self.insert(p) {
                break;
            }
            out.push(p);
            added += 1;
        }
        Ok(added)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference;
    use crate::{GrayImage, Pyramid};

    fn texture(w: usize, h: usize, seed: u32) -> GrayImage {
        let mut s = seed;
        let noise: Vec<u8> = (0..w * h)
            .map(|_| {
                s = s.wrapping_mul(1664525).wrapping_add(1013904223);
                (s >> 24) as u8
            })
            .collect();
        // Blurred noise: blobs and corners at many scales.
        GrayImage::from_fn(w, h, |x, y| {
            let mut acc = 0u32;
            for dy in 0..4 {
                for dx in 0..4 {
                    acc += u32::from(noise[((y + dy) % h) * w + (x + dx) % w]);
                }
            }
            (acc / 16) as u8
        })
    }

    #[test]
    fn score_matches_reference() {
        let img = texture(96, 72, 1);
        let mut p = Pyramid::new(96, 72, 0).unwrap();
        p.build(&img.view()).unwrap();
        let l = p.level(0);
        let mut d = Detector::new(96, 72, ShiTomasiParams::default(), 200).unwrap();
        let mut out = Vec::new();
        d.detect(l, &[], &[], 100, &mut out).unwrap();
        let want = reference::min_eigen(&l.tight_gx(), &l.tight_gy(), 96, 72, 3);
        for (i, (a, b)) in d.score().iter().zip(&want).enumerate() {
            assert!((a - b).abs() <= 1e-3 * b.abs().max(1.0), "pixel {i}: {a} vs {b}");
        }
    }

    #[test]
    fn corners_are_spaced_strongest_first_and_masked() {
        let img = texture(160, 120, 2);
        let mut p = Pyramid::new(160, 120, 0).unwrap();
        p.build(&img.view()).unwrap();
        let params = ShiTomasiParams { max_corners: 60, min_distance: 9.0, ..Default::default() };
        let mut d = Detector::new(160, 120, params, 200).unwrap();
        let existing = [[80.0, 60.0]];
        let mut out = Vec::new();
        let n = d.detect(p.level(0), &[], &existing, 60, &mut out).unwrap();
        assert_eq!(n, out.len());
        assert!(n > 30, "{n}");
        let s = |q: [f32; 2]| d.score()[q[1] as usize * 160 + q[0] as usize];
        for w in out.windows(2) {
            assert!(s(w[0]) >= s(w[1]));
        }
        for (i, a) in out.iter().chain(existing.iter()).enumerate() {
            for b in out.iter().skip(i + 1) {
                assert!((a[0] - b[0]).hypot(a[1] - b[1]) >= 9.0);
            }
        }
        // Restricting to one region only yields corners there.
        let mut out2 = Vec::new();
        let r = Rect { x0: 0, y0: 0, x1: 40, y1: 40 };
        d.detect(p.level(0), &[r], &[], 60, &mut out2).unwrap();
        assert!(!out2.is_empty() && out2.iter().all(|q| q[0] < 40.0 && q[1] < 40.0));
    }

    #[test]
    fn black_and_flat_frames_have_no_corners() {
        for v in [0u8, 128, 255] {
            let img = GrayImage::from_fn(64, 48, |_, _| v);
            let mut p = Pyramid::new(64, 48, 0).unwrap();
            p.build(&img.view()).unwrap();
            let mut d = Detector::new(64, 48, ShiTomasiParams::default(), 100).unwrap();
            let mut out = Vec::new();
            assert_eq!(d.detect(p.level(0), &[], &[], 100, &mut out).unwrap(), 0);
        }
    }
}
