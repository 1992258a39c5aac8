//! What a report holds: its types, constants and errors.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::episode::{StepCause, Variant};

/// Version of the `report.json` format.
pub const REPORT_VERSION: u32 = 1;

/// The z value of a two-sided 95% normal interval.
pub const Z95: f64 = 1.959964;

/// The cause key of a failed step whose line carries no cause.
pub const UNKNOWN_CAUSE: &str = "unknown";

/// The component name a report shows when its episodes disagree.
pub const MIXED: &str = "mixed";

/// Errors of reading episodes and writing reports.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A line (or a whole `report.json`, line 0) could not be parsed.
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number; 0 when the whole file is one document.
        line: usize,
        /// The parser's message.
        message: String,
    },
    /// The report could not be serialized (not expected to happen).
    #[error("serializing the report: {message}")]
    Serialize {
        /// The serializer's message.
        message: String,
    },
}

/// What the run was: the components and the run seed, as the runner or the command line knows
/// them. An empty component name is filled in from the episodes.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunMeta {
    /// The planner's name.
    pub planner: String,
    /// The grounder's name.
    pub grounder: String,
    /// The tracker's name.
    pub tracker: String,
    /// The run seed.
    pub seed: u64,
}

/// The content of `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// [`REPORT_VERSION`].
    pub v: u32,
    /// The planner, or [`MIXED`] when the episodes disagree.
    pub planner: String,
    /// The grounder, or [`MIXED`] when the episodes disagree.
    pub grounder: String,
    /// The tracker, or [`MIXED`] when the episodes disagree.
    pub tracker: String,
    /// The world's rules (`kinematic`, `physics`), or [`MIXED`]; absent when no episode
    /// names them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub world: Option<String>,
    /// The run seed.
    pub seed: u64,
    /// One entry per task.
    pub tasks: Vec<TaskReport>,
    /// Means of the per-task rates.
    pub average: Average,
    /// Every episode, ordered by task (as `tasks`), variant (ID first), trial.
    pub episodes: Vec<EpisodeSummary>,
    /// Failed steps per cause over all tasks and variants.
    pub causes_total: BTreeMap<String, u64>,
}

/// One task of a report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskReport {
    /// The scenario's name.
    pub task: String,
    /// The most steps any of the task's episodes has.
    pub steps_per_trial: u64,
    /// In-distribution trials; `None` when there were none.
    pub id: Option<VariantStats>,
    /// Out-of-distribution trials; `None` when there were none.
    pub ood: Option<VariantStats>,
    /// OOD step completion / ID step completion; `None` when a variant is missing or ID is 0.
    pub retention: Option<f64>,
    /// Completion rate of each step, in step order.
    pub per_step: Vec<StepRate>,
    /// Failed steps per cause and variant.
    pub causes: VariantCauses,
    /// Where placed objects came to rest, per step and variant (steps that put a known
    /// object on a spot); absent when no step of the task did.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub placement: Vec<PlacementStats>,
}

/// How far one step's placed objects came to rest from their spots, over a variant's
/// trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlacementStats {
    /// The step's id.
    pub step: String,
    pub variant: Variant,
    /// Placements measured.
    pub placed: u64,
    pub mean_error_m: f64,
    pub max_error_m: f64,
    /// Placements farther than the scenario's tolerance from the spot.
    pub misses: u64,
    /// The tolerance (the largest of the step's, when they differ).
    pub tolerance_m: f64,
}

/// Step completion of one (task, variant).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VariantStats {
    /// Episodes.
    pub trials: u64,
    /// Scored steps over all trials.
    pub steps_total: u64,
    /// Completed steps over all trials.
    pub steps_completed: u64,
    /// `steps_completed / steps_total`, in [0, 1].
    pub step_completion: f64,
    /// Wilson 95% interval of `step_completion`.
    pub ci95: [f64; 2],
}

/// Completion rate of one step across a variant's trials.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepRate {
    /// The step's id.
    pub id: String,
    /// Rate over the ID trials that scored this step; `None` when none did.
    pub id_rate: Option<f64>,
    /// Rate over the OOD trials that scored this step; `None` when none did.
    pub ood_rate: Option<f64>,
}

/// Failed-step counts per cause (keys sorted), for each variant.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct VariantCauses {
    /// In-distribution trials.
    pub id: BTreeMap<String, u64>,
    /// Out-of-distribution trials.
    pub ood: BTreeMap<String, u64>,
}

/// Suite averages: means over tasks of the per-task rates; a task missing a variant is left
/// out of that variant's mean.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Average {
    /// Mean ID step completion; `None` when no task has ID trials.
    pub id: Option<f64>,
    /// Mean OOD step completion; `None` when no task has OOD trials.
    pub ood: Option<f64>,
    /// `ood / id` of the averages; `None` when either is missing or `id` is 0.
    pub retention: Option<f64>,
}

/// One episode, as the report lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// The scenario's name.
    pub task: String,
    /// ID or OOD.
    pub variant: Variant,
    /// 0-based trial index within (task, variant).
    pub trial: u32,
    /// The episode's seed.
    pub seed: u64,
    /// The scored steps.
    pub steps: Vec<StepSummary>,
}

/// One scored step of an [`EpisodeSummary`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepSummary {
    /// The step's id.
    pub id: String,
    /// Whether the step was completed.
    pub completed: bool,
    /// Why not, when not completed.
    pub cause: Option<StepCause>,
}
