//! Pyramidal Lucas-Kanade after Bouguet (SPEC section 8, [3.5]-[3.9]).
//!
//! Per level, coarse to fine: the template (intensity and gradient of the
//! previous image around the point) is sampled once; then Newton steps
//! `d = G^-1 b` on the next image until the step is below epsilon. A window
//! on a uniform pixel grid shifted by one sub-pixel offset has the *same*
//! bilinear weights at every pixel, so sampling is separable: each source
//! row is blended horizontally once, then neighbouring rows vertically, in
//! kernels whose row length is a compile-time constant (registers, no
//! bounds checks; the compiler vectorises them). The template's gradients
//! are Scharr of the interpolated patch, which equals interpolating Scharr
//! images (both are convolutions), so no level needs gradient images.
//! Windows touching the border take whole-pixel gradients that are zero
//! outside the image, as OpenCV pads its derivatives. At the finest level
//! the window is Gaussian-weighted ([`LkParams::window_sigma`]): the
//! weights go into G and into the template gradients once, so the Newton
//! kernel is the same for both windows.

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
    /// Estimate an offset `b` with `J' = gain J + b` (exposure and lighting
    /// changes): alone, `b` matches the windows' means; with `gain`, the gain
    /// matches their standard deviations and `b` their means (an affine
    /// photometric model).
    pub bias: bool,
    /// Stop coarse levels at `epsilon * 2^level` pixels of their own scale
    /// (the same precision in full-resolution pixels) instead of OpenCV's
    /// `epsilon` at every level; the finest level is unchanged.
    pub coarse_epsilon_scaling: bool,
    /// Standard deviation, pixels, of a Gaussian weight on the window at the
    /// finest level ([3.7]/[3.9] with per-pixel weights). A window spans
    /// flow that varies (depth edges, rotation, perspective); weighting its
    /// centre measures the flow at the point rather than a gradient-weighted
    /// average over 21x21 pixels. `None`: a quarter of the window (the
    /// default); `Some(0.0)`: uniform, OpenCV's model. Coarse levels stay
    /// uniform: they only need the basin, and the full window keeps it wide.
    pub window_sigma: Option<f32>,
}

impl LkParams {
    /// Names of the photometric models for configs: `none`, `gain`, `bias`,
    /// `gain+bias`.
    pub const PHOTOMETRIC: [&'static str; 4] = ["none", "gain", "bias", "gain+bias"];

    /// Sets `gain`/`bias` from a name of [`Self::PHOTOMETRIC`]; `None` for
    /// an unknown name.
    pub fn with_photometric(self, model: &str) -> Option<Self> {
        let (gain, bias) = match model {
            "none" => (false, false),
            "gain" => (true, false),
            "bias" => (false, true),
            "gain+bias" => (true, true),
            _ => return None,
        };
        Some(Self { gain, bias, ..self })
    }

    /// The defaults with a config's window, levels, window weight and
    /// photometric model (`None` for an unknown model name).
    pub fn configured(window: usize, max_level: usize, window_sigma: Option<f32>, photometric: &str) -> Option<Self> {
        Self { window, max_level, window_sigma, ..Self::default() }.with_photometric(photometric)
    }

    /// Whether `sigma` (px) is a usable window weight for a `window`-pixel
    /// window: 0 (uniform) up to the window itself.
    pub fn sigma_in_range(window: usize, sigma: f64) -> bool {
        sigma.is_finite() && (0.0..=window as f64).contains(&sigma)
    }

    /// The finest level's Gaussian sigma in pixels; 0 means uniform.
    pub fn sigma(&self) -> f32 {
        self.window_sigma.unwrap_or(self.window as f32 / 4.0)
    }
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
            bias: false,
            coarse_epsilon_scaling: true,
            window_sigma: None,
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
    /// Interpolated image around the window (interior template path).
    patch: Vec<f32>,
    /// Whole-pixel gradients around the window (border template path).
    gxi: Vec<f32>,
    gyi: Vec<f32>,
    back: Vec<[f32; 2]>,
    back_status: Vec<LkStatus>,
    back_err: Vec<f32>,
    /// Finest-level window weights, rows `stride` apart (zero padding), and
    /// their sum; empty for a uniform window.
    weight: Vec<f32>,
    weight_sum: f32,
}

/// Bilinear weights of a sub-pixel offset.
#[inline]
fn weights(fx: f32, fy: f32) -> [f32; 4] {
    [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy]
}

/// Lanes the window rows are padded to (zero gradient in the padding).
const LANES: usize = 8;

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

/// Bilinear sample at the pixel grid point (x, y) with weights `w`, each
/// tap read through `at`: the border path.
#[inline]
fn bilerp<T>(p: &Plane<'_, T>, x: isize, y: isize, w: [f32; 4], at: fn(&Plane<'_, T>, isize, isize) -> f32) -> f32 {
    w[0] * at(p, x, y) + w[1] * at(p, x + 1, y) + w[2] * at(p, x, y + 1) + w[3] * at(p, x + 1, y + 1)
}

/// Runs `$f::<S>(args)` with the padded row length `S` as a constant, so
/// the per-row arrays live in registers and the loops unroll; `None` for a
/// stride no kernel is built for (the caller takes the general path).
macro_rules! with_stride {
    ($stride:expr, $f:ident $(::<$t:ty>)? ($($arg:expr),* $(,)?)) => {
        match $stride {
            8 => Some($f::<$($t,)? 8>($($arg),*)),
            16 => Some($f::<$($t,)? 16>($($arg),*)),
            24 => Some($f::<$($t,)? 24>($($arg),*)),
            32 => Some($f::<$($t,)? 32>($($arg),*)),
            40 => Some($f::<$($t,)? 40>($($arg),*)),
            48 => Some($f::<$($t,)? 48>($($arg),*)),
            56 => Some($f::<$($t,)? 56>($($arg),*)),
            64 => Some($f::<$($t,)? 64>($($arg),*)),
            _ => None,
        }
    };
}

/// Horizontal half of the separable bilinear sample,
/// `out[k] = wx0 row[k] + wx1 row[k + 1]`: each source row is converted and
/// blended once and then serves as the lower row of one output row and the
/// upper row of the next.
#[inline(always)]
fn hlerp<T: Copy + Into<f32>, const S: usize>(row: &[T], wx: [f32; 2], out: &mut [f32; S]) {
    let row = &row[..S + 1];
    for k in 0..S {
        out[k] = wx[0] * row[k].into() + wx[1] * row[k + 1].into();
    }
}

/// Where a `S + 1` by `rows + 1` block at (x0, y0) lies wholly in the
/// padded buffer: the index of its top-left pixel (fast path), else `None`.
#[inline]
fn block_base<T: Copy>(p: &Plane<'_, T>, x0: isize, y0: isize, cols: usize, rows: usize) -> Option<usize> {
    p.fast(x0, y0, cols + 1, rows + 1)
}

/// Fast path of [`sample`]: `rows` rows of `S` samples (columns from `win`
/// on are set to zero by the caller).
#[inline(always)]
fn sample_rows<T: Copy + Into<f32>, const S: usize>(
    data: &[T],
    base: usize,
    pitch: usize,
    wx: [f32; 2],
    wy: [f32; 2],
    rows: usize,
    out: &mut [f32],
) {
    let mut top = [0f32; S];
    hlerp(&data[base..], wx, &mut top);
    for (r, o) in out.chunks_exact_mut(S).take(rows).enumerate() {
        let mut bot = [0f32; S];
        hlerp(&data[base + (r + 1) * pitch..], wx, &mut bot);
        for k in 0..S {
            o[k] = wy[0] * top[k] + wy[1] * bot[k];
        }
        top = bot;
    }
}

/// Fast path of [`sample`] for a whole-pixel position: a plain conversion.
#[inline(always)]
fn copy_rows<T: Copy + Into<f32>, const S: usize>(
    data: &[T],
    base: usize,
    pitch: usize,
    scale: f32,
    rows: usize,
    out: &mut [f32],
) {
    for (r, o) in out.chunks_exact_mut(S).take(rows).enumerate() {
        let src = &data[base + r * pitch..][..S];
        for k in 0..S {
            o[k] = scale * src[k].into();
        }
    }
}

/// Samples the `win x win` window with top-left pixel (x0, y0) and
/// sub-pixel offset (fx, fy) into `out` (rows `stride` apart, the padding
/// columns zero), scaled.
#[inline]
#[allow(clippy::too_many_arguments)]
fn sample<T: Copy + Into<f32>>(
    p: &Plane<'_, T>,
    x0: isize,
    y0: isize,
    f: [f32; 2],
    win: usize,
    stride: usize,
    scale: f32,
    out: &mut [f32],
    border: fn(&Plane<'_, T>, isize, isize) -> f32,
) {
    let out = &mut out[..win * stride];
    let done = if f == [0.0, 0.0] {
        block_base(p, x0, y0, stride, win)
            .and_then(|base| with_stride!(stride, copy_rows::<T>(p.data, base, p.pitch, scale, win, out)))
    } else {
        let (wx, wy) = ([(1.0 - f[0]) * scale, f[0] * scale], [1.0 - f[1], f[1]]);
        block_base(p, x0, y0, stride, win)
            .and_then(|base| with_stride!(stride, sample_rows::<T>(p.data, base, p.pitch, wx, wy, win, out)))
    };
    if done.is_some() {
        for o in out.chunks_exact_mut(stride) {
            o[win..].fill(0.0);
        }
        return;
    }
    let w = weights(f[0], f[1]);
    let w = [w[0] * scale, w[1] * scale, w[2] * scale, w[3] * scale];
    for (r, o) in out.chunks_exact_mut(stride).enumerate() {
        for (j, v) in o.iter_mut().enumerate() {
            *v = if j < win { bilerp(p, x0 + j as isize, y0 + r as isize, w, border) } else { 0.0 };
        }
    }
}

/// Template of a window whose bilinear taps all lie inside the image: the
/// image bilinearly sampled on a patch one pixel larger on every side, then
/// Scharr on the patch. Bilinear sampling and Scharr are both convolutions,
/// so they commute: this equals sampling the level's Scharr images (as
/// OpenCV does) without computing gradients of whole levels. `base` is the
/// index of pixel (x0 - 1, y0 - 1); `P` (patch row length) is `S + 8`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn template_rows<const S: usize, const P: usize>(
    data: &[u8],
    base: usize,
    pitch: usize,
    f: [f32; 2],
    win: usize,
    patch: &mut [f32],
    ti: &mut [f32],
    tx: &mut [f32],
    ty: &mut [f32],
) {
    let (wx, wy) = ([1.0 - f[0], f[0]], [1.0 - f[1], f[1]]);
    let mut top = [0f32; P];
    hlerp(&data[base..], wx, &mut top);
    for (r, row) in patch.chunks_exact_mut(P).take(win + 2).enumerate() {
        let mut bot = [0f32; P];
        hlerp(&data[base + (r + 1) * pitch..], wx, &mut bot);
        for k in 0..P {
            row[k] = wy[0] * top[k] + wy[1] * bot[k];
        }
        top = bot;
    }
    // Scharr is 32x the unit gradient.
    const C: f32 = 1.0 / 32.0;
    for r in 0..win {
        let (a, b, c) = (&patch[r * P..][..P], &patch[(r + 1) * P..][..P], &patch[(r + 2) * P..][..P]);
        let (i, gx, gy) = (&mut ti[r * S..][..S], &mut tx[r * S..][..S], &mut ty[r * S..][..S]);
        for k in 0..S {
            i[k] = b[k + 1];
            gx[k] = (3.0 * (a[k + 2] - a[k]) + 10.0 * (b[k + 2] - b[k]) + 3.0 * (c[k + 2] - c[k])) * C;
            gy[k] = (3.0 * (c[k] - a[k]) + 10.0 * (c[k + 1] - a[k + 1]) + 3.0 * (c[k + 2] - a[k + 2])) * C;
        }
    }
}

/// Runs [`template_rows`] with the stride and patch length as constants.
/// Kept as its own function: the same dispatch written inside
/// `Tracker::template` measured 60 % slower tracking.
#[inline]
#[allow(clippy::too_many_arguments)]
fn template_fast(
    stride: usize,
    data: &[u8],
    base: usize,
    pitch: usize,
    f: [f32; 2],
    win: usize,
    patch: &mut [f32],
    ti: &mut [f32],
    tx: &mut [f32],
    ty: &mut [f32],
) -> Option<()> {
    match stride {
        8 => template_rows::<8, 16>(data, base, pitch, f, win, patch, ti, tx, ty),
        16 => template_rows::<16, 24>(data, base, pitch, f, win, patch, ti, tx, ty),
        24 => template_rows::<24, 32>(data, base, pitch, f, win, patch, ti, tx, ty),
        32 => template_rows::<32, 40>(data, base, pitch, f, win, patch, ti, tx, ty),
        _ => return None,
    }
    Some(())
}

/// Scharr gradients (x, y) at whole pixels of the block with top-left
/// (x0, y0), `rows` by `cols`, into `gx`/`gy` (rows `cols` apart, unit
/// scale); zero at pixels outside the image, as OpenCV pads derivatives,
/// so pixels beyond the border add nothing to G and b. Inside, reflect-101
/// neighbours, as the level's border.
#[allow(clippy::too_many_arguments)]
fn grad_block(p: &Plane<'_, u8>, x0: isize, y0: isize, cols: usize, rows: usize, gx: &mut [f32], gy: &mut [f32]) {
    const C: f32 = 1.0 / 32.0;
    let (w, h) = (p.w as isize, p.h as isize);
    // Columns inside the image, as a range of block columns.
    let c0 = (-x0).clamp(0, cols as isize) as usize;
    let c1 = (w - x0).clamp(c0 as isize, cols as isize) as usize;
    let direct = p.fast(x0 + c0 as isize - 1, y0 - 1, c1 - c0 + 2, rows + 2).is_some();
    for r in 0..rows {
        let (ox, oy) = (&mut gx[r * cols..][..cols], &mut gy[r * cols..][..cols]);
        ox.fill(0.0);
        oy.fill(0.0);
        let y = y0 + r as isize;
        if y < 0 || y >= h || c0 >= c1 {
            continue;
        }
        if direct {
            let at = |dy: isize| {
                let i = p.origin as isize + (y + dy) * p.pitch as isize + x0 + c0 as isize - 1;
                &p.data[i as usize..][..c1 - c0 + 2]
            };
            let (a, b, c) = (at(-1), at(0), at(1));
            for (k, (vx, vy)) in ox[c0..c1].iter_mut().zip(oy[c0..c1].iter_mut()).enumerate() {
                let v = |j: usize| 3.0 * f32::from(a[j]) + 10.0 * f32::from(b[j]) + 3.0 * f32::from(c[j]);
                let d = |j: usize| f32::from(c[j]) - f32::from(a[j]);
                *vx = (v(k + 2) - v(k)) * C;
                *vy = (3.0 * (d(k) + d(k + 2)) + 10.0 * d(k + 1)) * C;
            }
        } else {
            for k in c0..c1 {
                let x = x0 + k as isize;
                let at = |dx: isize, dy: isize| img_at(p, x + dx, y + dy);
                ox[k] =
                    (3.0 * (at(1, -1) - at(-1, -1)) + 10.0 * (at(1, 0) - at(-1, 0)) + 3.0 * (at(1, 1) - at(-1, 1))) * C;
                oy[k] =
                    (3.0 * (at(-1, 1) - at(-1, -1)) + 10.0 * (at(0, 1) - at(0, -1)) + 3.0 * (at(1, 1) - at(1, -1))) * C;
            }
        }
    }
}

/// Bilinear sample of a small dense block (rows `pitch` apart) with
/// sub-pixel offset `f`: `win` rows of `stride`, the padding columns zero.
fn bilerp_block(src: &[f32], pitch: usize, f: [f32; 2], win: usize, stride: usize, out: &mut [f32]) {
    let w = weights(f[0], f[1]);
    for (r, o) in out.chunks_exact_mut(stride).take(win).enumerate() {
        let (r0, r1) = (&src[r * pitch..][..win + 1], &src[(r + 1) * pitch..][..win + 1]);
        for (j, v) in o[..win].iter_mut().enumerate() {
            *v = w[0] * r0[j] + w[1] * r0[j + 1] + w[2] * r1[j] + w[3] * r1[j + 1];
        }
        o[win..].fill(0.0);
    }
}

/// The spatial gradient matrix G = sum (gx^2, gx gy, gy^2) of the template
/// [3.7], in `S`-wide lane accumulators.
#[inline(always)]
fn gram<const S: usize>(tx: &[f32], ty: &[f32], rows: usize) -> [f32; 3] {
    let (mut l11, mut l12, mut l22) = ([0f32; S], [0f32; S], [0f32; S]);
    for (gx, gy) in tx.chunks_exact(S).zip(ty.chunks_exact(S)).take(rows) {
        let (Ok(gx), Ok(gy)) = (<&[f32; S]>::try_from(gx), <&[f32; S]>::try_from(gy)) else {
            continue;
        };
        for k in 0..S {
            l11[k] += gx[k] * gx[k];
            l12[k] += gx[k] * gy[k];
            l22[k] += gy[k] * gy[k];
        }
    }
    [l11.iter().sum(), l12.iter().sum(), l22.iter().sum()]
}

/// Separable Gaussian weights of a `win x win` window centred on its middle
/// pixel, rows `stride` apart, zero in the padding columns.
fn gaussian_window(win: usize, stride: usize, sigma: f32) -> Vec<f32> {
    let c = (win / 2) as f32;
    let g: Vec<f32> = (0..win).map(|i| (-((i as f32 - c).powi(2)) / (2.0 * sigma * sigma)).exp()).collect();
    let mut w = vec![0.0; win * stride];
    for (r, row) in w.chunks_exact_mut(stride).enumerate() {
        for (j, v) in row[..win].iter_mut().enumerate() {
            *v = g[r] * g[j];
        }
    }
    w
}

/// The weighted G = sum w (gx^2, gx gy, gy^2) ([3.7] with weights), and
/// the gradients multiplied by the weights in place, so that the Newton
/// right-hand side becomes sum w e grad without a change to its kernel.
#[inline(always)]
fn gram_weighted<const S: usize>(tx: &mut [f32], ty: &mut [f32], wt: &[f32], rows: usize) -> [f32; 3] {
    let (mut l11, mut l12, mut l22) = ([0f32; S], [0f32; S], [0f32; S]);
    for ((gx, gy), w) in tx.chunks_exact_mut(S).zip(ty.chunks_exact_mut(S)).zip(wt.chunks_exact(S)).take(rows) {
        // Fixed-length rows: no bounds checks, so the loop vectorises.
        let (Ok(gx), Ok(gy), Ok(w)) =
            (<&mut [f32; S]>::try_from(gx), <&mut [f32; S]>::try_from(gy), <&[f32; S]>::try_from(w))
        else {
            continue;
        };
        for k in 0..S {
            let (wx, wy) = (w[k] * gx[k], w[k] * gy[k]);
            l11[k] += wx * gx[k];
            l12[k] += wx * gy[k];
            l22[k] += wy * gy[k];
            gx[k] = wx;
            gy[k] = wy;
        }
    }
    [l11.iter().sum(), l12.iter().sum(), l22.iter().sum()]
}

/// General-stride path of [`gram_weighted`].
fn weigh(tx: &mut [f32], ty: &mut [f32], wt: &[f32]) -> [f32; 3] {
    let mut g = [0f32; 3];
    for ((gx, gy), w) in tx.iter_mut().zip(ty.iter_mut()).zip(wt) {
        let (wx, wy) = (w * *gx, w * *gy);
        g[0] += wx * *gx;
        g[1] += wx * *gy;
        g[2] += wy * *gy;
        *gx = wx;
        *gy = wy;
    }
    g
}

/// Fast path of [`newton_rhs`]; `wy` carries the gain.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn newton_rows<const S: usize>(
    data: &[u8],
    base: usize,
    pitch: usize,
    wx: [f32; 2],
    wy: [f32; 2],
    rows: usize,
    ti: &[f32],
    tx: &[f32],
    ty: &[f32],
) -> [f32; 2] {
    let (mut ax, mut ay) = ([0f32; S], [0f32; S]);
    let mut top = [0f32; S];
    hlerp(&data[base..], wx, &mut top);
    for r in 0..rows {
        let mut bot = [0f32; S];
        hlerp(&data[base + (r + 1) * pitch..], wx, &mut bot);
        let k0 = r * S;
        let (i, gx, gy) = (&ti[k0..][..S], &tx[k0..][..S], &ty[k0..][..S]);
        for k in 0..S {
            let e = i[k] - (wy[0] * top[k] + wy[1] * bot[k]);
            ax[k] += e * gx[k];
            ay[k] += e * gy[k];
        }
        top = bot;
    }
    [ax.iter().sum(), ay.iter().sum()]
}

/// The right-hand side of the Newton step, `b = sum (I - gain J) grad I`,
/// the next image `J` sampled on the fly at sub-pixel offset `f`.
#[inline]
#[allow(clippy::too_many_arguments)]
fn newton_rhs(
    p: &Plane<'_, u8>,
    x0: isize,
    y0: isize,
    f: [f32; 2],
    win: usize,
    stride: usize,
    ti: &[f32],
    tx: &[f32],
    ty: &[f32],
    gain: f32,
) -> [f32; 2] {
    let (wx, wy) = ([1.0 - f[0], f[0]], [(1.0 - f[1]) * gain, f[1] * gain]);
    if let Some(b) = block_base(p, x0, y0, stride, win)
        .and_then(|base| with_stride!(stride, newton_rows(p.data, base, p.pitch, wx, wy, win, ti, tx, ty)))
    {
        return b;
    }
    let w = weights(f[0], f[1]);
    let w = [w[0] * gain, w[1] * gain, w[2] * gain, w[3] * gain];
    let (mut bx, mut by) = (0f32, 0f32);
    for r in 0..win {
        for j in 0..win {
            let k = r * stride + j;
            let e = ti[k] - bilerp(p, x0 + j as isize, y0 + r as isize, w, img_at);
            bx += e * tx[k];
            by += e * ty[k];
        }
    }
    [bx, by]
}

/// Fast path of [`window_stats`]: sums of `J`, `J^2` and `|I - gain J - bias|`
/// over the first `win` columns.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn stats_rows<const S: usize>(
    data: &[u8],
    base: usize,
    pitch: usize,
    wx: [f32; 2],
    wy: [f32; 2],
    rows: usize,
    win: usize,
    ti: &[f32],
    photo: [f32; 2],
) -> [f32; 3] {
    let mask: [f32; S] = core::array::from_fn(|k| if k < win { 1.0 } else { 0.0 });
    let (mut sj, mut sq, mut sa) = ([0f32; S], [0f32; S], [0f32; S]);
    let mut top = [0f32; S];
    hlerp(&data[base..], wx, &mut top);
    for r in 0..rows {
        let mut bot = [0f32; S];
        hlerp(&data[base + (r + 1) * pitch..], wx, &mut bot);
        let i = &ti[r * S..][..S];
        for k in 0..S {
            let jv = mask[k] * (wy[0] * top[k] + wy[1] * bot[k]);
            sj[k] += jv;
            sq[k] += jv * jv;
            sa[k] += mask[k] * (i[k] - photo[0] * jv - photo[1]).abs();
        }
        top = bot;
    }
    [sj.iter().sum(), sq.iter().sum(), sa.iter().sum()]
}

/// The next window's brightness statistics against the template.
struct WindowStats {
    mean: f32,
    std: f32,
    /// Mean absolute difference `|I - gain J - bias|`: the reported error.
    mad: f32,
}

/// Mean and standard deviation of the next window and its mean absolute
/// difference to the template under the photometric model `photo` =
/// (gain, bias): for the gain/bias estimate and the reported error.
#[allow(clippy::too_many_arguments)]
fn window_stats(
    p: &Plane<'_, u8>,
    x0: isize,
    y0: isize,
    f: [f32; 2],
    win: usize,
    stride: usize,
    ti: &[f32],
    photo: [f32; 2],
) -> WindowStats {
    let n = (win * win) as f32;
    let (wx, wy) = ([1.0 - f[0], f[0]], [1.0 - f[1], f[1]]);
    let sums = block_base(p, x0, y0, stride, win)
        .and_then(|base| with_stride!(stride, stats_rows(p.data, base, p.pitch, wx, wy, win, win, ti, photo)))
        .unwrap_or_else(|| {
            // Near the border: the padding is the mirror img_at computes, so one path serves.
            let w = weights(f[0], f[1]);
            let mut s = [0f32; 3];
            for r in 0..win {
                for j in 0..win {
                    let jv = bilerp(p, x0 + j as isize, y0 + r as isize, w, img_at);
                    s[0] += jv;
                    s[1] += jv * jv;
                    s[2] += (ti[r * stride + j] - photo[0] * jv - photo[1]).abs();
                }
            }
            s
        });
    let mean = sums[0] / n;
    WindowStats { mean, std: (sums[1] / n - mean * mean).max(0.0).sqrt(), mad: sums[2] / n }
}

/// Gain and bias of `J' = gain J + bias` from the template's and the next
/// window's statistics, as `params` enables them; (1, 0) otherwise.
fn photometric(params: &LkParams, mean_i: f32, std_i: f32, next: &WindowStats) -> [f32; 2] {
    let gain = match (params.gain, params.bias) {
        (true, true) if next.std > 1.0 => (std_i / next.std).clamp(0.5, 2.0),
        (true, false) if next.mean > 1.0 => (mean_i / next.mean).clamp(0.5, 2.0),
        _ => 1.0,
    };
    let bias = if params.bias { mean_i - gain * next.mean } else { 0.0 };
    [gain, bias]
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
        let sigma = params.sigma();
        if !LkParams::sigma_in_range(params.window, f64::from(sigma)) {
            return Err(VisionError::BadParameter("LK window sigma must be 0 (uniform) up to the window"));
        }
        let stride = params.window.next_multiple_of(LANES);
        let n = params.window * stride;
        let weight = if sigma > 0.0 { gaussian_window(params.window, stride, sigma) } else { Vec::new() };
        let weight_sum = weight.iter().sum();
        Ok(Self {
            weight,
            weight_sum,
            params,
            ti: vec![0.0; n],
            tx: vec![0.0; n],
            ty: vec![0.0; n],
            patch: vec![0.0; (params.window + 2) * (params.window.next_multiple_of(LANES) + 8)],
            gxi: vec![0.0; (params.window + 1) * (params.window + 1)],
            gyi: vec![0.0; (params.window + 1) * (params.window + 1)],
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

    /// Samples the template (image and unit gradients of the previous level)
    /// of the window with top-left pixel (x0, y0) and sub-pixel offset `f`.
    fn template(&mut self, p: &Plane<'_, u8>, x0: isize, y0: isize, f: [f32; 2], win: usize, stride: usize) {
        let interior = x0 >= 0 && y0 >= 0 && x0 + (win as isize) < p.w as isize && y0 + (win as isize) < p.h as isize;
        if interior {
            let (ti, tx, ty) = (&mut self.ti[..], &mut self.tx[..], &mut self.ty[..]);
            let done = p
                .fast(x0 - 1, y0 - 1, stride + 9, win + 3)
                .and_then(|base| template_fast(stride, p.data, base, p.pitch, f, win, &mut self.patch, ti, tx, ty));
            if done.is_some() {
                for ((i, gx), gy) in
                    ti.chunks_exact_mut(stride).zip(tx.chunks_exact_mut(stride)).zip(ty.chunks_exact_mut(stride))
                {
                    i[win..].fill(0.0);
                    gx[win..].fill(0.0);
                    gy[win..].fill(0.0);
                }
                return;
            }
        }
        sample(p, x0, y0, f, win, stride, 1.0, &mut self.ti, img_at);
        grad_block(p, x0, y0, win + 1, win + 1, &mut self.gxi, &mut self.gyi);
        bilerp_block(&self.gxi, win + 1, f, win, stride, &mut self.tx);
        bilerp_block(&self.gyi, win + 1, f, win, stride, &mut self.ty);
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
        // Flow carried down the levels, in level-0 pixels.
        let mut flow = [guess[0] - p0[0], guess[1] - p0[1]];
        for level in (1..=top).rev() {
            // A coarse level that fails says nothing: keep the flow from above.
            if let Solve::Done { q, status: s, .. } =
                self.solve_level(prev.level(level), next.level(level), p0, flow, level, false)
            {
                if s != LkStatus::OutOfImage {
                    let scale = 1.0 / (1u32 << level) as f32;
                    flow = [q[0] / scale - p0[0], q[1] / scale - p0[1]];
                }
            }
        }
        let (l0p, l0n) = (prev.level(0), next.level(0));
        let mut out = self.solve_level(l0p, l0n, p0, flow, 0, !self.weight.is_empty());
        if !self.weight.is_empty() && !matches!(out, Solve::Done { status: LkStatus::Tracked, .. }) {
            // The weighted window failed (its centre ran off the image, too
            // little texture near the point, no convergence): the uniform
            // window, which sees more of the image, decides.
            out = self.solve_level(l0p, l0n, p0, flow, 0, false);
        }
        match out {
            Solve::Skip(status) => ([p0[0] + flow[0], p0[1] + flow[1]], status, 0.0),
            Solve::Done { q, status: LkStatus::OutOfImage, .. } => (q, LkStatus::OutOfImage, 0.0),
            Solve::Done { q, status, photo } => {
                let half = (self.params.window / 2) as f32;
                let (win, stride) = (self.params.window, self.params.window.next_multiple_of(LANES));
                let (qx0, qy0) = ((q[0] - half).floor(), (q[1] - half).floor());
                let nf = [q[0] - half - qx0, q[1] - half - qy0];
                let nimg = Plane::new(&l0n.img, l0n);
                let err = window_stats(&nimg, qx0 as isize, qy0 as isize, nf, win, stride, &self.ti, photo).mad;
                (q, status, err)
            }
        }
    }

    /// Newton iterations on one level from the flow `flow` (level-0 pixels)
    /// of the point `p0` (level-0 pixels); the result in this level's pixels.
    fn solve_level(
        &mut self,
        lp: &Level,
        ln: &Level,
        p0: [f32; 2],
        flow: [f32; 2],
        level: usize,
        weighted: bool,
    ) -> Solve {
        let half = (self.params.window / 2) as f32;
        let win = self.params.window;
        let stride = win.next_multiple_of(LANES);
        let scale = 1.0 / (1u32 << level) as f32;
        let (w, h) = (lp.width, lp.height);
        let pp = [p0[0] * scale, p0[1] * scale];
        let mut q = [pp[0] + flow[0] * scale, pp[1] + flow[1] * scale];
        let (px0, py0) = ((pp[0] - half).floor(), (pp[1] - half).floor());
        if px0 < -(win as f32) || px0 >= w as f32 || py0 < -(win as f32) || py0 >= h as f32 {
            return Solve::Skip(LkStatus::OutOfImage);
        }
        let tf = [pp[0] - half - px0, pp[1] - half - py0];
        let pimg = Plane::new(&lp.img, lp);
        let nimg = Plane::new(&ln.img, ln);
        self.template(&pimg, px0 as isize, py0 as isize, tf, win, stride);
        let [a11, a12, a22] = if weighted {
            // G = sum w grad grad^T; the gradients keep the weight for b.
            let (tx, ty, wt) = (&mut self.tx[..], &mut self.ty[..], &self.weight[..]);
            with_stride!(stride, gram_weighted(tx, ty, wt, win)).unwrap_or_else(|| weigh(tx, ty, wt))
        } else {
            with_stride!(stride, gram(&self.tx, &self.ty, win)).unwrap_or_else(|| {
                let g = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(u, v)| u * v).sum::<f32>();
                [g(&self.tx, &self.tx), g(&self.tx, &self.ty), g(&self.ty, &self.ty)]
            })
        };
        // Per window pixel; with weights, their sum stands for the pixel count.
        let area = if weighted { self.weight_sum } else { (win * win) as f32 };
        let det = a11 * a22 - a12 * a12;
        // OpenCV's normalisation: G of Scharr (32x) gradients scaled by 2^-20,
        // i.e. our unit-gradient G / 1024, per window pixel.
        let min_eig = (a22 + a11 - ((a11 - a22).powi(2) + 4.0 * a12 * a12).sqrt()) / (2.0 * area * 1024.0);
        if min_eig < self.params.min_eigen || det < f32::EPSILON {
            return Solve::Skip(LkStatus::SmallEigen);
        }
        let inv = 1.0 / det;
        let adapt = self.params.gain || self.params.bias;
        let (mean_i, std_i) = if adapt {
            let n = (win * win) as f32;
            let mean = self.ti.iter().sum::<f32>() / n;
            (mean, (self.ti.iter().map(|v| v * v).sum::<f32>() / n - mean * mean).max(0.0).sqrt())
        } else {
            (0.0, 0.0)
        };
        // b = sum (I - gain J - bias) g = sum (I - gain J) g - bias sum g: the
        // offset needs only the template's gradient sums, not the kernel.
        let gsum = if self.params.bias { [self.tx.iter().sum::<f32>(), self.ty.iter().sum::<f32>()] } else { [0.0; 2] };
        let mut photo = [1.0f32, 0.0];
        let mut prev_delta = [0f32; 2];
        // Coarse levels only hand a start to the next one: epsilon in
        // level-0 pixels (eps 2^level here); level 0 keeps the full epsilon.
        let eps_level = if self.params.coarse_epsilon_scaling {
            self.params.epsilon * (1u32 << level) as f32
        } else {
            self.params.epsilon
        };
        let mut status = LkStatus::NotConverged;
        for it in 0..self.params.max_iterations {
            let (qx0, qy0) = ((q[0] - half).floor(), (q[1] - half).floor());
            if qx0 < -(win as f32) || qx0 >= w as f32 || qy0 < -(win as f32) || qy0 >= h as f32 {
                status = LkStatus::OutOfImage;
                break;
            }
            let nf = [q[0] - half - qx0, q[1] - half - qy0];
            if adapt {
                let next = window_stats(&nimg, qx0 as isize, qy0 as isize, nf, win, stride, &self.ti, [1.0, 0.0]);
                photo = photometric(&self.params, mean_i, std_i, &next);
            }
            let [bx, by] =
                newton_rhs(&nimg, qx0 as isize, qy0 as isize, nf, win, stride, &self.ti, &self.tx, &self.ty, photo[0]);
            let (bx, by) = (bx - photo[1] * gsum[0], by - photo[1] * gsum[1]);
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
        Solve::Done { q, status, photo }
    }
}

/// Outcome of [`Tracker::solve_level`].
enum Solve {
    /// The level could not be used (template off the image, too little texture).
    Skip(LkStatus),
    /// Iterated: the position in the level's pixels (at level 0 the image's),
    /// why it stopped, and the photometric model (gain, bias) in use.
    Done { q: [f32; 2], status: LkStatus, photo: [f32; 2] },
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
        let (mut pa, mut pb) = (Pyramid::new(w, h, 0).unwrap(), Pyramid::new(w, h, 0).unwrap());
        pa.build(&a.view()).unwrap();
        pb.build(&b.view()).unwrap();
        let pts = [[60.0f32, 50.0], [40.3, 33.7], [80.5, 61.25]];
        // Uniform (OpenCV's) and Gaussian-weighted windows, each against the
        // reference with the same weights.
        for sigma in [0.0f32, 5.25, 3.0] {
            let params = LkParams { max_level: 0, window_sigma: Some(sigma), ..LkParams::default() };
            let mut t = Tracker::new(params, 16).unwrap();
            let mut next = pts;
            let mut st = [LkStatus::Tracked; 3];
            let mut err = [0f32; 3];
            t.track(&pa, &pb, &pts, &mut next, &mut st, &mut err).unwrap();
            for (i, p) in pts.iter().enumerate() {
                assert_eq!(st[i], LkStatus::Tracked);
                let (x, y) = (f64::from(p[0]), f64::from(p[1]));
                let want = reference::lk_single_level(&a, &b, (x, y), (x, y), 10, 30, 0.01, f64::from(sigma)).unwrap();
                // Scharr vs central-difference templates differ slightly; both must find the shift.
                assert!(
                    (f64::from(next[i][0]) - want.0).abs() < 0.03 && (f64::from(next[i][1]) - want.1).abs() < 0.03,
                    "sigma {sigma}: {:?} vs {want:?}",
                    next[i]
                );
                assert!(
                    (next[i][0] - p[0] - 1.37).abs() < 0.03 && (next[i][1] - p[1] + 0.62).abs() < 0.03,
                    "sigma {sigma}: {:?}",
                    next[i]
                );
            }
        }
    }

    /// Where the flow varies across the window, the weighted window measures
    /// the point's own flow: texture only left of the point, the image
    /// stretched horizontally about x = 0 (flow grows with x). The uniform
    /// window reports the flow of the textured pixels' centre, left of the
    /// point; the weighted one is nearer the truth. A point whose weighted
    /// solve fails (no texture under the weights) keeps the uniform result
    /// instead of being lost.
    #[test]
    fn weighted_window_measures_the_flow_at_the_point() {
        let (w, h) = (160, 80);
        let stretch = 1.04f64;
        let tex = |x: f64, y: f64| {
            let v = 128.0 + 50.0 * (0.31 * x + 0.17 * y).sin() + 40.0 * (0.23 * y - 0.41 * x).cos();
            if x < 100.0 {
                v
            } else {
                128.0
            }
        };
        let a = GrayImage::from_fn(w, h, |x, y| tex(x as f64, y as f64).round() as u8);
        let b = GrayImage::from_fn(w, h, |x, y| tex(x as f64 / stretch, y as f64).round() as u8);
        let (mut pa, mut pb) = (Pyramid::new(w, h, 0).unwrap(), Pyramid::new(w, h, 0).unwrap());
        pa.build(&a.view()).unwrap();
        pb.build(&b.view()).unwrap();
        let p = [[99.0f32, 40.0]];
        let truth = 99.0 * stretch as f32;
        let mut errs = Vec::new();
        for sigma in [0.0f32, 5.25] {
            let params = LkParams { max_level: 0, window_sigma: Some(sigma), ..LkParams::default() };
            let mut t = Tracker::new(params, 1).unwrap();
            let (mut next, mut st, mut err) = (p, [LkStatus::Tracked], [0f32]);
            t.track(&pa, &pb, &p, &mut next, &mut st, &mut err).unwrap();
            assert!(st[0].is_tracked(), "sigma {sigma}: {:?}", st[0]);
            errs.push((next[0][0] - truth).abs());
        }
        // Measured: uniform 0.142 px, weighted 0.089 px off.
        assert!(errs[1] < 0.75 * errs[0] && errs[0] > 0.1, "uniform {} px, weighted {} px off", errs[0], errs[1]);

        // A flat disc of radius 6 px around the point, texture outside: a
        // narrow weight (sigma 1 px) sees no gradient (G too small), so the
        // uniform window, which sees the texture, decides and the point is
        // tracked.
        let ring = |x: f64, y: f64| {
            let r = (x - 80.0).hypot(y - 40.0);
            128.0 + if r > 6.0 { 50.0 * (0.31 * x + 0.17 * y).sin() + 40.0 * (0.23 * y - 0.41 * x).cos() } else { 0.0 }
        };
        let a = GrayImage::from_fn(w, h, |x, y| ring(x as f64, y as f64).round() as u8);
        let b = GrayImage::from_fn(w, h, |x, y| ring(x as f64 - 0.6, y as f64 + 0.3).round() as u8);
        pa.build(&a.view()).unwrap();
        pb.build(&b.view()).unwrap();
        let p = [[80.0f32, 40.0]];
        let mut ends = Vec::new();
        for sigma in [0.0f32, 1.0] {
            let params = LkParams { max_level: 0, window_sigma: Some(sigma), ..LkParams::default() };
            let mut t = Tracker::new(params, 1).unwrap();
            let (mut next, mut st, mut err) = (p, [LkStatus::Tracked], [0f32]);
            t.track(&pa, &pb, &p, &mut next, &mut st, &mut err).unwrap();
            assert_eq!(st[0], LkStatus::Tracked, "sigma {sigma}");
            ends.push(next[0]);
        }
        assert_eq!(ends[0], ends[1], "the weighted solve fell back to the uniform one");
        assert!((ends[0][0] - 80.6).abs() < 0.05 && (ends[0][1] - 39.7).abs() < 0.05, "{:?}", ends[0]);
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

    /// An offset (+40 grey levels), and an offset with a contrast change
    /// (x1.3, -40): the bias term, and gain with bias, follow them; plain LK
    /// is pulled off.
    #[test]
    fn bias_and_gain_with_bias() {
        let (w, h) = (160, 120);
        let a = wave(w, h, 0.0, 0.0);
        let b0 = wave(w, h, 2.5, 1.5);
        let remap = |k: f32, c: f32| GrayImage {
            data: b0.data.iter().map(|&v| (f32::from(v) * k + c).round().clamp(0.0, 255.0) as u8).collect(),
            ..b0.clone()
        };
        let (mut pa, mut pb) = (Pyramid::new(w, h, 3).unwrap(), Pyramid::new(w, h, 3).unwrap());
        pa.build(&a.view()).unwrap();
        let pts = [[80.0f32, 60.0], [60.0, 50.0], [100.0, 70.0]];
        for (k, c, gain) in [(1.0, 40.0, false), (1.3, -40.0, true)] {
            pb.build(&remap(k, c).view()).unwrap();
            let mut worst = [0f32; 2];
            for (m, bias) in [false, true].into_iter().enumerate() {
                let params = LkParams { gain: gain && bias, bias, ..LkParams::default() };
                let mut t = Tracker::new(params, 4).unwrap();
                let (mut next, mut st, mut err) = (pts, [LkStatus::Tracked; 3], [0f32; 3]);
                t.track(&pa, &pb, &pts, &mut next, &mut st, &mut err).unwrap();
                for (p, q) in pts.iter().zip(&next) {
                    let e = ((q[0] - p[0] - 2.5).powi(2) + (q[1] - p[1] - 1.5).powi(2)).sqrt();
                    worst[m] = worst[m].max(e);
                }
                if bias {
                    assert!(st.iter().all(|s| s.is_tracked()), "{st:?}");
                    // The residual is measured under the model: small once it fits.
                    assert!(err.iter().all(|&e| e < 3.0), "x{k} {c:+}: residual {err:?}");
                }
            }
            assert!(worst[1] < 0.05, "x{k} {c:+}: with the photometric model {} px off", worst[1]);
            assert!(worst[0] > 2.0 * worst[1], "x{k} {c:+}: plain {} px vs model {} px", worst[0], worst[1]);
        }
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
    /// Both template paths (Scharr of the interpolated patch inside, whole-
    /// pixel gradients zero outside the image near the border) against
    /// bilinear sampling of the level's precomputed Scharr images.
    #[test]
    fn template_matches_sampled_scharr_images() {
        let (w, h) = (90, 70);
        let img = wave(w, h, 0.3, -0.2);
        let mut pyr = Pyramid::new(w, h, 0).unwrap();
        pyr.build(&img.view()).unwrap();
        let l = pyr.level(0);
        let gat = |g: &[i16], x: isize, y: isize| {
            if x < 0 || y < 0 || x >= w as isize || y >= h as isize {
                0.0
            } else {
                f32::from(g[l.origin() + y as usize * l.pitch + x as usize]) / 32.0
            }
        };
        for win in [7usize, 21, 31, 41] {
            let mut t = Tracker::new(LkParams { window: win, ..LkParams::default() }, 1).unwrap();
            let stride = win.next_multiple_of(LANES);
            let plane = Plane::new(&l.img, l);
            for (x0, y0) in [
                (30isize, 20isize),
                (0, 0),
                (-5, 10),
                (w as isize - win as isize - 1, 40),
                (70, 55),
                (-20, -20),
                (-40, -40),
            ] {
                for f in [[0.0f32, 0.0], [0.25, 0.75], [0.9, 0.1]] {
                    t.template(&plane, x0, y0, f, win, stride);
                    let wt = weights(f[0], f[1]);
                    for r in 0..win {
                        for j in 0..stride {
                            let k = r * stride + j;
                            let (x, y) = (x0 + j as isize, y0 + r as isize);
                            let want = |g: &[i16]| {
                                if j >= win {
                                    0.0
                                } else {
                                    wt[0] * gat(g, x, y)
                                        + wt[1] * gat(g, x + 1, y)
                                        + wt[2] * gat(g, x, y + 1)
                                        + wt[3] * gat(g, x + 1, y + 1)
                                }
                            };
                            let (ex, ey) = (want(&l.gx), want(&l.gy));
                            assert!(
                                (t.tx[k] - ex).abs() < 1e-3,
                                "gx win {win} at {x0},{y0} {f:?} [{r},{j}]: {} vs {ex}",
                                t.tx[k]
                            );
                            assert!(
                                (t.ty[k] - ey).abs() < 1e-3,
                                "gy win {win} at {x0},{y0} {f:?} [{r},{j}]: {} vs {ey}",
                                t.ty[k]
                            );
                            let ei = if j >= win { 0.0 } else { bilerp(&plane, x, y, wt, img_at) };
                            assert!((t.ti[k] - ei).abs() < 1e-3, "img win {win} at {x0},{y0} [{r},{j}]");
                        }
                    }
                }
            }
        }
    }
}
