//! The physics world against the kinematic one: settling, pushing, grasping by friction,
//! covering, and motions that touch nothing.

use super::*;
use crate::script::{pick_and_place, top_down, Motion};

fn config(kind: WorldKind) -> WorldConfig {
    WorldConfig { kind, ..WorldConfig::panda().unwrap() }
}

fn world(kind: WorldKind, scene: &SceneSpec) -> World {
    let mut w = World::new(config(kind));
    w.reset(scene, 0).unwrap();
    w
}

fn object(id: &str, kind: ObjectKind, size_m: [f64; 3], position_m: [f64; 2]) -> ObjectSpec {
    ObjectSpec {
        id: id.into(),
        kind,
        color_rgb: [200, 40, 40],
        size_m,
        position_m,
        yaw_rad: 0.0,
        mass_kg: None,
        friction: None,
    }
}

fn scene(objects: Vec<ObjectSpec>) -> SceneSpec {
    SceneSpec { objects, ..crate::scenes::sort_into_bowls() }
}

fn hold(w: &mut World, periods: usize) {
    let t = ActionTarget { q_rad: w.state().q_rad, gripper_width_m: w.state().gripper_width_m };
    w.execute(&vec![t; periods]).unwrap();
}

fn pose_of(w: &World, id: &str) -> Isometry3<f64> {
    w.objects[w.index_of(id, "test").unwrap()].pose
}

const BLOCK: [f64; 3] = [0.04, 0.04, 0.04];

#[test]
fn a_dropped_block_settles_on_the_table() {
    let mut w = world(WorldKind::Physics, &scene(vec![object("b", ObjectKind::Block, BLOCK, [0.5, 0.3])]));
    let raised = upright([0.5, 0.3], 0.1, 0.0);
    w.physics.as_mut().unwrap().set_object_pose(0, &raised);
    hold(&mut w, 20);
    let z = pose_of(&w, "b").translation.z;
    assert!(z.abs() < 0.001, "rests at z = {z}");
    assert!(w.physics.as_ref().unwrap().object_speed_m_s(0).unwrap() < 0.01);
    assert_eq!(w.objects()[0].resting_on, None);
}

/// Lowers the open hand beside the block and sweeps it 12 cm along +y through the block.
fn sweep(w: &mut World) {
    let mut robot = RobotModel::panda().unwrap();
    let open = robot.max_gripper_width_m();
    let mut m = Motion::new(&mut robot, w.state().q_rad, open, w.control_period_s());
    m.move_to(&top_down(Vector3::new(0.5, -0.1, 0.15), 0.0)).unwrap();
    m.move_to(&top_down(Vector3::new(0.5, -0.1, 0.03), 0.0)).unwrap();
    m.move_to(&top_down(Vector3::new(0.5, 0.06, 0.03), 0.0)).unwrap();
    m.move_to(&top_down(Vector3::new(0.5, 0.06, 0.15), 0.0)).unwrap();
    let targets = m.finish();
    w.execute(&targets).unwrap();
}

#[test]
fn the_hand_pushes_a_block_in_physics_and_passes_through_it_in_the_kinematic_world() {
    let s = scene(vec![object("b", ObjectKind::Block, BLOCK, [0.5, 0.0])]);
    let near_start = [Predicate::Near { object: "b".into(), position_m: [0.5, 0.0], tolerance_m: 0.02 }];
    let mut kinematic = world(WorldKind::Kinematic, &s);
    sweep(&mut kinematic);
    assert_eq!(kinematic.evaluate(&near_start).unwrap(), vec![true]);
    let mut physics = world(WorldKind::Physics, &s);
    sweep(&mut physics);
    physics.settle();
    let p = pose_of(&physics, "b").translation;
    assert!(p.y > 0.03, "the block was pushed along +y: now at {p:?}");
    assert_eq!(physics.evaluate(&near_start).unwrap(), vec![false]);
    // The truth says the robot touched it (what tells `knocked`); the kinematic world
    // has no contacts to count.
    let touched = physics.objects()[0].robot_contact_periods.unwrap();
    assert!(touched >= 2, "touched in {touched} periods");
    assert_eq!(kinematic.objects()[0].robot_contact_periods, None);
    assert_eq!(physics.objects()[0].released_at_m, None, "pushed, never held");
}

#[test]
fn a_centred_grasp_carries_a_block_30_cm_into_a_bowl() {
    let s = scene(vec![
        object("b", ObjectKind::Block, BLOCK, [0.45, -0.15]),
        object("bowl", ObjectKind::Bowl, [0.16, 0.16, 0.06], [0.45, 0.15]),
    ]);
    let mut w = world(WorldKind::Physics, &s);
    let mut robot = RobotModel::panda().unwrap();
    let b = w.objects()[0].box_base;
    let targets = pick_and_place(&mut robot, w.state().q_rad, w.control_period_s(), &b, [0.45, 0.15], 0.08).unwrap();
    let lift = targets.iter().position(|t| t.gripper_width_m == 0.0).unwrap() + 10;
    w.execute(&targets[..lift]).unwrap();
    assert_eq!(w.held().as_deref(), Some("b"), "holding by friction after closing");
    w.execute(&targets[lift..]).unwrap();
    w.settle();
    let v = w
        .evaluate(&[
            Predicate::Inside { object: "b".into(), container: "bowl".into() },
            Predicate::Held { object: "b".into() },
        ])
        .unwrap();
    assert_eq!(v, vec![true, false], "block at {:?}", pose_of(&w, "b").translation);
    // Let go of above the bowl (what tells `dropped-outside` from a slip on the way).
    let at = w.objects()[0].released_at_m.expect("released");
    assert!((at[0] - 0.45).hypot(at[1] - 0.15) < 0.03 && at[2] > 0.03, "let go of at {at:?}");
    assert_eq!(w.objects()[1].robot_contact_periods, Some(0), "the bowl was never touched");
}

#[test]
fn a_ball_that_rolled_is_inside_by_its_centre_and_its_lowest_point() {
    let s = scene(vec![
        object("ball", ObjectKind::Ball, BLOCK, [0.45, 0.15]),
        object("bowl", ObjectKind::Bowl, [0.16, 0.16, 0.06], [0.6, -0.2]),
    ]);
    let mut w = world(WorldKind::Physics, &s);
    // The ball on the bowl's floor, its body frame turned upside down (as after rolling):
    // its frame's origin (the "bottom" of an upright ball) is now at its top.
    let floor = w.objects()[1].pose.translation_m[2] + BOWL_WALL_M;
    let turned = Isometry3::from_parts(
        Translation3::new(0.6, -0.2, floor + 0.04),
        UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
    );
    w.physics.as_mut().unwrap().set_object_pose(0, &turned);
    hold(&mut w, 10);
    w.settle();
    let inside = [Predicate::Inside { object: "ball".into(), container: "bowl".into() }];
    assert_eq!(w.evaluate(&inside).unwrap(), vec![true], "ball at {:?}", pose_of(&w, "ball"));
    assert_eq!(w.objects()[0].resting_on.as_deref(), Some("bowl"));
}

#[test]
fn a_motion_that_touches_nothing_has_the_same_joint_trajectory_in_both_worlds() {
    let s = scene(vec![object("b", ObjectKind::Block, BLOCK, [0.6, 0.35])]);
    let mut robot = RobotModel::panda().unwrap();
    let (mut k, mut p) = (world(WorldKind::Kinematic, &s), world(WorldKind::Physics, &s));
    let mut m = Motion::new(&mut robot, k.state().q_rad, 0.08, k.control_period_s());
    m.move_to(&top_down(Vector3::new(0.4, -0.2, 0.2), 0.3)).unwrap();
    m.gripper(0.02, 5);
    m.move_to(&top_down(Vector3::new(0.45, 0.1, 0.3), -0.2)).unwrap();
    m.gripper(0.08, 5);
    for t in m.finish() {
        k.execute(std::slice::from_ref(&t)).unwrap();
        p.execute(std::slice::from_ref(&t)).unwrap();
        assert_eq!(k.state().q_rad, p.state().q_rad);
        let (wk, wp) = (k.state().gripper_width_m, p.state().gripper_width_m);
        assert!((wk - wp).abs() < 0.002, "gripper {wk} (kinematic) against {wp} (physics)");
    }
    assert!(
        k.evaluate(&[Predicate::Near { object: "b".into(), position_m: [0.6, 0.35], tolerance_m: 0.001 }]).unwrap()[0]
    );
    assert!(
        p.evaluate(&[Predicate::Near { object: "b".into(), position_m: [0.6, 0.35], tolerance_m: 0.001 }]).unwrap()[0]
    );
}

#[test]
fn a_cup_dropped_onto_a_block_covers_it() {
    let s = scene(vec![
        object("b", ObjectKind::Block, [0.035, 0.035, 0.035], [0.5, 0.3]),
        object("cup", ObjectKind::Cup, [0.08, 0.08, 0.09], [0.5, 0.1]),
    ]);
    let mut w = world(WorldKind::Physics, &s);
    assert_eq!(w.evaluate(&[Predicate::Covered { block: "b".into() }]).unwrap(), vec![false]);
    w.physics.as_mut().unwrap().set_object_pose(1, &upright([0.5, 0.3], 0.06, 0.0));
    hold(&mut w, 20);
    w.settle();
    assert_eq!(w.evaluate(&[Predicate::Covered { block: "b".into() }]).unwrap(), vec![true]);
    assert!(pose_of(&w, "cup").translation.z.abs() < 0.002, "the cup stands on the table");
}

#[test]
fn bad_mass_and_friction_are_refused_with_the_field() {
    let mut heavy = object("b", ObjectKind::Block, BLOCK, [0.5, 0.3]);
    heavy.mass_kg = Some(-1.0);
    let mut w = World::new(config(WorldKind::Physics));
    let e = w.reset(&scene(vec![heavy]), 0).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("scene.objects[0].mass_kg"), "{e}");
    let mut slippery = object("b", ObjectKind::Block, BLOCK, [0.5, 0.3]);
    slippery.friction = Some(f64::NAN);
    let e = w.reset(&scene(vec![slippery]), 0).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("scene.objects[0].friction"), "{e}");
}

/// Picks a block with the hand 15 mm off its centre line (along the pads' width) and
/// lifts it 20 cm.
fn lift_off_centre(offset_m: f64) -> (Option<String>, Isometry3<f64>) {
    let s = scene(vec![object("b", ObjectKind::Block, BLOCK, [0.45, -0.1])]);
    let mut w = world(WorldKind::Physics, &s);
    let mut robot = RobotModel::panda().unwrap();
    let open = robot.max_gripper_width_m();
    let mut m = Motion::new(&mut robot, w.state().q_rad, open, w.control_period_s());
    // Top-down with yaw 0: the fingers close along base y, the pads are wide along base x.
    let at = |z: f64| top_down(Vector3::new(0.45 + offset_m, -0.1, z), 0.0);
    m.move_to(&at(0.15)).unwrap();
    m.move_to(&at(0.02)).unwrap();
    m.gripper(0.0, 6);
    m.move_to(&at(0.22)).unwrap();
    let targets = m.finish();
    w.execute(&targets).unwrap();
    (w.held(), pose_of(&w, "b"))
}

#[test]
fn a_grasp_15_mm_off_the_centre_line_holds_the_block_tilted() {
    let (held, centred) = lift_off_centre(0.0);
    assert_eq!(held.as_deref(), Some("b"));
    assert!(centred.translation.z > 0.15, "lifted: {:?}", centred.translation);
    let (held, off) = lift_off_centre(0.015);
    // Pinned: 15 mm of the pads still press on the block, and their friction holds it
    // level (a 45 g block's weight turns it by less than a degree).
    assert_eq!(held.as_deref(), Some("b"));
    assert!(off.translation.z > 0.15, "lifted: {:?}", off.translation);
    let tilt_rad = (off.rotation * Vector3::z()).z.clamp(-1.0, 1.0).acos();
    assert!(tilt_rad < 0.02, "tilted {tilt_rad} rad");
}

#[test]
fn random_scenes_stay_on_the_table_finite_and_calm() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let kinds = ObjectKind::ALL;
    for round in 0..200 {
        let n = rng.gen_range(1..=8);
        let mut placed: Vec<([f64; 2], f64)> = Vec::new();
        let objects: Vec<ObjectSpec> = (0..n)
            .filter_map(|k| {
                let kind = kinds[rng.gen_range(0..kinds.len())];
                let d: f64 = rng.gen_range(0.02..0.16);
                let size_m = match kind {
                    ObjectKind::Block => {
                        [rng.gen_range(0.02..0.08), rng.gen_range(0.02..0.08), rng.gen_range(0.02..0.08)]
                    }
                    ObjectKind::Bin => [rng.gen_range(0.1..0.3), rng.gen_range(0.1..0.3), rng.gen_range(0.04..0.12)],
                    ObjectKind::Ball => [d.min(0.07); 3],
                    ObjectKind::Plate => [d, d, 0.015],
                    _ => [d, d, rng.gen_range(0.03..0.12)],
                };
                // A layout: footprints apart (drawn again when they would overlap).
                let r = 0.5 * size_m[0].hypot(size_m[1]);
                let xy = (0..50)
                    .map(|_| [rng.gen_range(0.3..0.7), rng.gen_range(-0.35..0.35)])
                    .find(|xy| placed.iter().all(|(p, pr)| (p[0] - xy[0]).hypot(p[1] - xy[1]) > r + pr + 0.005))?;
                placed.push((xy, r));
                let mut o = object(&format!("o{k}"), kind, size_m, xy);
                o.yaw_rad = rng.gen_range(-3.0..3.0);
                o.mass_kg = Some(rng.gen_range(0.01..2.0));
                o.friction = Some(rng.gen_range(0.1..1.5));
                Some(o)
            })
            .collect();
        let n = objects.len();
        let mut w = world(WorldKind::Physics, &scene(objects));
        for _ in 0..50 {
            hold(&mut w, 1);
            let p = w.physics.as_ref().unwrap();
            assert!(p.is_finite(), "round {round}: a body is not finite");
            for i in 0..n {
                let speed = p.object_speed_m_s(i).unwrap();
                assert!(speed < 2.0, "round {round}: object {i} moves at {speed} m/s");
                let z = p.object_pose(i).unwrap().translation.z;
                assert!(z > -0.05, "round {round}: object {i} fell through the table to z = {z}");
            }
        }
    }
}

#[test]
fn degenerate_scenes_are_refused() {
    let mut w = World::new(config(WorldKind::Physics));
    let flat = object("flat", ObjectKind::Block, [0.04, 0.0, 0.04], [0.5, 0.0]);
    let e = w.reset(&scene(vec![flat]), 0).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("scene.objects[0].size_m[1]"), "{e}");
    let mut light = object("light", ObjectKind::Ball, [0.05; 3], [0.5, 0.0]);
    light.mass_kg = Some(0.0);
    let e = w.reset(&scene(vec![light]), 0).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("scene.objects[0].mass_kg"), "{e}");
    // Solids that cut into each other.
    let a = object("a", ObjectKind::Block, BLOCK, [0.5, 0.0]);
    let b = object("b", ObjectKind::Block, BLOCK, [0.5, 0.021]);
    w.reset(&scene(vec![object("c", ObjectKind::Ball, [0.05; 3], [0.5, 0.3])]), 0).unwrap();
    let e = w.reset(&scene(vec![a.clone(), b]), 0).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("scene.objects[1].position_m"), "{e}");
    assert!(e.message.contains("`a` and `b` overlap by 19.0 mm"), "{e}");
    // The scene before stays, its physics too.
    assert_eq!(w.objects().iter().map(|o| o.id.as_str()).collect::<Vec<_>>(), ["c"]);
    hold(&mut w, 2);
    // The kinematic world stacks nothing here and lets them pass through each other.
    let mut k = World::new(config(WorldKind::Kinematic));
    k.reset(&scene(vec![a, object("b", ObjectKind::Block, BLOCK, [0.5, 0.021])]), 0).unwrap();
}

/// A 7 cm cup upside down between fingers open 8 cm: the fingers brush it on the way down
/// (it is held by nothing then), closing lifts it by its walls.
#[test]
fn open_fingers_that_brush_a_cup_hold_nothing_and_closing_lifts_it() {
    let s = scene(vec![object("cup", ObjectKind::Cup, [0.07, 0.07, 0.07], [0.493, -0.125])]);
    let mut w = world(WorldKind::Physics, &s);
    let mut robot = RobotModel::panda().unwrap();
    let b = w.objects()[0].box_base;
    let targets = pick_and_place(&mut robot, w.state().q_rad, w.control_period_s(), &b, [0.3, 0.0], 0.08).unwrap();
    let close = targets.iter().position(|t| t.gripper_width_m == 0.0).unwrap();
    for t in &targets[..close] {
        w.execute(std::slice::from_ref(t)).unwrap();
        assert_eq!(w.held(), None, "open fingers at {:.4} m hold nothing", w.state().gripper_width_m);
    }
    w.execute(&targets[close..close + 12]).unwrap();
    assert_eq!(w.held().as_deref(), Some("cup"));
    let z = w.objects()[0].box_base.center_m[2];
    assert!(z > 0.15, "lifted: its centre at z = {z}");
}
