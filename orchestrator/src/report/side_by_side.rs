//! Several runs side by side (`gam report DIR DIR...`, `gam eval --ablation`).

use std::fmt::Write as _;

use super::compare::render_comparison;
use super::markdown::{causes_table, cell, header, opt_pct, row, stats_cell, strings, DASH};
use super::model::{Report, TaskReport};

/// Markdown comparing runs side by side: one table with a column group (ID, OOD, retention)
/// per run, labelled by `label` (the run's directory name), and an average row; tasks in the
/// first run's order, then tasks only later runs have. Two runs end with their comparison
/// ([`render_comparison`]: the first minus the second).
pub fn render_side_by_side(runs: &[(String, Report)]) -> String {
    let mut out = String::from("# Step completion, side by side\n\n");
    for (label, report) in runs {
        let _ = writeln!(
            out,
            "- `{}`: planner `{}`, grounder `{}`, tracker `{}`, seed {}; {} episodes",
            label,
            report.planner,
            report.grounder,
            report.tracker,
            report.seed,
            report.episodes.len()
        );
    }
    if runs.is_empty() {
        out.push_str("No runs.\n");
        return out;
    }
    out.push('\n');

    let mut task_names: Vec<&str> = Vec::new();
    for (_, report) in runs {
        for t in &report.tasks {
            if !task_names.contains(&t.task.as_str()) {
                task_names.push(&t.task);
            }
        }
    }

    let mut head = strings(&["Task", "Steps"]);
    for (label, _) in runs {
        let label = cell(label);
        head.push(format!("{label} ID"));
        head.push(format!("{label} OOD"));
        head.push(format!("{label} Ret."));
    }
    out.push_str(&header(&head, 1));
    for name in task_names {
        let found: Vec<Option<&TaskReport>> =
            runs.iter().map(|(_, report)| report.tasks.iter().find(|t| t.task == name)).collect();
        let steps = found.iter().flatten().map(|t| t.steps_per_trial).max().unwrap_or(0);
        let mut cells = vec![cell(name), steps.to_string()];
        for task in found {
            match task {
                Some(t) => {
                    cells.push(stats_cell(t.id.as_ref()));
                    cells.push(stats_cell(t.ood.as_ref()));
                    cells.push(opt_pct(t.retention));
                }
                None => cells.extend([DASH.to_string(), DASH.to_string(), DASH.to_string()]),
            }
        }
        out.push_str(&row(&cells));
    }
    let mut cells = vec!["Average".to_string(), String::new()];
    for (_, report) in runs {
        cells.push(opt_pct(report.average.id));
        cells.push(opt_pct(report.average.ood));
        cells.push(opt_pct(report.average.retention));
    }
    out.push_str(&row(&cells));
    for (label, report) in runs {
        let _ = write!(out, "\n## Failure causes: `{label}`\n\n");
        out.push_str(&causes_table(report));
    }
    if let [(la, a), (lb, b)] = runs {
        out.push_str(&render_comparison(la, a, lb, b));
    }
    out
}
