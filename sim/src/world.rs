//! The world state and its kinematic rules: the robot, the objects, grasping and
//! placing, scripted events, the safety filter, ground-truth predicates and rendering.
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
/// Gripper opening and closing speed (width), m/s.
const GRIPPER_SPEED_M_S: f64 = 0.2;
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

    fn bottom_z(&self) -> f64 {
        self.pose.translation.z
    }

    fn xy(&self) -> [f64; 2] {
        [self.pose.translation.x, self.pose.translation.y]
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
        }
    }

    pub fn config(&self) -> &WorldConfig {
        &self.config
    }

    pub fn camera(&self) -> &CameraModel {
        &self.camera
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

    /// Builds the scene of a reset. Nothing changes when the scene is invalid.
    pub fn reset(&mut self, scene: &SceneSpec, _seed: u64) -> Result<(), WorldError> {
        let field = |i: usize, f: &str| format!("scene.objects[{i}].{f}");
        let table = &self.config.table;
        let mut objects: Vec<Obj> = Vec::with_capacity(scene.objects.len());
        for (i, spec) in scene.objects.iter().enumerate() {
            if spec.id.is_empty() {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    format!("object {i} has an empty id"),
                    field(i, "id"),
                ));
            }
            if let Some(j) = objects.iter().position(|o| o.spec.id == spec.id) {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    format!("object id `{}` is used by objects {j} and {i}", spec.id),
                    field(i, "id"),
                ));
            }
            if let Some(k) = spec.size_m.iter().position(|s| !s.is_finite() || *s <= 0.0 || *s > 1.0) {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    format!("object `{}`: size {} m must be in (0, 1]", spec.id, spec.size_m[k]),
                    format!("scene.objects[{i}].size_m[{k}]"),
                ));
            }
            let [x, y] = spec.position_m;
            let on_table = x.is_finite()
                && y.is_finite()
                && x >= table.x_range_m[0]
                && x <= table.x_range_m[1]
                && y >= table.y_range_m[0]
                && y <= table.y_range_m[1];
            if !on_table {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    format!(
                        "object `{}`: position ({x}, {y}) is off the table (x in {:?}, y in {:?})",
                        spec.id, table.x_range_m, table.y_range_m
                    ),
                    field(i, "position_m"),
                ));
            }
            if !spec.yaw_rad.is_finite() {
                return Err(WorldError::new(ErrorCode::BadRequest, "yaw is not finite", field(i, "yaw_rad")));
            }
            let id = u16::try_from(i)
                .ok()
                .and_then(|i| FIRST_OBJECT_INSTANCE_ID.checked_add(i))
                .ok_or_else(|| WorldError::new(ErrorCode::BadRequest, "too many objects", "scene.objects"))?;
            objects.push(Obj {
                spec: spec.clone(),
                instance_id: id,
                pose: upright(spec.position_m, 0.0, spec.yaw_rad),
                resting_on: None,
                covered_by: None,
            });
        }
        let q = scene.robot_q_rad.unwrap_or(PANDA_READY_Q);
        self.config.robot.check_limits(&q).map_err(|e| {
            let idx = match &e {
                gam_core::robot::RobotError::OutOfLimits { index, .. }
                | gam_core::robot::RobotError::NotFinite { index, .. } => format!("[{index}]"),
                _ => String::new(),
            };
            WorldError::new(ErrorCode::BadRequest, e.to_string(), format!("scene.robot_q_rad{idx}"))
        })?;
        if let Some(cam) = &scene.camera {
            if !cam.intrinsics.is_valid() || !cam.T_base_camera.is_finite() {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    "camera intrinsics or pose invalid",
                    "scene.camera",
                ));
            }
        }
        // Valid: commit.
        self.objects = objects;
        self.appearance = scene.appearance.clone();
        self.camera = scene.camera.clone().unwrap_or_else(|| self.config.camera.clone());
        self.q_rad = q;
        self.gripper_width_m = self.config.robot.max_gripper_width_m();
        self.held = None;
        self.seq = 0;
        self.time_s = 0.0;
        self.frame_cache = None;
        self.version += 1;
        // Settle objects in scene order: each rests on what is already there (objects
        // not yet settled wait below the table, where nothing rests on them).
        for o in &mut self.objects {
            o.pose.translation.z = -10.0;
        }
        for i in 0..self.objects.len() {
            let xy = self.objects[i].xy();
            let yaw = self.objects[i].spec.yaw_rad;
            self.place(i, xy, yaw);
        }
        Ok(())
    }

    fn index_of(&self, id: &str, field: &str) -> Result<usize, WorldError> {
        self.objects.iter().position(|o| o.spec.id == id).ok_or_else(|| {
            let known: Vec<&str> = self.objects.iter().map(|o| o.spec.id.as_str()).collect();
            WorldError::new(
                ErrorCode::UnknownObject,
                format!("unknown object `{id}` (the scene has: {})", known.join(", ")),
                field,
            )
        })
    }

    /// The height of the highest support surface under (x, y) for object `i`, and the
    /// support's index (`None` = table). Ignores `i` itself, anything resting on `i`,
    /// and the held object.
    fn support_under(&self, i: usize, xy: [f64; 2]) -> (f64, Option<usize>) {
        let mut best = (0.0, None);
        let me = &self.objects[i];
        for (j, o) in self.objects.iter().enumerate() {
            if j == i || Some(j) == self.held || self.rests_on_transitively(j, i) {
                continue;
            }
            if !o.footprint_contains(xy, 0.0) {
                continue;
            }
            let bottom = o.bottom_z();
            let surface = match o.spec.kind {
                ObjectKind::Ball => continue,
                ObjectKind::Bowl | ObjectKind::Bin => {
                    if o.inner_contains(xy, 0.0) {
                        bottom + wall_of(o.spec.kind)
                    } else {
                        bottom + o.height()
                    }
                }
                ObjectKind::Cup => {
                    // An upside-down cup covers what fits inside it: the cup then
                    // rests on what is under the covered object, not on it.
                    if me.spec.kind == ObjectKind::Cup {
                        continue;
                    }
                    bottom + o.height()
                }
                _ => bottom + o.height(),
            };
            if me.spec.kind == ObjectKind::Cup && self.fits_under_cup(j, i, xy) {
                continue;
            }
            if surface > best.0 + 1e-9 {
                best = (surface, Some(j));
            }
        }
        best
    }

    /// Whether object `j` fits under cup `cup` placed at `xy`.
    fn fits_under_cup(&self, j: usize, cup: usize, xy: [f64; 2]) -> bool {
        let c = &self.objects[cup];
        let o = &self.objects[j];
        let inner_r = c.radius() - CUP_WALL_M;
        let d = (o.xy()[0] - xy[0]).hypot(o.xy()[1] - xy[1]);
        o.spec.kind != ObjectKind::Cup && d + o.footprint_radius() <= inner_r && o.height() <= c.height() - CUP_WALL_M
    }

    fn rests_on_transitively(&self, j: usize, i: usize) -> bool {
        let mut cur = self.objects[j].resting_on;
        let mut hops = 0;
        while let Some(k) = cur {
            if k == i {
                return true;
            }
            hops += 1;
            if hops > self.objects.len() {
                return false;
            }
            cur = self.objects[k].resting_on;
        }
        false
    }

    /// Puts object `i` upright at (x, y) on the highest support there; objects resting
    /// on it come along; covers and uncovers blocks as cups move.
    fn place(&mut self, i: usize, xy: [f64; 2], yaw_rad: f64) {
        let old = self.objects[i].pose;
        let (z, support) = self.support_under(i, xy);
        let new = upright(xy, z, yaw_rad);
        // Carry whatever rests on it.
        let delta = new * old.inverse();
        let riders: Vec<usize> =
            (0..self.objects.len()).filter(|&j| j != i && self.rests_on_transitively(j, i)).collect();
        for j in riders {
            self.objects[j].pose = delta * self.objects[j].pose;
        }
        let o = &mut self.objects[i];
        o.pose = new;
        o.resting_on = support;
        self.update_covers();
        self.version += 1;
    }

    fn update_covers(&mut self) {
        let n = self.objects.len();
        let mut covered = vec![None; n];
        for c in 0..n {
            if self.objects[c].spec.kind != ObjectKind::Cup || Some(c) == self.held {
                continue;
            }
            let xy = self.objects[c].xy();
            for (j, slot) in covered.iter_mut().enumerate() {
                if j == c || Some(j) == self.held {
                    continue;
                }
                let under = self.objects[j].bottom_z() >= self.objects[c].bottom_z() - 1e-6
                    && self.objects[j].bottom_z() + self.objects[j].height()
                        <= self.objects[c].bottom_z() + self.objects[c].height();
                if under && self.fits_under_cup(j, c, xy) {
                    *slot = Some(c);
                }
            }
        }
        for (o, c) in self.objects.iter_mut().zip(covered) {
            o.covered_by = c;
        }
    }

    /// Applies a scripted event. Nothing changes when the event is invalid.
    pub fn apply_event(&mut self, event: &SimEvent) -> Result<(), WorldError> {
        match event {
            SimEvent::CoverBlocks { covers, shuffle_blocks, seed } => {
                let mut pairs = Vec::new();
                for (k, c) in covers.iter().enumerate() {
                    let cup = self.index_of(&c.cup, &format!("event.covers[{k}].cup"))?;
                    let block = self.index_of(&c.block, &format!("event.covers[{k}].block"))?;
                    if self.objects[cup].spec.kind != ObjectKind::Cup {
                        return Err(WorldError::new(
                            ErrorCode::InvalidState,
                            format!("`{}` is a {}, not a cup", c.cup, self.objects[cup].spec.kind.name()),
                            format!("event.covers[{k}].cup"),
                        ));
                    }
                    for (idx, f) in [(cup, "cup"), (block, "block")] {
                        if Some(idx) == self.held {
                            return Err(WorldError::new(
                                ErrorCode::InvalidState,
                                format!("`{}` is held by the gripper", self.objects[idx].spec.id),
                                format!("event.covers[{k}].{f}"),
                            ));
                        }
                    }
                    let (b, cp) = (&self.objects[block], &self.objects[cup]);
                    if b.footprint_radius() > cp.radius() - CUP_WALL_M || b.height() > cp.height() - CUP_WALL_M {
                        return Err(WorldError::new(
                            ErrorCode::InvalidState,
                            format!("cup `{}` is too small to cover `{}`", c.cup, c.block),
                            format!("event.covers[{k}]"),
                        ));
                    }
                    pairs.push((cup, block));
                }
                if *shuffle_blocks {
                    let blocks: Vec<usize> = pairs.iter().map(|p| p.1).collect();
                    let places: Vec<([f64; 2], f64)> = blocks
                        .iter()
                        .map(|&b| (self.objects[b].xy(), yaw_of(&self.objects[b].pose.rotation)))
                        .collect();
                    let mut order: Vec<usize> = (0..blocks.len()).collect();
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(*seed);
                    order.shuffle(&mut rng);
                    // Lift all first so that no block lands on another.
                    for &b in &blocks {
                        self.objects[b].pose.translation.z = -10.0;
                    }
                    for (k, &b) in blocks.iter().enumerate() {
                        let (xy, yaw) = places[order[k]];
                        self.objects[b].pose.translation.z = 0.0;
                        self.place(b, xy, yaw);
                    }
                }
                for (cup, block) in pairs {
                    let xy = self.objects[block].xy();
                    let yaw = yaw_of(&self.objects[cup].pose.rotation);
                    self.place(cup, xy, yaw);
                }
                Ok(())
            }
            SimEvent::MoveObjects { moves } => {
                let table = &self.config.table;
                let mut idx = Vec::new();
                for (k, m) in moves.iter().enumerate() {
                    let i = self.index_of(&m.id, &format!("event.moves[{k}].id"))?;
                    if Some(i) == self.held {
                        return Err(WorldError::new(
                            ErrorCode::InvalidState,
                            format!("`{}` is held by the gripper", m.id),
                            format!("event.moves[{k}].id"),
                        ));
                    }
                    let [x, y] = m.position_m;
                    if !(x.is_finite() && y.is_finite() && m.yaw_rad.is_finite())
                        || x < table.x_range_m[0]
                        || x > table.x_range_m[1]
                        || y < table.y_range_m[0]
                        || y > table.y_range_m[1]
                    {
                        return Err(WorldError::new(
                            ErrorCode::BadRequest,
                            format!("`{}`: position ({x}, {y}) is off the table", m.id),
                            format!("event.moves[{k}].position_m"),
                        ));
                    }
                    idx.push(i);
                }
                for (m, i) in moves.iter().zip(idx) {
                    self.place(i, m.position_m, m.yaw_rad);
                }
                Ok(())
            }
        }
    }

    /// Checks a chunk against the safety filter without running it: finite values,
    /// joint limits, velocity limits between consecutive targets (starting from the
    /// current state), gripper range, and fingertips and held object above the table.
    pub fn check_chunk(&mut self, targets: &[ActionTarget]) -> Result<(), WorldError> {
        if targets.is_empty() {
            return Err(WorldError::new(ErrorCode::BadRequest, "the chunk has no targets", "targets"));
        }
        let dt = self.config.control_period_s;
        let max_width = self.config.robot.max_gripper_width_m();
        let mut prev = self.q_rad;
        for (step, t) in targets.iter().enumerate() {
            if let Err(e) = self.config.robot.check_limits(&t.q_rad) {
                let (j, msg) = match &e {
                    gam_core::robot::RobotError::OutOfLimits { index, joint, value, lower, upper } => (
                        *index,
                        format!(
                            "step {step}, joint {index} (`{joint}`): target {value} rad is outside [{lower}, {upper}]"
                        ),
                    ),
                    gam_core::robot::RobotError::NotFinite { index, joint } => {
                        (*index, format!("step {step}, joint {index} (`{joint}`): target is not finite"))
                    }
                    other => (0, format!("step {step}: {other}")),
                };
                return Err(WorldError::new(ErrorCode::SafetyRejected, msg, format!("targets[{step}].q_rad[{j}]")));
            }
            for (j, (limits, (q, q_prev))) in
                self.config.robot.limits().iter().zip(t.q_rad.iter().zip(&prev)).enumerate()
            {
                let limit = limits.velocity_rad_s;
                let speed = (q - q_prev).abs() / dt;
                if speed > limit * (1.0 + 1e-6) {
                    return Err(WorldError::new(
                        ErrorCode::SafetyRejected,
                        format!(
                            "step {step}, joint {j} (`{}`): moving {:.4} rad to {} in {dt} s is {speed:.3} rad/s, over the {limit} rad/s limit",
                            limits.name,
                            q - q_prev,
                            q
                        ),
                        format!("targets[{step}].q_rad[{j}]"),
                    ));
                }
            }
            if !t.gripper_width_m.is_finite() || t.gripper_width_m < 0.0 || t.gripper_width_m > max_width + 1e-9 {
                return Err(WorldError::new(
                    ErrorCode::SafetyRejected,
                    format!("step {step}: gripper width {} m is outside [0, {max_width}]", t.gripper_width_m),
                    format!("targets[{step}].gripper_width_m"),
                ));
            }
            let tcp = self.config.robot.tcp_pose(&t.q_rad);
            let tip = tcp * Point3::new(0.0, 0.0, FINGERTIP_PAST_TCP_M);
            let lowest = if let Some(h) = self.held {
                let pose = tcp * self.T_tcp_held;
                let b = OrientedBox3::new(
                    (pose * Point3::new(0.0, 0.0, 0.5 * self.objects[h].height())).coords,
                    Vector3::from(self.objects[h].spec.size_m),
                    pose.rotation,
                );
                b.corners().iter().map(|c| c.z).fold(tip.z, f64::min)
            } else {
                tip.z
            };
            if lowest < -0.002 {
                return Err(WorldError::new(
                    ErrorCode::SafetyRejected,
                    format!("step {step}: the gripper (or what it holds) would reach z = {lowest:.3} m, below the table top"),
                    format!("targets[{step}].q_rad"),
                ));
            }
            prev = t.q_rad;
        }
        Ok(())
    }

    /// Runs a chunk in lockstep, one target per control period; the whole chunk is
    /// checked first and refused as a whole.
    pub fn execute(&mut self, targets: &[ActionTarget]) -> Result<u32, WorldError> {
        self.check_chunk(targets)?;
        for t in targets {
            self.step(t);
        }
        Ok(targets.len() as u32)
    }

    fn step(&mut self, t: &ActionTarget) {
        let dt = self.config.control_period_s;
        self.q_rad = t.q_rad;
        let max_step = GRIPPER_SPEED_M_S * dt;
        let tcp = self.config.robot.tcp_pose(&self.q_rad);
        if let Some(h) = self.held {
            let w_obj = self.object_width_across(h, &tcp);
            if t.gripper_width_m > w_obj + 0.002 {
                // Opening: release it.
                self.gripper_width_m = (self.gripper_width_m + max_step).min(t.gripper_width_m);
                self.release(&tcp);
            } else {
                self.objects[h].pose = tcp * self.T_tcp_held;
            }
        } else {
            let target = t.gripper_width_m;
            let before = self.gripper_width_m;
            let after = if target < before { (before - max_step).max(target) } else { (before + max_step).min(target) };
            if after < before {
                // Closing: does it close on an object between the pads?
                if let Some((i, w_obj)) = self.object_between_pads(&tcp, before) {
                    if after <= w_obj {
                        self.gripper_width_m = w_obj;
                        self.grasp(i, &tcp);
                        self.advance(dt);
                        return;
                    }
                }
            }
            self.gripper_width_m = after;
        }
        self.advance(dt);
    }

    fn advance(&mut self, dt: f64) {
        self.seq += 1;
        self.time_s += dt;
        self.version += 1;
    }

    /// The object's width along the closing axis (TCP y).
    fn object_width_across(&self, i: usize, tcp: &Isometry3<f64>) -> f64 {
        let o = &self.objects[i];
        let y = tcp.rotation * Vector3::y();
        if o.is_round() && o.spec.kind != ObjectKind::Ball {
            // Upright round objects: the diameter, whatever the approach.
            return o.spec.size_m[0];
        }
        if o.spec.kind == ObjectKind::Ball {
            return o.spec.size_m[0];
        }
        let r = o.pose.rotation;
        let h = Vector3::from(o.spec.size_m) * 0.5;
        let axes = [r * Vector3::x(), r * Vector3::y(), r * Vector3::z()];
        2.0 * (0..3).map(|k| h[k] * axes[k].dot(&y).abs()).sum::<f64>()
    }

    /// The object the pads would close on at opening `width_m`: it must fit between
    /// the open fingers, overlap the pads along the approach axis and across it.
    fn object_between_pads(&self, tcp: &Isometry3<f64>, width_m: f64) -> Option<(usize, f64)> {
        let x_axis = tcp.rotation * Vector3::x();
        let z_axis = tcp.rotation * Vector3::z();
        let mut best: Option<(usize, f64, f64)> = None;
        for (i, o) in self.objects.iter().enumerate() {
            if o.covered_by.is_some() {
                continue;
            }
            let w = self.object_width_across(i, tcp);
            if w >= width_m - 1e-4 {
                continue;
            }
            let centre = o.pose * Point3::new(0.0, 0.0, 0.5 * o.height());
            let local = tcp.inverse_transform_point(&centre);
            // Fits between the open fingers.
            if local.y.abs() + 0.5 * w > 0.5 * width_m {
                continue;
            }
            // Overlaps the pads across the closing direction.
            let h = Vector3::from(o.spec.size_m) * 0.5;
            let r = o.pose.rotation;
            let axes = [r * Vector3::x(), r * Vector3::y(), r * Vector3::z()];
            let half_along = |dir: &Vector3<f64>| -> f64 {
                if o.is_round() && o.spec.kind != ObjectKind::Ball {
                    // Upright cylinder: radius sideways, half-height along z.
                    let zc = (r * Vector3::z()).dot(dir).abs();
                    o.radius() * (1.0 - zc * zc).max(0.0).sqrt() + h.z * zc
                } else {
                    (0..3).map(|k| h[k] * axes[k].dot(dir).abs()).sum()
                }
            };
            if local.x.abs() > half_along(&x_axis) + PAD_HALF_DEPTH_M {
                continue;
            }
            // Overlaps the pads along the approach axis.
            let hz = half_along(&z_axis);
            let lo = (local.z - hz).max(-PAD_BEHIND_TCP_M);
            let hi = (local.z + hz).min(FINGERTIP_PAST_TCP_M);
            if hi - lo < MIN_PAD_OVERLAP_M {
                continue;
            }
            let dist = local.coords.norm();
            if best.is_none_or(|b| dist < b.2) {
                best = Some((i, w, dist));
            }
        }
        best.map(|(i, w, _)| (i, w))
    }

    fn grasp(&mut self, i: usize, tcp: &Isometry3<f64>) {
        // Closing fingers centre the object between them (along TCP y).
        let centre_local = tcp
            .inverse_transform_point(&(self.objects[i].pose * Point3::new(0.0, 0.0, 0.5 * self.objects[i].height())));
        let shift = tcp.rotation * Vector3::new(0.0, -centre_local.y, 0.0);
        self.objects[i].pose.translation.vector += shift;
        self.held = Some(i);
        self.objects[i].resting_on = None;
        self.T_tcp_held = tcp.inverse() * self.objects[i].pose;
        // Whatever rested on it stays where it was, now on what is below.
        let riders: Vec<usize> = (0..self.objects.len()).filter(|&j| self.objects[j].resting_on == Some(i)).collect();
        for j in riders {
            let xy = self.objects[j].xy();
            let yaw = yaw_of(&self.objects[j].pose.rotation);
            self.objects[j].resting_on = None;
            self.place(j, xy, yaw);
        }
        self.update_covers();
    }

    fn release(&mut self, tcp: &Isometry3<f64>) {
        let Some(h) = self.held.take() else { return };
        let pose = tcp * self.T_tcp_held;
        self.objects[h].pose = pose;
        let centre = pose * Point3::new(0.0, 0.0, 0.5 * self.objects[h].height());
        let yaw = yaw_of(&pose.rotation);
        self.place(h, [centre.x, centre.y], yaw);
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

    /// Ground truth of every object, in scene order.
    pub fn objects(&self) -> Vec<ObjectTruth> {
        self.objects
            .iter()
            .enumerate()
            .map(|(i, o)| ObjectTruth {
                id: o.spec.id.clone(),
                kind: o.spec.kind,
                instance_id: o.instance_id,
                color_rgb: o.spec.color_rgb,
                size_m: o.spec.size_m,
                pose: Pose::from_isometry(&o.pose),
                box_base: o.box_base(),
                resting_on: o.resting_on.map(|j| self.objects[j].spec.id.clone()),
                held: self.held == Some(i),
                covered_by: o.covered_by.map(|j| self.objects[j].spec.id.clone()),
            })
            .collect()
    }

    pub fn held(&self) -> Option<String> {
        self.held.map(|i| self.objects[i].spec.id.clone())
    }

    /// Evaluates predicates; an unknown object is an error naming the predicate.
    pub fn evaluate(&self, predicates: &[Predicate]) -> Result<Vec<bool>, WorldError> {
        predicates
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let f = |name: &str| format!("predicates[{k}].{name}");
                Ok(match p {
                    Predicate::Inside { object, container } => {
                        let i = self.index_of(object, &f("object"))?;
                        let c = self.index_of(container, &f("container"))?;
                        self.inside(i, c)
                    }
                    Predicate::Near { object, position_m, tolerance_m } => {
                        let i = self.index_of(object, &f("object"))?;
                        if !tolerance_m.is_finite() || *tolerance_m < 0.0 {
                            return Err(WorldError::new(
                                ErrorCode::BadRequest,
                                "tolerance must be >= 0",
                                f("tolerance_m"),
                            ));
                        }
                        let xy = self.objects[i].xy();
                        self.held != Some(i) && (xy[0] - position_m[0]).hypot(xy[1] - position_m[1]) <= *tolerance_m
                    }
                    Predicate::Covered { block } => {
                        let i = self.index_of(block, &f("block"))?;
                        self.objects[i].covered_by.is_some()
                    }
                    Predicate::Held { object } => {
                        let i = self.index_of(object, &f("object"))?;
                        self.held == Some(i)
                    }
                })
            })
            .collect()
    }

    fn inside(&self, i: usize, c: usize) -> bool {
        if i == c || self.held == Some(i) || self.held == Some(c) {
            return false;
        }
        let (o, k) = (&self.objects[i], &self.objects[c]);
        if !k.spec.kind.is_container() {
            return false;
        }
        let bottom = o.bottom_z();
        k.inner_contains(o.xy(), 0.0) && bottom >= k.bottom_z() - 1e-6 && bottom < k.bottom_z() + k.height()
    }

    /// The solids a frame shows: robot links, then objects.
    pub fn solids(&mut self) -> Vec<Solid> {
        let shapes = self.config.robot.posed_shapes(&self.q_rad, self.gripper_width_m);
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

    /// Renders the current state now, bypassing the cache (benchmarks).
    pub fn render_now(&mut self) -> Frame {
        let solids = self.solids();
        let out = self.renderer.render(&self.camera, &self.config.table, &solids, &self.appearance);
        self.frame_seq += 1;
        Frame {
            header: FrameHeader {
                v: PROTOCOL_VERSION,
                camera: self.camera.name.clone(),
                seq: self.frame_seq,
                stamp_s: self.time_s,
                intrinsics: self.camera.intrinsics,
                T_base_camera: self.camera.T_base_camera,
            },
            rgb: out.rgb,
            depth: out.depth,
            instance: Some(out.instance),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenes;
    use gam_core::wire::{Cover, ObjectMove};

    fn world_with(scene: &SceneSpec) -> World {
        let mut w = World::new(WorldConfig::panda().unwrap());
        w.reset(scene, 0).unwrap();
        w
    }

    fn truth<'a>(w: &'a [ObjectTruth], id: &str) -> &'a ObjectTruth {
        w.iter().find(|o| o.id == id).unwrap()
    }

    fn run_pick_place(w: &mut World, object: &str, dest: &str) {
        let objs = w.objects();
        let (o, d) = (truth(&objs, object).clone(), truth(&objs, dest).clone());
        let mut robot = RobotModel::panda().unwrap();
        let c = d.box_base.center_m;
        let targets = crate::script::pick_and_place(
            &mut robot,
            w.state().q_rad,
            w.control_period_s(),
            &o.box_base,
            [c[0], c[1]],
            d.pose.translation_m[2] + d.size_m[2] * 0.5,
        )
        .unwrap();
        w.execute(&targets).unwrap();
    }

    #[test]
    fn objects_rest_on_the_table_and_in_bowls() {
        let mut scene = scenes::sort_into_bowls();
        // A block placed at a bowl's centre rests on the bowl's floor.
        scene.objects.push(ObjectSpec {
            id: "in_bowl".into(),
            kind: ObjectKind::Block,
            color_rgb: [1, 2, 3],
            size_m: [0.03, 0.03, 0.03],
            position_m: scene.objects[0].position_m,
            yaw_rad: 0.0,
        });
        let w = world_with(&scene);
        let objs = w.objects();
        assert!(truth(&objs, "block_red").pose.translation_m[2].abs() < 1e-12);
        let b = truth(&objs, "in_bowl");
        assert!((b.pose.translation_m[2] - BOWL_WALL_M).abs() < 1e-9);
        assert_eq!(b.resting_on.as_deref(), Some("bowl_red"));
        let v = w
            .evaluate(&[
                Predicate::Inside { object: "in_bowl".into(), container: "bowl_red".into() },
                Predicate::Inside { object: "block_red".into(), container: "bowl_red".into() },
                Predicate::Near { object: "block_red".into(), position_m: [0.42, 0.12], tolerance_m: 0.01 },
            ])
            .unwrap();
        assert_eq!(v, vec![true, false, true]);
    }

    #[test]
    fn pick_and_place_puts_the_block_in_the_bowl() {
        let mut w = world_with(&scenes::sort_into_bowls());
        run_pick_place(&mut w, "block_green", "bowl_blue");
        let v = w
            .evaluate(&[
                Predicate::Inside { object: "block_green".into(), container: "bowl_blue".into() },
                Predicate::Held { object: "block_green".into() },
            ])
            .unwrap();
        assert_eq!(v, vec![true, false]);
        // Moving the bowl carries the block along.
        let ev = SimEvent::MoveObjects {
            moves: vec![ObjectMove { id: "bowl_blue".into(), position_m: [0.5, 0.4], yaw_rad: 0.0 }],
        };
        w.apply_event(&ev).unwrap();
        let objs = w.objects();
        let b = truth(&objs, "block_green");
        assert!((b.pose.translation_m[0] - 0.5).hypot(b.pose.translation_m[1] - 0.4) < 0.03, "{:?}", b.pose);
        assert!(
            w.evaluate(&[Predicate::Inside { object: "block_green".into(), container: "bowl_blue".into() }]).unwrap()
                [0]
        );
    }

    #[test]
    fn a_grasp_on_empty_air_closes_to_zero() {
        let mut w = world_with(&scenes::sort_into_bowls());
        let objs = w.objects();
        let mut b = truth(&objs, "block_red").box_base;
        // 5 cm off along y: the fingers close on nothing.
        b.center_m[1] += 0.05;
        let mut robot = RobotModel::panda().unwrap();
        let mut m = crate::script::Motion::new(&mut robot, w.state().q_rad, 0.08, 0.1);
        let c = b.center();
        m.move_to(&crate::script::top_down(c + Vector3::new(0.0, 0.0, 0.1), 0.0)).unwrap();
        m.move_to(&crate::script::top_down(c, 0.0)).unwrap();
        m.gripper(0.0, 6);
        let t = m.finish();
        w.execute(&t).unwrap();
        assert!(w.state().gripper_width_m < 1e-9);
        assert_eq!(w.held(), None);
    }

    #[test]
    fn cups_cover_and_hide_blocks_and_shuffle_is_seeded() {
        let mut w = world_with(&scenes::blocks_and_cups());
        let before: Vec<[f64; 3]> = w.objects().iter().take(3).map(|o| o.pose.translation_m).collect();
        let ev = SimEvent::CoverBlocks {
            covers: vec![
                Cover { cup: "cup_a".into(), block: "red".into() },
                Cover { cup: "cup_b".into(), block: "green".into() },
                Cover { cup: "cup_c".into(), block: "blue".into() },
            ],
            shuffle_blocks: true,
            seed: 3,
        };
        w.apply_event(&ev).unwrap();
        let objs = w.objects();
        for (block, cup) in [("red", "cup_a"), ("green", "cup_b"), ("blue", "cup_c")] {
            let b = truth(&objs, block);
            assert_eq!(b.covered_by.as_deref(), Some(cup));
            let c = truth(&objs, cup);
            assert!(c.pose.translation_m[2].abs() < 1e-9, "the cup rests on the table");
            let d = (b.pose.translation_m[0] - c.pose.translation_m[0])
                .hypot(b.pose.translation_m[1] - c.pose.translation_m[1]);
            assert!(d < 1e-9);
        }
        let after: Vec<[f64; 3]> = objs.iter().take(3).map(|o| o.pose.translation_m).collect();
        let mut a = after.clone();
        let mut b = before.clone();
        a.sort_by(|x, y| x[1].total_cmp(&y[1]));
        b.sort_by(|x, y| x[1].total_cmp(&y[1]));
        assert_eq!(a, b, "a shuffle permutes the block positions");
        // Seeded: the same seed gives the same permutation.
        let mut w2 = world_with(&scenes::blocks_and_cups());
        w2.apply_event(&ev).unwrap();
        assert_eq!(w2.objects(), objs);
        // Hidden: no pixel of a covered block.
        let frame = w.frame();
        let inst = frame.instance.unwrap();
        for block in ["red", "green", "blue"] {
            let id = truth(&objs, block).instance_id;
            assert!(!inst.data.contains(&id), "{block} is hidden");
        }
        // Lifting a cup uncovers the block.
        run_pick_place_cup(&mut w, "cup_b");
        assert!(!w.evaluate(&[Predicate::Covered { block: "green".into() }]).unwrap()[0]);
    }

    fn run_pick_place_cup(w: &mut World, cup: &str) {
        let objs = w.objects();
        let c = truth(&objs, cup).clone();
        let mut robot = RobotModel::panda().unwrap();
        let targets = crate::script::pick_and_place(
            &mut robot,
            w.state().q_rad,
            w.control_period_s(),
            &c.box_base,
            [0.35, -0.35],
            0.0,
        )
        .unwrap();
        w.execute(&targets).unwrap();
        let objs = w.objects();
        let moved = truth(&objs, cup);
        assert!((moved.pose.translation_m[0] - 0.35).abs() < 0.01, "{:?}", moved.pose);
    }

    #[test]
    fn same_scene_same_frame_bytes() {
        let mut a = world_with(&scenes::sort_into_bowls());
        let mut b = world_with(&scenes::sort_into_bowls());
        let (fa, fb) = (a.frame(), b.frame());
        assert_eq!(fa.rgb.data, fb.rgb.data);
        assert_eq!(fa.instance, fb.instance);
        let bits = |d: &[f32]| d.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&fa.depth.data), bits(&fb.depth.data));
        assert_eq!(a.render_now().rgb.data, fa.rgb.data);
    }

    #[test]
    fn safety_filter_names_step_joint_and_value() {
        let mut w = world_with(&scenes::sort_into_bowls());
        let q = w.state().q_rad;
        let mut low = q;
        // Straight down through the table.
        let mut robot = RobotModel::panda().unwrap();
        let p = robot.tcp_pose(&q);
        let target = crate::script::top_down(Vector3::new(p.translation.x, p.translation.y, -0.05), 0.0);
        if let Ok(sol) = robot.ik_tcp(&target, &q) {
            low = sol;
        }
        let path = robot.joint_path(&q, &low, 0.1, 0.5);
        let targets: Vec<ActionTarget> =
            path.iter().map(|q| ActionTarget { q_rad: *q, gripper_width_m: 0.08 }).collect();
        let err = w.execute(&targets).unwrap_err();
        assert_eq!(err.code, ErrorCode::SafetyRejected);
        assert!(err.message.contains("below the table"), "{}", err.message);
        assert_eq!(w.state().seq, 0, "a refused chunk moves nothing");
        let err = w.execute(&[ActionTarget { q_rad: q, gripper_width_m: 0.2 }]).unwrap_err();
        assert_eq!(err.field.as_deref(), Some("targets[0].gripper_width_m"));
        let err = w.execute(&[]).unwrap_err();
        assert_eq!(err.code, ErrorCode::BadRequest);
    }

    #[test]
    fn invalid_reset_keeps_the_old_scene() {
        let mut w = world_with(&scenes::sort_into_bowls());
        let mut bad = scenes::blocks_and_cups();
        bad.objects[2].position_m = [3.0, 0.0];
        let err = w.reset(&bad, 0).unwrap_err();
        assert_eq!(err.field.as_deref(), Some("scene.objects[2].position_m"));
        assert_eq!(w.objects().len(), 8);
        bad.objects[2].position_m = [0.5, 0.0];
        bad.robot_q_rad = Some([0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0]);
        let err = w.reset(&bad, 0).unwrap_err();
        assert_eq!(err.field.as_deref(), Some("scene.robot_q_rad[3]"));
    }
}
