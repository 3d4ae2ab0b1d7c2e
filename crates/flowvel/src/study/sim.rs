//! The thesis's simulation set-up (ch. 5.1, SPEC section 10): fixed
//! features uniform over the image, a true motion, Gaussian noise with the
//! section 6 figures on every input, many repetitions.

use flowvel_core::rng::Rng;
use flowvel_core::solve::image_motion;
use flowvel_core::{solve_velocity, CoreError, FeatureMotion, Geometry, Plane, SolveConfig};
use nalgebra::{Vector2, Vector3};

/// Half-widths of the thesis camera's image at 1 m: 1.27 m x 0.93 m.
pub const HALF: Vector2<f64> = Vector2::new(0.635, 0.465);

/// How the non-optical errors are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Sampling {
    /// One draw per repetition (a frame has one angular rate, one height,
    /// one lever arm, one normal): the physical model.
    PerFrame,
    /// A fresh draw for every feature, as if each feature had its own
    /// sensor readings; averages out over the features.
    PerFeature,
}

/// Standard deviations of the input errors (SPEC section 6).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Noise {
    /// Feature position (normalised units) and image rate (1/s); the thesis
    /// added its 0.056 figure directly in the normalised plane.
    pub optical: f64,
    /// Angular rate, rad/s per axis.
    pub omega: f64,
    /// Plane normal, per component before renormalising.
    pub normal: f64,
    /// Plane distance, m.
    pub distance: f64,
    /// Lever arm, m per axis.
    pub lever: f64,
    pub sampling: Sampling,
}

impl Noise {
    /// The figures measured in the source (table of SPEC section 6).
    pub fn thesis(sampling: Sampling) -> Self {
        Self { optical: 0.056, omega: 0.00071, normal: 0.00065, distance: 0.01, lever: 0.005, sampling }
    }

    #[cfg(test)]
    pub fn none() -> Self {
        Self { optical: 0.0, omega: 0.0, normal: 0.0, distance: 0.0, lever: 0.0, sampling: Sampling::PerFrame }
    }
}

/// One simulated scene: features and the true motion.
#[derive(Debug, Clone)]
pub struct Setup {
    /// Normalised image positions of the features (kept fixed across runs).
    pub features: Vec<Vector2<f64>>,
    /// True IMU velocity in C, m/s.
    pub v_imu: Vector3<f64>,
    /// True angular rate in C, rad/s.
    pub omega: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub distance: f64,
    /// T1 in C axes, m.
    pub lever: Vector3<f64>,
}

impl Setup {
    /// The thesis's standard case: 200 features, v = w = (1, 1, 1), n = e_z,
    /// d = 1 m, T1 = (0.02, 0, 0.205) m.
    pub fn thesis(seed: u64) -> Self {
        let mut rng = Rng::stream(seed, 0xFEA7);
        let features = (0..200).map(|_| Vector2::new(rng.range(-HALF.x, HALF.x), rng.range(-HALF.y, HALF.y))).collect();
        Self {
            features,
            v_imu: Vector3::new(1.0, 1.0, 1.0),
            omega: Vector3::new(1.0, 1.0, 1.0),
            normal: Vector3::z(),
            distance: 1.0,
            lever: Vector3::new(0.02, 0.0, 0.205),
        }
    }

    /// The camera's true velocity, `v_imu + omega x T1`.
    pub fn v_cam(&self) -> Vector3<f64> {
        self.v_imu + self.omega.cross(&self.lever)
    }

    pub fn plane(&self) -> Result<Plane, CoreError> {
        Plane::new(self.normal, self.distance)
    }

    /// Noise-free image motion of every feature that sees the plane.
    pub fn truth(&self) -> Result<Vec<FeatureMotion>, CoreError> {
        let plane = self.plane()?;
        let v_cam = self.v_cam();
        Ok(self
            .features
            .iter()
            .filter(|x| plane.normal.dot(&Vector3::new(x.x, x.y, 1.0)) > 0.05)
            .map(|&x| FeatureMotion { x, xdot: image_motion(x, &v_cam, &self.omega, &plane) })
            .collect())
    }
}

/// Outcome of one noisy repetition.
#[derive(Debug, Clone, Copy)]
pub struct Trial {
    pub v_imu: Vector3<f64>,
    pub v_cam: Vector3<f64>,
    pub bound: f64,
    pub used: usize,
    /// The (noisy) angular rate and distance the solve was given.
    pub omega_used: Vector3<f64>,
    pub distance_used: f64,
}

fn perturb_vec(rng: &mut Rng, v: &Vector3<f64>, s: f64) -> Vector3<f64> {
    v + Vector3::new(rng.gauss(s), rng.gauss(s), rng.gauss(s))
}

/// Adds the noise to every input and solves. Per-feature sampling of the
/// non-optical errors is realised by folding each feature's own draw into
/// its image motion (the solve takes one geometry per frame).
pub fn trial(setup: &Setup, truth: &[FeatureMotion], noise: &Noise, rng: &mut Rng) -> Result<Trial, CoreError> {
    let cfg = SolveConfig { max_tilt: 89.9f64.to_radians(), ..SolveConfig::default() };
    let plane = setup.plane()?;
    let draw_frame = |rng: &mut Rng| {
        let n = perturb_vec(rng, &setup.normal, noise.normal);
        let d = setup.distance + rng.gauss(noise.distance);
        let w = perturb_vec(rng, &setup.omega, noise.omega);
        let t = perturb_vec(rng, &setup.lever, noise.lever);
        (n, d, w, t)
    };
    let (n_f, d_f, w_f, t_f) = draw_frame(rng);
    let mut pts: Vec<FeatureMotion> = Vec::with_capacity(truth.len());
    let v_cam_true = setup.v_cam();
    for p in truth {
        let mut q = *p;
        if noise.sampling == Sampling::PerFeature {
            // This feature's own readings: the motion it would show if the
            // sensors were right, minus the motion the solve will assume.
            let (n_i, d_i, w_i, t_i) = draw_frame(rng);
            let plane_i = Plane::new(n_i, d_i.max(1e-3))?;
            let vc_i = setup.v_imu + w_i.cross(&t_i);
            let shift = image_motion(p.x, &v_cam_true, &setup.omega, &plane) - image_motion(p.x, &vc_i, &w_i, &plane_i);
            q.xdot += shift;
        }
        q.x.x += rng.gauss(noise.optical);
        q.x.y += rng.gauss(noise.optical);
        q.xdot.x += rng.gauss(noise.optical);
        q.xdot.y += rng.gauss(noise.optical);
        pts.push(q);
    }
    let (n, d, w, t) = match noise.sampling {
        Sampling::PerFrame => (n_f, d_f, w_f, t_f),
        Sampling::PerFeature => (setup.normal, setup.distance, setup.omega, setup.lever),
    };
    let g = Geometry { plane: Plane::new(n, d.max(1e-3))?, omega_cam: w, lever_cam: t };
    let sol = solve_velocity(&pts, &g, &cfg)?;
    Ok(Trial { v_imu: sol.v_imu, v_cam: sol.v_cam, bound: sol.bound, used: sol.used, omega_used: w, distance_used: d })
}

/// Mean and standard deviation per component of a set of vectors.
#[derive(Debug, Clone, Copy, Default)]
pub struct Stat3 {
    pub mean: Vector3<f64>,
    pub std: Vector3<f64>,
    pub n: usize,
}

impl Stat3 {
    pub fn of(v: &[Vector3<f64>]) -> Self {
        let n = v.len();
        if n == 0 {
            return Self { mean: Vector3::repeat(f64::NAN), std: Vector3::repeat(f64::NAN), n };
        }
        let mean = v.iter().sum::<Vector3<f64>>() / n as f64;
        let var = v.iter().map(|x| (x - mean).component_mul(&(x - mean))).sum::<Vector3<f64>>() / (n.max(2) - 1) as f64;
        Self { mean, std: var.map(f64::sqrt), n }
    }

    /// RMS error against a truth: sqrt(|bias|^2 + trace(var)).
    pub fn rms_error(&self, truth: &Vector3<f64>) -> f64 {
        ((self.mean - truth).norm_squared() + self.std.norm_squared()).sqrt()
    }
}

/// Checks that an imu velocity is recovered exactly without noise.
#[cfg(test)]
mod tests {
    use super::*;
    use flowvel_core::frames::imu_velocity;

    #[test]
    fn noise_free_trial_is_exact() {
        let s = Setup::thesis(1);
        let truth = s.truth().unwrap();
        let mut rng = Rng::new(1);
        let t = trial(&s, &truth, &Noise::none(), &mut rng).unwrap();
        assert!((t.v_imu - s.v_imu).norm() < 1e-9);
        assert!((imu_velocity(&t.v_cam, &s.omega, &s.lever) - t.v_imu).norm() < 1e-12);
        let mut pf = Noise::none();
        pf.sampling = Sampling::PerFeature;
        let t = trial(&s, &truth, &pf, &mut rng).unwrap();
        assert!((t.v_imu - s.v_imu).norm() < 1e-9);
    }
}
