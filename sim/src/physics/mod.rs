//! The physics backend of the embedded world: the objects as rapier3d rigid bodies with
//! mass, friction and restitution; bowls, cups and bins as compound shapes; the arm's links
//! as kinematic bodies that follow the executed joint targets; the two fingers as dynamic
//! bodies on prismatic joints driven by force-limited motors (a grasp holds only by contact
//! friction). Substeps at [`PHYSICS_RATE_HZ`] inside each control period.
//!
//! Why kinematic links (posed by forward kinematics at each period's end, interpolated in
//! between): Franka's joint impedance controller tracks a joint target within a
//! fraction of a degree at the speeds the safety filter allows, and a kinematic body tracks
//! it exactly, so a motion that touches nothing has the same joint trajectory as in the
//! kinematic world, while a link that meets an object pushes it as an arm of unbounded
//! stiffness would.
//! The fingers are where force matters, so they are the dynamic part.

use gam_core::nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use gam_core::robot::{RobotModel, Shape, ARM_DOF};
use gam_core::wire::ObjectKind;
use rapier3d::prelude::*;

mod shapes;

pub use shapes::{default_friction, default_mass_kg, default_restitution, FRICTION_RANGE, MASS_RANGE_KG};

/// Physics steps per simulated second: 12 per 0.1 s control period, each solved in 4
/// substeps (rapier's soft-constraint solver), so contacts and the finger motors are
/// resolved 480 times a second. Half of pybullet's default step rate (240 Hz, one solve
/// each): measured on the default suite, the step completion is the same within a few
/// trials either way, and the eval takes a quarter less time.
pub const PHYSICS_RATE_HZ: f64 = 120.0;
/// The largest squeezing force of each finger motor, newtons (the Franka Hand's continuous
/// grasping force).
pub const FINGER_MAX_FORCE_N: f64 = 70.0;
/// How fast each finger's motor target moves, metres per second (the opening changes
/// twice as fast).
pub const FINGER_SPEED_M_S: f64 = 0.1;
/// The finger motor's stiffness and damping (force-based: N/m and N s/m).
const FINGER_STIFFNESS_N_M: f32 = 4000.0;
const FINGER_DAMPING_N_S_M: f32 = 40.0;
/// Mass of each finger body, kilograms.
const FINGER_MASS_KG: f32 = 0.05;
/// Friction of the finger pads (rubber).
const FINGER_FRICTION: f32 = 1.0;
/// Friction of the table top.
const TABLE_FRICTION: f32 = 0.5;
/// An object has settled when its speed is under these.
pub const SETTLED_LINEAR_M_S: f64 = 0.005;
pub const SETTLED_ANGULAR_RAD_S: f64 = 0.05;
/// The longest wait for objects to settle before truth is read, simulated seconds.
pub const SETTLE_MAX_S: f64 = 2.0;
/// Softness of contacts: natural frequency and damping ratio (contacts with the table
/// twice as stiff). A 70 N squeeze sinks a finger 0.2 mm into a block.
const CONTACT_NATURAL_FREQUENCY_HZ: f32 = 1000.0;
const CONTACT_DAMPING_RATIO: f32 = 1.0;
/// Two objects whose shapes overlap deeper than this at a reset make the scene invalid
/// (the solver would push them apart violently, through the table or into the air).
pub const MAX_OVERLAP_M: f64 = 0.002;
/// Segments of the ring of walls of a bowl or cup.
const WALL_SEGMENTS: usize = 16;

/// How much closer than a finger is its motor's target must be for the finger to be
/// squeezing (metres): a finger that only brushes an object holds nothing.
const SQUEEZE_MARGIN_M: f64 = 0.001;

/// Collision groups: arm links, fingers, objects, the table (and floor).
const G_LINKS: Group = Group::GROUP_1;
const G_FINGERS: Group = Group::GROUP_2;
const G_OBJECTS: Group = Group::GROUP_3;
const G_TABLE: Group = Group::GROUP_4;

/// One object to simulate: what it is, where it starts, what it weighs.
#[derive(Debug, Clone)]
pub struct BodySpec {
    /// The object's id (for error messages).
    pub id: String,
    pub kind: ObjectKind,
    pub size_m: [f64; 3],
    /// Wall thickness of a bowl, cup or bin (ignored for solids).
    pub wall_m: f64,
    /// Pose of the footprint centre at the object's bottom (z up when upright).
    pub pose: Isometry3<f64>,
    pub mass_kg: f64,
    pub friction: f64,
    pub restitution: f64,
}

/// A scene the physics cannot simulate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct PhysicsError {
    pub message: String,
    /// Which object (index into the scene's objects), when one is to blame.
    pub object: Option<usize>,
    /// The object's field at fault (`mass_kg`, `friction`, `size_m`).
    pub field: Option<&'static str>,
}

/// One finger: a dynamic body on a prismatic joint whose anchor follows the TCP.
#[derive(Debug, Clone)]
struct Finger {
    body: RigidBodyHandle,
    colliders: Vec<ColliderHandle>,
    joint: ImpulseJointHandle,
    /// Position of the finger body at opening 0, and the direction it opens along, in
    /// the TCP frame.
    p0_tcp: Vector3<f64>,
    axis_tcp: Vector3<f64>,
    /// The robot's visual shapes this finger carries: (index in `posed_shapes`,
    /// `T_finger_shape`).
    shapes: Vec<(usize, Isometry3<f64>)>,
}

/// The rapier world of one scene.
pub struct Physics {
    world: PhysicsWorld,
    objects: Vec<(RigidBodyHandle, ColliderHandle)>,
    /// Kinematic link bodies: (body, index of its shape in `posed_shapes`).
    links: Vec<(RigidBodyHandle, ColliderHandle, usize)>,
    /// The links' poses (then the TCP's) at the end of the last control period.
    link_poses: Vec<Pose>,
    tcp_anchor: RigidBodyHandle,
    fingers: Vec<Finger>,
    table: ColliderHandle,
    /// The fingers' motor target (each finger's opening), metres.
    finger_target_m: f64,
    finger_max_m: f64,
    substeps: u32,
    /// Per object: whether a robot collider touched it during the last control period.
    touched: Vec<bool>,
}

/// `user_data` of the robot's colliders (links and fingers), to tell them in contacts.
const ROBOT_COLLIDER: u128 = 1;

impl std::fmt::Debug for Physics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Physics")
            .field("objects", &self.objects.len())
            .field("links", &self.links.len())
            .field("fingers", &self.fingers.len())
            .field("substeps", &self.substeps)
            .finish()
    }
}

pub(crate) fn to_pose(iso: &Isometry3<f64>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    Pose::from_parts(
        Vector::new(t.x as f32, t.y as f32, t.z as f32),
        Rotation::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize(),
    )
}

pub(crate) fn from_pose(p: &Pose) -> Isometry3<f64> {
    let t = p.translation;
    let r = p.rotation;
    Isometry3::from_parts(
        Translation3::new(f64::from(t.x), f64::from(t.y), f64::from(t.z)),
        UnitQuaternion::from_quaternion(Quaternion::new(
            f64::from(r.w),
            f64::from(r.x),
            f64::from(r.y),
            f64::from(r.z),
        )),
    )
}

fn vec3(v: &Vector3<f64>) -> Vector {
    Vector::new(v.x as f32, v.y as f32, v.z as f32)
}

/// A robot shape as a rapier shape centred on the shape's frame (cylinders along local z,
/// as in URDF; rapier's run along y, hence the turn).
fn robot_shape(shape: &Shape) -> (SharedShape, Pose) {
    match *shape {
        Shape::Box { size_m } => (
            SharedShape::cuboid(0.5 * size_m[0] as f32, 0.5 * size_m[1] as f32, 0.5 * size_m[2] as f32),
            Pose::IDENTITY,
        ),
        Shape::Cylinder { radius_m, length_m } => (
            SharedShape::cylinder(0.5 * length_m as f32, radius_m as f32),
            Pose::from_rotation(Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2)),
        ),
        Shape::Sphere { radius_m } => (SharedShape::ball(radius_m as f32), Pose::IDENTITY),
    }
}

impl Physics {
    /// Builds the world: the table (top at z = 0 over `table_xy_m`), a floor 0.75 m below
    /// it, the objects where `bodies` puts them, the arm at `q_rad` with the fingers
    /// `gripper_width_m` apart.
    pub fn new(
        robot: &mut RobotModel,
        q_rad: &[f64; ARM_DOF],
        gripper_width_m: f64,
        table_xy_m: [[f64; 2]; 2],
        table_thickness_m: f64,
        bodies: &[BodySpec],
        control_period_s: f64,
    ) -> Result<Self, PhysicsError> {
        let mut world = PhysicsWorld { gravity: Vector::new(0.0, 0.0, -9.81), ..PhysicsWorld::default() };
        world.integration_parameters.dt = (1.0 / PHYSICS_RATE_HZ) as f32;
        world.integration_parameters.num_solver_iterations = 4;
        // Stiff contacts: rapier's default (30 Hz, damping ratio 10) scales with the bodies'
        // mass, so a 70 N squeeze on a 50 g finger sinks it centimetres into the object.
        world.integration_parameters.contact_softness =
            SpringCoefficients::new(CONTACT_NATURAL_FREQUENCY_HZ, CONTACT_DAMPING_RATIO);
        world.integration_parameters.static_contact_softness =
            SpringCoefficients::new(2.0 * CONTACT_NATURAL_FREQUENCY_HZ, CONTACT_DAMPING_RATIO);
        let substeps = (control_period_s * PHYSICS_RATE_HZ).round().max(1.0) as u32;

        // The table and, far below, a floor that catches what falls off it.
        let [[x0, x1], [y0, y1]] = table_xy_m;
        let half_t = 0.5 * table_thickness_m.max(0.01);
        let ground = world.bodies.insert(RigidBodyBuilder::fixed());
        let table = world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(0.5 * (x1 - x0) as f32, 0.5 * (y1 - y0) as f32, half_t as f32)
                .translation(Vector::new((0.5 * (x0 + x1)) as f32, (0.5 * (y0 + y1)) as f32, -half_t as f32))
                .friction(TABLE_FRICTION)
                .collision_groups(InteractionGroups::new(G_TABLE, G_OBJECTS | G_FINGERS, InteractionTestMode::And)),
            ground,
            &mut world.bodies,
        );
        world.colliders.insert_with_parent(
            ColliderBuilder::cuboid(10.0, 10.0, 0.5)
                .translation(Vector::new(0.0, 0.0, -1.25))
                .friction(TABLE_FRICTION)
                .collision_groups(InteractionGroups::new(G_TABLE, G_OBJECTS, InteractionTestMode::And)),
            ground,
            &mut world.bodies,
        );

        let mut objects = Vec::with_capacity(bodies.len());
        for (i, b) in bodies.iter().enumerate() {
            shapes::check(i, b)?;
            let body = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(to_pose(&b.pose))
                    .linear_damping(0.05)
                    .angular_damping(0.2)
                    .user_data(i as u128),
            );
            let (shape, local) = shapes::object_shape(b);
            let collider = world.colliders.insert_with_parent(
                ColliderBuilder::new(shape)
                    .position(local)
                    .mass(b.mass_kg as f32)
                    .friction(b.friction as f32)
                    .restitution(b.restitution as f32)
                    .collision_groups(InteractionGroups::new(G_OBJECTS, Group::ALL, InteractionTestMode::And)),
                body,
                &mut world.bodies,
            );
            objects.push((body, collider));
        }
        for j in 0..objects.len() {
            for i in 0..j {
                let (a, b) = (&world.colliders[objects[i].1], &world.colliders[objects[j].1]);
                let depth = rapier3d::parry::query::contact(a.position(), a.shape(), b.position(), b.shape(), 0.0)
                    .ok()
                    .flatten()
                    .map_or(0.0, |c| -f64::from(c.dist));
                if depth > MAX_OVERLAP_M {
                    return Err(PhysicsError {
                        message: format!(
                            "objects `{}` and `{}` overlap by {:.1} mm: the physics world needs solids apart (at most {:.0} mm)",
                            bodies[i].id,
                            bodies[j].id,
                            depth * 1e3,
                            MAX_OVERLAP_M * 1e3
                        ),
                        object: Some(j),
                        field: Some("position_m"),
                    });
                }
            }
        }

        // The arm: one kinematic body per shape, fingers apart.
        let finger_links = robot.finger_links();
        let shapes = robot.posed_shapes(q_rad, gripper_width_m);
        let tcp = robot.tcp_pose(q_rad);
        let mut links = Vec::new();
        for (k, s) in shapes.iter().enumerate() {
            if finger_links.contains(&s.link) {
                continue;
            }
            let body = world.bodies.insert(RigidBodyBuilder::kinematic_position_based().pose(to_pose(&s.T_base_shape)));
            let (shape, local) = robot_shape(&s.shape);
            let collider = world.colliders.insert_with_parent(
                ColliderBuilder::new(shape)
                    .position(local)
                    .friction(0.5)
                    .user_data(ROBOT_COLLIDER)
                    .collision_groups(InteractionGroups::new(G_LINKS, G_OBJECTS, InteractionTestMode::And)),
                body,
                &mut world.bodies,
            );
            links.push((body, collider, k));
        }
        let tcp_anchor = world.bodies.insert(RigidBodyBuilder::kinematic_position_based().pose(to_pose(&tcp)));

        // The fingers: where each finger's shapes sit at opening 0 and fully open gives
        // the direction it moves along (in the TCP frame).
        let finger_max_m = 0.5 * robot.max_gripper_width_m();
        let closed = robot.posed_shapes(q_rad, 0.0);
        let open = robot.posed_shapes(q_rad, 2.0 * finger_max_m);
        let tcp_inv = tcp.inverse();
        let mut fingers = Vec::new();
        for link in &finger_links {
            let idx: Vec<usize> = (0..closed.len()).filter(|&k| &closed[k].link == link).collect();
            let Some(&first) = idx.first() else { continue };
            let p0 = (tcp_inv * closed[first].T_base_shape).translation.vector;
            let p1 = (tcp_inv * open[first].T_base_shape).translation.vector;
            let axis = (p1 - p0).try_normalize(1e-9).unwrap_or_else(Vector3::y);
            let s0 = (0.5 * gripper_width_m).clamp(0.0, finger_max_m);
            // The finger body's frame: the TCP's orientation at the finger's place.
            let T_tcp_finger = Isometry3::from_parts(Translation3::from(p0 + axis * s0), UnitQuaternion::identity());
            let body = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(to_pose(&(tcp * T_tcp_finger)))
                    .gravity_scale(0.0)
                    .linear_damping(1.0)
                    .angular_damping(1.0),
            );
            let mut colliders = Vec::new();
            let mut finger_shapes = Vec::new();
            for &k in &idx {
                let T_tcp_shape0 = tcp_inv * closed[k].T_base_shape;
                let T_finger_shape = Isometry3::from_parts(
                    Translation3::from(T_tcp_shape0.translation.vector - p0),
                    T_tcp_shape0.rotation,
                );
                let (shape, local) = robot_shape(&closed[k].shape);
                let c = world.colliders.insert_with_parent(
                    ColliderBuilder::new(shape)
                        .position(to_pose(&T_finger_shape) * local)
                        .mass(FINGER_MASS_KG / idx.len() as f32)
                        .friction(FINGER_FRICTION)
                        .user_data(ROBOT_COLLIDER)
                        .collision_groups(InteractionGroups::new(
                            G_FINGERS,
                            G_OBJECTS | G_TABLE,
                            InteractionTestMode::And,
                        )),
                    body,
                    &mut world.bodies,
                );
                colliders.push(c);
                finger_shapes.push((k, T_finger_shape));
            }
            let joint = PrismaticJointBuilder::new(vec3(&axis))
                .local_anchor1(vec3(&p0))
                .local_anchor2(Vector::ZERO)
                .limits([0.0, finger_max_m as f32])
                .motor_model(MotorModel::ForceBased)
                .motor_position(s0 as f32, FINGER_STIFFNESS_N_M, FINGER_DAMPING_N_S_M)
                .motor_max_force(FINGER_MAX_FORCE_N as f32)
                .contacts_enabled(false);
            let joint = world.impulse_joints.insert(tcp_anchor, body, joint, true);
            fingers.push(Finger { body, colliders, joint, p0_tcp: p0, axis_tcp: axis, shapes: finger_shapes });
        }
        let mut link_poses: Vec<Pose> = links.iter().map(|(_, _, k)| to_pose(&shapes[*k].T_base_shape)).collect();
        link_poses.push(to_pose(&tcp));
        Ok(Self {
            world,
            objects,
            links,
            link_poses,
            tcp_anchor,
            fingers,
            table,
            finger_target_m: (0.5 * gripper_width_m).clamp(0.0, finger_max_m),
            finger_max_m,
            substeps,
            touched: vec![false; bodies.len()],
        })
    }

    /// Physics steps per control period.
    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    /// One control period: the links move from where the last period left them to their
    /// poses at `q_to` (each link's pose interpolated over the period: its translation
    /// linearly, its rotation by slerp), the finger motors' target moves toward half
    /// `gripper_target_m` at [`FINGER_SPEED_M_S`].
    pub fn step_period(&mut self, robot: &mut RobotModel, q_to: &[f64; ARM_DOF], gripper_target_m: f64) {
        let n = self.substeps;
        let dt = 1.0 / PHYSICS_RATE_HZ;
        let goal = (0.5 * gripper_target_m).clamp(0.0, self.finger_max_m);
        let from = std::mem::take(&mut self.link_poses);
        let to = self.poses_at(robot, q_to);
        self.touched.iter_mut().for_each(|t| *t = false);
        for k in 1..=n {
            let a = k as f32 / n as f32;
            let poses = from.iter().zip(&to).map(|(p0, p1)| {
                Pose::from_parts(p0.translation.lerp(p1.translation, a), p0.rotation.slerp(p1.rotation, a))
            });
            self.move_links(poses);
            let max_step = FINGER_SPEED_M_S * dt;
            self.finger_target_m += (goal - self.finger_target_m).clamp(-max_step, max_step);
            self.drive_fingers();
            self.world.step();
            self.mark_robot_contacts();
        }
        self.link_poses = to;
    }

    /// Marks the objects a robot collider touches now.
    fn mark_robot_contacts(&mut self) {
        let (world, touched) = (&self.world, &mut self.touched);
        for ((_, oc), t) in self.objects.iter().zip(touched.iter_mut()).filter(|(_, t)| !**t) {
            *t = world.narrow_phase.contact_pairs_with(*oc).any(|p| {
                let other = if p.collider1 == *oc { p.collider2 } else { p.collider1 };
                p.has_any_active_contact() && world.colliders.get(other).is_some_and(|c| c.user_data == ROBOT_COLLIDER)
            });
        }
    }

    /// Whether a robot collider (a link or a finger) touched object `i` during the last
    /// control period.
    pub fn touched_by_robot(&self, i: usize) -> bool {
        self.touched.get(i).copied().unwrap_or(false)
    }

    /// Steps with the arm holding `q_rad` until every object has settled or
    /// [`SETTLE_MAX_S`] passed; returns the simulated seconds it took (whole steps).
    pub fn settle(&mut self, robot: &mut RobotModel, q_rad: &[f64; ARM_DOF]) -> f64 {
        let max_steps = (SETTLE_MAX_S * PHYSICS_RATE_HZ).round() as u32;
        let mut steps = 0;
        let still = self.poses_at(robot, q_rad);
        self.move_links(still.iter().copied());
        self.link_poses = still;
        while steps < max_steps && !self.all_settled() {
            self.drive_fingers();
            self.world.step();
            steps += 1;
        }
        f64::from(steps) / PHYSICS_RATE_HZ
    }

    /// The links' poses (then the TCP's) at `q`.
    fn poses_at(&self, robot: &mut RobotModel, q: &[f64; ARM_DOF]) -> Vec<Pose> {
        let shapes = robot.posed_shapes(q, 2.0 * self.finger_target_m);
        let mut poses: Vec<Pose> = self
            .links
            .iter()
            .map(|(_, _, k)| shapes.get(*k).map_or(Pose::IDENTITY, |s| to_pose(&s.T_base_shape)))
            .collect();
        poses.push(to_pose(&robot.tcp_pose(q)));
        poses
    }

    /// Sends the kinematic links (then the TCP anchor) to `poses` by the next step.
    fn move_links(&mut self, poses: impl Iterator<Item = Pose>) {
        let bodies = self.links.iter().map(|(b, _, _)| *b).chain(std::iter::once(self.tcp_anchor));
        for (body, pose) in bodies.zip(poses) {
            if let Some(b) = self.world.bodies.get_mut(body) {
                b.set_next_kinematic_position(pose);
            }
        }
    }

    fn drive_fingers(&mut self) {
        for f in &self.fingers {
            if let Some(j) = self.world.impulse_joints.get_mut(f.joint, true) {
                j.data.set_motor_position(
                    JointAxis::LinX,
                    self.finger_target_m as f32,
                    FINGER_STIFFNESS_N_M,
                    FINGER_DAMPING_N_S_M,
                );
            }
        }
    }

    fn all_settled(&self) -> bool {
        self.objects.iter().all(|(b, _)| {
            self.world.bodies.get(*b).is_none_or(|b| {
                b.is_sleeping()
                    || (f64::from(b.linvel().length()) < SETTLED_LINEAR_M_S
                        && f64::from(b.angvel().length()) < SETTLED_ANGULAR_RAD_S)
            })
        })
    }

    /// Pose of object `i` (its footprint centre at its bottom, z up when upright).
    pub fn object_pose(&self, i: usize) -> Option<Isometry3<f64>> {
        let (b, _) = self.objects.get(i)?;
        self.world.bodies.get(*b).map(|b| from_pose(b.position()))
    }

    /// Speed of object `i`'s centre of mass, m/s.
    pub fn object_speed_m_s(&self, i: usize) -> Option<f64> {
        let (b, _) = self.objects.get(i)?;
        self.world.bodies.get(*b).map(|b| f64::from(b.linvel().length()))
    }

    /// Puts object `i` at `pose` at rest (a person placing it).
    pub fn set_object_pose(&mut self, i: usize, pose: &Isometry3<f64>) {
        if let Some(b) = self.objects.get(i).and_then(|(b, _)| self.world.bodies.get_mut(*b)) {
            b.set_position(to_pose(pose), true);
            b.set_linvel(Vector::ZERO, true);
            b.set_angvel(Vector::ZERO, true);
        }
    }

    /// How far finger `f` is from closed, along its axis.
    fn finger_opening_m(&self, f: &Finger) -> Option<f64> {
        let anchor = from_pose(self.world.bodies.get(self.tcp_anchor)?.position());
        let b = self.world.bodies.get(f.body)?;
        let p = (anchor.inverse() * from_pose(b.position())).translation.vector;
        Some((p - f.p0_tcp).dot(&f.axis_tcp).max(0.0))
    }

    /// The measured opening: the sum of both fingers' displacements from closed.
    pub fn gripper_width_m(&self) -> f64 {
        self.fingers.iter().filter_map(|f| self.finger_opening_m(f)).sum()
    }

    /// `T_base_shape` of every finger shape, by its index in `posed_shapes`.
    pub fn finger_shape_poses(&self) -> Vec<(usize, Isometry3<f64>)> {
        self.fingers
            .iter()
            .filter_map(|f| {
                let T_base_finger = from_pose(self.world.bodies.get(f.body)?.position());
                Some(f.shapes.iter().map(move |(k, T)| (*k, T_base_finger * T)).collect::<Vec<_>>())
            })
            .flatten()
            .collect()
    }

    fn touching(&self, a: ColliderHandle, b: ColliderHandle) -> bool {
        self.world.narrow_phase.contact_pair(a, b).is_some_and(|p| p.has_any_active_contact())
    }

    /// The object every finger touches while the motors squeeze (their target closer
    /// than the fingers are: open fingers that brush an object hold nothing), if any.
    pub fn held(&self) -> Option<usize> {
        if self.fingers.len() < 2 {
            return None;
        }
        let squeezing = self
            .fingers
            .iter()
            .all(|f| self.finger_opening_m(f).is_some_and(|s| self.finger_target_m < s - SQUEEZE_MARGIN_M));
        if !squeezing {
            return None;
        }
        self.objects
            .iter()
            .position(|(_, oc)| self.fingers.iter().all(|f| f.colliders.iter().any(|fc| self.touching(*fc, *oc))))
    }

    /// What object `i` rests on: the object (or the table, `Some(None)`) it touches from
    /// above, the highest such contact; `None` when it touches nothing below it.
    pub fn support_of(&self, i: usize) -> Option<Option<usize>> {
        let (_, oc) = self.objects.get(i)?;
        let mut best: Option<(f32, Option<usize>)> = None;
        for pair in self.world.narrow_phase.contact_pairs_with(*oc) {
            if !pair.has_any_active_contact() {
                continue;
            }
            let (other, sign) = if pair.collider1 == *oc { (pair.collider2, -1.0) } else { (pair.collider1, 1.0) };
            let support = if other == self.table {
                None
            } else if let Some(j) = self.objects.iter().position(|(_, c)| *c == other) {
                Some(j)
            } else {
                continue;
            };
            for m in pair.manifolds() {
                // The normal points from collider1 to collider2: turned so that it points
                // from the other collider into this object.
                let up = sign * m.data.normal.z;
                if up < 0.5 {
                    continue;
                }
                for c in &m.data.solver_contacts {
                    let (p1, p2) = m.data.solver_contact_world_points(c, &self.world.bodies);
                    let z = 0.5 * (p1.z + p2.z);
                    if best.is_none_or(|(bz, _)| z > bz) {
                        best = Some((z, support));
                    }
                }
            }
        }
        best.map(|(_, s)| s)
    }

    /// Whether every body's state is finite.
    pub fn is_finite(&self) -> bool {
        self.objects.iter().all(|(b, _)| {
            self.world.bodies.get(*b).is_some_and(|b| {
                let p = b.position();
                p.translation.is_finite() && p.rotation.is_finite() && b.linvel().is_finite()
            })
        })
    }
}
