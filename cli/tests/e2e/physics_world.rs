//! The physics world through `gam eval --world physics`: two runs with the same seed give
//! the same bytes, the report names the world, and a run directory of one world is not
//! resumed with the other; a count rule scores each iteration on its own object.

use std::path::Path;

use crate::support::{gam_output as gam, out_dir};

/// `gam eval` of two ID and one OOD trial of one task on `world`; `dir_flag` is `--out`
/// or `--resume`.
fn eval(dir: &Path, world: &str, dir_flag: &str) -> std::process::Output {
    let task = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks/sort_into_bowls.toml");
    let (task, dir) = (task.display().to_string(), dir.display().to_string());
    let mut args = vec!["eval", &task, "--trials-id", "2", "--trials-ood", "1", "--seed", "5", "--world", world];
    args.extend(["--planner", "oracle", "--grounder", "sim-truth", dir_flag, &dir]);
    gam(&args)
}

fn ok(out: &std::process::Output, what: &str) {
    assert!(out.status.success(), "{what}: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn physics_runs_are_deterministic_and_named_in_the_report() {
    let (a, b) = (out_dir("physics-a"), out_dir("physics-b"));
    ok(&eval(&a, "physics", "--out"), "the first physics run");
    ok(&eval(&b, "physics", "--out"), "the second physics run");
    for f in ["episodes.jsonl", "report.json", "report.md"] {
        let (x, y) = (std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap());
        assert!(x == y, "{f} differs between two physics runs with the same seed");
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(a.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["world"], "physics");
    let md = std::fs::read_to_string(a.join("report.md")).unwrap();
    assert!(md.contains("world `physics`"), "{md}");
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(a.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["world"], "embedded-physics");

    // The same directory resumed on the kinematic world is refused, naming the field.
    let resumed = eval(&a, "kinematic", "--resume");
    assert!(!resumed.status.success(), "resuming a physics run on the kinematic world must fail");
    let err = String::from_utf8_lossy(&resumed.stderr);
    assert!(err.contains("world"), "{err}");
}

/// `restore_layout` with `world = "<pin>"` under its name, in a temporary file.
fn pinned_scenario(pin: &str) -> std::path::PathBuf {
    let src =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks/restore_layout.toml"))
            .unwrap();
    let text = src.replacen("\ntitle = ", &format!("\nworld = \"{pin}\"\ntitle = "), 1);
    assert_ne!(text, src, "the scenario has a title line to put the pin before");
    let path = std::env::temp_dir().join(format!("gam-test-pinned-{pin}-{}.toml", std::process::id()));
    std::fs::write(&path, text).unwrap();
    path
}

/// One ID episode of `scenario` with the process's own environment (no GAM_WORLD);
/// returns the output and what run.json says of the world.
fn eval_default(scenario: &Path, extra: &[&str], name: &str) -> (std::process::Output, Option<String>) {
    let out = out_dir(name);
    let output = crate::support::gam_command()
        .env_remove("GAM_WORLD")
        .env("RUST_LOG", "warn")
        .args(["eval", &scenario.display().to_string(), "--trials-id", "1", "--trials-ood", "0"])
        .args(["--planner", "oracle", "--grounder", "sim-truth", "--out", &out.display().to_string()])
        .args(extra)
        .output()
        .unwrap();
    let world = std::fs::read(out.join("run.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v["world"].as_str().map(str::to_owned));
    (output, world)
}

#[test]
fn the_default_world_is_physics_and_a_scenario_may_pin_one() {
    let plain = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks/restore_layout.toml");
    let (o, world) = eval_default(&plain, &[], "default-world");
    ok(&o, "an eval without --world");
    assert_eq!(world.as_deref(), Some("embedded-physics"), "physics is the default");

    let pinned = pinned_scenario("kinematic");
    let (o, world) = eval_default(&pinned, &[], "pinned-world");
    ok(&o, "an eval of a scenario pinning the kinematic world");
    assert_eq!(world.as_deref(), Some("embedded"), "the scenario's pin wins over the default");

    let (o, _) = eval_default(&pinned, &["--world", "physics"], "pinned-conflict");
    assert!(!o.status.success(), "--world physics on a scenario pinning kinematic must fail");
    let err = String::from_utf8_lossy(&o.stderr);
    let at = format!("{}:4", pinned.display());
    assert!(err.contains(&at) && err.contains("kinematic") && err.contains("physics"), "{err}");
    let _ = std::fs::remove_file(pinned);
}

/// clear_the_table's first ID trial (seed 0, the default vision pipeline, physics): the
/// first iteration's block slips out of the fingers onto the table, and the two after it
/// each put their own object in the bin. The count rule asks each iteration for one more
/// object than the iterations achieved before it, so those two count.
#[test]
fn a_slipped_iteration_does_not_fail_the_ones_after_it() {
    let task = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks/clear_the_table.toml");
    let out = out_dir("physics-clear");
    let o = gam(&[
        "eval",
        &task.display().to_string(),
        "--trials-id",
        "1",
        "--trials-ood",
        "0",
        "--seed",
        "0",
        "--world",
        "physics",
        "--out",
        &out.display().to_string(),
    ]);
    ok(&o, "clear_the_table on physics");
    let line: serde_json::Value =
        serde_json::from_str(std::fs::read_to_string(out.join("episodes.jsonl")).unwrap().lines().next().unwrap())
            .unwrap();
    let steps: Vec<(String, bool, Option<String>)> = line["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["id"].as_str().unwrap().to_owned(), s["completed"] == true, s["cause"].as_str().map(str::to_owned)))
        .collect();
    assert_eq!(
        steps,
        [
            ("clear#1".to_owned(), false, Some("slipped".to_owned())),
            ("clear#2".to_owned(), true, None),
            ("clear#3".to_owned(), true, None),
        ],
        "{line}"
    );
}
