//! Pyramidal Lucas-Kanade after Bouguet (SPEC section 8, [3.5]-[3.9]).
//!
//! Per level, coarse to fine: the template (intensity and gradient of the
//! previous image around the point) is sampled once; then Newton steps
//! `d = G^-1 b` on the next image until the step is below epsilon. A window
//! on a uniform pixel grid shifted by one sub-pixel offset has the *same*
//! bilinear weights at every pixel, so sampling is four multiply-adds over
//! contiguous rows; the compiler vectorises them. Windows reaching over the
//! border fall back to clamped (replicated) sampling.

use crate::pyramid::{Level, Pyramid, PAD};
use crate::VisionError;

/// Tracker settings. `Default` is OpenCV's calcOpticalFlowPyrLK default
/// with the thesis's window (21) and 3 pyramid levels above the base.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LkParams {
    /// Window side in pixels (odd).
    pub window: usize,
    /// Highest pyramid level used (OpenCV's maxLevel; 3 means 4 images).
    pub max_level: usize,
    pub max_iterations: usize,
    /// Stop when a step is shorter than this, pixels.
    pub epsilon: f32,
    /// Smallest accepted eigenvalue of G per window pixel, in OpenCV's
    /// units (its default 1e-4).
    pub min_eigen: f32,
    /// Forward-backward check: track back and drop points that do not
    /// return within this many pixels. `None`: off.
    pub forward_backward: Option<f32>,
    /// Estimate a gain that matches the next window's mean brightness to
    /// the template's (robust to exposure changes).
    pub gain: bool,
    /// Stop coarse levels at `epsilon * 2^level` pixels of their own scale
    /// (the same precision in full-resolution pixels) instead of OpenCV's
    /// `epsilon` at every level; the finest level is unchanged.
    pub coarse_epsilon_scaling: bool,
}

impl Default for LkParams {
    fn default() -> Self {
        Self {
            window: 21,
            max_level: 3,
            max_iterations: 30,
            epsilon: 0.01,
            min_eigen: 1e-4,
            forward_backward: None,
            gain: false,
            coarse_epsilon_scaling: true,
        }
    }
}

/// Outcome per point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LkStatus {
    #[default]
    Tracked,
    /// Stopped at the iteration limit; the position is the last estimate.
    NotConverged,
    /// The point left the image.
    OutOfImage,
    /// Too little texture: G is (nearly) singular.
    SmallEigen,
    /// Failed the forward-backward check.
    ForwardBackward,
    /// Non-finite input position.
    Invalid,
    /// Converged, but the window does not match the template (mean absolute
    /// difference above the feature set's limit): occlusion, a black or
    /// changed frame.
    LargeResidual,
}

impl LkStatus {
    /// Whether the position is a usable measurement (OpenCV's status 1
    /// also covers points that hit the iteration limit).
    pub fn is_tracked(self) -> bool {
        matches!(self, LkStatus::Tracked | LkStatus::NotConverged)
    }
}

/// The tracker's workspace: template buffers for one window.
#[derive(Debug, Clone)]
pub struct Tracker {
    params: LkParams,
    ti: Vec<f32>,
    tx: Vec<f32>,
    ty: Vec<f32>,
    back: Vec<[f32; 2]>,
    back_status: Vec<LkStatus>,
    back_err: Vec<f32>,
}

/// Bilinear weights of a sub-pixel offset.
#[inline]
fn weights(fx: f32, fy: f32) -> [f32; 4] {
    [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy]
}

/// Lanes the window rows are padded to (zero gradient in the padding).
const LANES: usize = 8;
/// Widest padded row the vectorised step handles (windows up to 63 px).
const MAX_STRIDE: usize = 64;

/// One plane of a padded pyramid level.
#[derive(Clone, Copy)]
struct Plane<'a, T> {
    data: &'a [T],
    pitch: usize,
    origin: usize,
    w: usize,
    h: usize,
}

impl<'a, T: Copy> Plane<'a, T> {
    fn new(data: &'a [T], l: &Level) -> Self {
        Self { data, pitch: l.pitch, origin: l.origin(), w: l.width, h: l.height }
    }

    /// Index of (x0, y0) when the `cols x rows` block starting there lies in
    /// the padded buffer: the fast path, no per-pixel border handling.
    #[inline]
    fn fast(&self, x0: isize, y0: isize, cols: usize, rows: usize) -> Option<usize> {
        let pad = PAD as isize;
        let ok = x0 >= -pad
            && y0 >= -pad
            && x0 + cols as isize <= self.w as isize + pad
            && y0 + rows as isize <= self.h as isize + pad;
        ok.then(|| (self.origin as isize + y0 * self.pitch as isize + x0) as usize)
    }
}

/// Image sample far outside the frame: mirrored (reflect-101), as the border.
#[inline]
fn clamp_idx(i: isize, n: usize) -> usize {
    let n = n as isize;
    let mut i = i;
    for _ in 0..4 {
        if i < 0 {
            i = -i;
        } else if i >= n {
            i = 2 * n - 2 - i;
        } else {
            break;
        }
    }
    i.clamp(0, n - 1) as usize
}

#[inline]
fn img_at(p: &Plane<'_, u8>, x: isize, y: isize) -> f32 {
    f32::from(p.data[p.origin + clamp_idx(y, p.h) * p.pitch + clamp_idx(x, p.w)])
}

/// Gradients outside the frame are zero (OpenCV pads derivatives with 0),
/// so pixels beyond the border add nothing to G and b.
#[inline]
fn grad_at(p: &Plane<'_, i16>, x: isize, y: isize) -> f32 {
    if x < 0 || y < 0 || x >= p.w as isize || y >= p.h as isize {
        0.0
    } else {
        f32::from(p.data[p.origin + y as usize * p.pitch + x as usize])
    }
}

/// Bilinear sample at the pixel grid point (x, y) with weights `w`, each
/// tap read through `at` (mirrored image or zero gradient): the border path.
#[inline]
fn bilerp<T>(p: &Plane<'_, T>, x: isize, y: isize, w: [f32; 4], at: fn(&Plane<'_, T>, isize, isize) -> f32) -> f32 {
    w[0] * at(p, x, y) + w[1] * at(p, x + 1, y) + w[2] * at(p, x, y + 1) + w[3] * at(p, x + 1, y + 1)
}

/// Samples the `win x win` window with top-left pixel (x0, y0) and bilinear
/// weights `w` into `out` (rows `stride` apart, padding left zero), scaled.
#[inline]
#[allow(clippy::too_many_arguments)]
fn sample<T: Copy + Into<f32>>(
    p: &Plane<'_, T>,
    x0: isize,
    y0: isize,
    w: [f32; 4],
    win: usize,
    stride: usize,
    scale: f32,
    out: &mut [f32],
    border: fn(&Plane<'_, T>, isize, isize) -> f32,
) {
    let w = [w[0] * scale, w[1] * scale, w[2] * scale, w[3] * scale];
    if let Some(base) = p.fast(x0, y0, win + 1, win + 1) {
        for (r, o) in out.chunks_exact_mut(stride).map(|o| &mut o[..win]).enumerate() {
            let r0 = &p.data[base + r * p.pitch..][..win + 1];
            let r1 = &p.data[base + (r + 1) * p.pitch..][..win + 1];
            for (j, v) in o.iter_mut().enumerate() {
                *v = w[0] * r0[j].into() + w[1] * r0[j + 1].into() + w[2] * r1[j].into() + w[3] * r1[j + 1].into();
            }
        }
    } else {
        for (r, o) in out.chunks_exact_mut(stride).map(|o| &mut o[..win]).enumerate() {
            for (j, v) in o.iter_mut().enumerate() {
                *v = bilerp(p, x0 + j as isize, y0 + r as isize, w, border);
            }
        }
    }
}

/// The right-hand side of the Newton step, `b = sum (I - gain J) grad I`,
/// the next image sampled on the fly. Per-position accumulators keep the
/// loop element-wise so the compiler vectorises it.
#[inline]
#[allow(clippy::too_many_arguments)]
fn newton_rhs(
    p: &Plane<'_, u8>,
    x0: isize,
    y0: isize,
    w: [f32; 4],
    win: usize,
    stride: usize,
    ti: &[f32],
    tx: &[f32],
    ty: &[f32],
    gain: f32,
) -> [f32; 2] {
    let w = [w[0] * gain, w[1] * gain, w[2] * gain, w[3] * gain];
    let Some(base) = p.fast(x0, y0, stride + 1, win + 1).filter(|_| stride <= MAX_STRIDE) else {
        let (mut bx, mut by) = (0f32, 0f32);
        for r in 0..win {
            for j in 0..win {
                let k = r * stride + j;
                let jv = bilerp(p, x0 + j as isize, y0 + r as isize, w, img_at);
                let e = ti[k] - jv;
                bx += e * tx[k];
                by += e * ty[k];
            }
        }
        return [bx, by];
    };
    let (mut ax, mut ay) = ([0f32; MAX_STRIDE], [0f32; MAX_STRIDE]);
    let (mut j0, mut j1) = ([0f32; MAX_STRIDE + 1], [0f32; MAX_STRIDE + 1]);
    for r in 0..win {
        let r0 = &p.data[base + r * p.pitch..][..stride + 1];
        let r1 = &p.data[base + (r + 1) * p.pitch..][..stride + 1];
        for ((a, b), (&u, &v)) in j0.iter_mut().zip(j1.iter_mut()).zip(r0.iter().zip(r1)) {
            *a = f32::from(u);
            *b = f32::from(v);
        }
        let k0 = r * stride;
        let (i, gx, gy) = (&ti[k0..][..stride], &tx[k0..][..stride], &ty[k0..][..stride]);
        for k in 0..stride {
            let jv = w[0] * j0[k] + w[1] * j0[k + 1] + w[2] * j1[k] + w[3] * j1[k + 1];
            let e = i[k] - jv;
            ax[k] += e * gx[k];
            ay[k] += e * gy[k];
        }
    }
    [ax[..stride].iter().sum(), ay[..stride].iter().sum()]
}

/// Mean of the next window and mean absolute difference to the template
/// (gain applied): for the gain estimate and the reported error.
#[allow(clippy::too_many_arguments)]
fn window_stats(
    p: &Plane<'_, u8>,
    x0: isize,
    y0: isize,
    w: [f32; 4],
    win: usize,
    stride: usize,
    ti: &[f32],
    gain: f32,
) -> (f32, f32) {
    let (mut sj, mut sa) = (0f32, 0f32);
    let n = (win * win) as f32;
    if let Some(base) = p.fast(x0, y0, win + 1, win + 1) {
        for r in 0..win {
            let r0 = &p.data[base + r * p.pitch..][..win + 1];
            let r1 = &p.data[base + (r + 1) * p.pitch..][..win + 1];
            let t = &ti[r * stride..][..win];
            for j in 0..win {
                let jv = w[0] * f32::from(r0[j])
                    + w[1] * f32::from(r0[j + 1])
                    + w[2] * f32::from(r1[j])
                    + w[3] * f32::from(r1[j + 1]);
                sj += jv;
                sa += (t[j] - gain * jv).abs();
            }
        }
        return (sj / n, sa / n);
    }
    // Near the border: the padding is the mirror img_at computes, so one path serves.
    for r in 0..win {
        for j in 0..win {
            let jv = bilerp(p, x0 + j as isize, y0 + r as isize, w, img_at);
            sj += jv;
            sa += (ti[r * stride + j] - gain * jv).abs();
        }
    }
    (sj / n, sa / n)
}

impl Tracker {
    /// A tracker for up to `capacity` points (the forward-backward buffers).
    /// Coarsest level used from now on (at most the construction's).
    pub fn set_max_level(&mut self, max_level: usize) {
        self.params.max_level = max_level;
    }

    pub fn new(params: LkParams, capacity: usize) -> Result<Self, VisionError> {
        if params.window < 3 || params.window % 2 == 0 {
            return Err(VisionError::BadParameter("LK window must be odd and at least 3"));
        }
        if params.max_iterations == 0 || params.epsilon.is_nan() || params.epsilon < 0.0 {
            return Err(VisionError::BadParameter("LK iterations and epsilon"));
        }
        let n = params.window * params.window.next_multiple_of(LANES);
        Ok(Self {
            params,
            ti: vec![0.0; n],
            tx: vec![0.0; n],
            ty: vec![0.0; n],
            back: vec![[0.0; 2]; capacity],
            back_status: vec![LkStatus::Tracked; capacity],
            back_err: vec![0.0; capacity],
        })
    }

    pub fn params(&self) -> &LkParams {
        &self.params
    }

    /// Tracks `prev_pts` from `prev` into `next`. `next_pts` holds the
    /// initial guesses on entry (e.g. the previous positions, or positions
    /// predicted from the IMU) and the results on return; `err` gets the mean
    /// absolute intensity difference over the window (0..255).
    pub fn track(
        &mut self,
        prev: &Pyramid,
        next: &Pyramid,
        prev_pts: &[[f32; 2]],
        next_pts: &mut [[f32; 2]],
        status: &mut [LkStatus],
        err: &mut [f32],
    ) -> Result<(), VisionError> {
        let n = prev_pts.len();
        if next_pts.len() != n || status.len() != n || err.len() != n {
            return Err(VisionError::BadParameter("point, status and error slices must have equal length"));
        }
        if prev.width() != next.width() || prev.height() != next.height() {
            return Err(VisionError::SizeMismatch {
                width: next.width(),
                height: next.height(),
                expected_width: prev.width(),
                expected_height: prev.height(),
            });
        }
        for i in 0..n {
            let (p, s, e) = self.track_one(prev, next, prev_pts[i], next_pts[i]);
            next_pts[i] = p;
            status[i] = s;
            err[i] = e;
        }
        if let Some(fb) = self.params.forward_backward {
            if n > self.back.len() {
                return Err(VisionError::Capacity { got: n, capacity: self.back.len() });
            }
            for i in 0..n {
                if !status[i].is_tracked() {
                    continue;
                }
                let (p, s, e) = self.track_one(next, prev, next_pts[i], prev_pts[i]);
                self.back[i] = p;
                self.back_status[i] = s;
                self.back_err[i] = e;
                let d = ((p[0] - prev_pts[i][0]).powi(2) + (p[1] - prev_pts[i][1]).powi(2)).sqrt();
                if !s.is_tracked() || d.is_nan() || d > fb {
                    status[i] = LkStatus::ForwardBackward;
                }
            }
        }
        Ok(())
    }

    /// One point through all levels.
    fn track_one(
        &mut self,
        prev: &Pyramid,
        next: &Pyramid,
        p0: [f32; 2],
        guess: [f32; 2],
    ) -> ([f32; 2], LkStatus, f32) {
        if !(p0[0].is_finite() && p0[1].is_finite() && guess[0].is_finite() && guess[1].is_finite()) {
            return (guess, LkStatus::Invalid, 0.0);
        }
        let mut top = self.params.max_level.min(prev.levels() - 1).min(next.levels() - 1);
        // Levels not larger than the window see mostly border (OpenCV stops there too).
        while top > 0 && (prev.level(top).width <= self.params.window || prev.level(top).height <= self.params.window) {
            top -= 1;
        }
        let half = (self.params.window / 2) as f32;
        let win = self.params.window;
        let stride = win.next_multiple_of(LANES);
        let area = (win * win) as f32;
        // Flow carried down the levels, in level-0 pixels.
        let mut flow = [guess[0] - p0[0], guess[1] - p0[1]];
        let mut status = LkStatus::Tracked;
        let mut err = 0.0;
        for level in (0..=top).rev() {
            let scale = 1.0 / (1u32 << level) as f32;
            let (lp, ln): (&Level, &Level) = (prev.level(level), next.level(level));
            let (w, h) = (lp.width, lp.height);
            let pp = [p0[0] * scale, p0[1] * scale];
            let mut q = [pp[0] + flow[0] * scale, pp[1] + flow[1] * scale];
            let (px0, py0) = ((pp[0] - half).floor(), (pp[1] - half).floor());
            if px0 < -(win as f32) || px0 >= w as f32 || py0 < -(win as f32) || py0 >= h as f32 {
                if level == 0 {
                    return ([q[0], q[1]], LkStatus::OutOfImage, 0.0);
                }
                continue;
            }
            let tw = weights(pp[0] - half - px0, pp[1] - half - py0);
            let (ix0, iy0) = (px0 as isize, py0 as isize);
            let (pimg, pgx, pgy) = (Plane::new(&lp.img, lp), Plane::new(&lp.gx, lp), Plane::new(&lp.gy, lp));
            let nimg = Plane::new(&ln.img, ln);
            sample(&pimg, ix0, iy0, tw, win, stride, 1.0, &mut self.ti, img_at);
            // Scharr is 32x the unit gradient.
            sample(&pgx, ix0, iy0, tw, win, stride, 1.0 / 32.0, &mut self.tx, grad_at);
            sample(&pgy, ix0, iy0, tw, win, stride, 1.0 / 32.0, &mut self.ty, grad_at);
            // G in eight lanes (the rows are padded to a multiple of eight).
            let (mut l11, mut l12, mut l22) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
            for (gx, gy) in self.tx.chunks_exact(LANES).zip(self.ty.chunks_exact(LANES)) {
                for k in 0..LANES {
                    l11[k] += gx[k] * gx[k];
                    l12[k] += gx[k] * gy[k];
                    l22[k] += gy[k] * gy[k];
                }
            }
            let (a11, a12, a22): (f32, f32, f32) = (l11.iter().sum(), l12.iter().sum(), l22.iter().sum());
            let det = a11 * a22 - a12 * a12;
            // OpenCV's normalisation: G of Scharr (32x) gradients scaled by 2^-20,
            // i.e. our unit-gradient G / 1024, per window pixel.
            let min_eig = (a22 + a11 - ((a11 - a22).powi(2) + 4.0 * a12 * a12).sqrt()) / (2.0 * area * 1024.0);
            if min_eig < self.params.min_eigen || det < f32::EPSILON {
                if level == 0 {
                    return ([q[0], q[1]], LkStatus::SmallEigen, 0.0);
                }
                continue;
            }
            let inv = 1.0 / det;
            let mean_i: f32 = if self.params.gain { self.ti.iter().sum::<f32>() / area } else { 0.0 };
            let mut gain = 1.0f32;
            let mut prev_delta = [0f32; 2];
            // Coarse levels only hand a start to the next one: epsilon in
            // level-0 pixels (eps 2^level here); level 0 keeps the full epsilon.
            let eps_level = if self.params.coarse_epsilon_scaling {
                self.params.epsilon * (1u32 << level) as f32
            } else {
                self.params.epsilon
            };
            status = LkStatus::NotConverged;
            for it in 0..self.params.max_iterations {
                let (qx0, qy0) = ((q[0] - half).floor(), (q[1] - half).floor());
                if qx0 < -(win as f32) || qx0 >= w as f32 || qy0 < -(win as f32) || qy0 >= h as f32 {
                    if level == 0 {
                        return ([q[0], q[1]], LkStatus::OutOfImage, 0.0);
                    }
                    status = LkStatus::OutOfImage;
                    break;
                }
                let nw = weights(q[0] - half - qx0, q[1] - half - qy0);
                if self.params.gain {
                    // Photometric model J' = gain J, gain from the window means.
                    let (mean_j, _) = window_stats(&nimg, qx0 as isize, qy0 as isize, nw, win, stride, &self.ti, 1.0);
                    if mean_j > 1.0 {
                        gain = (mean_i / mean_j).clamp(0.5, 2.0);
                    }
                }
                let [bx, by] =
                    newton_rhs(&nimg, qx0 as isize, qy0 as isize, nw, win, stride, &self.ti, &self.tx, &self.ty, gain);
                let d = [(a22 * bx - a12 * by) * inv, (a11 * by - a12 * bx) * inv];
                q = [q[0] + d[0], q[1] + d[1]];
                if d[0] * d[0] + d[1] * d[1] <= eps_level * eps_level {
                    status = LkStatus::Tracked;
                    break;
                }
                if it > 0 && (d[0] + prev_delta[0]).abs() < 0.01 && (d[1] + prev_delta[1]).abs() < 0.01 {
                    // Oscillating between two positions: settle in the middle.
                    q = [q[0] - 0.5 * d[0], q[1] - 0.5 * d[1]];
                    status = LkStatus::Tracked;
                    break;
                }
                prev_delta = d;
            }
            if level > 0 && status == LkStatus::OutOfImage {
                // A coarse level that ran off the image says nothing: keep the flow from above.
                continue;
            }
            flow = [q[0] / scale - p0[0], q[1] / scale - p0[1]];
            if level == 0 {
                let (qx0, qy0) = ((q[0] - half).floor(), (q[1] - half).floor());
                let nw = weights(q[0] - half - qx0, q[1] - half - qy0);
                err = window_stats(&nimg, qx0 as isize, qy0 as isize, nw, win, stride, &self.ti, gain).1;
            }
        }
        ([p0[0] + flow[0], p0[1] + flow[1]], status, err)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{reference, GrayImage};

    /// A smooth texture: sinusoids of 6-40 px wavelength, exact at any shift.
    pub fn wave(w: usize, h: usize, dx: f64, dy: f64) -> GrayImage {
        let comps = [
            (0.21, 0.05, 0.3, 30.0),
            (-0.07, 0.19, 1.1, 25.0),
            (0.11, 0.13, 2.0, 20.0),
            (0.31, -0.23, 0.7, 15.0),
            (-0.41, 0.37, 2.9, 10.0),
        ];
        GrayImage::from_fn(w, h, |x, y| {
            let (x, y) = (x as f64 - dx, y as f64 - dy);
            let v: f64 = comps.iter().map(|(a, b, p, amp)| amp * (a * x + b * y + p).sin()).sum();
            (128.0 + v).round().clamp(0.0, 255.0) as u8
        })
    }

    #[test]
    fn single_level_matches_reference_and_truth() {
        let (w, h) = (120, 100);
        let a = wave(w, h, 0.0, 0.0);
        let b = wave(w, h, 1.37, -0.62);
        let params = LkParams { max_level: 0, ..LkParams::default() };
        let mut t = Tracker::new(params, 16).unwrap();
        let (mut pa, mut pb) = (Pyramid::new(w, h, 0).unwrap(), Pyramid::new(w, h, 0).unwrap());
        pa.build(&a.view()).unwrap();
        pb.build(&b.view()).unwrap();
        let pts = [[60.0f32, 50.0], [40.3, 33.7], [80.5, 61.25]];
        let mut next = pts;
        let mut st = [LkStatus::Tracked; 3];
        let mut err = [0f32; 3];
        t.track(&pa, &pb, &pts, &mut next, &mut st, &mut err).unwrap();
        for (i, p) in pts.iter().enumerate() {
            assert_eq!(st[i], LkStatus::Tracked);
            let want = reference::lk_single_level(
                &a,
                &b,
                (f64::from(p[0]), f64::from(p[1])),
                (f64::from(p[0]), f64::from(p[1])),
                10,
                30,
                0.01,
            )
            .unwrap();
            // Scharr vs central-difference templates differ slightly; both must find the shift.
            assert!(
                (f64::from(next[i][0]) - want.0).abs() < 0.03 && (f64::from(next[i][1]) - want.1).abs() < 0.03,
                "{:?} vs {want:?}",
                next[i]
            );
            assert!(
                (next[i][0] - p[0] - 1.37).abs() < 0.03 && (next[i][1] - p[1] + 0.62).abs() < 0.03,
                "{:?}",
                next[i]
            );
        }
    }

    #[test]
    fn pyramid_finds_large_shift_and_flags_lost_points() {
        let (w, h) = (200, 160);
        let a = wave(w, h, 0.0, 0.0);
        let b = wave(w, h, 12.3, 7.8);
        let mut t = Tracker::new(LkParams::default(), 16).unwrap();
        let (mut pa, mut pb) = (Pyramid::new(w, h, 3).unwrap(), Pyramid::new(w, h, 3).unwrap());
        pa.build(&a.view()).unwrap();
        pb.build(&b.view()).unwrap();
        let pts = [[100.0f32, 80.0], [60.0, 60.0], [-50.0, 10.0], [f32::NAN, 1.0]];
        let mut next = pts;
        let mut st = [LkStatus::Tracked; 4];
        let mut err = [0f32; 4];
        t.track(&pa, &pb, &pts, &mut next, &mut st, &mut err).unwrap();
        for i in 0..2 {
            assert!(st[i].is_tracked(), "{:?}", st[i]);
            assert!(
                (next[i][0] - pts[i][0] - 12.3).abs() < 0.05 && (next[i][1] - pts[i][1] - 7.8).abs() < 0.05,
                "{:?}",
                next[i]
            );
        }
        assert_eq!(st[2], LkStatus::OutOfImage);
        assert_eq!(st[3], LkStatus::Invalid);
        // A flat image has no texture to track.
        let flat = GrayImage::from_fn(w, h, |_, _| 90);
        let mut pf = Pyramid::new(w, h, 3).unwrap();
        pf.build(&flat.view()).unwrap();
        let mut n2 = [[100.0f32, 80.0]];
        let mut s2 = [LkStatus::Tracked];
        t.track(&pf, &pf, &[[100.0, 80.0]], &mut n2, &mut s2, &mut [0.0]).unwrap();
        assert_eq!(s2[0], LkStatus::SmallEigen);
    }

    #[test]
    fn forward_backward_and_gain() {
        let (w, h) = (160, 120);
        let a = wave(w, h, 0.0, 0.0);
        let b0 = wave(w, h, 2.5, 1.5);
        // 30 % brighter next frame.
        let b = GrayImage { data: b0.data.iter().map(|&v| ((f32::from(v) * 1.3).min(255.0)) as u8).collect(), ..b0 };
        let (mut pa, mut pb) = (Pyramid::new(w, h, 3).unwrap(), Pyramid::new(w, h, 3).unwrap());
        pa.build(&a.view()).unwrap();
        pb.build(&b.view()).unwrap();
        let pts = [[80.0f32, 60.0]];
        for gain in [false, true] {
            let params = LkParams { forward_backward: Some(0.5), gain, ..LkParams::default() };
            let mut t = Tracker::new(params, 4).unwrap();
            let mut next = pts;
            let mut st = [LkStatus::Tracked];
            t.track(&pa, &pb, &pts, &mut next, &mut st, &mut [0.0]).unwrap();
            let e = ((next[0][0] - 82.5).powi(2) + (next[0][1] - 61.5).powi(2)).sqrt();
            if gain {
                assert!(st[0].is_tracked(), "{:?}", st[0]);
                assert!(e < 0.05, "with gain: error {e}");
            } else {
                // Without the gain term the brighter frame pulls the estimate off.
                assert!(e > 0.05 || st[0] == LkStatus::ForwardBackward, "without gain: error {e}");
            }
        }
        // A point tracked to nonsense fails the forward-backward check.
        let other = wave(w, h, 40.0, -30.0);
        let mut po = Pyramid::new(w, h, 3).unwrap();
        po.build(&other.view()).unwrap();
        let params = LkParams { forward_backward: Some(0.1), max_level: 0, ..LkParams::default() };
        let mut t = Tracker::new(params, 4).unwrap();
        let mut next = pts;
        let mut st = [LkStatus::Tracked];
        t.track(&pa, &po, &pts, &mut next, &mut st, &mut [0.0]).unwrap();
        assert!(
            !st[0].is_tracked() || ((next[0][0] - 120.0).abs() < 0.1 && (next[0][1] - 30.0).abs() < 0.1),
            "{:?} {:?}",
            st,
            next
        );
        assert!(Tracker::new(LkParams { window: 20, ..LkParams::default() }, 1).is_err());
    }
}
