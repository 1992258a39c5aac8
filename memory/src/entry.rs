//! The entries of an episode's log: what happened, typed, as `episode.json` stores them.

use serde::{Deserialize, Serialize};

use gam_core::planner_wire::{SelectAnswer, TargetQuery};
use gam_core::skill_wire::{LabelledPoint, SkillFeedback, SkillGoal, SkillResult};
use gam_core::wire::SimEvent;

/// One text record of an episode; serialized as tagged JSON, `{"type": "...", ...}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Entry {
    /// A keyframe was added (the image is in the PNG files, not here).
    Keyframe {
        /// The keyframe's index.
        keyframe: usize,
        /// Its label.
        label: String,
        /// Its step, if any.
        step: Option<String>,
    },
    /// What the planner was asked for a step; images appear only as keyframe
    /// indices and labels.
    PlannerRequest {
        /// The step.
        step: String,
        /// The request.
        request: PlannerRequestRecord,
    },
    /// What the planner answered, raw text included, as it gave it.
    PlannerAnswer {
        /// The step.
        step: String,
        /// The answer.
        answer: SelectAnswer,
        /// How long the planner took, milliseconds.
        latency_ms: f64,
    },
    /// One request of a planner to a model and its answer (a Molmo2 chat completion):
    /// the prompt, the images described (never their bytes), every attempt with its
    /// latency, the raw answer and what was read from it. Kept as JSON so the planner
    /// crate can evolve.
    PlannerExchange {
        /// The step.
        step: String,
        /// The exchange, as the planner crate serializes it.
        exchange: serde_json::Value,
        /// From the request to the answer (or the last failure), retries included, ms;
        /// `None` when the planner did not say.
        latency_ms: Option<f64>,
    },
    /// A tracker was reinitialized with labelled points.
    TrackerReinit {
        /// The step.
        step: String,
        /// The tracker's name.
        tracker: String,
        /// The points, in pixels of the frame `frame_seq`.
        points: Vec<LabelledPoint>,
        /// The frame the points were placed on.
        frame_seq: u64,
    },
    /// A goal sent to the skill.
    SkillGoal {
        /// The step.
        step: String,
        /// The goal.
        goal: SkillGoal,
    },
    /// A feedback message of the skill (dropped when [`MemoryConfig::keep_feedback`] is off).
    SkillFeedback {
        /// The step.
        step: String,
        /// The feedback.
        feedback: SkillFeedback,
    },
    /// The result of a skill goal.
    SkillResult {
        /// The step.
        step: String,
        /// The result.
        result: SkillResult,
    },
    /// A scripted (simulated human) event.
    Event {
        /// The event.
        event: SimEvent,
        /// When in the episode it happened (`start`, `after:<step>`, ...).
        at: String,
    },
    /// How a step ended.
    StepOutcome {
        /// The step.
        step: String,
        /// Whether the step is considered done.
        completed: bool,
        /// Why not, when it is not.
        cause: Option<String>,
        /// Attempts made.
        attempts: u32,
    },
    /// A person's label of a step (the operator evaluator): what they said, why, who
    /// and when. The step's outcome follows as a `step_outcome`.
    OperatorLabel {
        /// The step.
        step: String,
        /// Whether they marked it completed.
        completed: bool,
        /// The cause they chose from the report's list, when failed.
        cause: Option<String>,
        /// Their free text.
        note: String,
        /// The name they entered.
        who: String,
        /// When, seconds since the Unix epoch (wall clock).
        at_unix_s: f64,
    },
    /// Free text (evictions, operator remarks, ...).
    Note {
        /// The text.
        text: String,
    },
}

impl Entry {
    /// The JSON tag of the entry (`keyframe`, `planner_request`, ...).
    pub fn kind(&self) -> &'static str {
        match self {
            Entry::Keyframe { .. } => "keyframe",
            Entry::PlannerRequest { .. } => "planner_request",
            Entry::PlannerAnswer { .. } => "planner_answer",
            Entry::PlannerExchange { .. } => "planner_exchange",
            Entry::TrackerReinit { .. } => "tracker_reinit",
            Entry::SkillGoal { .. } => "skill_goal",
            Entry::SkillFeedback { .. } => "skill_feedback",
            Entry::SkillResult { .. } => "skill_result",
            Entry::Event { .. } => "event",
            Entry::StepOutcome { .. } => "step_outcome",
            Entry::OperatorLabel { .. } => "operator_label",
            Entry::Note { .. } => "note",
        }
    }

    /// The step the entry belongs to, if it names one.
    pub fn step(&self) -> Option<&str> {
        match self {
            Entry::Keyframe { step, .. } => step.as_deref(),
            Entry::PlannerRequest { step, .. }
            | Entry::PlannerAnswer { step, .. }
            | Entry::PlannerExchange { step, .. }
            | Entry::TrackerReinit { step, .. }
            | Entry::SkillGoal { step, .. }
            | Entry::SkillFeedback { step, .. }
            | Entry::SkillResult { step, .. }
            | Entry::StepOutcome { step, .. }
            | Entry::OperatorLabel { step, .. } => Some(step),
            Entry::Event { .. } | Entry::Note { .. } => None,
        }
    }
}

/// A planner request as recorded (fields in the order the JSON has them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerRequestRecord {
    /// The context frames it was given: keyframe index and label.
    pub context: Vec<ContextRef>,
    /// The current frame's sequence number.
    pub frame_seq: u64,
    /// The step's target queries.
    pub queries: Vec<TargetQuery>,
}

/// A context frame of a planner request: the keyframe it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContextRef {
    /// The keyframe's index.
    pub keyframe: usize,
    /// Its label.
    pub label: String,
}

/// An entry as recorded: its place in the log and the robot time it was recorded at.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordedEntry {
    /// Position in the episode's log: 0, 1, 2, ...
    pub seq: u64,
    /// Stamp of the latest robot state seen when it was recorded, seconds.
    pub stamp_s: f64,
    /// The record.
    pub entry: Entry,
}
