//! The GAM skill with the vision grounder and the segment tracker on the embedded world,
//! end to end in one process (one zenoh session on loopback): the expert head acts on
//! what the vision grounder sees, and the world's truth judges the outcome.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::time::Duration;

use gam_bus::world::WorldClient;
use gam_bus::{self as bus, BusConfig};
use gam_core::keys::KeySpace;
use gam_core::nalgebra::Point3;
use gam_core::robot::RobotModel;
use gam_core::skill_wire::{FrameRef, Outcome, SkillGoal, SkillLimits, SkillResult, SkillTarget};
use gam_core::wire::{Appearance, Frame, ObjectKind, Predicate, SceneSpec, Surface, PROTOCOL_VERSION};
use gam_core::PixelPoint;

use super::{GamConfig, GamSkill, HeadFactory, SkillTracker};
use crate::grounder::VisionGrounder;
use crate::head::{ExpertConfig, ExpertHead};
use crate::tracker::{SlotBackend, TrackerSlot};
use gam_bus::skill::{SkillClient, SkillServer};
use gam_bus::tracker::{TrackerClient, TrackerServer};
use gam_perception::test_scenes::*;

struct Rig {
    world: WorldClient,
    skill: SkillClient,
    _servers: (gam_sim::server::WorldServer, SkillServer, Option<TrackerServer>),
}

/// How the skill reaches its tracker.
#[derive(Clone, Copy, PartialEq)]
enum Reach {
    /// The tracker in the skill's process.
    Embedded,
    /// The tracker as a zenoh service the skill sends every frame to.
    Service,
}

async fn rig(ns: &str, tracker: &str, reach: Reach) -> Rig {
    let session = bus::open(&BusConfig::default()).await.unwrap();
    let keys = KeySpace::new(ns).unwrap();
    let sim = gam_sim::world::World::new(gam_sim::world::WorldConfig::panda().unwrap());
    let world_server = gam_sim::server::WorldServer::start(&session, sim, keys.clone()).await.unwrap();
    let world = WorldClient::new(session.clone(), keys.clone(), "front");
    world.wait_alive(Duration::from_secs(10)).await.unwrap();
    let robot = RobotModel::panda().unwrap();
    let r2 = robot.clone();
    let head: HeadFactory = Box::new(move || Box::new(ExpertHead::new(r2.clone(), ExpertConfig::default())));
    let slot = TrackerSlot::new(crate::tracker::by_name(tracker).unwrap());
    let (tracker, tracker_server) = match reach {
        Reach::Embedded => (SkillTracker::Embedded(slot), None),
        Reach::Service => {
            // Served as `gam serve tracker` serves it: the slot knows the robot model.
            slot.lock().unwrap().set_robot(robot.clone());
            let backend = Arc::new(SlotBackend::new(slot, world.clone()));
            let server = TrackerServer::start(&session, &keys, backend).await.unwrap();
            let client = TrackerClient::new(session.clone(), keys.clone(), tracker, Duration::from_secs(10));
            (SkillTracker::remote(client, Duration::from_secs(10)).await.unwrap(), Some(server))
        }
    };
    let skill =
        GamSkill::new(world.clone(), Arc::new(VisionGrounder::default()), tracker, head, robot, GamConfig::default())
            .await
            .unwrap();
    let skill_server = SkillServer::start(&session, &keys, "gam", Arc::new(skill)).await.unwrap();
    let skill = SkillClient::new(session.clone(), keys.clone(), "gam");
    skill.wait_alive(Duration::from_secs(10)).await.unwrap();
    Rig { world, skill, _servers: (world_server, skill_server, tracker_server) }
}

fn target(role: &str, frame: &Frame, p: PixelPoint) -> SkillTarget {
    SkillTarget {
        role: role.into(),
        label: role.into(),
        frame: FrameRef { camera: "front".into(), seq: Some(frame.header.seq) },
        points: vec![p],
        box_2d: None,
    }
}

fn goal(id: &str, operation: &str, targets: Vec<SkillTarget>) -> SkillGoal {
    SkillGoal {
        v: PROTOCOL_VERSION,
        goal_id: id.into(),
        operation: operation.into(),
        targets,
        limits: SkillLimits { max_chunks: 60, max_duration_s: 300.0 },
        preempt: false,
        report_clouds: false,
    }
}

/// Where a goal's object and destination are: an object id, or a table point.
enum Dest {
    Object(&'static str),
    Table([f64; 2]),
}

/// Resets `scene`, points at `object` and `dest` as the planners do (the visible pixel
/// nearest the centroid; the projection of a table point) and runs the goal.
async fn run_goal(rig: &Rig, scene: &SceneSpec, object: &str, dest: &Dest) -> SkillResult {
    let reply = rig.world.reset(scene, 0).await.unwrap();
    let frame = rig.world.frame(true).await.unwrap();
    let id = |name: &str| reply.objects.iter().find(|o| o.id == name).unwrap().instance_id;
    let o = visible_point(&frame, id(object)).unwrap();
    let d = match dest {
        Dest::Object(name) => visible_point(&frame, id(name)).unwrap(),
        Dest::Table(xy) => {
            let (p, _) = frame.camera().project_base(&Point3::new(xy[0], xy[1], 0.0)).unwrap();
            let p = PixelPoint::new(p.x_px.round(), p.y_px.round());
            assert_eq!(id_at(&frame, p), gam_core::wire::instance_ids::TABLE, "the spot is not in view: test setup");
            p
        }
    };
    let g = goal(
        object,
        "pick up the object and put it there",
        vec![target("object", &frame, o), target("destination", &frame, d)],
    );
    let mut log = Vec::new();
    let r = rig
        .skill
        .run(&g, |f| {
            log.push((
                f.phase,
                f.grounded[0].box_base.map(|b| b.center_m),
                f.prompts.iter().map(|p| p.visible).collect::<Vec<_>>(),
            ))
        })
        .await
        .unwrap();
    for (k, l) in log.iter().enumerate() {
        eprintln!("  chunk {k}: {l:?}");
    }
    r
}

fn sorting(appearance: Appearance) -> SceneSpec {
    let bowl = [0.15, 0.15, 0.06];
    scene(
        vec![
            obj("bowl_red", ObjectKind::Bowl, RED, bowl, [0.62, -0.25], 0.0),
            obj("bowl_green", ObjectKind::Bowl, GREEN, bowl, [0.66, 0.0], 0.0),
            obj("bowl_blue", ObjectKind::Bowl, BLUE, bowl, [0.62, 0.25], 0.0),
            block("block_red", RED, [0.42, 0.12], 0.3),
            block("block_green", GREEN, [0.38, -0.05], -0.2),
            block("block_blue", BLUE, [0.45, -0.18], 0.1),
            obj("cyl", ObjectKind::Cylinder, YELLOW, [0.04, 0.04, 0.05], [0.5, 0.3], 0.0),
            obj("cup", ObjectKind::Cup, WHITE, [0.07, 0.07, 0.07], [0.38, -0.32], 0.0),
            obj("bin", ObjectKind::Bin, GRAY, [0.22, 0.18, 0.12], [0.3, 0.32], 0.0),
        ],
        appearance,
    )
}

fn ood() -> Appearance {
    Appearance {
        table: Surface::Checker { rgb_a: [190, 70, 60], rgb_b: [150, 140, 120], cell_m: 0.05 },
        light_direction_base: [0.5, -0.4, -1.0],
        ..dim_warm()
    }
}

/// The fixed cases: the sorting scene's tasks, in the default look and out of distribution.
fn fixed_cases() -> Vec<(&'static str, SceneSpec, &'static str, Dest, Predicate)> {
    vec![
        (
            "red block into the red bowl",
            sorting(Appearance::default()),
            "block_red",
            Dest::Object("bowl_red"),
            Predicate::Inside { object: "block_red".into(), container: "bowl_red".into() },
        ),
        (
            "blue block into the green bowl",
            sorting(Appearance::default()),
            "block_blue",
            Dest::Object("bowl_green"),
            Predicate::Inside { object: "block_blue".into(), container: "bowl_green".into() },
        ),
        (
            "green block to a table spot",
            sorting(Appearance::default()),
            "block_green",
            Dest::Table([0.5, -0.02]),
            Predicate::Near { object: "block_green".into(), position_m: [0.5, -0.02], tolerance_m: 0.03 },
        ),
        (
            "cup to a free spot",
            sorting(Appearance::default()),
            "cup",
            Dest::Table([0.45, -0.3]),
            Predicate::Near { object: "cup".into(), position_m: [0.45, -0.3], tolerance_m: 0.03 },
        ),
        (
            "cylinder into the bin",
            sorting(Appearance::default()),
            "cyl",
            Dest::Object("bin"),
            Predicate::Inside { object: "cyl".into(), container: "bin".into() },
        ),
        (
            "OOD: red block into the red bowl",
            sorting(ood()),
            "block_red",
            Dest::Object("bowl_red"),
            Predicate::Inside { object: "block_red".into(), container: "bowl_red".into() },
        ),
        (
            "OOD: green block to a table spot",
            sorting(ood()),
            "block_green",
            Dest::Table([0.5, -0.02]),
            Predicate::Near { object: "block_green".into(), position_m: [0.5, -0.02], tolerance_m: 0.03 },
        ),
    ]
}

/// Runs every case on `rig` and fails naming the cases that were not done.
async fn run_cases(rig: &Rig, cases: &[(&str, SceneSpec, &str, Dest, Predicate)]) {
    let mut failures = Vec::new();
    for (name, scene, object, dest, pred) in cases {
        eprintln!("{name}:");
        let r = run_goal(rig, scene, object, dest).await;
        let ok = rig.world.truth(std::slice::from_ref(pred)).await.unwrap().values == vec![true];
        eprintln!("{name}: {:?} {:?} {} after {} chunks; truth {ok}", r.outcome, r.cause, r.message, r.chunks);
        if r.outcome != Outcome::Succeeded || !ok {
            failures.push(*name);
        }
    }
    assert!(failures.is_empty(), "failed: {failures:?}");
}

#[tokio::test(flavor = "multi_thread")]
async fn vision_skill_sorts_restores_and_clears() {
    let rig = rig("test/vision_e2e", "segment", Reach::Embedded).await;
    let mut cases = fixed_cases();
    // Random out-of-distribution looks (light, colour temperature, textured tables near the
    // objects' colours) on the same tasks.
    let colours = [RED, GREEN, BLUE, YELLOW, WHITE, GRAY];
    for seed in 0..6u64 {
        let app = ood_appearance(seed, &colours);
        cases.push((
            "OOD: blue block into the green bowl",
            sorting(app.clone()),
            "block_blue",
            Dest::Object("bowl_green"),
            Predicate::Inside { object: "block_blue".into(), container: "bowl_green".into() },
        ));
        cases.push((
            "OOD: red block to a table spot",
            sorting(app.clone()),
            "block_red",
            Dest::Table([0.5, -0.02]),
            Predicate::Near { object: "block_red".into(), position_m: [0.5, -0.02], tolerance_m: 0.03 },
        ));
        cases.push((
            "OOD: cup to a free spot",
            sorting(app.clone()),
            "cup",
            Dest::Table([0.45, -0.3]),
            Predicate::Near { object: "cup".into(), position_m: [0.45, -0.3], tolerance_m: 0.03 },
        ));
        cases.push((
            "OOD: cylinder into the bin",
            sorting(app),
            "cyl",
            Dest::Object("bin"),
            Predicate::Inside { object: "cyl".into(), container: "bin".into() },
        ));
    }
    run_cases(&rig, &cases).await;
}

/// The same skill with its tracker as a zenoh service (as `gam serve tracker` serves it):
/// every frame and joint state goes to the service, the tracks come back.
#[tokio::test(flavor = "multi_thread")]
async fn vision_skill_with_the_tracker_as_a_service_does_the_fixed_cases() {
    let rig = rig("test/vision_e2e_tracker_service", "segment", Reach::Service).await;
    run_cases(&rig, &fixed_cases()).await;
}

/// The skill's per-query loop run directly on a `World` (no zenoh), with the instance ids
/// read only to check and print what the tracker and the grounder did.
fn local_loop(scene: &SceneSpec, object: &str, dest: &Dest) -> (Option<crate::head::HeadOutput>, bool) {
    use crate::grounder::{Grounder as _, Prompt};
    use crate::head::{ActionHead, HeadContext, HeadOutput};
    use crate::observation::{ObservationBuilder, ObservationConfig, ObservationInput};
    use crate::tracker::{LabelledPoint, Tracker};
    use gam_perception::{RobotView, DEFAULT_ROBOT_MARGIN_M};
    let mut w = world(scene);
    let f0 = w.render_now();
    let oid = truth(&w, object).instance_id;
    let o = visible_point(&f0, oid).unwrap();
    let d = match dest {
        Dest::Object(name) => visible_point(&f0, truth(&w, name).instance_id).unwrap(),
        Dest::Table(xy) => {
            let (p, _) = f0.camera().project_base(&Point3::new(xy[0], xy[1], 0.0)).unwrap();
            PixelPoint::new(p.x_px.round(), p.y_px.round())
        }
    };
    let mut robot = RobotModel::panda().unwrap();
    let mut head = ExpertHead::new(robot.clone(), ExpertConfig::default());
    let mut builder = ObservationBuilder::new(ObservationConfig::default(), robot.clone());
    let grounder = VisionGrounder::default();
    let mut tracker = crate::tracker::SegmentTracker::default();
    let mut prev = w.state();
    let mut ok = true;
    for chunk in 0..60 {
        let frame = w.render_now();
        let state = w.state();
        let view = Arc::new(RobotView::compute(
            &mut robot,
            &frame.camera(),
            &state.q_rad,
            state.gripper_width_m,
            DEFAULT_ROBOT_MARGIN_M,
        ));
        tracker.set_robot_view(Some(view.clone()));
        let tracked = if chunk == 0 {
            tracker
                .reinit(
                    &frame,
                    &[LabelledPoint::new("object", o.x_px, o.y_px), LabelledPoint::new("destination", d.x_px, d.y_px)],
                )
                .unwrap();
            tracker.points()
        } else {
            tracker.update(&frame).unwrap()
        };
        let on = id_at(&frame, tracked[0].point);
        if tracked[0].visible && on != oid {
            eprintln!("  chunk {chunk}: OBJECT POINT OFF THE OBJECT: on {on}");
            ok = false;
        }
        let prompts: Vec<Prompt> = ["object", "destination"]
            .iter()
            .zip(&tracked)
            .map(|(r, t)| Prompt {
                role: (*r).into(),
                label: (*r).into(),
                points: if t.visible { vec![t.point] } else { vec![] },
                box_2d: None,
            })
            .collect();
        let g = grounder.ground_frame(&frame, &prompts, Some(&view)).unwrap();
        let _ = grounder.name();
        let tb = truth(&w, object).box_base;
        let camera = frame.camera();
        let obs = builder
            .build(&ObservationInput {
                camera: &camera,
                depth: &g.depth,
                features: &g.features,
                objects: &g.objects,
                q_rad: state.q_rad,
                gripper_width_m: state.gripper_width_m,
                prev_q_rad: prev.q_rad,
                prev_gripper_width_m: prev.gripper_width_m,
            })
            .unwrap();
        let ctx = HeadContext {
            operation: "put it there",
            q_rad: state.q_rad,
            gripper_width_m: state.gripper_width_m,
            control_period_s: 0.1,
        };
        let out = head.act(&obs, &ctx);
        let fmt = |b: &Option<crate::observation::GroundedObject>| {
            b.as_ref().map(|g| {
                (
                    g.box_base.center_m.map(|v| (v * 1000.0).round() / 1000.0),
                    g.box_base.extents_m.map(|v| (v * 1000.0).round() / 1000.0),
                )
            })
        };
        eprintln!(
            "  chunk {chunk}: obj pt {:?} vis {} on {on} err {:.0}; dest pt vis {} on {}; obj box {:?} truth {:?}; dest box {:?}; out {:?}",
            (tracked[0].point.x_px.round(), tracked[0].point.y_px.round()), tracked[0].visible, tracked[0].error, tracked[1].visible, id_at(&frame, tracked[1].point),
            fmt(&g.objects[0]), tb.center_m.map(|v| (v * 1000.0).round() / 1000.0), fmt(&g.objects[1]),
            match &out { HeadOutput::Chunk { phase, .. } => format!("{phase:?}"), o => format!("{o:?}") }
        );
        match out {
            HeadOutput::Chunk { targets, .. } => {
                w.execute(&targets[..8.min(targets.len())]).unwrap();
            }
            other => return (Some(other), ok),
        }
        prev = state;
    }
    (None, ok)
}

/// The skill's loop without zenoh, checked against the instance ids at every query: the
/// object point stays on the object whenever it is visible (the arm approaching, the
/// fingers closing on it, carrying it over the table and releasing it), and the head
/// finishes.
#[test]
fn vision_loop_keeps_the_object_point_on_the_object() {
    let which = std::env::var("GAM_CASE").unwrap_or_default();
    let cases: Vec<(&str, SceneSpec, &str, Dest)> = vec![
        ("red", sorting(Appearance::default()), "block_red", Dest::Object("bowl_red")),
        ("green_spot", sorting(Appearance::default()), "block_green", Dest::Table([0.5, -0.02])),
        ("cup", sorting(Appearance::default()), "cup", Dest::Table([0.45, -0.3])),
        ("cyl_ood", sorting(ood()), "cyl", Dest::Object("bin")),
    ];
    for (name, scene, object, dest) in &cases {
        if !which.is_empty() && which != *name {
            continue;
        }
        eprintln!("{name}:");
        let (out, on_object) = local_loop(scene, object, dest);
        assert!(on_object, "{name}: the object point was visible off the object");
        assert!(matches!(out, Some(crate::head::HeadOutput::Done)), "{name}: {out:?}");
    }
}
