//! `report.md`, and the table pieces the side-by-side view shares.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::model::{Report, VariantStats};

pub(super) const DASH: &str = "—";

pub(super) fn pct(rate: f64) -> String {
    format!("{:.1}%", rate * 100.0)
}

pub(super) fn opt_pct(rate: Option<f64>) -> String {
    rate.map_or_else(|| DASH.to_string(), pct)
}

/// `68.8% [57.1, 78.4] (55/80)`, or a dash for a missing variant.
pub(super) fn stats_cell(stats: Option<&VariantStats>) -> String {
    match stats {
        None => DASH.to_string(),
        Some(s) => format!(
            "{} [{:.1}, {:.1}] ({}/{})",
            pct(s.step_completion),
            s.ci95[0] * 100.0,
            s.ci95[1] * 100.0,
            s.steps_completed,
            s.steps_total
        ),
    }
}

/// Escapes text for a markdown table cell.
pub(super) fn cell(text: &str) -> String {
    text.replace('\\', "\\\\").replace('|', "\\|").replace(['\n', '\r'], " ")
}

pub(super) fn row(cells: &[String]) -> String {
    format!("| {} |\n", cells.join(" | "))
}

pub(super) fn header(cells: &[String], right_aligned_from: usize) -> String {
    let rule: Vec<String> =
        (0..cells.len()).map(|i| if i < right_aligned_from { "---".to_string() } else { "---:".to_string() }).collect();
    format!("{}{}", row(cells), row(&rule))
}

pub(super) fn strings(items: &[&str]) -> Vec<String> {
    items.iter().map(|s| s.to_string()).collect()
}

/// The content of `report.md`: the run, the step-completion table (as in the paper), a
/// per-step table per task, and the failure causes.
pub fn render_markdown(report: &Report) -> String {
    let mut out = String::new();
    out.push_str("# Step completion report\n\n");
    let _ = writeln!(
        out,
        "Planner `{}`, grounder `{}`, tracker `{}`{}, seed {}; {} episodes.\n",
        report.planner,
        report.grounder,
        report.tracker,
        report.world.as_deref().map(|w| format!(", world `{w}`")).unwrap_or_default(),
        report.seed,
        report.episodes.len()
    );

    out.push_str("## Step completion\n\n");
    out.push_str("Rates with Wilson 95% intervals and (completed/total steps).\n\n");
    out.push_str(&header(&strings(&["Task", "Steps", "ID", "OOD", "Retention"]), 1));
    for t in &report.tasks {
        out.push_str(&row(&[
            cell(&t.task),
            t.steps_per_trial.to_string(),
            stats_cell(t.id.as_ref()),
            stats_cell(t.ood.as_ref()),
            opt_pct(t.retention),
        ]));
    }
    out.push_str(&row(&[
        "Average".to_string(),
        String::new(),
        opt_pct(report.average.id),
        opt_pct(report.average.ood),
        opt_pct(report.average.retention),
    ]));

    out.push_str("\n## Per step\n");
    for t in &report.tasks {
        let _ = writeln!(out, "\n### {}\n", t.task);
        out.push_str(&header(&strings(&["Step", "ID", "OOD"]), 1));
        for s in &t.per_step {
            out.push_str(&row(&[cell(&s.id), opt_pct(s.id_rate), opt_pct(s.ood_rate)]));
        }
    }

    out.push_str("\n## Failure causes\n\n");
    out.push_str(&causes_table(report));
    if report.tasks.iter().any(|t| !t.placement.is_empty()) {
        out.push_str("\n## Placement\n\n");
        out.push_str(
            "Where each step's placed object came to rest from its spot, and how many beyond the tolerance.\n\n",
        );
        out.push_str(&placement_table(report));
    }
    out
}

pub(super) fn placement_table(report: &Report) -> String {
    let mut out =
        header(&strings(&["Task", "Step", "Variant", "Placed", "Mean (mm)", "Max (mm)", "Beyond tolerance"]), 3);
    for t in &report.tasks {
        for p in &t.placement {
            out.push_str(&row(&[
                cell(&t.task),
                cell(&p.step),
                p.variant.as_str().to_uppercase(),
                p.placed.to_string(),
                format!("{:.0}", p.mean_error_m * 1e3),
                format!("{:.0}", p.max_error_m * 1e3),
                format!("{} (> {:.0} mm)", p.misses, p.tolerance_m * 1e3),
            ]));
        }
    }
    out
}

pub(super) fn causes_table(report: &Report) -> String {
    if report.causes_total.is_empty() {
        return "No failed steps.\n".to_string();
    }
    // Columns: every (task, variant) that has trials.
    let mut columns: Vec<(String, &BTreeMap<String, u64>)> = Vec::new();
    for t in &report.tasks {
        if t.id.is_some() {
            columns.push((format!("{} ID", cell(&t.task)), &t.causes.id));
        }
        if t.ood.is_some() {
            columns.push((format!("{} OOD", cell(&t.task)), &t.causes.ood));
        }
    }
    let mut causes: Vec<(&String, u64)> = report.causes_total.iter().map(|(c, n)| (c, *n)).collect();
    causes.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(b.0)));

    let mut head = vec!["Cause".to_string()];
    head.extend(columns.iter().map(|(name, _)| name.clone()));
    head.push("Total".to_string());
    let mut out = header(&head, 1);
    for (cause, total) in causes {
        let mut cells = vec![cell(cause)];
        cells.extend(columns.iter().map(|(_, map)| map.get(cause).copied().unwrap_or(0).to_string()));
        cells.push(total.to_string());
        out.push_str(&row(&cells));
    }
    out
}
