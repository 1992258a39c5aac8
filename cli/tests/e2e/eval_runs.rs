//! `gam eval`, `gam run` and `gam report` as a user runs them (the binary, in its own
//! process): reproducible reports, scenario errors that stop everything, and the memory
//! rule of the Uncover task (a run killed part-way is in `eval_scale`).

use std::path::Path;

use crate::support::{gam_output as gam, out_dir};

fn scenario(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks").join(name).display().to_string()
}

#[test]
fn same_seed_same_report_bytes() {
    let (a, b) = (out_dir("det-a"), out_dir("det-b"));
    let sc = scenario("sort_into_bowls.toml");
    for d in [&a, &b] {
        let out =
            gam(&["eval", &sc, "--trials-id", "2", "--trials-ood", "1", "--seed", "5", "--out", d.to_str().unwrap()]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(stdout.contains("| sort_into_bowls |") && stdout.contains("episodes/s"), "{stdout}");
    }
    let ra = std::fs::read(a.join("report.json")).unwrap();
    let rb = std::fs::read(b.join("report.json")).unwrap();
    assert_eq!(ra, rb, "report.json differs between identical runs");
    let report: serde_json::Value = serde_json::from_slice(&ra).unwrap();
    assert_eq!(report["tasks"][0]["task"], "sort_into_bowls");
    assert_eq!(report["tasks"][0]["steps_per_trial"], 4);
    assert_eq!(report["tasks"][0]["id"]["trials"], 2);
    assert_eq!(report["episodes"].as_array().unwrap().len(), 3);
    for f in ["report.md", "report.csv", "report.svg", "episodes.jsonl", "episodes/sort_into_bowls_id_000/episode.json"]
    {
        assert!(a.join(f).exists(), "{f}");
    }
    // Replaying the recorded selections re-runs the episodes exactly.
    let c = out_dir("det-replay");
    let replay = format!("replay={}", a.display());
    let out = gam(&[
        "eval",
        &sc,
        "--planner",
        &replay,
        "--trials-id",
        "2",
        "--trials-ood",
        "1",
        "--seed",
        "5",
        "--out",
        c.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rc: serde_json::Value = serde_json::from_slice(&std::fs::read(c.join("report.json")).unwrap()).unwrap();
    assert!(rc["planner"].as_str().unwrap().starts_with("replay"), "{}", rc["planner"]);
    assert_eq!(rc["episodes"], report["episodes"], "the replayed episodes differ");
}

#[test]
fn scenario_errors_stop_everything() {
    let dir = out_dir("bad-scenario");
    std::fs::create_dir_all(&dir).unwrap();
    let src = std::fs::read_to_string(scenario("sort_into_bowls.toml")).unwrap();
    let cases = [
        (
            "typo.toml",
            src.replacen("operation = \"pick up the red block", "opration = \"pick up the red block", 1),
            "did you mean `operation`?",
        ),
        (
            "missing.toml",
            src.replacen("instruction = \"Sort the objects into the bowls of their colour.\"\n", "", 1),
            "missing field `instruction`",
        ),
        ("unknown.toml", src.replacen("ref = \"red_bowl\" }", "ref = \"red_bowel\" }", 1), "did you mean `red_bowl`?"),
        (
            "selfdep.toml",
            src.replacen(
                "id = \"green_block\"\noperation",
                "id = \"green_block\"\ndepends_on = [\"green_block\"]\noperation",
                1,
            ),
            "depends on itself",
        ),
    ];
    for (name, text, expect) in cases {
        let path = dir.join(name);
        std::fs::write(&path, &text).unwrap();
        let out_run = dir.join(format!("{name}.run"));
        let out = gam(&["eval", path.to_str().unwrap(), "--out", out_run.to_str().unwrap()]);
        assert!(!out.status.success(), "{name} ran");
        let err = String::from_utf8_lossy(&out.stderr);
        let located = format!("{}:", path.display());
        assert!(err.contains(&located) && err.contains(expect), "{name}: {err}");
        // file:line:column
        let after = err.split(&located).nth(1).unwrap_or_default();
        let mut parts = after.split(':');
        assert!(parts.next().unwrap_or_default().parse::<usize>().is_ok(), "{name}: no line in {err}");
        assert!(parts.next().unwrap_or_default().parse::<usize>().is_ok(), "{name}: no column in {err}");
        assert!(!out_run.join("episodes.jsonl").exists(), "{name}: something ran");
    }
}

#[test]
fn uncover_needs_memory() {
    let sc = scenario("uncover_rgb.toml");
    let rate = |planner: &str| {
        let d = out_dir(&format!("mem-{planner}"));
        let out = gam(&[
            "eval",
            &sc,
            "--planner",
            planner,
            "--trials-id",
            "2",
            "--trials-ood",
            "0",
            "--out",
            d.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let r: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("report.json")).unwrap()).unwrap();
        (r["tasks"][0]["id"]["step_completion"].as_f64().unwrap(), d)
    };
    let (with_memory, d) = rate("oracle");
    let (without, d_amnesic) = rate("amnesic");
    assert!(with_memory >= 0.99, "the planner that remembers: {with_memory}");
    assert!(without < 0.5, "the planner that ignores memory: {without}");
    // `gam report` side by side: one pair of bars per run in the chart.
    let side = d.parent().unwrap().join("side-by-side");
    let out = gam(&["report", d.to_str().unwrap(), d_amnesic.to_str().unwrap(), "--out", side.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let svg = std::fs::read_to_string(side.join("report.svg")).unwrap();
    let md = std::fs::read_to_string(side.join("report.md")).unwrap();
    for run in [&d, &d_amnesic] {
        let name = run.file_name().unwrap().to_string_lossy();
        assert!(svg.contains(&format!("{name} ID")) && md.contains(name.as_ref()), "{name} missing: {svg}");
    }
    // The request of step 1 carried the first keyframe as context.
    let rec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("episodes/uncover_rgb_id_000/episode.json")).unwrap()).unwrap();
    let req = rec["entries"]
        .as_array()
        .unwrap()
        .iter()
        .find(|e| e["entry"]["type"] == "planner_request" && e["entry"]["step"] == "uncover_red")
        .expect("a planner request for step 1");
    let ctx = &req["entry"]["request"]["context"];
    assert_eq!(ctx[0]["keyframe"], 0);
    assert_eq!(ctx[0]["label"], "start");
}
