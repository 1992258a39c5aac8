//! The pinhole camera model (OpenCV convention: camera x right, y down, z forward; the
//! centre of the top-left pixel at (0, 0)) and its extrinsics `T_base_camera`.

use k::nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::{PixelPoint, Pose};

/// Pinhole intrinsics in pixels, and the image size they belong to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub width_px: u32,
    pub height_px: u32,
}

impl Intrinsics {
    /// Intrinsics for a horizontal field of view, principal point at the image centre.
    pub fn from_hfov(width_px: u32, height_px: u32, hfov_rad: f64) -> Self {
        let f = 0.5 * f64::from(width_px) / (0.5 * hfov_rad).tan();
        Self {
            fx_px: f,
            fy_px: f,
            cx_px: 0.5 * f64::from(width_px) - 0.5,
            cy_px: 0.5 * f64::from(height_px) - 0.5,
            width_px,
            height_px,
        }
    }

    /// Pixel of a point in camera coordinates, `None` behind the camera.
    #[inline]
    pub fn project(&self, p_camera: &Point3<f64>) -> Option<PixelPoint> {
        if p_camera.z <= 1e-9 {
            return None;
        }
        Some(PixelPoint::new(
            self.fx_px * p_camera.x / p_camera.z + self.cx_px,
            self.fy_px * p_camera.y / p_camera.z + self.cy_px,
        ))
    }

    /// The camera-frame point at pixel `p` whose depth (z) is `depth_m`.
    #[inline]
    pub fn backproject(&self, p: PixelPoint, depth_m: f64) -> Point3<f64> {
        Point3::new((p.x_px - self.cx_px) / self.fx_px * depth_m, (p.y_px - self.cy_px) / self.fy_px * depth_m, depth_m)
    }

    /// The unit-z ray direction through pixel `p` (z component 1).
    #[inline]
    pub fn ray(&self, p: PixelPoint) -> Vector3<f64> {
        Vector3::new((p.x_px - self.cx_px) / self.fx_px, (p.y_px - self.cy_px) / self.fy_px, 1.0)
    }

    pub fn is_valid(&self) -> bool {
        [self.fx_px, self.fy_px, self.cx_px, self.cy_px].iter().all(|v| v.is_finite())
            && self.fx_px > 0.0
            && self.fy_px > 0.0
            && self.width_px > 0
            && self.height_px > 0
    }
}

/// A calibrated camera: intrinsics and the camera-to-base transform.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraModel {
    pub name: String,
    pub intrinsics: Intrinsics,
    #[serde(rename = "T_base_camera")]
    pub T_base_camera: Pose,
}

impl CameraModel {
    /// A camera at `eye_base` looking at `target_base`, with base +z as "up" in the image.
    pub fn look_at(name: &str, intrinsics: Intrinsics, eye_base: Point3<f64>, target_base: Point3<f64>) -> Self {
        let z = (target_base - eye_base).normalize();
        let up = Vector3::z();
        let x = z.cross(&up);
        let x = if x.norm() < 1e-9 { Vector3::x() } else { x.normalize() };
        let y = z.cross(&x);
        let rot = k::nalgebra::Rotation3::from_matrix_unchecked(k::nalgebra::Matrix3::from_columns(&[x, y, z]));
        let iso = Isometry3::from_parts(
            k::nalgebra::Translation3::from(eye_base.coords),
            k::nalgebra::UnitQuaternion::from_rotation_matrix(&rot),
        );
        Self { name: name.to_owned(), intrinsics, T_base_camera: Pose::from_isometry(&iso) }
    }

    pub fn T_base_camera(&self) -> Isometry3<f64> {
        self.T_base_camera.to_isometry()
    }

    /// Pixel and depth (camera z, metres) of a point in the base frame.
    pub fn project_base(&self, p_base: &Point3<f64>) -> Option<(PixelPoint, f64)> {
        let p_camera = self.T_base_camera().inverse_transform_point(p_base);
        self.intrinsics.project(&p_camera).map(|px| (px, p_camera.z))
    }

    /// The base-frame point at pixel `p` with depth `depth_m`.
    pub fn backproject_base(&self, p: PixelPoint, depth_m: f64) -> Point3<f64> {
        self.T_base_camera() * self.intrinsics.backproject(p, depth_m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_backproject_inverse() {
        let cam = CameraModel::look_at(
            "front",
            Intrinsics::from_hfov(640, 480, 60f64.to_radians()),
            Point3::new(1.3, 0.0, 0.8),
            Point3::new(0.45, 0.0, 0.0),
        );
        for p in [Point3::new(0.4, 0.1, 0.02), Point3::new(0.6, -0.25, 0.1), Point3::new(0.3, 0.3, 0.0)] {
            let (px, d) = cam.project_base(&p).unwrap();
            assert!(px.is_inside(640, 480), "{px:?}");
            let back = cam.backproject_base(px, d);
            assert!((back - p).norm() < 1e-9);
        }
        // The look-at target sits at the principal point.
        let (px, _) = cam.project_base(&Point3::new(0.45, 0.0, 0.0)).unwrap();
        assert!((px.x_px - cam.intrinsics.cx_px).abs() < 1e-9 && (px.y_px - cam.intrinsics.cy_px).abs() < 1e-9);
        // A point behind the camera does not project.
        assert!(cam.project_base(&Point3::new(2.5, 0.0, 1.5)).is_none());
        // Base +z is up in the image (smaller row).
        let (lo, _) = cam.project_base(&Point3::new(0.45, 0.0, 0.0)).unwrap();
        let (hi, _) = cam.project_base(&Point3::new(0.45, 0.0, 0.2)).unwrap();
        assert!(hi.y_px < lo.y_px);
    }
}
