//! Plain, slow reference implementations the fast paths are tested
//! against. Written for clarity: direct 2-D sums, f64, no tricks.

use crate::GrayImage;

fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    let r = if i < 0 {
        -i
    } else if i >= n {
        2 * n - 2 - i
    } else {
        i
    };
    r.clamp(0, n - 1) as usize
}

fn replicate(i: isize, n: usize) -> usize {
    i.clamp(0, n as isize - 1) as usize
}

/// OpenCV pyrDown: 5x5 Gaussian (outer product of 1 4 6 4 1)/256, reflect-101.
pub fn pyr_down(src: &GrayImage) -> GrayImage {
    let k = [1u32, 4, 6, 4, 1];
    let (w, h) = (src.width.div_ceil(2), src.height.div_ceil(2));
    GrayImage::from_fn(w, h, |x, y| {
        let mut s = 0u32;
        for (j, kj) in k.iter().enumerate() {
            for (i, ki) in k.iter().enumerate() {
                let sx = reflect101(2 * x as isize + i as isize - 2, src.width);
                let sy = reflect101(2 * y as isize + j as isize - 2, src.height);
                s += kj * ki * u32::from(src.data[sy * src.width + sx]);
            }
        }
        ((s + 128) >> 8) as u8
    })
}

/// Scharr derivatives (x, y), reflect-101 border.
pub fn scharr(src: &GrayImage) -> (Vec<i16>, Vec<i16>) {
    let (w, h) = (src.width, src.height);
    let at = |x: isize, y: isize| i32::from(src.data[reflect101(y, h) * w + reflect101(x, w)]);
    let mut gx = vec![0i16; w * h];
    let mut gy = vec![0i16; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let dx = 3 * (at(x + 1, y - 1) - at(x - 1, y - 1))
                + 10 * (at(x + 1, y) - at(x - 1, y))
                + 3 * (at(x + 1, y + 1) - at(x - 1, y + 1));
            let dy = 3 * (at(x - 1, y + 1) - at(x - 1, y - 1))
                + 10 * (at(x, y + 1) - at(x, y - 1))
                + 3 * (at(x + 1, y + 1) - at(x + 1, y - 1));
            gx[y as usize * w + x as usize] = dx as i16;
            gy[y as usize * w + x as usize] = dy as i16;
        }
    }
    (gx, gy)
}

/// Shi-Tomasi score [3.4]: the smaller eigenvalue of the structure tensor
/// averaged over a `block` x `block` window (replicate border), gradients
/// normalised to intensity units per pixel.
pub fn min_eigen(gx: &[i16], gy: &[i16], w: usize, h: usize, block: usize) -> Vec<f32> {
    let r = (block / 2) as isize;
    let mut out = vec![0f32; w * h];
    let s = 1.0 / 32.0;
    for y in 0..h as isize {
        for x in 0..w as isize {
            let (mut a, mut b, mut c) = (0f64, 0f64, 0f64);
            for dy in -r..=r {
                for dx in -r..=r {
                    let i = replicate(y + dy, h) * w + replicate(x + dx, w);
                    let (u, v) = (f64::from(gx[i]) * s, f64::from(gy[i]) * s);
                    a += u * u;
                    b += u * v;
                    c += v * v;
                }
            }
            let n = (block * block) as f64;
            let (a, b, c) = (a / n, b / n, c / n);
            let tr = 0.5 * (a + c);
            let det = ((0.5 * (a - c)).powi(2) + b * b).sqrt();
            out[y as usize * w + x as usize] = (tr - det) as f32;
        }
    }
    out
}

/// Bilinear sample with replicate border.
pub fn bilinear(img: &[u8], w: usize, h: usize, x: f64, y: f64) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let at = |xi: f64, yi: f64| f64::from(img[replicate(yi as isize, h) * w + replicate(xi as isize, w)]);
    (1.0 - fy) * ((1.0 - fx) * at(x0, y0) + fx * at(x0 + 1.0, y0))
        + fy * ((1.0 - fx) * at(x0, y0 + 1.0) + fx * at(x0 + 1.0, y0 + 1.0))
}

/// Single-level iterative Lucas-Kanade in f64 with central-difference
/// gradients of the bilinear template: the plain form of [3.5]-[3.9],
/// each pixel weighted by a Gaussian of `sigma` px (0: uniform).
/// Returns the new position or `None` when the system is singular.
#[allow(clippy::too_many_arguments)]
pub fn lk_single_level(
    prev: &GrayImage,
    next: &GrayImage,
    p: (f64, f64),
    guess: (f64, f64),
    radius: usize,
    iters: usize,
    eps: f64,
    sigma: f64,
) -> Option<(f64, f64)> {
    let (w, h) = (prev.width, prev.height);
    let r = radius as isize;
    let mut tmpl = Vec::new();
    let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
    for dy in -r..=r {
        for dx in -r..=r {
            let (x, y) = (p.0 + dx as f64, p.1 + dy as f64);
            let i = bilinear(&prev.data, w, h, x, y);
            let ix = 0.5 * (bilinear(&prev.data, w, h, x + 1.0, y) - bilinear(&prev.data, w, h, x - 1.0, y));
            let iy = 0.5 * (bilinear(&prev.data, w, h, x, y + 1.0) - bilinear(&prev.data, w, h, x, y - 1.0));
            let wt = if sigma > 0.0 { (-((dx * dx + dy * dy) as f64) / (2.0 * sigma * sigma)).exp() } else { 1.0 };
            a += wt * ix * ix;
            b += wt * ix * iy;
            c += wt * iy * iy;
            tmpl.push((dx, dy, i, wt * ix, wt * iy));
        }
    }
    let det = a * c - b * b;
    if det.abs() < 1e-9 {
        return None;
    }
    let mut q = guess;
    for _ in 0..iters {
        let (mut bx, mut by) = (0.0, 0.0);
        for &(dx, dy, i, ix, iy) in &tmpl {
            let j = bilinear(&next.data, w, h, q.0 + dx as f64, q.1 + dy as f64);
            let e = i - j;
            bx += e * ix;
            by += e * iy;
        }
        let (ux, uy) = ((c * bx - b * by) / det, (a * by - b * bx) / det);
        q = (q.0 + ux, q.1 + uy);
        if (ux * ux + uy * uy).sqrt() < eps {
            break;
        }
    }
    Some(q)
}
