//! The evaluation loop: the planned episodes of a suite on one or more workers (each its
//! own set of components: world, skill, planner), each line written to the run directory
//! as it finishes; then the lines in plan order and the report.
//!
//! An episode's outcome depends on its trial and seed only, never on which worker ran it
//! or what ran before it there, so the files are the same for any worker count.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use gam_bus::skill::SkillClient;
use gam_bus::world::WorldClient;
use gam_scenarios::{Scenario, Variant};
use tracing::Instrument as _;

use crate::episode::{EpisodeLine, LostComponent};
use crate::executor::{run_episode, Components, EpisodeError, Trace};
use crate::report::{self, Report, ReportError, RunMeta};
use crate::run_dir::{RunDir, RunDirError, RunWriter};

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

/// Told as the suite goes (a progress bar, a log), from the task that writes the lines.
pub trait Progress: Send {
    /// Worker `worker` starts an episode: `task variant trial`.
    fn started(&mut self, worker: usize, label: &str);
    /// An episode's line was written (by worker `worker`; `None` for an episode kept from
    /// an earlier run).
    fn finished(&mut self, worker: Option<usize>, line: &EpisodeLine);
    /// Worker `worker` has no more episodes to run.
    fn idle(&mut self, _worker: usize) {}
}

/// Tells nothing.
#[derive(Debug)]
pub struct NoProgress;

impl Progress for NoProgress {
    fn started(&mut self, _worker: usize, _label: &str) {}
    fn finished(&mut self, _worker: Option<usize>, _line: &EpisodeLine) {}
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
    #[error("worker {worker}: {source}")]
    Episode {
        /// The worker it ran on.
        worker: usize,
        /// What failed.
        #[source]
        source: EpisodeError,
    },
    /// The run directory could not be written.
    #[error(transparent)]
    RunDir(#[from] RunDirError),
    /// A component was lost during an episode and did not come back: that episode's line
    /// is not written, so `--resume` runs it again.
    #[error("worker {worker}: the {component} was lost in episode {episode} and did not come back: {message}")]
    ComponentLost {
        /// The worker.
        worker: usize,
        /// `world` or `skill`.
        component: &'static str,
        /// The episode it was lost in.
        episode: String,
        /// Why it is taken as gone.
        message: String,
    },
    /// A worker's task ended without reporting (it panicked).
    #[error("worker {worker} died: {message}")]
    WorkerDied {
        /// The worker.
        worker: usize,
        /// The panic or cancellation.
        message: String,
    },
}

/// The episode id of a planned episode.
pub fn planned_id(scenarios: &[Scenario], p: &PlannedEpisode) -> String {
    crate::episode::episode_id(scenarios[p.scenario].name(), p.variant, p.trial)
}

/// Makes a worker's trace (its lines carry the worker's id).
pub type TraceFactory = dyn Fn(usize) -> Box<dyn Trace> + Send + Sync;

/// Brings a worker's lost world or skill back before the worker's next episode.
#[async_trait::async_trait]
pub trait Recovery: Send + Sync {
    /// Called when an episode of worker `worker` ended because `lost` disappeared;
    /// `Ok` once it serves again under the worker's keys (the worker goes on), `Err`
    /// saying why not (the suite stops, every finished episode written).
    async fn recover(&self, lost: Lost<'_>) -> Result<(), String>;
}

/// A world or skill lost by a worker, with that worker's clients.
#[derive(Debug, Clone, Copy)]
pub struct Lost<'a> {
    pub worker: usize,
    pub component: LostComponent,
    pub world: &'a WorldClient,
    pub skill: &'a SkillClient,
}

/// Waits a bounded time for the world and the skill to be alive again: someone else (a
/// supervisor, a person) restarts them.
#[derive(Debug, Clone, Copy)]
pub struct WaitForReturn {
    /// How long to wait for each.
    pub wait: Duration,
}

#[async_trait::async_trait]
impl Recovery for WaitForReturn {
    async fn recover(&self, lost: Lost<'_>) -> Result<(), String> {
        let (worker, component) = (lost.worker, lost.component.as_str());
        tracing::warn!(worker, component, wait_s = self.wait.as_secs_f64(), "waiting for it to come back");
        let deadline = tokio::time::Instant::now() + self.wait;
        // A token can outlive its world for a moment (it was routed through another
        // peer): the world is back when it answers.
        loop {
            let left = deadline.saturating_duration_since(tokio::time::Instant::now());
            lost.world.wait_alive(left).await.map_err(|e| format!("the world: {e}"))?;
            match tokio::time::timeout(left.min(Duration::from_secs(2)), lost.world.state()).await {
                Ok(Ok(_)) => break,
                _ if tokio::time::Instant::now() >= deadline => {
                    return Err(format!("the world: no answer to robot/state within {} s", self.wait.as_secs_f64()))
                }
                _ => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
        let left = deadline.saturating_duration_since(tokio::time::Instant::now());
        lost.skill.wait_alive(left.max(Duration::from_millis(500))).await.map_err(|e| format!("the skill: {e}"))?;
        tracing::info!(worker, component, "back; the next episode runs");
        Ok(())
    }
}

/// A suite to run.
pub struct SuiteRun<'a> {
    /// The scenarios the plan indexes.
    pub scenarios: Arc<[Scenario]>,
    /// The episodes to run, in plan order.
    pub plan: &'a [PlannedEpisode],
    /// The run seed (trial seeds are drawn from it).
    pub seed: u64,
    /// Episodes already finished (an eval being resumed), by episode id: kept, not run.
    pub done: BTreeMap<String, EpisodeLine>,
    /// What brings a lost world or skill back.
    pub recovery: Arc<dyn Recovery>,
}

impl std::fmt::Debug for SuiteRun<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SuiteRun").field("episodes", &self.plan.len()).field("seed", &self.seed).finish()
    }
}

enum WorkerReport {
    Started { worker: usize, index: usize },
    Done { worker: usize, index: usize, result: Result<EpisodeLine, SuiteError> },
    Idle { worker: usize },
}

/// Runs the episodes of `run.plan` not in `run.done` on the workers (one set of
/// components each, at most one episode at a time each; episodes are handed out in plan
/// order), saving each episode's memory and appending its line to `out` as it finishes.
/// An episode that lost its world or skill is written with that cause; before the
/// worker's next episode `run.recovery` brings the component back, and when it cannot,
/// the suite stops as on an error, without that episode's line (a resume runs it again).
/// On the first error no new episode starts; the ones running finish and are written,
/// and the error is returned. Returns the lines in plan order, and the workers'
/// components.
pub async fn run_suite(
    run: SuiteRun<'_>,
    workers: Vec<Components>,
    out: &mut RunWriter,
    make_trace: &TraceFactory,
    progress: &mut dyn Progress,
) -> Result<(Vec<EpisodeLine>, Vec<Components>), SuiteError> {
    let SuiteRun { scenarios, plan, seed, mut done, recovery } = run;
    let ids: Vec<String> = plan.iter().map(|p| planned_id(&scenarios, p)).collect();
    for line in ids.iter().filter_map(|id| done.get(id)) {
        progress.finished(None, line);
    }
    let todo: Arc<Vec<usize>> = Arc::new((0..plan.len()).filter(|&i| !done.contains_key(&ids[i])).collect());
    let plan: Arc<Vec<PlannedEpisode>> = Arc::new(plan.to_vec());
    let next = Arc::new(AtomicUsize::new(0));
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<WorkerReport>();
    let mut handles = Vec::with_capacity(workers.len());
    for (worker, mut c) in workers.into_iter().enumerate() {
        let (scenarios, plan, todo, next, stop, tx, recovery) =
            (scenarios.clone(), plan.clone(), todo.clone(), next.clone(), stop.clone(), tx.clone(), recovery.clone());
        let dir = out.dir().clone();
        let mut trace = make_trace(worker);
        let task = async move {
            loop {
                if stop.load(Ordering::SeqCst) {
                    break;
                }
                let n = next.fetch_add(1, Ordering::SeqCst);
                let Some(&index) = todo.get(n) else { break };
                let _ = tx.send(WorkerReport::Started { worker, index });
                let p = plan[index];
                let mut result = run_one(&scenarios[p.scenario], &p, seed, &mut c, &dir, trace.as_mut(), worker).await;
                let lost = result.as_ref().ok().and_then(EpisodeLine::lost_component);
                // Brought back only when there is another episode to run.
                let more = next.load(Ordering::SeqCst) < todo.len() && !stop.load(Ordering::SeqCst);
                if let Some(lost) = lost.filter(|_| more) {
                    let at = Lost { worker, component: lost, world: &c.world, skill: &c.skill };
                    if let Err(message) = recovery.recover(at).await {
                        let episode = planned_id(&scenarios, &p);
                        result = Err(SuiteError::ComponentLost { worker, component: lost.as_str(), episode, message });
                    }
                }
                let stopped = result.is_err();
                let _ = tx.send(WorkerReport::Done { worker, index, result });
                if stopped {
                    break;
                }
            }
            let _ = tx.send(WorkerReport::Idle { worker });
            c
        };
        handles.push(tokio::spawn(task.instrument(tracing::info_span!("worker", id = worker))));
    }
    drop(tx);
    let mut first_error = None;
    while let Some(report) = rx.recv().await {
        match report {
            WorkerReport::Started { worker, index } => {
                let p = &plan[index];
                progress
                    .started(worker, &format!("{} {} {}", scenarios[p.scenario].name(), p.variant.as_str(), p.trial));
            }
            WorkerReport::Done { worker, index, result } => {
                let written = result.and_then(|line| {
                    out.append_line(&line)?;
                    Ok(line)
                });
                match written {
                    Ok(line) => {
                        progress.finished(Some(worker), &line);
                        done.insert(ids[index].clone(), line);
                    }
                    Err(e) => {
                        stop.store(true, Ordering::SeqCst);
                        first_error.get_or_insert(e);
                    }
                }
            }
            WorkerReport::Idle { worker } => progress.idle(worker),
        }
    }
    let mut components = Vec::with_capacity(handles.len());
    for (worker, h) in handles.into_iter().enumerate() {
        match h.await {
            Ok(c) => components.push(c),
            Err(e) => {
                first_error.get_or_insert(SuiteError::WorkerDied { worker, message: e.to_string() });
            }
        }
    }
    if let Some(e) = first_error {
        return Err(e);
    }
    let lines: Vec<EpisodeLine> = ids.iter().filter_map(|id| done.remove(id)).collect();
    let refs: Vec<&EpisodeLine> = lines.iter().collect();
    out.dir().replace_episodes(&refs)?;
    Ok((lines, components))
}

/// Draws the trial of `p`, runs it and saves its memory into `dir`.
async fn run_one(
    s: &Scenario,
    p: &PlannedEpisode,
    seed: u64,
    c: &mut Components,
    dir: &RunDir,
    trace: &mut dyn Trace,
    worker: usize,
) -> Result<EpisodeLine, SuiteError> {
    let trial_seed = s.trial_seed(seed, p.variant, p.trial);
    let trial = s.trial(p.variant, p.trial, trial_seed).map_err(|e| SuiteError::Trial {
        task: s.name().to_owned(),
        variant: p.variant.as_str(),
        trial: p.trial,
        message: e.to_string(),
    })?;
    let mut run = run_episode(&trial, c, trace).await.map_err(|source| SuiteError::Episode { worker, source })?;
    dir.save_episode(&mut run)?;
    Ok(run.line)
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
