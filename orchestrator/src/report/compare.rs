//! Comparing two runs honestly: the difference in step completion with Newcombe's hybrid
//! score interval (independent samples), and, over the episodes both runs ran with the same
//! seed, a paired count of the steps only one of them completed with the exact McNemar
//! p-value. `gam report A B` appends it to the side-by-side markdown.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::markdown::{cell, header, row, DASH};
use super::model::{Report, VariantStats};
use super::stats::wilson_ci95;
use crate::episode::Variant;

/// Newcombe's hybrid score interval (his method 10, from the Wilson intervals of each
/// proportion, no continuity correction) of `s1/n1 - s2/n2`, 95%. A side with no trials
/// counts as wholly unknown: its Wilson interval is `[0, 1]`.
pub fn newcombe_diff_ci95(s1: u64, n1: u64, s2: u64, n2: u64) -> [f64; 2] {
    let rate = |s: u64, n: u64| if n == 0 { 0.5 } else { s.min(n) as f64 / n as f64 };
    let (p1, p2) = (rate(s1, n1), rate(s2, n2));
    let ([l1, u1], [l2, u2]) = (wilson_ci95(s1, n1), wilson_ci95(s2, n2));
    let d = p1 - p2;
    let lo = d - ((p1 - l1).powi(2) + (u2 - p2).powi(2)).sqrt();
    let hi = d + ((u1 - p1).powi(2) + (p2 - l2).powi(2)).sqrt();
    [lo.max(-1.0), hi.min(1.0)]
}

/// The exact two-sided McNemar p-value for `b` pairs where only the first completed and
/// `c` where only the second did: twice the smaller binomial tail of `Bin(b + c, 1/2)`,
/// at most 1; 1 when there is no discordant pair.
pub fn mcnemar_exact_p(b: u64, c: u64) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    // P(X <= k) for X ~ Bin(n, 1/2), summed in log space so that large n does not overflow.
    let k = b.min(c);
    let ln_half_n = n as f64 * 0.5f64.ln();
    let mut ln_choose = 0.0; // ln C(n, 0)
    let mut tail = 0.0;
    for i in 0..=k {
        if i > 0 {
            ln_choose += ((n - i + 1) as f64).ln() - (i as f64).ln();
        }
        tail += (ln_choose + ln_half_n).exp();
    }
    (2.0 * tail).min(1.0)
}

/// One row of a comparison: a (task or all tasks, variant).
#[derive(Debug, Clone, PartialEq)]
pub struct ComparisonRow {
    /// The task, or `None` for all tasks pooled.
    pub task: Option<String>,
    /// The variant.
    pub variant: Variant,
    /// Completed and scored steps of the first run.
    pub a: (u64, u64),
    /// Completed and scored steps of the second run.
    pub b: (u64, u64),
    /// First minus second step completion; `None` when a run has no scored step here
    /// (then the row is not in the pooled one either).
    pub difference: Option<f64>,
    /// Newcombe's 95% interval of the difference, when there is one.
    pub ci95: Option<[f64; 2]>,
    /// Over the steps of episodes both ran with the same (task, variant, trial, seed):
    /// steps only the first completed, steps only the second did, and the exact McNemar
    /// p-value; `None` when the runs share no episode.
    pub paired: Option<(u64, u64, f64)>,
}

/// Compares run `a` with run `b`, per task (in `a`'s order, then `b`'s other tasks) and
/// variant, then per variant the steps of the tasks both ran pooled (`task: None`). Rows
/// where both runs lack the variant are left out; a task only one run has gets a row
/// without a difference.
pub fn compare(a: &Report, b: &Report) -> Vec<ComparisonRow> {
    let mut tasks: Vec<&str> = a.tasks.iter().map(|t| t.task.as_str()).collect();
    for t in &b.tasks {
        if !tasks.contains(&t.task.as_str()) {
            tasks.push(&t.task);
        }
    }
    let counts = |r: &Report, task: &str, variant: Variant| -> Option<(u64, u64)> {
        let t = r.tasks.iter().find(|t| t.task == task)?;
        let s: Option<&VariantStats> = match variant {
            Variant::Id => t.id.as_ref(),
            Variant::Ood => t.ood.as_ref(),
        };
        s.map(|s| (s.steps_completed, s.steps_total))
    };
    let pairs = paired_counts(a, b);
    let mut rows = Vec::new();
    for variant in [Variant::Id, Variant::Ood] {
        let mut pooled_a = (0, 0);
        let mut pooled_b = (0, 0);
        let mut pooled_pairs: Option<(u64, u64)> = None;
        let mut any = false;
        for task in &tasks {
            let (ca, cb) = (counts(a, task, variant), counts(b, task, variant));
            if ca.is_none() && cb.is_none() {
                continue;
            }
            let (ca, cb) = (ca.unwrap_or((0, 0)), cb.unwrap_or((0, 0)));
            let paired = pairs.get(&(task.to_string(), variant)).copied();
            if ca.1 > 0 && cb.1 > 0 {
                any = true;
                pooled_a = (pooled_a.0 + ca.0, pooled_a.1 + ca.1);
                pooled_b = (pooled_b.0 + cb.0, pooled_b.1 + cb.1);
                if let Some((x, y)) = paired {
                    let p = pooled_pairs.get_or_insert((0, 0));
                    *p = (p.0 + x, p.1 + y);
                }
            }
            rows.push(row_of(Some(task.to_string()), variant, ca, cb, paired));
        }
        if any {
            rows.push(row_of(None, variant, pooled_a, pooled_b, pooled_pairs));
        }
    }
    rows
}

fn row_of(
    task: Option<String>,
    variant: Variant,
    a: (u64, u64),
    b: (u64, u64),
    paired: Option<(u64, u64)>,
) -> ComparisonRow {
    let both = a.1 > 0 && b.1 > 0;
    let rate = |(s, n): (u64, u64)| s as f64 / n as f64;
    ComparisonRow {
        task,
        variant,
        a,
        b,
        difference: both.then(|| rate(a) - rate(b)),
        ci95: both.then(|| newcombe_diff_ci95(a.0, a.1, b.0, b.1)),
        paired: paired.map(|(x, y)| (x, y, mcnemar_exact_p(x, y))),
    }
}

/// Per (task, variant): steps only `a` completed and steps only `b` completed, over the
/// episodes with the same (task, variant, trial, seed) in both, steps matched by id.
fn paired_counts(a: &Report, b: &Report) -> BTreeMap<(String, Variant), (u64, u64)> {
    let mut out: BTreeMap<(String, Variant), (u64, u64)> = BTreeMap::new();
    for ea in &a.episodes {
        let Some(eb) = b
            .episodes
            .iter()
            .find(|e| e.task == ea.task && e.variant == ea.variant && e.trial == ea.trial && e.seed == ea.seed)
        else {
            continue;
        };
        let counts = out.entry((ea.task.clone(), ea.variant)).or_default();
        for sa in &ea.steps {
            if let Some(sb) = eb.steps.iter().find(|s| s.id == sa.id) {
                match (sa.completed, sb.completed) {
                    (true, false) => counts.0 += 1,
                    (false, true) => counts.1 += 1,
                    _ => {}
                }
            }
        }
    }
    out
}

fn signed_pct(x: f64) -> String {
    // No "-0.0%": a difference that rounds to zero reads as one.
    let v = (x * 1000.0).round() / 10.0;
    if v == 0.0 {
        "0.0%".into()
    } else {
        format!("{v:+.1}%")
    }
}

/// The markdown section comparing run `a` (labelled `label_a`) with run `b`.
pub fn render_comparison(label_a: &str, a: &Report, label_b: &str, b: &Report) -> String {
    let (la, lb) = (cell(label_a), cell(label_b));
    let mut out = format!("\n## `{la}` − `{lb}`\n\n");
    let _ = writeln!(
        out,
        "Step completion of `{la}` minus `{lb}`, with the 95% interval of the difference \
         (Newcombe's hybrid score method); the pooled rows count the steps of the tasks both \
         runs have. Paired: over the steps of the episodes both runs \
         ran with the same task, variant, trial and seed, the steps only `{la}` completed, \
         the steps only `{lb}` completed, and the exact McNemar p-value."
    );
    out.push('\n');
    let head = [
        "Task".to_string(),
        "Variant".into(),
        la.clone(),
        lb.clone(),
        "Difference".into(),
        "95% interval".into(),
        format!("Only `{la}`"),
        format!("Only `{lb}`"),
        "McNemar p".into(),
    ];
    out.push_str(&header(&head, 2));
    let rows = compare(a, b);
    if rows.is_empty() {
        out.push_str("\nNo task in common and no episodes.\n");
        return out;
    }
    for r in rows {
        let task = r.task.as_deref().map_or_else(|| "Tasks in both, pooled".to_string(), cell);
        let (pa, pb, p) = match r.paired {
            Some((x, y, p)) => {
                (x.to_string(), y.to_string(), if p >= 1e-4 { format!("{p:.4}") } else { format!("{p:.1e}") })
            }
            None => (DASH.to_string(), DASH.to_string(), DASH.to_string()),
        };
        out.push_str(&row(&[
            task,
            r.variant.as_str().to_uppercase(),
            format!("{}/{}", r.a.0, r.a.1),
            format!("{}/{}", r.b.0, r.b.1),
            r.difference.map_or_else(|| DASH.to_string(), signed_pct),
            r.ci95.map_or_else(|| DASH.to_string(), |c| format!("[{:.1}, {:.1}]", c[0] * 100.0, c[1] * 100.0)),
            pa,
            pb,
            p,
        ]));
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 5e-5 && (a[1] - b[1]).abs() < 5e-5
    }

    /// Newcombe (1998), "Interval estimation for the difference between independent
    /// proportions: comparison of eleven methods", Statistics in Medicine 17, 873-890,
    /// Table II, method 10 (score method, no continuity correction), to 4 decimals.
    #[test]
    fn newcombe_intervals_match_the_published_worked_examples() {
        for (s1, n1, s2, n2, want) in [
            (56, 70, 48, 80, [0.0524, 0.3339]),
            (9, 10, 3, 10, [0.1705, 0.8090]),
            (6, 7, 2, 7, [0.0582, 0.8062]),
            (5, 56, 0, 29, [-0.0381, 0.1926]),
            (0, 10, 0, 20, [-0.1611, 0.2775]),
            (0, 10, 0, 10, [-0.2775, 0.2775]),
            (10, 10, 0, 20, [0.6791, 1.0]),
            (10, 10, 0, 10, [0.6075, 1.0]),
        ] {
            let got = newcombe_diff_ci95(s1, n1, s2, n2);
            assert!(close(got, want), "{s1}/{n1} - {s2}/{n2}: {got:?}, published {want:?}");
        }
    }

    #[test]
    fn mcnemar_is_the_exact_binomial_tail() {
        // 1 vs 9 discordant pairs: 2 * (C(10,0) + C(10,1)) / 2^10 = 22/1024.
        assert!((mcnemar_exact_p(1, 9) - 22.0 / 1024.0).abs() < 1e-12);
        assert!((mcnemar_exact_p(9, 1) - 22.0 / 1024.0).abs() < 1e-12);
        // 0 vs 5: 2/32.
        assert!((mcnemar_exact_p(0, 5) - 0.0625).abs() < 1e-12);
        // 2 vs 8: 2 * (1 + 10 + 45) / 1024 = 112/1024.
        assert!((mcnemar_exact_p(2, 8) - 112.0 / 1024.0).abs() < 1e-12);
        assert_eq!(mcnemar_exact_p(4, 4), 1.0);
        assert_eq!(mcnemar_exact_p(0, 0), 1.0);
        // Large counts stay finite: 400 vs 600 is far past 1e-9.
        let p = mcnemar_exact_p(400, 600);
        assert!(p > 0.0 && p < 1e-9, "{p}");
    }
}
