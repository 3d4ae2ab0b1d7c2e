//! Sample moments for the plane grouping [3.48]-[3.49].
//!
//! Two misprints of the source are corrected here: [3.48] standardises by the
//! variance `m2` where the standard deviation `sqrt(m2)` is meant (only then
//! is a Gaussian's kurtosis 3), and [3.49] puts the interval's middle at
//! `(d_max - d_min) / 2` where `(d_max + d_min) / 2` is meant.

/// Mean, variance, skewness and kurtosis (not excess: a Gaussian has 3).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Moments {
    pub n: usize,
    pub mean: f64,
    pub variance: f64,
    pub skewness: f64,
    pub kurtosis: f64,
}

impl Moments {
    /// Population moments of `samples` (two passes, no allocation).
    pub fn of(samples: &[f64]) -> Self {
        let n = samples.len();
        if n == 0 {
            return Self::default();
        }
        let nf = n as f64;
        let mean = samples.iter().sum::<f64>() / nf;
        let (mut m2, mut m3, mut m4) = (0.0, 0.0, 0.0);
        for &s in samples {
            let e = s - mean;
            let e2 = e * e;
            m2 += e2;
            m3 += e2 * e;
            m4 += e2 * e2;
        }
        m2 /= nf;
        m3 /= nf;
        m4 /= nf;
        let (skewness, kurtosis) = if m2 > 0.0 { (m3 / m2.powf(1.5), m4 / (m2 * m2)) } else { (0.0, 3.0) };
        Self { n, mean, variance: m2, skewness, kurtosis }
    }

    /// Standard error of the skewness of a Gaussian sample of this size.
    pub fn skewness_se(&self) -> f64 {
        (6.0 / self.n.max(1) as f64).sqrt()
    }

    /// Standard error of the kurtosis of a Gaussian sample of this size.
    pub fn kurtosis_se(&self) -> f64 {
        (24.0 / self.n.max(1) as f64).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn gaussian_and_uniform_kurtosis() {
        let mut r = Rng::new(11);
        let g: Vec<f64> = (0..100_000).map(|_| r.normal()).collect();
        let m = Moments::of(&g);
        assert!((m.kurtosis - 3.0).abs() < 0.05, "{m:?}");
        assert!(m.skewness.abs() < 0.03);
        let u: Vec<f64> = (0..100_000).map(|_| r.range(-2.0, 2.0)).collect();
        let m = Moments::of(&u);
        assert!((m.kurtosis - 1.8).abs() < 0.03, "{m:?}");
        assert!((m.variance - 16.0 / 12.0).abs() < 0.02);
    }
}
