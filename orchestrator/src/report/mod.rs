//! Step-completion reports: this module owns reading `episodes.jsonl` ([`read`]),
//! aggregating its lines into a [`Report`] (per-task ID/OOD step completion with Wilson 95%
//! intervals, retention, per-step rates, failure causes, suite averages), and writing it as
//! `report.json`, `report.md` and `report.csv`; plus the side-by-side markdown of several
//! runs for `gam report DIR DIR...`, which for two runs ends with their comparison
//! ([`compare`]: Newcombe's interval of the difference, paired McNemar counts).
//!
//! Reports are deterministic: the same episodes, in any order of lines, give the same bytes.
//! Everything is sorted and there are no wall-clock times. Because the order of lines in
//! `episodes.jsonl` depends on worker scheduling, [`build`] orders tasks by name; a caller
//! that knows the suite's order (the eval runner) passes it to [`build_with_task_order`].
//!
//! Files: [`model`] (the types), [`read`], [`stats`] (aggregation), one file per output
//! ([`markdown`], [`csv`], [`chart`] for `report.svg`, [`html`] for `report.html`),
//! [`side_by_side`] and [`compare`]; [`latency`], the planner's latency from the episode
//! records (`planner-latency.json` and the page; never in the deterministic files); this
//! file writes them all. Each depends only on `model` and on
//! the files below it, never on this one.

use std::path::Path;

pub mod chart;
pub mod compare;
pub mod csv;
pub mod html;
pub mod latency;
pub mod markdown;
pub mod model;
pub mod read;
pub mod side_by_side;
pub mod stats;

pub use compare::{compare, mcnemar_exact_p, newcombe_diff_ci95, render_comparison, ComparisonRow};
pub use csv::render_csv;
pub use markdown::render_markdown;
pub use model::*;
pub use read::{read_episodes, read_report};
pub use side_by_side::render_side_by_side;
pub use stats::{build, build_with_task_order, wilson_ci95};

/// Writes `report.json` (pretty, trailing newline), `report.md`, `report.csv`,
/// `report.svg` (the chart, [`chart`]) and `report.html` (the page, with the
/// episode records under `dir`, [`html`]) into `dir`, creating it if needed.
pub fn write_all(report: &Report, dir: &Path) -> Result<(), ReportError> {
    std::fs::create_dir_all(dir).map_err(|source| ReportError::Io { path: dir.to_path_buf(), source })?;
    let svg = chart::render_svg(&[(String::new(), report)])?;
    let latency = latency::planner_latency(report, dir);
    let html = html::render_html(report, &svg, dir, latency.as_ref())?;
    let latency_path = dir.join(latency::LATENCY_FILE);
    match &latency {
        Some(l) => {
            let text =
                serde_json::to_string_pretty(l).map_err(|e| ReportError::Serialize { message: e.to_string() })? + "\n";
            std::fs::write(&latency_path, text).map_err(|source| ReportError::Io { path: latency_path, source })?;
        }
        None => {
            let _ = std::fs::remove_file(&latency_path);
        }
    }
    let files = [
        ("report.json", render_json(report)?),
        ("report.md", render_markdown(report)),
        ("report.csv", render_csv(report)),
        ("report.svg", svg),
        ("report.html", html),
    ];
    for (name, content) in files {
        let path = dir.join(name);
        std::fs::write(&path, content).map_err(|source| ReportError::Io { path, source })?;
    }
    Ok(())
}

/// The content of `report.json`: pretty JSON with a trailing newline.
pub fn render_json(report: &Report) -> Result<String, ReportError> {
    let mut text =
        serde_json::to_string_pretty(report).map_err(|e| ReportError::Serialize { message: e.to_string() })?;
    text.push('\n');
    Ok(text)
}

#[cfg(test)]
mod tests;
