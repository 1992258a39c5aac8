//! Tests on frames from the real renderer. The tests read the frames' instance images to
//! check where the planner pointed; the planner itself never does.

use gam_core::color::color_rgb;
use gam_core::color::{hsv_to_rgb, kelvin_rgb, rgb_to_hsv};
use gam_core::nalgebra::Point3;
use gam_core::planner_wire::{ObjectDescription, QueryForm, SelectAnswer, TargetQuery};
use gam_core::wire::*;
use gam_core::PixelPoint;
use gam_sim::world::{World, WorldConfig};

use super::segment::{segment, SegmentConfig};
use super::VisionPlanner;
use crate::{ContextFrame, SelectRequest};

fn world() -> World {
    World::new(WorldConfig::panda().unwrap())
}

fn obj(id: &str, kind: ObjectKind, colour: &str, size_m: [f64; 3], xy: [f64; 2], yaw_rad: f64) -> ObjectSpec {
    ObjectSpec {
        id: id.into(),
        kind,
        color_rgb: color_rgb(colour).unwrap(),
        size_m,
        position_m: xy,
        yaw_rad,
        mass_kg: None,
        friction: None,
    }
}

/// What a designer would say about a scene object (its colour name from the palette).
fn describe(o: &ObjectSpec) -> ObjectDescription {
    let colour = gam_core::color::PALETTE.iter().find(|(_, c)| *c == o.color_rgb).map_or("gray", |(n, _)| n);
    ObjectDescription { id: o.id.clone(), kind: o.kind, color: colour.into(), size_m: o.size_m }
}

fn scene(objects: Vec<ObjectSpec>, appearance: Appearance) -> SceneSpec {
    SceneSpec { objects, appearance, robot_q_rad: None, camera: None }
}

/// Default light; dim and warm (3000 K); bright and cool (7500 K, from another side).
fn lightings() -> Vec<(&'static str, Appearance)> {
    let dim_warm =
        Appearance { light_intensity: 0.4, ambient: 0.3, light_rgb: kelvin_rgb(3000.0), ..Default::default() };
    let bright_cool = Appearance {
        light_intensity: 1.1,
        ambient: 0.6,
        light_rgb: kelvin_rgb(7500.0),
        light_direction_base: [0.6, -0.5, -1.0],
        ..Default::default()
    };
    vec![("default", Appearance::default()), ("dim warm", dim_warm), ("bright cool", bright_cool)]
}

fn query(role: &str, text: &str, form: QueryForm) -> TargetQuery {
    TargetQuery { role: role.into(), text: text.into(), form, referent: None, candidates: Vec::new(), position_m: None }
}

fn ask(
    planner: &mut VisionPlanner,
    queries: &[TargetQuery],
    frame: &Frame,
    start: Option<&Frame>,
    objects: &[ObjectDescription],
) -> SelectAnswer {
    let context = start.map(|f| ContextFrame { label: "start", stamp_s: 0.0, frame: f }).into_iter().collect();
    let request = SelectRequest { step: "test", instruction: "", queries, frame, context, objects };
    planner.select_now(&request).unwrap()
}

/// The instance id under a point (test-side check only).
fn instance_at(frame: &Frame, p: PixelPoint) -> u16 {
    let inst = frame.instance.as_ref().unwrap();
    let (c, r) = p.pixel(inst.width_px, inst.height_px).unwrap();
    inst.get(c, r)
}

fn id_of(scene: &SceneSpec, id: &str) -> u16 {
    10 + scene.objects.iter().position(|o| o.id == id).unwrap() as u16
}

fn only_point(a: &SelectAnswer) -> Option<PixelPoint> {
    assert_eq!(a.selections.len(), 1);
    let s = &a.selections[0];
    assert_eq!(s.none, s.points.is_empty());
    s.points.first().copied()
}

/// The sorting, clearing and restoring tasks' objects in one layout.
fn many_objects() -> Vec<ObjectSpec> {
    use ObjectKind::*;
    let block = [0.04, 0.04, 0.04];
    let cyl = [0.04, 0.04, 0.05];
    let bowl = [0.15, 0.15, 0.06];
    vec![
        obj("red_block", Block, "red", block, [0.42, -0.08], 0.3),
        obj("green_block", Block, "green", block, [0.40, 0.06], -0.2),
        obj("blue_block", Block, "blue", block, [0.44, 0.20], 0.1),
        obj("red_bowl", Bowl, "red", bowl, [0.66, -0.28], 0.0),
        obj("green_bowl", Bowl, "green", bowl, [0.70, 0.0], 0.0),
        obj("blue_bowl", Bowl, "blue", bowl, [0.66, 0.28], 0.0),
        obj("red_cylinder", Cylinder, "red", cyl, [0.53, -0.12], 0.0),
        obj("yellow_block", Block, "yellow", block, [0.32, 0.33], 0.4),
        obj("orange_cylinder", Cylinder, "orange", cyl, [0.54, 0.12], 0.0),
        obj("purple_block", Block, "purple", [0.045, 0.045, 0.04], [0.32, -0.20], -0.5),
        obj("bin", Bin, "gray", [0.22, 0.18, 0.12], [0.38, -0.44], 0.0),
        obj("green_plate", Plate, "green", [0.12, 0.12, 0.012], [0.30, 0.12], 0.0),
    ]
}

#[test]
fn finds_each_coloured_object_under_three_lightings() {
    let asks = [
        ("the red block", "red_block"),
        ("the green block", "green_block"),
        ("the blue block", "blue_block"),
        ("the red bowl", "red_bowl"),
        ("the green bowl", "green_bowl"),
        ("the blue bowl", "blue_bowl"),
        ("the red cylinder", "red_cylinder"),
        ("the yellow block", "yellow_block"),
        ("the orange cylinder", "orange_cylinder"),
        ("the purple block", "purple_block"),
        ("the bin", "bin"),
        ("the gray bin", "bin"),
        ("the green plate", "green_plate"),
    ];
    let mut w = world();
    let mut planner = VisionPlanner::new();
    for (light, appearance) in lightings() {
        let s = scene(many_objects(), appearance);
        w.reset(&s, 0).unwrap();
        let frame = w.render_now();
        let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
        for (text, id) in asks {
            let a = ask(&mut planner, &[query("object", text, QueryForm::Object)], &frame, None, &objects);
            let p = only_point(&a).unwrap_or_else(|| panic!("{light}: {text}: none: {}", a.raw));
            assert_eq!(instance_at(&frame, p), id_of(&s, id), "{light}: {text}: {}", a.raw);
        }
    }
}

#[test]
fn answers_none_for_absent_objects() {
    use ObjectKind::*;
    let mut w = world();
    let mut planner = VisionPlanner::new();
    let bowl = [0.15, 0.15, 0.06];
    for (light, appearance) in lightings() {
        // Bowls of three colours and a purple block: no purple bowl.
        let s = scene(
            vec![
                obj("red_bowl", Bowl, "red", bowl, [0.62, -0.25], 0.0),
                obj("green_bowl", Bowl, "green", bowl, [0.66, 0.0], 0.0),
                obj("blue_bowl", Bowl, "blue", bowl, [0.62, 0.25], 0.0),
                obj("purple_block", Block, "purple", [0.04, 0.04, 0.04], [0.42, 0.05], 0.3),
            ],
            appearance.clone(),
        );
        w.reset(&s, 0).unwrap();
        let frame = w.render_now();
        let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
        let a = ask(&mut planner, &[query("object", "the purple bowl", QueryForm::Object)], &frame, None, &objects);
        assert!(only_point(&a).is_none(), "{light}: {}", a.raw);
        assert!(a.raw.contains("none"), "{}", a.raw);
        // A red ball, a red plate and a blue block: no red block (described or not).
        let s = scene(
            vec![
                obj("red_ball", Ball, "red", [0.045, 0.045, 0.045], [0.45, -0.15], 0.0),
                obj("red_plate", Plate, "red", [0.09, 0.09, 0.012], [0.5, 0.05], 0.0),
                obj("blue_block", Block, "blue", [0.04, 0.04, 0.04], [0.45, 0.22], 0.2),
            ],
            appearance,
        );
        w.reset(&s, 0).unwrap();
        let frame = w.render_now();
        let mut objects = vec![describe(&s.objects[2])];
        let a = ask(&mut planner, &[query("object", "the red block", QueryForm::Object)], &frame, None, &objects);
        assert!(only_point(&a).is_none(), "{light}: {}", a.raw);
        objects.push(ObjectDescription {
            id: "red_block".into(),
            kind: Block,
            color: "red".into(),
            size_m: [0.04, 0.04, 0.04],
        });
        let a = ask(&mut planner, &[query("object", "the red block", QueryForm::Object)], &frame, None, &objects);
        assert!(only_point(&a).is_none(), "{light}: described but absent: {}", a.raw);
    }
}

#[test]
fn a_red_block_among_red_distractors_is_the_block() {
    use ObjectKind::*;
    let mut w = world();
    let mut planner = VisionPlanner::new();
    for (light, appearance) in lightings() {
        let s = scene(
            vec![
                obj("red_ball", Ball, "red", [0.045, 0.045, 0.045], [0.45, -0.08], 0.0),
                obj("red_block", Block, "red", [0.04, 0.04, 0.04], [0.46, 0.0], 0.4),
                obj("red_plate", Plate, "red", [0.09, 0.09, 0.012], [0.45, 0.12], 0.0),
            ],
            appearance,
        );
        w.reset(&s, 0).unwrap();
        let frame = w.render_now();
        let objects = vec![describe(&s.objects[1])];
        let a = ask(&mut planner, &[query("object", "the red block", QueryForm::Object)], &frame, None, &objects);
        let p = only_point(&a).unwrap_or_else(|| panic!("{light}: {}", a.raw));
        assert_eq!(instance_at(&frame, p), id_of(&s, "red_block"), "{light}: {}", a.raw);
        let a = ask(&mut planner, &[query("object", "the red ball", QueryForm::Object)], &frame, None, &objects);
        assert_eq!(instance_at(&frame, only_point(&a).unwrap()), id_of(&s, "red_ball"), "{light}: {}", a.raw);
        let a = ask(&mut planner, &[query("object", "the red plate", QueryForm::Object)], &frame, None, &objects);
        assert_eq!(instance_at(&frame, only_point(&a).unwrap()), id_of(&s, "red_plate"), "{light}: {}", a.raw);
    }
}

#[test]
fn a_block_in_a_bowl_of_its_colour_is_a_segment_of_its_own() {
    let mut w = world();
    let mut planner = VisionPlanner::new();
    for (light, appearance) in lightings() {
        let s = scene(many_objects(), appearance);
        w.reset(&s, 0).unwrap();
        // The sorting task after its first steps: red and green blocks in their bowls.
        let moves = vec![
            ObjectMove { id: "red_block".into(), position_m: [0.67, -0.27], yaw_rad: 0.2 },
            ObjectMove { id: "green_block".into(), position_m: [0.70, 0.0], yaw_rad: -0.5 },
        ];
        w.apply_event(&SimEvent::MoveObjects { moves }).unwrap();
        let t = w.objects();
        assert_eq!(t.iter().find(|o| o.id == "red_block").unwrap().resting_on.as_deref(), Some("red_bowl"));
        let frame = w.render_now();
        let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
        for (text, id) in [
            ("the red bowl", "red_bowl"),
            ("the red block", "red_block"),
            ("the red cylinder", "red_cylinder"),
            ("the green bowl", "green_bowl"),
            ("the green block", "green_block"),
        ] {
            let a = ask(&mut planner, &[query("object", text, QueryForm::Object)], &frame, None, &objects);
            let p = only_point(&a).unwrap_or_else(|| panic!("{light}: {text}: {}", a.raw));
            assert_eq!(instance_at(&frame, p), id_of(&s, id), "{light}: {text}: {}", a.raw);
        }
    }
}

fn blocks_and_cups() -> Vec<ObjectSpec> {
    use ObjectKind::*;
    let block = [0.04, 0.04, 0.04];
    let cup = [0.07, 0.07, 0.07];
    vec![
        obj("red_block", Block, "red", block, [0.48, -0.18], 0.2),
        obj("green_block", Block, "green", block, [0.56, 0.02], -0.3),
        obj("blue_block", Block, "blue", block, [0.47, 0.2], 0.5),
        obj("cup_a", Cup, "white", cup, [0.3, -0.3], 0.0),
        obj("cup_b", Cup, "white", cup, [0.3, 0.0], 0.0),
        obj("cup_c", Cup, "white", cup, [0.3, 0.3], 0.0),
    ]
}

#[test]
fn the_memory_query_picks_the_cup_that_covers_the_block() {
    let mut w = world();
    for (light, appearance) in lightings() {
        let s = scene(blocks_and_cups(), appearance);
        w.reset(&s, 0).unwrap();
        let start = w.render_now();
        let cover = |cup: &str, block: &str| Cover { cup: cup.into(), block: block.into() };
        w.apply_event(&SimEvent::CoverBlocks {
            covers: vec![cover("cup_c", "red_block"), cover("cup_a", "green_block"), cover("cup_b", "blue_block")],
            shuffle_blocks: false,
            seed: 0,
        })
        .unwrap();
        let now = w.render_now();
        let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
        let mut planner = VisionPlanner::new();
        for (colour, cup) in [("red", "cup_c"), ("green", "cup_a"), ("blue", "cup_b")] {
            let text = format!("the cup that now covers the {colour} block");
            let q = [query("object", &text, QueryForm::CoveringCup)];
            let a = ask(&mut planner, &q, &now, Some(&start), &objects);
            let p = only_point(&a).unwrap_or_else(|| panic!("{light}: {text}: {}", a.raw));
            assert_eq!(instance_at(&now, p), id_of(&s, cup), "{light}: {text}: {}", a.raw);
            // Without the start frame there is nothing to remember the block by.
            let a = ask(&mut planner, &q, &now, None, &objects);
            assert!(only_point(&a).is_none(), "{}", a.raw);
        }
    }
}

/// The base-frame point under a pixel of a frame (from its depth).
fn back_project(frame: &Frame, p: PixelPoint) -> Point3<f64> {
    let (c, r) = p.pixel(frame.rgb.width_px, frame.rgb.height_px).unwrap();
    let d = f64::from(frame.depth.get(c, r));
    frame.camera().backproject_base(p, d)
}

#[test]
fn the_start_position_is_where_the_object_was() {
    use ObjectKind::*;
    let mut w = world();
    for (light, appearance) in lightings() {
        let s = scene(
            vec![
                obj("red_block", Block, "red", [0.04, 0.04, 0.04], [0.45, -0.12], 0.3),
                obj("blue_cylinder", Cylinder, "blue", [0.04, 0.04, 0.05], [0.52, 0.15], 0.0),
                obj("green_plate", Plate, "green", [0.12, 0.12, 0.012], [0.6, -0.02], 0.0),
            ],
            appearance,
        );
        w.reset(&s, 0).unwrap();
        let start = w.render_now();
        let moves = vec![
            ObjectMove { id: "red_block".into(), position_m: [0.36, 0.25], yaw_rad: -0.4 },
            ObjectMove { id: "blue_cylinder".into(), position_m: [0.4, -0.3], yaw_rad: 0.0 },
        ];
        w.apply_event(&SimEvent::MoveObjects { moves }).unwrap();
        let now = w.render_now();
        let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
        let mut planner = VisionPlanner::new();
        for (text, id, was) in [
            ("where the red block was at the start", "red_block", [0.45, -0.12]),
            ("where the blue cylinder was at the start", "blue_cylinder", [0.52, 0.15]),
        ] {
            let a = ask(
                &mut planner,
                &[query("destination", text, QueryForm::StartPosition)],
                &now,
                Some(&start),
                &objects,
            );
            let p = only_point(&a).unwrap_or_else(|| panic!("{light}: {text}: {}", a.raw));
            let b = back_project(&now, p);
            let off = (b.x - was[0]).hypot(b.y - was[1]);
            assert!(off < 0.02, "{light}: {text}: {off:.3} m off ({b:?}): {}", a.raw);
            assert!(b.z.abs() < 0.003, "the table is bare there now: {b:?}");
            // And the object itself, where it is now.
            let obj_text = text.replace("where ", "").replace(" was at the start", "");
            let a = ask(&mut planner, &[query("object", &obj_text, QueryForm::Object)], &now, Some(&start), &objects);
            assert_eq!(instance_at(&now, only_point(&a).unwrap()), id_of(&s, id), "{light}: {}", a.raw);
        }
    }
}

fn clear_scene(appearance: Appearance) -> SceneSpec {
    use ObjectKind::*;
    scene(
        vec![
            obj("bin", Bin, "gray", [0.22, 0.18, 0.12], [0.45, -0.25], 0.0),
            obj("yellow_block", Block, "yellow", [0.04, 0.04, 0.04], [0.42, 0.08], 0.3),
            obj("orange_cylinder", Cylinder, "orange", [0.04, 0.04, 0.05], [0.58, 0.2], 0.0),
            obj("purple_block", Block, "purple", [0.045, 0.045, 0.04], [0.36, 0.28], -0.3),
            // Distractors: not described, not candidates.
            obj("red_block", Block, "red", [0.04, 0.04, 0.045], [0.62, -0.02], 0.2),
            obj("yellow_ball", Ball, "yellow", [0.045, 0.045, 0.045], [0.55, 0.34], 0.0),
        ],
        appearance,
    )
}

#[test]
fn any_remaining_skips_what_is_in_the_bin_and_says_none_at_the_end() {
    let mut w = world();
    let candidates: Vec<String> = ["yellow_block", "orange_cylinder", "purple_block"].map(String::from).to_vec();
    let q = TargetQuery {
        candidates: candidates.clone(),
        ..query("object", "an object on the table that is not in the bin", QueryForm::AnyRemaining)
    };
    for (light, appearance) in lightings() {
        let s = clear_scene(appearance);
        w.reset(&s, 0).unwrap();
        let objects: Vec<ObjectDescription> = s.objects[..4].iter().map(describe).collect();
        let mut planner = VisionPlanner::new();
        let mut left: Vec<String> = candidates.clone();
        let bin_spots = [[0.40, -0.29], [0.49, -0.29], [0.45, -0.21]];
        for (k, spot) in bin_spots.iter().enumerate() {
            let frame = w.render_now();
            let a = ask(&mut planner, std::slice::from_ref(&q), &frame, None, &objects);
            let p = only_point(&a).unwrap_or_else(|| panic!("{light}: round {k}: {}", a.raw));
            let got = instance_at(&frame, p);
            let id = left.iter().position(|c| id_of(&s, c) == got).unwrap_or_else(|| {
                panic!("{light}: round {k}: pointed at instance {got}, not one of {left:?}: {}", a.raw)
            });
            let picked = left.remove(id);
            let mv = ObjectMove { id: picked.clone(), position_m: *spot, yaw_rad: 0.0 };
            w.apply_event(&SimEvent::MoveObjects { moves: vec![mv] }).unwrap();
            let t = w.objects();
            assert_eq!(t.iter().find(|o| o.id == picked).unwrap().resting_on.as_deref(), Some("bin"));
        }
        let frame = w.render_now();
        let a = ask(&mut planner, std::slice::from_ref(&q), &frame, None, &objects);
        assert!(only_point(&a).is_none(), "{light}: all in the bin: {}", a.raw);
    }
}

#[test]
fn free_spots_are_bare_table_near_the_asked_place() {
    let mut w = world();
    let s = scene(blocks_and_cups(), Appearance::default());
    w.reset(&s, 0).unwrap();
    let frame = w.render_now();
    let mut planner = VisionPlanner::new();
    let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
    // A bare spot stays where it is.
    let q = TargetQuery { position_m: Some([0.42, 0.0]), ..query("destination", "the free spot", QueryForm::FreeSpot) };
    let a = ask(&mut planner, std::slice::from_ref(&q), &frame, None, &objects);
    let p = only_point(&a).unwrap();
    let b = back_project(&frame, p);
    assert!((b.x - 0.42).abs() < 0.005 && b.y.abs() < 0.005, "{b:?}: {}", a.raw);
    // Where cup_b stands, the spot moves off it onto bare table.
    let q = TargetQuery { position_m: Some([0.3, 0.0]), ..q };
    let a = ask(&mut planner, std::slice::from_ref(&q), &frame, None, &objects);
    let p = only_point(&a).unwrap();
    assert_eq!(instance_at(&frame, p), gam_core::wire::instance_ids::TABLE, "{}", a.raw);
    let b = back_project(&frame, p);
    assert!((b.x - 0.3).hypot(b.y) > 0.035 + 0.04, "{b:?}: {}", a.raw);
    assert!((b.x - 0.3).hypot(b.y) < 0.15, "{b:?}: {}", a.raw);
    let q = TargetQuery { position_m: None, ..q };
    assert!(only_point(&ask(&mut planner, &[q], &frame, None, &objects)).is_none());
}

#[test]
fn answers_are_deterministic_and_ignore_instance_ids() {
    let mut w = world();
    let s = scene(many_objects(), Appearance::default());
    w.reset(&s, 0).unwrap();
    let frame = w.render_now();
    let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
    let qs = [
        query("object", "the red cylinder", QueryForm::Object),
        query("destination", "the red bowl", QueryForm::Object),
    ];
    let mut planner = VisionPlanner::new();
    let a = ask(&mut planner, &qs, &frame, None, &objects);
    let b = ask(&mut planner, &qs, &frame, None, &objects);
    assert_eq!(a, b);
    let mut blind = frame.clone();
    blind.instance = None;
    assert_eq!(ask(&mut VisionPlanner::new(), &qs, &blind, None, &objects), a);
    assert!(a.raw.contains("object: \"the red cylinder\" -> red cylinder"), "{}", a.raw);
}

#[test]
fn frames_without_depth_answer_none_and_bad_frames_are_errors() {
    let mut w = world();
    let s = scene(many_objects(), Appearance::default());
    w.reset(&s, 0).unwrap();
    let mut frame = w.render_now();
    frame.depth.data.fill(f32::NAN);
    let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
    let qs = [
        query("object", "the red block", QueryForm::Object),
        query("object", "the cup that now covers the red block", QueryForm::CoveringCup),
        TargetQuery { position_m: Some([0.4, 0.0]), ..query("destination", "a free spot", QueryForm::FreeSpot) },
    ];
    let a = ask(&mut VisionPlanner::new(), &qs, &frame, Some(&frame), &objects);
    assert!(a.selections.iter().all(|s| s.none), "{}", a.raw);
    frame.depth.data.truncate(10);
    let request = SelectRequest {
        step: "t",
        instruction: "",
        queries: &qs,
        frame: &frame,
        context: Vec::new(),
        objects: &objects,
    };
    let err = VisionPlanner::new().select_now(&request).unwrap_err();
    assert!(err.to_string().contains("do not match"), "{err}");
}

#[test]
fn segments_are_one_per_object_with_their_kinds() {
    let mut w = world();
    let s = scene(many_objects(), Appearance::default());
    w.reset(&s, 0).unwrap();
    let frame = w.render_now();
    let seg = segment(&frame, &SegmentConfig::default());
    assert!(seg.table_z_m.abs() < 0.002, "{}", seg.table_z_m);
    let inst = frame.instance.as_ref().unwrap();
    for (k, o) in s.objects.iter().enumerate() {
        let id = 10 + k as u16;
        let labels: std::collections::BTreeSet<u32> =
            inst.data.iter().zip(&seg.labels).filter(|(i, l)| **i == id && **l > 0).map(|(_, l)| *l).collect();
        assert_eq!(labels.len(), 1, "{}: segments {labels:?}", o.id);
        let sg = &seg.segments[*labels.first().unwrap() as usize - 1];
        let want = if o.kind == ObjectKind::Cup { ObjectKind::Cylinder } else { o.kind };
        assert_eq!(sg.shape.best_kind().0, want, "{}: {:?}", o.id, sg.shape);
        let c = sg.shape.footprint.centre_m;
        assert!((c[0] - o.position_m[0]).hypot(c[1] - o.position_m[1]) < 0.01, "{}: centre {c:?}", o.id);
    }
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.next()
    }
}

fn ood_surface(rng: &mut Rng, near: &[[u8; 3]]) -> Surface {
    let base = [rng.range(60.0, 230.0) as u8, rng.range(60.0, 230.0) as u8, rng.range(60.0, 230.0) as u8];
    let a = if rng.next() < 0.4 {
        let c = near[(rng.next() * near.len() as f64) as usize % near.len()];
        c.map(|v| (f64::from(v) + rng.range(-25.0, 25.0)).clamp(0.0, 255.0) as u8)
    } else {
        base
    };
    let b = a.map(|v| (f64::from(v) + rng.range(-70.0, 70.0)).clamp(0.0, 255.0) as u8);
    match (rng.next() * 3.0) as u32 {
        0 => Surface::Checker { rgb_a: a, rgb_b: b, cell_m: rng.range(0.03, 0.12) },
        1 => Surface::Stripes {
            rgb_a: a,
            rgb_b: b,
            period_m: rng.range(0.03, 0.15),
            angle_rad: rng.range(0.0, std::f64::consts::PI),
        },
        _ => Surface::Noise { rgb_a: a, rgb_b: b, scale_m: rng.range(0.03, 0.2), seed: (rng.next() * 1e9) as u64 },
    }
}

/// Colour distances of segments under ID and OOD-like light (the measurement behind the
/// thresholds in `select`): for each name, the distances of hue-shifted objects of that
/// colour to their own name, and of exact palette objects of every other colour to it.
#[test]
#[ignore]
fn measure_colour_distances() {
    let names: Vec<&str> = gam_core::color::PALETTE.iter().map(|p| p.0).collect();
    let config = SegmentConfig::default();
    let mut rng = Rng(0x9e3779b97f4a7c15);
    let mut w = World::new(WorldConfig::panda().unwrap());
    let mut own: Vec<Vec<f32>> = vec![Vec::new(); names.len()];
    // others[b]: distances to name b of exact objects of other colours, with margins
    // (d(b) - d(nearest)).
    let mut others: Vec<Vec<(f32, f32, usize)>> = vec![Vec::new(); names.len()];
    let mut own_margin: Vec<Vec<f32>> = vec![Vec::new(); names.len()];
    for trial in 0..160 {
        let ood = trial % 4 != 0;
        let shifted = trial % 2 == 1;
        let mut objects = Vec::new();
        for (k, (name, rgb)) in gam_core::color::PALETTE.iter().enumerate() {
            let mut rgb = *rgb;
            if ood && shifted {
                let (h, s, v) = rgb_to_hsv(rgb);
                if s > 0.25 {
                    rgb = hsv_to_rgb(h + rng.range(-12.0, 12.0), s, (v * rng.range(0.85, 1.1)).min(1.0));
                }
            }
            let (x, y) = (0.38 + 0.12 * (k / 4) as f64, -0.3 + 0.2 * (k % 4) as f64);
            let kind = if k % 2 == 0 { ObjectKind::Block } else { ObjectKind::Cylinder };
            objects.push(ObjectSpec {
                id: name.to_string(),
                kind,
                color_rgb: rgb,
                size_m: [0.045, 0.045, 0.045],
                position_m: [x, y],
                yaw_rad: rng.range(-0.6, 0.6),
                mass_kg: None,
                friction: None,
            });
        }
        let mut appearance = Appearance::default();
        if ood {
            let near: Vec<[u8; 3]> = objects.iter().map(|o| o.color_rgb).collect();
            appearance.table = ood_surface(&mut rng, &near);
            appearance.background = ood_surface(&mut rng, &near);
            appearance.light_intensity = rng.range(0.4, 1.1);
            appearance.ambient = rng.range(0.3, 0.6);
            appearance.light_rgb = kelvin_rgb(rng.range(3000.0, 7500.0));
            appearance.light_direction_base = [rng.range(-0.8, 0.8), rng.range(-0.8, 0.8), -1.0];
        }
        w.reset(&SceneSpec { objects, appearance, robot_q_rad: None, camera: None }, 0).unwrap();
        let f = w.render_now();
        let seg = segment(&f, &config);
        let inst = f.instance.as_ref().unwrap();
        for (k, _) in names.iter().enumerate() {
            let id = 10 + k as u16;
            let mut counts = std::collections::BTreeMap::new();
            for (i, &l) in seg.labels.iter().enumerate() {
                if inst.data[i] == id && l > 0 {
                    *counts.entry(l).or_insert(0usize) += 1;
                }
            }
            let Some((&l, _)) = counts.iter().max_by_key(|(_, &c)| c) else {
                eprintln!("trial {trial}: {} not segmented", names[k]);
                continue;
            };
            let s = &seg.segments[l as usize - 1];
            let d: Vec<f32> = names.iter().map(|n| super::colour::distance_to(&s.colour, n).unwrap()).collect();
            let nearest_other =
                |j: usize| d.iter().enumerate().filter(|(i, _)| *i != j).map(|(_, v)| *v).fold(f32::INFINITY, f32::min);
            if !shifted || !ood {
                for j in 0..names.len() {
                    if j != k {
                        others[j].push((d[j], d[j] - nearest_other(j), k));
                    }
                }
            }
            if d[k] > 20.0 && (shifted || !ood) {
                let rawmed = {
                    let mut v: Vec<[u8; 3]> = (0..seg.labels.len())
                        .filter(|&i| seg.labels[i] == l)
                        .map(|i| [f.rgb.data[3 * i], f.rgb.data[3 * i + 1], f.rgb.data[3 * i + 2]])
                        .collect();
                    v.sort();
                    v[v.len() / 2]
                };
                eprintln!(
                    "  OUTLIER trial {trial} {}: d {:.1} nearest {:?} lab {:?} area {} inst {:?} raw~{:?} wb {:?}",
                    names[k],
                    d[k],
                    super::colour::nearest(&s.colour),
                    s.colour.lab,
                    s.area_px,
                    counts,
                    rawmed,
                    seg.white_balance.gain
                );
            }
            if shifted || !ood {
                own[k].push(d[k]);
                own_margin[k].push(d[k] - nearest_other(k));
            }
        }
    }
    let pct = |v: &mut Vec<f32>, q: f64| {
        v.sort_by(f32::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    };
    for (k, n) in names.iter().enumerate() {
        let mut o = own[k].clone();
        let mut om = own_margin[k].clone();
        let mut x: Vec<f32> = others[k].iter().map(|t| t.0).collect();
        let worst = others[k].iter().min_by(|a, b| a.0.total_cmp(&b.0)).unwrap();
        // Other-colour objects that would pass a threshold T with margin M.
        eprintln!("{n:>7}: own p50 {:5.1} p95 {:5.1} max {:5.1} | own margin max {:5.1} | others min {:5.1} ({} margin {:.1}) p5 {:5.1}",
            pct(&mut o, 0.5), pct(&mut o, 0.95), pct(&mut o, 1.0), pct(&mut om, 1.0), pct(&mut x, 0.0), names[worst.2], worst.1, pct(&mut x, 0.05));
        // Accepted: within T, and within M of the nearest other name or within R times it.
        for (t, m, r) in [(45.0f32, 4.0f32, 1.0f32), (45.0, 4.0, 1.3), (45.0, 4.0, 1.4), (45.0, 4.0, 1.5)] {
            let pass = |d: f32, mg: f32| d <= t && (mg <= m || d <= r * (d - mg));
            let miss = own[k].iter().zip(&own_margin[k]).filter(|(d, mg)| !pass(**d, **mg)).count();
            let fa = others[k].iter().filter(|(d, mg, _)| pass(*d, *mg)).count();
            eprint!("   T {t} M {m} R {r}: misses {miss}/{} false {fa}/{}", own[k].len(), others[k].len());
        }
        eprintln!();
    }
}

/// Median time of a selection (two queries, one of them a memory query against a cached
/// start frame) and of a segmentation alone, 640 x 480, one thread. Run with
/// `cargo test -p gam-planners --release --lib bench_vision -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_vision_selection() {
    let mut w = world();
    let s = scene(many_objects(), Appearance::default());
    w.reset(&s, 0).unwrap();
    let frame = w.render_now();
    let objects: Vec<ObjectDescription> = s.objects.iter().map(describe).collect();
    let qs = [
        query("object", "the red cylinder", QueryForm::Object),
        query("destination", "where the red block was at the start", QueryForm::StartPosition),
    ];
    let mut planner = VisionPlanner::new();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let mut seg_ms = Vec::new();
    for _ in 0..31 {
        let t = std::time::Instant::now();
        let seg = segment(&frame, &SegmentConfig::default());
        seg_ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert!(seg.segments.len() >= 12);
    }
    let mut sel_ms = Vec::new();
    for _ in 0..31 {
        let t = std::time::Instant::now();
        let a = ask(&mut planner, &qs, &frame, Some(&frame), &objects);
        sel_ms.push(t.elapsed().as_secs_f64() * 1e3);
        assert!(a.selections.iter().all(|s| !s.none));
    }
    eprintln!(
        "vision planner, 640x480, {} segments: segmentation median {:.2} ms, selection median {:.2} ms",
        12,
        median(seg_ms),
        median(sel_ms)
    );
}

/// A scenario object as the task files declare it.
struct Decl {
    id: &'static str,
    kind: ObjectKind,
    colour: &'static str,
    size_m: [f64; 3],
    vary: bool,
    at: Option<[f64; 2]>,
}

fn decl(id: &'static str, kind: ObjectKind, colour: &'static str, size_m: [f64; 3]) -> Decl {
    Decl { id, kind, colour, size_m, vary: true, at: None }
}

/// The four tasks' objects and layouts (scenarios/tasks/*.toml).
fn task(name: &str) -> (Vec<Decl>, [f64; 2], [f64; 2], f64) {
    use ObjectKind::*;
    let block = [0.04, 0.04, 0.04];
    let cyl = [0.04, 0.04, 0.05];
    let bowl = [0.15, 0.15, 0.06];
    let cup = [0.07, 0.07, 0.07];
    match name {
        "sort" => (
            vec![
                decl("red_bowl", Bowl, "red", bowl),
                decl("green_bowl", Bowl, "green", bowl),
                decl("blue_bowl", Bowl, "blue", bowl),
                decl("red_block", Block, "red", block),
                decl("green_block", Block, "green", block),
                decl("blue_block", Block, "blue", block),
                decl("red_cylinder", Cylinder, "red", cyl),
            ],
            [0.34, 0.66],
            [-0.34, 0.34],
            0.03,
        ),
        "clear" => (
            vec![
                Decl { vary: false, ..decl("bin", Bin, "gray", [0.22, 0.18, 0.12]) },
                decl("yellow_block", Block, "yellow", block),
                decl("orange_cylinder", Cylinder, "orange", cyl),
                decl("purple_block", Block, "purple", [0.045, 0.045, 0.04]),
            ],
            [0.34, 0.66],
            [-0.34, 0.34],
            0.04,
        ),
        "restore" => (
            vec![
                decl("red_block", Block, "red", block),
                decl("blue_cylinder", Cylinder, "blue", cyl),
                Decl { vary: false, ..decl("green_plate", Plate, "green", [0.12, 0.12, 0.012]) },
            ],
            [0.34, 0.64],
            [-0.32, 0.32],
            0.06,
        ),
        _ => (
            vec![
                Decl { vary: false, ..decl("red_block", Block, "red", block) },
                Decl { vary: false, ..decl("green_block", Block, "green", block) },
                Decl { vary: false, ..decl("blue_block", Block, "blue", block) },
                Decl { at: Some([0.3, -0.3]), ..decl("cup_a", Cup, "white", cup) },
                Decl { at: Some([0.3, 0.0]), ..decl("cup_b", Cup, "white", cup) },
                Decl { at: Some([0.3, 0.3]), ..decl("cup_c", Cup, "white", cup) },
            ],
            [0.42, 0.66],
            [-0.32, 0.32],
            0.05,
        ),
    }
}

fn footprint_radius(kind: ObjectKind, s: &[f64; 3]) -> f64 {
    match kind {
        ObjectKind::Block | ObjectKind::Bin => 0.5 * s[0].hypot(s[1]),
        _ => 0.5 * s[0],
    }
}

/// A trial drawn like scenarios/src/variants.rs does (same rules, another generator).
fn draw(rng: &mut Rng, name: &str, ood: bool) -> (SceneSpec, Vec<ObjectDescription>) {
    use ObjectKind::*;
    let (decls, lx, ly, spacing) = task(name);
    'attempt: loop {
        let mut placed: Vec<([f64; 2], f64)> = Vec::new();
        let mut objects = Vec::new();
        let mut descs = Vec::new();
        let place = |rng: &mut Rng, placed: &mut Vec<([f64; 2], f64)>, r: f64| -> Option<[f64; 2]> {
            for _ in 0..300 {
                let p = [rng.range(lx[0] + r, lx[1] - r), rng.range(ly[0] + r, ly[1] - r)];
                if placed.iter().all(|(q, qr)| (p[0] - q[0]).hypot(p[1] - q[1]) >= qr + r + spacing) {
                    placed.push((p, r));
                    return Some(p);
                }
            }
            None
        };
        let mut order: Vec<usize> = (0..decls.len()).collect();
        order.sort_by_key(|&i| decls[i].at.is_none());
        let mut specs: Vec<Option<ObjectSpec>> = vec![None; decls.len()];
        for i in order {
            let d = &decls[i];
            let (mut kind, mut size) = (d.kind, d.size_m);
            if ood && d.vary && matches!(d.kind, Block | Cylinder) {
                kind = if rng.next() < 0.5 { Block } else { Cylinder };
                let sc = rng.range(0.85, 1.15);
                let w = (size[0] * sc).min(0.06);
                size = [w, if kind == Block { (size[1] * sc).min(0.06) } else { w }, size[2] * rng.range(0.85, 1.2)];
            } else if ood && d.vary && d.kind == Bowl {
                let sc = rng.range(0.9, 1.1);
                size = [size[0] * sc, size[1] * sc, size[2] * rng.range(0.85, 1.15)];
            }
            let mut rgb = color_rgb(d.colour).unwrap();
            if ood {
                let (h, s, v) = rgb_to_hsv(rgb);
                if s > 0.25 {
                    rgb = hsv_to_rgb(h + rng.range(-12.0, 12.0), s, (v * rng.range(0.85, 1.1)).min(1.0));
                }
            }
            let r = footprint_radius(kind, &size);
            let xy = match d.at {
                Some(p) => {
                    placed.push((p, r));
                    p
                }
                None => match place(rng, &mut placed, r) {
                    Some(p) => p,
                    None => continue 'attempt,
                },
            };
            let yaw = if kind == Block { rng.range(-0.6, 0.6) } else { 0.0 };
            specs[i] = Some(ObjectSpec {
                id: d.id.into(),
                kind,
                color_rgb: rgb,
                size_m: size,
                position_m: xy,
                yaw_rad: yaw,
                mass_kg: None,
                friction: None,
            });
            descs.push((i, ObjectDescription { id: d.id.into(), kind, color: d.colour.into(), size_m: size }));
        }
        descs.sort_by_key(|(i, _)| *i);
        objects.extend(specs.into_iter().flatten());
        let mut appearance = Appearance::default();
        if ood {
            let used: Vec<&str> = decls.iter().map(|d| d.colour).collect();
            let n = 1 + (rng.next() * 3.0) as usize;
            for k in 0..n {
                let (kind, colour) = if k % 2 == 0 {
                    (
                        if rng.next() < 0.5 { Ball } else { Plate },
                        used[(rng.next() * used.len() as f64) as usize % used.len()],
                    )
                } else {
                    let free: Vec<&str> =
                        gam_core::color::PALETTE.iter().map(|p| p.0).filter(|c| !used.contains(c)).collect();
                    (
                        if rng.next() < 0.5 { Block } else { Cylinder },
                        free[(rng.next() * free.len() as f64) as usize % free.len()],
                    )
                };
                let size = match kind {
                    Plate => [0.09, 0.09, 0.012],
                    Ball => [0.045, 0.045, 0.045],
                    _ => [0.04, 0.04, 0.045],
                };
                let Some(xy) = place(rng, &mut placed, footprint_radius(kind, &size)) else { break };
                objects.push(ObjectSpec {
                    id: format!("distractor_{k}"),
                    kind,
                    color_rgb: color_rgb(colour).unwrap(),
                    size_m: size,
                    position_m: xy,
                    yaw_rad: rng.range(-0.6, 0.6),
                    mass_kg: None,
                    friction: None,
                });
            }
            let near: Vec<[u8; 3]> = objects.iter().map(|o| o.color_rgb).collect();
            appearance.table = ood_surface(rng, &near);
            appearance.background = ood_surface(rng, &near);
            appearance.light_intensity = rng.range(0.4, 1.1);
            appearance.ambient = rng.range(0.3, 0.6);
            appearance.light_rgb = kelvin_rgb(rng.range(3000.0, 7500.0));
            appearance.light_direction_base = [rng.range(-0.8, 0.8), rng.range(-0.8, 0.8), -1.0];
        }
        return (scene(objects, appearance), descs.into_iter().map(|(_, d)| d).collect());
    }
}

/// Fill, top cover, interior, height and the kind the cues say, of one segment.
type ShapeStat = (f64, f64, f64, f64, ObjectKind);

/// Prints a frame's segments with the instances they cover (diagnostics).
fn print_segments(frame: &Frame) {
    let seg = segment(frame, &SegmentConfig::default());
    let inst = frame.instance.as_ref().unwrap();
    eprintln!("     table {:.4} m, white balance {:?}", seg.table_z_m, seg.white_balance.gain);
    for sg in &seg.segments {
        let mut counts = std::collections::BTreeMap::new();
        for (i, &l) in seg.labels.iter().enumerate() {
            if l as usize == sg.index + 1 {
                *counts.entry(inst.data[i]).or_insert(0usize) += 1;
            }
        }
        let ((n1, d1), (n2, d2)) = super::colour::nearest(&sg.colour);
        let sh = &sg.shape;
        eprintln!(
            "     #{} {}px inst {counts:?} {n1} {d1:.1} / {n2} {d2:.1}; {:.3}x{:.3}x{:.3} fill {:.2} top {:.2} interior {:.2} -> {:?}",
            sg.index, sg.area_px, sh.footprint.length_m, sh.footprint.width_m, sh.height_m, sh.fill, sh.top_cover, sh.interior_high, sh.best_kind()
        );
    }
}

/// Success rates of the vision planner's answers on trials drawn like the scenarios' ID
/// and OOD trials (checked against the frames' instance images and the world's poses).
/// Run with `cargo test -p gam-planners --release --lib sweep -- --ignored --nocapture`.
#[test]
#[ignore]
fn sweep_scenario_like_trials() {
    let trials: u32 = std::env::var("GAM_SWEEP_TRIALS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let mut w = world();
    let only = std::env::var("GAM_SWEEP_ONLY").ok();
    let mut stats: std::collections::BTreeMap<ObjectKind, Vec<ShapeStat>> = Default::default();
    for name in ["sort", "clear", "restore", "uncover"] {
        if only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        for ood in [false, true] {
            let (mut ok, mut total, mut mismatch, mut mismatch_ok) = (0, 0, 0, 0);
            for trial in 0..trials {
                // One generator per trial, so that a trial can be rerun alone.
                let seed =
                    name.bytes().fold(0x2545f4914f6cdd1du64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b)));
                let mut rng = Rng(seed ^ (u64::from(trial) << 20) ^ u64::from(ood) << 40 | 1);
                let (s, objects) = draw(&mut rng, name, ood);
                w.reset(&s, 0).unwrap();
                let start = w.render_now();
                {
                    let seg = segment(&start, &SegmentConfig::default());
                    let inst = start.instance.as_ref().unwrap();
                    for sg in &seg.segments {
                        let mut counts = std::collections::BTreeMap::new();
                        for (i, &l) in seg.labels.iter().enumerate() {
                            if l as usize == sg.index + 1 {
                                *counts.entry(inst.data[i]).or_insert(0usize) += 1;
                            }
                        }
                        let Some((&iid, _)) = counts.iter().max_by_key(|(_, &c)| c) else { continue };
                        if let Some(o) = s.objects.get((iid as usize).wrapping_sub(10)) {
                            let sh = &sg.shape;
                            stats.entry(o.kind).or_default().push((
                                sh.fill,
                                sh.top_cover,
                                sh.interior_high,
                                sh.height_m,
                                sh.best_kind().0,
                            ));
                            let k = sh.best_kind().0;
                            if k != o.kind && !(o.kind == ObjectKind::Cup && k == ObjectKind::Cylinder) {
                                eprintln!(
                                    "  {name} trial {trial}: {} ({:?}) segment {} classed {k:?}: {}px {sh:?}",
                                    o.id, o.kind, sg.index, sg.area_px
                                );
                            }
                        }
                    }
                }
                let mut planner = VisionPlanner::new();
                let debug = std::env::var("GAM_SWEEP_DEBUG").is_ok();
                let check = |what: &str, good: bool, raw: &str, ok: &mut u32, total: &mut u32| -> bool {
                    *total += 1;
                    if good {
                        *ok += 1;
                    } else {
                        eprintln!("  {name} {} trial {trial}: {what}: {raw}", if ood { "ood" } else { "id" });
                        if std::env::var("GAM_SWEEP_DEBUG").is_ok() {
                            for o in &s.objects {
                                eprintln!(
                                    "     object {} {:?} {:?} at {:?} size {:?}",
                                    o.id, o.kind, o.color_rgb, o.position_m, o.size_m
                                );
                            }
                            eprintln!(
                                "     light {:?} int {:.2} amb {:.2}",
                                s.appearance.light_rgb, s.appearance.light_intensity, s.appearance.ambient
                            );
                        }
                    }
                    !good && debug
                };
                let id = |x: &str| id_of(&s, x);
                match name {
                    "sort" | "restore" => {
                        let asks: &[(&str, &str)] = if name == "sort" {
                            &[
                                ("the red block", "red_block"),
                                ("the green block", "green_block"),
                                ("the blue block", "blue_block"),
                                ("the red cylinder", "red_cylinder"),
                                ("the red bowl", "red_bowl"),
                                ("the green bowl", "green_bowl"),
                                ("the blue bowl", "blue_bowl"),
                            ]
                        } else {
                            &[("the red block", "red_block"), ("the blue cylinder", "blue_cylinder")]
                        };
                        for (text, r) in asks {
                            let d = objects.iter().find(|o| o.id == *r).unwrap();
                            let a =
                                ask(&mut planner, &[query("object", text, QueryForm::Object)], &start, None, &objects);
                            let good = only_point(&a).is_some_and(|p| instance_at(&start, p) == id(r));
                            if !text.ends_with(d.kind.name()) {
                                // The text names the declared kind, the trial drew another.
                                mismatch += 1;
                                mismatch_ok += u32::from(good);
                                continue;
                            }
                            if check(text, good, &a.raw, &mut ok, &mut total) {
                                print_segments(&start);
                            }
                        }
                        if name == "restore" {
                            let was: Vec<(String, [f64; 2])> =
                                s.objects[..2].iter().map(|o| (o.id.clone(), o.position_m)).collect();
                            let moves = was
                                .iter()
                                .enumerate()
                                .map(|(k, (id, p))| ObjectMove {
                                    id: id.clone(),
                                    position_m: [0.36 + 0.25 * (k as f64), if p[1] > 0.0 { -0.25 } else { 0.25 }],
                                    yaw_rad: 0.3,
                                })
                                .collect();
                            if w.apply_event(&SimEvent::MoveObjects { moves }).is_err() {
                                continue;
                            }
                            let now = w.render_now();
                            for (oid, p) in &was {
                                let d = objects.iter().find(|o| &o.id == oid).unwrap();
                                let text = format!("where the {} was at the start", oid.replace('_', " "));
                                let a = ask(
                                    &mut planner,
                                    &[query("destination", &text, QueryForm::StartPosition)],
                                    &now,
                                    Some(&start),
                                    &objects,
                                );
                                let good = only_point(&a).is_some_and(|px| {
                                    let b = back_project(&now, px);
                                    (b.x - p[0]).hypot(b.y - p[1]) < 0.02
                                });
                                if !oid.ends_with(d.kind.name()) {
                                    mismatch += 1;
                                    mismatch_ok += u32::from(good);
                                    continue;
                                }
                                if check(&text, good, &a.raw, &mut ok, &mut total) {
                                    print_segments(&start);
                                    print_segments(&now);
                                }
                            }
                        }
                    }
                    "clear" => {
                        let cands: Vec<String> =
                            ["yellow_block", "orange_cylinder", "purple_block"].map(String::from).to_vec();
                        let q = TargetQuery {
                            candidates: cands.clone(),
                            ..query("object", "an object on the table that is not in the bin", QueryForm::AnyRemaining)
                        };
                        let a = ask(
                            &mut planner,
                            &[query("destination", "the bin", QueryForm::Object)],
                            &start,
                            None,
                            &objects,
                        );
                        if check(
                            "the bin",
                            only_point(&a).is_some_and(|p| instance_at(&start, p) == id("bin")),
                            &a.raw,
                            &mut ok,
                            &mut total,
                        ) {
                            print_segments(&start);
                        }
                        let bin = s.objects.iter().find(|o| o.id == "bin").unwrap().position_m;
                        let spots =
                            [[bin[0] - 0.05, bin[1] - 0.04], [bin[0] + 0.05, bin[1] - 0.04], [bin[0], bin[1] + 0.045]];
                        let mut left = cands.clone();
                        for (k, spot) in spots.iter().enumerate() {
                            let frame = w.render_now();
                            let a = ask(&mut planner, std::slice::from_ref(&q), &frame, None, &objects);
                            let got = only_point(&a).map(|p| instance_at(&frame, p));
                            let pos = left.iter().position(|c| Some(id(c)) == got);
                            if check(&format!("remaining {k}"), pos.is_some(), &a.raw, &mut ok, &mut total) {
                                print_segments(&frame);
                            }
                            let picked = match pos {
                                Some(i) => left.remove(i),
                                None => left.remove(0),
                            };
                            let mv = ObjectMove { id: picked, position_m: *spot, yaw_rad: 0.0 };
                            w.apply_event(&SimEvent::MoveObjects { moves: vec![mv] }).unwrap();
                        }
                        let frame = w.render_now();
                        let a = ask(&mut planner, std::slice::from_ref(&q), &frame, None, &objects);
                        if check("none left", only_point(&a).is_none(), &a.raw, &mut ok, &mut total) {
                            print_segments(&frame);
                        }
                    }
                    _ => {
                        let cover = |cup: &str, block: &str| Cover { cup: cup.into(), block: block.into() };
                        w.apply_event(&SimEvent::CoverBlocks {
                            covers: vec![
                                cover("cup_a", "red_block"),
                                cover("cup_b", "green_block"),
                                cover("cup_c", "blue_block"),
                            ],
                            shuffle_blocks: false,
                            seed: 0,
                        })
                        .unwrap();
                        let now = w.render_now();
                        for (colour, cup) in [("red", "cup_a"), ("green", "cup_b"), ("blue", "cup_c")] {
                            let text = format!("the cup that now covers the {colour} block");
                            let a = ask(
                                &mut planner,
                                &[query("object", &text, QueryForm::CoveringCup)],
                                &now,
                                Some(&start),
                                &objects,
                            );
                            if check(
                                &text,
                                only_point(&a).is_some_and(|p| instance_at(&now, p) == id(cup)),
                                &a.raw,
                                &mut ok,
                                &mut total,
                            ) {
                                print_segments(&start);
                                print_segments(&now);
                            }
                        }
                    }
                }
            }
            eprintln!("== {name} {}: {ok}/{total} answers right; where the text names a kind the trial did not draw: {mismatch_ok}/{mismatch}", if ood { "OOD" } else { "ID" });
        }
    }
    for (kind, v) in &stats {
        let col = |f: &dyn Fn(&ShapeStat) -> f64| {
            let mut x: Vec<f64> = v.iter().map(f).collect();
            x.sort_by(f64::total_cmp);
            format!("{:.2}/{:.2}/{:.2}", x[0], x[x.len() / 2], x[x.len() - 1])
        };
        let wrong =
            v.iter().filter(|t| t.4 != *kind && !(*kind == ObjectKind::Cup && t.4 == ObjectKind::Cylinder)).count();
        eprintln!(
            "{kind:?} ({} segments, {wrong} classed otherwise): fill {} top {} interior {} height {} (min/median/max)",
            v.len(),
            col(&|t| t.0),
            col(&|t| t.1),
            col(&|t| t.2),
            col(&|t| t.3)
        );
    }
}
