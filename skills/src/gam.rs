//! The GAM skill: at each policy query the current tracked points are the prompts; the
//! grounder resolves them into 2D and metric 3D boxes and a depth map; the observation
//! builder makes GAM's object-centric observation; the action head predicts a chunk of
//! H joint targets, of which the first `n_exec` are executed on the world (robot) in
//! lockstep; then it queries again, until the head is done, fails, or a limit is hit.
//!
//! Per query the skill reads the robot state first and renders the robot's own pixels
//! from it ([`RobotView`], the self-filter): the tracker and the grounder get it with the
//! frame, so that pixel-based ones never take the arm for an object.
//!
//! The tracker is embedded ([`SkillTracker::Embedded`], served as a tracker service too,
//! so that the orchestrator or anything else can reinitialise it with new labelled
//! points) or a tracker service of its own ([`SkillTracker::Remote`]), sent each frame.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use async_trait::async_trait;
use gam_bus::tracker::TrackerClient;
use gam_bus::world::WorldClient;
use gam_core::robot::RobotModel;
use gam_core::skill_wire::{
    FailureCause, GroundedTarget, ObjectCloud, PromptPoint, SkillFeedback, SkillGoal, SkillResult, TrackReinit,
    TrackRequest, ROLES,
};
use gam_core::wire::{ErrorCode, ErrorReply, Frame, PROTOCOL_VERSION};
use gam_core::Intrinsics;

use crate::grounder::{Grounder, GroundingInput, Prompt};
use crate::head::{ActionHead, HeadContext, HeadOutput};
use crate::observation::{ObservationBuilder, ObservationConfig, ObservationInput};
use crate::tracker::{LabelledPoint, TrackedPoint, TrackerSlot};
use gam_bus::skill::{GoalContext, Skill};
use gam_perception::{RobotView, DEFAULT_ROBOT_MARGIN_M};

#[cfg(test)]
mod e2e_tests;

/// Makes a fresh action head for each goal.
pub type HeadFactory = Box<dyn Fn() -> Box<dyn ActionHead> + Send + Sync>;

/// Settings of the GAM skill.
#[derive(Debug, Clone)]
pub struct GamConfig {
    /// The camera whose frames the skill works on.
    pub camera: String,
    /// Actions executed per policy query (of the head's H).
    pub n_exec: usize,
    /// The world's control period (its `robot/info`), until an execute reply says.
    pub control_period_s: f64,
    pub observation: ObservationConfig,
}

impl Default for GamConfig {
    fn default() -> Self {
        Self {
            camera: gam_core::wire::DEFAULT_CAMERA.into(),
            n_exec: 8,
            control_period_s: gam_core::wire::DEFAULT_CONTROL_PERIOD_S,
            observation: ObservationConfig::default(),
        }
    }
}

/// The skill's tracker: embedded in this process (its slot is also served as a tracker
/// service, so that the executor can reinitialise it) or a tracker service of its own.
#[derive(Debug, Clone)]
pub enum SkillTracker {
    /// A tracker in this process.
    Embedded(Arc<Mutex<TrackerSlot>>),
    /// A tracker service (`<ns>/tracker/<name>/track`), e.g. `gam serve tracker`.
    Remote {
        client: TrackerClient,
        /// From its `info`: whether it needs instance ids in the frames it is sent.
        needs_instance_ids: bool,
    },
}

impl SkillTracker {
    /// A remote tracker, once it is alive and has said what it needs.
    pub async fn remote(client: TrackerClient, timeout: std::time::Duration) -> Result<Self, gam_bus::BusError> {
        client.wait_alive(timeout).await?;
        let info = client.info().await?;
        Ok(Self::Remote { client, needs_instance_ids: info.needs_instance_ids })
    }

    fn needs_instance_ids(&self) -> bool {
        match self {
            Self::Embedded(slot) => slot.lock().is_ok_and(|t| t.needs_instance_ids()),
            Self::Remote { needs_instance_ids, .. } => *needs_instance_ids,
        }
    }
}

/// The GAM skill.
pub struct GamSkill {
    world: WorldClient,
    grounder: Arc<dyn Grounder>,
    tracker: SkillTracker,
    head: HeadFactory,
    robot: RobotModel,
    config: GamConfig,
    intrinsics: Intrinsics,
}

impl std::fmt::Debug for GamSkill {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GamSkill").field("grounder", &self.grounder.name()).field("config", &self.config).finish()
    }
}

fn internal(goal: &SkillGoal, chunks: u32, started: Instant, message: impl Into<String>) -> SkillResult {
    SkillResult::failed(&goal.goal_id, FailureCause::Internal, message, chunks, started.elapsed().as_secs_f64())
}

/// Whether `e` is the world's safety filter refusing a chunk (`safety-rejected`).
fn is_safety_rejection(e: &gam_bus::BusError) -> bool {
    matches!(e, gam_bus::BusError::Remote { reply, .. } if reply.error.code == gam_core::wire::ErrorCode::SafetyRejected)
}

impl GamSkill {
    /// Builds the skill; asks the world for one frame to learn the camera.
    pub async fn new(
        world: WorldClient,
        grounder: Arc<dyn Grounder>,
        tracker: SkillTracker,
        head: HeadFactory,
        robot: RobotModel,
        config: GamConfig,
    ) -> Result<Self, gam_bus::BusError> {
        let frame = world.frame(false).await?;
        if let SkillTracker::Embedded(slot) = &tracker {
            if let Ok(mut slot) = slot.lock() {
                slot.set_robot(robot.clone());
            }
        }
        Ok(Self { world, grounder, tracker, head, robot, config, intrinsics: frame.header.intrinsics })
    }

    fn needs_instance_ids(&self) -> bool {
        self.grounder.needs_instance_ids() || self.tracker.needs_instance_ids()
    }

    /// The goal's targets in slot order (object, destination).
    fn slots(goal: &SkillGoal) -> Vec<&gam_core::skill_wire::SkillTarget> {
        ROLES.iter().filter_map(|r| goal.targets.iter().find(|t| t.role == *r)).collect()
    }

    /// The goal's points as labelled tracker points (a target given by a box alone is
    /// prompted at the box's centre).
    fn reinit_points(goal: &SkillGoal) -> Vec<LabelledPoint> {
        let mut points = Vec::new();
        for t in Self::slots(goal) {
            if t.points.is_empty() {
                if let Some(b) = &t.box_2d {
                    let c = b.center();
                    points.push(LabelledPoint::new(t.role.clone(), c.x_px, c.y_px));
                }
            }
            for p in &t.points {
                points.push(LabelledPoint::new(t.role.clone(), p.x_px, p.y_px));
            }
        }
        points
    }

    /// One tracking step: on the first chunk the tracker is reinitialised from the
    /// goal's points, unless it was just reinitialised on the goal's frame with the goal's
    /// roles (through the tracker service); then the tracks follow into `frame`.
    async fn track(
        &self,
        goal: &SkillGoal,
        first: bool,
        frame: &Frame,
        state: &gam_core::wire::RobotState,
        robot: &Arc<RobotView>,
    ) -> Result<Vec<TrackedPoint>, String> {
        let reinit = first.then(|| TrackReinit {
            points: Self::reinit_points(goal),
            keep_seq: goal.targets.first().and_then(|t| t.frame.seq),
        });
        match &self.tracker {
            SkillTracker::Embedded(slot) => {
                let roles: Vec<String> = Self::slots(goal).iter().map(|t| t.role.clone()).collect();
                let mut slot = slot.lock().map_err(|_| "tracker poisoned".to_string())?;
                slot.track(frame, Some(robot.clone()), reinit.as_ref(), &roles)
                    .map(|(points, _)| points)
                    .map_err(|e| e.to_string())
            }
            SkillTracker::Remote { client, .. } => {
                let req = TrackRequest {
                    v: PROTOCOL_VERSION,
                    frame: frame.header.clone(),
                    state: Some(state.clone()),
                    reinit,
                };
                match client.track(&req, frame).await {
                    Ok(reply) => Ok(reply.points),
                    Err(e) => Err(format!("tracker `{}`: {e}", client.name())),
                }
            }
        }
    }
}

#[async_trait]
impl Skill for GamSkill {
    async fn validate(&self, goal: &SkillGoal) -> Result<(), ErrorReply> {
        let (w, h) = (self.intrinsics.width_px, self.intrinsics.height_px);
        for (i, t) in goal.targets.iter().enumerate() {
            if t.frame.camera != self.config.camera {
                return Err(ErrorReply::new(
                    ErrorCode::BadRequest,
                    format!("unknown frame: camera `{}` (this skill sees `{}`)", t.frame.camera, self.config.camera),
                    Some(format!("targets[{i}].frame.camera")),
                ));
            }
            for (k, p) in t.points.iter().enumerate() {
                if !p.is_inside(w, h) {
                    return Err(ErrorReply::new(
                        ErrorCode::BadRequest,
                        format!("point ({}, {}) is outside the {w}x{h} frame", p.x_px, p.y_px),
                        Some(format!("targets[{i}].points[{k}]")),
                    ));
                }
            }
        }
        if !goal.targets.iter().any(|t| t.role == "object") {
            return Err(ErrorReply::new(
                ErrorCode::BadRequest,
                "the goal needs an `object` target",
                Some("targets".into()),
            ));
        }
        Ok(())
    }

    async fn run(&self, goal: SkillGoal, ctx: GoalContext) -> SkillResult {
        let started = Instant::now();
        self.grounder.begin_goal(&goal.goal_id);
        let mut head = (self.head)();
        let mut builder = ObservationBuilder::new(self.config.observation.clone(), self.robot.clone());
        let mut self_filter = self.robot.clone();
        let with_instance = self.needs_instance_ids();
        let slots: Vec<(String, String)> =
            Self::slots(&goal).iter().map(|t| (t.role.clone(), t.label.clone())).collect();
        let goal_boxes: Vec<Option<gam_core::Box2>> = Self::slots(&goal).iter().map(|t| t.box_2d).collect();
        let mut prev = match self.world.state().await {
            Ok(s) => s,
            Err(e) => return internal(&goal, 0, started, format!("reading the robot state: {e}")),
        };
        let control_period_s = self.config.control_period_s.max(1e-3);
        let mut period = control_period_s;
        let mut warned_stale = false;
        for chunk in 0..goal.limits.max_chunks {
            let elapsed = started.elapsed().as_secs_f64();
            if ctx.is_cancelled() {
                return SkillResult::failed(&goal.goal_id, FailureCause::Cancelled, "cancelled", chunk, elapsed);
            }
            if elapsed > goal.limits.max_duration_s {
                return SkillResult::failed(
                    &goal.goal_id,
                    FailureCause::Timeout,
                    format!("{elapsed:.1} s is over the {} s limit", goal.limits.max_duration_s),
                    chunk,
                    elapsed,
                );
            }
            let frame = match self.world.frame(with_instance).await {
                Ok(f) => f,
                Err(e) => return internal(&goal, chunk, started, format!("reading a frame: {e}")),
            };
            // The state before grounding: the robot's own pixels for the tracker and the
            // grounder, and the state-history token.
            let state = match self.world.state().await {
                Ok(s) => s,
                Err(e) => return internal(&goal, chunk, started, format!("reading the robot state: {e}")),
            };
            // A frame older than the state by more than a control period shows a robot
            // that has moved since (PROTOCOL.md, Timing): said once per goal.
            let stale_s = state.stamp_s - frame.header.stamp_s;
            if stale_s > period + 1e-6 && !warned_stale {
                tracing::warn!(
                    goal_id = goal.goal_id,
                    frame_stamp_s = frame.header.stamp_s,
                    state_stamp_s = state.stamp_s,
                    "the frame is {stale_s:.3} s older than the robot state, more than one control period \
                     ({period} s): the world serves stale frames, so targets are grounded where they were"
                );
                warned_stale = true;
            }
            let camera = frame.camera();
            let robot_view = Arc::new(RobotView::compute(
                &mut self_filter,
                &camera,
                &state.q_rad,
                state.gripper_width_m,
                DEFAULT_ROBOT_MARGIN_M,
            ));
            let tracked = match self.track(&goal, chunk == 0, &frame, &state, &robot_view).await {
                Ok(t) => t,
                Err(e) => return internal(&goal, chunk, started, e),
            };
            let prompts: Vec<Prompt> = slots
                .iter()
                .zip(&goal_boxes)
                .map(|((role, label), b)| Prompt {
                    role: role.clone(),
                    label: label.clone(),
                    points: tracked.iter().filter(|t| &t.label == role && t.visible).map(|t| t.point).collect(),
                    box_2d: if chunk == 0 { *b } else { None },
                })
                .collect();
            let input = GroundingInput { frame: &frame, prompts: &prompts, robot: Some(&*robot_view) };
            let grounding = match self.grounder.ground_with(input).await {
                Ok(g) => g,
                Err(e) => return internal(&goal, chunk, started, format!("grounding: {e}")),
            };
            let obs = match builder.build(&ObservationInput {
                camera: &camera,
                depth: &grounding.depth,
                features: &grounding.features,
                objects: &grounding.objects,
                q_rad: state.q_rad,
                gripper_width_m: state.gripper_width_m,
                prev_q_rad: prev.q_rad,
                prev_gripper_width_m: prev.gripper_width_m,
            }) {
                Ok(o) => o,
                Err(e) => return internal(&goal, chunk, started, format!("observation: {e}")),
            };
            let hctx = HeadContext {
                operation: &goal.operation,
                q_rad: state.q_rad,
                gripper_width_m: state.gripper_width_m,
                control_period_s: period,
            };
            let (targets, phase) = match head.act(&obs, &hctx) {
                HeadOutput::Done => {
                    return SkillResult::succeeded(&goal.goal_id, chunk, started.elapsed().as_secs_f64());
                }
                HeadOutput::Failed { cause, message } => {
                    return SkillResult::failed(&goal.goal_id, cause, message, chunk, started.elapsed().as_secs_f64());
                }
                HeadOutput::Chunk { targets, phase } => (targets, phase),
            };
            let n = self.config.n_exec.clamp(1, targets.len().max(1)).min(targets.len());
            let executed = &targets[..n];
            let reply = match self.world.execute(executed).await {
                Ok(r) => r,
                // The world's safety filter refused the chunk: what it would have pressed
                // on (or how it would have moved) is in the message.
                Err(e @ gam_bus::BusError::Remote { .. }) if is_safety_rejection(&e) => {
                    return SkillResult::failed(
                        &goal.goal_id,
                        FailureCause::Collision,
                        format!("the world refused the chunk: {e}"),
                        chunk,
                        started.elapsed().as_secs_f64(),
                    );
                }
                Err(e) => return internal(&goal, chunk, started, format!("executing the chunk: {e}")),
            };
            period = reply.control_period_s;
            let grounded = slots
                .iter()
                .zip(&grounding.objects)
                .map(|((role, label), g)| GroundedTarget {
                    role: role.clone(),
                    label: label.clone(),
                    box_2d: g.as_ref().map(|g| g.box_2d),
                    box_base: g.as_ref().map(|g| g.box_base),
                    score: g.as_ref().map_or(0.0, |g| g.score),
                })
                .collect();
            let prompts_fb = tracked
                .iter()
                .map(|t| PromptPoint { role: t.label.clone(), point: t.point, visible: t.visible })
                .collect();
            ctx.send_feedback(SkillFeedback {
                goal_id: goal.goal_id.clone(),
                chunk_index: chunk,
                phase,
                grounded,
                prompts: prompts_fb,
                frame_seq: frame.header.seq,
                state: reply.state.clone(),
                // What the robot says it ran: a bridge may stop a chunk early.
                executed: executed[..(reply.executed_steps as usize).min(executed.len())].to_vec(),
                clouds: if goal.report_clouds {
                    slots
                        .iter()
                        .zip(&obs.objects)
                        .filter(|(_, o)| o.present && !o.points_base.is_empty())
                        .map(|((role, _), o)| ObjectCloud { role: role.clone(), points_base: o.points_base.clone() })
                        .collect()
                } else {
                    Vec::new()
                },
            });
            prev = state;
        }
        SkillResult::failed(
            &goal.goal_id,
            FailureCause::Timeout,
            format!("the sub-task was not done within {} chunks", goal.limits.max_chunks),
            goal.limits.max_chunks,
            started.elapsed().as_secs_f64(),
        )
    }
}
