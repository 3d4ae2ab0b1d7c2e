//! Pinhole camera with optional radial-tangential (OpenCV "plumb bob")
//! distortion. Converts pixels to the normalised coordinates the solve works
//! in: `x = K^-1 (u, v, 1)` after undistortion (SPEC section 2).

use nalgebra::Vector2;

use crate::CoreError;

/// Radial-tangential distortion coefficients, OpenCV order (k1, k2, p1, p2, k3).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// Applies the distortion to an ideal normalised point.
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Inverts [`Distortion::distort`] by fixed-point iteration (as OpenCV's
    /// undistortPoints), stopping at 1e-12 or after 50 iterations.
    pub fn undistort(&self, d: Vector2<f64>) -> Vector2<f64> {
        let mut p = d;
        for _ in 0..50 {
            let (x, y) = (p.x, p.y);
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            let next = Vector2::new((d.x - dx) / radial, (d.y - dy) / radial);
            let step = (next - p).norm();
            p = next;
            if step < 1e-12 {
                break;
            }
        }
        p
    }
}

/// Camera intrinsics in pixels; the pixel origin is the centre of the top-left
/// pixel (as OpenCV).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
    pub distortion: Option<Distortion>,
}

impl Intrinsics {
    /// An ideal pinhole with the principal point in the image centre.
    pub fn pinhole(f_px: f64, width: u32, height: u32) -> Result<Self, CoreError> {
        let k = Self {
            fx: f_px,
            fy: f_px,
            cx: (f64::from(width) - 1.0) / 2.0,
            cy: (f64::from(height) - 1.0) / 2.0,
            width,
            height,
            distortion: None,
        };
        k.validate()?;
        Ok(k)
    }

    /// Rejects non-finite or non-positive focal lengths and empty images.
    pub fn validate(&self) -> Result<(), CoreError> {
        let ok = self.fx.is_finite()
            && self.fy.is_finite()
            && self.fx > 0.0
            && self.fy > 0.0
            && self.cx.is_finite()
            && self.cy.is_finite()
            && self.width > 0
            && self.height > 0;
        if ok {
            Ok(())
        } else {
            Err(CoreError::BadIntrinsics)
        }
    }

    /// Pixel -> normalised image coordinates (undistorted).
    pub fn normalise(&self, u: f64, v: f64) -> Vector2<f64> {
        let d = Vector2::new((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        match &self.distortion {
            Some(dist) => dist.undistort(d),
            None => d,
        }
    }

    /// Normalised coordinates -> pixel (distorted).
    pub fn project(&self, p: Vector2<f64>) -> Vector2<f64> {
        let d = match &self.distortion {
            Some(dist) => dist.distort(p),
            None => p,
        };
        Vector2::new(d.x * self.fx + self.cx, d.y * self.fy + self.cy)
    }

    /// Field of view (width, height) in normalised units: metres seen at 1 m.
    pub fn footprint_at_unit_distance(&self) -> (f64, f64) {
        (f64::from(self.width) / self.fx, f64::from(self.height) / self.fy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_distortion() {
        let mut k = Intrinsics::pinhole(500.0, 640, 480).unwrap();
        k.distortion = Some(Distortion { k1: -0.28, k2: 0.09, p1: 0.001, p2: -0.0005, k3: -0.01 });
        for &(u, v) in &[(0.0, 0.0), (320.0, 240.0), (639.0, 10.0), (100.5, 470.25)] {
            let n = k.normalise(u, v);
            let back = k.project(n);
            assert!((back - Vector2::new(u, v)).norm() < 1e-6, "{u},{v} -> {back:?}");
        }
    }

    #[test]
    fn pinhole_centre_is_zero() {
        let k = Intrinsics::pinhole(500.0, 641, 481).unwrap();
        assert!(k.normalise(320.0, 240.0).norm() < 1e-15);
        assert!(Intrinsics::pinhole(0.0, 640, 480).is_err());
        assert!(Intrinsics::pinhole(f64::NAN, 640, 480).is_err());
    }
}
