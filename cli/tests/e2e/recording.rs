//! Rerun recordings as a user makes them: `gam run` records its episode by default, and
//! the `.rrd` it writes is read back chunk by chunk with the rerun SDK: at the episode's
//! last step it holds the camera with its overlays, the 3D boxes and clouds, the posed
//! robot, the joint targets and the text logs. `gam eval` records only with `--record`.

use std::path::PathBuf;
use std::process::Command;

use crate::support::{gam_output as gam, out_dir};
use gam_rerun::{inspect, RecordingSummary, RECORDING_FILE};

/// `entity` has `component` logged at step `step`.
fn has_at(s: &RecordingSummary, entity: &str, component: &str, step: i64) -> Result<(), String> {
    let e = s.entities.get(entity).ok_or_else(|| format!("no entity {entity}"))?;
    if !e.components.contains(component) {
        return Err(format!("{entity} has no {component}: {:?}", e.components));
    }
    if !e.steps.contains(&step) {
        return Err(format!("{entity} has no data at step {step}: steps {:?}", e.steps));
    }
    Ok(())
}

#[test]
fn a_run_records_every_entity_up_to_its_last_step() {
    let out = out_dir("rrd-run");
    let o = gam(&["run", "sort_into_bowls", "--out", out.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    let episode = out.join("episodes/sort_into_bowls_id_000");
    let rrd = episode.join(RECORDING_FILE);
    assert!(stdout.contains("recording: ") && stdout.contains(RECORDING_FILE), "{stdout}");
    let s = inspect(&rrd).unwrap();
    assert_eq!(s.recording_ids.iter().collect::<Vec<_>>(), ["sort_into_bowls_id_000"]);

    // Four scored steps: the step timeline ends at 4.
    let last = s.last_step().unwrap();
    assert_eq!(last, 4, "entities: {:?}", s.entities.keys().collect::<Vec<_>>());
    let at_last = [
        ("world/camera/front/rgb", "EncodedImage:blob"),
        ("world/camera/front/depth", "EncodedDepthImage:blob"),
        ("world/camera/front/planner", "Points2D:positions"),
        ("world/camera/front/planner", "Points2D:labels"),
        ("world/camera/front/tracked", "Points2D:positions"),
        ("world/camera/front/grounded", "Boxes2D:half_sizes"),
        ("world/grounded", "Boxes3D:half_sizes"),
        ("world/grounded", "Boxes3D:quaternions"),
        ("world/clouds/object", "Points3D:positions"),
        ("world/clouds/destination", "Points3D:positions"),
        ("world/robot/panda_link4", "Transform3D:translation"),
        ("world/robot/panda_hand", "Transform3D:quaternion"),
        ("robot/q_target/panda_joint1", "Scalars:scalars"),
        ("robot/q_target/panda_joint7", "Scalars:scalars"),
        ("robot/gripper_target_m", "Scalars:scalars"),
        ("robot/q/panda_joint4", "Scalars:scalars"),
        ("log/steps", "TextLog:text"),
        ("log/planner", "TextLog:text"),
        ("log/skill", "TextLog:text"),
        ("log/tracker", "TextLog:text"),
    ];
    let missing: Vec<String> = at_last.iter().filter_map(|(e, c)| has_at(&s, e, c, last).err()).collect();
    assert!(missing.is_empty(), "{missing:#?}");

    // The camera: its pose and pinhole, once; the scene's frame is z-up and static.
    let cam = &s.entities["world/camera/front"];
    for c in ["Pinhole:image_from_camera", "Pinhole:resolution", "Transform3D:translation"] {
        assert!(cam.components.contains(c), "{c}: {:?}", cam.components);
    }
    assert!(s.entities["world"].has_static && s.entities["world"].components.contains("ViewCoordinates:xyz"));
    // The robot's geometry, static, one entity per visual of every link.
    let visuals: Vec<&String> = s
        .entities
        .iter()
        .filter(|(p, e)| p.starts_with("world/robot/") && p.contains("/visual_") && e.has_static)
        .map(|(p, _)| p)
        .collect();
    assert!(visuals.len() >= 8, "{visuals:?}");

    // Overlays are registered on the image: every time a 2D overlay was logged at is a
    // time an image was logged at.
    let rgb_times = &s.entities["world/camera/front/rgb"].sim_times_ns;
    for overlay in ["world/camera/front/tracked", "world/camera/front/grounded", "world/camera/front/planner"] {
        let stray: Vec<&i64> = s.entities[overlay].sim_times_ns.difference(rgb_times).collect();
        assert!(stray.is_empty(), "{overlay} logged at times with no image: {stray:?}");
    }
    // One image per skill chunk and per planner frame and keyframe, at least.
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(episode.join("episode.json")).unwrap()).unwrap();
    let feedbacks = record["entries"].as_array().unwrap().iter().filter(|e| e["entry"]["type"] == "skill_feedback");
    let n_feedback = feedbacks.clone().count();
    // On a loaded machine the skill can move on before the executor fetches the frame
    // after a chunk, so that chunk's own frame is missing and its 2D overlays are left
    // out (log/skill says which): most, not all, chunks are registered.
    let tracked_times = &s.entities["world/camera/front/tracked"].sim_times_ns;
    assert!(2 * tracked_times.len() > n_feedback, "{} tracked overlays for {n_feedback} chunks", tracked_times.len());
    assert!(2 * rgb_times.len() > n_feedback, "{} images for {n_feedback} chunks", rgb_times.len());
    // The executed targets are in the record; the clouds are only in the recording.
    for f in feedbacks {
        assert!(!f["entry"]["feedback"]["executed"].as_array().unwrap().is_empty());
        assert!(f["entry"]["feedback"].get("clouds").is_none());
    }
    // Each executed target has its own sample: 8 per chunk, fewer only at the end.
    let q_target = &s.entities["robot/q_target/panda_joint1"];
    assert!(q_target.rows >= 4 * n_feedback, "{} targets for {n_feedback} chunks", q_target.rows);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn eval_records_only_when_asked_and_the_report_links_the_recordings() {
    let sc = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks/restore_layout.toml");
    let sc = sc.to_str().unwrap();
    let plain = out_dir("rrd-eval-plain");
    let o = gam(&["eval", sc, "--trials-id", "1", "--trials-ood", "1", "--out", plain.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!plain.join("episodes/restore_layout_id_000").join(RECORDING_FILE).exists());

    let rec = out_dir("rrd-eval-record");
    let o = gam(&["eval", sc, "--trials-id", "1", "--trials-ood", "1", "--record", "--out", rec.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for id in ["restore_layout_id_000", "restore_layout_ood_000"] {
        let s = inspect(&rec.join("episodes").join(id).join(RECORDING_FILE)).unwrap();
        assert_eq!(s.recording_ids.iter().collect::<Vec<_>>(), [id]);
        assert!(s.entities.contains_key("log/events"), "the scripted moves are logged: {:?}", s.entities.keys());
    }
    let html = std::fs::read_to_string(rec.join("report.html")).unwrap();
    assert!(html.contains("episodes/restore_layout_ood_000/episode.rrd"), "the report links the recording");
    // Recording changes nothing of what happens: the same episodes, step by step.
    let a: serde_json::Value = serde_json::from_slice(&std::fs::read(plain.join("report.json")).unwrap()).unwrap();
    let b: serde_json::Value = serde_json::from_slice(&std::fs::read(rec.join("report.json")).unwrap()).unwrap();
    assert_eq!(a["episodes"], b["episodes"]);
    let _ = std::fs::remove_dir_all(&plain);
    let _ = std::fs::remove_dir_all(&rec);
}

#[test]
fn a_bad_viewer_url_is_refused_before_anything_runs() {
    let out = out_dir("rrd-bad-url");
    let o =
        gam(&["run", "sort_into_bowls", "--rerun-connect", "http://localhost:9876", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("http://localhost:9876") && err.contains("/proxy"), "{err}");
    assert!(!out.join("episodes").exists(), "nothing ran");
    // A well-formed URL with no viewer behind it: refused at once, not 10 s per episode.
    let url = format!("rerun+http://127.0.0.1:{}/proxy", crate::support::free_port());
    let o = gam(&["run", "sort_into_bowls", "--rerun-connect", &url, "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no rerun viewer is listening") && err.contains(&url), "{err}");
    assert!(!out.join("episodes").exists(), "nothing ran");
    let _ = std::fs::remove_dir_all(&out);
}

/// The rerun CLI of the SDK's own version (`pip install rerun-sdk==0.36.3`), from
/// `GAM_RERUN_CLI` or `PATH`; `None` (the test skips) unless `GAM_REQUIRE_RERUN=1`.
fn rerun_cli() -> Option<PathBuf> {
    let candidate = std::env::var_os("GAM_RERUN_CLI").map(PathBuf::from).unwrap_or_else(|| PathBuf::from("rerun"));
    let version = Command::new(&candidate).arg("--version").output();
    let ok = version.as_ref().is_ok_and(|o| String::from_utf8_lossy(&o.stdout).contains("0.36.3"));
    if !ok {
        assert!(
            std::env::var("GAM_REQUIRE_RERUN").as_deref() != Ok("1"),
            "GAM_REQUIRE_RERUN=1 but no rerun CLI 0.36.3 at {}: {version:?}",
            candidate.display()
        );
        eprintln!("skipped: no rerun CLI 0.36.3 (pip install rerun-sdk==0.36.3, or set GAM_RERUN_CLI)");
        return None;
    }
    Some(candidate)
}

/// The viewer's own loader accepts the file, and a live stream reaches a rerun gRPC
/// server (`rerun --port P --save FILE`: the viewer's receiving end, without a window).
#[test]
fn the_rerun_cli_of_the_same_version_reads_the_file_and_the_live_stream() {
    let Some(cli) = rerun_cli() else { return };
    let out = out_dir("rrd-cli");
    let o = gam(&["run", "uncover_rgb", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rrd = out.join("episodes/uncover_rgb_id_000").join(RECORDING_FILE);
    let v = Command::new(&cli).args(["rrd", "verify"]).arg(&rrd).env("RERUN_ANALYTICS", "0").output().unwrap();
    assert!(
        v.status.success(),
        "rerun rrd verify: {}{}",
        String::from_utf8_lossy(&v.stdout),
        String::from_utf8_lossy(&v.stderr)
    );

    let port = crate::support::free_port();
    let live = out.join("live.rrd");
    let server = Command::new(&cli)
        .args(["--port", &port.to_string(), "--save"])
        .arg(&live)
        .env("RERUN_ANALYTICS", "0")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut server = crate::support::ChildGuard { child: server };
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(std::time::Instant::now() < deadline && server.is_running(), "the rerun server did not start");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let url = format!("rerun+http://127.0.0.1:{port}/proxy");
    let o = gam(&[
        "run",
        "uncover_rgb",
        "--no-record",
        "--rerun-connect",
        &url,
        "--out",
        out.join("live").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!out.join("live/episodes/uncover_rgb_id_000").join(RECORDING_FILE).exists(), "--no-record: no file");
    // Stop the server as Ctrl-C does, so that it closes the file.
    let _ = Command::new("kill").args(["-INT", &server.child.id().to_string()]).status();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while server.is_running() && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    server.kill();
    let streamed = inspect(&live).unwrap();
    let filed = inspect(&rrd).unwrap();
    assert_eq!(streamed.recording_ids, filed.recording_ids);
    let keys = |s: &RecordingSummary| s.entities.keys().cloned().collect::<Vec<_>>();
    assert_eq!(keys(&streamed), keys(&filed), "the stream holds the same entities as the file");
    assert_eq!(streamed.last_step(), filed.last_step());
    let _ = std::fs::remove_dir_all(&out);
}
