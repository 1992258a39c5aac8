//! Geometry: pixel points, axis-aligned 2D boxes, oriented metric 3D boxes and poses.
//!
//! Wire types hold plain arrays (`[f64; 3]`, quaternions as `wxyz`) so that any language
//! reads them; conversions to nalgebra are methods.

use k::nalgebra::{Isometry3, Matrix3, Point3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A point in pixels of an image (OpenCV convention: the centre of the top-left pixel is
/// (0, 0), x to the right, y down).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PixelPoint {
    pub x_px: f64,
    pub y_px: f64,
}

impl PixelPoint {
    pub fn new(x_px: f64, y_px: f64) -> Self {
        Self { x_px, y_px }
    }

    /// Whether the point is finite and lies on an image of `width_px` x `height_px`
    /// (inside the outer edges of the border pixels).
    pub fn is_inside(&self, width_px: u32, height_px: u32) -> bool {
        self.x_px.is_finite()
            && self.y_px.is_finite()
            && self.x_px >= -0.5
            && self.y_px >= -0.5
            && self.x_px < f64::from(width_px) - 0.5
            && self.y_px < f64::from(height_px) - 0.5
    }

    /// The integer pixel (column, row) that contains the point, if it is on the image.
    pub fn pixel(&self, width_px: u32, height_px: u32) -> Option<(u32, u32)> {
        if !self.is_inside(width_px, height_px) {
            return None;
        }
        // Provable invariant: is_inside bounds both coordinates to [-0.5, dim - 0.5).
        let col = (self.x_px + 0.5).floor() as u32;
        let row = (self.y_px + 0.5).floor() as u32;
        Some((col.min(width_px - 1), row.min(height_px - 1)))
    }
}

/// An axis-aligned box in pixels, `[x0, y0, x1, y1]` with `x0 <= x1`, `y0 <= y1`
/// (continuous coordinates: a box around pixels 10..=19 spans 9.5..19.5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Box2 {
    pub x0_px: f64,
    pub y0_px: f64,
    pub x1_px: f64,
    pub y1_px: f64,
}

impl Box2 {
    pub fn new(x0_px: f64, y0_px: f64, x1_px: f64, y1_px: f64) -> Self {
        Self { x0_px, y0_px, x1_px, y1_px }
    }

    /// The smallest box that holds all the points; `None` for no points.
    pub fn around(points: impl IntoIterator<Item = PixelPoint>) -> Option<Self> {
        let mut it = points.into_iter();
        let first = it.next()?;
        let mut b = Box2::new(first.x_px, first.y_px, first.x_px, first.y_px);
        for p in it {
            b.x0_px = b.x0_px.min(p.x_px);
            b.y0_px = b.y0_px.min(p.y_px);
            b.x1_px = b.x1_px.max(p.x_px);
            b.y1_px = b.y1_px.max(p.y_px);
        }
        Some(b)
    }

    pub fn is_valid(&self) -> bool {
        [self.x0_px, self.y0_px, self.x1_px, self.y1_px].iter().all(|v| v.is_finite())
            && self.x0_px <= self.x1_px
            && self.y0_px <= self.y1_px
    }

    pub fn width_px(&self) -> f64 {
        (self.x1_px - self.x0_px).max(0.0)
    }

    pub fn height_px(&self) -> f64 {
        (self.y1_px - self.y0_px).max(0.0)
    }

    pub fn area_px2(&self) -> f64 {
        self.width_px() * self.height_px()
    }

    pub fn center(&self) -> PixelPoint {
        PixelPoint::new(0.5 * (self.x0_px + self.x1_px), 0.5 * (self.y0_px + self.y1_px))
    }

    pub fn contains(&self, p: PixelPoint) -> bool {
        p.x_px >= self.x0_px && p.x_px <= self.x1_px && p.y_px >= self.y0_px && p.y_px <= self.y1_px
    }

    /// The overlap of two boxes, `None` when they do not overlap.
    pub fn intersection(&self, other: &Box2) -> Option<Box2> {
        let b = Box2::new(
            self.x0_px.max(other.x0_px),
            self.y0_px.max(other.y0_px),
            self.x1_px.min(other.x1_px),
            self.y1_px.min(other.y1_px),
        );
        (b.x0_px < b.x1_px && b.y0_px < b.y1_px).then_some(b)
    }

    pub fn iou(&self, other: &Box2) -> f64 {
        let inter = self.intersection(other).map_or(0.0, |b| b.area_px2());
        let union = self.area_px2() + other.area_px2() - inter;
        if union > 0.0 {
            inter / union
        } else {
            0.0
        }
    }

    /// `[x0/W, y0/H, x1/W, y1/H]`, the image-size-free form of the box.
    pub fn normalized(&self, width_px: u32, height_px: u32) -> [f64; 4] {
        let w = f64::from(width_px);
        let h = f64::from(height_px);
        [self.x0_px / w, self.y0_px / h, self.x1_px / w, self.y1_px / h]
    }

    pub fn to_xyxy(&self) -> [f64; 4] {
        [self.x0_px, self.y0_px, self.x1_px, self.y1_px]
    }
}

/// A rigid transform, translation in metres and rotation as a unit quaternion `wxyz`.
/// Named by the frames it maps: `T_base_camera` maps camera coordinates to base.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub translation_m: [f64; 3],
    pub rotation_wxyz: [f64; 4],
}

impl Default for Pose {
    fn default() -> Self {
        Self::identity()
    }
}

impl Pose {
    pub fn identity() -> Self {
        Self { translation_m: [0.0; 3], rotation_wxyz: [1.0, 0.0, 0.0, 0.0] }
    }

    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        let t = iso.translation.vector;
        let q = iso.rotation.quaternion();
        Self { translation_m: [t.x, t.y, t.z], rotation_wxyz: [q.w, q.i, q.j, q.k] }
    }

    /// The nalgebra form; the quaternion is normalized on the way.
    pub fn to_isometry(&self) -> Isometry3<f64> {
        let [w, i, j, k] = self.rotation_wxyz;
        let t = self.translation_m;
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k)),
        )
    }

    pub fn from_xyz_rpy(xyz: [f64; 3], rpy: [f64; 3]) -> Self {
        Self::from_isometry(&Isometry3::from_parts(
            Translation3::new(xyz[0], xyz[1], xyz[2]),
            UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
        ))
    }

    pub fn is_finite(&self) -> bool {
        self.translation_m.iter().chain(self.rotation_wxyz.iter()).all(|v| v.is_finite())
            && self.rotation_wxyz.iter().map(|v| v * v).sum::<f64>() > 1e-12
    }
}

/// An oriented, metric 3D box: centre, full side lengths (extents) along its own x, y,
/// z axes, and the rotation of those axes in the frame the box is expressed in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox3 {
    pub center_m: [f64; 3],
    pub extents_m: [f64; 3],
    pub rotation_wxyz: [f64; 4],
}

impl OrientedBox3 {
    pub fn new(center: Vector3<f64>, extents: Vector3<f64>, rotation: UnitQuaternion<f64>) -> Self {
        let q = rotation.quaternion();
        Self {
            center_m: [center.x, center.y, center.z],
            extents_m: [extents.x, extents.y, extents.z],
            rotation_wxyz: [q.w, q.i, q.j, q.k],
        }
    }

    pub fn center(&self) -> Vector3<f64> {
        Vector3::from(self.center_m)
    }

    pub fn extents(&self) -> Vector3<f64> {
        Vector3::from(self.extents_m)
    }

    pub fn rotation(&self) -> UnitQuaternion<f64> {
        let [w, i, j, k] = self.rotation_wxyz;
        UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, k))
    }

    /// The pose of the box frame (centre, axes) in the frame the box is expressed in.
    pub fn pose(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.center()), self.rotation())
    }

    /// The box with every extent grown by `margin_m` on each side.
    pub fn inflated(&self, margin_m: f64) -> Self {
        let mut b = *self;
        for e in &mut b.extents_m {
            *e += 2.0 * margin_m;
        }
        b
    }

    /// Whether a point (same frame as the box) lies inside it, faces included.
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        let local = self.pose().inverse_transform_point(p);
        let h = self.extents() * 0.5;
        local.x.abs() <= h.x && local.y.abs() <= h.y && local.z.abs() <= h.z
    }

    /// The eight corners, in the box's frame of expression.
    pub fn corners(&self) -> [Point3<f64>; 8] {
        let h = self.extents() * 0.5;
        let pose = self.pose();
        let mut out = [Point3::origin(); 8];
        for (i, c) in out.iter_mut().enumerate() {
            let sx = if i & 1 == 0 { -1.0 } else { 1.0 };
            let sy = if i & 2 == 0 { -1.0 } else { 1.0 };
            let sz = if i & 4 == 0 { -1.0 } else { 1.0 };
            *c = pose * Point3::new(sx * h.x, sy * h.y, sz * h.z);
        }
        out
    }

    /// The box expressed in another frame: `T_new_old * self`.
    pub fn transformed(&self, t_new_old: &Isometry3<f64>) -> Self {
        let pose = t_new_old * self.pose();
        OrientedBox3::new(pose.translation.vector, self.extents(), pose.rotation)
    }

    /// The 6D rotation representation (Zhou et al. 2019): the first two columns of the
    /// rotation matrix, `[r00, r10, r20, r01, r11, r21]`.
    pub fn rotation_6d(&self) -> [f64; 6] {
        rotation_to_6d(&self.rotation())
    }
}

/// The first two columns of the rotation matrix, column-major: `[r00, r10, r20, r01, r11, r21]`.
pub fn rotation_to_6d(q: &UnitQuaternion<f64>) -> [f64; 6] {
    let m = q.to_rotation_matrix();
    let m = m.matrix();
    [m[(0, 0)], m[(1, 0)], m[(2, 0)], m[(0, 1)], m[(1, 1)], m[(2, 1)]]
}

/// The rotation of a 6D representation, by Gram-Schmidt on its two columns.
/// `None` when the columns are degenerate (zero or parallel) or not finite.
pub fn rotation_from_6d(r: &[f64; 6]) -> Option<UnitQuaternion<f64>> {
    if r.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let a1 = Vector3::new(r[0], r[1], r[2]);
    let a2 = Vector3::new(r[3], r[4], r[5]);
    let n1 = a1.norm();
    if n1 < 1e-9 {
        return None;
    }
    let b1 = a1 / n1;
    let u2 = a2 - b1 * b1.dot(&a2);
    let n2 = u2.norm();
    if n2 < 1e-9 {
        return None;
    }
    let b2 = u2 / n2;
    let b3 = b1.cross(&b2);
    let m = Matrix3::from_columns(&[b1, b2, b3]);
    Some(UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn six_d_round_trip() {
        for (r, p, y) in [(0.1, -0.4, 2.0), (3.0, 0.2, -1.0), (0.0, 0.0, 0.0), (-1.5, 1.4, 0.3)] {
            let q = UnitQuaternion::from_euler_angles(r, p, y);
            let back = rotation_from_6d(&rotation_to_6d(&q)).unwrap();
            assert!(q.angle_to(&back) < 1e-9, "{r} {p} {y}");
        }
        assert!(rotation_from_6d(&[1.0, 0.0, 0.0, 2.0, 0.0, 0.0]).is_none());
        assert!(rotation_from_6d(&[f64::NAN, 0.0, 0.0, 0.0, 1.0, 0.0]).is_none());
    }

    #[test]
    fn pose_round_trip_and_box_contains() {
        let p = Pose::from_xyz_rpy([0.4, -0.1, 0.2], [0.3, 0.0, 1.2]);
        let iso = p.to_isometry();
        let back = Pose::from_isometry(&iso);
        for (a, b) in p.translation_m.iter().zip(back.translation_m.iter()) {
            assert!((a - b).abs() < 1e-12);
        }
        let b = OrientedBox3::new(
            Vector3::new(0.5, 0.0, 0.1),
            Vector3::new(0.1, 0.05, 0.02),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2),
        );
        // Rotated 90 degrees about z: the long side now lies along base y.
        assert!(b.contains(&Point3::new(0.5, 0.045, 0.1)));
        assert!(!b.contains(&Point3::new(0.545, 0.0, 0.1)));
        for c in b.corners() {
            assert!(b.inflated(1e-9).contains(&c));
        }
    }

    #[test]
    fn box2_ops() {
        let a = Box2::new(0.0, 0.0, 10.0, 10.0);
        let b = Box2::new(5.0, 5.0, 15.0, 15.0);
        assert_eq!(a.intersection(&b).unwrap().area_px2(), 25.0);
        assert!((a.iou(&b) - 25.0 / 175.0).abs() < 1e-12);
        assert!(!Box2::new(1.0, 0.0, 0.0, 1.0).is_valid());
        assert_eq!(PixelPoint::new(639.4, 0.0).pixel(640, 480), Some((639, 0)));
        assert_eq!(PixelPoint::new(639.6, 0.0).pixel(640, 480), None);
    }
}
