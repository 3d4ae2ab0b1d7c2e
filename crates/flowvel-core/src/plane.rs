//! The observed plane `n^T X = d` in the camera frame and the sonar -> plane
//! distance conversion (SPEC section 4, [4.3]-[4.5]).

use nalgebra::{Unit, Vector3};

use crate::CoreError;

/// A plane in C: unit normal `n` pointing from the camera towards the plane
/// and the camera's distance `d > 0` to it, so that `n^T X = d` on the plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Unit<Vector3<f64>>,
    pub distance: f64,
}

impl Plane {
    /// Builds a plane from any non-zero normal (normalised here) and a
    /// positive, finite distance.
    pub fn new(normal: Vector3<f64>, distance: f64) -> Result<Self, CoreError> {
        let norm = normal.norm();
        if !norm.is_finite() || norm < 1e-9 {
            return Err(CoreError::NonFinite { what: "plane normal" });
        }
        if !distance.is_finite() || distance <= 0.0 {
            return Err(CoreError::BadDistance { distance });
        }
        Ok(Self { normal: Unit::new_unchecked(normal / norm), distance })
    }

    /// Level ground straight below at distance `d`.
    pub fn level(distance: f64) -> Result<Self, CoreError> {
        Self::new(Vector3::z(), distance)
    }

    /// Tilt of the optical axis against the plane normal, radians.
    pub fn tilt(&self) -> f64 {
        self.normal.z.clamp(-1.0, 1.0).acos()
    }
}

/// Where the sonar sits and looks, in camera axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SonarMount {
    /// Unit axis of the sonar beam in C (usually +z).
    pub axis_cam: Unit<Vector3<f64>>,
    /// T2: sonar origin relative to the camera origin, in C, metres.
    pub offset_cam: Vector3<f64>,
    /// Half opening angle of the beam, radians. The sonar returns the nearest
    /// echo inside its cone (SPEC section 6, fig. 4.6): with the plane's
    /// perpendicular inside the cone it reads the perpendicular distance.
    /// Zero gives the source's idealised narrow beam, exactly [4.3].
    pub cone_half_angle: f64,
}

impl SonarMount {
    /// A sonar beside the camera looking along the optical axis.
    pub fn along_optical_axis(offset_cam: Vector3<f64>, cone_half_angle: f64) -> Self {
        Self { axis_cam: Vector3::z_axis(), offset_cam, cone_half_angle }
    }

    /// Camera-plane distance from a sonar range and the plane normal in C.
    ///
    /// Tilt correction [4.3] `d_dist = d_meas cos(alpha)`, generalised to a
    /// cone: the nearest echo lies on the cone edge closest to the normal, so
    /// `d_dist = d_meas cos(max(alpha - cone, 0))`. Then move from the sonar to
    /// the camera along n: `d = d_dist + T2^T n` (the corrected [4.4]).
    pub fn camera_distance(&self, range_m: f64, normal: &Unit<Vector3<f64>>) -> Result<f64, CoreError> {
        if !range_m.is_finite() || range_m <= 0.0 {
            return Err(CoreError::BadDistance { distance: range_m });
        }
        let cos_alpha = self.axis_cam.dot(normal).clamp(-1.0, 1.0);
        if cos_alpha <= 0.0 {
            return Err(CoreError::TiltTooLarge { tilt_deg: cos_alpha.acos().to_degrees(), limit_deg: 90.0 });
        }
        let alpha = cos_alpha.acos();
        let d_dist = range_m * (alpha - self.cone_half_angle).max(0.0).cos();
        let d = d_dist + self.offset_cam.dot(normal);
        if d <= 0.0 {
            return Err(CoreError::BadDistance { distance: d });
        }
        Ok(d)
    }

    /// Error budget of the distance [4.5]:
    /// `dd = sqrt((|T2|^2 + d_meas^2) dn^2 + dT2^2 + (dd_meas n_z)^2)`.
    pub fn distance_sigma(
        &self,
        range_m: f64,
        normal: &Unit<Vector3<f64>>,
        sigma_normal: f64,
        sigma_offset: f64,
        sigma_range: f64,
    ) -> f64 {
        let t2 = self.offset_cam.norm_squared();
        ((t2 + range_m * range_m) * sigma_normal * sigma_normal
            + sigma_offset * sigma_offset
            + (sigma_range * normal.z).powi(2))
        .sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn narrow_beam_is_spec_4_3() {
        let s = SonarMount::along_optical_axis(Vector3::zeros(), 0.0);
        let a = 20f64.to_radians();
        let n = Unit::new_normalize(Vector3::new(a.sin(), 0.0, a.cos()));
        let d = s.camera_distance(2.0, &n).unwrap();
        assert!((d - 2.0 * a.cos()).abs() < 1e-12);
    }

    #[test]
    fn cone_reads_perpendicular_inside_cone() {
        let s = SonarMount::along_optical_axis(Vector3::zeros(), 15f64.to_radians());
        let a = 10f64.to_radians();
        let n = Unit::new_normalize(Vector3::new(0.0, a.sin(), a.cos()));
        // Inside the cone the range already is the perpendicular distance.
        assert!((s.camera_distance(1.5, &n).unwrap() - 1.5).abs() < 1e-12);
        // Outside, only the excess tilt counts.
        let b = 25f64.to_radians();
        let n = Unit::new_normalize(Vector3::new(b.sin(), 0.0, b.cos()));
        assert!((s.camera_distance(1.5, &n).unwrap() - 1.5 * 10f64.to_radians().cos()).abs() < 1e-12);
    }

    #[test]
    fn offset_moves_along_normal() {
        // Offset +z (towards the ground): the sonar sits 5 cm lower, the camera 5 cm higher.
        let s = SonarMount::along_optical_axis(Vector3::new(0.03, 0.0, 0.05), 0.0);
        let n = Vector3::z_axis();
        assert!((s.camera_distance(1.0, &n).unwrap() - 1.05).abs() < 1e-12);
        assert!(s.camera_distance(f64::NAN, &n).is_err());
        assert!(s.camera_distance(-1.0, &n).is_err());
    }

    #[test]
    fn plane_validation() {
        assert!(Plane::new(Vector3::zeros(), 1.0).is_err());
        assert!(Plane::new(Vector3::z(), 0.0).is_err());
        assert!(Plane::new(Vector3::z(), f64::INFINITY).is_err());
        let p = Plane::new(Vector3::new(0.0, 0.0, 3.0), 2.0).unwrap();
        assert!((p.normal.norm() - 1.0).abs() < 1e-15);
    }
}
