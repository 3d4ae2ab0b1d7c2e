//! Pinhole camera with optional lens distortion: OpenCV's radial-tangential
//! model ("plumb bob", with the rational k4..k6 terms) or the equidistant
//! fisheye model (OpenCV `cv::fisheye`, Kalibr "equidistant"). Converts
//! pixels to the normalised coordinates the solve works in:
//! `x = K^-1 (u, v, 1)` after undistortion (SPEC section 2).

use nalgebra::Vector2;

use crate::CoreError;

/// Lens distortion on normalised image coordinates (so it does not change
/// when the image is scaled).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    /// OpenCV's model, coefficients in OpenCV order (k1, k2, p1, p2, k3, k4,
    /// k5, k6): radial (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)
    /// plus the tangential p1, p2 terms. k4..k6 = 0 is the 5-coefficient
    /// "plumb bob"; Kalibr's "radtan" is k1, k2, p1, p2.
    RadTan { k1: f64, k2: f64, p1: f64, p2: f64, k3: f64, k4: f64, k5: f64, k6: f64 },
    /// Equidistant fisheye (Kannala-Brandt as in OpenCV `cv::fisheye`): a
    /// ray at angle θ from the optical axis lands at radius
    /// θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸) in normalised units.
    Equidistant { k1: f64, k2: f64, k3: f64, k4: f64 },
}

impl Distortion {
    /// The 5-coefficient radial-tangential model (OpenCV k1, k2, p1, p2, k3).
    pub fn radtan(k1: f64, k2: f64, p1: f64, p2: f64, k3: f64) -> Self {
        Self::RadTan { k1, k2, p1, p2, k3, k4: 0.0, k5: 0.0, k6: 0.0 }
    }

    /// True when every coefficient is zero (an ideal pinhole).
    pub fn is_zero(&self) -> bool {
        match *self {
            Self::RadTan { k1, k2, p1, p2, k3, k4, k5, k6 } => {
                [k1, k2, p1, p2, k3, k4, k5, k6].iter().all(|c| *c == 0.0)
            }
            Self::Equidistant { k1, k2, k3, k4 } => [k1, k2, k3, k4].iter().all(|c| *c == 0.0),
        }
    }

    /// True when every coefficient is finite.
    pub fn is_finite(&self) -> bool {
        match *self {
            Self::RadTan { k1, k2, p1, p2, k3, k4, k5, k6 } => {
                [k1, k2, p1, p2, k3, k4, k5, k6].iter().all(|c| c.is_finite())
            }
            Self::Equidistant { k1, k2, k3, k4 } => [k1, k2, k3, k4].iter().all(|c| c.is_finite()),
        }
    }

    /// Applies the distortion to an ideal normalised point.
    pub fn distort(&self, p: Vector2<f64>) -> Vector2<f64> {
        match *self {
            Self::RadTan { k1, k2, p1, p2, k3, k4, k5, k6 } => {
                let (x, y) = (p.x, p.y);
                let r2 = x * x + y * y;
                let radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)));
                Vector2::new(
                    x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
                )
            }
            Self::Equidistant { k1, k2, k3, k4 } => {
                let r = p.norm();
                if r < 1e-12 {
                    return p;
                }
                let theta = r.atan();
                let t2 = theta * theta;
                let theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))));
                p * (theta_d / r)
            }
        }
    }

    /// Inverts [`Distortion::distort`]. Radial-tangential: fixed-point
    /// iteration as OpenCV's `undistortPoints`, to 1e-12 or 50 iterations.
    /// Equidistant: Newton on θd(θ) from θ = θd (as `cv::fisheye::undistortPoints`),
    /// θ kept within [0, π/2) so the result stays finite; whether the model
    /// inverts over the image is checked once, by [`Intrinsics::validate`].
    pub fn undistort(&self, d: Vector2<f64>) -> Vector2<f64> {
        match *self {
            Self::RadTan { k1, k2, p1, p2, k3, k4, k5, k6 } => {
                let mut p = d;
                for _ in 0..50 {
                    let (x, y) = (p.x, p.y);
                    let r2 = x * x + y * y;
                    let inv_radial = (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))) / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)));
                    let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
                    let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
                    let next = Vector2::new((d.x - dx) * inv_radial, (d.y - dy) * inv_radial);
                    let step = (next - p).norm();
                    p = next;
                    if step < 1e-12 {
                        break;
                    }
                }
                p
            }
            Self::Equidistant { k1, k2, k3, k4 } => {
                let theta_d = d.norm();
                if theta_d < 1e-12 {
                    return d;
                }
                let max_theta = std::f64::consts::FRAC_PI_2 - 1e-6;
                let mut theta = theta_d.min(max_theta);
                for _ in 0..20 {
                    let t2 = theta * theta;
                    let f = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d;
                    let df = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)));
                    // NaN coefficients make df NaN: stop there too.
                    if df.is_nan() || df.abs() <= 1e-12 {
                        break;
                    }
                    let step = f / df;
                    theta = (theta - step).clamp(0.0, max_theta);
                    if step.abs() < 1e-14 {
                        break;
                    }
                }
                d * (theta.tan() / theta_d)
            }
        }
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

    /// Rejects non-finite or non-positive focal lengths, empty images and a
    /// distortion that does not invert over the image (checked at the
    /// corners and edge midpoints: pixel -> normalised -> pixel within
    /// 0.01 px), so [`Intrinsics::normalise`] is trustworthy everywhere.
    pub fn validate(&self) -> Result<(), CoreError> {
        let ok = self.fx.is_finite()
            && self.fy.is_finite()
            && self.fx > 0.0
            && self.fy > 0.0
            && self.cx.is_finite()
            && self.cy.is_finite()
            && self.width > 0
            && self.height > 0;
        if !ok {
            return Err(CoreError::BadIntrinsics);
        }
        if let Some(d) = &self.distortion {
            if !d.is_finite() {
                return Err(CoreError::BadIntrinsics);
            }
            let (w, h) = (f64::from(self.width) - 1.0, f64::from(self.height) - 1.0);
            for (u, v) in
                [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h), (w / 2.0, 0.0), (0.0, h / 2.0), (w, h / 2.0), (w / 2.0, h)]
            {
                let back = self.project(self.normalise(u, v));
                let px = (back - Vector2::new(u, v)).norm();
                if px.is_nan() || px > 0.01 {
                    return Err(CoreError::DistortionNotInvertible { u, v, px });
                }
            }
        }
        Ok(())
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

    /// The same camera with its image turned 180 deg about the optical axis
    /// (the sensor read out from the other corner: `camera.rotation = 180`).
    /// A ray (x, y) is seen at (-x, -y): pixel (u, v) moves to
    /// (W-1-u, H-1-v), the principal point with it; radial terms are even
    /// and stay, the tangential p1, p2 change sign.
    pub fn rotated_180(&self) -> Self {
        let distortion = self.distortion.map(|d| match d {
            Distortion::RadTan { k1, k2, p1, p2, k3, k4, k5, k6 } => {
                Distortion::RadTan { k1, k2, p1: -p1, p2: -p2, k3, k4, k5, k6 }
            }
            e @ Distortion::Equidistant { .. } => e,
        });
        Self {
            cx: f64::from(self.width) - 1.0 - self.cx,
            cy: f64::from(self.height) - 1.0 - self.cy,
            distortion,
            ..*self
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k500(distortion: Distortion) -> Intrinsics {
        let mut k = Intrinsics::pinhole(500.0, 640, 480).unwrap();
        k.cx = 320.0;
        k.cy = 240.0;
        k.distortion = Some(distortion);
        k
    }

    #[test]
    fn a_camera_turned_180_sees_every_ray_at_the_opposite_pixel() {
        let mut k =
            k500(Distortion::RadTan { k1: -0.2, k2: 0.05, p1: 0.003, p2: -0.002, k3: 0.01, k4: 0.0, k5: 0.0, k6: 0.0 });
        k.cx = 331.5;
        k.cy = 233.25;
        let r = k.rotated_180();
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4), (0.61, 0.45)] {
            let p = k.project(Vector2::new(x, y));
            let q = r.project(Vector2::new(-x, -y));
            assert!((q.x - (639.0 - p.x)).abs() < 1e-9 && (q.y - (479.0 - p.y)).abs() < 1e-9, "{p} {q}");
        }
        assert_eq!(r.rotated_180(), k);
        let f = Intrinsics { distortion: Some(Distortion::Equidistant { k1: 0.1, k2: 0.0, k3: 0.0, k4: 0.0 }), ..k };
        let (p, q) = (f.project(Vector2::new(0.4, 0.1)), f.rotated_180().project(Vector2::new(-0.4, -0.1)));
        assert!((q.x - (639.0 - p.x)).abs() < 1e-9 && (q.y - (479.0 - p.y)).abs() < 1e-9);
    }

    fn round_trips(k: &Intrinsics) {
        for &(u, v) in &[(0.0, 0.0), (320.0, 240.0), (639.0, 10.0), (100.5, 470.25), (639.0, 479.0)] {
            let n = k.normalise(u, v);
            let back = k.project(n);
            assert!((back - Vector2::new(u, v)).norm() < 1e-6, "{u},{v} -> {back:?}");
        }
    }

    #[test]
    fn round_trip_with_distortion() {
        round_trips(&k500(Distortion::radtan(-0.28, 0.09, 0.001, -0.0005, -0.01)));
        round_trips(&k500(Distortion::RadTan {
            k1: 0.35,
            k2: -0.12,
            p1: 0.0011,
            p2: -0.0007,
            k3: 0.02,
            k4: 0.41,
            k5: -0.08,
            k6: 0.015,
        }));
        round_trips(&k500(Distortion::Equidistant { k1: 0.12, k2: -0.045, k3: 0.011, k4: -0.0023 }));
        round_trips(&k500(Distortion::Equidistant { k1: -0.06, k2: -0.004, k3: 0.027, k4: -0.030 }));
    }

    /// Reference pixels from OpenCV 5.1 itself (opencv-python-headless):
    /// `cv2.fisheye.distortPoints` and `cv2.projectPoints` with
    /// K = [500 0 320; 0 500 240; 0 0 1] for the normalised points below,
    /// and `cv2.fisheye.undistortPoints` for the pixels.
    #[test]
    fn matches_opencv_reference_values() {
        let fish = k500(Distortion::Equidistant { k1: 0.12, k2: -0.045, k3: 0.011, k4: -0.0023 });
        for (x, px) in [
            ([0.3, 0.4], [462.40766551137386, 429.87688734849854]),
            ([-0.6, 0.25], [44.59710641730305, 354.75120565945707]),
            ([0.05, -0.02], [344.9845407255015, 230.0061837097994]),
            ([-0.9, -0.7], [-38.23054283466786, -38.62375553807499]),
        ] {
            let p = fish.project(Vector2::new(x[0], x[1]));
            assert!((p - Vector2::new(px[0], px[1])).norm() < 1e-9, "{x:?} -> {p:?}");
        }
        for (px, x) in [
            ([10.0, 5.0], [-0.7253230317944349, -0.549841653134491]),
            ([639.0, 479.0], [0.7533839495868637, 0.5644475358973681]),
            ([100.5, 400.25], [-0.47066507264305524, 0.34361766692961093]),
        ] {
            let n = fish.normalise(px[0], px[1]);
            assert!((n - Vector2::new(x[0], x[1])).norm() < 1e-9, "{px:?} -> {n:?}");
        }
        let rational = k500(Distortion::RadTan {
            k1: 0.35,
            k2: -0.12,
            p1: 0.0011,
            p2: -0.0007,
            k3: 0.02,
            k4: 0.41,
            k5: -0.08,
            k6: 0.015,
        });
        for (x, px) in [
            ([0.3, 0.4], [467.6008865205323, 437.05534869404306]),
            ([-0.6, 0.25], [27.739708892066403, 361.945881711639]),
            ([0.05, -0.02], [344.99178176611645, 230.0044762935534]),
        ] {
            let p = rational.project(Vector2::new(x[0], x[1]));
            assert!((p - Vector2::new(px[0], px[1])).norm() < 1e-9, "{x:?} -> {p:?}");
        }
    }

    #[test]
    fn equidistant_follows_the_angle() {
        // No coefficients: the image radius is the ray's angle, not its tangent.
        let k = Distortion::Equidistant { k1: 0.0, k2: 0.0, k3: 0.0, k4: 0.0 };
        let d = k.distort(Vector2::new(1.0, 0.0));
        assert!((d.x - std::f64::consts::FRAC_PI_4).abs() < 1e-15 && d.y == 0.0);
        assert!((k.undistort(d) - Vector2::new(1.0, 0.0)).norm() < 1e-12);
        assert!(k.undistort(Vector2::zeros()).norm() == 0.0);
    }

    #[test]
    fn a_distortion_that_does_not_invert_is_refused() {
        // Strong barrel distortion folds back before the corner: no unique undistortion there.
        let mut k = Intrinsics::pinhole(300.0, 640, 480).unwrap();
        k.distortion = Some(Distortion::radtan(-0.9, 0.0, 0.0, 0.0, 0.0));
        assert!(matches!(k.validate(), Err(CoreError::DistortionNotInvertible { .. })), "{:?}", k.validate());
        k.distortion = Some(Distortion::radtan(f64::NAN, 0.0, 0.0, 0.0, 0.0));
        assert!(matches!(k.validate(), Err(CoreError::BadIntrinsics)));
        k.distortion = Some(Distortion::radtan(-0.2, 0.05, 0.0, 0.0, 0.0));
        assert!(k.validate().is_ok());
    }

    #[test]
    fn pinhole_centre_is_zero() {
        let k = Intrinsics::pinhole(500.0, 641, 481).unwrap();
        assert!(k.normalise(320.0, 240.0).norm() < 1e-15);
        assert!(Intrinsics::pinhole(0.0, 640, 480).is_err());
        assert!(Intrinsics::pinhole(f64::NAN, 640, 480).is_err());
    }
}
