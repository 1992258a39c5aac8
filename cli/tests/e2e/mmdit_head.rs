//! `gam serve skill --head mmdit=DIR` with random weights in the reduced config, in its
//! own process against `gam serve world`: goals are served end to end, the arm moves
//! within its limits and the world's safety filter refuses nothing; a head directory
//! that disagrees with its config stops the skill at start, naming the tensor and both
//! shapes.

use std::time::Duration;

use crate::support::{connect_to_ports, free_port, gam_output, out_dir, project, spawn_skill, spawn_world};
use gam_bus::skill::SkillClient;
use gam_bus::world::WorldClient;
use gam_core::robot::RobotModel;
use gam_core::skill_wire::{FailureCause, FrameRef, Outcome, SkillGoal, SkillLimits, SkillTarget};
use gam_core::wire::{ObjectTruth, PROTOCOL_VERSION};

fn init_head(name: &str) -> std::path::PathBuf {
    let dir = out_dir(name);
    let out = gam_output(&["head", "init", dir.to_str().unwrap(), "--preset", "reduced", "--seed", "5"]);
    assert!(out.status.success(), "gam head init: {}", String::from_utf8_lossy(&out.stderr));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.contains("--head mmdit="), "{said}");
    for f in ["config.json", "model.safetensors", "stats.json", "embeddings.json"] {
        assert!(dir.join(f).is_file(), "{f} was not written");
    }
    dir
}

fn top_of(o: &ObjectTruth) -> [f64; 3] {
    let c = o.box_base.center_m;
    [c[0], c[1], c[2] + 0.5 * o.box_base.extents_m[2]]
}

#[tokio::test(flavor = "multi_thread")]
async fn the_mmdit_head_serves_goals_within_the_robots_limits() {
    let dir = init_head("mmdit-serve");
    let ns = "test/mmdit";
    let keys = gam_core::keys::KeySpace::new(ns).unwrap();
    let (_world_proc, wport) = spawn_world(ns);
    let head = format!("mmdit={}", dir.display());
    let (mut skill_proc, sport) = spawn_skill(ns, wport, &["--head", &head]);
    let session = connect_to_ports(&[wport, sport]).await;
    let world = WorldClient::new(session.clone(), keys.clone(), "front");
    world.wait_alive(Duration::from_secs(60)).await.unwrap();
    let skill = SkillClient::new(session.clone(), keys.clone(), "gam");
    skill.wait_alive(Duration::from_secs(60)).await.unwrap();

    let robot = RobotModel::panda().unwrap();
    for (i, (block, bowl)) in [("block_red", "bowl_blue"), ("block_green", "bowl_red")].iter().enumerate() {
        let reply = world.reset(&gam_sim::scenes::sort_into_bowls(), i as u64).await.unwrap();
        let frame = world.frame(false).await.unwrap();
        let find = |id: &str| reply.objects.iter().find(|o| o.id == id).unwrap().clone();
        let target = |role: &str, id: &str| SkillTarget {
            role: role.into(),
            label: id.into(),
            frame: FrameRef { camera: "front".into(), seq: Some(frame.header.seq) },
            points: vec![project(&frame, top_of(&find(id)))],
            box_2d: None,
        };
        let start = world.state().await.unwrap();
        let goal = SkillGoal {
            v: PROTOCOL_VERSION,
            goal_id: format!("mmdit-{i}"),
            operation: "pick up the object and place it in the bowl".into(),
            targets: vec![target("object", block), target("destination", bowl)],
            limits: SkillLimits { max_chunks: 5, max_duration_s: 120.0 },
            preempt: false,
            report_clouds: false,
        };
        let mut feedback = Vec::new();
        let result = skill.run(&goal, |f| feedback.push(f.clone())).await.unwrap();
        // A random head never says done: the goal runs to its chunk limit, and every
        // chunk it asked for was executed (the safety filter refusing one would end the
        // goal early as an internal failure naming the refusal).
        assert_eq!(result.outcome, Outcome::Failed, "{result:?}");
        assert_eq!(result.cause, Some(FailureCause::Timeout), "{result:?}");
        assert_eq!(result.chunks, 5, "{result:?}");
        assert_eq!(feedback.len(), 5);
        let mut prev = start.q_rad;
        let mut moved = 0.0f64;
        for f in &feedback {
            assert_eq!(f.executed.len(), 8, "n_exec targets per chunk");
            for t in &f.executed {
                robot.check_limits(&t.q_rad).unwrap();
                for (j, l) in robot.limits().iter().enumerate() {
                    assert!((t.q_rad[j] - prev[j]).abs() <= l.velocity_rad_s * 0.1 + 1e-9, "joint {j} too fast");
                }
                assert!((0.0..=robot.max_gripper_width_m()).contains(&t.gripper_width_m));
                prev = t.q_rad;
            }
            robot.check_limits(&f.state.q_rad).unwrap();
            assert!(f.grounded[0].box_base.is_some(), "the block was grounded");
        }
        let end = world.state().await.unwrap();
        for (a, b) in end.q_rad.iter().zip(&start.q_rad) {
            moved = moved.max((a - b).abs());
        }
        assert!(moved > 1e-3, "the arm did not move: {moved}");
        assert_eq!(end.seq - start.seq, 40, "5 chunks of 8 steps were executed");
    }
    assert!(skill_proc.is_running());
    skill_proc.kill();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_head_prints_the_time_per_chunk_and_the_flop_count() {
    let out = gam_output(&["bench", "head", "--reduced-only", "--no-torch", "--runs", "1"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.contains("head Reduced: 2 blocks, width 64"), "{said}");
    assert!(said.contains("ms per chunk") && said.contains("GFLOP per chunk") && said.contains("% of peak"), "{said}");
    assert!(said.contains("torch: not compared: --no-torch"), "{said}");
}

#[test]
fn a_head_that_disagrees_with_its_config_stops_the_skill_naming_the_tensor() {
    let dir = init_head("mmdit-bad");
    let path = dir.join("config.json");
    let mut config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    config["width"] = 32.into();
    std::fs::write(&path, serde_json::to_string_pretty(&config).unwrap()).unwrap();
    let head = format!("mmdit={}", dir.display());
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let connect = format!("tcp/127.0.0.1:{}", free_port());
    let out = gam_output(&["serve", "skill", "--head", &head, "--listen", &listen, "--connect", &connect]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("tensor `image_adapter.weight` has shape [64, 4], the config expects [32, 4]"), "{err}");
    assert!(err.contains("model.safetensors"), "{err}");

    let out = gam_output(&[
        "serve",
        "skill",
        "--head",
        "mmdit=/nonexistent/head",
        "--listen",
        &listen,
        "--connect",
        &connect,
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/head/config.json"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
