//! Rejecting unusable features (SPEC section 7, ch. 3.4, table 5.2).
//!
//! Per feature, against a reference camera velocity `vbar` (from the IMU:
//! "forward", VW; or from a robust optical solve: "backward", RW), with
//! `a_i = x^_i (-vbar)` and `b_i = x^_i (xdot_i - w^ x_i)` (source convention):
//!
//! - parallelism [3.46]: the angle between `a_i` and `b_i`. For a static
//!   point on *any* plane they are parallel (cosine +1 here; the source gets
//!   -1 because it plugs the true-sign velocity into the source-sign formula).
//!   Moving and mirrored points deviate.
//! - distance [3.47]: `d_i = |a_i| / |b_i| * n^T x_i`, the distance of the
//!   plane the point would have to lie on.
//! - misfit (the residual [3.43]/[3.44] scaled by `(n^T x_i)/d`):
//!   `|a_i (n^T x_i)/d - b_i|`, in flow units (1/s).
//!
//! Plane grouping: sort the `d_i`, cut where neighbours lie further apart
//! than the expected spread of one plane, judge each interval by its
//! moments [3.48], keep the plane the sonar sees. The backward reference is a
//! least-median-of-squares fit over random two-point sets (two points give
//! four equations for three unknowns), robust to anything below 50 %
//! outliers; the kept set is refined by least squares with a MAD-scaled
//! misfit test.
//!
//! All buffers are sized at construction: no allocation per call.

use nalgebra::Vector3;

use crate::moments::Moments;
use crate::rng::Rng;
use crate::solve::{
    check_geometry, finish, usable, BlockQr, FeatureMotion, Geometry, LsqAccumulator, OpticalVelocity, SolveConfig,
};
use crate::CoreError;

/// Most plane groups kept per call.
const MAX_GROUPS: usize = 32;
/// Distinct hypotheses of the robust start kept for a prior to choose from.
pub const MAX_CANDIDATES: usize = 4;
/// Candidates are ranked by this quantile of their misfits: a motion that a
/// quarter of the features share scores as well as the majority's, where a
/// mixed pair (one ground, one mover) fits nobody. The consensus is still
/// chosen by `robust_quantile` (the median).
const CANDIDATE_QUANTILE: f64 = 0.25;
/// A runner-up whose candidate score is within this factor of the best's is
/// a second motion the frame supports as well (ambiguous).
const AMBIGUITY_RATIO: f64 = 2.0;
/// Candidates closer than this many flow-noise widths (times the distance)
/// are the same motion.
const DISTINCT_SIGMAS: f64 = 6.0;

/// The table 5.2 metrics of one feature against a reference camera velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureMetrics {
    /// Angle between `a_i` and `b_i`, radians (0 for a static point) [3.46].
    pub angle: f64,
    /// Per-feature plane distance [3.47], m.
    pub distance: f64,
    /// `|a_i (n^T x_i)/d - b_i| / |x_i|`, flow units (1/s): [3.44] scaled.
    pub misfit: f64,
    /// `|b_i| / |x_i|`: how much the point moved, de-rotated (1/s).
    pub flow: f64,
}

/// Computes [3.44], [3.46], [3.47] for one point. `v_cam_ref` is the
/// reference camera velocity in C, true sign.
#[inline]
pub fn feature_metrics(p: &FeatureMotion, v_cam_ref: &Vector3<f64>, g: &Geometry) -> FeatureMetrics {
    PointTerms::new(p, g).metrics(v_cam_ref)
}

/// The terms of one point's metrics that no reference velocity changes:
/// the ray `x`, `b = x^ (xdot - w^ x)`, `n^T x` and `n^T x / d`. The
/// robust start scores every point against every hypothesis, so the
/// rejection computes them once per call, not once per pair.
#[derive(Debug, Clone, Copy, Default)]
struct PointTerms {
    x: Vector3<f64>,
    b: Vector3<f64>,
    /// `n^T x`.
    nx: f64,
    /// `n^T x / d`.
    s: f64,
    /// `|x|`.
    xn: f64,
}

impl PointTerms {
    #[inline]
    fn new(p: &FeatureMotion, g: &Geometry) -> Self {
        let x = p.ray();
        let c = Vector3::new(p.xdot.x, p.xdot.y, 0.0) + g.omega_cam.cross(&x);
        let nx = g.plane.normal.dot(&x);
        Self { x, b: x.cross(&c), nx, s: nx / g.plane.distance, xn: x.norm() }
    }

    /// `a = x^ (-v)` against the reference velocity.
    #[inline]
    fn a(&self, v_cam_ref: &Vector3<f64>) -> Vector3<f64> {
        self.x.cross(&(-v_cam_ref))
    }

    /// [`FeatureMetrics::misfit`] alone: all the robust start and the
    /// refinement read.
    #[inline]
    fn misfit(&self, v_cam_ref: &Vector3<f64>) -> f64 {
        self.misfit_of(&self.a(v_cam_ref))
    }

    #[inline]
    fn misfit_of(&self, a: &Vector3<f64>) -> f64 {
        (a * self.s - self.b).norm() / self.xn
    }

    fn metrics(&self, v_cam_ref: &Vector3<f64>) -> FeatureMetrics {
        let a = self.a(v_cam_ref);
        let b = &self.b;
        let (na, nb) = (a.norm(), b.norm());
        FeatureMetrics {
            // atan2 keeps precision near 0 where acos(cos) cannot.
            angle: a.cross(b).norm().atan2(a.dot(b)),
            distance: if nb > 0.0 { na / nb * self.nx } else { f64::INFINITY },
            misfit: self.misfit_of(&a),
            flow: nb / self.xn,
        }
    }
}

/// Settings of the rejection. `Default` is what the CLI and the loop use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RejectConfig {
    pub solve: SolveConfig,
    /// Noise of the image motion, 1/s. `None`: estimated from the data (MAD).
    pub flow_sigma: Option<f64>,
    /// Misfit above this many sigmas rejects a point (2-dof: 3.5 keeps 99.8 %).
    pub misfit_sigmas: f64,
    /// Parallelism: angle deviations above this many predicted sigmas reject.
    pub angle_sigmas: f64,
    /// Plane grouping cuts between sorted distances further apart than this
    /// many predicted sigmas of one plane.
    pub gap_sigmas: f64,
    /// A point whose predicted distance sigma exceeds this fraction of its
    /// distance says nothing about its plane (near the focus of expansion).
    pub max_relative_distance_sigma: f64,
    /// Fewest points for a plane group to be used.
    pub min_group: usize,
    /// Two-point hypotheses of the robust start.
    pub hypotheses: usize,
    /// Quantile of the misfits the robust start minimises: 0.5 is least
    /// median of squares (breaks down at 50 % outliers); lower values
    /// tolerate more outliers when the good points still agree best.
    pub robust_quantile: f64,
    /// Refinement rounds of solve + misfit test.
    pub refine_rounds: usize,
    /// Seed of the hypothesis sampler (reseeded per call: same input, same answer).
    pub seed: u64,
}

impl Default for RejectConfig {
    fn default() -> Self {
        Self {
            solve: SolveConfig::default(),
            flow_sigma: None,
            misfit_sigmas: 3.5,
            angle_sigmas: 3.5,
            gap_sigmas: 3.0,
            max_relative_distance_sigma: 0.25,
            min_group: 4,
            hypotheses: 96,
            robust_quantile: 0.5,
            refine_rounds: 3,
            seed: 0x5EED_F10E,
        }
    }
}

/// How an interval of sorted distances looks by its moments (ch. 3.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlaneClass {
    /// One Gaussian: a plane.
    Gaussian,
    /// One Gaussian plus a tail: mean off the middle or skewed.
    GaussianWithTail,
    /// Variance too large for one plane.
    SeveralGaussians,
    /// Kurtosis far from 3: noise, not a plane.
    NoGaussian,
    /// Too few points to judge.
    TooFew,
}

/// One interval of the sorted per-feature distances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneGroup {
    pub lo: f64,
    pub hi: f64,
    pub moments: Moments,
    /// Mean predicted variance of the member distances (the error model).
    pub predicted_variance: f64,
    pub class: PlaneClass,
}

/// What the rejection did, counted.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RejectStats {
    pub input: usize,
    /// Non-finite or behind the plane.
    pub unusable: usize,
    /// Failed the parallelism test (moving or mirrored).
    pub rejected_motion: usize,
    /// On another plane, or in a group too small to use.
    pub rejected_plane: usize,
    /// Failed the final misfit test.
    pub rejected_misfit: usize,
    pub used: usize,
    pub groups: usize,
    /// Flow noise used for the tests, 1/s.
    pub flow_sigma: f64,
    /// Mean distance of the chosen group (the plane's distance as the
    /// reference velocity sees it), m.
    pub chosen_plane_distance: f64,
    /// Distinct motions the robust start found (the consensus and the
    /// runners-up: another plane, a crowd of movers).
    pub hypotheses: usize,
    /// Another motion fits nearly as well as the consensus: the frame alone
    /// cannot tell which is the ground.
    pub ambiguous: bool,
    /// The prior chose a hypothesis other than the consensus.
    pub chose_alternative: bool,
}

impl RejectStats {
    pub fn rejected(&self) -> usize {
        self.input - self.used
    }
}

/// Per-feature state during one call.
#[derive(Debug, Clone, Copy, Default)]
struct Feat {
    usable: bool,
    keep: bool,
    informative: bool,
    score: f64,
    distance: f64,
    distance_sigma: f64,
    angle: f64,
    flow: f64,
}

/// The rejection workspace: buffers for up to `capacity` points.
#[derive(Debug, Clone)]
pub struct Rejector {
    cfg: RejectConfig,
    feats: Vec<Feat>,
    /// Per point, the terms of its metrics (indexed like `feats`).
    bases: Vec<PointTerms>,
    scratch: Vec<f64>,
    order: Vec<u32>,
    samples: Vec<f64>,
    groups: Vec<PlaneGroup>,
    inliers: Vec<bool>,
    /// (robust score, camera velocity) of the best distinct hypotheses, best first.
    cands: [(f64, Vector3<f64>); MAX_CANDIDATES],
    n_cands: usize,
    /// The robust start's consensus (best median misfit).
    consensus: Vector3<f64>,
}

/// A velocity the caller expects (e.g. the IMU-aided filter's, carried to
/// the frame), with its covariance, camera axes, true sign.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    pub v_cam: Vector3<f64>,
    pub cov: nalgebra::Matrix3<f64>,
}

impl Prior {
    /// Squared Mahalanobis distance of a solution from the prior, with a
    /// floor of (5 cm/s)^2 on the solution's own covariance (a residual
    /// covariance of a few points is optimistic).
    pub fn distance2(&self, sol: &OpticalVelocity) -> f64 {
        let c = self.cov + sol.cov + nalgebra::Matrix3::identity() * 0.0025;
        let y = sol.v_cam - self.v_cam;
        c.try_inverse().map_or(f64::INFINITY, |ci| (y.transpose() * ci * y)[(0, 0)])
    }
}

/// Two camera velocities within 10 % of the larger speed (and 2 cm/s per
/// metre of distance) are the same motion seen through noise.
fn same_motion(a: &Vector3<f64>, b: &Vector3<f64>, d: f64) -> bool {
    (a - b).norm() <= 0.1 * a.norm().max(b.norm()) + 0.02 * d
}

/// A prior agreeing with a solution within this squared distance (chi-square, 3 dof, 99.9 %).
pub const PRIOR_GATE: f64 = 16.27;

impl Rejector {
    pub fn new(capacity: usize, cfg: RejectConfig) -> Self {
        Self {
            cfg,
            feats: Vec::with_capacity(capacity),
            bases: Vec::with_capacity(capacity),
            scratch: Vec::with_capacity(capacity),
            order: Vec::with_capacity(capacity),
            samples: Vec::with_capacity(capacity),
            groups: Vec::with_capacity(MAX_GROUPS),
            inliers: Vec::with_capacity(capacity),
            cands: [(f64::INFINITY, Vector3::zeros()); MAX_CANDIDATES],
            n_cands: 0,
            consensus: Vector3::zeros(),
        }
    }

    pub fn config(&self) -> &RejectConfig {
        &self.cfg
    }

    pub fn capacity(&self) -> usize {
        self.feats.capacity()
    }

    /// Which of the last call's points entered the final solve.
    pub fn inliers(&self) -> &[bool] {
        &self.inliers
    }

    /// The plane groups of the last call, sorted by distance.
    pub fn groups(&self) -> &[PlaneGroup] {
        &self.groups
    }

    /// Backward (RW): robust optical reference, then the tests, then the solve.
    pub fn solve_backward(
        &mut self,
        points: &[FeatureMotion],
        g: &Geometry,
    ) -> Result<(OpticalVelocity, RejectStats), CoreError> {
        self.solve_with_prior(points, g, None, 0.2)
    }

    /// Backward, and when the consensus disagrees with `prior` (a majority
    /// of movers, another plane holding most features), the runners-up of
    /// the robust start are tried too: the one agreeing best with the prior
    /// among those keeping at least `min_support` of the usable points is
    /// returned (marked `chose_alternative`); if none agrees, the consensus
    /// is returned and the caller's gate refuses it. Without a prior this
    /// is [`Rejector::solve_backward`].
    pub fn solve_with_prior(
        &mut self,
        points: &[FeatureMotion],
        g: &Geometry,
        prior: Option<&Prior>,
        min_support: f64,
    ) -> Result<(OpticalVelocity, RejectStats), CoreError> {
        self.prepare(points, g)?;
        let consensus = self.robust_start(points, g)?;
        let d = g.plane.distance;
        // Two-point hypotheses scatter with the flow noise: motions closer
        // than a few noise widths are one (at 200 fps a hover's hypotheses
        // spread by decimetres per second). The best candidate score is the
        // CANDIDATE_QUANTILE of a 2-D Gaussian's |e|: sigma sqrt(-2 ln 0.75).
        let best_score = self.cands[..self.n_cands].first().map_or(0.0, |c| c.0);
        let sigma = best_score / (-2.0 * (1.0 - CANDIDATE_QUANTILE).ln()).sqrt();
        let slack = DISTINCT_SIGMAS * sigma * d;
        let shared_tol = self.cfg.misfit_sigmas * sigma;
        // The other motions: candidates that are not the consensus.
        let mut alts = [Vector3::zeros(); MAX_CANDIDATES];
        let mut n_alts = 0;
        let mut ambiguous = false;
        for &(score, v) in &self.cands[..self.n_cands] {
            let distinct = !same_motion(&v, &consensus, d)
                && (v - consensus).norm() > slack
                && !self.support_is_shared(&v, score, &consensus, shared_tol);
            if distinct {
                ambiguous |= score <= AMBIGUITY_RATIO * best_score;
                alts[n_alts] = v;
                n_alts += 1;
            }
        }
        // Two motions in the frame: each reference's noise scale from its own share.
        let q = if ambiguous { CANDIDATE_QUANTILE } else { self.cfg.robust_quantile };
        let (sol, mut st) = self.run(points, g, consensus, q)?;
        st.hypotheses = 1 + n_alts;
        st.ambiguous = ambiguous;
        let Some(pr) = prior else { return Ok((sol, st)) };
        if pr.distance2(&sol) < PRIOR_GATE || n_alts == 0 {
            return Ok((sol, st));
        }
        let usable = self.usable_count().max(1) as f64;
        let mut best: Option<(f64, usize)> = None;
        for (k, alt) in alts[..n_alts].iter().enumerate() {
            self.reset_keep();
            let Ok((s_k, _)) = self.run(points, g, *alt, CANDIDATE_QUANTILE) else { continue };
            if (s_k.used as f64) < min_support * usable {
                continue;
            }
            let d2 = pr.distance2(&s_k);
            if d2 < PRIOR_GATE && best.is_none_or(|(b, _)| d2 < b) {
                best = Some((d2, k));
            }
        }
        // Leave the workspace (inliers, groups) as the returned run made it.
        self.reset_keep();
        let (v_ref, chose) = match best {
            Some((_, k)) => (alts[k], true),
            None => (consensus, false),
        };
        let (s, mut st) = self.run(points, g, v_ref, if chose { CANDIDATE_QUANTILE } else { q })?;
        st.hypotheses = 1 + n_alts;
        st.ambiguous = ambiguous;
        st.chose_alternative = chose;
        Ok((s, st))
    }

    /// Whether most of the points a candidate `v` fits best (those with a
    /// misfit at or below its `score`, the CANDIDATE_QUANTILE share) also
    /// fit `consensus` within `tol`: then the two are one motion as the
    /// image sees it, however far apart in velocity. The flow barely
    /// observes the speed along the optical axis near the image centre, so
    /// at rest a hypothesis with a decimetre per second of climb and its
    /// focus of expansion among a quarter of the features scores as well as
    /// the consensus on that quarter; a crowd or another plane is fitted by
    /// points the consensus misses.
    fn support_is_shared(&self, v: &Vector3<f64>, score: f64, consensus: &Vector3<f64>, tol: f64) -> bool {
        let (mut own, mut shared) = (0usize, 0usize);
        for (f, b) in self.feats.iter().zip(&self.bases) {
            if f.usable && b.misfit(v) <= score {
                own += 1;
                shared += usize::from(b.misfit(consensus) <= tol);
            }
        }
        2 * shared > own
    }

    /// Every usable point in again, for another run with another reference.
    fn reset_keep(&mut self) {
        for f in self.feats.iter_mut() {
            f.keep = f.usable;
        }
        self.groups.clear();
    }

    /// Forward (VW): the reference is a predicted camera velocity in C (true
    /// sign), e.g. the IMU-integrated velocity plus `omega x T1`.
    pub fn solve_forward(
        &mut self,
        points: &[FeatureMotion],
        g: &Geometry,
        v_cam_pred: &Vector3<f64>,
    ) -> Result<(OpticalVelocity, RejectStats), CoreError> {
        if !v_cam_pred.iter().all(|c| c.is_finite()) {
            return Err(CoreError::NonFinite { what: "predicted velocity" });
        }
        self.prepare(points, g)?;
        self.run(points, g, *v_cam_pred, self.cfg.robust_quantile)
    }

    fn prepare(&mut self, points: &[FeatureMotion], g: &Geometry) -> Result<(), CoreError> {
        if points.len() > self.feats.capacity() {
            return Err(CoreError::Capacity { got: points.len(), capacity: self.feats.capacity() });
        }
        check_geometry(g, &self.cfg.solve)?;
        let n = g.plane.normal.into_inner();
        self.feats.clear();
        self.bases.clear();
        self.inliers.clear();
        self.groups.clear();
        for p in points {
            let ok = usable(p, &n, &self.cfg.solve);
            self.feats.push(Feat { usable: ok, keep: ok, ..Feat::default() });
            self.bases.push(PointTerms::new(p, g));
            self.inliers.push(false);
        }
        Ok(())
    }

    fn usable_count(&self) -> usize {
        self.feats.iter().filter(|f| f.usable).count()
    }

    /// Least median of squares over two-point hypotheses; keeps the best
    /// few distinct ones in `cands` (best first) and returns the best.
    fn robust_start(&mut self, points: &[FeatureMotion], g: &Geometry) -> Result<Vector3<f64>, CoreError> {
        self.n_cands = 0;
        let n_ok = self.usable_count();
        let need = self.cfg.solve.min_points.max(2);
        if n_ok < need {
            return Err(CoreError::TooFewPoints { got: n_ok, need });
        }
        self.order.clear();
        self.order.extend(self.feats.iter().enumerate().filter(|(_, f)| f.usable).map(|(i, _)| i as u32));
        let n = g.plane.normal.into_inner();
        let w_src = -g.omega_cam;
        let mut rng = Rng::new(self.cfg.seed);
        let mut best: Option<(f64, Vector3<f64>)> = None;
        let m = self.order.len();
        // Small sets: try every pair instead of sampling.
        let exhaustive = m * (m - 1) / 2 <= self.cfg.hypotheses;
        let total = if exhaustive { m * (m - 1) / 2 } else { self.cfg.hypotheses };
        let (mut ei, mut ej) = (0usize, 1usize);
        for _ in 0..total {
            let (i, j) = if exhaustive {
                let pair = (ei, ej);
                ej += 1;
                if ej == m {
                    ei += 1;
                    ej = ei + 1;
                }
                pair
            } else {
                let i = rng.below(m);
                let mut j = rng.below(m - 1);
                if j >= i {
                    j += 1;
                }
                (i, j)
            };
            let (pi, pj) = (&points[self.order[i] as usize], &points[self.order[j] as usize]);
            let mut acc = LsqAccumulator::new();
            acc.add_point(pi, &n, g.plane.distance, &w_src);
            acc.add_point(pj, &n, g.plane.distance, &w_src);
            let Some(v_src) = acc.solution() else {
                continue;
            };
            let v_cam = -v_src;
            self.scratch.clear();
            let bases = &self.bases;
            self.scratch.extend(self.order.iter().map(|&k| bases[k as usize].misfit(&v_cam)));
            let len = self.scratch.len();
            let q = self.cfg.robust_quantile.clamp(0.01, 0.99);
            let k = ((len as f64 * q) as usize).min(len - 1);
            let k_low = ((len as f64 * CANDIDATE_QUANTILE) as usize).min(k);
            // The low quantile first; the consensus quantile lies at or above it.
            let low = *self.scratch.select_nth_unstable_by(k_low, f64::total_cmp).1;
            let med = if k == k_low {
                low
            } else {
                *self.scratch[k_low + 1..].select_nth_unstable_by(k - k_low - 1, f64::total_cmp).1
            };
            if low.is_finite() {
                self.offer_candidate(low, v_cam, g.plane.distance);
            }
            if med.is_finite() && best.is_none_or(|(b, _)| med < b) {
                best = Some((med, v_cam));
            }
        }
        let consensus = best
            .map(|(_, v)| v)
            .ok_or(CoreError::Degenerate { sigma_min: 0.0, threshold: self.cfg.solve.min_sigma })?;
        self.consensus = consensus;
        Ok(consensus)
    }

    /// Keeps a hypothesis among the best distinct ones: one within 10 % of
    /// its speed (and 2 cm/s per metre of distance) of a better one is the
    /// same motion; of two such the better score stays.
    fn offer_candidate(&mut self, score: f64, v: Vector3<f64>, d: f64) {
        let same = |a: &Vector3<f64>, b: &Vector3<f64>| same_motion(a, b, d);
        if let Some(i) = self.cands[..self.n_cands].iter().position(|c| same(&c.1, &v)) {
            if score < self.cands[i].0 {
                self.cands[i] = (score, v);
            } else {
                return;
            }
        } else if self.n_cands < MAX_CANDIDATES {
            self.cands[self.n_cands] = (score, v);
            self.n_cands += 1;
        } else if score < self.cands[MAX_CANDIDATES - 1].0 {
            self.cands[MAX_CANDIDATES - 1] = (score, v);
        } else {
            return;
        }
        // Best first (insertion sort of at most four).
        let n = self.n_cands;
        for i in 1..n {
            let mut j = i;
            while j > 0 && self.cands[j].0 < self.cands[j - 1].0 {
                self.cands.swap(j, j - 1);
                j -= 1;
            }
        }
        // Merging may have made two neighbours the same motion: keep the better.
        let mut k = 1;
        while k < self.n_cands {
            if (0..k).any(|i| same(&self.cands[i].1, &self.cands[k].1)) {
                for m in k..self.n_cands - 1 {
                    self.cands[m] = self.cands[m + 1];
                }
                self.n_cands -= 1;
            } else {
                k += 1;
            }
        }
    }

    /// Robust flow-noise scale from the scores of the kept points: the
    /// `robust_quantile` quantile of a 2-D Gaussian's |e| is
    /// `sigma sqrt(-2 ln(1 - q))` (the median, q = 0.5: 1.1774 sigma).
    fn noise_scale(&mut self, floor: f64, q: f64) -> f64 {
        if let Some(s) = self.cfg.flow_sigma {
            return s.max(floor);
        }
        self.scratch.clear();
        self.scratch.extend(self.feats.iter().filter(|f| f.keep).map(|f| f.score));
        if self.scratch.is_empty() {
            return floor;
        }
        let q = q.clamp(0.01, 0.99);
        let k = ((self.scratch.len() as f64 * q) as usize).min(self.scratch.len() - 1);
        let (_, v, _) = self.scratch.select_nth_unstable_by(k, f64::total_cmp);
        (*v / (-2.0 * (1.0 - q).ln()).sqrt()).max(floor)
    }

    /// One backward/forward pass from `v_ref`. The first noise scale comes
    /// from the `q_start` quantile of the misfits: the median when the
    /// reference is the frame's one motion, a low quantile when it is one of
    /// two (only its own share of the features fits it).
    fn run(
        &mut self,
        points: &[FeatureMotion],
        g: &Geometry,
        v_ref: Vector3<f64>,
        q_start: f64,
    ) -> Result<(OpticalVelocity, RejectStats), CoreError> {
        let d = g.plane.distance;
        let mut stats = RejectStats { input: points.len(), ..RejectStats::default() };
        stats.unusable = self.feats.iter().filter(|f| !f.usable).count();

        // Per-feature metrics under the reference velocity; typical |b| for the noise floor.
        let mut b_sum = 0.0;
        let mut b_cnt = 0usize;
        for (t, f) in self.bases.iter().zip(self.feats.iter_mut()) {
            if !f.usable {
                continue;
            }
            let m = t.metrics(&v_ref);
            f.score = m.misfit;
            f.distance = m.distance;
            f.angle = m.angle;
            f.flow = m.flow;
            b_sum += m.flow;
            b_cnt += 1;
        }
        let floor = 1e-9 * (b_sum / b_cnt.max(1) as f64) + 1e-15;
        let sigma = self.noise_scale(floor, q_start);
        stats.flow_sigma = sigma;

        // Parallelism [3.46] against the predicted angular noise sigma/|b|,
        // then the distance [3.47] and its predicted spread (relative error of |b|).
        for f in self.feats.iter_mut().filter(|f| f.usable) {
            if f.flow > 0.0 && f.angle > self.cfg.angle_sigmas * sigma / f.flow + 1e-9 {
                f.keep = false;
                stats.rejected_motion += 1;
                continue;
            }
            f.distance_sigma = if f.flow > 0.0 { f.distance * sigma / f.flow } else { f64::INFINITY };
            f.informative =
                f.distance.is_finite() && f.distance_sigma <= self.cfg.max_relative_distance_sigma * f.distance;
        }

        self.group_planes(d, &mut stats);

        // Refine: least squares on the kept set, MAD-scaled misfit test, repeat.
        let mut sol = self.solve_kept(points, g)?;
        for _ in 0..self.cfg.refine_rounds {
            for (b, f) in self.bases.iter().zip(self.feats.iter_mut()) {
                if f.usable {
                    f.score = b.misfit(&sol.v_cam);
                }
            }
            let s = self.noise_scale(floor, self.cfg.robust_quantile);
            stats.flow_sigma = s;
            let thr = self.cfg.misfit_sigmas * s;
            let mut dropped = 0;
            for f in self.feats.iter_mut().filter(|f| f.keep) {
                if f.score > thr {
                    f.keep = false;
                    dropped += 1;
                }
            }
            if dropped == 0 {
                break;
            }
            stats.rejected_misfit += dropped;
            sol = self.solve_kept(points, g)?;
        }
        for (f, m) in self.feats.iter().zip(self.inliers.iter_mut()) {
            *m = f.keep;
        }
        stats.used = sol.used;
        stats.groups = self.groups.len();
        Ok((sol, stats))
    }

    fn solve_kept(&self, points: &[FeatureMotion], g: &Geometry) -> Result<OpticalVelocity, CoreError> {
        let n = g.plane.normal.into_inner();
        let w_src = -g.omega_cam;
        let mut qr = BlockQr::new();
        let mut used = 0;
        for (p, f) in points.iter().zip(self.feats.iter()) {
            if f.keep {
                qr.add_point(p, &n, g.plane.distance, &w_src);
                used += 1;
            }
        }
        finish(&qr.finish(), used, g, &self.cfg.solve)
    }

    /// Sorts the informative distances, cuts at gaps, classifies the
    /// intervals, keeps the sonar's plane.
    fn group_planes(&mut self, d_sonar: f64, stats: &mut RejectStats) {
        self.order.clear();
        self.order
            .extend(self.feats.iter().enumerate().filter(|(_, f)| f.keep && f.informative).map(|(i, _)| i as u32));
        if self.order.is_empty() {
            stats.chosen_plane_distance = d_sonar;
            return;
        }
        let feats = &self.feats;
        self.order.sort_unstable_by(|&a, &b| feats[a as usize].distance.total_cmp(&feats[b as usize].distance));
        let rel_floor = 1e-7 * d_sonar;
        let mut start = 0usize;
        let m = self.order.len();
        for k in 0..m {
            let last = k + 1 == m;
            let cut = last || {
                let (fa, fb) = (&feats[self.order[k] as usize], &feats[self.order[k + 1] as usize]);
                let gap = fb.distance - fa.distance;
                gap > self.cfg.gap_sigmas * fa.distance_sigma.max(fb.distance_sigma) + rel_floor
            };
            if cut && (self.groups.len() < MAX_GROUPS - 1 || last) {
                let members = &self.order[start..=k];
                self.samples.clear();
                self.samples.extend(members.iter().map(|&i| feats[i as usize].distance));
                let predicted = members.iter().map(|&i| feats[i as usize].distance_sigma.powi(2)).sum::<f64>()
                    / members.len() as f64;
                let mo = Moments::of(&self.samples);
                let lo = self.samples[0];
                let hi = self.samples[self.samples.len() - 1];
                let class = classify(&mo, lo, hi, predicted, self.cfg.min_group);
                self.groups.push(PlaneGroup { lo, hi, moments: mo, predicted_variance: predicted, class });
                start = k + 1;
            }
        }
        // The sonar's plane: among groups holding at least a tenth of the
        // informative points, the one whose distance agrees best with the
        // sonar's (the reference velocity fixes the scale: the IMU's in VW,
        // the robust start's, solved with the sonar distance, in RW).
        let min_n = self.cfg.min_group.max(m.div_ceil(10));
        let chosen = self
            .groups
            .iter()
            .enumerate()
            .filter(|(_, gr)| gr.moments.n >= min_n)
            .min_by(|(_, a), (_, b)| {
                (a.moments.mean / d_sonar).ln().abs().total_cmp(&(b.moments.mean / d_sonar).ln().abs())
            })
            .map(|(i, _)| i)
            .or_else(|| (0..self.groups.len()).max_by_key(|&i| self.groups[i].moments.n));
        let Some(ci) = chosen else { return };
        let (lo, hi) = (self.groups[ci].lo, self.groups[ci].hi);
        stats.chosen_plane_distance = self.groups[ci].moments.mean;
        for &i in &self.order {
            let f = &mut self.feats[i as usize];
            if f.distance < lo || f.distance > hi {
                f.keep = false;
                stats.rejected_plane += 1;
            }
        }
    }
}

/// The moment tests of ch. 3.4 with the corrected [3.49], at about three
/// standard errors.
fn classify(m: &Moments, lo: f64, hi: f64, predicted_variance: f64, min_n: usize) -> PlaneClass {
    if m.n < min_n.max(4) {
        return PlaneClass::TooFew;
    }
    if m.variance > 4.0 * predicted_variance + 1e-18 {
        return PlaneClass::SeveralGaussians;
    }
    if (m.kurtosis - 3.0).abs() > 3.0 * m.kurtosis_se() {
        return PlaneClass::NoGaussian;
    }
    let mid = 0.5 * (lo + hi);
    let sd = m.variance.sqrt();
    if m.skewness.abs() > 3.0 * m.skewness_se()
        || (sd > 0.0 && (m.mean - mid).abs() > 3.0 * sd / (m.n as f64).sqrt() + 0.25 * (hi - lo))
    {
        return PlaneClass::GaussianWithTail;
    }
    PlaneClass::Gaussian
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use crate::Plane;
    use nalgebra::Vector2;

    /// The hoisted misfit must be the very number the metrics give: the
    /// robust start's ranking, and so every fix, must not move by an ulp.
    #[test]
    fn the_hoisted_misfit_is_bit_identical_to_the_metrics() {
        let mut rng = Rng::new(7);
        for _ in 0..2000 {
            let n = Vector3::new(rng.range(-0.3, 0.3), rng.range(-0.3, 0.3), 1.0);
            let plane = Plane::new(n, rng.range(0.3, 8.0)).expect("a valid plane");
            let g = Geometry {
                plane,
                omega_cam: Vector3::new(rng.gauss(1.0), rng.gauss(1.0), rng.gauss(1.0)),
                lever_cam: Vector3::zeros(),
            };
            let p = FeatureMotion {
                x: Vector2::new(rng.range(-0.7, 0.7), rng.range(-0.5, 0.5)),
                xdot: Vector2::new(rng.gauss(3.0), rng.gauss(3.0)),
            };
            let v = Vector3::new(rng.gauss(5.0), rng.gauss(5.0), rng.gauss(2.0));
            // [3.44] scaled, written out as it was before the terms were hoisted.
            let x = p.ray();
            let c = Vector3::new(p.xdot.x, p.xdot.y, 0.0) + g.omega_cam.cross(&x);
            let want = (x.cross(&(-v)) * (g.plane.normal.dot(&x) / g.plane.distance) - x.cross(&c)).norm() / x.norm();
            let got = PointTerms::new(&p, &g).misfit(&v);
            assert_eq!(want.to_bits(), got.to_bits(), "{want} vs {got}");
            assert_eq!(feature_metrics(&p, &v, &g).misfit.to_bits(), got.to_bits());
        }
    }
}
