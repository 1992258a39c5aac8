//! Robot-like worlds in their own processes: a world that advertises tighter joint
//! limits than the embedded Panda's (the skill plans within them), a world that
//! advertises a wrong camera calibration (`gam robot check` finds the offset), and a
//! world that serves no `sim/*` key at all, evaluated with a scripted person at the
//! terminal operator who sets the table up and performs the events through the world's
//! test hooks.

use std::io::{Read, Write};
use std::process::Stdio;
use std::time::Duration;

use crate::support::{connect_to_ports, gam_command, gam_output, out_dir, project, spawn_skill, spawn_world_with};
use gam_bus::skill::SkillClient;
use gam_bus::world::WorldClient;
use gam_bus::BusError;
use gam_core::keys::KeySpace;
use gam_core::robot::{RobotModel, PANDA_READY_Q};
use gam_core::skill_wire::{FailureCause, FrameRef, Outcome, SkillGoal, SkillLimits, SkillTarget};
use gam_core::wire::{ActionTarget, ErrorCode, PROTOCOL_VERSION};

/// The embedded Panda with joint 4's upper limit at `upper_rad`, written to a file.
fn tight_urdf(name: &str, upper_rad: f64) -> std::path::PathBuf {
    let text = gam_core::robot::PANDA_URDF.replace(
        r#"<limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.175"/>"#,
        &format!(r#"<limit lower="-3.0718" upper="{upper_rad}" effort="87" velocity="2.175"/>"#),
    );
    assert_ne!(text, gam_core::robot::PANDA_URDF, "the joint-4 limit was replaced");
    let dir = out_dir(name);
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tight.urdf");
    std::fs::write(&path, text).unwrap();
    path
}

#[tokio::test(flavor = "multi_thread")]
async fn the_skill_plans_within_the_joint_limits_the_robot_advertises() {
    const UPPER_RAD: f64 = -2.1;
    let ns = "test/tight";
    let keys = KeySpace::new(ns).unwrap();
    let urdf = tight_urdf("robot-like-tight", UPPER_RAD);
    let (_world_proc, wport) = spawn_world_with(ns, &["--urdf", urdf.to_str().unwrap()]);
    let (_skill_proc, sport) = spawn_skill(ns, wport, &[]);
    let session = connect_to_ports(&[wport, sport]).await;
    let world = WorldClient::new(session.clone(), keys.clone(), "front");
    world.wait_alive(Duration::from_secs(60)).await.unwrap();
    let skill = SkillClient::new(session.clone(), keys.clone(), "gam");
    skill.wait_alive(Duration::from_secs(60)).await.unwrap();

    let info = world.info().await.unwrap();
    assert_eq!(info.joints[3].upper_rad, UPPER_RAD, "robot/info advertises the robot's own limit");
    let reply = world.reset(&gam_sim::scenes::sort_into_bowls(), 1).await.unwrap();
    let find = |id: &str| reply.objects.iter().find(|o| o.id == id).unwrap().clone();
    let (block, bowl) = (find("block_green"), find("bowl_green"));

    // With the embedded Panda's limits the place above the far bowl bends joint 4 past
    // the robot's limit, and the robot refuses such a chunk.
    let mut panda = RobotModel::panda().unwrap();
    let c = bowl.box_base.center_m;
    let down = gam_core::nalgebra::UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
    let above =
        gam_core::nalgebra::Isometry3::from_parts(gam_core::nalgebra::Translation3::new(c[0], c[1], c[2] + 0.1), down);
    let q_place = panda.ik_tcp(&above, &PANDA_READY_Q).unwrap();
    assert!(q_place[3] > UPPER_RAD, "the old limit allows q4 = {} above the bowl", q_place[3]);
    let mut q = reply.state.q_rad;
    q[3] = UPPER_RAD + 0.01;
    let err = world.execute(&[ActionTarget { q_rad: q, gripper_width_m: 0.08 }]).await.unwrap_err();
    let BusError::Remote { reply: refused, .. } = err else { panic!("expected a refusal, got {err}") };
    assert_eq!(refused.error.code, ErrorCode::SafetyRejected, "{refused:?}");

    // The skill, on robot/info's limits, never sends such a chunk: it picks the block and
    // finds the bowl out of reach.
    let states = session.declare_subscriber(keys.robot_state()).await.unwrap();
    let frame = world.frame(false).await.unwrap();
    let top = [block.box_base.center_m[0], block.box_base.center_m[1], 0.04];
    let floor = [bowl.pose.translation_m[0], bowl.pose.translation_m[1], 0.006];
    let target = |role: &str, label: &str, p: [f64; 3]| SkillTarget {
        role: role.into(),
        label: label.into(),
        frame: FrameRef { camera: "front".into(), seq: Some(frame.header.seq) },
        points: vec![project(&frame, p)],
        box_2d: None,
    };
    let goal = SkillGoal {
        v: PROTOCOL_VERSION,
        goal_id: "far".into(),
        operation: "put the block in the bowl".into(),
        targets: vec![target("object", "block_green", top), target("destination", "bowl_green", floor)],
        limits: SkillLimits { max_chunks: 60, max_duration_s: 120.0 },
        preempt: false,
        report_clouds: false,
    };
    let result = skill.run(&goal, |_| {}).await.unwrap();
    assert_eq!(result.outcome, Outcome::Failed, "{result:?}");
    assert_eq!(result.cause, Some(FailureCause::Unreachable), "not a refused chunk: {result:?}");
    let mut seen = 0;
    let mut max_q4 = f64::NEG_INFINITY;
    while let Ok(Some(sample)) = states.try_recv() {
        let s: gam_core::wire::RobotState = gam_core::codec::decode_json(&sample.payload().to_bytes()).unwrap();
        max_q4 = max_q4.max(s.q_rad[3]);
        seen += 1;
    }
    assert!(seen > 0, "the skill moved the arm (it picked the block)");
    assert!(max_q4 <= UPPER_RAD + 1e-9, "joint 4 reached {max_q4} past the robot's {UPPER_RAD}");
}

/// `gam robot check --json` against a world on `port`; its JSON and exit status.
fn robot_check(ns: &str, port: u16, out: &std::path::Path) -> (serde_json::Value, bool) {
    let connect = format!("tcp/127.0.0.1:{port}");
    let o = gam_output(&[
        "robot",
        "check",
        "--connect",
        &connect,
        "--namespace",
        ns,
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    let v = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("{e}: stdout {stdout}, stderr {}", String::from_utf8_lossy(&o.stderr)));
    (v, o.status.success())
}

#[tokio::test(flavor = "multi_thread")]
async fn the_calibration_check_finds_an_advertised_camera_offset() {
    let dir = out_dir("robot-like-calibration");
    std::fs::create_dir_all(&dir).unwrap();
    let (_wrong, wrong_port) = spawn_world_with("test/cal-wrong", &["--camera-offset-m", "0,0.02,0"]);
    let (_right, right_port) = spawn_world_with("test/cal-right", &[]);
    let session = connect_to_ports(&[wrong_port, right_port]).await;
    for ns in ["test/cal-wrong", "test/cal-right"] {
        let w = WorldClient::new(session.clone(), KeySpace::new(ns).unwrap(), "front");
        w.wait_alive(Duration::from_secs(60)).await.unwrap();
    }
    let sim = WorldClient::new(session.clone(), KeySpace::new("test/cal-wrong").unwrap(), "front");
    let truth = sim.sim_info().await.unwrap();
    assert_eq!(truth.camera_offset_m, [0.0, 0.02, 0.0]);
    let info = sim.info().await.unwrap();
    let dy =
        info.cameras[0].model.T_base_camera.translation_m[1] - truth.true_cameras[0].T_base_camera.translation_m[1];
    assert!((dy - 0.02).abs() < 1e-12, "robot/info advertises the shifted camera");

    let (wrong, ok) = robot_check("test/cal-wrong", wrong_port, &dir.join("wrong.png"));
    let off = wrong["offset_base_m"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect::<Vec<_>>();
    let err_mm = ((off[0]).powi(2) + (off[1] - 0.02).powi(2) + off[2].powi(2)).sqrt() * 1e3;
    assert!(err_mm < 5.0, "estimated {off:?}, {err_mm:.2} mm from the true (0, 0.02, 0)");
    assert!(!ok, "a 20 mm error exits non-zero");
    assert!(wrong["mismatch_share"].as_f64().unwrap() > 0.2, "{wrong}");
    let png = image::open(dir.join("wrong.png")).unwrap().to_rgb8();
    assert_eq!(png.dimensions(), (640, 480));
    assert!(png.pixels().any(|p| p.0 == [255, 0, 0]), "the overlay draws the advertised silhouette in red");

    let (right, ok) = robot_check("test/cal-right", right_port, &dir.join("right.png"));
    assert!(right["offset_mm"].as_f64().unwrap() < 2.0, "{right}");
    assert!(ok, "{right}");
}

/// The scripted person at the terminal operator: reads the questions `gam eval` asks on
/// stderr and answers on stdin, setting the table up and performing the events through
/// the world's test hooks.
struct Person {
    world: WorldClient,
    trials: Vec<gam_scenarios::Trial>,
    /// Step ids the person labels completed; every other step is labelled failed.
    completed: Vec<&'static str>,
}

impl Person {
    fn trial(&self, episode: &str) -> &gam_scenarios::Trial {
        self.trials
            .iter()
            .find(|t| gam_orchestrator::episode::episode_id(&t.task, t.variant, t.trial) == episode)
            .unwrap_or_else(|| panic!("no trial for episode {episode}"))
    }

    /// The answer to the question at the end of `text`, or `None` if none is complete.
    async fn answer(&self, text: &str) -> Option<String> {
        if text.ends_with("Press Enter when the table matches. ") {
            let head = &text[text.rfind("== ")? + 3..];
            let (episode, rest) = head.split_once(" (")?;
            let label = rest.split_once(')')?.0;
            let trial = self.trial(episode);
            let keys = self.world.keys();
            let session = self.world.session();
            if label == "set-up" {
                let req =
                    gam_core::wire::ResetRequest { v: PROTOCOL_VERSION, scene: trial.scene.clone(), seed: trial.seed };
                let _: gam_core::wire::WorldReply =
                    gam_bus::query_json(session, &keys.test_reset(), &req, Duration::from_secs(10)).await.unwrap();
            } else {
                let k: usize = label.strip_prefix("event-")?.parse().ok()?;
                let req = gam_core::wire::EventRequest { v: PROTOCOL_VERSION, event: trial.events[k].event.clone() };
                let _: gam_core::wire::WorldReply =
                    gam_bus::query_json(session, &keys.test_event(), &req, Duration::from_secs(10)).await.unwrap();
            }
            return Some("\n".into());
        }
        if text.ends_with("completed? [y/n] ") {
            let step = text[text.rfind("Step `")? + 6..].split_once('`')?.0;
            return Some(if self.completed.contains(&step) { "y\n" } else { "n\n" }.into());
        }
        None
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn restore_layout_on_a_world_without_sim_keys_with_an_operator() {
    let ns = "test/nosim";
    let keys = KeySpace::new(ns).unwrap();
    let (_world_proc, wport) = spawn_world_with(ns, &["--no-sim", "--test-hooks"]);
    let (_skill_proc, sport) = spawn_skill(ns, wport, &[]);
    let session = connect_to_ports(&[wport, sport]).await;
    let world = WorldClient::new(session.clone(), keys.clone(), "front");
    world.wait_alive(Duration::from_secs(60)).await.unwrap();
    SkillClient::new(session.clone(), keys.clone(), "gam").wait_alive(Duration::from_secs(60)).await.unwrap();

    // It says it is a robot: no optional keys, its URDF, and sim/reset goes unanswered.
    let info = world.info().await.unwrap();
    assert_eq!((info.v, info.simulated, info.serves.len()), (PROTOCOL_VERSION, false, 0), "{:?}", info.serves);
    assert_eq!(info.robot, "panda");
    let urdf = info.urdf.as_ref().unwrap();
    assert_eq!(urdf.sha256, gam_core::robot_info::sha256_hex(urdf.text.as_deref().unwrap()));
    let quick = world.clone().with_timeout(Duration::from_millis(500));
    let err = quick.reset(&gam_sim::scenes::sort_into_bowls(), 0).await.unwrap_err();
    assert!(matches!(err, BusError::NoReply { .. }), "{err}");

    let sc = format!("{}/../scenarios/tasks/restore_layout.toml", env!("CARGO_MANIFEST_DIR"));
    let (wc, sc_connect) = (format!("tcp/127.0.0.1:{wport}"), format!("tcp/127.0.0.1:{sport}"));
    let out = out_dir("robot-like-operator");
    let _ = std::fs::remove_dir_all(&out);
    let base: Vec<String> = [
        "eval",
        &sc,
        "--trials-id",
        "2",
        "--trials-ood",
        "0",
        "--external",
        "--namespace",
        ns,
        "--connect",
        &wc,
        "--connect",
        &sc_connect,
        "--out",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([out.display().to_string()])
    .collect();

    // The sim evaluator cannot work without sim keys: refused before the first episode.
    let o = gam_command().args(&base).args(["--evaluator", "sim"]).env("RUST_LOG", "warn").output().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        stderr.contains("does not serve sim/reset, sim/event, sim/truth") && stderr.contains("--evaluator operator"),
        "{stderr}"
    );

    // The operator: the person sets each trial up, performs the event, labels the steps.
    let scenario = gam_scenarios::load_file(std::path::Path::new(&sc)).unwrap();
    let v = gam_scenarios::Variant::Id;
    let trials = (0..2).map(|k| scenario.trial(v, k, scenario.trial_seed(0, v, k)).unwrap()).collect();
    let person = Person { world: world.clone(), trials, completed: vec!["restore_red"] };
    let mut child = gam_command()
        .args(&base)
        .args(["--evaluator", "operator"])
        .env("RUST_LOG", "warn")
        .env("USER", "ada")
        .stdin(Stdio::piped())
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut stderr = child.stderr.take().unwrap();
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Vec<u8>>();
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        while let Ok(n) = stderr.read(&mut buf) {
            if n == 0 || tx.send(buf[..n].to_vec()).is_err() {
                break;
            }
        }
    });
    let mut text = String::new();
    let (mut set_ups, mut events, mut labels) = (0, 0, 0);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(600);
    while let Ok(Some(bytes)) = tokio::time::timeout_at(deadline, rx.recv()).await {
        text.push_str(&String::from_utf8_lossy(&bytes));
        if let Some(a) = person.answer(&text).await {
            if a == "\n" {
                if text[text.rfind("== ").unwrap()..].contains("(set-up)") {
                    set_ups += 1;
                } else {
                    events += 1;
                }
            } else {
                labels += 1;
            }
            stdin.write_all(a.as_bytes()).unwrap();
            stdin.flush().unwrap();
            text.push_str("\n<answered>\n");
        }
    }
    let status = child.wait().unwrap();
    assert!(status.success(), "gam eval --evaluator operator: {text}");
    assert_eq!((set_ups, events, labels), (2, 2, 4), "{text}");

    let lines = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let eps: Vec<serde_json::Value> = lines.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(eps.len(), 2);
    for ep in &eps {
        let steps = ep["steps"].as_array().unwrap();
        assert_eq!(steps[0]["id"], "restore_red");
        assert_eq!(steps[0]["completed"], true, "{ep}");
        assert_eq!((steps[1]["completed"].clone(), steps[1]["cause"].clone()), (false.into(), "not-achieved".into()));
        let id = format!("{}_id_{:03}", ep["task"].as_str().unwrap(), ep["trial"].as_u64().unwrap());
        let record = std::fs::read_to_string(out.join("episodes").join(&id).join("episode.json")).unwrap();
        let labels: Vec<serde_json::Value> = serde_json::from_str::<serde_json::Value>(&record).unwrap()["entries"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["entry"].clone())
            .filter(|e| e["type"] == "operator_label")
            .collect();
        assert_eq!(labels.len(), 2, "{record}");
        assert_eq!((labels[0]["step"].clone(), labels[0]["completed"].clone()), ("restore_red".into(), true.into()));
        assert_eq!(labels[1]["cause"], "not-achieved");
        assert!(labels.iter().all(|l| l["who"] == "ada" && l["at_unix_s"].as_f64().unwrap() > 1.7e9), "{labels:?}");
        for f in ["set-up.svg", "set-up.png", "event-0.svg", "event-0.png"] {
            let p = out.join("operator").join(&id).join(f);
            assert!(p.is_file(), "{} was written", p.display());
        }
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(report.to_string().contains("restore_layout"), "{report}");
}
