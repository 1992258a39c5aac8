//! The GAM skill and the world in separate processes, a client in this one: a goal that
//! puts a block in a bowl with feedback for every chunk, cancel, a killed skill noticed
//! as lost within a second, failures named by their cause, and bad goals refused.

use std::time::{Duration, Instant};

use crate::support::{connect_to_ports, project, spawn_skill, spawn_world};
use gam_bus as bus;
use gam_bus::skill::{GoalEvent, SkillClient, SkillError};
use gam_bus::world::WorldClient;
use gam_core::codec;
use gam_core::keys::KeySpace;
use gam_core::skill_wire::{FailureCause, FrameRef, Outcome, SkillGoal, SkillLimits, SkillTarget};
use gam_core::wire::{ErrorCode, Frame, ObjectTruth, Predicate, PROTOCOL_VERSION};
use gam_core::PixelPoint;

fn target(role: &str, label: &str, frame: &Frame, p: PixelPoint) -> SkillTarget {
    SkillTarget {
        role: role.into(),
        label: label.into(),
        frame: FrameRef { camera: "front".into(), seq: Some(frame.header.seq) },
        points: vec![p],
        box_2d: None,
    }
}

fn top_of(o: &ObjectTruth) -> [f64; 3] {
    let c = o.box_base.center_m;
    [c[0], c[1], c[2] + 0.5 * o.box_base.extents_m[2]]
}

fn floor_of(o: &ObjectTruth) -> [f64; 3] {
    let p = o.pose.translation_m;
    [p[0], p[1], p[2] + 0.006]
}

fn goal(id: &str, operation: &str, targets: Vec<SkillTarget>) -> SkillGoal {
    SkillGoal {
        v: PROTOCOL_VERSION,
        goal_id: id.into(),
        operation: operation.into(),
        targets,
        limits: SkillLimits { max_chunks: 60, max_duration_s: 120.0 },
        preempt: false,
        report_clouds: false,
    }
}

struct Rig {
    world: WorldClient,
    skill: SkillClient,
    session: zenoh::Session,
    keys: KeySpace,
    _world_proc: crate::support::ChildGuard,
    skill_proc: crate::support::ChildGuard,
}

async fn rig(ns: &str, skill_args: &[&str]) -> Rig {
    let keys = KeySpace::new(ns).unwrap();
    let (world_proc, wport) = spawn_world(ns);
    let (skill_proc, sport) = spawn_skill(ns, wport, skill_args);
    let session = connect_to_ports(&[wport, sport]).await;
    let world = WorldClient::new(session.clone(), keys.clone(), "front");
    world.wait_alive(Duration::from_secs(60)).await.unwrap();
    let skill = SkillClient::new(session.clone(), keys.clone(), "gam");
    skill.wait_alive(Duration::from_secs(60)).await.unwrap();
    Rig { world, skill, session, keys, _world_proc: world_proc, skill_proc }
}

/// Resets the sorting scene and returns targets on the block and the bowl.
async fn block_and_bowl(rig: &Rig, block: &str, bowl: &str) -> (SkillTarget, SkillTarget) {
    let reply = rig.world.reset(&gam_sim::scenes::sort_into_bowls(), 1).await.unwrap();
    let frame = rig.world.frame(false).await.unwrap();
    let find = |id: &str| reply.objects.iter().find(|o| o.id == id).unwrap().clone();
    let b = find(block);
    let w = find(bowl);
    (
        target("object", block, &frame, project(&frame, top_of(&b))),
        target("destination", bowl, &frame, project(&frame, floor_of(&w))),
    )
}

#[tokio::test(flavor = "multi_thread")]
async fn goal_cancel_failures_and_bad_goals() {
    let rig = rig("test/skill", &[]).await;

    // 1. Pick up the block and place it in the bowl: feedback for every chunk, success, truth agrees.
    let (obj, dest) = block_and_bowl(&rig, "block_red", "bowl_blue").await;
    let g = goal("g1", "pick up the object and place it in the bowl", vec![obj, dest]);
    let mut feedback = Vec::new();
    let result = rig.skill.run(&g, |f| feedback.push(f.clone())).await.unwrap();
    assert_eq!(result.outcome, Outcome::Succeeded, "{result:?}");
    assert!(!feedback.is_empty());
    assert_eq!(feedback.len() as u32, result.chunks, "one feedback per executed chunk");
    for (i, f) in feedback.iter().enumerate() {
        assert_eq!(f.chunk_index as usize, i);
        assert_eq!(f.grounded.len(), 2);
        assert!(!f.prompts.is_empty());
    }
    assert!(feedback[0].grounded[0].box_base.is_some(), "the block was grounded at the first query");
    let inside = [Predicate::Inside { object: "block_red".into(), container: "bowl_blue".into() }];
    assert_eq!(rig.world.truth(&inside).await.unwrap().values, vec![true]);

    // 2. Cancel mid-goal: the arm stops within one chunk (8 steps).
    let (obj, dest) = block_and_bowl(&rig, "block_green", "bowl_red").await;
    let mut handle = rig.skill.send(&goal("g2", "put the object in the bowl", vec![obj, dest])).await.unwrap();
    let mut seen = 0;
    let mut seq_at_cancel = 0;
    let result = loop {
        match handle.next().await.unwrap() {
            GoalEvent::Feedback(f) => {
                seen += 1;
                if seen == 2 {
                    seq_at_cancel = f.state.seq;
                    handle.cancel().await.unwrap();
                }
            }
            GoalEvent::Result(r) => break r,
        }
    };
    assert_eq!(result.outcome, Outcome::Cancelled, "{result:?}");
    assert_eq!(result.cause, Some(FailureCause::Cancelled));
    let seq_after = rig.world.state().await.unwrap().seq;
    assert!(seq_after - seq_at_cancel <= 8, "moved {} steps after the cancel", seq_after - seq_at_cancel);

    // 2b. A second goal while one runs is refused (busy) unless it asks to preempt.
    let (obj, dest) = block_and_bowl(&rig, "block_green", "bowl_red").await;
    let mut first =
        rig.skill.send(&goal("p1", "put the object in the bowl", vec![obj.clone(), dest.clone()])).await.unwrap();
    assert!(matches!(first.next().await.unwrap(), GoalEvent::Feedback(_)));
    match rig.skill.send(&goal("p2", "put the object in the bowl", vec![obj.clone(), dest.clone()])).await {
        Err(SkillError::Refused(e)) => {
            assert_eq!(e.error.code, ErrorCode::Busy);
            assert!(e.error.message.contains("p1") && e.error.message.contains("preempt"), "{}", e.error.message);
        }
        other => panic!("expected busy, got {other:?}"),
    }
    let mut g3 = goal("p3", "put the object in the bowl", vec![obj, dest]);
    g3.preempt = true;
    let second = rig.skill.send(&g3).await.unwrap();
    let r1 = first.result().await.unwrap();
    assert_eq!(r1.outcome, Outcome::Cancelled, "the preempted goal ends cancelled: {r1:?}");
    let r3 = second.result().await.unwrap();
    assert_eq!(r3.outcome, Outcome::Succeeded, "{r3:?}");

    // 2c. The tracker is reinitialised over zenoh; a reinit with a bad point is refused.
    let frame = rig.world.frame(false).await.unwrap();
    let reinit = |points: Vec<(&str, f64, f64)>, seq: Option<u64>| gam_core::skill_wire::TrackerReinit {
        v: PROTOCOL_VERSION,
        frame: FrameRef { camera: "front".into(), seq },
        points: points
            .into_iter()
            .map(|(l, x, y)| gam_core::skill_wire::LabelledPoint { label: l.into(), point: PixelPoint::new(x, y) })
            .collect(),
    };
    let t = Duration::from_secs(10);
    let key = rig.keys.tracker_reinit("segment");
    let ack: gam_core::skill_wire::TrackerAck = bus::query_json(
        &rig.session,
        &key,
        &reinit(vec![("object", 300.0, 220.0), ("destination", 180.0, 280.0)], Some(frame.header.seq)),
        t,
    )
    .await
    .unwrap();
    assert_eq!((ack.tracker.as_str(), ack.points, ack.frame_seq), ("segment", 2, frame.header.seq));
    match bus::query_json::<_, gam_core::skill_wire::TrackerAck>(
        &rig.session,
        &key,
        &reinit(vec![("object", 900.0, 1.0)], None),
        t,
    )
    .await
    {
        Err(bus::BusError::Remote { reply, .. }) => assert_eq!(reply.error.field.as_deref(), Some("points")),
        other => panic!("expected an error reply, got {other:?}"),
    }
    match bus::query_json::<_, gam_core::skill_wire::TrackerAck>(
        &rig.session,
        &key,
        &reinit(vec![("object", 1.0, 1.0)], Some(frame.header.seq + 100)),
        t,
    )
    .await
    {
        Err(bus::BusError::Remote { reply, .. }) => assert_eq!(reply.error.code, ErrorCode::InvalidState),
        other => panic!("expected an error reply, got {other:?}"),
    }

    // 3. A point that misses every object: target-not-grounded.
    rig.world.reset(&gam_sim::scenes::sort_into_bowls(), 1).await.unwrap();
    let frame = rig.world.frame(false).await.unwrap();
    let empty = project(&frame, [0.25, 0.45, 0.0]);
    let g = goal("g3", "pick up the object", vec![target("object", "nothing", &frame, empty)]);
    let r = rig.skill.run(&g, |_| {}).await.unwrap();
    assert_eq!((r.outcome, r.cause), (Outcome::Failed, Some(FailureCause::TargetNotGrounded)), "{r:?}");

    // 4. Bad goals get error replies naming the field; the skill keeps serving.
    let ok = goal("g4", "pick up the object", vec![target("object", "x", &frame, PixelPoint::new(320.0, 240.0))]);
    let refused = |g: SkillGoal| {
        let skill = rig.skill.clone();
        async move {
            match skill.send(&g).await {
                Err(SkillError::Refused(e)) => (e.error.code, e.error.field.unwrap_or_default()),
                other => panic!("expected a refusal, got {other:?}"),
            }
        }
    };
    let mut g = ok.clone();
    g.targets.clear();
    assert_eq!(refused(g).await, (ErrorCode::BadRequest, "targets".into()));
    let mut g = ok.clone();
    g.targets[0].role = "tool".into();
    assert_eq!(refused(g).await, (ErrorCode::BadRequest, "targets[0].role".into()));
    let mut g = ok.clone();
    g.targets[0].points[0] = PixelPoint::new(700.0, 10.0);
    assert_eq!(refused(g).await, (ErrorCode::BadRequest, "targets[0].points[0]".into()));
    let mut g = ok.clone();
    g.targets[0].frame.camera = "wrist".into();
    assert_eq!(refused(g).await, (ErrorCode::BadRequest, "targets[0].frame.camera".into()));
    let t = Duration::from_secs(10);
    let key = rig.keys.skill_goal("gam");
    let raw_nan = r#"{"v":1,"goal_id":"n","operation":"pick","targets":[{"role":"object","frame":{"camera":"front"},"points":[{"x_px":null,"y_px":3.0}]}]}"#;
    let bad_version = String::from_utf8(codec::encode_json(&ok)).unwrap().replacen(
        &format!("\"v\":{PROTOCOL_VERSION}"),
        "\"v\":9",
        1,
    );
    for (raw, code, field) in [
        (raw_nan.to_string(), ErrorCode::BadRequest, "targets[0].points[0].x_px"),
        (bad_version, ErrorCode::UnsupportedVersion, "v"),
    ] {
        match bus::query(&rig.session, &key, raw.into_bytes(), t).await {
            Err(bus::BusError::Remote { reply, .. }) => {
                assert_eq!(reply.error.code, code);
                assert_eq!(reply.error.field.as_deref(), Some(field));
            }
            other => panic!("expected an error reply, got {other:?}"),
        }
    }
    // Still serving: the valid goal is accepted (and fails honestly: the image centre is table).
    let r = rig.skill.run(&ok, |_| {}).await.unwrap();
    assert_eq!(r.cause, Some(FailureCause::TargetNotGrounded), "{r:?}");
    rig.session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_box_5cm_off_misses_the_grasp() {
    let rig = rig("test/offset", &["--grounder", "sim-truth", "--box-offset-m", "0.05,0,0"]).await;
    let (obj, dest) = block_and_bowl(&rig, "block_yellow", "bowl_green").await;
    let r = rig.skill.run(&goal("o1", "place the object in the bowl", vec![obj, dest]), |_| {}).await.unwrap();
    assert_eq!((r.outcome, r.cause), (Outcome::Failed, Some(FailureCause::GraspMissed)), "{r:?}");
    assert!(r.message.contains("nothing between the fingers"), "{}", r.message);
    rig.session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread")]
async fn a_killed_skill_is_lost_within_a_second() {
    let mut rig = rig("test/kill", &[]).await;
    let (obj, dest) = block_and_bowl(&rig, "block_blue", "bowl_red").await;
    let mut handle = rig.skill.send(&goal("k1", "place the object in the bowl", vec![obj, dest])).await.unwrap();
    match handle.next().await.unwrap() {
        GoalEvent::Feedback(_) => {}
        GoalEvent::Result(r) => panic!("finished too early: {r:?}"),
    }
    let killed_at = Instant::now();
    rig.skill_proc.kill();
    let err = loop {
        match handle.next().await {
            Ok(GoalEvent::Feedback(_)) => continue,
            Ok(GoalEvent::Result(r)) => panic!("a result after the kill: {r:?}"),
            Err(e) => break e,
        }
    };
    let waited = killed_at.elapsed();
    assert!(matches!(err, SkillError::Lost { .. }), "{err}");
    assert!(waited < Duration::from_secs(1), "noticed after {waited:?}");
    rig.session.close().await.unwrap();
}
