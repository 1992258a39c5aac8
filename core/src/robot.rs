//! The robot model: a URDF loaded with `urdf-rs`, posed with `k`.
//!
//! It answers what the world, the skill and the safety filter all need: joint and
//! velocity limits, forward kinematics of every link, the tool centre point, inverse
//! kinematics, and the robot's primitive geometry posed in the base frame (for the
//! renderer and for the skill's silhouette). The embedded Panda (`assets/panda.urdf`) is
//! written from the public kinematic parameters of franka_description.

use std::path::Path;

use k::nalgebra::{Isometry3, Vector3};
use k::InverseKinematicsSolver;
use serde::{Deserialize, Serialize};

/// The embedded Franka Panda URDF.
pub const PANDA_URDF: &str = include_str!("../assets/panda.urdf");

/// Number of arm joints the wire protocol carries.
pub const ARM_DOF: usize = 7;

/// What went wrong with a robot description or a kinematic query.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    #[error("URDF {source_name}: {message}")]
    Urdf { source_name: String, message: String },
    #[error("URDF {source_name}: joint `{joint}` is missing (the arm needs {expected})")]
    MissingJoint { source_name: String, joint: String, expected: String },
    #[error("URDF {source_name}: link `{link}` is missing")]
    MissingLink { source_name: String, link: String },
    #[error(
        "URDF {source_name}: joint `{joint}` must be revolute or prismatic with limits (lower < upper, velocity > 0)"
    )]
    BadJoint { source_name: String, joint: String },
    #[error("joint {index} (`{joint}`): {value} rad is outside [{lower}, {upper}]")]
    OutOfLimits { index: usize, joint: String, value: f64, lower: f64, upper: f64 },
    #[error("joint {index} (`{joint}`): value is not finite")]
    NotFinite { index: usize, joint: String },
    #[error("the robot's joints are {got}; this model's arm is {expected} (the same names, in URDF order)")]
    JointNames { expected: String, got: String },
    #[error("joint `{joint}`: this model allows [{}, {}] rad, the robot [{}, {}] rad: nothing is allowed by both", mine[0], mine[1], theirs[0], theirs[1])]
    DisjointLimits { joint: String, mine: [f64; 2], theirs: [f64; 2] },
    #[error("inverse kinematics did not converge: {0}")]
    Ik(String),
}

/// Position and velocity limits of one joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointLimit {
    pub name: String,
    pub lower_rad: f64,
    pub upper_rad: f64,
    pub velocity_rad_s: f64,
}

/// Which joints and links of a URDF make up the arm and gripper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArmSpec {
    pub arm_joints: Vec<String>,
    /// A prismatic finger joint; gripper width = 2 x its position.
    pub finger_joint: Option<String>,
    pub tcp_link: String,
    pub flange_link: String,
}

impl ArmSpec {
    pub fn panda() -> Self {
        Self {
            arm_joints: (1..=7).map(|i| format!("panda_joint{i}")).collect(),
            finger_joint: Some("panda_finger_joint1".into()),
            tcp_link: "panda_hand_tcp".into(),
            flange_link: "panda_link8".into(),
        }
    }
}

/// A primitive solid, centred on its own frame; cylinders along local z (URDF).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Shape {
    Box { size_m: [f64; 3] },
    Cylinder { radius_m: f64, length_m: f64 },
    Sphere { radius_m: f64 },
}

/// One piece of robot geometry posed in the base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct PosedShape {
    pub link: String,
    pub shape: Shape,
    pub T_base_shape: Isometry3<f64>,
}

#[derive(Debug, Clone)]
struct LinkVisual {
    link: String,
    shape: Shape,
    T_link_shape: Isometry3<f64>,
}

/// A loaded robot: the `k` chain, the limits and the visual geometry.
pub struct RobotModel {
    source_name: String,
    /// The URDF text it was loaded from (served in `robot/info`).
    xml: std::sync::Arc<str>,
    urdf: urdf_rs::Robot,
    spec: ArmSpec,
    chain: k::Chain<f64>,
    tcp: k::SerialChain<f64>,
    limits: Vec<JointLimit>,
    finger_limit: Option<JointLimit>,
    /// Joints that mimic the finger joint: (name, multiplier, offset).
    finger_mimics: Vec<(String, f64, f64)>,
    visuals: Vec<LinkVisual>,
}

impl std::fmt::Debug for RobotModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RobotModel").field("source", &self.source_name).field("spec", &self.spec).finish()
    }
}

impl Clone for RobotModel {
    fn clone(&self) -> Self {
        // `k` nodes share state through Arc: rebuild the chain so clones pose independently.
        // Provable invariant: the same URDF and spec loaded successfully once.
        #[allow(clippy::expect_used)]
        let mut c = Self::from_urdf(self.urdf.clone(), self.xml.clone(), &self.source_name, self.spec.clone())
            .expect("reloading a loaded URDF");
        // Limits may have been restricted since loading ([`RobotModel::restrict_limits`]).
        c.limits.clone_from(&self.limits);
        c
    }
}

fn isometry(origin: &urdf_rs::Pose) -> Isometry3<f64> {
    k::urdf::isometry_from(origin)
}

impl RobotModel {
    /// The embedded Franka Panda.
    pub fn panda() -> Result<Self, RobotError> {
        Self::from_urdf_str(PANDA_URDF, "embedded panda.urdf", ArmSpec::panda())
    }

    pub fn from_urdf_file(path: &Path, spec: ArmSpec) -> Result<Self, RobotError> {
        let name = path.display().to_string();
        let xml = std::fs::read_to_string(path)
            .map_err(|e| RobotError::Urdf { source_name: name.clone(), message: e.to_string() })?;
        Self::from_urdf_str(&xml, &name, spec)
    }

    pub fn from_urdf_str(xml: &str, source_name: &str, spec: ArmSpec) -> Result<Self, RobotError> {
        let urdf = urdf_rs::read_from_string(xml)
            .map_err(|e| RobotError::Urdf { source_name: source_name.into(), message: e.to_string() })?;
        Self::from_urdf(urdf, xml.into(), source_name, spec)
    }

    fn from_urdf(
        urdf: urdf_rs::Robot,
        xml: std::sync::Arc<str>,
        source_name: &str,
        spec: ArmSpec,
    ) -> Result<Self, RobotError> {
        let src = || source_name.to_owned();
        // `k` panics on a mimic that names no joint: check first.
        for j in &urdf.joints {
            if let Some(m) = &j.mimic {
                if !urdf.joints.iter().any(|o| o.name == m.joint) {
                    return Err(RobotError::MissingJoint {
                        source_name: src(),
                        joint: m.joint.clone(),
                        expected: format!("the joint that `{}` mimics", j.name),
                    });
                }
            }
        }
        let limit_of = |name: &str| -> Result<JointLimit, RobotError> {
            let j = urdf.joints.iter().find(|j| j.name == name).ok_or_else(|| RobotError::MissingJoint {
                source_name: src(),
                joint: name.into(),
                expected: spec.arm_joints.join(", "),
            })?;
            let movable = matches!(j.joint_type, urdf_rs::JointType::Revolute | urdf_rs::JointType::Prismatic);
            if !movable || j.limit.lower >= j.limit.upper || j.limit.velocity <= 0.0 {
                return Err(RobotError::BadJoint { source_name: src(), joint: name.into() });
            }
            Ok(JointLimit {
                name: name.into(),
                lower_rad: j.limit.lower,
                upper_rad: j.limit.upper,
                velocity_rad_s: j.limit.velocity,
            })
        };
        let limits = spec.arm_joints.iter().map(|n| limit_of(n)).collect::<Result<Vec<_>, _>>()?;
        if limits.len() != ARM_DOF {
            return Err(RobotError::Urdf {
                source_name: src(),
                message: format!("the arm must have {ARM_DOF} joints, the spec names {}", limits.len()),
            });
        }
        let finger_limit = spec.finger_joint.as_deref().map(limit_of).transpose()?;
        for link in [&spec.tcp_link, &spec.flange_link] {
            if !urdf.links.iter().any(|l| &l.name == link) {
                return Err(RobotError::MissingLink { source_name: src(), link: link.clone() });
            }
        }
        let mut visuals = Vec::new();
        for link in &urdf.links {
            for v in &link.visual {
                let shape = match &v.geometry {
                    urdf_rs::Geometry::Box { size } => Shape::Box { size_m: [size[0], size[1], size[2]] },
                    urdf_rs::Geometry::Cylinder { radius, length } => {
                        Shape::Cylinder { radius_m: *radius, length_m: *length }
                    }
                    urdf_rs::Geometry::Capsule { radius, length } => {
                        Shape::Cylinder { radius_m: *radius, length_m: *length + 2.0 * radius }
                    }
                    urdf_rs::Geometry::Sphere { radius } => Shape::Sphere { radius_m: *radius },
                    urdf_rs::Geometry::Mesh { filename, .. } => {
                        tracing::warn!(link = %link.name, %filename, "mesh visuals are not rendered; use primitives");
                        continue;
                    }
                };
                visuals.push(LinkVisual { link: link.name.clone(), shape, T_link_shape: isometry(&v.origin) });
            }
        }
        let finger_mimics = urdf
            .joints
            .iter()
            .filter_map(|j| {
                let m = j.mimic.as_ref()?;
                (Some(&m.joint) == spec.finger_joint.as_ref())
                    .then(|| (j.name.clone(), m.multiplier.unwrap_or(1.0), m.offset.unwrap_or(0.0)))
            })
            .collect();
        let chain = k::Chain::<f64>::from(&urdf);
        let tcp_node = chain
            .find_link(&spec.tcp_link)
            .ok_or_else(|| RobotError::MissingLink { source_name: src(), link: spec.tcp_link.clone() })?;
        let tcp = k::SerialChain::from_end(tcp_node);
        Ok(Self {
            source_name: source_name.into(),
            xml,
            urdf,
            spec,
            chain,
            tcp,
            limits,
            finger_limit,
            finger_mimics,
            visuals,
        })
    }

    pub fn spec(&self) -> &ArmSpec {
        &self.spec
    }

    pub fn limits(&self) -> &[JointLimit] {
        &self.limits
    }

    /// The `name` of the URDF's `<robot>` element.
    pub fn name(&self) -> &str {
        &self.urdf.name
    }

    /// The URDF text the model was loaded from.
    pub fn urdf_text(&self) -> &str {
        &self.xml
    }

    /// Where the URDF came from (a path, or `embedded panda.urdf`).
    pub fn source_name(&self) -> &str {
        &self.source_name
    }

    /// Narrows the arm's limits to those of `robot` (the joints a robot advertises, in
    /// URDF order): afterwards every limit is the intersection of the two, so that IK,
    /// paths and clamping stay inside what both the model and the robot allow. The joint
    /// names must be the arm's, in order. Returns what changed, one line per limit.
    pub fn restrict_limits(&mut self, robot: &[JointLimit]) -> Result<Vec<String>, RobotError> {
        let names: Vec<&str> = robot.iter().map(|j| j.name.as_str()).collect();
        if names != self.spec.arm_joints.iter().map(String::as_str).collect::<Vec<_>>() {
            return Err(RobotError::JointNames {
                expected: self.spec.arm_joints.join(", "),
                got: if names.is_empty() { "none".into() } else { names.join(", ") },
            });
        }
        let mut changes = Vec::new();
        for (mine, theirs) in self.limits.iter_mut().zip(robot) {
            let lower = mine.lower_rad.max(theirs.lower_rad);
            let upper = mine.upper_rad.min(theirs.upper_rad);
            let velocity = mine.velocity_rad_s.min(theirs.velocity_rad_s);
            if !(lower < upper && velocity > 0.0 && velocity.is_finite()) {
                return Err(RobotError::DisjointLimits {
                    joint: mine.name.clone(),
                    mine: [mine.lower_rad, mine.upper_rad],
                    theirs: [theirs.lower_rad, theirs.upper_rad],
                });
            }
            if lower != mine.lower_rad || upper != mine.upper_rad || velocity != mine.velocity_rad_s {
                changes.push(format!(
                    "`{}`: [{:.4}, {:.4}] rad, {:.3} rad/s -> [{lower:.4}, {upper:.4}] rad, {velocity:.3} rad/s",
                    mine.name, mine.lower_rad, mine.upper_rad, mine.velocity_rad_s
                ));
                *mine = JointLimit {
                    name: mine.name.clone(),
                    lower_rad: lower,
                    upper_rad: upper,
                    velocity_rad_s: velocity,
                };
            }
        }
        Ok(changes)
    }

    /// The links the finger joint moves: its own child link and those of the joints that
    /// mimic it.
    pub fn finger_links(&self) -> Vec<String> {
        let Some(finger) = &self.spec.finger_joint else { return Vec::new() };
        self.urdf
            .joints
            .iter()
            .filter(|j| &j.name == finger || self.finger_mimics.iter().any(|(m, _, _)| m == &j.name))
            .map(|j| j.child.link.clone())
            .collect()
    }

    /// The largest gripper width (both fingers open), metres; 0 without a gripper.
    pub fn max_gripper_width_m(&self) -> f64 {
        self.finger_limit.as_ref().map_or(0.0, |l| 2.0 * l.upper_rad)
    }

    /// Checks that every joint value is finite and inside its limits.
    pub fn check_limits(&self, q_rad: &[f64; ARM_DOF]) -> Result<(), RobotError> {
        for (index, (q, l)) in q_rad.iter().zip(&self.limits).enumerate() {
            if !q.is_finite() {
                return Err(RobotError::NotFinite { index, joint: l.name.clone() });
            }
            if *q < l.lower_rad || *q > l.upper_rad {
                return Err(RobotError::OutOfLimits {
                    index,
                    joint: l.name.clone(),
                    value: *q,
                    lower: l.lower_rad,
                    upper: l.upper_rad,
                });
            }
        }
        Ok(())
    }

    /// Clamps joint values into their limits.
    pub fn clamp(&self, q_rad: &[f64; ARM_DOF]) -> [f64; ARM_DOF] {
        let mut out = *q_rad;
        for (q, l) in out.iter_mut().zip(&self.limits) {
            *q = q.clamp(l.lower_rad, l.upper_rad);
        }
        out
    }

    fn set(&mut self, q_rad: &[f64; ARM_DOF], gripper_width_m: f64) {
        for (name, q) in self.spec.arm_joints.iter().zip(q_rad) {
            if let Some(node) = self.chain.find(name) {
                node.set_joint_position_unchecked(*q);
            }
        }
        if let Some(f) = &self.spec.finger_joint {
            if let Some(node) = self.chain.find(f) {
                let upper = self.finger_limit.as_ref().map_or(0.0, |l| l.upper_rad);
                let finger = (0.5 * gripper_width_m).clamp(0.0, upper);
                node.set_joint_position_unchecked(finger);
                // Mimic joints are set by hand: `k` applies mimics only through whole-chain setters.
                for (name, multiplier, offset) in &self.finger_mimics {
                    if let Some(m) = self.chain.find(name) {
                        m.set_joint_position_unchecked(finger * multiplier + offset);
                    }
                }
            }
        }
        self.chain.update_transforms();
    }

    fn link_transform(&self, link: &str) -> Option<Isometry3<f64>> {
        self.chain.find_link(link).and_then(|n| n.world_transform())
    }

    /// `T_base_link` of one link at a configuration.
    pub fn link_pose(&mut self, q_rad: &[f64; ARM_DOF], gripper_width_m: f64, link: &str) -> Option<Isometry3<f64>> {
        self.set(q_rad, gripper_width_m);
        self.link_transform(link)
    }

    /// `T_base_tcp`.
    pub fn tcp_pose(&mut self, q_rad: &[f64; ARM_DOF]) -> Isometry3<f64> {
        let link = self.spec.tcp_link.clone();
        self.link_pose(q_rad, 0.0, &link).unwrap_or_else(Isometry3::identity)
    }

    /// `T_base_flange`.
    pub fn flange_pose(&mut self, q_rad: &[f64; ARM_DOF]) -> Isometry3<f64> {
        let link = self.spec.flange_link.clone();
        self.link_pose(q_rad, 0.0, &link).unwrap_or_else(Isometry3::identity)
    }

    /// Every visual primitive of the robot posed in the base frame. The visual origin is
    /// composed with the link's own world transform here (openrr/k#175: `k` would use
    /// the parent's).
    pub fn posed_shapes(&mut self, q_rad: &[f64; ARM_DOF], gripper_width_m: f64) -> Vec<PosedShape> {
        self.set(q_rad, gripper_width_m);
        self.visuals
            .iter()
            .filter_map(|v| {
                let t_base_link = self.link_transform(&v.link)?;
                Some(PosedShape { link: v.link.clone(), shape: v.shape, T_base_shape: t_base_link * v.T_link_shape })
            })
            .collect()
    }

    /// Joint positions that put the TCP at `target` (`T_base_tcp`), searched from `seed`.
    /// Tries the seed first, then a few perturbed seeds; the answer is inside the limits.
    pub fn ik_tcp(&mut self, target: &Isometry3<f64>, seed: &[f64; ARM_DOF]) -> Result<[f64; ARM_DOF], RobotError> {
        let solver = k::JacobianIkSolver::new(0.0005, 0.005, 0.5, 200);
        let mut last_err = String::new();
        let offsets: [f64; 5] = [0.0, 0.3, -0.3, 0.6, -0.6];
        for (attempt, off) in offsets.iter().enumerate() {
            let mut s = *seed;
            if attempt > 0 {
                // Deterministic perturbation of the redundant joints.
                s[0] += off * 0.3;
                s[2] += off;
                s[4] -= off;
            }
            let s = self.clamp(&s);
            self.set(&s, 0.0);
            match solver.solve(&self.tcp, target) {
                Ok(()) => {
                    let q = self.arm_positions();
                    if self.check_limits(&q).is_ok() {
                        let reached = self.tcp_pose(&q);
                        let dp = (reached.translation.vector - target.translation.vector).norm();
                        if dp < 2e-3 {
                            return Ok(q);
                        }
                        last_err = format!("residual {dp:.4} m");
                    } else {
                        last_err = "solution outside joint limits".into();
                    }
                }
                Err(e) => last_err = e.to_string(),
            }
        }
        Err(RobotError::Ik(last_err))
    }

    fn arm_positions(&self) -> [f64; ARM_DOF] {
        let mut q = [0.0; ARM_DOF];
        for (out, name) in q.iter_mut().zip(&self.spec.arm_joints) {
            *out = self.chain.find(name).and_then(|n| n.joint_position()).unwrap_or(0.0);
        }
        q
    }

    /// A joint-space straight line from `from` to `to` sampled every `dt_s`, slow enough
    /// that every joint stays within `speed_fraction` of its velocity limit. The last
    /// sample is `to`; `from` itself is not included.
    pub fn joint_path(
        &self,
        from: &[f64; ARM_DOF],
        to: &[f64; ARM_DOF],
        dt_s: f64,
        speed_fraction: f64,
    ) -> Vec<[f64; ARM_DOF]> {
        let mut steps = 1usize;
        for (j, l) in self.limits.iter().enumerate() {
            let per_step = l.velocity_rad_s * speed_fraction.clamp(1e-3, 1.0) * dt_s;
            let need = ((to[j] - from[j]).abs() / per_step).ceil();
            if need.is_finite() {
                steps = steps.max(need as usize);
            }
        }
        (1..=steps)
            .map(|k| {
                let a = k as f64 / steps as f64;
                let mut q = [0.0; ARM_DOF];
                for j in 0..ARM_DOF {
                    q[j] = from[j] + a * (to[j] - from[j]);
                }
                q
            })
            .collect()
    }

    /// The TCP's position for a quick reachability check.
    pub fn tcp_position(&mut self, q_rad: &[f64; ARM_DOF]) -> Vector3<f64> {
        self.tcp_pose(q_rad).translation.vector
    }
}

/// The Panda's "ready" configuration.
pub const PANDA_READY_Q: [f64; ARM_DOF] = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * std::f64::consts::FRAC_PI_4,
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_4,
];

#[cfg(test)]
mod tests {
    use super::*;
    use k::nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn flange_at_ready_matches_franka() {
        let mut robot = RobotModel::panda().unwrap();
        let p = robot.flange_pose(&PANDA_READY_Q).translation.vector;
        assert!((p - Vector3::new(0.3070, 0.0, 0.5903)).norm() < 1e-3, "flange at {p:?}");
        // The TCP is 0.1034 m below the flange, pointing down.
        let tcp = robot.tcp_pose(&PANDA_READY_Q);
        assert!((tcp.translation.vector - Vector3::new(0.3070, 0.0, 0.5903 - 0.1034)).norm() < 1e-3);
        let z = tcp.rotation * Vector3::z();
        assert!((z - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-6);
    }

    #[test]
    fn limits_are_checked_by_name() {
        let robot = RobotModel::panda().unwrap();
        let mut q = PANDA_READY_Q;
        assert!(robot.check_limits(&q).is_ok());
        q[3] = 0.1;
        let err = robot.check_limits(&q).unwrap_err().to_string();
        assert!(err.contains("joint 3") && err.contains("panda_joint4"), "{err}");
        q[3] = f64::NAN;
        assert!(matches!(robot.check_limits(&q), Err(RobotError::NotFinite { index: 3, .. })));
        assert_eq!(robot.limits()[4].velocity_rad_s, 2.61);
        assert!((robot.max_gripper_width_m() - 0.08).abs() < 1e-12);
    }

    #[test]
    fn ik_reaches_a_top_down_grasp() {
        let mut robot = RobotModel::panda().unwrap();
        let down = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        for (x, y, z) in [(0.5, 0.1, 0.1), (0.4, -0.2, 0.05), (0.6, 0.0, 0.2)] {
            let target = Isometry3::from_parts(Translation3::new(x, y, z), down);
            let q = robot.ik_tcp(&target, &PANDA_READY_Q).unwrap();
            let reached = robot.tcp_pose(&q);
            assert!((reached.translation.vector - target.translation.vector).norm() < 2e-3);
            assert!(reached.rotation.angle_to(&target.rotation) < 0.01);
        }
    }

    #[test]
    fn visuals_follow_their_own_link() {
        let mut robot = RobotModel::panda().unwrap();
        let shapes = robot.posed_shapes(&PANDA_READY_Q, 0.08);
        let hand = shapes.iter().find(|s| s.link == "panda_hand").unwrap();
        let flange = robot.flange_pose(&PANDA_READY_Q);
        // Hand box origin is 0.028 m along the flange z axis.
        let expect = flange * k::nalgebra::Point3::new(0.0, 0.0, 0.028);
        assert!((hand.T_base_shape.translation.vector - expect.coords).norm() < 1e-9);
        let fingers: Vec<_> = shapes.iter().filter(|s| s.link.contains("finger")).collect();
        assert_eq!(fingers.len(), 2);
        let gap = (fingers[0].T_base_shape.translation.vector - fingers[1].T_base_shape.translation.vector).norm();
        // Finger boxes sit 6 mm outside each finger's inner face: 0.08 + 2 * 0.006 apart.
        assert!((gap - 0.092).abs() < 1e-6, "gap {gap}");
    }

    #[test]
    fn joint_path_respects_velocity() {
        let robot = RobotModel::panda().unwrap();
        let mut to = PANDA_READY_Q;
        to[0] += 1.0;
        to[5] -= 0.3;
        let path = robot.joint_path(&PANDA_READY_Q, &to, 0.1, 0.5);
        assert_eq!(*path.last().unwrap(), to);
        let mut prev = PANDA_READY_Q;
        for q in &path {
            for j in 0..ARM_DOF {
                assert!((q[j] - prev[j]).abs() / 0.1 <= robot.limits()[j].velocity_rad_s * 0.5 + 1e-9);
            }
            prev = *q;
        }
    }

    #[test]
    fn bad_urdf_is_named() {
        let err = RobotModel::from_urdf_str("<robot name=\"x\"></robot>", "x.urdf", ArmSpec::panda()).unwrap_err();
        assert!(err.to_string().contains("x.urdf") && err.to_string().contains("panda_joint1"), "{err}");
        let err = RobotModel::from_urdf_str("<robot", "y.urdf", ArmSpec::panda()).unwrap_err();
        assert!(err.to_string().starts_with("URDF y.urdf"), "{err}");
    }
}
