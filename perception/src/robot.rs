//! Robot self-filtering: which pixels of a frame may show the robot, from its joint state
//! and the camera calibration alone: the robot's URDF primitives posed by forward
//! kinematics, inflated by a margin (the dilation, about two pixels), and ray-cast at
//! every pixel centre, which gives per pixel the depth at which the robot would be seen.
//!
//! A pixel counts as the robot's when a ray through it hits the inflated robot and its
//! measured depth is not clearly in front of that hit (so an object between the camera
//! and a link keeps its pixels), or when its depth is invalid.

use gam_core::camera::{CameraModel, Intrinsics};
use gam_core::nalgebra::{Isometry3, Point3, Vector3};
use gam_core::robot::{RobotModel, Shape, ARM_DOF};

/// Metres by which every robot primitive is inflated before projection: about two pixels
/// at the default camera's working distance (1.2 m, 554 px focal length).
pub const DEFAULT_ROBOT_MARGIN_M: f64 = 0.005;

/// A measured depth this far (metres) in front of the inflated robot is not the robot.
const IN_FRONT_TOL_M: f32 = 0.01;

/// The robot's pixels in one frame.
#[derive(Clone, PartialEq)]
pub struct RobotMask {
    width_px: u32,
    height_px: u32,
    /// Per pixel, row-major: the camera depth (metres) where its ray enters the inflated
    /// robot; `INFINITY` where it misses.
    near_depth_m: Vec<f32>,
    /// Pixels whose ray hits the (inflated) robot.
    covered_px: usize,
}

impl std::fmt::Debug for RobotMask {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RobotMask")
            .field("width_px", &self.width_px)
            .field("height_px", &self.height_px)
            .field("covered_px", &self.covered_px)
            .finish()
    }
}

impl RobotMask {
    /// A mask that covers nothing.
    pub fn empty(width_px: u32, height_px: u32) -> Self {
        let n = width_px as usize * height_px as usize;
        Self { width_px, height_px, near_depth_m: vec![f32::INFINITY; n], covered_px: 0 }
    }

    pub fn width_px(&self) -> u32 {
        self.width_px
    }

    pub fn height_px(&self) -> u32 {
        self.height_px
    }

    /// Pixels whose ray hits the (inflated) robot.
    pub fn covered_px(&self) -> usize {
        self.covered_px
    }

    /// The camera depth (metres) where the ray through pixel `index` (row-major) enters
    /// the inflated robot; `None` where it misses (or `index` is outside the image).
    pub fn near_depth_m(&self, index: usize) -> Option<f32> {
        self.near_depth_m.get(index).copied().filter(|d| d.is_finite())
    }

    /// Whether the ray through pixel `index` (row-major) hits the inflated robot.
    pub fn covers(&self, index: usize) -> bool {
        self.near_depth_m.get(index).is_some_and(|d| d.is_finite())
    }

    /// Whether pixel `index`, whose measured camera depth is `depth_m` (NaN = invalid),
    /// may show the robot: its ray hits the inflated robot and the depth is not clearly in
    /// front of the hit.
    pub fn is_robot(&self, index: usize, depth_m: f32) -> bool {
        match self.near_depth_m.get(index) {
            Some(near) if near.is_finite() => !depth_m.is_finite() || depth_m >= near - IN_FRONT_TOL_M,
            _ => false,
        }
    }
}

/// What the skill knows of the robot for one frame: the self-filter mask, the TCP and
/// the gripper opening.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotView {
    pub mask: RobotMask,
    /// The TCP (between the finger pads) in the base frame, metres.
    pub tcp_base_m: [f64; 3],
    /// Gripper opening, metres.
    pub gripper_width_m: f64,
    /// The gripper's widest opening, metres.
    pub max_gripper_width_m: f64,
}

impl RobotView {
    /// Poses `robot` at `q_rad` / `gripper_width_m` and projects it with `camera`; see
    /// [`robot_mask`] for `margin_m`.
    pub fn compute(
        robot: &mut RobotModel,
        camera: &CameraModel,
        q_rad: &[f64; ARM_DOF],
        gripper_width_m: f64,
        margin_m: f64,
    ) -> Self {
        let mask = robot_mask(robot, camera, q_rad, gripper_width_m, margin_m);
        let tcp = robot.tcp_pose(q_rad).translation.vector;
        Self {
            mask,
            tcp_base_m: [tcp.x, tcp.y, tcp.z],
            gripper_width_m,
            max_gripper_width_m: robot.max_gripper_width_m(),
        }
    }

    /// Whether the gripper is closed on something (narrower than open, wider than empty).
    pub fn is_holding(&self) -> bool {
        self.gripper_width_m > 0.002 && self.gripper_width_m < self.max_gripper_width_m - 0.004
    }

    /// The TCP as a point.
    pub fn tcp(&self) -> Point3<f64> {
        Point3::from(self.tcp_base_m)
    }
}

/// The robot's pixels seen by `camera` at `q_rad` / `gripper_width_m`: every URDF
/// primitive inflated by `margin_m` (use [`DEFAULT_ROBOT_MARGIN_M`], about two pixels)
/// and ray-cast at every pixel centre of its projected bounds; a pixel keeps the nearest
/// hit's camera depth. An empty mask for invalid intrinsics or joint values.
pub fn robot_mask(
    robot: &mut RobotModel,
    camera: &CameraModel,
    q_rad: &[f64; ARM_DOF],
    gripper_width_m: f64,
    margin_m: f64,
) -> RobotMask {
    let intr = &camera.intrinsics;
    let (w, h) = (intr.width_px, intr.height_px);
    if !intr.is_valid() || q_rad.iter().any(|q| !q.is_finite()) || !gripper_width_m.is_finite() {
        return RobotMask::empty(w, h);
    }
    let m = if margin_m.is_finite() { margin_m.max(0.0) } else { 0.0 };
    let T_camera_base = camera.T_base_camera().inverse();
    let mut near = vec![f32::INFINITY; w as usize * h as usize];
    for s in robot.posed_shapes(q_rad, gripper_width_m) {
        let shape = match s.shape {
            Shape::Box { size_m } => Shape::Box { size_m: size_m.map(|v| v + 2.0 * m) },
            Shape::Cylinder { radius_m, length_m } => {
                Shape::Cylinder { radius_m: radius_m + m, length_m: length_m + 2.0 * m }
            }
            Shape::Sphere { radius_m } => Shape::Sphere { radius_m: radius_m + m },
        };
        cast_shape(intr, &(T_camera_base * s.T_base_shape), &shape, &mut near);
    }
    let covered_px = near.iter().filter(|d| d.is_finite()).count();
    RobotMask { width_px: w, height_px: h, near_depth_m: near, covered_px }
}

/// Camera depth (metres) in front of which robot geometry is not cast.
const NEAR_PLANE_M: f64 = 0.01;

/// Half extents of a shape's bounding box in its own frame.
fn half_extents(shape: &Shape) -> [f64; 3] {
    match *shape {
        Shape::Box { size_m } => size_m.map(|v| 0.5 * v),
        Shape::Cylinder { radius_m, length_m } => [radius_m, radius_m, 0.5 * length_m],
        Shape::Sphere { radius_m } => [radius_m; 3],
    }
}

/// Ray-casts one shape (posed in the camera frame) at the pixel centres of its projected
/// bounding box, keeping the nearest camera depth per pixel in `near`.
fn cast_shape(intr: &Intrinsics, T_camera_shape: &Isometry3<f64>, shape: &Shape, near: &mut [f32]) {
    let (w, h) = (intr.width_px as usize, intr.height_px as usize);
    let he = half_extents(shape);
    // Pixel bounds of the bounding box's corners (the whole image if one is behind).
    let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
    let mut behind = false;
    for k in 0..8usize {
        let c = Point3::new(
            if k & 1 == 0 { -he[0] } else { he[0] },
            if k & 2 == 0 { -he[1] } else { he[1] },
            if k & 4 == 0 { -he[2] } else { he[2] },
        );
        let p = T_camera_shape * c;
        if p.z <= NEAR_PLANE_M {
            behind = true;
            break;
        }
        let (u, v) = (intr.fx_px * p.x / p.z + intr.cx_px, intr.fy_px * p.y / p.z + intr.cy_px);
        x0 = x0.min(u);
        x1 = x1.max(u);
        y0 = y0.min(v);
        y1 = y1.max(v);
    }
    let (c0, c1, r0, r1) = if behind {
        (0, w - 1, 0, h - 1)
    } else {
        let lo = |v: f64| v.floor().max(0.0);
        if x1 < 0.0 || y1 < 0.0 || x0 > (w - 1) as f64 || y0 > (h - 1) as f64 {
            return;
        }
        (lo(x0) as usize, (x1.ceil() as usize).min(w - 1), lo(y0) as usize, (y1.ceil() as usize).min(h - 1))
    };
    // Rays in the shape frame: origin o, direction r (u, v, 1) with t = camera depth.
    let T_shape_camera = T_camera_shape.inverse();
    let o = T_shape_camera.translation.vector;
    let rot = T_shape_camera.rotation.to_rotation_matrix().into_inner();
    let (cx, cy, fx, fy) = (intr.cx_px, intr.cy_px, intr.fx_px, intr.fy_px);
    for row in r0..=r1 {
        let v = (row as f64 - cy) / fy;
        for col in c0..=c1 {
            let u = (col as f64 - cx) / fx;
            let d = rot * Vector3::new(u, v, 1.0);
            if let Some(t) = hit(shape, &o, &d, &he) {
                let slot = &mut near[row * w + col];
                *slot = slot.min(t as f32);
            }
        }
    }
}

/// The interval `[t0, t1]` of the ray `o + t d` inside the slab `|x_a| <= h` (all of it
/// when the ray is parallel and inside), `None` when it misses.
fn slab(o: f64, d: f64, h: f64) -> Option<(f64, f64)> {
    if d.abs() < 1e-12 {
        return (o.abs() <= h).then_some((f64::NEG_INFINITY, f64::INFINITY));
    }
    let (a, b) = ((-h - o) / d, (h - o) / d);
    Some((a.min(b), a.max(b)))
}

/// The interval of the ray inside `a t^2 + b t + c <= 0` (a >= 0).
fn quadric(a: f64, b: f64, c: f64) -> Option<(f64, f64)> {
    if a < 1e-15 {
        return (c <= 0.0).then_some((f64::NEG_INFINITY, f64::INFINITY));
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    Some(((-b - s) / (2.0 * a), (-b + s) / (2.0 * a)))
}

/// The camera depth where the ray first enters the shape (at least the near plane), if
/// it does in front of the camera.
fn hit(shape: &Shape, o: &Vector3<f64>, d: &Vector3<f64>, he: &[f64; 3]) -> Option<f64> {
    let (t0, t1) = match *shape {
        Shape::Box { .. } => {
            let (a0, a1) = slab(o.x, d.x, he[0])?;
            let (b0, b1) = slab(o.y, d.y, he[1])?;
            let (c0, c1) = slab(o.z, d.z, he[2])?;
            (a0.max(b0).max(c0), a1.min(b1).min(c1))
        }
        Shape::Cylinder { radius_m, .. } => {
            let (a0, a1) = quadric(
                d.x * d.x + d.y * d.y,
                2.0 * (o.x * d.x + o.y * d.y),
                o.x * o.x + o.y * o.y - radius_m * radius_m,
            )?;
            let (c0, c1) = slab(o.z, d.z, he[2])?;
            (a0.max(c0), a1.min(c1))
        }
        Shape::Sphere { radius_m } => {
            quadric(d.norm_squared(), 2.0 * o.dot(d), o.norm_squared() - radius_m * radius_m)?
        }
    };
    (t1 >= t0 && t1 >= NEAR_PLANE_M).then(|| t0.max(NEAR_PLANE_M))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use crate::test_scenes::*;
    use gam_core::wire::instance_ids::{FIRST_OBJECT, ROBOT};
    use gam_core::wire::Appearance;

    /// (robot pixels the mask misses, object pixels the mask takes, robot pixels, object pixels).
    fn compare(w: &gam_sim::world::World, f: &gam_core::wire::Frame) -> (usize, usize, usize, usize) {
        let view = robot_view(w, f);
        let inst = f.instance.as_ref().unwrap();
        let (mut missed, mut taken, mut robot, mut objects) = (0, 0, 0, 0);
        for (i, &id) in inst.data.iter().enumerate() {
            let is = view.mask.is_robot(i, f.depth.data[i]);
            if id == ROBOT {
                robot += 1;
                missed += usize::from(!is);
            } else if id >= FIRST_OBJECT {
                objects += 1;
                taken += usize::from(is);
            }
        }
        (missed, taken, robot, objects)
    }

    #[test]
    fn robot_mask_covers_the_robot_and_spares_what_it_holds() {
        let mut w = world(&scene(
            vec![
                block("red", RED, [0.45, 0.1], 0.3),
                obj("cup", gam_core::wire::ObjectKind::Cup, WHITE, [0.07, 0.07, 0.07], [0.4, -0.2], 0.0),
            ],
            Appearance::default(),
        ));
        let f = w.render_now();
        let (missed, taken, robot, _) = compare(&w, &f);
        eprintln!("ready: missed {missed} of {robot} robot pixels, took {taken} object pixels");
        assert!(robot > 3000 && missed == 0 && taken == 0);
        for id in ["red", "cup"] {
            let chunks = pick_place_chunks(&w, id, [0.5, 0.0], 0.0, 2);
            let mut w2 = world(&scene(
                vec![
                    block("red", RED, [0.45, 0.1], 0.3),
                    obj("cup", gam_core::wire::ObjectKind::Cup, WHITE, [0.07, 0.07, 0.07], [0.4, -0.2], 0.0),
                ],
                Appearance::default(),
            ));
            for (k, c) in chunks.iter().enumerate() {
                w2.execute(c).unwrap();
                let f = w2.render_now();
                let (missed, taken, robot, objects) = compare(&w2, &f);
                eprintln!(
                    "{id} chunk {k}: missed {missed} of {robot} robot pixels, took {taken} of {objects} object pixels"
                );
                assert_eq!(missed, 0, "{id} chunk {k}");
                // Only the margin around the fingers takes object pixels.
                assert!(taken * 6 < objects, "{id} chunk {k}: took {taken} of {objects} object pixels");
            }
        }
    }
}
