//! Aggregation: episode lines to a [`Report`] (step completion, Wilson intervals,
//! retention, per-step rates, causes, suite averages).

use std::collections::{BTreeMap, BTreeSet};

use super::model::*;
use crate::episode::{EpisodeLine, StepCause, Variant};

/// Wilson score interval (z = [`Z95`]) of `successes / total`; `[0, 1]` when `total` is 0.
pub fn wilson_ci95(successes: u64, total: u64) -> [f64; 2] {
    if total == 0 {
        return [0.0, 1.0];
    }
    let successes = successes.min(total);
    let n = total as f64;
    let p = successes as f64 / n;
    let z2 = Z95 * Z95;
    let denominator = 1.0 + z2 / n;
    let center = (p + z2 / (2.0 * n)) / denominator;
    let half = Z95 * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denominator;
    let lo = if successes == 0 { 0.0 } else { (center - half).max(0.0) };
    let hi = if successes == total { 1.0 } else { (center + half).min(1.0) };
    [lo, hi]
}

/// Builds the report of a run from its episodes, tasks ordered by name.
///
/// The component names come from `meta`; where the episodes disagree on one, the report says
/// [`MIXED`]; where `meta` leaves one empty, the episodes' name is used.
pub fn build(episodes: &[EpisodeLine], meta: &RunMeta) -> Report {
    build_with_task_order(episodes, meta, &[])
}

/// As [`build`], but tasks named in `task_order` come first, in that order (the suite's order,
/// as in the paper's table); the other tasks follow by name. Names not in the episodes are
/// ignored.
pub fn build_with_task_order(episodes: &[EpisodeLine], meta: &RunMeta, task_order: &[String]) -> Report {
    let mut sorted: Vec<&EpisodeLine> = episodes.iter().collect();
    // A total order on the lines' content, so that duplicates sort the same whatever the input.
    sorted.sort_by_cached_key(|e| {
        (e.task.clone(), e.variant, e.trial, e.seed, serde_json::to_string(e).unwrap_or_default())
    });

    let mut task_names: Vec<String> = Vec::new();
    for name in task_order {
        if !task_names.contains(name) && sorted.iter().any(|e| &e.task == name) {
            task_names.push(name.clone());
        }
    }
    let rest: BTreeSet<&String> = sorted.iter().map(|e| &e.task).filter(|t| !task_names.contains(t)).collect();
    task_names.extend(rest.into_iter().cloned());

    let mut tasks = Vec::with_capacity(task_names.len());
    let mut summaries = Vec::with_capacity(sorted.len());
    let mut causes_total: BTreeMap<String, u64> = BTreeMap::new();
    for name in &task_names {
        let of_task: Vec<&EpisodeLine> = sorted.iter().copied().filter(|e| &e.task == name).collect();
        warn_duplicates(&of_task);
        let task = task_report(name, &of_task);
        for map in [&task.causes.id, &task.causes.ood] {
            for (cause, count) in map {
                *causes_total.entry(cause.clone()).or_default() += count;
            }
        }
        summaries.extend(of_task.iter().map(|e| summarize(e)));
        tasks.push(task);
    }

    let average = average(&tasks);
    Report {
        v: REPORT_VERSION,
        planner: component(&meta.planner, episodes.iter().map(|e| e.planner.as_str())),
        grounder: component(&meta.grounder, episodes.iter().map(|e| e.grounder.as_str())),
        tracker: component(&meta.tracker, episodes.iter().map(|e| e.tracker.as_str())),
        world: Some(component("", episodes.iter().filter_map(|e| e.world.as_deref()))).filter(|w| !w.is_empty()),
        seed: meta.seed,
        tasks,
        average,
        episodes: summaries,
        causes_total,
    }
}

fn component<'a>(meta: &str, names: impl Iterator<Item = &'a str>) -> String {
    let distinct: BTreeSet<&str> = names.collect();
    if distinct.len() > 1 {
        return MIXED.to_string();
    }
    match (meta.is_empty(), distinct.into_iter().next()) {
        (true, Some(name)) => name.to_string(),
        _ => meta.to_string(),
    }
}

fn warn_duplicates(of_task: &[&EpisodeLine]) {
    for pair in of_task.windows(2) {
        if let [a, b] = pair {
            if a.variant == b.variant && a.trial == b.trial {
                tracing::warn!(
                    task = %a.task,
                    variant = a.variant.as_str(),
                    trial = a.trial,
                    "episodes.jsonl holds this trial more than once; every line is counted"
                );
            }
        }
    }
}

fn summarize(e: &EpisodeLine) -> EpisodeSummary {
    EpisodeSummary {
        task: e.task.clone(),
        variant: e.variant,
        trial: e.trial,
        seed: e.seed,
        steps: e
            .steps
            .iter()
            .map(|s| StepSummary { id: s.id.clone(), completed: s.completed, cause: s.cause })
            .collect(),
    }
}

/// Counts of one (task, variant) while aggregating.
#[derive(Debug, Default)]
struct Tally {
    trials: u64,
    steps_total: u64,
    steps_completed: u64,
    /// step id -> (completed, scored).
    per_step: BTreeMap<String, (u64, u64)>,
    causes: BTreeMap<String, u64>,
    /// step id -> the measured placements (error, tolerance).
    placements: BTreeMap<String, Vec<(f64, f64)>>,
}

impl Tally {
    fn add(&mut self, e: &EpisodeLine) {
        self.trials += 1;
        for step in &e.steps {
            if let Some(p) = step.placement {
                self.placements.entry(step.id.clone()).or_default().push((p.error_m, p.tolerance_m));
            }
            self.steps_total += 1;
            let entry = self.per_step.entry(step.id.clone()).or_default();
            entry.1 += 1;
            if step.completed {
                self.steps_completed += 1;
                entry.0 += 1;
            } else {
                let cause = step.cause.map_or(UNKNOWN_CAUSE, StepCause::as_str);
                *self.causes.entry(cause.to_string()).or_default() += 1;
            }
        }
    }

    fn stats(&self) -> Option<VariantStats> {
        (self.trials > 0).then(|| VariantStats {
            trials: self.trials,
            steps_total: self.steps_total,
            steps_completed: self.steps_completed,
            step_completion: ratio(self.steps_completed, self.steps_total),
            ci95: wilson_ci95(self.steps_completed, self.steps_total),
        })
    }

    fn placement(&self, step: &str, variant: Variant) -> Option<PlacementStats> {
        let all = self.placements.get(step).filter(|v| !v.is_empty())?;
        Some(PlacementStats {
            step: step.to_owned(),
            variant,
            placed: all.len() as u64,
            mean_error_m: all.iter().map(|(e, _)| e).sum::<f64>() / all.len() as f64,
            max_error_m: all.iter().map(|(e, _)| *e).fold(0.0, f64::max),
            misses: all.iter().filter(|(e, t)| e > t).count() as u64,
            tolerance_m: all.iter().map(|(_, t)| *t).fold(0.0, f64::max),
        })
    }

    fn step_rate(&self, id: &str) -> Option<f64> {
        self.per_step.get(id).filter(|(_, scored)| *scored > 0).map(|(done, scored)| ratio(*done, *scored))
    }
}

fn ratio(numerator: u64, denominator: u64) -> f64 {
    if denominator == 0 {
        0.0
    } else {
        numerator as f64 / denominator as f64
    }
}

fn task_report(name: &str, of_task: &[&EpisodeLine]) -> TaskReport {
    let mut id = Tally::default();
    let mut ood = Tally::default();
    let mut step_ids: Vec<String> = Vec::new();
    let mut seen: BTreeSet<&str> = BTreeSet::new();
    let mut steps_per_trial = 0u64;
    for e in of_task {
        match e.variant {
            Variant::Id => id.add(e),
            Variant::Ood => ood.add(e),
        }
        steps_per_trial = steps_per_trial.max(e.steps.len() as u64);
        for step in &e.steps {
            if seen.insert(step.id.as_str()) {
                step_ids.push(step.id.clone());
            }
        }
    }
    let id_stats = id.stats();
    let ood_stats = ood.stats();
    let retention = match (&id_stats, &ood_stats) {
        (Some(i), Some(o)) if i.step_completion > 0.0 => Some(o.step_completion / i.step_completion),
        _ => None,
    };
    let per_step = step_ids
        .iter()
        .map(|step| StepRate { id: step.clone(), id_rate: id.step_rate(step), ood_rate: ood.step_rate(step) })
        .collect();
    let placement = step_ids
        .iter()
        .flat_map(|step| [id.placement(step, Variant::Id), ood.placement(step, Variant::Ood)])
        .flatten()
        .collect();
    TaskReport {
        task: name.to_string(),
        steps_per_trial,
        id: id_stats,
        ood: ood_stats,
        retention,
        per_step,
        causes: VariantCauses { id: id.causes, ood: ood.causes },
        placement,
    }
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, count) = values.fold((0.0, 0u64), |(s, c), v| (s + v, c + 1));
    (count > 0).then(|| sum / count as f64)
}

fn average(tasks: &[TaskReport]) -> Average {
    let id = mean(tasks.iter().filter_map(|t| t.id.as_ref().map(|s| s.step_completion)));
    let ood = mean(tasks.iter().filter_map(|t| t.ood.as_ref().map(|s| s.step_completion)));
    let retention = match (id, ood) {
        (Some(i), Some(o)) if i > 0.0 => Some(o / i),
        _ => None,
    };
    Average { id, ood, retention }
}
