//! Tests of the observation builder (the silhouette's own are in `silhouette.rs`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use super::*;
use gam_core::camera::Intrinsics;
use gam_core::nalgebra::{Point3, UnitQuaternion, Vector3};
use gam_core::robot::PANDA_READY_Q;

const W: u32 = 640;
const H: u32 = 480;

fn default_camera() -> CameraModel {
    CameraModel::look_at(
        "front",
        Intrinsics::from_hfov(W, H, 60f64.to_radians()),
        Point3::new(1.35, 0.0, 0.75),
        Point3::new(0.45, 0.0, 0.0),
    )
}

fn builder(config: ObservationConfig) -> ObservationBuilder {
    ObservationBuilder::new(config, RobotModel::panda().unwrap())
}

fn yawed_box(center: [f64; 3], extents: [f64; 3], yaw: f64) -> OrientedBox3 {
    OrientedBox3::new(Vector3::from(center), Vector3::from(extents), UnitQuaternion::from_euler_angles(0.0, 0.0, yaw))
}

/// Depth of the table (plane z = 0, x in [-0.25, 1], |y| <= 0.7) and `boxes`, ray-cast
/// analytically at pixel centres; NaN where the ray hits nothing.
fn ray_cast(camera: &CameraModel, boxes: &[OrientedBox3]) -> DepthImage {
    let intr = camera.intrinsics;
    let t_bc = camera.T_base_camera();
    let mut depth = DepthImage::filled(intr.width_px, intr.height_px, f32::NAN);
    let box_frames: Vec<_> = boxes.iter().map(|b| (b.pose().inverse() * t_bc, b.extents() * 0.5)).collect();
    for row in 0..intr.height_px {
        for col in 0..intr.width_px {
            let ray = intr.ray(PixelPoint::new(f64::from(col), f64::from(row)));
            let mut best = f64::INFINITY;
            let dir_b = t_bc.rotation * ray;
            let o_b = t_bc.translation.vector;
            if dir_b.z < 0.0 {
                let t = -o_b.z / dir_b.z;
                let p = o_b + dir_b * t;
                if (-0.25..=1.0).contains(&p.x) && p.y.abs() <= 0.7 {
                    best = t;
                }
            }
            for (t_box_cam, h) in &box_frames {
                let o = t_box_cam.translation.vector;
                let d = t_box_cam.rotation * ray;
                let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
                for a in 0..3 {
                    let (lo, hi) = ((-h[a] - o[a]) / d[a], (h[a] - o[a]) / d[a]);
                    t0 = t0.max(lo.min(hi));
                    t1 = t1.min(lo.max(hi));
                }
                if t0 <= t1 && t0 > 0.0 {
                    best = best.min(t0);
                }
            }
            if best.is_finite() {
                let i = depth.index(col, row);
                depth.data[i] = best as f32;
            }
        }
    }
    depth
}

fn grounded(camera: &CameraModel, role: &str, b: OrientedBox3) -> GroundedObject {
    let box_2d = Box2::around(b.corners().iter().filter_map(|c| camera.project_base(c).map(|(px, _)| px))).unwrap();
    GroundedObject { role: role.into(), label: role.into(), box_2d, box_base: b, score: 0.9 }
}

fn input<'a>(
    camera: &'a CameraModel,
    depth: &'a DepthImage,
    features: &'a FeatureMap,
    objects: &'a [Option<GroundedObject>],
) -> ObservationInput<'a> {
    let mut prev = PANDA_READY_Q;
    prev[0] -= 0.01;
    ObservationInput {
        camera,
        depth,
        features,
        objects,
        q_rad: PANDA_READY_Q,
        gripper_width_m: 0.08,
        prev_q_rad: prev,
        prev_gripper_width_m: 0.07,
    }
}

fn cube() -> OrientedBox3 {
    yawed_box([0.5, 0.05, 0.04], [0.06, 0.1, 0.08], 0.4)
}

fn bowl() -> OrientedBox3 {
    yawed_box([0.55, -0.25, 0.03], [0.16, 0.16, 0.06], 0.0)
}

// ---- 1. the 30% / 10% rule ----

#[test]
fn keep_rule_thresholds() {
    let cfg = ObservationConfig::default();
    assert!(cell_is_kept(0.30, 0.0, &cfg));
    assert!(!cell_is_kept(0.29, 0.0, &cfg));
    assert!(!cell_is_kept(0.0, 0.10, &cfg));
    assert!(cell_is_kept(0.0, 0.11, &cfg));
    assert!(cell_is_kept(1.0, 1.0, &cfg));
    assert!(!cell_is_kept(0.0, 0.0, &cfg));
    // Exact fractions of a 40x30 cell as the mask counts them.
    assert!(!cell_is_kept(0.0, 120.0 / 1200.0, &cfg));
    assert!(cell_is_kept(0.0, 121.0 / 1200.0, &cfg));
    assert!(cell_is_kept(360.0 / 1200.0, 0.0, &cfg));
    assert!(!cell_is_kept(359.0 / 1200.0, 0.0, &cfg));
}

#[test]
fn box_cover_on_the_40x30_grid() {
    // Cell (12, 2) spans x in [79.5, 119.5], y in [359.5, 389.5]; cell (12, 3) is to its right.
    let b = Box2::new(107.5, 359.5, 131.1, 389.5);
    let cover = box_cover_cells(&[b], W, H, 16);
    assert_eq!(cover[12 * 16 + 2], 0.3, "12 of 40 columns, all 30 rows");
    assert!((cover[12 * 16 + 3] - 0.29).abs() < 1e-9, "11.6 of 40 columns: {}", cover[12 * 16 + 3]);
    assert_eq!(cover.iter().filter(|v| **v > 0.0).count(), 2);
    let cfg = ObservationConfig::default();
    assert!(cell_is_kept(cover[12 * 16 + 2], 0.0, &cfg));
    assert!(!cell_is_kept(cover[12 * 16 + 3], 0.0, &cfg));

    // A whole cell, and the maximum (not the sum) over boxes.
    let full = box_cover_cells(&[Box2::new(-0.5, -0.5, 39.5, 29.5)], W, H, 16);
    assert_eq!(full[0], 1.0);
    assert_eq!(full[1], 0.0);
    let halves = [Box2::new(-0.5, -0.5, 7.5, 29.5), Box2::new(31.5, -0.5, 39.5, 29.5)];
    assert!((box_cover_cells(&halves, W, H, 16)[0] - 0.2).abs() < 1e-12);
    // Boxes past the image edge count only inside the cell.
    let out = box_cover_cells(&[Box2::new(-100.0, -100.0, 9.5, 14.5)], W, H, 16);
    assert!((out[0] - 0.125).abs() < 1e-12, "10 of 40 columns, 15 of 30 rows: {}", out[0]);

    // Through the builder: those two cells are far from the robot, so only the box decides.
    let camera = default_camera();
    let depth = DepthImage::filled(W, H, f32::NAN);
    let features = FeatureMap::zeros(16, 16, 1);
    let mut object = grounded(&camera, "object", cube());
    object.box_2d = b;
    let objects = [Some(object)];
    let obs = builder(ObservationConfig::default()).build(&input(&camera, &depth, &features, &objects)).unwrap();
    assert_eq!(obs.silhouette_cover[12 * 16 + 2], 0.0);
    assert_eq!(obs.silhouette_cover[12 * 16 + 3], 0.0);
    assert!(obs.cell_kept[12 * 16 + 2]);
    assert!(!obs.cell_kept[12 * 16 + 3]);
    assert_eq!(obs.box_cover[12 * 16 + 2], 0.3f32);
}

// ---- 2. the silhouette ----

/// A camera farther back and to the side that sees the whole Panda at the ready pose.
fn wide_camera() -> CameraModel {
    CameraModel::look_at(
        "wide",
        Intrinsics::from_hfov(W, H, 60f64.to_radians()),
        Point3::new(1.6, 0.8, 1.0),
        Point3::new(0.2, 0.0, 0.3),
    )
}

/// A pre-grasp pose: the TCP 0.2 m above the table in front of the robot, pointing down.
fn pregrasp_q(robot: &mut RobotModel) -> [f64; ARM_DOF] {
    let down = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
    let target = gam_core::nalgebra::Isometry3::from_parts(gam_core::nalgebra::Translation3::new(0.5, 0.0, 0.2), down);
    robot.ik_tcp(&target, &PANDA_READY_Q).unwrap()
}

/// Coverage of the cells that hold the projections of the hand box centre, the flange and
/// the TCP (`None` where the point is off the image).
fn hand_cells(camera: &CameraModel, cover: &[f32], q: &[f64; ARM_DOF], gripper: f64) -> [Option<f32>; 3] {
    let mut robot = RobotModel::panda().unwrap();
    let shapes = robot.posed_shapes(q, gripper);
    let hand = shapes.iter().find(|s| s.link == "panda_hand").unwrap().T_base_shape.translation.vector;
    let flange = robot.flange_pose(q).translation.vector;
    let tcp = robot.tcp_pose(q).translation.vector;
    [hand, flange, tcp].map(|p| {
        let (px, _) = camera.project_base(&Point3::from(p))?;
        let (col, row) = px.pixel(W, H)?;
        Some(cover[(row as usize / 30) * 16 + col as usize / 40])
    })
}

fn print_grid(name: &str, cover: &[f32]) {
    eprintln!("{name}:");
    for r in 0..16 {
        eprintln!("{}", (0..16).map(|c| format!("{:4.2}", cover[r * 16 + c])).collect::<Vec<_>>().join(" "));
    }
}

#[test]
fn silhouette_of_the_panda_at_ready() {
    let camera = default_camera();
    let mut b = builder(ObservationConfig::default());
    let cover = b.silhouette_cover(&camera, &PANDA_READY_Q, 0.08);
    print_grid("default camera, ready", &cover);
    assert_eq!(cover.len(), 256);
    assert!(cover.iter().all(|v| (0.0..=1.0).contains(v)));
    // The default camera looks down at the table: at the ready pose the hand, flange and
    // TCP are above the top edge of the image; the base column is what it sees.
    assert_eq!(hand_cells(&camera, &cover, &PANDA_READY_Q, 0.08), [None, None, None]);
    let (base_px, _) = camera.project_base(&Point3::new(0.0, 0.0, 0.15)).unwrap();
    let (col, row) = base_px.pixel(W, H).unwrap();
    assert!(cover[(row as usize / 30) * 16 + col as usize / 40] > 0.5);
    for corner in [0, 15, 240, 255] {
        assert_eq!(cover[corner], 0.0, "corner cell {corner}");
    }
    // The lower half of the image is table in front of the robot.
    assert!(cover[8 * 16..].iter().all(|v| *v == 0.0));
    let area = cover.iter().sum::<f32>() / 256.0;
    assert!((0.01..0.1).contains(&area), "silhouette covers {area} of the image");

    // Seen whole from farther back: the hand and flange cells are mostly robot.
    let wide = wide_camera();
    let cover_wide = b.silhouette_cover(&wide, &PANDA_READY_Q, 0.08);
    print_grid("wide camera, ready", &cover_wide);
    let [hand, flange, tcp] = hand_cells(&wide, &cover_wide, &PANDA_READY_Q, 0.08);
    eprintln!("wide: hand {hand:?} flange {flange:?} tcp {tcp:?}");
    assert!(hand.unwrap() > 0.5 && flange.unwrap() > 0.5, "hand {hand:?}, flange {flange:?}");
    for corner in [0, 15, 240, 255] {
        assert_eq!(cover_wide[corner], 0.0, "corner cell {corner}");
    }
    let area = cover_wide.iter().sum::<f32>() / 256.0;
    assert!((0.03..0.3).contains(&area), "silhouette covers {area} of the image");

    // Reaching down to the table, the hand enters the default view.
    let mut robot = RobotModel::panda().unwrap();
    let q = pregrasp_q(&mut robot);
    let cover_pre = b.silhouette_cover(&camera, &q, 0.04);
    print_grid("default camera, pre-grasp", &cover_pre);
    let [hand, flange, tcp] = hand_cells(&camera, &cover_pre, &q, 0.04);
    eprintln!("pre-grasp: hand {hand:?} flange {flange:?} tcp {tcp:?}");
    assert!(hand.unwrap() > 0.5, "hand {hand:?}");
    assert!(tcp.unwrap() > 0.1, "tcp {tcp:?}");
    for corner in [0, 15, 240, 255] {
        assert_eq!(cover_pre[corner], 0.0, "corner cell {corner}");
    }

    // A second call gives the same answer (the cached mask is cleared between calls).
    assert_eq!(b.silhouette_cover(&camera, &PANDA_READY_Q, 0.08), cover);
    assert_eq!(b.silhouette_cover(&wide, &PANDA_READY_Q, 0.08), cover_wide);
}

#[test]
fn silhouette_matches_rendered_robot_mask() {
    for camera in [default_camera(), wide_camera()] {
        let mut config = gam_sim::world::WorldConfig::panda().unwrap();
        config.camera = camera.clone();
        let mut world = gam_sim::world::World::new(config);
        let frame = world.frame();
        let state = world.state();
        let instance = frame.instance.unwrap();
        let (w, h) = (instance.width_px as usize, instance.height_px as usize);
        assert_eq!((w, h), (W as usize, H as usize));
        let mut rendered = vec![0.0f64; 256];
        for row in 0..h {
            for col in 0..w {
                if instance.get(col as u32, row as u32) == gam_sim::world::ROBOT_INSTANCE_ID {
                    rendered[(row / 30) * 16 + col / 40] += 1.0 / 1200.0;
                }
            }
        }
        let mut b = builder(ObservationConfig::default());
        let cover = b.silhouette_cover(&camera, &state.q_rad, state.gripper_width_m);
        let diffs: Vec<f64> = rendered.iter().zip(&cover).map(|(r, c)| (r - f64::from(*c)).abs()).collect();
        let mean = diffs.iter().sum::<f64>() / 256.0;
        let touched: Vec<f64> = diffs
            .iter()
            .zip(cover.iter().zip(&rendered))
            .filter(|(_, (c, r))| **c > 0.0 || **r > 0.0)
            .map(|(d, _)| *d)
            .collect();
        let mean_touched = touched.iter().sum::<f64>() / touched.len().max(1) as f64;
        let max = diffs.iter().copied().fold(0.0, f64::max);
        eprintln!(
            "camera {}: silhouette vs rendered robot mask: mean |diff| {mean:.4} over 256 cells, {mean_touched:.4} over {} \
             touched cells, max {max:.4}",
            camera.name,
            touched.len()
        );
        assert!(mean < 0.02, "mean abs difference {mean}");
        assert!(mean_touched < 0.1, "mean abs difference over touched cells {mean_touched}");
        // The same keep decisions nearly everywhere.
        let disagree = rendered.iter().zip(&cover).filter(|(r, c)| (**r > 0.10) != (f64::from(**c) > 0.10)).count();
        assert!(disagree <= 3, "{disagree} cells decided differently");
    }
}

// ---- 3. the crop ----

fn brute_force_crop(camera: &CameraModel, depth: &DepthImage, b: &OrientedBox3) -> Vec<[f32; 3]> {
    let mut out = Vec::new();
    for row in 0..depth.height_px {
        for col in 0..depth.width_px {
            let d = depth.get(col, row);
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let p = camera.backproject_base(PixelPoint::new(f64::from(col), f64::from(row)), f64::from(d));
            if b.contains(&p) {
                out.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
    }
    out
}

fn sorted(mut v: Vec<[f32; 3]>) -> Vec<[f32; 3]> {
    v.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])).then(a[2].total_cmp(&b[2])));
    v
}

#[test]
fn crop_on_a_synthetic_depth_map() {
    let camera = default_camera();
    let mut depth = ray_cast(&camera, &[cube(), bowl()]);
    // Some invalid pixels over the cube.
    let (c, _) = camera.project_base(&Point3::from(cube().center())).unwrap();
    let (cc, cr) = c.pixel(W, H).unwrap();
    for dr in 0..5 {
        for dc in 0..5 {
            let i = depth.index(cc + dc, cr + dr);
            depth.data[i] = f32::NAN;
        }
    }
    let inflated = cube().inflated(0.01);
    let mut crop = Vec::new();
    let n = crop_points_in_box(&camera, &depth, &inflated, &mut crop);
    let brute = brute_force_crop(&camera, &depth, &inflated);
    assert!(n > 500, "{n} points");
    assert_eq!(n, brute.len());
    assert_eq!(n, crop.len());
    assert_eq!(sorted(crop.clone()), sorted(brute));
    for p in &crop {
        let p = Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
        assert!(inflated.inflated(1e-6).contains(&p), "{p:?}");
    }
    // The inflated box picks up the table just around the cube; the bare box does not,
    // and the bowl's points are never in.
    let bare = crop_points_in_box(&camera, &depth, &cube(), &mut Vec::new());
    assert!(bare < n, "bare {bare}, inflated {n}");
    assert!(crop.iter().any(|p| p[2].abs() < 1e-5), "table points in the inflated box");
    assert!(crop.iter().all(|p| p[1] > -0.1), "no bowl point");
    // Points that back-project near the box but outside it exist and are excluded.
    let near = brute_force_crop(&camera, &depth, &cube().inflated(0.05));
    assert!(near.len() > n + 100);

    // A box off the image, and one behind the camera, crop nothing.
    assert_eq!(crop_points_in_box(&camera, &depth, &yawed_box([0.5, 3.0, 0.0], [0.1; 3], 0.0), &mut crop), 0);
    assert_eq!(crop_points_in_box(&camera, &depth, &yawed_box([3.0, 0.0, 2.0], [0.1; 3], 0.0), &mut crop), 0);
    // A box around the camera visits the whole image and still matches the brute force.
    let huge = yawed_box([1.0, 0.0, 0.5], [1.2, 0.6, 1.2], 0.0);
    let n_huge = crop_points_in_box(&camera, &depth, &huge, &mut crop);
    assert_eq!(n_huge, brute_force_crop(&camera, &depth, &huge).len());
    assert!(n_huge > 0);
}

#[test]
fn detection_tokens_sample_the_crop() {
    let camera = default_camera();
    let depth = ray_cast(&camera, &[cube(), bowl()]);
    let features = FeatureMap::zeros(16, 16, 1);
    let objects = [Some(grounded(&camera, "object", cube())), Some(grounded(&camera, "destination", bowl()))];
    let mut crop = Vec::new();
    let n_cube = crop_points_in_box(&camera, &depth, &cube().inflated(0.01), &mut crop);
    let cube_pts = sorted(crop.clone());
    let n_bowl = crop_points_in_box(&camera, &depth, &bowl().inflated(0.01), &mut crop);
    let p = 4096;
    assert!(n_cube < p && n_bowl > p, "cube {n_cube}, bowl {n_bowl}");
    let bowl_pts = sorted(crop.clone());

    let cfg = ObservationConfig { points_per_object: p, ..ObservationConfig::default() };
    let obs = builder(cfg).build(&input(&camera, &depth, &features, &objects)).unwrap();
    let (o, d) = (&obs.objects[0], &obs.objects[1]);
    assert!(o.present && d.present);
    assert_eq!((o.points_in_box, d.points_in_box), (n_cube, n_bowl));
    assert_eq!((o.points_base.len(), d.points_base.len()), (p, p));
    // With replacement (fewer points than P): every sample is a crop point.
    assert!(o.points_base.iter().all(|p| cube_pts.binary_search_by(|q| cmp3(q, p)).is_ok()));
    // Without replacement: distinct crop points.
    assert!(d.points_base.iter().all(|p| bowl_pts.binary_search_by(|q| cmp3(q, p)).is_ok()));
    let mut uniq = sorted(d.points_base.clone());
    uniq.dedup();
    assert_eq!(uniq.len(), p);
    // An object whose box holds no point gets no points, but stays present.
    let empty = [Some(grounded(&camera, "object", yawed_box([0.5, 0.3, 0.5], [0.05; 3], 0.0)))];
    let obs = builder(ObservationConfig::default()).build(&input(&camera, &depth, &features, &empty)).unwrap();
    assert!(obs.objects[0].present);
    assert_eq!(obs.objects[0].points_in_box, 0);
    assert!(obs.objects[0].points_base.is_empty());
}

fn cmp3(a: &[f32; 3], b: &[f32; 3]) -> std::cmp::Ordering {
    a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])).then(a[2].total_cmp(&b[2]))
}

// ---- 4. the descriptor ----

#[test]
fn descriptor_layout_and_values() {
    assert_eq!(descriptor_len(8), 576);
    assert_eq!(descriptor_len(0), 4 + 3 + 512 + 3 + 6);
    let l = DescriptorLayout::new(8);
    assert_eq!(
        (l.box_2d, l.center, l.fourier, l.point_feature, l.extents, l.rotation_6d, l.len),
        (0, 4, 7, 55, 567, 570, 576)
    );

    let rot = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3);
    let object = GroundedObject {
        role: "object".into(),
        label: "red block".into(),
        box_2d: Box2::new(64.0, 48.0, 320.0, 240.0),
        box_base: OrientedBox3::new(Vector3::new(0.25, -0.5, 0.125), Vector3::new(0.1, 0.2, 0.3), rot),
        score: 0.8,
    };
    let z = object_descriptor(&object, W, H, 8);
    assert_eq!(z.len(), 576);
    assert_eq!(&z[0..4], &[0.1f32, 0.1, 0.5, 0.5]);
    assert_eq!(&z[4..7], &[0.25f32, -0.5, 0.125]);
    let close = |a: f32, b: f64| (f64::from(a) - b).abs() < 1e-6;
    // Hand-checked values: k = 0, x: sin(pi/4), cos(pi/4); k = 1, y: sin(-pi), cos(-pi);
    // k = 2, z: sin(pi/2), cos(pi/2).
    let h = std::f64::consts::FRAC_1_SQRT_2;
    assert!(close(z[7], h) && close(z[8], h));
    assert!(close(z[7 + 6 + 2], 0.0) && close(z[7 + 6 + 3], -1.0));
    assert!(close(z[7 + 12 + 4], 1.0) && close(z[7 + 12 + 5], 0.0));
    let c = [0.25, -0.5, 0.125];
    for k in 0..8 {
        for (a, ca) in c.iter().enumerate() {
            let arg = 2f64.powi(k) * std::f64::consts::PI * ca;
            let i = 7 + 6 * k as usize + 2 * a;
            assert!(close(z[i], arg.sin()) && close(z[i + 1], arg.cos()), "k {k} axis {a}");
        }
    }
    assert!(z[55..567].iter().all(|v| *v == 0.0));
    assert_eq!(&z[567..570], &[0.1f32, 0.2, 0.3]);
    let r6 = object.box_base.rotation_6d();
    for (i, v) in r6.iter().enumerate() {
        assert!(close(z[570 + i], *v));
    }
    // The first column of the 6D rotation is the box x axis in the base frame.
    let x = rot * Vector3::x();
    assert!(close(z[570], x.x) && close(z[571], x.y) && close(z[572], x.z));

    // The builder puts exactly this descriptor in a present slot.
    let camera = default_camera();
    let depth = DepthImage::filled(W, H, 1.0);
    let features = FeatureMap::zeros(4, 3, 2);
    let objects = [None, Some(object)];
    let obs = builder(ObservationConfig::default()).build(&input(&camera, &depth, &features, &objects)).unwrap();
    assert_eq!(obs.objects[1].descriptor, z);
}

// ---- 5. null slots ----

#[test]
fn null_slots_are_empty_and_keep_no_cells() {
    let camera = default_camera();
    let depth = ray_cast(&camera, &[cube()]);
    let features = FeatureMap::new(16, 16, 3, (0..16 * 16 * 3).map(|v| v as f32).collect()).unwrap();
    let mut b = builder(ObservationConfig::default());
    let silhouette = b.silhouette_cover(&camera, &PANDA_READY_Q, 0.08);
    for objects in [&[None, None][..], &[None][..], &[][..]] {
        let obs = b.build(&input(&camera, &depth, &features, objects)).unwrap();
        assert_eq!(obs.objects.len(), 2);
        for slot in &obs.objects {
            assert!(!slot.present);
            assert_eq!(slot.descriptor, vec![0.0; 576]);
            assert!(slot.points_base.is_empty());
            assert_eq!(slot.points_in_box, 0);
        }
        assert!(obs.box_cover.iter().all(|v| *v == 0.0));
        assert_eq!(obs.silhouette_cover, silhouette);
        for (i, kept) in obs.cell_kept.iter().enumerate() {
            assert_eq!(*kept, f64::from(silhouette[i]) > 0.10, "cell {i}");
        }
    }
    // A present object keeps more cells than the silhouette alone.
    let objects = [Some(grounded(&camera, "object", cube())), None];
    let obs = b.build(&input(&camera, &depth, &features, &objects)).unwrap();
    let alone = silhouette.iter().filter(|v| f64::from(**v) > 0.10).count();
    assert!(obs.kept_cells() > alone);
    assert!(obs.objects[0].present && !obs.objects[1].present);
    assert_eq!(obs.objects[1].descriptor, vec![0.0; 576]);
}

// ---- 6. determinism ----

#[test]
fn sampling_is_deterministic_for_a_seed() {
    let camera = default_camera();
    let depth = ray_cast(&camera, &[cube(), bowl()]);
    let features = FeatureMap::new(20, 15, 4, (0..20 * 15 * 4).map(|v| (v as f32 * 0.37).sin()).collect()).unwrap();
    let bowl_obj = grounded(&camera, "object", bowl());
    let objects = [Some(bowl_obj.clone()), Some(bowl_obj)];
    let cfg = ObservationConfig { seed: 7, ..ObservationConfig::default() };
    let a = builder(cfg.clone()).build(&input(&camera, &depth, &features, &objects)).unwrap();
    let mut reused = builder(cfg.clone());
    let _ = reused.build(&input(&camera, &depth, &features, &[None, None])).unwrap();
    let b = reused.build(&input(&camera, &depth, &features, &objects)).unwrap();
    let bits = |o: &Observation| -> Vec<u32> {
        o.image_tokens
            .iter()
            .chain(&o.state_history)
            .chain(o.objects.iter().flat_map(|s| s.descriptor.iter()))
            .chain(o.objects.iter().flat_map(|s| s.points_base.iter().flatten()))
            .map(|v| v.to_bits())
            .collect()
    };
    assert_eq!(bits(&a), bits(&b));
    assert_eq!(a, b);
    // The two slots hold the same box but draw different samples (one stream per slot).
    assert_ne!(a.objects[0].points_base, a.objects[1].points_base);
    // Another seed, another sample of the same crop.
    let c = builder(ObservationConfig { seed: 8, ..cfg }).build(&input(&camera, &depth, &features, &objects)).unwrap();
    assert_ne!(a.objects[0].points_base, c.objects[0].points_base);
    assert_eq!(a.objects[0].points_in_box, c.objects[0].points_in_box);
    assert_eq!(sorted(a.objects[0].points_base.clone()).len(), sorted(c.objects[0].points_base.clone()).len());
    assert_eq!(a.image_tokens, c.image_tokens);
}

// ---- 7. errors ----

#[test]
fn errors_name_what_is_wrong() {
    let camera = default_camera();
    let features = FeatureMap::zeros(8, 6, 2);
    let mut b = builder(ObservationConfig::default());

    let small = DepthImage::filled(320, 240, 1.0);
    let err = b.build(&input(&camera, &small, &features, &[])).unwrap_err();
    assert!(matches!(err, ObservationError::DepthSizeMismatch { .. }));
    let msg = err.to_string();
    assert!(msg.contains("320x240") && msg.contains("640x480"), "{msg}");

    let depth = DepthImage::filled(W, H, 1.0);
    let mut short = depth.clone();
    short.data.pop();
    assert!(matches!(
        b.build(&input(&camera, &short, &features, &[])),
        Err(ObservationError::DepthDataLength { expected: 307200, got: 307199, .. })
    ));

    let empty = FeatureMap { width: 0, height: 6, channels: 2, data: Vec::new() };
    let err = b.build(&input(&camera, &depth, &empty, &[])).unwrap_err();
    assert!(matches!(err, ObservationError::EmptyFeatureMap { .. }), "{err}");
    assert!(FeatureMap::new(2, 2, 1, vec![0.0; 3]).unwrap_err().to_string().contains("needs 4 values, has 3"));

    let o = Some(grounded(&camera, "object", cube()));
    let three = [o.clone(), o.clone(), o.clone()];
    let err = b.build(&input(&camera, &depth, &features, &three)).unwrap_err();
    assert_eq!(err, ObservationError::TooManyObjects { given: 3, max: 2 });
    assert_eq!(err.to_string(), "3 objects for 2 object slots");

    let mut bad = grounded(&camera, "destination", bowl());
    bad.box_2d = Box2::new(10.0, 0.0, 5.0, 1.0);
    let err = b.build(&input(&camera, &depth, &features, &[None, Some(bad)])).unwrap_err();
    assert!(err.to_string().starts_with("object slot 1 (`destination`)"), "{err}");

    let mut inp = input(&camera, &depth, &features, &[]);
    inp.prev_q_rad[2] = f64::NAN;
    assert_eq!(b.build(&inp).unwrap_err(), ObservationError::NonFiniteState { what: "prev_q_rad" });

    let mut broken = camera.clone();
    broken.intrinsics.fx_px = 0.0;
    assert!(matches!(
        b.build(&input(&broken, &depth, &features, &[])),
        Err(ObservationError::InvalidIntrinsics { .. })
    ));
    assert!(matches!(
        builder(ObservationConfig { grid: 0, ..ObservationConfig::default() }).build(&input(
            &camera,
            &depth,
            &features,
            &[]
        )),
        Err(ObservationError::InvalidConfig(_))
    ));
}

// ---- image tokens and state ----

/// Brute-force average of `f(x, y)` (feature-pixel coordinates, piecewise constant) over
/// the region of cell (r, c), by midpoint sampling.
fn region_mean(fm: &FeatureMap, g: usize, r: usize, c: usize, k: usize) -> f64 {
    let n = 200;
    let (sx, sy) = (fm.width as f64 / g as f64, fm.height as f64 / g as f64);
    let mut acc = 0.0;
    for j in 0..n {
        for i in 0..n {
            let x = (c as f64 + (i as f64 + 0.5) / n as f64) * sx;
            let y = (r as f64 + (j as f64 + 0.5) / n as f64) * sy;
            acc += f64::from(fm.pixel(x as usize, y as usize)[k]);
        }
    }
    acc / (n * n) as f64
}

#[test]
fn image_tokens_pool_the_cell_region_and_zero_the_rest() {
    let camera = default_camera();
    let depth = DepthImage::filled(W, H, f32::NAN);
    // The left half of the image is one object box.
    let mut object = grounded(&camera, "object", cube());
    object.box_2d = Box2::new(-0.5, -0.5, 319.5, 479.5);
    let objects = [Some(object)];
    for (fw, fh) in [(32usize, 24usize), (40, 30), (8, 4), (23, 17), (640, 480)] {
        let ch = 3;
        let mut data = Vec::with_capacity(fw * fh * ch);
        for y in 0..fh {
            for x in 0..fw {
                data.extend([x as f32, y as f32 * 2.0, ((x * 7 + y * 3) % 5) as f32]);
            }
        }
        let fm = FeatureMap::new(fw, fh, ch, data).unwrap();
        let obs = builder(ObservationConfig::default()).build(&input(&camera, &depth, &fm, &objects)).unwrap();
        assert_eq!(obs.image_tokens.len(), 256 * ch);
        assert_eq!(obs.feature_channels, ch);
        for r in 0..16 {
            for c in 0..16 {
                let token = obs.image_token(r, c);
                if c < 8 {
                    assert!(obs.cell_kept[r * 16 + c]);
                    for (k, v) in token.iter().enumerate() {
                        let want = region_mean(&fm, 16, r, c, k);
                        assert!((f64::from(*v) - want).abs() < 0.02, "{fw}x{fh} cell ({r},{c}) ch {k}: {v} vs {want}");
                    }
                } else if !obs.cell_kept[r * 16 + c] {
                    assert!(token.iter().all(|v| *v == 0.0));
                }
            }
        }
    }
}

#[test]
fn state_history_layout() {
    let camera = default_camera();
    let depth = DepthImage::filled(W, H, f32::NAN);
    let features = FeatureMap::zeros(1, 1, 1);
    let inp = input(&camera, &depth, &features, &[]);
    let obs = builder(ObservationConfig::default()).build(&inp).unwrap();
    assert_eq!(obs.state_history.len(), STATE_HISTORY_LEN);
    let mut want: Vec<f32> = PANDA_READY_Q.iter().map(|v| *v as f32).collect();
    want.push(0.08);
    want.extend(inp.prev_q_rad.iter().map(|v| *v as f32));
    want.push(0.07);
    assert_eq!(obs.state_history, want);
    assert_eq!(obs.grid, 16);
    assert_eq!(obs.cell_kept.len(), 256);
}

// ---- timing ----

#[test]
#[ignore = "timing; run in release with --ignored --nocapture"]
fn observation_timing() {
    let camera = default_camera();
    let boxes = [
        cube(),
        bowl(),
        yawed_box([0.35, 0.25, 0.05], [0.1, 0.1, 0.1], 0.7),
        yawed_box([0.7, 0.1, 0.02], [0.2, 0.12, 0.04], -0.3),
    ];
    let depth = ray_cast(&camera, &boxes);
    // Features at 1/8 resolution with 64 channels.
    let (fw, fh, ch) = (80, 60, 64);
    let features = FeatureMap::new(fw, fh, ch, (0..fw * fh * ch).map(|v| (v % 97) as f32).collect()).unwrap();
    let objects: Vec<_> = boxes.iter().map(|b| Some(grounded(&camera, "object", *b))).collect();
    let mut b = builder(ObservationConfig { max_objects: 4, ..ObservationConfig::default() });
    let inp = input(&camera, &depth, &features, &objects);
    let mut times = Vec::new();
    let mut kept = 0;
    for _ in 0..200 {
        let t = std::time::Instant::now();
        let obs = b.build(&inp).unwrap();
        times.push(t.elapsed().as_secs_f64() * 1e3);
        kept = obs.kept_cells();
        assert!(obs.objects.iter().all(|o| o.points_base.len() == 512));
    }
    times.sort_by(f64::total_cmp);
    eprintln!(
        "observation_timing: 640x480 depth, {fw}x{fh}x{ch} features, 4 objects, {kept} cells kept: median {:.3} ms, \
         min {:.3} ms, p90 {:.3} ms",
        times[100], times[0], times[180]
    );
    assert!(times[100] < 3.0, "median {} ms", times[100]);
}
