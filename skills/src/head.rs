//! Action heads: observation + operation -> a chunk of H absolute joint-position
//! targets with gripper commands.
//!
//! The [`ExpertHead`] plans from the observation alone (the grounded 3D boxes decoded
//! from the detection descriptors, and the joint state): approach, descend, grasp, lift,
//! transfer, place, release, retreat, with IK from `k` and joint-space paths within the
//! velocity limits. It never reads simulator truth, so a wrong box becomes a wrong grasp,
//! and it names failures from what it can observe (a gripper closed to zero width has
//! missed; an object whose box stays behind while the gripper rises was dropped).

use gam_core::geometry::{rotation_from_6d, OrientedBox3};
use gam_core::nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use gam_core::robot::{RobotModel, ARM_DOF};
use gam_core::skill_wire::{FailureCause, Phase};
use gam_core::wire::ActionTarget;

use crate::observation::{DescriptorLayout, Observation, POINT_FEATURE_DIM};

/// What the head is asked, besides the observation.
#[derive(Debug, Clone, Copy)]
pub struct HeadContext<'a> {
    pub operation: &'a str,
    pub q_rad: [f64; ARM_DOF],
    pub gripper_width_m: f64,
    pub control_period_s: f64,
}

/// What the head answers.
#[derive(Debug, Clone, PartialEq)]
pub enum HeadOutput {
    /// H targets (the skill executes the first n of them) in a phase.
    Chunk {
        targets: Vec<ActionTarget>,
        phase: Phase,
    },
    /// The sub-task is complete.
    Done,
    Failed {
        cause: FailureCause,
        message: String,
    },
}

/// An action head. One instance serves one goal (it may keep state across queries).
pub trait ActionHead: Send {
    fn name(&self) -> &str;
    /// Chunk length H.
    fn horizon(&self) -> usize;
    fn act(&mut self, obs: &Observation, ctx: &HeadContext<'_>) -> HeadOutput;
}

/// The 3D box a detection descriptor encodes (centre, extents, 6D rotation), read at the
/// offsets of the observation's documented layout.
fn descriptor_box(descriptor: &[f32], fourier_freqs: usize) -> Option<OrientedBox3> {
    let layout = DescriptorLayout::new(fourier_freqs);
    if descriptor.len() != layout.len {
        return None;
    }
    let f = |i: usize| f64::from(descriptor[i]);
    let centre = Vector3::new(f(layout.center), f(layout.center + 1), f(layout.center + 2));
    let extents = Vector3::new(f(layout.extents), f(layout.extents + 1), f(layout.extents + 2));
    let mut r6 = [0.0; 6];
    for (k, r) in r6.iter_mut().enumerate() {
        *r = f(layout.rotation_6d + k);
    }
    let rot = rotation_from_6d(&r6)?;
    Some(OrientedBox3::new(centre, extents, rot))
}

/// What the operation text asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Operation {
    /// Pick the object and place it on / in the destination.
    PickPlace,
    /// Pick the object up and hold it above the table.
    PickUp,
}

impl Operation {
    /// Reads the operation from its text: "place", "put", "move ... to/into/on", "sort"
    /// and "restore" need a destination; "pick up", "lift" or "grab" alone holds.
    pub fn parse(text: &str, has_destination: bool) -> Operation {
        let t = text.to_lowercase();
        let placing = ["place", "put", "move", "sort", "restore", "drop", "set"].iter().any(|w| t.contains(w));
        if placing || has_destination {
            Operation::PickPlace
        } else {
            Operation::PickUp
        }
    }
}

/// Tunables of the expert.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertConfig {
    pub horizon: usize,
    /// Share of each joint's velocity limit used.
    pub speed_fraction: f64,
    /// Approach height above the object's top.
    pub approach_above_m: f64,
    /// Carry height of the object's bottom above the destination's top.
    pub carry_above_m: f64,
    /// Release height of the object's bottom above the destination's top.
    pub release_above_m: f64,
    /// A waypoint counts as reached within this distance.
    pub reached_tol_m: f64,
    /// Below this width the gripper holds nothing.
    pub empty_width_m: f64,
    /// An object box farther than this from the TCP is not in the hand.
    pub in_hand_tol_m: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            horizon: 16,
            speed_fraction: 0.5,
            approach_above_m: 0.10,
            carry_above_m: 0.10,
            release_above_m: 0.015,
            reached_tol_m: 0.004,
            empty_width_m: 0.002,
            in_hand_tol_m: 0.06,
        }
    }
}

/// The scripted expert head.
#[derive(Debug)]
pub struct ExpertHead {
    robot: RobotModel,
    config: ExpertConfig,
    phase: Phase,
    /// The last grounded box per slot (a target occluded by the arm keeps its last box).
    last: Vec<Option<OrientedBox3>>,
    yaw_rad: f64,
    /// The object as grasped (its box at grasp time).
    grasped: Option<OrientedBox3>,
    /// Gripper commands issued in the current grasp / release phase.
    commanded: bool,
    /// Where the retreat ends, fixed when it starts.
    retreat_to: Option<Isometry3<f64>>,
    /// The destination box carried to: a new grounding replaces it only when it is the
    /// same thing (footprint within [`DEST_SIZE_RATIO`]), so that a grounding of what lies
    /// inside a container does not turn the goal into a smaller, lower box half-way.
    dest: Option<OrientedBox3>,
}

/// How much a destination's footprint may change between queries and still be the same
/// destination (ratio of the larger to the smaller side, per axis).
const DEST_SIZE_RATIO: f64 = 1.5;

/// Whether `b` has about the footprint of `a` (same sides up to [`DEST_SIZE_RATIO`],
/// either way round).
fn same_footprint(a: &OrientedBox3, b: &OrientedBox3) -> bool {
    let (ea, eb) = (a.extents(), b.extents());
    let ratio = |x: f64, y: f64| x.max(y) / x.min(y).max(1e-6);
    let (a0, a1) = (ea.x.max(ea.y), ea.x.min(ea.y));
    let (b0, b1) = (eb.x.max(eb.y), eb.x.min(eb.y));
    ratio(a0, b0) <= DEST_SIZE_RATIO && ratio(a1, b1) <= DEST_SIZE_RATIO
}

impl ExpertHead {
    pub fn new(robot: RobotModel, config: ExpertConfig) -> Self {
        Self {
            robot,
            config,
            phase: Phase::Grounding,
            last: Vec::new(),
            yaw_rad: 0.0,
            grasped: None,
            commanded: false,
            retreat_to: None,
            dest: None,
        }
    }

    fn top_down(p: Vector3<f64>, yaw_rad: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(p),
            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad)
                * UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
        )
    }

    /// The box's yaw folded into (-pi/4, pi/4] (boxes are symmetric under quarter turns).
    fn grasp_yaw(b: &OrientedBox3) -> f64 {
        let x = b.rotation() * Vector3::x();
        let q = std::f64::consts::FRAC_PI_2;
        let mut yaw = x.y.atan2(x.x);
        while yaw > q / 2.0 {
            yaw -= q;
        }
        while yaw <= -q / 2.0 {
            yaw += q;
        }
        yaw
    }

    fn fail(cause: FailureCause, message: impl Into<String>) -> HeadOutput {
        HeadOutput::Failed { cause, message: message.into() }
    }

    /// H targets moving the TCP towards `goal`, or `None` when it is already there.
    fn plan(
        &mut self,
        ctx: &HeadContext<'_>,
        goal: &Isometry3<f64>,
        gripper_m: f64,
    ) -> Result<Option<Vec<ActionTarget>>, HeadOutput> {
        let tcp = self.robot.tcp_pose(&ctx.q_rad);
        if (tcp.translation.vector - goal.translation.vector).norm() < self.config.reached_tol_m {
            return Ok(None);
        }
        let q_goal = self.robot.ik_tcp(goal, &ctx.q_rad).map_err(|e| {
            let p = goal.translation.vector;
            Self::fail(
                FailureCause::Unreachable,
                format!("no IK solution for the TCP at ({:.3}, {:.3}, {:.3}): {e}", p.x, p.y, p.z),
            )
        })?;
        let mut path = self.robot.joint_path(&ctx.q_rad, &q_goal, ctx.control_period_s, self.config.speed_fraction);
        path.truncate(self.config.horizon);
        let last = path.last().copied().unwrap_or(ctx.q_rad);
        path.resize(self.config.horizon, last);
        Ok(Some(path.into_iter().map(|q| ActionTarget { q_rad: q, gripper_width_m: gripper_m }).collect()))
    }

    fn hold(&self, ctx: &HeadContext<'_>, gripper_m: f64) -> Vec<ActionTarget> {
        vec![ActionTarget { q_rad: ctx.q_rad, gripper_width_m: gripper_m }; self.config.horizon]
    }
}

impl ActionHead for ExpertHead {
    fn name(&self) -> &str {
        "expert"
    }

    fn horizon(&self) -> usize {
        self.config.horizon
    }

    fn act(&mut self, obs: &Observation, ctx: &HeadContext<'_>) -> HeadOutput {
        let freqs =
            (obs.objects.first().map_or(0, |o| o.descriptor.len()).saturating_sub(4 + 3 + POINT_FEATURE_DIM + 3 + 6))
                / 6;
        if self.last.len() < obs.objects.len() {
            self.last.resize(obs.objects.len(), None);
        }
        let mut now: Vec<Option<OrientedBox3>> = vec![None; obs.objects.len()];
        for (i, slot) in obs.objects.iter().enumerate() {
            if slot.present {
                now[i] = descriptor_box(&slot.descriptor, freqs);
                if now[i].is_some() {
                    self.last[i] = now[i];
                }
            }
        }
        let has_destination = self.last.get(1).is_some_and(Option::is_some);
        let op = Operation::parse(ctx.operation, has_destination);
        let Some(object) = self.last.first().copied().flatten() else {
            return Self::fail(FailureCause::TargetNotGrounded, "the object target was not grounded");
        };
        if op == Operation::PickPlace && !has_destination {
            return Self::fail(FailureCause::TargetNotGrounded, "the destination target was not grounded");
        }
        let open = self.robot.max_gripper_width_m();
        let tcp = self.robot.tcp_pose(&ctx.q_rad);
        // Once grasped, the object's size is what it was at the grasp: while carried, the
        // grounded box of its visible part (fingers in front, the destination behind) is
        // not a measure of its height.
        let half_h = match (self.phase, self.grasped) {
            (Phase::Lift | Phase::Transfer | Phase::Place | Phase::Release | Phase::Retreat, Some(g)) => {
                0.5 * g.extents().z
            }
            _ => 0.5 * object.extents().z,
        };
        for _ in 0..12 {
            let c = object.center();
            match self.phase {
                Phase::Grounding => {
                    self.yaw_rad = Self::grasp_yaw(&object);
                    self.phase = Phase::Approach;
                }
                Phase::Approach => {
                    let goal = Self::top_down(
                        Vector3::new(c.x, c.y, c.z + half_h + self.config.approach_above_m),
                        self.yaw_rad,
                    );
                    match self.plan(ctx, &goal, open) {
                        Ok(Some(t)) => return HeadOutput::Chunk { targets: t, phase: Phase::Approach },
                        Ok(None) => self.phase = Phase::Descend,
                        Err(e) => return e,
                    }
                }
                Phase::Descend => {
                    // TCP at the box centre, fingertips kept 5 mm above the table.
                    let z = c.z.max(0.012);
                    let goal = Self::top_down(Vector3::new(c.x, c.y, z), self.yaw_rad);
                    match self.plan(ctx, &goal, open) {
                        Ok(Some(t)) => return HeadOutput::Chunk { targets: t, phase: Phase::Descend },
                        Ok(None) => {
                            self.phase = Phase::Grasp;
                            self.commanded = false;
                        }
                        Err(e) => return e,
                    }
                }
                Phase::Grasp => {
                    if !self.commanded {
                        self.commanded = true;
                        self.grasped = Some(object);
                        return HeadOutput::Chunk { targets: self.hold(ctx, 0.0), phase: Phase::Grasp };
                    }
                    if ctx.gripper_width_m < self.config.empty_width_m {
                        return Self::fail(
                            FailureCause::GraspMissed,
                            format!(
                                "the gripper closed to {:.1} mm at ({:.3}, {:.3}, {:.3}): nothing between the fingers",
                                ctx.gripper_width_m * 1e3,
                                tcp.translation.x,
                                tcp.translation.y,
                                tcp.translation.z
                            ),
                        );
                    }
                    self.phase = Phase::Lift;
                }
                Phase::Lift | Phase::Transfer | Phase::Place => {
                    if ctx.gripper_width_m < self.config.empty_width_m {
                        return Self::fail(
                            FailureCause::Slipped,
                            "the gripper closed on nothing: the object slipped out",
                        );
                    }
                    if let Some(seen) = now.first().copied().flatten() {
                        let d = (seen.center() - tcp.translation.vector).norm();
                        if self.phase != Phase::Lift && d > self.config.in_hand_tol_m {
                            return Self::fail(
                                FailureCause::Slipped,
                                format!("the object is {:.0} mm from the gripper: it is no longer held", d * 1e3),
                            );
                        }
                    }
                    let (phase, goal) = match self.phase {
                        Phase::Lift => {
                            let top = self.grasped.map_or(c.z + half_h, |g| g.center().z + 0.5 * g.extents().z);
                            let z = (top + self.config.approach_above_m + half_h).max(0.2);
                            (
                                Phase::Lift,
                                Self::top_down(Vector3::new(tcp.translation.x, tcp.translation.y, z), self.yaw_rad),
                            )
                        }
                        _ => {
                            let Some(seen) = self.last.get(1).copied().flatten() else {
                                self.phase = Phase::Done;
                                continue;
                            };
                            let dest = match self.dest {
                                Some(kept) if !same_footprint(&kept, &seen) => kept,
                                _ => seen,
                            };
                            self.dest = Some(dest);
                            let d = dest.center();
                            let dest_top = d.z + 0.5 * dest.extents().z;
                            let above = if self.phase == Phase::Transfer {
                                self.config.carry_above_m
                            } else {
                                self.config.release_above_m
                            };
                            let z = dest_top + above + half_h;
                            (self.phase, Self::top_down(Vector3::new(d.x, d.y, z), self.yaw_rad))
                        }
                    };
                    match self.plan(ctx, &goal, 0.0) {
                        Ok(Some(t)) => return HeadOutput::Chunk { targets: t, phase },
                        Ok(None) => {
                            self.phase = match (phase, op) {
                                (Phase::Lift, Operation::PickUp) => Phase::Done,
                                (Phase::Lift, _) => Phase::Transfer,
                                (Phase::Transfer, _) => Phase::Place,
                                _ => {
                                    self.commanded = false;
                                    Phase::Release
                                }
                            }
                        }
                        Err(e) => return e,
                    }
                }
                Phase::Release => {
                    if !self.commanded {
                        self.commanded = true;
                        return HeadOutput::Chunk { targets: self.hold(ctx, open), phase: Phase::Release };
                    }
                    self.phase = Phase::Retreat;
                }
                Phase::Retreat => {
                    let t = tcp.translation.vector;
                    let up = *self
                        .retreat_to
                        .get_or_insert_with(|| Self::top_down(Vector3::new(t.x, t.y, t.z + 0.08), self.yaw_rad));
                    match self.plan(ctx, &up, open) {
                        Ok(Some(t)) => return HeadOutput::Chunk { targets: t, phase: Phase::Retreat },
                        Ok(None) => self.phase = Phase::Done,
                        Err(e) => return e,
                    }
                }
                Phase::Done => return HeadOutput::Done,
            }
        }
        Self::fail(FailureCause::Internal, format!("the expert made no progress in phase {:?}", self.phase))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::observation::{object_descriptor, GroundedObject};
    use gam_core::Box2;

    #[test]
    fn the_expert_reads_the_box_back_from_the_descriptor() {
        let b = OrientedBox3::new(
            Vector3::new(0.45, -0.12, 0.02),
            Vector3::new(0.04, 0.05, 0.04),
            UnitQuaternion::from_euler_angles(0.0, 0.0, 0.3),
        );
        let g = GroundedObject {
            role: "object".into(),
            label: "red block".into(),
            box_2d: Box2::new(10.0, 20.0, 30.0, 40.0),
            box_base: b,
            score: 1.0,
        };
        let d = object_descriptor(&g, 640, 480, 8);
        let back = descriptor_box(&d, 8).unwrap();
        assert!((back.center() - b.center()).norm() < 1e-6);
        assert!((back.extents() - b.extents()).norm() < 1e-6);
        assert!(back.rotation().angle_to(&b.rotation()) < 1e-5);
        assert!(descriptor_box(&d[..100], 8).is_none());
    }

    #[test]
    fn operations_from_text() {
        assert_eq!(Operation::parse("pick up the object and place it in the bowl", true), Operation::PickPlace);
        assert_eq!(Operation::parse("pick up the cup", false), Operation::PickUp);
        assert_eq!(Operation::parse("lift it", true), Operation::PickPlace);
    }

    #[test]
    fn grasp_yaw_folds_quarter_turns() {
        for yaw in [0.2, 0.2 + std::f64::consts::FRAC_PI_2, 0.2 - std::f64::consts::PI] {
            let b = OrientedBox3::new(
                Vector3::zeros(),
                Vector3::new(0.04, 0.04, 0.04),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            );
            assert!((ExpertHead::grasp_yaw(&b) - 0.2).abs() < 1e-9, "{yaw}");
        }
    }
}
