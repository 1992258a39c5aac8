//! The physics world through `gam eval --world physics`: two runs with the same seed give
//! the same bytes, the report names the world, and a run directory of one world is not
//! resumed with the other.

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
