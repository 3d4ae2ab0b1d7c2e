//! Lookup table of the systematic error (SPEC sections 5 and 11, [3.35]).
//!
//! Noise `dx` in the feature positions enters A and B nonlinearly, so the
//! least-squares estimate is biased. For one fixed noise draw the estimate
//! is still *linear* in the motion: B is linear in `u = (v_cam, d omega_cam)`
//! (since `d xdot` is) and A does not depend on it. Hence, exactly,
//!
//! ```text
//! E(v_est - v_cam) = M u,   M (3 x 6) = M(feature spread, sigma_x, n)
//! ```
//!
//! with no dependence on the height beyond the `d omega` product. That is
//! [3.35] in general form: the constant v_z bias (`M[2][2]`) and the x/y slope
//! in `d` (`M[0][4]`, `M[1][3]`). The table holds M over a grid of position
//! noise and feature-spread descriptors (centre and relative size of the
//! spread) for a level plane, filled by Monte-Carlo, and inverts
//! `v_est = (I + M_v) v + M_w d omega` to correct an estimate.

use nalgebra::{Matrix3, SMatrix, Vector2, Vector3};

use crate::rng::Rng;
use crate::solve::FeatureMotion;

/// Spread of a feature set: centre and size relative to the reference image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    pub centre: Vector2<f64>,
    /// Standard deviations relative to those of a uniform spread over the
    /// reference half-widths (1 = the whole reference image).
    pub scale: f64,
}

impl Spread {
    /// Describes a feature set against an image of half-widths `half`.
    pub fn of(points: &[FeatureMotion], half: Vector2<f64>) -> Self {
        let n = points.len().max(1) as f64;
        let centre = points.iter().fold(Vector2::zeros(), |a, p| a + p.x) / n;
        let var = points.iter().fold(Vector2::zeros(), |a, p| {
            let e = p.x - centre;
            a + e.component_mul(&e)
        }) / n;
        let ref_sd = half / 3f64.sqrt();
        let scale = 0.5 * (var.x.sqrt() / ref_sd.x + var.y.sqrt() / ref_sd.y);
        Self { centre, scale }
    }
}

/// Grid axes of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct BiasGrid {
    /// Position noise sigmas, normalised units (interpolated in sigma^2).
    pub sigmas: Vec<f64>,
    /// Spread centres (used for both x and y).
    pub centres: Vec<f64>,
    /// Spread scales.
    pub scales: Vec<f64>,
    /// Reference half-widths of the image, normalised.
    pub half: Vector2<f64>,
    /// Features per simulated set and repetitions per cell.
    pub features: usize,
    pub reps: usize,
}

impl Default for BiasGrid {
    fn default() -> Self {
        Self {
            sigmas: vec![0.0, 0.02, 0.04, 0.056, 0.07, 0.1],
            centres: vec![-0.6, -0.45, -0.3, -0.15, 0.0, 0.15, 0.3, 0.45, 0.6],
            scales: vec![0.1, 0.15, 0.25, 0.4, 0.6, 0.8, 1.0, 1.4, 2.0, 3.2],
            half: Vector2::new(0.635, 0.465),
            features: 100,
            reps: 300,
        }
    }
}

type M36 = SMatrix<f64, 3, 6>;

/// The table: one M per (sigma, centre x, centre y, scale) cell.
#[derive(Debug, Clone)]
pub struct BiasTable {
    grid: BiasGrid,
    cells: Vec<M36>,
}

/// Least squares with six right-hand sides by streaming Givens rotations.
struct MultiLsq {
    r: Matrix3<f64>,
    qtb: SMatrix<f64, 3, 6>,
}

impl MultiLsq {
    fn new() -> Self {
        Self { r: Matrix3::zeros(), qtb: SMatrix::zeros() }
    }

    fn add_row(&mut self, mut a: [f64; 3], mut b: [f64; 6]) {
        for k in 0..3 {
            if a[k] == 0.0 {
                continue;
            }
            let rkk = self.r[(k, k)];
            let h = (rkk * rkk + a[k] * a[k]).sqrt();
            let (c, s) = (rkk / h, a[k] / h);
            self.r[(k, k)] = h;
            for j in (k + 1)..3 {
                let rkj = self.r[(k, j)];
                self.r[(k, j)] = c * rkj + s * a[j];
                a[j] = c * a[j] - s * rkj;
            }
            for (col, bj) in b.iter_mut().enumerate() {
                let q = self.qtb[(k, col)];
                self.qtb[(k, col)] = c * q + s * *bj;
                *bj = c * *bj - s * q;
            }
        }
    }

    fn solve(&self) -> Option<M36> {
        let inv = self.r.try_inverse()?;
        Some(inv * self.qtb)
    }
}

/// Monte-Carlo estimate of M for one feature distribution (uniform in a box
/// of half-widths `half * scale` around `centre`) and position noise `sigma`.
pub fn estimate_bias_matrix(
    centre: Vector2<f64>,
    half: Vector2<f64>,
    sigma: f64,
    features: usize,
    reps: usize,
    rng: &mut Rng,
) -> M36 {
    let mut sum = M36::zeros();
    let mut count = 0usize;
    for _ in 0..reps {
        let mut lsq = MultiLsq::new();
        for _ in 0..features {
            let x = Vector3::new(centre.x + rng.range(-half.x, half.x), centre.y + rng.range(-half.y, half.y), 1.0);
            // d * xdot for each basis motion, true position; with n = e_z, n^T x = 1.
            // Source convention: v = -v_cam, w = -omega; basis u_j = e_j of (v_cam, d omega).
            let mut dxdot = [Vector3::zeros(); 6];
            for (j, e) in dxdot.iter_mut().enumerate() {
                let (v_src, dw_src) = if j < 3 {
                    (-Vector3::ith(j, 1.0), Vector3::zeros())
                } else {
                    (Vector3::zeros(), -Vector3::ith(j - 3, 1.0))
                };
                let dwx = dw_src.cross(&x);
                *e = (v_src - x * v_src.z) + dwx - x * dwx.z;
            }
            // Observed (noisy) position.
            let xn = Vector3::new(x.x + rng.gauss(sigma), x.y + rng.gauss(sigma), 1.0);
            let nx = xn.z; // n = e_z
            let rows = [[0.0, -nx, nx * xn.y], [nx, 0.0, -nx * xn.x], [-nx * xn.y, nx * xn.x, 0.0]];
            let mut bs = [[0.0f64; 6]; 3];
            for j in 0..6 {
                let dw_src = if j < 3 { Vector3::zeros() } else { -Vector3::ith(j - 3, 1.0) };
                // d * (xdot - w^ x~) with d w folded into the basis.
                let c = Vector3::new(dxdot[j].x, dxdot[j].y, 0.0) - dw_src.cross(&xn);
                let b = xn.cross(&c);
                for (r, brow) in bs.iter_mut().enumerate() {
                    brow[j] = b[r];
                }
            }
            for r in 0..3 {
                lsq.add_row(rows[r], bs[r]);
            }
        }
        if let Some(sol) = lsq.solve() {
            // sol holds v_src per basis; the estimate of v_cam is -v_src.
            let mut est = -sol;
            for j in 0..3 {
                est[(j, j)] -= 1.0; // minus the truth e_j
            }
            if est.iter().all(|c| c.is_finite()) {
                sum += est;
                count += 1;
            }
        }
    }
    if count == 0 {
        M36::zeros()
    } else {
        sum / count as f64
    }
}

/// Index and weight of `x` between grid values (clamped at the ends).
fn bracket(axis: &[f64], x: f64) -> (usize, f64) {
    if axis.len() < 2 || x <= axis[0] {
        return (0, 0.0);
    }
    for i in 0..axis.len() - 1 {
        if x <= axis[i + 1] {
            return (i, (x - axis[i]) / (axis[i + 1] - axis[i]));
        }
    }
    (axis.len() - 2, 1.0)
}

impl BiasTable {
    /// Fills the table; `progress` is called once per finished cell.
    pub fn build(grid: BiasGrid, seed: u64, mut progress: impl FnMut(usize, usize)) -> Self {
        let total = grid.sigmas.len() * grid.centres.len() * grid.centres.len() * grid.scales.len();
        let mut cells = Vec::with_capacity(total);
        for (is, &s) in grid.sigmas.iter().enumerate() {
            for (ix, &cx) in grid.centres.iter().enumerate() {
                for (iy, &cy) in grid.centres.iter().enumerate() {
                    for (ic, &sc) in grid.scales.iter().enumerate() {
                        let idx = ((is * grid.centres.len() + ix) * grid.centres.len() + iy) * grid.scales.len() + ic;
                        let mut rng = Rng::stream(seed, idx as u64);
                        cells.push(estimate_bias_matrix(
                            Vector2::new(cx, cy),
                            grid.half * sc,
                            s,
                            grid.features,
                            grid.reps,
                            &mut rng,
                        ));
                        progress(cells.len(), total);
                    }
                }
            }
        }
        Self { grid, cells }
    }

    /// Builds from precomputed cells (e.g. filled in parallel), in the order
    /// of [`BiasTable::cell_params`]. `None` when the count does not match.
    pub fn from_cells(grid: BiasGrid, cells: Vec<SMatrix<f64, 3, 6>>) -> Option<Self> {
        let total = grid.sigmas.len() * grid.centres.len() * grid.centres.len() * grid.scales.len();
        (cells.len() == total).then_some(Self { grid, cells })
    }

    /// (sigma, centre, half-widths) of cell `idx`, for parallel builders.
    pub fn cell_params(grid: &BiasGrid, idx: usize) -> (f64, Vector2<f64>, Vector2<f64>) {
        let nc = grid.centres.len();
        let ns = grid.scales.len();
        let ic = idx % ns;
        let iy = (idx / ns) % nc;
        let ix = (idx / ns / nc) % nc;
        let is = idx / ns / nc / nc;
        (grid.sigmas[is], Vector2::new(grid.centres[ix], grid.centres[iy]), grid.half * grid.scales[ic])
    }

    pub fn grid(&self) -> &BiasGrid {
        &self.grid
    }

    /// Interpolated M (multilinear; sigma axis linear in sigma^2).
    pub fn matrix(&self, sigma: f64, spread: &Spread) -> SMatrix<f64, 3, 6> {
        let g = &self.grid;
        let s2: Vec<f64> = g.sigmas.iter().map(|s| s * s).collect();
        let (is, ws) = bracket(&s2, sigma * sigma);
        let (ix, wx) = bracket(&g.centres, spread.centre.x);
        let (iy, wy) = bracket(&g.centres, spread.centre.y);
        let (ic, wc) = bracket(&g.scales, spread.scale);
        let nc = g.centres.len();
        let ns = g.scales.len();
        let mut m = M36::zeros();
        for (ds, fs) in [(0, 1.0 - ws), (1, ws)] {
            for (dx, fx) in [(0, 1.0 - wx), (1, wx)] {
                for (dy, fy) in [(0, 1.0 - wy), (1, wy)] {
                    for (dc, fc) in [(0, 1.0 - wc), (1, wc)] {
                        let w = fs * fx * fy * fc;
                        if w == 0.0 {
                            continue;
                        }
                        let a = (is + ds).min(g.sigmas.len() - 1);
                        let b = (ix + dx).min(nc - 1);
                        let c = (iy + dy).min(nc - 1);
                        let e = (ic + dc).min(ns - 1);
                        m += self.cells[((a * nc + b) * nc + c) * ns + e] * w;
                    }
                }
            }
        }
        m
    }

    /// Removes the expected bias from a camera-velocity estimate:
    /// solves `v_est = (I + M_v) v + M_w (d omega)` for v.
    pub fn correct(
        &self,
        v_est: &Vector3<f64>,
        omega_cam: &Vector3<f64>,
        distance: f64,
        sigma: f64,
        spread: &Spread,
    ) -> Vector3<f64> {
        let m = self.matrix(sigma, spread);
        let mv: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let mw: Matrix3<f64> = m.fixed_view::<3, 3>(0, 3).into_owned();
        let rhs = v_est - mw * (omega_cam * distance);
        match (Matrix3::identity() + mv).try_inverse() {
            Some(inv) => inv * rhs,
            None => *v_est,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_noise_has_zero_bias() {
        let mut rng = Rng::new(1);
        let m = estimate_bias_matrix(Vector2::zeros(), Vector2::new(0.635, 0.465), 0.0, 50, 5, &mut rng);
        assert!(m.abs().max() < 1e-10, "{m}");
    }

    #[test]
    fn shape_of_3_35() {
        // Symmetric spread, n = e_z: v_z is biased by a negative constant
        // times v_z, x by a term in d w_y, y by one in d w_x of opposite sign.
        let mut rng = Rng::new(2);
        let m = estimate_bias_matrix(Vector2::zeros(), Vector2::new(0.635, 0.465), 0.06, 100, 2000, &mut rng);
        assert!(m[(2, 2)] < -2e-3, "v_z bias {m}");
        assert!(m[(0, 4)].signum() == -m[(1, 3)].signum(), "{m}");
        // Off-pattern entries (e.g. v_x from v_y) are small.
        assert!(m[(0, 1)].abs() < 0.2 * m[(2, 2)].abs(), "{m}");
    }
}
