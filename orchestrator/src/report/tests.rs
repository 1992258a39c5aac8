use std::collections::BTreeMap;
use std::path::PathBuf;

use super::*;
use crate::episode::{EpisodeLine, StepCause, StepLine, Variant, EPISODE_LINE_VERSION};
use std::sync::atomic::{AtomicU64, Ordering};

type Step<'a> = (&'a str, bool, Option<StepCause>);

fn ep(task: &str, variant: Variant, trial: u32, steps: &[Step]) -> EpisodeLine {
    EpisodeLine {
        v: EPISODE_LINE_VERSION,
        task: task.to_string(),
        variant,
        trial,
        seed: 1000 + u64::from(trial) + if variant == Variant::Ood { 500 } else { 0 },
        planner: "scripted".to_string(),
        grounder: "oracle".to_string(),
        tracker: "oracle".to_string(),
        world: None,
        steps: steps
            .iter()
            .map(|(id, completed, cause)| StepLine {
                id: id.to_string(),
                completed: *completed,
                cause: *cause,
                attempts: 1,
                placement: None,
            })
            .collect(),
        sim_time_s: 12.5,
        record: None,
    }
}

const OK: Option<StepCause> = None;

/// Two tasks: `sort-bowls` (3 steps, 4 ID + 2 OOD trials) and `restore-layout`
/// (2 steps, 2 ID trials, no OOD), with failures.
fn fixture() -> Vec<EpisodeLine> {
    use StepCause::*;
    use Variant::{Id, Ood};
    let s = "sort-bowls";
    let r = "restore-layout";
    vec![
        ep(s, Id, 0, &[("a", true, OK), ("b", true, OK), ("c", true, OK)]),
        ep(s, Id, 1, &[("a", true, OK), ("b", true, OK), ("c", false, Some(GraspMissed))]),
        ep(s, Id, 2, &[("a", true, OK), ("b", false, Some(PlannerWrong)), ("c", false, Some(Skipped))]),
        ep(s, Id, 3, &[("a", true, OK), ("b", true, OK), ("c", true, OK)]),
        ep(s, Ood, 0, &[("a", true, OK), ("b", false, Some(TrackerLost)), ("c", false, Some(Skipped))]),
        ep(s, Ood, 1, &[("a", true, OK), ("b", true, OK), ("c", false, Some(Timeout))]),
        ep(r, Id, 0, &[("x", true, OK), ("y", true, OK)]),
        ep(r, Id, 1, &[("x", false, Some(Lost)), ("y", false, Some(Skipped))]),
    ]
}

fn meta() -> RunMeta {
    RunMeta { planner: "scripted".into(), grounder: "oracle".into(), tracker: "oracle".into(), seed: 7 }
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[allow(clippy::unwrap_used)]
fn json(report: &Report) -> String {
    render_json(report).unwrap()
}

/// A unique path under the system temp dir.
fn temp_path(name: &str) -> PathBuf {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    std::env::temp_dir().join(format!("gam-report-test-{}-{n}-{name}", std::process::id()))
}

#[allow(clippy::unwrap_used)]
fn jsonl(episodes: &[EpisodeLine]) -> String {
    episodes.iter().map(|e| serde_json::to_string(e).unwrap() + "\n").collect()
}

#[test]
fn wilson_known_values() {
    // Hand computation: p = 0.6875, z^2/n = 0.04801820, denominator 1.04801820,
    // center 0.67891, half-width 0.09959.
    let [lo, hi] = wilson_ci95(55, 80);
    assert!(close(lo, 0.579323, 1e-4), "{lo}");
    assert!(close(hi, 0.778497, 1e-4), "{hi}");
    // 0/10: lower bound exactly 0, upper z^2/n / (1 + z^2/n) = 0.277533.
    let [lo, hi] = wilson_ci95(0, 10);
    assert_eq!(lo, 0.0);
    assert!(close(hi, 0.277533, 1e-4), "{hi}");
    let [lo, hi] = wilson_ci95(10, 10);
    assert!(close(lo, 0.722467, 1e-4), "{lo}");
    assert_eq!(hi, 1.0);
    assert_eq!(wilson_ci95(0, 0), [0.0, 1.0]);
    // 1/2 is symmetric about 0.5.
    let [lo, hi] = wilson_ci95(1, 2);
    assert!(close(lo + hi, 1.0, 1e-12));
    assert!(close(lo, 0.094531, 1e-4), "{lo}");
}

#[test]
fn build_totals_rates_retention_average_causes() {
    let report = build(&fixture(), &meta());
    assert_eq!(report.v, REPORT_VERSION);
    assert_eq!((report.planner.as_str(), report.grounder.as_str(), report.seed), ("scripted", "oracle", 7));
    let names: Vec<&str> = report.tasks.iter().map(|t| t.task.as_str()).collect();
    assert_eq!(names, ["restore-layout", "sort-bowls"]);

    let restore = &report.tasks[0];
    assert_eq!(restore.steps_per_trial, 2);
    let id = restore.id.as_ref().unwrap();
    assert_eq!((id.trials, id.steps_total, id.steps_completed), (2, 4, 2));
    assert!(close(id.step_completion, 0.5, 1e-12));
    assert_eq!(id.ci95, wilson_ci95(2, 4));
    assert!(restore.ood.is_none());
    assert!(restore.retention.is_none());
    assert_eq!(restore.per_step.len(), 2);
    assert_eq!(restore.per_step[0], StepRate { id: "x".into(), id_rate: Some(0.5), ood_rate: None });
    assert_eq!(restore.per_step[1], StepRate { id: "y".into(), id_rate: Some(0.5), ood_rate: None });
    let want: BTreeMap<String, u64> = [("lost".to_string(), 1), ("skipped".to_string(), 1)].into();
    assert_eq!(restore.causes.id, want);
    assert!(restore.causes.ood.is_empty());

    let sort = &report.tasks[1];
    assert_eq!(sort.steps_per_trial, 3);
    let id = sort.id.as_ref().unwrap();
    assert_eq!((id.trials, id.steps_total, id.steps_completed), (4, 12, 9));
    assert!(close(id.step_completion, 0.75, 1e-12));
    let ood = sort.ood.as_ref().unwrap();
    assert_eq!((ood.trials, ood.steps_total, ood.steps_completed), (2, 6, 3));
    assert!(close(ood.step_completion, 0.5, 1e-12));
    assert!(close(sort.retention.unwrap(), 2.0 / 3.0, 1e-12));
    let rates: Vec<(&str, Option<f64>, Option<f64>)> =
        sort.per_step.iter().map(|s| (s.id.as_str(), s.id_rate, s.ood_rate)).collect();
    assert_eq!(rates, [("a", Some(1.0), Some(1.0)), ("b", Some(0.75), Some(0.5)), ("c", Some(0.5), Some(0.0))]);
    let want_id: BTreeMap<String, u64> =
        [("grasp-missed".to_string(), 1), ("planner-wrong".to_string(), 1), ("skipped".to_string(), 1)].into();
    let want_ood: BTreeMap<String, u64> =
        [("skipped".to_string(), 1), ("timeout".to_string(), 1), ("tracker-lost".to_string(), 1)].into();
    assert_eq!(sort.causes.id, want_id);
    assert_eq!(sort.causes.ood, want_ood);

    // Averages: ID over both tasks, OOD over sort-bowls only.
    assert!(close(report.average.id.unwrap(), 0.625, 1e-12));
    assert!(close(report.average.ood.unwrap(), 0.5, 1e-12));
    assert!(close(report.average.retention.unwrap(), 0.8, 1e-12));

    let total: BTreeMap<String, u64> =
        [("grasp-missed", 1), ("lost", 1), ("planner-wrong", 1), ("skipped", 3), ("timeout", 1), ("tracker-lost", 1)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect();
    assert_eq!(report.causes_total, total);

    // Episodes: task order, then ID before OOD, then trial.
    let order: Vec<(&str, Variant, u32)> =
        report.episodes.iter().map(|e| (e.task.as_str(), e.variant, e.trial)).collect();
    assert_eq!(
        order,
        [
            ("restore-layout", Variant::Id, 0),
            ("restore-layout", Variant::Id, 1),
            ("sort-bowls", Variant::Id, 0),
            ("sort-bowls", Variant::Id, 1),
            ("sort-bowls", Variant::Id, 2),
            ("sort-bowls", Variant::Id, 3),
            ("sort-bowls", Variant::Ood, 0),
            ("sort-bowls", Variant::Ood, 1),
        ]
    );
    assert_eq!(report.episodes[3].steps[2].cause, Some(StepCause::GraspMissed));
}

#[test]
fn build_task_order_mixed_components_and_missing_cause() {
    let mut episodes = fixture();
    episodes[0].planner = "molmo2".into();
    episodes[1].steps[2].cause = None;
    let order = ["sort-bowls".to_string(), "not-run".to_string()];
    let report = build_with_task_order(&episodes, &meta(), &order);
    let names: Vec<&str> = report.tasks.iter().map(|t| t.task.as_str()).collect();
    assert_eq!(names, ["sort-bowls", "restore-layout"]);
    assert_eq!(report.episodes[0].task, "sort-bowls");
    assert_eq!(report.planner, MIXED);
    assert_eq!(report.grounder, "oracle");
    assert_eq!(report.tasks[0].causes.id.get(UNKNOWN_CAUSE), Some(&1));

    // Empty meta names are filled from unanimous episodes.
    let report = build(&fixture(), &RunMeta { seed: 3, ..RunMeta::default() });
    assert_eq!((report.planner.as_str(), report.tracker.as_str(), report.seed), ("scripted", "oracle", 3));

    // No episodes: an empty report, averages null.
    let empty = build(&[], &meta());
    assert!(empty.tasks.is_empty());
    assert_eq!(empty.average, Average { id: None, ood: None, retention: None });
}

#[test]
fn build_zero_id_rate_gives_null_retention() {
    let episodes = vec![
        ep("t", Variant::Id, 0, &[("a", false, Some(StepCause::Dropped))]),
        ep("t", Variant::Ood, 0, &[("a", true, OK)]),
    ];
    let report = build(&episodes, &meta());
    assert_eq!(report.tasks[0].retention, None);
    assert_eq!(report.average.retention, None);
    assert_eq!(report.average.ood, Some(1.0));
}

#[test]
fn build_is_independent_of_line_order() {
    let episodes = fixture();
    let reference = json(&build(&episodes, &meta()));
    // Deterministic Fisher-Yates shuffles driven by an LCG.
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    for _ in 0..20 {
        let mut shuffled = episodes.clone();
        for i in (1..shuffled.len()).rev() {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let j = (state >> 33) as usize % (i + 1);
            shuffled.swap(i, j);
        }
        assert_eq!(json(&build(&shuffled, &meta())), reference);
    }
    let mut reversed = episodes;
    reversed.reverse();
    assert_eq!(json(&build(&reversed, &meta())), reference);
}

#[test]
fn json_round_trips() {
    let report = build(&fixture(), &meta());
    let back: Report = serde_json::from_str(&json(&report)).unwrap();
    assert_eq!(back, report);
    assert!(json(&report).ends_with("}\n"));
}

#[test]
fn read_episodes_skips_truncated_last_line() {
    let episodes = fixture();
    let mut text = jsonl(&episodes);
    let partial = serde_json::to_string(&episodes[0]).unwrap();
    text.push_str(&partial[..partial.len() / 2]);
    let path = temp_path("truncated.jsonl");
    std::fs::write(&path, &text).unwrap();
    let read = read_episodes(&path);
    std::fs::remove_file(&path).unwrap();
    assert_eq!(read.unwrap(), episodes);
}

#[test]
fn read_episodes_keeps_complete_unterminated_last_line() {
    let episodes = fixture();
    let text = jsonl(&episodes);
    let path = temp_path("unterminated.jsonl");
    std::fs::write(&path, text.trim_end()).unwrap();
    let read = read_episodes(&path);
    std::fs::remove_file(&path).unwrap();
    assert_eq!(read.unwrap(), episodes);
}

#[test]
fn read_episodes_errors_on_malformed_middle_line() {
    let episodes = fixture();
    let lines: Vec<String> = episodes.iter().map(|e| serde_json::to_string(e).unwrap()).collect();
    let text = format!("{}\n{{\"v\": 1, \"task\": \n{}\n", lines[0], lines[1]);
    let path = temp_path("malformed.jsonl");
    std::fs::write(&path, &text).unwrap();
    let read = read_episodes(&path);
    std::fs::remove_file(&path).unwrap();
    match read {
        Err(ReportError::Parse { path: p, line, message }) => {
            assert_eq!(p, path);
            assert_eq!(line, 2);
            assert!(!message.is_empty());
        }
        other => panic!("expected a parse error, got {other:?}"),
    }
    // The message names file:line.
    let err = ReportError::Parse { path: PathBuf::from("run/episodes.jsonl"), line: 2, message: "eof".into() };
    assert_eq!(err.to_string(), "run/episodes.jsonl:2: eof");
}

#[test]
fn read_episodes_errors_on_malformed_terminated_last_line() {
    let episodes = fixture();
    let text = format!("{}{{\"v\": 1\n", jsonl(&episodes[..1]));
    let path = temp_path("bad-last.jsonl");
    std::fs::write(&path, &text).unwrap();
    let read = read_episodes(&path);
    std::fs::remove_file(&path).unwrap();
    assert!(matches!(read, Err(ReportError::Parse { line: 2, .. })), "{read:?}");
}

#[test]
fn read_episodes_ignores_blank_lines() {
    let episodes = fixture();
    let lines: Vec<String> = episodes.iter().map(|e| serde_json::to_string(e).unwrap()).collect();
    let text = format!("\n{}\n\n   \n{}\r\n\n", lines.join("\n"), "");
    let path = temp_path("blank.jsonl");
    std::fs::write(&path, &text).unwrap();
    let read = read_episodes(&path);
    std::fs::remove_file(&path).unwrap();
    assert_eq!(read.unwrap(), episodes);
}

#[test]
fn read_episodes_missing_file_is_io_error() {
    let path = temp_path("missing.jsonl");
    assert!(matches!(read_episodes(&path), Err(ReportError::Io { path: p, .. }) if p == path));
}

#[test]
fn write_all_writes_every_file() {
    let report = build(&fixture(), &meta());
    let dir = temp_path("out");
    write_all(&report, &dir).unwrap();
    let svg = std::fs::read_to_string(dir.join("report.svg")).unwrap();
    let html = std::fs::read_to_string(dir.join("report.html")).unwrap();
    assert!(svg.starts_with("<svg") && html.contains(&svg), "the page holds the chart");
    let json_text = std::fs::read_to_string(dir.join("report.json")).unwrap();
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    let csv = std::fs::read_to_string(dir.join("report.csv")).unwrap();
    let back = read_report(&dir.join("report.json")).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(json_text, json(&report));
    assert_eq!(md, render_markdown(&report));
    assert_eq!(csv, render_csv(&report));
    assert_eq!(back, report);
}

#[test]
fn csv_quotes_awkward_task_names() {
    let episodes = vec![ep("a, \"b\"", Variant::Id, 0, &[("s", true, OK)])];
    let csv = render_csv(&build(&episodes, &meta()));
    assert!(csv.contains("\"a, \"\"b\"\"\",id,1,1,1,1,"), "{csv}");
    assert!(csv.contains("\"a, \"\"b\"\"\",ood,0,0,0,,,"), "{csv}");
}

#[test]
fn snapshot_report_json() {
    insta::assert_snapshot!("report_json", json(&build(&fixture(), &meta())));
}

#[test]
fn snapshot_report_markdown() {
    insta::assert_snapshot!("report_markdown", render_markdown(&build(&fixture(), &meta())));
}

#[test]
fn snapshot_report_csv() {
    insta::assert_snapshot!("report_csv", render_csv(&build(&fixture(), &meta())));
}

#[test]
fn snapshot_side_by_side() {
    let base = build(&fixture(), &meta());
    let mut other_episodes: Vec<EpisodeLine> = fixture()
        .into_iter()
        .filter(|e| e.task == "sort-bowls")
        .map(|e| EpisodeLine { planner: "molmo2".into(), ..e })
        .collect();
    other_episodes[2].steps[1] =
        StepLine { id: "b".into(), completed: true, cause: None, attempts: 2, placement: None };
    let mut clear = ep("clear-table", Variant::Id, 0, &[("p", true, OK), ("q", false, Some(StepCause::Unreachable))]);
    clear.planner = "molmo2".into();
    other_episodes.push(clear);
    let other = build(&other_episodes, &RunMeta { planner: "molmo2".into(), ..meta() });
    insta::assert_snapshot!(
        "side_by_side",
        render_side_by_side(&[("run-scripted".to_string(), base), ("run-molmo2".to_string(), other)])
    );
}

/// The text of every `<text>` element of an SVG, in order.
fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| t.split_once('>')?.1.split_once("</text>"))
        .map(|(t, _)| t.trim().to_owned())
        .collect()
}

#[test]
fn snapshot_report_svg() {
    let report = build(&fixture(), &meta());
    let svg = super::chart::render_svg(&[(String::new(), &report)]).unwrap();
    // One name per task and the average; two bars (ID, OOD) per task and average.
    let texts = svg_texts(&svg);
    for t in &report.tasks {
        assert!(texts.contains(&t.task), "{}: {texts:?}", t.task);
    }
    assert!(texts.iter().any(|t| t == "average") && texts.iter().any(|t| t.starts_with("retention ")), "{texts:?}");
    let bars = svg.matches("<rect").count();
    assert!(bars >= 2 * (report.tasks.len() + 1), "{bars} rects");
    insta::assert_snapshot!("report_svg", svg);
}

#[test]
fn snapshot_report_html() {
    let report = build(&fixture(), &meta());
    let svg = super::chart::render_svg(&[(String::new(), &report)]).unwrap();
    let html = super::html::render_html(&report, &svg, Path::new("/nonexistent-run-dir"), None).unwrap();
    assert_eq!(html.matches("<tr class=\"task\">").count(), report.tasks.len());
    assert_eq!(html.matches("<tr class=\"episode\"").count(), report.episodes.len());
    // The chart is inline; it is already held by the SVG snapshot.
    let (before, rest) = html.split_once("<figure id=\"chart\">").unwrap();
    let (_, after) = rest.split_once("</figure>").unwrap();
    insta::assert_snapshot!("report_html", format!("{before}<figure id=\"chart\">[report.svg]</figure>{after}"));
}

#[test]
fn snapshot_side_by_side_svg() {
    let base = build(&fixture(), &meta());
    let other = build(
        &fixture().into_iter().filter(|e| e.task == "sort-bowls").collect::<Vec<_>>(),
        &RunMeta { planner: "molmo2".into(), ..meta() },
    );
    let svg =
        super::chart::render_svg(&[("run-scripted".to_string(), &base), ("run-molmo2".to_string(), &other)]).unwrap();
    let texts = svg_texts(&svg);
    assert!(texts.iter().any(|t| t == "run-scripted ID") && texts.iter().any(|t| t == "run-molmo2 OOD"), "{texts:?}");
    insta::assert_snapshot!("side_by_side_svg", svg);
}

#[test]
fn placements_are_summarised_per_step_and_variant() {
    use crate::episode::StepPlacement;
    let mut lines = fixture();
    // restore-layout's step x: 12 mm and 70 mm from the spot (tolerance 40 mm).
    for (k, error_m) in [(6, 0.012), (7, 0.070)] {
        lines[k].steps[0].placement = Some(StepPlacement { error_m, tolerance_m: 0.04 });
    }
    let report = build(&lines, &meta());
    let t = report.tasks.iter().find(|t| t.task == "restore-layout").unwrap();
    assert_eq!(t.placement.len(), 1);
    let p = &t.placement[0];
    assert_eq!((p.step.as_str(), p.variant, p.placed, p.misses), ("x", Variant::Id, 2, 1));
    assert!(close(p.mean_error_m, 0.041, 1e-12) && close(p.max_error_m, 0.070, 1e-12));
    assert!(report.tasks.iter().find(|t| t.task == "sort-bowls").unwrap().placement.is_empty());
    let md = render_markdown(&report);
    assert!(md.contains("## Placement"), "{md}");
    assert!(md.contains("| restore-layout | x | ID | 2 | 41 | 70 | 1 (> 40 mm) |"), "{md}");
    // Without placements the report is as before: no section, no key.
    let plain = build(&fixture(), &meta());
    assert!(!render_markdown(&plain).contains("Placement"));
    assert!(!render_json(&plain).unwrap().contains("placement"));
    // Lines round-trip with the placement; old lines without it still read.
    let text = serde_json::to_string(&lines[6]).unwrap();
    assert!(text.contains(r#""placement":{"error_m":0.012,"tolerance_m":0.04}"#), "{text}");
    let back: EpisodeLine = serde_json::from_str(&text).unwrap();
    assert_eq!(back, lines[6]);
}
