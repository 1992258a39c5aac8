use super::*;
use crate::scenes;
use gam_core::wire::{Cover, ObjectMove};

fn world_with(scene: &SceneSpec) -> World {
    let mut w = World::new(WorldConfig::panda().unwrap());
    w.reset(scene, 0).unwrap();
    w
}

fn truth<'a>(w: &'a [ObjectTruth], id: &str) -> &'a ObjectTruth {
    w.iter().find(|o| o.id == id).unwrap()
}

fn run_pick_place(w: &mut World, object: &str, dest: &str) {
    let objs = w.objects();
    let (o, d) = (truth(&objs, object).clone(), truth(&objs, dest).clone());
    let mut robot = RobotModel::panda().unwrap();
    let c = d.box_base.center_m;
    let targets = crate::script::pick_and_place(
        &mut robot,
        w.state().q_rad,
        w.control_period_s(),
        &o.box_base,
        [c[0], c[1]],
        d.pose.translation_m[2] + d.size_m[2] * 0.5,
    )
    .unwrap();
    w.execute(&targets).unwrap();
}

#[test]
fn objects_rest_on_the_table_and_in_bowls() {
    let mut scene = scenes::sort_into_bowls();
    // A block placed at a bowl's centre rests on the bowl's floor.
    scene.objects.push(ObjectSpec {
        id: "in_bowl".into(),
        kind: ObjectKind::Block,
        color_rgb: [1, 2, 3],
        size_m: [0.03, 0.03, 0.03],
        position_m: scene.objects[0].position_m,
        yaw_rad: 0.0,
        mass_kg: None,
        friction: None,
    });
    let w = world_with(&scene);
    let objs = w.objects();
    assert!(truth(&objs, "block_red").pose.translation_m[2].abs() < 1e-12);
    let b = truth(&objs, "in_bowl");
    assert!((b.pose.translation_m[2] - BOWL_WALL_M).abs() < 1e-9);
    assert_eq!(b.resting_on.as_deref(), Some("bowl_red"));
    let v = w
        .evaluate(&[
            Predicate::Inside { object: "in_bowl".into(), container: "bowl_red".into() },
            Predicate::Inside { object: "block_red".into(), container: "bowl_red".into() },
            Predicate::Near { object: "block_red".into(), position_m: [0.42, 0.12], tolerance_m: 0.01 },
        ])
        .unwrap();
    assert_eq!(v, vec![true, false, true]);
}

#[test]
fn pick_and_place_puts_the_block_in_the_bowl() {
    let mut w = world_with(&scenes::sort_into_bowls());
    run_pick_place(&mut w, "block_green", "bowl_blue");
    let v = w
        .evaluate(&[
            Predicate::Inside { object: "block_green".into(), container: "bowl_blue".into() },
            Predicate::Held { object: "block_green".into() },
        ])
        .unwrap();
    assert_eq!(v, vec![true, false]);
    // Moving the bowl carries the block along.
    let ev = SimEvent::MoveObjects {
        moves: vec![ObjectMove { id: "bowl_blue".into(), position_m: [0.5, 0.4], yaw_rad: 0.0 }],
    };
    w.apply_event(&ev).unwrap();
    let objs = w.objects();
    let b = truth(&objs, "block_green");
    assert!((b.pose.translation_m[0] - 0.5).hypot(b.pose.translation_m[1] - 0.4) < 0.03, "{:?}", b.pose);
    assert!(
        w.evaluate(&[Predicate::Inside { object: "block_green".into(), container: "bowl_blue".into() }]).unwrap()[0]
    );
}

#[test]
fn a_grasp_on_empty_air_closes_to_zero() {
    let mut w = world_with(&scenes::sort_into_bowls());
    let objs = w.objects();
    let mut b = truth(&objs, "block_red").box_base;
    // 5 cm off along y: the fingers close on nothing.
    b.center_m[1] += 0.05;
    let mut robot = RobotModel::panda().unwrap();
    let mut m = crate::script::Motion::new(&mut robot, w.state().q_rad, 0.08, 0.1);
    let c = b.center();
    m.move_to(&crate::script::top_down(c + Vector3::new(0.0, 0.0, 0.1), 0.0)).unwrap();
    m.move_to(&crate::script::top_down(c, 0.0)).unwrap();
    m.gripper(0.0, 6);
    let t = m.finish();
    w.execute(&t).unwrap();
    assert!(w.state().gripper_width_m < 1e-9);
    assert_eq!(w.held(), None);
}

#[test]
fn cups_cover_and_hide_blocks_and_shuffle_is_seeded() {
    let mut w = world_with(&scenes::blocks_and_cups());
    let before: Vec<[f64; 3]> = w.objects().iter().take(3).map(|o| o.pose.translation_m).collect();
    let ev = SimEvent::CoverBlocks {
        covers: vec![
            Cover { cup: "cup_a".into(), block: "red".into() },
            Cover { cup: "cup_b".into(), block: "green".into() },
            Cover { cup: "cup_c".into(), block: "blue".into() },
        ],
        shuffle_blocks: true,
        seed: 3,
    };
    let t0 = w.time_s();
    w.apply_event(&ev).unwrap();
    // A person covering three blocks after shuffling them takes 6 x 3 s.
    assert!((w.time_s() - t0 - 18.0).abs() < 1e-9, "{}", w.time_s());
    assert!((w.frame().header.stamp_s - w.time_s()).abs() < 1e-9);
    let objs = w.objects();
    for (block, cup) in [("red", "cup_a"), ("green", "cup_b"), ("blue", "cup_c")] {
        let b = truth(&objs, block);
        assert_eq!(b.covered_by.as_deref(), Some(cup));
        let c = truth(&objs, cup);
        assert!(c.pose.translation_m[2].abs() < 1e-9, "the cup rests on the table");
        let d = (b.pose.translation_m[0] - c.pose.translation_m[0])
            .hypot(b.pose.translation_m[1] - c.pose.translation_m[1]);
        assert!(d < 1e-9);
    }
    let after: Vec<[f64; 3]> = objs.iter().take(3).map(|o| o.pose.translation_m).collect();
    let mut a = after.clone();
    let mut b = before.clone();
    a.sort_by(|x, y| x[1].total_cmp(&y[1]));
    b.sort_by(|x, y| x[1].total_cmp(&y[1]));
    assert_eq!(a, b, "a shuffle permutes the block positions");
    // Seeded: the same seed gives the same permutation.
    let mut w2 = world_with(&scenes::blocks_and_cups());
    w2.apply_event(&ev).unwrap();
    assert_eq!(w2.objects(), objs);
    // Hidden: no pixel of a covered block.
    let frame = w.frame();
    let inst = frame.instance.unwrap();
    for block in ["red", "green", "blue"] {
        let id = truth(&objs, block).instance_id;
        assert!(!inst.data.contains(&id), "{block} is hidden");
    }
    // Lifting a cup uncovers the block.
    run_pick_place_cup(&mut w, "cup_b");
    assert!(!w.evaluate(&[Predicate::Covered { block: "green".into() }]).unwrap()[0]);
}

fn run_pick_place_cup(w: &mut World, cup: &str) {
    let objs = w.objects();
    let c = truth(&objs, cup).clone();
    let mut robot = RobotModel::panda().unwrap();
    let targets = crate::script::pick_and_place(
        &mut robot,
        w.state().q_rad,
        w.control_period_s(),
        &c.box_base,
        [0.35, -0.35],
        0.0,
    )
    .unwrap();
    w.execute(&targets).unwrap();
    let objs = w.objects();
    let moved = truth(&objs, cup);
    assert!((moved.pose.translation_m[0] - 0.35).abs() < 0.01, "{:?}", moved.pose);
}

#[test]
fn same_scene_same_frame_bytes() {
    let mut a = world_with(&scenes::sort_into_bowls());
    let mut b = world_with(&scenes::sort_into_bowls());
    let (fa, fb) = (a.frame(), b.frame());
    assert_eq!(fa.rgb.data, fb.rgb.data);
    assert_eq!(fa.instance, fb.instance);
    let bits = |d: &[f32]| d.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&fa.depth.data), bits(&fb.depth.data));
    assert_eq!(a.render_now().rgb.data, fa.rgb.data);
}

#[test]
fn safety_filter_names_step_joint_and_value() {
    let mut w = world_with(&scenes::sort_into_bowls());
    let q = w.state().q_rad;
    let mut low = q;
    // Straight down through the table.
    let mut robot = RobotModel::panda().unwrap();
    let p = robot.tcp_pose(&q);
    let target = crate::script::top_down(Vector3::new(p.translation.x, p.translation.y, -0.05), 0.0);
    if let Ok(sol) = robot.ik_tcp(&target, &q) {
        low = sol;
    }
    let path = robot.joint_path(&q, &low, 0.1, 0.5);
    let targets: Vec<ActionTarget> = path.iter().map(|q| ActionTarget { q_rad: *q, gripper_width_m: 0.08 }).collect();
    let err = w.execute(&targets).unwrap_err();
    assert_eq!(err.code, ErrorCode::SafetyRejected);
    assert!(err.message.contains("below the table"), "{}", err.message);
    assert_eq!(w.state().seq, 0, "a refused chunk moves nothing");
    let err = w.execute(&[ActionTarget { q_rad: q, gripper_width_m: 0.2 }]).unwrap_err();
    assert_eq!(err.field.as_deref(), Some("targets[0].gripper_width_m"));
    let err = w.execute(&[]).unwrap_err();
    assert_eq!(err.code, ErrorCode::BadRequest);
}

#[test]
fn invalid_reset_keeps_the_old_scene() {
    let mut w = world_with(&scenes::sort_into_bowls());
    let mut bad = scenes::blocks_and_cups();
    bad.objects[2].position_m = [3.0, 0.0];
    let err = w.reset(&bad, 0).unwrap_err();
    assert_eq!(err.field.as_deref(), Some("scene.objects[2].position_m"));
    assert_eq!(w.objects().len(), 8);
    bad.objects[2].position_m = [0.5, 0.0];
    bad.robot_q_rad = Some([0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0]);
    let err = w.reset(&bad, 0).unwrap_err();
    assert_eq!(err.field.as_deref(), Some("scene.robot_q_rad[3]"));
}
