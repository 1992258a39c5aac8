//! The world server in its own process (`gam serve world`), a client in this one, over
//! loopback TCP: `robot/info`, a pick-and-place that makes `inside` true, and bad input
//! that gets error replies while the world keeps serving.

use std::time::Duration;

use crate::support::{connect_and_wait_world, spawn_world};
use gam_bus::world::WorldClient;
use gam_bus::{self as bus, BusError};
use gam_core::codec;
use gam_core::keys::KeySpace;
use gam_core::robot::{RobotModel, PANDA_READY_Q};
use gam_core::wire::{ActionTarget, ErrorCode, ObjectKind, Predicate, SimEvent, PROTOCOL_VERSION};

fn remote_code(e: &BusError) -> (ErrorCode, String, Option<String>) {
    match e {
        BusError::Remote { reply, .. } => (reply.error.code, reply.error.message.clone(), reply.error.field.clone()),
        other => panic!("expected an error reply, got {other}"),
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn pick_block_into_bowl_across_processes() {
    let ns = "test/xproc";
    let keys = KeySpace::new(ns).unwrap();
    let (mut child, port) = spawn_world(ns);
    let session = connect_and_wait_world(port, &keys).await;
    let world = WorldClient::new(session.clone(), keys.clone(), "front");

    // Frames published as actions execute.
    let frames = session.declare_subscriber(keys.camera_frame("front")).await.unwrap();

    // The world says what it is: one camera, its control period, the arm's limits.
    let info = world.info().await.unwrap();
    assert_eq!((info.camera_name(), info.control_period_s, info.simulated), ("front", 0.1, true));
    assert_eq!(info.joints.len(), 7);
    assert_eq!(info.joints[3].name, "panda_joint4");
    assert!((info.gripper_max_width_m - 0.08).abs() < 1e-9);
    assert_eq!(info.robot, "panda");
    assert_eq!(info.serves, ["sim/reset", "sim/event", "sim/truth", "sim/info"]);
    assert_eq!(info.gripper_speed_m_s, Some(0.2));
    assert!(info.cameras[0].depth_registered && info.cameras[0].distortion == gam_core::wire::Distortion::None);

    let scene = gam_sim::scenes::sort_into_bowls();
    let reply = world.reset(&scene, 7).await.unwrap();
    assert_eq!(info.cameras[0].model, reply.camera, "robot/info and sim/reset agree on the calibration");
    assert_eq!(reply.objects.len(), scene.objects.len());
    let frame = world.frame(true).await.unwrap();
    assert_eq!((frame.rgb.width_px, frame.rgb.height_px), (640, 480));
    let inst = frame.instance.as_ref().unwrap();
    let block = reply.objects.iter().find(|o| o.id == "block_red").unwrap().clone();
    let bowl = reply.objects.iter().find(|o| o.id == "bowl_red").unwrap().clone();
    assert!(inst.data.contains(&block.instance_id), "the block is visible");
    assert!(world.frame(false).await.unwrap().instance.is_none(), "instance ids only on request");

    let inside = [Predicate::Inside { object: "block_red".into(), container: "bowl_red".into() }];
    assert_eq!(world.truth(&inside).await.unwrap().values, vec![false]);

    let mut robot = RobotModel::panda().unwrap();
    let c = bowl.box_base.center_m;
    let targets = gam_sim::script::pick_and_place(
        &mut robot,
        reply.state.q_rad,
        reply.control_period_s,
        &block.box_base,
        [c[0], c[1]],
        bowl.pose.translation_m[2] + 0.03,
    )
    .unwrap();
    let mut held_seen = false;
    let mut last_seq = reply.state.seq;
    for chunk in targets.chunks(16) {
        let r = world.execute(chunk).await.unwrap();
        assert_eq!(r.executed_steps as usize, chunk.len());
        assert_eq!(r.state.seq, last_seq + chunk.len() as u64, "lockstep: one step per target");
        last_seq = r.state.seq;
        let t = world.truth(&[Predicate::Held { object: "block_red".into() }]).await.unwrap();
        held_seen |= t.values[0];
    }
    assert!(held_seen, "the gripper held the block on the way");
    let t = world.truth(&inside).await.unwrap();
    assert_eq!(t.values, vec![true], "block_red ends inside bowl_red: {:?}", t.objects[3]);
    assert_eq!(t.held, None);

    // At least one frame was published while executing, and it decodes.
    let sample = tokio::time::timeout(Duration::from_secs(5), frames.recv_async()).await.unwrap().unwrap();
    let published = gam_core::wire::Frame::decode(&sample.payload().to_bytes()).unwrap();
    assert_eq!(published.rgb.width_px, 640);

    session.close().await.unwrap();
    child.kill();
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_input_gets_error_replies_and_the_world_keeps_serving() {
    let ns = "test/badinput";
    let keys = KeySpace::new(ns).unwrap();
    let (mut child, port) = spawn_world(ns);
    let session = connect_and_wait_world(port, &keys).await;
    let world = WorldClient::new(session.clone(), keys.clone(), "front");
    world.reset(&gam_sim::scenes::blocks_and_cups(), 0).await.unwrap();
    let t = Duration::from_secs(10);
    let q = PANDA_READY_Q;

    // Malformed chunk: a target without its gripper command.
    let raw = format!(r#"{{"v":1,"targets":[{{"q_rad":{:?}}}]}}"#, q);
    let err = bus::query(&session, &keys.robot_execute(), raw.into_bytes(), t).await.unwrap_err();
    let (code, msg, field) = remote_code(&err);
    assert_eq!(code, ErrorCode::BadRequest);
    assert!(msg.contains("gripper_width_m"), "{msg}");
    assert_eq!(field.as_deref(), Some("targets[0]"));

    // NaN cannot be JSON: it arrives as null and is named.
    let raw = r#"{"v":1,"targets":[{"q_rad":[0.0,-0.78,null,-2.35,0.0,1.57,0.78],"gripper_width_m":0.08}]}"#;
    let err = bus::query(&session, &keys.robot_execute(), raw.as_bytes().to_vec(), t).await.unwrap_err();
    assert_eq!(remote_code(&err).2.as_deref(), Some("targets[0].q_rad[2]"));

    // Out of limits at step 1, joint 3.
    let mut bad = q;
    bad[3] = 0.2;
    let chunk = [ActionTarget { q_rad: q, gripper_width_m: 0.08 }, ActionTarget { q_rad: bad, gripper_width_m: 0.08 }];
    let (code, msg, field) = remote_code(&world.execute(&chunk).await.unwrap_err());
    assert_eq!(code, ErrorCode::SafetyRejected);
    assert!(msg.contains("step 1") && msg.contains("joint 3") && msg.contains("0.2"), "{msg}");
    assert_eq!(field.as_deref(), Some("targets[1].q_rad[3]"));

    // Too fast: joint 0 jumps 0.5 rad in one 0.1 s period.
    let mut fast = q;
    fast[0] += 0.5;
    let (code, msg, field) =
        remote_code(&world.execute(&[ActionTarget { q_rad: fast, gripper_width_m: 0.08 }]).await.unwrap_err());
    assert_eq!(code, ErrorCode::SafetyRejected);
    assert!(msg.contains("rad/s"), "{msg}");
    assert_eq!(field.as_deref(), Some("targets[0].q_rad[0]"));

    // The refused chunks moved nothing.
    assert_eq!(world.state().await.unwrap().seq, 0);

    // An unknown object kind in a reset, and an unknown object in an event and a predicate.
    let raw = r#"{"v":1,"scene":{"objects":[{"id":"t","kind":"teapot","color_rgb":[1,2,3],"size_m":[0.1,0.1,0.1],"position_m":[0.5,0.0]}]}}"#;
    let err = bus::query(&session, &keys.sim_reset(), raw.as_bytes().to_vec(), t).await.unwrap_err();
    let (code, msg, field) = remote_code(&err);
    assert_eq!(code, ErrorCode::BadRequest);
    assert!(msg.contains("teapot"), "{msg}");
    assert_eq!(field.as_deref(), Some("scene.objects[0].kind"));
    let mut scene = gam_sim::scenes::blocks_and_cups();
    scene.objects[1].id = scene.objects[0].id.clone();
    let (_, msg, field) = remote_code(&world.reset(&scene, 0).await.unwrap_err());
    assert!(msg.contains("used by objects 0 and 1"), "{msg}");
    assert_eq!(field.as_deref(), Some("scene.objects[1].id"));
    let ev = SimEvent::CoverBlocks {
        covers: vec![gam_core::wire::Cover { cup: "cup_a".into(), block: "purple".into() }],
        shuffle_blocks: false,
        seed: 0,
    };
    let (code, msg, field) = remote_code(&world.event(&ev).await.unwrap_err());
    assert_eq!(code, ErrorCode::UnknownObject);
    assert!(msg.contains("purple") && msg.contains("red"), "{msg}");
    assert_eq!(field.as_deref(), Some("event.covers[0].block"));
    let (code, _, field) = remote_code(&world.truth(&[Predicate::Held { object: "nope".into() }]).await.unwrap_err());
    assert_eq!(code, ErrorCode::UnknownObject);
    assert_eq!(field.as_deref(), Some("predicates[0].object"));

    // A message of an unknown protocol version.
    let raw = format!(r#"{{"v":{},"predicates":[]}}"#, PROTOCOL_VERSION + 1);
    let (code, msg, field) =
        remote_code(&bus::query(&session, &keys.sim_truth(), raw.into_bytes(), t).await.unwrap_err());
    assert_eq!(code, ErrorCode::UnsupportedVersion);
    assert!(msg.contains("version 3") && msg.contains("1 to 2"), "{msg}");
    assert_eq!(field.as_deref(), Some("v"));
    // Not JSON at all.
    let (code, _, _) =
        remote_code(&bus::query(&session, &keys.sim_event(), b"\x00\x01".to_vec(), t).await.unwrap_err());
    assert_eq!(code, ErrorCode::BadRequest);

    // Still serving, and the earlier (valid) scene is intact.
    let truth = world.truth(&[]).await.unwrap();
    assert_eq!(truth.objects.len(), 6);
    assert!(truth.objects.iter().all(|o| o.kind != ObjectKind::Bowl));
    let ok = world.execute(&[ActionTarget { q_rad: q, gripper_width_m: 0.08 }]).await.unwrap();
    assert_eq!(ok.state.seq, 1);
    let _ = codec::encode_json(&ok);
    assert!(child.is_running());
    session.close().await.unwrap();
    child.kill();
}
