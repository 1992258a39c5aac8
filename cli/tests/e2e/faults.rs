//! Components killed mid-eval: the episode they die in ends `world-lost` or
//! `skill-lost`, `gam eval --isolate` restarts them and finishes the remaining episodes;
//! an external world that does not come back stops the eval cleanly, with every finished
//! episode written, and `--resume` finishes it once the world is back.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::support::{self, ChildGuard};

const EPISODES: usize = 4;

fn scenario() -> String {
    format!("{}/../scenarios/tasks/sort_into_bowls.toml", env!("CARGO_MANIFEST_DIR"))
}

/// The direct children of `pid` whose command line contains every word of `words`.
fn children_of(pid: u32, words: &[&str]) -> Vec<u32> {
    let mut out = Vec::new();
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return out };
    for task in tasks.flatten() {
        let Ok(list) = std::fs::read_to_string(task.path().join("children")) else { continue };
        for child in list.split_whitespace().filter_map(|c| c.parse::<u32>().ok()) {
            let cmdline = std::fs::read(format!("/proc/{child}/cmdline")).unwrap_or_default();
            let args: Vec<String> =
                cmdline.split(|b| *b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
            if words.iter().all(|w| args.iter().any(|a| a == w)) {
                out.push(child);
            }
        }
    }
    out
}

fn sigkill(pid: u32) {
    let status = Command::new("kill").args(["-KILL", &pid.to_string()]).status().unwrap();
    assert!(status.success(), "kill -KILL {pid}");
}

/// Lines of `episodes.jsonl` in `dir` (none when it is not there yet).
fn lines(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("episodes.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn wait_for_lines(dir: &Path, n: usize, eval: &mut ChildGuard) {
    let t = Instant::now();
    while lines(dir).len() < n {
        assert!(eval.is_running(), "the eval ended before {n} episodes were written");
        assert!(t.elapsed() < Duration::from_secs(240), "no {n} episodes within 240 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The causes of every step of `lines`, counted.
fn causes(lines: &[serde_json::Value]) -> std::collections::BTreeMap<String, usize> {
    let mut out = std::collections::BTreeMap::new();
    for l in lines {
        for s in l["steps"].as_array().unwrap() {
            if let Some(c) = s["cause"].as_str() {
                *out.entry(c.to_owned()).or_default() += 1;
            }
        }
    }
    out
}

/// `gam eval ARGS` with warnings-only logs, its stderr kept for [`finish`].
fn spawn_eval(args: &[String]) -> ChildGuard {
    let child = support::gam_command()
        .args(args)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    ChildGuard { child }
}

fn eval_isolated(out: &Path) -> ChildGuard {
    let mut args: Vec<String> = vec!["eval".into(), scenario(), "--isolate".into()];
    args.extend(["--trials-id".into(), EPISODES.to_string(), "--trials-ood".into(), "0".into()]);
    args.extend(["--out".into(), out.display().to_string()]);
    spawn_eval(&args)
}

fn finish(mut eval: ChildGuard) -> (bool, String) {
    let t = Instant::now();
    while eval.is_running() {
        assert!(t.elapsed() < Duration::from_secs(240), "the eval did not end within 240 s");
        std::thread::sleep(Duration::from_millis(50));
    }
    let status = eval.child.wait().unwrap();
    let mut err = String::new();
    if let Some(mut e) = eval.child.stderr.take() {
        use std::io::Read as _;
        let _ = e.read_to_string(&mut err);
    }
    (status.success(), err)
}

/// Kills the `component` child of an `--isolate` eval after its first episode and checks
/// that exactly one episode lost it and the others ran.
fn kill_one(component: &str, cause: &str) {
    let out = support::out_dir(&format!("faults-{component}"));
    let mut eval = eval_isolated(&out);
    wait_for_lines(&out, 1, &mut eval);
    let pid = eval.child.id();
    let first = children_of(pid, &["serve", component]);
    assert_eq!(first.len(), 1, "one {component} child of the eval: {first:?}");
    sigkill(first[0]);
    let (ok, err) = finish(eval);
    assert!(ok, "the eval failed: {err}");
    let got = lines(&out);
    assert_eq!(got.len(), EPISODES, "every episode is written");
    let lost: Vec<&serde_json::Value> =
        got.iter().filter(|l| l["steps"].as_array().unwrap().iter().any(|s| s["cause"] == cause)).collect();
    assert_eq!(lost.len(), 1, "one episode lost the {component}: {:?}", causes(&got));
    // The episodes after the lost one ran on the restarted component.
    let after = got.iter().skip_while(|l| !lost.contains(l)).skip(1).collect::<Vec<_>>();
    assert!(
        after.iter().any(|l| l["steps"].as_array().unwrap().iter().any(|s| s["completed"] == true)),
        "no step completed after the restart: {:?}",
        causes(&got)
    );
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let text = report.to_string();
    assert!(text.contains(cause), "report.json counts the {cause} step: {text}");
    let log = out.join("logs").join(format!("w0-{component}.log"));
    assert!(log.is_file(), "the {component}'s log is kept in {}", log.display());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_world_killed_mid_eval_costs_one_episode_and_is_restarted() {
    kill_one("world", "world-lost");
}

#[test]
fn a_skill_killed_mid_eval_costs_one_episode_and_is_restarted() {
    kill_one("skill", "skill-lost");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_external_world_that_stays_dead_stops_the_eval_cleanly_and_resume_finishes_it() {
    let ns = format!("faults/ext{}", std::process::id());
    let (mut world, skill, ports, _client) = support::world_and_skill(&ns).await;
    let out = support::out_dir("faults-external");
    let args = |resume: bool| {
        let mut a: Vec<String> = vec!["eval".into(), scenario()];
        a.extend(["--trials-id".into(), EPISODES.to_string(), "--trials-ood".into(), "0".into()]);
        a.extend(["--external".into(), "--namespace".into(), ns.clone(), "--lost-wait-s".into(), "2".into()]);
        for p in ports {
            a.extend(["--connect".into(), format!("tcp/127.0.0.1:{p}")]);
        }
        match resume {
            true => a.extend(["--resume".into(), out.display().to_string()]),
            false => a.extend(["--out".into(), out.display().to_string()]),
        }
        a
    };
    let mut eval = spawn_eval(&args(false));
    wait_for_lines(&out, 1, &mut eval);
    world.kill();
    let t = Instant::now();
    let (ok, err) = finish(eval);
    assert!(!ok, "the eval must fail when the world does not come back");
    assert!(t.elapsed() < Duration::from_secs(60), "it stopped within the bounded wait, not a hang");
    assert!(err.contains("the world was lost") && err.contains("did not come back"), "{err}");
    let kept = lines(&out);
    assert!(!kept.is_empty() && kept.len() < EPISODES, "finished episodes are kept: {}", kept.len());
    assert_eq!(causes(&kept).get("world-lost"), None, "the lost episode is not written, resume runs it");
    // The world comes back on its port; the resumed eval runs what was missing.
    let listen = format!("tcp/127.0.0.1:{}", ports[0]);
    let _world = support::spawn_gam(&["serve", "world", "--listen", &listen, "--namespace", &ns]);
    let (ok, err) = finish(spawn_eval(&args(true)));
    assert!(ok, "the resumed eval failed: {err}");
    let all = lines(&out);
    assert_eq!(all.len(), EPISODES, "{:?}", causes(&all));
    assert_eq!(&all[..kept.len()], &kept[..], "the kept episodes stay as they were");
    drop(skill);
    let _ = std::fs::remove_dir_all(&out);
}
