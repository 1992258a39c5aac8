//! The evaluation loop: every planned episode of a suite, in order, on one set of
//! components, each line written to the run directory as it finishes; then the report.

use gam_scenarios::{Scenario, Variant};

use crate::episode::EpisodeLine;
use crate::executor::{run_episode, Components, EpisodeError, Trace};
use crate::report::{self, Report, ReportError, RunMeta};
use crate::run_dir::{RunDirError, RunWriter};

/// One episode of the plan: trial `trial` of `variant` of scenario number `scenario`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PlannedEpisode {
    /// Index into the suite's scenarios.
    pub scenario: usize,
    /// ID or OOD.
    pub variant: Variant,
    /// Trial index within the variant.
    pub trial: u32,
}

/// The episodes of a suite in run order: per scenario, its ID trials then its OOD trials;
/// a count of `None` takes the scenario's own.
pub fn plan(scenarios: &[Scenario], trials_id: Option<u32>, trials_ood: Option<u32>) -> Vec<PlannedEpisode> {
    scenarios
        .iter()
        .enumerate()
        .flat_map(|(i, s)| {
            let n_id = trials_id.unwrap_or(s.trials(Variant::Id));
            let n_ood = trials_ood.unwrap_or(s.trials(Variant::Ood));
            let id = (0..n_id).map(move |t| PlannedEpisode { scenario: i, variant: Variant::Id, trial: t });
            id.chain((0..n_ood).map(move |t| PlannedEpisode { scenario: i, variant: Variant::Ood, trial: t }))
        })
        .collect()
}

/// Told as the suite goes (a progress bar, a log).
pub trait Progress: Send {
    /// An episode starts: `task variant trial`.
    fn started(&mut self, label: &str);
    /// An episode's line was written.
    fn finished(&mut self, line: &EpisodeLine);
}

/// Tells nothing.
#[derive(Debug)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn started(&mut self, _label: &str) {}
    fn finished(&mut self, _line: &EpisodeLine) {}
}

/// What stops a suite (every line written before it is kept).
#[derive(Debug, thiserror::Error)]
pub enum SuiteError {
    /// A trial could not be drawn from its scenario.
    #[error("{task} {variant} trial {trial}: {message}")]
    Trial {
        /// The scenario's name.
        task: String,
        /// `id` or `ood`.
        variant: &'static str,
        /// The trial index.
        trial: u32,
        /// The scenario's error.
        message: String,
    },
    /// An episode ended with a component error.
    #[error(transparent)]
    Episode(#[from] EpisodeError),
    /// The run directory could not be written.
    #[error(transparent)]
    RunDir(#[from] RunDirError),
}

/// Runs every episode of `plan` (trial seeds from `seed`) with `c`, appending each line to
/// `out` as it finishes; returns the lines in plan order.
pub async fn run_suite(
    scenarios: &[Scenario],
    plan: &[PlannedEpisode],
    seed: u64,
    c: &mut Components,
    out: &mut RunWriter,
    trace: &mut dyn Trace,
    progress: &mut dyn Progress,
) -> Result<Vec<EpisodeLine>, SuiteError> {
    let mut lines = Vec::with_capacity(plan.len());
    for p in plan {
        let s = &scenarios[p.scenario];
        progress.started(&format!("{} {} {}", s.name(), p.variant.as_str(), p.trial));
        let trial_seed = s.trial_seed(seed, p.variant, p.trial);
        let trial = s.trial(p.variant, p.trial, trial_seed).map_err(|e| SuiteError::Trial {
            task: s.name().to_owned(),
            variant: p.variant.as_str(),
            trial: p.trial,
            message: e.to_string(),
        })?;
        let mut run = run_episode(&trial, c, trace).await?;
        out.append(&mut run)?;
        progress.finished(&run.line);
        lines.push(run.line);
    }
    Ok(lines)
}

/// The report of a suite's lines, tasks in the suite's order.
pub fn suite_report(lines: &[EpisodeLine], meta: &RunMeta, scenarios: &[Scenario]) -> Report {
    let order: Vec<String> = scenarios.iter().map(|s| s.name().to_owned()).collect();
    report::build_with_task_order(lines, meta, &order)
}

/// Builds the suite's report and writes every report file into the run directory.
pub fn write_suite_report(
    lines: &[EpisodeLine],
    meta: &RunMeta,
    scenarios: &[Scenario],
    out: &RunWriter,
) -> Result<Report, ReportError> {
    let rep = suite_report(lines, meta, scenarios);
    report::write_all(&rep, out.dir().root())?;
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_runs_id_then_ood_per_scenario_in_order() {
        let all = gam_scenarios::builtin().unwrap_or_default();
        assert!(all.len() >= 2);
        let p = plan(&all[..2], Some(2), Some(1));
        let got: Vec<(usize, &str, u32)> = p.iter().map(|e| (e.scenario, e.variant.as_str(), e.trial)).collect();
        assert_eq!(got, [(0, "id", 0), (0, "id", 1), (0, "ood", 0), (1, "id", 0), (1, "id", 1), (1, "ood", 0)]);
    }
}
