//! Golden bytes shared with the Python peer (`python/tests/golden/`, see its README.md):
//!
//! - the `rust_*` files are what this codec writes: with `GAM_WRITE_GOLDEN=1` this test
//!   writes them, otherwise it checks that the encoder still produces exactly their bytes
//!   (the Python tests decode them and check every value);
//! - the `python_*` files are what the Python codec writes: this test decodes them and
//!   checks every value, and that encoding those values here gives the same bytes.
//!
//! Only gam-core's public API is used. The values are built from the small formulas in
//! the golden README, written out the same way in `python/tests/golden_values.py`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
use std::path::PathBuf;

use gam_core::codec::{self, PROTOCOL_VERSION};
use gam_core::planner_wire::{
    self, ContextFrameHeader, ObjectDescription, PlannerSelectRequest, QueryForm, TargetQuery,
};
use gam_core::wire::{
    ActionTarget, Appearance, ExecuteRequest, Frame, FrameHeader, ObjectKind, ObjectSpec, Predicate, ResetRequest,
    SceneSpec, Surface, TruthRequest,
};
use gam_core::{CameraModel, DepthImage, InstanceImage, Intrinsics, Pose, Rgb8Image};

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/tests/golden")
}

fn writing() -> bool {
    std::env::var("GAM_WRITE_GOLDEN").is_ok_and(|v| v == "1")
}

fn read(name: &str) -> Vec<u8> {
    let path = golden_dir().join(name);
    match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) => panic!("reading {}: {e} (GAM_WRITE_GOLDEN=1 writes the rust_* files)", path.display()),
    }
}

/// Writes `bytes` as golden file `name` (with `GAM_WRITE_GOLDEN=1`), or checks that the
/// file holds exactly these bytes.
fn write_or_check(name: &str, bytes: &[u8]) {
    let path = golden_dir().join(name);
    if writing() {
        std::fs::create_dir_all(golden_dir()).unwrap();
        std::fs::write(&path, bytes).unwrap();
        eprintln!("wrote {} ({} bytes)", path.display(), bytes.len());
        return;
    }
    let on_disk = read(name);
    assert!(
        on_disk == bytes,
        "the Rust encoder no longer writes the bytes of {} ({} bytes now, {} on disk); \
         if the change is intended, regenerate with GAM_WRITE_GOLDEN=1 and update the Python side",
        path.display(),
        bytes.len(),
        on_disk.len()
    );
}

// ---------------------------------------------------------------------------------------
// The values (golden README: "Values").

/// A frame whose arrays follow the README's formulas.
fn pattern_frame(
    header: FrameHeader,
    rgb: (usize, usize),
    depth: (f32, f32),
    depth_nan: Option<usize>,
    instance: Option<(usize, usize)>,
) -> Frame {
    let (w, h) = (header.intrinsics.width_px, header.intrinsics.height_px);
    let n = (w * h) as usize;
    let rgb_data: Vec<u8> = (0..n * 3).map(|i| ((i * rgb.0 + rgb.1) % 256) as u8).collect();
    let mut depth_data: Vec<f32> = (0..n).map(|i| i as f32 * depth.0 + depth.1).collect();
    if let Some(k) = depth_nan {
        depth_data[k] = f32::NAN;
    }
    Frame {
        rgb: Rgb8Image::from_raw(w, h, rgb_data).unwrap(),
        depth: DepthImage::from_raw(w, h, depth_data).unwrap(),
        instance: instance.map(|(m, a)| {
            InstanceImage::from_raw(w, h, (0..n).map(|i| ((i * m + a) % 65536) as u16).collect()).unwrap()
        }),
        header,
    }
}

fn front_pose() -> Pose {
    Pose {
        translation_m: [1.35, 0.0, 0.75],
        rotation_wxyz: [-0.29992315696504673, 0.640348420718065, 0.640348420718065, -0.29992315696504673],
    }
}

fn header(seq: u64, stamp_s: f64, intrinsics: Intrinsics, pose: Pose) -> FrameHeader {
    FrameHeader { v: PROTOCOL_VERSION, camera: "front".into(), seq, stamp_s, intrinsics, T_base_camera: pose }
}

fn intrinsics_4x3() -> Intrinsics {
    Intrinsics {
        fx_px: 3.4641016151377544,
        fy_px: 3.4641016151377544,
        cx_px: 1.5,
        cy_px: 1.0,
        width_px: 4,
        height_px: 3,
    }
}

fn intrinsics_5x2() -> Intrinsics {
    Intrinsics { fx_px: 4.330127018922194, fy_px: 4.330127018922194, cx_px: 2.0, cy_px: 0.5, width_px: 5, height_px: 2 }
}

fn pose_b() -> Pose {
    Pose { translation_m: [0.1, -0.2, 1.5], rotation_wxyz: [1.0, 0.0, 0.0, 0.0] }
}

/// Frame A: `rust_frame.gamb` and the current frame of `rust_select_request.gamb`.
fn frame_a() -> Frame {
    pattern_frame(header(3, 1.6, intrinsics_4x3(), front_pose()), (37, 11), (0.125, 0.5), Some(5), Some((5000, 7)))
}

/// Frame C: the context frame of `rust_select_request.gamb`.
fn frame_c() -> Frame {
    pattern_frame(header(1, 0.0, intrinsics_4x3(), front_pose()), (29, 3), (0.25, 1.0), Some(0), None)
}

/// Frame B: `python_frame.gamb` and the current frame of `python_select_request.gamb`.
fn frame_b() -> Frame {
    pattern_frame(header(9, 0.9, intrinsics_5x2(), pose_b()), (53, 7), (0.5, -1.0), Some(3), Some((6553, 1)))
}

/// Frames D and E: the context frames of `python_select_request.gamb`.
fn frame_d() -> Frame {
    pattern_frame(header(1, 0.0, intrinsics_5x2(), pose_b()), (17, 200), (0.25, 0.25), Some(9), None)
}

fn frame_e() -> Frame {
    pattern_frame(header(5, 7.2, intrinsics_5x2(), pose_b()), (101, 0), (0.0625, 2.0), None, Some((13, 10)))
}

fn rust_execute_request() -> ExecuteRequest {
    ExecuteRequest {
        v: PROTOCOL_VERSION,
        targets: vec![
            ActionTarget {
                q_rad: [0.0, -FRAC_PI_4, 1e-7, -2.356194490192345, 123456.789, FRAC_PI_2, 0.00001],
                gripper_width_m: 0.08,
            },
            ActionTarget {
                q_rad: [-0.0, 1e16, 1.2345678901234567e21, 5e-324, 1.7976931348623157e308, 1e15, 100.0],
                gripper_width_m: 0.0,
            },
        ],
        controller: None,
    }
}

fn python_execute_request() -> ExecuteRequest {
    ExecuteRequest {
        v: PROTOCOL_VERSION,
        targets: (0..3usize)
            .map(|k| {
                let mut q = [0.0; 7];
                for (j, v) in q.iter_mut().enumerate() {
                    *v = (k * 7 + j) as f64 * 0.0625 - 1.0;
                }
                ActionTarget { q_rad: q, gripper_width_m: 0.04 * k as f64 }
            })
            .collect(),
        controller: None,
    }
}

fn rust_reset_request() -> ResetRequest {
    ResetRequest {
        v: PROTOCOL_VERSION,
        seed: u64::MAX,
        scene: SceneSpec {
            objects: vec![
                ObjectSpec {
                    id: "red_block".into(),
                    kind: ObjectKind::Block,
                    color_rgb: [220, 30, 40],
                    size_m: [0.04, 0.04, 0.04],
                    position_m: [0.5, -0.1],
                    yaw_rad: 0.3,
                    mass_kg: None,
                    friction: None,
                },
                ObjectSpec {
                    id: "cup_a".into(),
                    kind: ObjectKind::Cup,
                    color_rgb: [250, 250, 250],
                    size_m: [0.07, 0.07, 0.09],
                    position_m: [0.45, 0.2],
                    yaw_rad: 0.0,
                    mass_kg: None,
                    friction: None,
                },
            ],
            appearance: Appearance {
                ambient: 0.5,
                light_direction_base: [-0.3, 0.2, -1.0],
                light_intensity: 0.8,
                light_rgb: [1.0, 0.95, 0.9],
                table: Surface::Checker { rgb_a: [200, 196, 188], rgb_b: [150, 140, 130], cell_m: 0.05 },
                background: Surface::Noise { rgb_a: [90, 96, 104], rgb_b: [60, 66, 70], scale_m: 0.2, seed: 3 },
            },
            robot_q_rad: Some([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]),
            camera: None,
        },
    }
}

fn python_reset_request() -> ResetRequest {
    ResetRequest {
        v: PROTOCOL_VERSION,
        seed: 12345678901234567890,
        scene: SceneSpec {
            objects: vec![
                ObjectSpec {
                    id: "ball_1".into(),
                    kind: ObjectKind::Ball,
                    color_rgb: [10, 200, 30],
                    size_m: [0.05, 0.05, 0.05],
                    position_m: [0.35, 0.0],
                    yaw_rad: 0.0,
                    mass_kg: None,
                    friction: None,
                },
                ObjectSpec {
                    id: "bowl_1".into(),
                    kind: ObjectKind::Bowl,
                    color_rgb: [0, 0, 255],
                    size_m: [0.16, 0.16, 0.06],
                    position_m: [0.55, -0.25],
                    yaw_rad: -1.25,
                    mass_kg: None,
                    friction: None,
                },
            ],
            appearance: Appearance {
                table: Surface::Stripes {
                    rgb_a: [200, 196, 188],
                    rgb_b: [180, 170, 160],
                    period_m: 0.1,
                    angle_rad: FRAC_PI_4,
                },
                ..Appearance::default()
            },
            robot_q_rad: None,
            camera: Some(CameraModel {
                name: "front".into(),
                intrinsics: Intrinsics {
                    fx_px: 554.2562584220408,
                    fy_px: 554.2562584220408,
                    cx_px: 319.5,
                    cy_px: 239.5,
                    width_px: 640,
                    height_px: 480,
                },
                T_base_camera: front_pose(),
            }),
        },
    }
}

fn rust_truth_request() -> TruthRequest {
    TruthRequest {
        v: PROTOCOL_VERSION,
        predicates: vec![
            Predicate::Inside { object: "red_block".into(), container: "bowl_1".into() },
            Predicate::Near { object: "red_block".into(), position_m: [0.4, 0.1], tolerance_m: 0.03 },
            Predicate::Covered { block: "red_block".into() },
            Predicate::Held { object: "red_block".into() },
        ],
    }
}

fn query(role: &str, text: &str, form: QueryForm, referent: Option<&str>) -> TargetQuery {
    TargetQuery {
        role: role.into(),
        text: text.into(),
        form,
        referent: referent.map(String::from),
        candidates: vec![],
        position_m: None,
    }
}

fn rust_select_header() -> PlannerSelectRequest {
    let (a, c) = (frame_a(), frame_c());
    PlannerSelectRequest {
        v: PROTOCOL_VERSION,
        step: "red_block".into(),
        instruction: "put everything back where it was".into(),
        queries: vec![
            query("object", "the red block", QueryForm::Object, Some("red_block")),
            TargetQuery {
                candidates: vec!["a".into(), "b".into()],
                position_m: Some([0.4, -0.2]),
                ..query("destination", "a free spot", QueryForm::FreeSpot, None)
            },
        ],
        objects: vec![ObjectDescription {
            id: "red_block".into(),
            kind: ObjectKind::Block,
            color: "red".into(),
            size_m: [0.04, 0.04, 0.04],
        }],
        frame: a.header.clone(),
        context: vec![ContextFrameHeader { label: "start".into(), stamp_s: 0.0, frame: c.header }],
    }
}

fn python_select_header() -> PlannerSelectRequest {
    let (b, d, e) = (frame_b(), frame_d(), frame_e());
    PlannerSelectRequest {
        v: PROTOCOL_VERSION,
        step: "restore_red".into(),
        instruction: "Put the objects back where they were at the start.".into(),
        queries: vec![
            query("destination", "where the red block was at the start", QueryForm::StartPosition, Some("red_block")),
            query("object", "the red block \"R\" \u{e9}", QueryForm::Object, Some("red_block")),
        ],
        objects: vec![
            ObjectDescription {
                id: "red_block".into(),
                kind: ObjectKind::Block,
                color: "red".into(),
                size_m: [0.04, 0.04, 0.04],
            },
            ObjectDescription {
                id: "green_plate".into(),
                kind: ObjectKind::Plate,
                color: "green".into(),
                size_m: [0.12, 0.12, 0.012],
            },
        ],
        frame: b.header,
        context: vec![
            ContextFrameHeader { label: "start".into(), stamp_s: 0.0, frame: d.header },
            ContextFrameHeader { label: "step:restore_red:end".into(), stamp_s: 7.2, frame: e.header },
        ],
    }
}

// ---------------------------------------------------------------------------------------
// Checks.

/// Every value of a decoded frame, depth compared bit for bit (NaN included).
fn assert_frame_eq(got: &Frame, want: &Frame, what: &str) {
    assert_eq!(got.header, want.header, "{what}: header");
    assert_eq!(got.rgb, want.rgb, "{what}: rgb");
    let bits = |d: &DepthImage| d.data.iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
    assert_eq!((got.depth.width_px, got.depth.height_px), (want.depth.width_px, want.depth.height_px), "{what}");
    assert_eq!(bits(&got.depth), bits(&want.depth), "{what}: depth bits");
    assert_eq!(got.instance, want.instance, "{what}: instance");
}

#[test]
fn the_rust_encoder_writes_the_golden_bytes() {
    write_or_check("rust_execute_request.json", &codec::encode_json(&rust_execute_request()));
    write_or_check("rust_reset_request.json", &codec::encode_json(&rust_reset_request()));
    write_or_check("rust_truth_request.json", &codec::encode_json(&rust_truth_request()));
    write_or_check("rust_frame.gamb", &frame_a().encode_with(true));
    write_or_check("rust_frame_no_instance.gamb", &frame_a().encode_with(false));
    let (a, c) = (frame_a(), frame_c());
    write_or_check("rust_select_request.gamb", &planner_wire::encode_select_request(&rust_select_header(), &a, &[&c]));
}

#[test]
fn the_rust_decoder_reads_every_value_of_the_python_files() {
    let bytes = read("python_execute_request.json");
    let got: ExecuteRequest = codec::decode_json(&bytes).unwrap();
    let want = python_execute_request();
    assert_eq!(got, want);
    // -0.0 == 0.0 for PartialEq: compare the bits too.
    let bits = |r: &ExecuteRequest| -> Vec<u64> {
        r.targets.iter().flat_map(|t| t.q_rad.iter().chain([&t.gripper_width_m]).map(|v| v.to_bits())).collect()
    };
    assert_eq!(bits(&got), bits(&want));
    assert_eq!(codec::encode_json(&want), bytes, "Rust encodes the same request to other bytes than Python");

    let bytes = read("python_reset_request.json");
    let got: ResetRequest = codec::decode_json(&bytes).unwrap();
    assert_eq!(got, python_reset_request());
    assert_eq!(codec::encode_json(&got), bytes, "Rust encodes the same reset to other bytes than Python");

    let bytes = read("python_frame.gamb");
    let got = Frame::decode(&bytes).unwrap();
    assert_frame_eq(&got, &frame_b(), "python_frame.gamb");
    assert_eq!(frame_b().encode_with(true), bytes, "Rust encodes the same frame to other bytes than Python");

    let bytes = read("python_select_request.gamb");
    let got = planner_wire::decode_select_request(&bytes).unwrap();
    assert_eq!(got.header, python_select_header());
    assert_frame_eq(&got.frame, &frame_b(), "python_select_request.gamb: frame");
    assert_eq!(got.context.len(), 2);
    assert_frame_eq(&got.context[0], &frame_d(), "python_select_request.gamb: context[0]");
    assert_frame_eq(&got.context[1], &frame_e(), "python_select_request.gamb: context[1]");
    let (b, d, e) = (frame_b(), frame_d(), frame_e());
    assert_eq!(
        planner_wire::encode_select_request(&python_select_header(), &b, &[&d, &e]),
        bytes,
        "Rust encodes the same select request to other bytes than Python"
    );
}

#[test]
fn the_rust_files_decode_to_their_values() {
    // The Rust side of what the Python tests check of the rust_* files.
    if writing() {
        return;
    }
    let got: ExecuteRequest = codec::decode_json(&read("rust_execute_request.json")).unwrap();
    assert_eq!(got, rust_execute_request());
    let got = Frame::decode(&read("rust_frame.gamb")).unwrap();
    assert_frame_eq(&got, &frame_a(), "rust_frame.gamb");
    let got = Frame::decode(&read("rust_frame_no_instance.gamb")).unwrap();
    assert!(got.instance.is_none());
}
