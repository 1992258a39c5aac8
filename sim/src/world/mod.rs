//! The world state and its kinematic rules: the robot, the objects, grasping and
//! placing, scripted events, the safety filter, ground-truth predicates and rendering.
//!
//! Files: this one holds the state and its frames; [`scene`] sets a scene up,
//! [`contact`] holds the contact and grasp rules, [`events`] the scripted events,
//! [`safety`] the safety filter and lockstep execution, [`truth`] the predicates.
//!
//! Rules (deterministic, no dice): an object rests on the highest support under its
//! footprint centre (a container's floor when the centre is inside its inner footprint,
//! its rim otherwise); a gripper that closes around an object between its pads holds it
//! and carries it rigidly; opening releases it upright onto what is below; a cup that
//! comes to rest over a block that fits inside it covers (and hides) it; nothing goes
//! below the table top.

use gam_core::camera::{CameraModel, Intrinsics};
use gam_core::geometry::{OrientedBox3, Pose};
use gam_core::nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use gam_core::robot::{RobotModel, ARM_DOF, PANDA_READY_Q};
use gam_core::wire::{
    ActionTarget, ErrorCode, ErrorReply, FrameHeader, ObjectKind, ObjectSpec, ObjectTruth, Predicate, RobotState,
    SceneSpec, SimEvent, PROTOCOL_VERSION,
};
use gam_core::wire::{Appearance, Frame};
use rand::seq::SliceRandom;
use rand::SeedableRng;

use crate::render::{Renderer, Solid, SolidGeometry, TableSpec};

mod contact;
mod dynamics;
mod events;
mod safety;
mod scene;
mod truth;

pub use dynamics::WorldKind;
pub use gam_core::wire::instance_ids::{
    FIRST_OBJECT as FIRST_OBJECT_INSTANCE_ID, ROBOT as ROBOT_INSTANCE_ID, TABLE as TABLE_INSTANCE_ID,
};

/// Fingertips reach this far past the TCP along the approach axis (metres).
const FINGERTIP_PAST_TCP_M: f64 = 0.007;
/// Finger pads span this far back from the TCP along the approach axis.
const PAD_BEHIND_TCP_M: f64 = 0.045;
/// Half the finger pad depth (across the closing direction).
const PAD_HALF_DEPTH_M: f64 = 0.01;
/// Minimum overlap of pads and object along the approach axis for a hold.
const MIN_PAD_OVERLAP_M: f64 = 0.008;
/// How fast the gripper opening (the gap between the fingers) changes, closing and opening.
pub const GRIPPER_SPEED_M_S: f64 = 0.2;
/// Wall thickness of bowls, cups and bins.
const BOWL_WALL_M: f64 = 0.006;
const CUP_WALL_M: f64 = 0.004;
const BIN_WALL_M: f64 = 0.008;

/// A request the world cannot carry out; maps to an error reply.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct WorldError {
    pub code: ErrorCode,
    pub message: String,
    pub field: Option<String>,
}

impl WorldError {
    fn new(code: ErrorCode, message: impl Into<String>, field: impl Into<String>) -> Self {
        Self { code, message: message.into(), field: Some(field.into()) }
    }

    pub fn to_reply(&self) -> ErrorReply {
        ErrorReply::new(self.code, self.message.clone(), self.field.clone())
    }
}

/// Static configuration of a world.
#[derive(Debug, Clone)]
pub struct WorldConfig {
    pub robot: RobotModel,
    pub camera: CameraModel,
    pub table: TableSpec,
    /// Simulated seconds per action target.
    pub control_period_s: f64,
    /// A calibration error to simulate: frame headers (and `robot/info`) carry the camera
    /// translated by this much in the base frame, metres, while frames are rendered
    /// from the true camera. Zero: the calibration is right.
    pub camera_offset_m: [f64; 3],
    /// Which rules move the objects.
    pub kind: WorldKind,
}

/// The default calibrated camera: 640x480, 60 degrees horizontal field of view, in front
/// of the robot looking back at the table.
pub fn default_camera() -> CameraModel {
    CameraModel::look_at(
        "front",
        Intrinsics::from_hfov(640, 480, 60f64.to_radians()),
        Point3::new(1.35, 0.0, 0.75),
        Point3::new(0.45, 0.0, 0.0),
    )
}

/// The default table: top at z = 0 in front of the robot base.
pub fn default_table() -> TableSpec {
    TableSpec { x_range_m: [-0.25, 1.0], y_range_m: [-0.7, 0.7], thickness_m: 0.05, instance_id: TABLE_INSTANCE_ID }
}

impl WorldConfig {
    /// The embedded Panda, default camera and table, 10 Hz control.
    pub fn panda() -> Result<Self, gam_core::robot::RobotError> {
        Ok(Self {
            robot: RobotModel::panda()?,
            camera: default_camera(),
            table: default_table(),
            control_period_s: 0.1,
            camera_offset_m: [0.0; 3],
            kind: WorldKind::Kinematic,
        })
    }
}

#[derive(Debug, Clone)]
struct Obj {
    spec: ObjectSpec,
    instance_id: u16,
    /// Pose of the footprint centre at the object's bottom (z up when upright).
    pose: Isometry3<f64>,
    resting_on: Option<usize>,
    covered_by: Option<usize>,
    /// Control periods since the reset in which the robot touched it (physics only).
    robot_contact_periods: u64,
    /// Its centre when the gripper last let go of it.
    released_at: Option<Point3<f64>>,
}

impl Obj {
    fn height(&self) -> f64 {
        self.spec.size_m[2]
    }

    fn radius(&self) -> f64 {
        0.5 * self.spec.size_m[0]
    }

    fn is_round(&self) -> bool {
        !matches!(self.spec.kind, ObjectKind::Block | ObjectKind::Bin)
    }

    /// Whether a base-frame (x, y) lies within the outer footprint (inflated by `margin`).
    fn footprint_contains(&self, xy: [f64; 2], margin: f64) -> bool {
        let local = self.pose.inverse_transform_point(&Point3::new(xy[0], xy[1], self.pose.translation.z));
        if self.is_round() {
            local.x.hypot(local.y) <= self.radius() + margin
        } else {
            local.x.abs() <= 0.5 * self.spec.size_m[0] + margin && local.y.abs() <= 0.5 * self.spec.size_m[1] + margin
        }
    }

    /// Whether (x, y) lies within the inner footprint of a container or cup, leaving
    /// `margin` to the walls.
    fn inner_contains(&self, xy: [f64; 2], margin: f64) -> bool {
        let wall = wall_of(self.spec.kind);
        let local = self.pose.inverse_transform_point(&Point3::new(xy[0], xy[1], self.pose.translation.z));
        if self.is_round() {
            local.x.hypot(local.y) <= self.radius() - wall - margin
        } else {
            local.x.abs() <= 0.5 * self.spec.size_m[0] - wall - margin
                && local.y.abs() <= 0.5 * self.spec.size_m[1] - wall - margin
        }
    }

    /// Its lowest point's height: the footprint's for an upright object, whatever it
    /// touches the table with for one that has tipped over or rolled.
    fn bottom_z(&self) -> f64 {
        self.centre().z - self.half_extent_along(&Vector3::z())
    }

    /// Its centre's x, y: the footprint centre for an upright object.
    fn xy(&self) -> [f64; 2] {
        let c = self.centre();
        [c.x, c.y]
    }

    /// The centre of its shape.
    fn centre(&self) -> Point3<f64> {
        self.pose * Point3::new(0.0, 0.0, 0.5 * self.height())
    }

    /// How far its shape reaches from its centre along the unit direction `dir`.
    fn half_extent_along(&self, dir: &Vector3<f64>) -> f64 {
        let h = Vector3::from(self.spec.size_m) * 0.5;
        let r = self.pose.rotation;
        match self.spec.kind {
            ObjectKind::Ball => self.radius(),
            ObjectKind::Block | ObjectKind::Bin => {
                (0..3).map(|k| h[k] * (r * Vector3::ith(k, 1.0)).dot(dir).abs()).sum()
            }
            // Round kinds: a disc of the radius, extruded along the axis.
            _ => {
                let zc = (r * Vector3::z()).dot(dir).abs();
                self.radius() * (1.0 - zc * zc).max(0.0).sqrt() + h.z * zc
            }
        }
    }

    /// The bounding box in the base frame.
    fn box_base(&self) -> OrientedBox3 {
        let centre = self.pose * Point3::new(0.0, 0.0, 0.5 * self.height());
        OrientedBox3::new(centre.coords, Vector3::from(self.spec.size_m), self.pose.rotation)
    }

    /// The largest radius of the footprint from its centre.
    fn footprint_radius(&self) -> f64 {
        if self.is_round() {
            self.radius()
        } else {
            0.5 * self.spec.size_m[0].hypot(self.spec.size_m[1])
        }
    }

    fn solid(&self) -> Solid {
        let s = self.spec.size_m;
        let centred = self.pose * Translation3::new(0.0, 0.0, 0.5 * s[2]);
        let (geometry, t) = match self.spec.kind {
            ObjectKind::Block => (SolidGeometry::Box { size_m: s }, centred),
            ObjectKind::Cylinder | ObjectKind::Plate => {
                (SolidGeometry::Cylinder { radius_m: 0.5 * s[0], length_m: s[2] }, centred)
            }
            ObjectKind::Ball => (SolidGeometry::Sphere { radius_m: 0.5 * s[0] }, centred),
            ObjectKind::Bowl => {
                (SolidGeometry::Bowl { outer_radius_m: 0.5 * s[0], height_m: s[2], wall_m: BOWL_WALL_M }, self.pose)
            }
            ObjectKind::Cup => {
                (SolidGeometry::Cup { radius_m: 0.5 * s[0], height_m: s[2], wall_m: CUP_WALL_M }, self.pose)
            }
            ObjectKind::Bin => (SolidGeometry::Bin { size_m: s, wall_m: BIN_WALL_M }, self.pose),
        };
        Solid { instance_id: self.instance_id, color_rgb: self.spec.color_rgb, geometry, T_base_solid: t }
    }
}

fn wall_of(kind: ObjectKind) -> f64 {
    match kind {
        ObjectKind::Bowl => BOWL_WALL_M,
        ObjectKind::Cup => CUP_WALL_M,
        ObjectKind::Bin => BIN_WALL_M,
        _ => 0.0,
    }
}

fn yaw_of(rot: &UnitQuaternion<f64>) -> f64 {
    let x = rot * Vector3::x();
    x.y.atan2(x.x)
}

fn upright(xy: [f64; 2], z: f64, yaw_rad: f64) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::new(xy[0], xy[1], z), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad))
}

/// The simulated tabletop.
#[derive(Debug)]
pub struct World {
    config: WorldConfig,
    renderer: Renderer,
    appearance: Appearance,
    camera: CameraModel,
    objects: Vec<Obj>,
    q_rad: [f64; ARM_DOF],
    gripper_width_m: f64,
    held: Option<usize>,
    T_tcp_held: Isometry3<f64>,
    seq: u64,
    time_s: f64,
    frame_seq: u64,
    frame_cache: Option<(u64, Frame)>,
    /// Bumps on every change that affects a rendered frame.
    version: u64,
    /// The rigid-body scene of a physics world (`None` in the kinematic world).
    physics: Option<crate::physics::Physics>,
}

impl World {
    /// An empty world (no objects) at the ready pose.
    pub fn new(config: WorldConfig) -> Self {
        let camera = config.camera.clone();
        let width = config.robot.max_gripper_width_m();
        Self {
            config,
            renderer: Renderer::new(),
            appearance: Appearance::default(),
            camera,
            objects: Vec::new(),
            q_rad: PANDA_READY_Q,
            gripper_width_m: width,
            held: None,
            T_tcp_held: Isometry3::identity(),
            seq: 0,
            time_s: 0.0,
            frame_seq: 0,
            frame_cache: None,
            version: 0,
            physics: None,
        }
    }

    pub fn config(&self) -> &WorldConfig {
        &self.config
    }

    /// The camera frames are rendered from (the true calibration).
    pub fn camera(&self) -> &CameraModel {
        &self.camera
    }

    /// The calibration the world advertises (frame headers, `robot/info`): the true
    /// camera translated by [`WorldConfig::camera_offset_m`].
    pub fn advertised_camera(&self) -> CameraModel {
        let mut c = self.camera.clone();
        for (t, d) in c.T_base_camera.translation_m.iter_mut().zip(self.config.camera_offset_m) {
            *t += d;
        }
        c
    }

    pub fn control_period_s(&self) -> f64 {
        self.config.control_period_s
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    pub fn robot_mut(&mut self) -> &mut RobotModel {
        &mut self.config.robot
    }

    pub fn state(&self) -> RobotState {
        RobotState {
            v: PROTOCOL_VERSION,
            seq: self.seq,
            stamp_s: self.time_s,
            q_rad: self.q_rad,
            gripper_width_m: self.gripper_width_m,
        }
    }

    /// The solids a frame shows: robot links, then objects.
    pub fn solids(&mut self) -> Vec<Solid> {
        let mut shapes = self.config.robot.posed_shapes(&self.q_rad, self.gripper_width_m);
        // The physics world's fingers are where their bodies are.
        for (k, T_base_shape) in self.finger_shape_poses() {
            if let Some(s) = shapes.get_mut(k) {
                s.T_base_shape = T_base_shape;
            }
        }
        let mut out: Vec<Solid> = shapes
            .into_iter()
            .map(|s| Solid {
                instance_id: ROBOT_INSTANCE_ID,
                color_rgb: if s.link.contains("finger") || s.link.contains("hand") {
                    [60, 60, 66]
                } else {
                    [236, 236, 238]
                },
                geometry: match s.shape {
                    gam_core::robot::Shape::Box { size_m } => SolidGeometry::Box { size_m },
                    gam_core::robot::Shape::Cylinder { radius_m, length_m } => {
                        SolidGeometry::Cylinder { radius_m, length_m }
                    }
                    gam_core::robot::Shape::Sphere { radius_m } => SolidGeometry::Sphere { radius_m },
                },
                T_base_solid: s.T_base_shape,
            })
            .collect();
        out.extend(self.objects.iter().map(Obj::solid));
        out
    }

    /// The current camera frame (rendered on demand, cached until the world changes).
    pub fn frame(&mut self) -> Frame {
        if let Some((v, f)) = &self.frame_cache {
            if *v == self.version {
                return f.clone();
            }
        }
        let frame = self.render_now();
        self.frame_cache = Some((self.version, frame.clone()));
        frame
    }

    /// [`World::frame`], encoded ([`Frame::encode_with`]) straight from the cache, without
    /// copying the frame first.
    pub fn frame_encoded(&mut self, with_instance: bool) -> Vec<u8> {
        if let Some((v, f)) = &self.frame_cache {
            if *v == self.version {
                return f.encode_with(with_instance);
            }
        }
        let frame = self.render_now();
        let bytes = frame.encode_with(with_instance);
        self.frame_cache = Some((self.version, frame));
        bytes
    }

    /// Renders the current state now, bypassing the cache (benchmarks).
    pub fn render_now(&mut self) -> Frame {
        let solids = self.solids();
        let out = self.renderer.render(&self.camera, &self.config.table, &solids, &self.appearance);
        self.frame_seq += 1;
        let advertised = self.advertised_camera();
        Frame {
            header: FrameHeader {
                v: PROTOCOL_VERSION,
                camera: self.camera.name.clone(),
                seq: self.frame_seq,
                stamp_s: self.time_s,
                intrinsics: advertised.intrinsics,
                T_base_camera: advertised.T_base_camera,
            },
            rgb: out.rgb,
            depth: out.depth,
            instance: Some(out.instance),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests;

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod physics_tests;
