//! Planner latency, from the episode records (`episodes/<id>/episode.json`), not from
//! `episodes.jsonl`: wall-clock times differ between identical runs, so they stay out of
//! `report.json`, `report.md` and `report.csv` (which must not) and go to
//! `planner-latency.json` and the HTML page.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::model::Report;

/// File name of the latency figures in a run directory.
pub const LATENCY_FILE: &str = "planner-latency.json";

/// How long the run's planner took, over the episode records found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannerLatency {
    /// The run's planner (as the report names it).
    pub planner: String,
    /// Episode records read.
    pub episodes: u64,
    /// Selections asked (`planner_request` entries).
    pub requests: u64,
    /// Selections answered (`planner_answer` entries), whose latencies are below.
    pub answered: u64,
    /// Steps that asked the planner at least once.
    pub steps: u64,
    /// `requests / steps`.
    pub requests_per_step: f64,
    /// Median and 90th percentile of the answered selections' latency, milliseconds.
    pub median_ms: f64,
    pub p90_ms: f64,
    pub max_ms: f64,
    /// Model calls recorded (`planner_exchange` entries; 0 for a planner without a model).
    pub model_calls: u64,
    /// Of those, asks again after an unusable answer (`attempt` > 1).
    pub asks_again: u64,
}

/// Nearest-rank quantile of sorted samples.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// The latency figures of `report`'s episodes whose records are under `run_dir`; `None`
/// when no record has an answered selection. A record that cannot be read is skipped
/// with a warning: the figures say how many were read.
pub fn planner_latency(report: &Report, run_dir: &Path) -> Option<PlannerLatency> {
    let mut latencies = Vec::new();
    let (mut episodes, mut requests, mut steps, mut model_calls, mut asks_again) = (0u64, 0u64, 0u64, 0u64, 0u64);
    for e in &report.episodes {
        let dir = run_dir.join("episodes").join(crate::episode::episode_id(&e.task, e.variant, e.trial));
        if !dir.join(gam_memory::EPISODE_FILE).exists() {
            continue;
        }
        let record = match gam_memory::EpisodeRecord::read(&dir) {
            Ok(r) => r,
            Err(err) => {
                tracing::warn!("planner latency: skipping {}: {err}", dir.display());
                continue;
            }
        };
        episodes += 1;
        let mut asked: Vec<&str> = Vec::new();
        for entry in record.entries() {
            match entry {
                gam_memory::Entry::PlannerRequest { step, .. } => {
                    requests += 1;
                    if !asked.contains(&step.as_str()) {
                        asked.push(step);
                    }
                }
                gam_memory::Entry::PlannerAnswer { latency_ms, .. } if latency_ms.is_finite() => {
                    latencies.push(*latency_ms)
                }
                gam_memory::Entry::PlannerExchange { exchange, .. } => {
                    model_calls += 1;
                    if exchange.get("attempt").and_then(serde_json::Value::as_u64).is_some_and(|a| a > 1) {
                        asks_again += 1;
                    }
                }
                _ => {}
            }
        }
        steps += asked.len() as u64;
    }
    if latencies.is_empty() {
        return None;
    }
    latencies.sort_by(f64::total_cmp);
    Some(PlannerLatency {
        planner: report.planner.clone(),
        episodes,
        requests,
        answered: latencies.len() as u64,
        steps,
        requests_per_step: if steps == 0 { 0.0 } else { requests as f64 / steps as f64 },
        median_ms: quantile(&latencies, 0.5),
        p90_ms: quantile(&latencies, 0.9),
        max_ms: latencies[latencies.len() - 1],
        model_calls,
        asks_again,
    })
}
