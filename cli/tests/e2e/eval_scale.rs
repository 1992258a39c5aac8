//! Evaluation at scale, as a user runs it: `gam eval --workers N`, `--shard K/N` with
//! `gam report --merge`, and `--resume` after a SIGKILL all give the same bytes as one
//! uninterrupted run on one worker; merges and resumes of different runs are refused
//! with the field that differs.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use crate::support::{gam_command, gam_output as gam, out_dir};

fn scenario(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks").join(name).display().to_string()
}

/// The suite of these tests: two tasks, 2 ID and 1 OOD trial each (6 episodes), seed 3.
fn suite_args(out: &Path) -> Vec<String> {
    [
        scenario("sort_into_bowls.toml"),
        scenario("restore_layout.toml"),
        "--trials-id".into(),
        "2".into(),
        "--trials-ood".into(),
        "1".into(),
        "--seed".into(),
        "3".into(),
        "--out".into(),
        out.display().to_string(),
    ]
    .into()
}

fn eval(out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["eval".to_owned()];
    args.extend(suite_args(out));
    args.extend(extra.iter().map(|s| (*s).to_owned()));
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    gam(&refs)
}

fn ok(out: &std::process::Output, what: &str) {
    assert!(out.status.success(), "{what}: {}", String::from_utf8_lossy(&out.stderr));
}

/// The files that must be byte-identical between equivalent runs.
const SAME: [&str; 5] = ["run.json", "episodes.jsonl", "report.json", "report.md", "report.csv"];

fn assert_same(a: &Path, b: &Path, what: &str) {
    for f in SAME {
        let (x, y) = (std::fs::read(a.join(f)).unwrap(), std::fs::read(b.join(f)).unwrap());
        assert!(x == y, "{what}: {f} differs between {} and {}", a.display(), b.display());
    }
    let ids = |d: &Path| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> =
            std::fs::read_dir(d.join("episodes")).unwrap().map(|e| e.unwrap().file_name().into()).collect();
        v.sort();
        v
    };
    assert_eq!(ids(a), ids(b), "{what}: the episode folders differ");
}

#[test]
fn workers_and_merged_shards_give_the_same_bytes_as_one_worker() {
    let (one, three) = (out_dir("scale-w1"), out_dir("scale-w3"));
    ok(&eval(&one, &[]), "--workers 1");
    ok(&eval(&three, &["--workers", "3"]), "--workers 3");
    assert_same(&one, &three, "--workers 3");
    let lines = std::fs::read_to_string(one.join("episodes.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 6, "{lines}");
    let (s1, s2, merged) = (out_dir("scale-s1"), out_dir("scale-s2"), out_dir("scale-merged"));
    ok(&eval(&s1, &["--shard", "1/2"]), "--shard 1/2");
    ok(&eval(&s2, &["--shard", "2/2", "--workers", "2"]), "--shard 2/2");
    assert_eq!(std::fs::read_to_string(s1.join("episodes.jsonl")).unwrap().lines().count(), 3);
    let (s1s, s2s, ms) = (s1.display().to_string(), s2.display().to_string(), merged.display().to_string());
    // Shards in any order.
    ok(&gam(&["report", "--merge", &ms, &s2s, &s1s]), "gam report --merge");
    assert_same(&one, &merged, "--shard 1/2 + 2/2 merged");

    // A shard of another seed is refused, naming the file and the field.
    let other = out_dir("scale-s2-seed4");
    let mut args = vec!["eval".to_owned()];
    args.extend(suite_args(&other).into_iter().map(|a| if a == "3" { "4".to_owned() } else { a }));
    args.extend(["--shard".to_owned(), "2/2".to_owned()]);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    ok(&gam(&refs), "--shard 2/2 --seed 4");
    let bad = out_dir("scale-merge-bad");
    let out = gam(&["report", "--merge", &bad.display().to_string(), &s1s, &other.display().to_string()]);
    assert!(!out.status.success(), "a merge of different seeds was accepted");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("run.json") && err.contains("`seed`: 3 in the run directory, 4 now"), "{err}");
    // A missing shard is named.
    let out = gam(&["report", "--merge", &bad.display().to_string(), &s1s]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("shard 2/2 of the 2 is missing"), "{err}");
}

#[test]
fn a_killed_eval_resumes_to_the_same_bytes() {
    let (reference, killed) = (out_dir("resume-ref"), out_dir("resume-killed"));
    ok(&eval(&reference, &[]), "the uninterrupted run");
    let mut args = vec!["eval".to_owned()];
    args.extend(suite_args(&killed));
    let mut child = gam_command()
        .args(&args)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let jsonl = killed.join("episodes.jsonl");
    let start = Instant::now();
    loop {
        let n = std::fs::read_to_string(&jsonl).map(|s| s.lines().count()).unwrap_or(0);
        if n >= 2 || start.elapsed() > Duration::from_secs(240) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let kept = std::fs::read_to_string(&jsonl).unwrap();
    let complete = kept.lines().filter(|l| serde_json::from_str::<serde_json::Value>(l).is_ok()).count();
    assert!((2..6).contains(&complete), "the run was not killed part-way: {kept}");
    // What was recorded is readable as it is.
    ok(&gam(&["report", &killed.display().to_string()]), "gam report on the killed run");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(killed.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["episodes"].as_array().unwrap().len(), complete);

    // Another seed or planner is refused, naming the difference, and nothing is lost.
    let dir = killed.display().to_string();
    for (flag, value, field) in
        [("--seed", "4", "`seed`: 3 in the run directory, 4 now"), ("--planner", "oracle", "`planner`")]
    {
        let mut args = vec!["eval".to_owned()];
        args.extend(suite_args(&killed).into_iter().map(|a| {
            if flag == "--seed" && a == "3" {
                value.to_owned()
            } else {
                a
            }
        }));
        if flag == "--planner" {
            args.extend([flag.to_owned(), value.to_owned()]);
        }
        args.extend(["--resume".to_owned(), dir.clone()]);
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = gam(&refs);
        assert!(!out.status.success(), "a resume with {flag} {value} was accepted");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("refusing to resume") && err.contains(field), "{flag}: {err}");
        assert_eq!(std::fs::read_to_string(&jsonl).unwrap(), kept, "a refused resume changed episodes.jsonl");
    }

    let out = eval(&killed, &["--resume", &dir, "--workers", "2"]);
    ok(&out, "--resume");
    assert_same(&reference, &killed, "killed and resumed");
    // The rebuilt report of a run directory is the eval's own.
    let before = std::fs::read(killed.join("report.json")).unwrap();
    ok(&gam(&["report", &dir]), "gam report");
    assert_eq!(std::fs::read(killed.join("report.json")).unwrap(), before, "gam report rebuilt another report.json");
}

#[test]
fn seeds_run_the_suite_once_per_seed_and_pool_them() {
    let d = out_dir("scale-seeds");
    let sc = scenario("sort_into_bowls.toml");
    let out =
        gam(&["eval", &sc, "--trials-id", "1", "--trials-ood", "0", "--seeds", "0,7", "--out", d.to_str().unwrap()]);
    ok(&out, "--seeds 0,7");
    let read = |p: PathBuf| -> serde_json::Value { serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap() };
    for seed in [0, 7] {
        let run = read(d.join(format!("seed-{seed}/run.json")));
        assert_eq!(run["seed"], seed);
        assert_eq!(read(d.join(format!("seed-{seed}/report.json")))["episodes"].as_array().unwrap().len(), 1);
    }
    let pooled = read(d.join("report.json"));
    let seeds: Vec<u64> = pooled["episodes"].as_array().unwrap().iter().map(|e| e["seed"].as_u64().unwrap()).collect();
    assert_eq!(seeds.len(), 2, "{pooled}");
    assert_ne!(seeds[0], seeds[1], "the two seeds drew the same episode");
    assert_eq!(pooled["tasks"][0]["id"]["trials"], 2);
    let side = std::fs::read_to_string(d.join("seeds.md")).unwrap();
    assert!(side.contains("`seed-0`") && side.contains("`seed-7`"), "{side}");
}

#[test]
fn external_workers_each_on_their_own_world_and_skill_give_the_embedded_bytes() {
    use crate::support::{spawn_skill, spawn_world};
    let embedded = out_dir("scale-embedded");
    ok(&eval(&embedded, &[]), "embedded");
    // Two world + skill groups, each its own pair of processes under its own namespace.
    let (w1, wp1) = spawn_world("test/scale-ext/a");
    let (s1, sp1) = spawn_skill("test/scale-ext/a", wp1, &[]);
    let (w2, wp2) = spawn_world("test/scale-ext/b");
    let (s2, sp2) = spawn_skill("test/scale-ext/b", wp2, &[]);
    let group = |ns: &str, ports: [u16; 2]| {
        format!("namespace={ns},connect=tcp/127.0.0.1:{},connect=tcp/127.0.0.1:{}", ports[0], ports[1])
    };
    // The first group from a workers file, the second as --worker.
    let external = out_dir("scale-external");
    std::fs::create_dir_all(&external).unwrap();
    let file = external.with_extension("workers.toml");
    std::fs::write(
        &file,
        format!(
            "[[worker]]\nnamespace = \"test/scale-ext/a\"\nconnect = [\"tcp/127.0.0.1:{wp1}\", \"tcp/127.0.0.1:{sp1}\"]\n"
        ),
    )
    .unwrap();
    let g2 = group("test/scale-ext/b", [wp2, sp2]);
    let f = file.display().to_string();
    ok(&eval(&external, &["--external", "--workers-file", &f, "--worker", &g2]), "--external with two groups");
    for f in ["episodes.jsonl", "report.json", "report.md"] {
        assert!(
            std::fs::read(embedded.join(f)).unwrap() == std::fs::read(external.join(f)).unwrap(),
            "{f} differs between the embedded run and two external groups"
        );
    }
    let run: serde_json::Value = serde_json::from_slice(&std::fs::read(external.join("run.json")).unwrap()).unwrap();
    assert_eq!(run["world"], "external");
    drop((s1, s2, w1, w2));
}
