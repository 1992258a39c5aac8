//! Unit tests of the Molmo2 planner: image encoding, prompts, context points, and
//! the select loop's failure classes.
#![allow(clippy::unwrap_used)]

use super::*;

#[test]
fn images_are_scaled_and_encoded_as_configured() {
    let mut rgb = Rgb8Image::filled(640, 480, 30);
    rgb.put(10, 10, [255, 0, 0]);
    let mut config = Molmo2Config::for_url("http://h");
    let png = encode(&rgb, &config).unwrap();
    assert!(png.data_url.starts_with("data:image/png;base64,"));
    assert_eq!((png.width_px, png.height_px), (640, 480));
    config.image.encoding = ImageEncoding::Jpeg;
    config.image.max_side_px = 320;
    let jpeg = encode(&rgb, &config).unwrap();
    assert!(jpeg.data_url.starts_with("data:image/jpeg;base64,"));
    assert_eq!((jpeg.width_px, jpeg.height_px), (320, 240));
    let b64 = jpeg.data_url.split_once(',').unwrap().1;
    let bytes = base64::engine::general_purpose::STANDARD.decode(b64).unwrap();
    let back = image::load_from_memory(&bytes).unwrap();
    assert_eq!((back.width(), back.height()), (320, 240));
}

#[test]
fn captions_say_which_image_and_when() {
    let rgb = Rgb8Image::filled(4, 4, 0);
    let start = PromptImage { rgb: &rgb, label: "start", stamp_s: Some(0.0), current: false, same_view: true };
    let now = PromptImage { rgb: &rgb, label: "current", stamp_s: Some(12.34), current: true, same_view: true };
    assert_eq!(
        caption(1, &start, Some(12.34)),
        "Image 1 is an earlier image (`start`), taken at t = 0.0 s (12.3 s before the current image)."
    );
    assert_eq!(caption(2, &now, Some(12.34)), "Image 2 is the current image, taken at t = 12.3 s.");
}

fn query(form: QueryForm, candidates: &[&str], position_m: Option<[f64; 2]>) -> TargetQuery {
    TargetQuery {
        role: "r".into(),
        text: "the free spot at the front right of the table".into(),
        form,
        referent: None,
        candidates: candidates.iter().map(|c| c.to_string()).collect(),
        position_m,
    }
}

#[test]
fn candidates_are_named_in_words() {
    use gam_core::planner_wire::ObjectDescription;
    use gam_core::wire::ObjectKind;
    let objects = [
        ObjectDescription { id: "y".into(), kind: ObjectKind::Block, color: "yellow".into(), size_m: [0.04; 3] },
        ObjectDescription { id: "o".into(), kind: ObjectKind::Cylinder, color: "orange".into(), size_m: [0.04; 3] },
    ];
    let q = query(QueryForm::AnyRemaining, &["y", "o", "purple_block"], None);
    assert_eq!(
        one_of(&q, &objects),
        " (one of: the yellow block, the orange cylinder, the purple block; no other object counts)"
    );
    assert_eq!(one_of(&query(QueryForm::AnyRemaining, &[], None), &objects), "");
    assert_eq!(one_of(&query(QueryForm::Object, &["y"], None), &objects), "");
}

#[test]
fn free_spots_are_placed_in_image_terms() {
    // The camera in front of the robot looking back at the table: the robot's front
    // right (x 0.3, y -0.3) is the image's top left.
    let camera = gam_core::CameraModel::look_at(
        "front",
        gam_core::Intrinsics::from_hfov(640, 480, 60f64.to_radians()),
        gam_core::nalgebra::Point3::new(1.35, 0.0, 0.75),
        gam_core::nalgebra::Point3::new(0.45, 0.0, 0.0),
    );
    let frame = gam_core::wire::Frame {
        header: gam_core::wire::FrameHeader {
            v: 2,
            camera: "front".into(),
            seq: 0,
            stamp_s: 0.0,
            intrinsics: camera.intrinsics,
            T_base_camera: camera.T_base_camera,
        },
        rgb: Rgb8Image::filled(640, 480, 0),
        depth: gam_core::DepthImage::filled(640, 480, f32::NAN),
        instance: None,
    };
    // Without table pixels: thirds and halves of the whole image.
    let spot_in = |frame: &gam_core::wire::Frame, x: f64, y: f64, images: usize| {
        spot(&query(QueryForm::FreeSpot, &[], Some([x, y])), frame, 2, images)
    };
    assert_eq!(spot_in(&frame, 0.3, -0.3, 2), "the free spot on the table in the upper left of image 2");
    // With the table (x -0.25..1.0, y -0.7..0.7 at z = 0) in the depth: its parts.
    let mut frame = frame;
    let eye = camera.T_base_camera().translation.vector;
    for row in 0..480u32 {
        for col in 0..640u32 {
            let p = PixelPoint::new(f64::from(col), f64::from(row));
            let at_1m = camera.backproject_base(p, 1.0).coords;
            let dz = at_1m.z - eye.z;
            if dz < 0.0 {
                let depth = -eye.z / dz;
                let hit = eye + (at_1m - eye) * depth;
                if (-0.25..=1.0).contains(&hit.x) && (-0.7..=0.7).contains(&hit.y) {
                    frame.depth.data[(row * 640 + col) as usize] = depth as f32;
                }
            }
        }
    }
    let spot_at = |x: f64, y: f64, images: usize| spot_in(&frame, x, y, images);
    assert_eq!(spot_at(0.3, -0.3, 2), "the free spot in the upper left part of the table in image 2");
    assert_eq!(spot_at(0.3, 0.3, 1), "the free spot in the upper right part of the table in the image");
    assert_eq!(spot_at(0.3, 0.0, 1), "the free spot in the upper centre part of the table in the image");
    assert_eq!(spot_at(0.66, 0.34, 1), "the free spot in the lower right part of the table in the image");
    // Behind the camera or off the image: no spot phrase (the template falls back).
    assert_eq!(spot_at(5.0, 0.0, 1), "");
    assert_eq!(spot(&query(QueryForm::Object, &[], Some([0.3, 0.0])), &frame, 1, 1), "");
}

#[test]
fn a_bad_argument_is_named() {
    let e = Molmo2Planner::from_arg(None).unwrap_err().to_string();
    assert!(e.contains("molmo2=http://"), "{e}");
    let e = Molmo2Planner::from_arg(Some("/nope/molmo2.toml")).unwrap_err().to_string();
    assert!(e.contains("/nope/molmo2.toml") && e.contains("cannot read"), "{e}");
    let p = Molmo2Planner::from_arg(Some("http://127.0.0.1:9")).unwrap();
    assert_eq!(p.client.endpoint(), "http://127.0.0.1:9/v1/chat/completions");
}
