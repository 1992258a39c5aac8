//! `report.csv`.

use std::fmt::Write as _;

use super::model::Report;
use crate::episode::Variant;

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// The content of `report.csv`: one row per (task, variant), then one `average` row per
/// variant (its `step_completion` is the mean of the per-task rates; counts and interval are
/// empty). A variant without trials has `trials` 0 and empty rates.
pub fn render_csv(report: &Report) -> String {
    let mut out = String::from("task,variant,trials,steps_total,steps_completed,step_completion,ci95_lo,ci95_hi\n");
    for t in &report.tasks {
        for (variant, stats) in [(Variant::Id, &t.id), (Variant::Ood, &t.ood)] {
            let line = match stats {
                Some(s) => format!(
                    "{},{},{},{},{},{},{},{}\n",
                    csv_field(&t.task),
                    variant.as_str(),
                    s.trials,
                    s.steps_total,
                    s.steps_completed,
                    s.step_completion,
                    s.ci95[0],
                    s.ci95[1]
                ),
                None => format!("{},{},0,0,0,,,\n", csv_field(&t.task), variant.as_str()),
            };
            out.push_str(&line);
        }
    }
    for (variant, rate) in [(Variant::Id, report.average.id), (Variant::Ood, report.average.ood)] {
        let rate = rate.map(|r| r.to_string()).unwrap_or_default();
        let _ = writeln!(out, "average,{},,,,{rate},,", variant.as_str());
    }
    out
}
