//! One line of `episodes.jsonl`: what an episode did, step by step. Reports are built
//! from these lines alone, so they carry everything a report needs and nothing that
//! varies between identical runs (no wall-clock times).

use serde::{Deserialize, Serialize};

/// Version of the episode line format.
pub const EPISODE_LINE_VERSION: u32 = 1;

/// In-distribution or out-of-distribution trial (the scenarios' type).
pub use gam_scenarios::Variant;

/// The id of trial `trial` of `task` in `variant`: `<task>_<variant>_<trial:03>`.
pub fn episode_id(task: &str, variant: Variant, trial: u32) -> String {
    format!("{task}_{}_{trial:03}", variant.as_str())
}

/// Why a step was not completed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StepCause {
    /// The planner answered that there is no such target.
    PlannerNone,
    /// The planner failed (an error, no answer).
    PlannerFailed,
    /// The planner answered, with no usable point after asking again.
    PlannerUnusable,
    /// The planner's server is taken as down (its circuit breaker is open): not asked.
    PlannerUnavailable,
    /// The planner selected something else than the target.
    PlannerWrong,
    /// The tracker lost the target.
    TrackerLost,
    /// The skill could not ground the target.
    TargetNotGrounded,
    GraspMissed,
    /// The object left the fingers while it was carried.
    Slipped,
    Dropped,
    /// Let go of above the destination container, it came to rest outside it (bounced
    /// out, rolled off, stayed on the rim).
    DroppedOutside,
    /// The step's object (or its container) ended tipped over: its up axis turned more
    /// than [`crate::evaluator::TOPPLED_RAD`] from where it started the attempt.
    Toppled,
    /// An object the attempt did not hold (the step's own one too, pushed away instead of
    /// grasped) moved more than [`crate::evaluator::KNOCKED_M`] because the robot touched
    /// it.
    Knocked,
    /// The world's safety filter refused a chunk (the arm would have pressed on the table,
    /// moved too fast or left its limits).
    Collision,
    Unreachable,
    Timeout,
    /// The tracker service did not answer its reinit.
    Lost,
    /// The world (robot or simulator) disappeared or stopped answering during the step.
    WorldLost,
    /// The skill server disappeared during the step (its liveliness token went away).
    SkillLost,
    Internal,
    /// The skill reported success but the evaluator's predicate is false.
    NotAchieved,
    /// The order rule was broken (a later target was uncovered first).
    WrongOrder,
    /// Not attempted: a dependency failed or the episode was aborted.
    Skipped,
}

impl StepCause {
    /// Every cause, in the report's order (the operator page offers them).
    pub const ALL: [StepCause; 23] = [
        StepCause::PlannerNone,
        StepCause::PlannerFailed,
        StepCause::PlannerUnusable,
        StepCause::PlannerUnavailable,
        StepCause::PlannerWrong,
        StepCause::TrackerLost,
        StepCause::TargetNotGrounded,
        StepCause::GraspMissed,
        StepCause::Slipped,
        StepCause::Dropped,
        StepCause::DroppedOutside,
        StepCause::Toppled,
        StepCause::Knocked,
        StepCause::Collision,
        StepCause::Unreachable,
        StepCause::Timeout,
        StepCause::Lost,
        StepCause::WorldLost,
        StepCause::SkillLost,
        StepCause::Internal,
        StepCause::NotAchieved,
        StepCause::WrongOrder,
        StepCause::Skipped,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            StepCause::PlannerNone => "planner-none",
            StepCause::PlannerFailed => "planner-failed",
            StepCause::PlannerUnusable => "planner-unusable",
            StepCause::PlannerUnavailable => "planner-unavailable",
            StepCause::PlannerWrong => "planner-wrong",
            StepCause::TrackerLost => "tracker-lost",
            StepCause::TargetNotGrounded => "target-not-grounded",
            StepCause::GraspMissed => "grasp-missed",
            StepCause::Slipped => "slipped",
            StepCause::Dropped => "dropped",
            StepCause::DroppedOutside => "dropped-outside",
            StepCause::Toppled => "toppled",
            StepCause::Knocked => "knocked",
            StepCause::Collision => "collision",
            StepCause::Unreachable => "unreachable",
            StepCause::Timeout => "timeout",
            StepCause::Lost => "lost",
            StepCause::WorldLost => "world-lost",
            StepCause::SkillLost => "skill-lost",
            StepCause::Internal => "internal",
            StepCause::NotAchieved => "not-achieved",
            StepCause::WrongOrder => "wrong-order",
            StepCause::Skipped => "skipped",
        }
    }
}

/// One scored step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepLine {
    pub id: String,
    pub completed: bool,
    /// Set when not completed.
    pub cause: Option<StepCause>,
    /// Skill goals sent for this step.
    pub attempts: u32,
    /// Where the step's placed object came to rest, for a step that puts a known object on
    /// a spot (`start_position`, `free_spot`); absent otherwise and when not measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub placement: Option<StepPlacement>,
}

/// How far a step's placed object rests from the spot it was to be put on.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepPlacement {
    /// Distance in the table plane (x, y), metres.
    pub error_m: f64,
    /// The scenario's tolerance for it (`placed_near`, `near_start`, else 0.05 m).
    pub tolerance_m: f64,
}

impl StepPlacement {
    /// Whether the object rests farther than the tolerance from its spot.
    pub fn missed(&self) -> bool {
        self.error_m > self.tolerance_m
    }
}

/// One episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLine {
    pub v: u32,
    /// The scenario's name.
    pub task: String,
    pub variant: Variant,
    /// 0-based trial index within (task, variant).
    pub trial: u32,
    pub seed: u64,
    pub planner: String,
    pub grounder: String,
    pub tracker: String,
    /// Which rules the world ran (`kinematic`, `physics`), when it says (`sim/info`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub world: Option<String>,
    pub steps: Vec<StepLine>,
    /// Simulated seconds the episode took.
    pub sim_time_s: f64,
    /// The episode's record directory, relative to the run directory.
    pub record: Option<String>,
}

/// A component whose loss ended an episode, which must come back before the next one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LostComponent {
    World,
    Skill,
}

impl LostComponent {
    pub fn as_str(self) -> &'static str {
        match self {
            LostComponent::World => "world",
            LostComponent::Skill => "skill",
        }
    }
}

impl EpisodeLine {
    /// The component whose loss ended this episode (a step with cause `world-lost` or
    /// `skill-lost`), if any.
    pub fn lost_component(&self) -> Option<LostComponent> {
        self.steps.iter().find_map(|s| match s.cause {
            Some(StepCause::WorldLost) => Some(LostComponent::World),
            Some(StepCause::SkillLost) => Some(LostComponent::Skill),
            _ => None,
        })
    }
}
