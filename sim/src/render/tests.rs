use gam_core::nalgebra::{Point3, UnitQuaternion};
use gam_core::robot::{PosedShape, RobotModel, Shape, PANDA_READY_Q};
use gam_core::wire::Surface;
use gam_core::{Intrinsics, PixelPoint};

use super::*;

const TABLE_ID: u16 = 1;
const ROBOT_ID: u16 = 2;
const MARGIN_M: f64 = 0.003;

fn camera() -> CameraModel {
    CameraModel::look_at(
        "front",
        Intrinsics::from_hfov(640, 480, 60f64.to_radians()),
        Point3::new(1.35, 0.0, 0.75),
        Point3::new(0.45, 0.0, 0.0),
    )
}

fn table() -> TableSpec {
    TableSpec { x_range_m: [-0.25, 1.0], y_range_m: [-0.7, 0.7], thickness_m: 0.05, instance_id: TABLE_ID }
}

fn pose(xyz: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

fn solid(id: u16, rgb: [u8; 3], geometry: SolidGeometry, t: Isometry3<f64>) -> Solid {
    Solid { instance_id: id, color_rgb: rgb, geometry, T_base_solid: t }
}

fn robot_shapes() -> Vec<PosedShape> {
    RobotModel::panda().unwrap().posed_shapes(&PANDA_READY_Q, 0.08)
}

fn robot_solids(shapes: &[PosedShape]) -> Vec<Solid> {
    shapes
        .iter()
        .map(|s| {
            let geometry = match s.shape {
                Shape::Box { size_m } => SolidGeometry::Box { size_m },
                Shape::Cylinder { radius_m, length_m } => SolidGeometry::Cylinder { radius_m, length_m },
                Shape::Sphere { radius_m } => SolidGeometry::Sphere { radius_m },
            };
            solid(ROBOT_ID, [236, 236, 238], geometry, s.T_base_shape)
        })
        .collect()
}

/// One object of every kind, at various poses (yawed, lying on its side).
fn objects() -> Vec<Solid> {
    vec![
        solid(
            10,
            [200, 40, 40],
            SolidGeometry::Box { size_m: [0.045, 0.045, 0.045] },
            pose([0.45, 0.1, 0.0225], [0.0, 0.0, 0.5]),
        ),
        solid(
            11,
            [40, 180, 60],
            SolidGeometry::Cylinder { radius_m: 0.03, length_m: 0.08 },
            pose([0.55, -0.2, 0.04], [0.0, 0.0, 0.3]),
        ),
        solid(
            12,
            [220, 200, 60],
            SolidGeometry::Bowl { outer_radius_m: 0.075, height_m: 0.06, wall_m: 0.006 },
            pose([0.62, 0.15, 0.0], [0.0, 0.0, 1.0]),
        ),
        solid(
            13,
            [60, 80, 210],
            SolidGeometry::Cup { radius_m: 0.04, height_m: 0.09, wall_m: 0.004 },
            pose([0.4, -0.1, 0.0], [0.0, 0.0, 0.2]),
        ),
        solid(
            14,
            [120, 90, 60],
            SolidGeometry::Bin { size_m: [0.2, 0.15, 0.08], wall_m: 0.008 },
            pose([0.35, 0.3, 0.0], [0.0, 0.0, 0.3]),
        ),
        solid(15, [180, 60, 180], SolidGeometry::Sphere { radius_m: 0.03 }, pose([0.68, 0.33, 0.03], [0.0, 0.0, 0.0])),
        solid(
            16,
            [60, 200, 200],
            SolidGeometry::Cylinder { radius_m: 0.025, length_m: 0.1 },
            pose([0.72, -0.2, 0.025], [std::f64::consts::FRAC_PI_2, 0.0, 0.4]),
        ),
        solid(
            17,
            [230, 140, 30],
            SolidGeometry::Box { size_m: [0.06, 0.03, 0.04] },
            pose([0.5, -0.32, 0.05], [0.4, 0.3, 1.1]),
        ),
    ]
}

/// Whether a base-frame point lies inside the solid's true bounding volume, inflated.
fn inside(s: &Solid, p: &Point3<f64>, m: f64) -> bool {
    let l = s.T_base_solid.inverse_transform_point(p);
    let radial = l.x.hypot(l.y);
    match s.geometry {
        SolidGeometry::Box { size_m } => (0..3).all(|k| l[k].abs() <= 0.5 * size_m[k] + m),
        SolidGeometry::Cylinder { radius_m, length_m } => radial <= radius_m + m && l.z.abs() <= 0.5 * length_m + m,
        SolidGeometry::Sphere { radius_m } => l.coords.norm() <= radius_m + m,
        SolidGeometry::Bowl { outer_radius_m: r, height_m: h, .. }
        | SolidGeometry::Cup { radius_m: r, height_m: h, .. } => radial <= r + m && l.z >= -m && l.z <= h + m,
        SolidGeometry::Bin { size_m, .. } => {
            l.x.abs() <= 0.5 * size_m[0] + m && l.y.abs() <= 0.5 * size_m[1] + m && l.z >= -m && l.z <= size_m[2] + m
        }
    }
}

/// Every pixel's base-frame point, with its instance id.
fn hits(cam: &CameraModel, out: &RenderOutput) -> Vec<(u16, Point3<f64>)> {
    let (w, h) = (out.depth.width_px, out.depth.height_px);
    let mut v = Vec::new();
    for row in 0..h {
        for col in 0..w {
            let id = out.instance.get(col, row);
            let d = out.depth.get(col, row);
            if id == 0 {
                assert!(d.is_nan(), "depth {d} without instance at ({col}, {row})");
                continue;
            }
            assert!(d.is_finite() && f64::from(d) >= 0.99 * raster::NEAR_M, "bad depth {d} at ({col}, {row})");
            let p = cam.backproject_base(PixelPoint::new(f64::from(col), f64::from(row)), f64::from(d));
            v.push((id, p));
        }
    }
    v
}

fn scene() -> (Vec<PosedShape>, Vec<Solid>) {
    let shapes = robot_shapes();
    let mut solids = robot_solids(&shapes);
    solids.extend(objects());
    (shapes, solids)
}

#[test]
fn render_instance_depth_consistent() {
    let cam = camera();
    let (_, solids) = scene();
    let out = Renderer::new().render(&cam, &table(), &solids, &Appearance::default());
    assert_eq!((out.rgb.width_px, out.rgb.height_px, out.rgb.data.len()), (640, 480, 640 * 480 * 3));
    let pts = hits(&cam, &out);
    let objs = objects();
    for o in &objs {
        let mut n = 0;
        let mut worst = 0.0f64;
        for (_, p) in pts.iter().filter(|(id, _)| *id == o.instance_id) {
            n += 1;
            if !inside(o, p, MARGIN_M) {
                // How far out: the smallest margin that contains it.
                let mut m = MARGIN_M;
                while !inside(o, p, m) && m < 1.0 {
                    m += 0.001;
                }
                worst = worst.max(m);
            }
        }
        assert!(worst == 0.0, "object {} ({:?}): a pixel lies {worst} m outside", o.instance_id, o.geometry);
        assert!(n > 150, "object {} ({:?}) has only {n} pixels", o.instance_id, o.geometry);
    }
    // Table pixels lie on the table slab.
    let t = table();
    let mut table_px = 0;
    for (_, p) in pts.iter().filter(|(id, _)| *id == TABLE_ID) {
        table_px += 1;
        assert!(p.x >= t.x_range_m[0] - MARGIN_M && p.x <= t.x_range_m[1] + MARGIN_M, "{p:?}");
        assert!(p.y >= t.y_range_m[0] - MARGIN_M && p.y <= t.y_range_m[1] + MARGIN_M, "{p:?}");
        assert!(p.z <= MARGIN_M && p.z >= -t.thickness_m - MARGIN_M, "{p:?}");
    }
    assert!(table_px > 100_000, "table {table_px} px");
    // Most table-top pixels are exactly on z = 0.
    let on_top = pts.iter().filter(|(id, p)| *id == TABLE_ID && p.z.abs() < 1e-4).count();
    assert!(on_top * 10 > table_px * 9);
}

#[test]
fn render_robot_pixels_lie_on_robot() {
    let cam = camera();
    let (shapes, solids) = scene();
    let robot = robot_solids(&shapes);
    let out = Renderer::new().render(&cam, &table(), &solids, &Appearance::default());
    let mut n = 0;
    for (_, p) in hits(&cam, &out).iter().filter(|(id, _)| *id == ROBOT_ID) {
        n += 1;
        assert!(robot.iter().any(|s| inside(s, p, MARGIN_M)), "robot pixel at {p:?} is on no link");
    }
    assert!(n > 3000, "robot has {n} pixels");
}

fn assert_same(a: &RenderOutput, b: &RenderOutput) {
    assert_eq!(a.rgb.data, b.rgb.data);
    assert_eq!(a.instance.data, b.instance.data);
    let bits = |o: &RenderOutput| o.depth.data.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
    assert!(bits(a) == bits(b), "depth bit patterns differ");
}

#[test]
fn render_is_deterministic() {
    let cam = camera();
    let (_, solids) = scene();
    let ap = Appearance {
        table: Surface::Noise { rgb_a: [150, 110, 70], rgb_b: [190, 150, 100], scale_m: 0.05, seed: 3 },
        background: Surface::Checker { rgb_a: [40, 40, 40], rgb_b: [90, 90, 90], cell_m: 0.3 },
        ..Appearance::default()
    };
    let a = Renderer::new().render(&cam, &table(), &solids, &ap);
    let b = Renderer::new().render(&cam, &table(), &solids, &ap);
    assert_same(&a, &b);
    // A reused renderer, after a different frame (other size, other scene), agrees.
    let mut r = Renderer::new();
    let small = CameraModel::look_at(
        "small",
        Intrinsics::from_hfov(320, 200, 70f64.to_radians()),
        Point3::new(0.9, 0.6, 0.5),
        Point3::new(0.4, 0.0, 0.0),
    );
    let _ = r.render(&small, &table(), &solids[3..], &Appearance::default());
    let c = r.render(&cam, &table(), &solids, &ap);
    assert_same(&a, &c);
    let mut reused = RenderOutput::zeroed(1, 1);
    r.render_into(&cam, &table(), &solids, &ap, &mut reused);
    assert_same(&a, &reused);
}

#[test]
fn frames_drawn_on_the_static_layer_equal_frames_drawn_in_one_pass() {
    let cam = camera();
    let (_, solids) = scene();
    let textured = Appearance {
        table: Surface::Noise { rgb_a: [150, 110, 70], rgb_b: [190, 150, 100], scale_m: 0.05, seed: 3 },
        background: Surface::Checker { rgb_a: [40, 40, 40], rgb_b: [90, 90, 90], cell_m: 0.3 },
        ..Appearance::default()
    };
    let other_cam = CameraModel::look_at(
        "front",
        Intrinsics::from_hfov(640, 480, 55f64.to_radians()),
        Point3::new(1.2, 0.3, 0.8),
        Point3::new(0.45, 0.0, 0.0),
    );
    let mut r = Renderer::new();
    let mut out = RenderOutput::zeroed(1, 1);
    // Solids move, come and go (so pixels turn back to table or floor), then the
    // appearance and the camera change: every frame as the one-pass reference.
    let moved = |dx: f64| -> Vec<Solid> {
        solids
            .iter()
            .map(|s| {
                let mut s = s.clone();
                s.T_base_solid.translation.vector.x += dx;
                s
            })
            .collect()
    };
    let plain = Appearance::default();
    let frames: Vec<(&CameraModel, Vec<Solid>, &Appearance)> = vec![
        (&cam, solids.clone(), &textured),
        (&cam, moved(0.03), &textured),
        (&cam, solids[2..].to_vec(), &textured),
        (&cam, Vec::new(), &textured),
        (&cam, moved(-0.05), &plain),
        (&other_cam, solids.clone(), &plain),
        (&cam, solids.clone(), &textured),
    ];
    let mut invalid = cam.clone();
    invalid.intrinsics.fx_px = f64::NAN;
    for (i, (c, s, ap)) in frames.iter().enumerate() {
        if i == 3 {
            // A frame that draws nothing in between: the next one starts afresh.
            r.render_into(&invalid, &table(), s, ap, &mut out);
        }
        r.render_into(c, &table(), s, ap, &mut out);
        let reference = Renderer::new().render_in_one_pass(c, &table(), s, ap);
        assert!(reference.instance.data.contains(&TABLE_ID), "frame {i} shows the table");
        assert_same(&out, &reference);
    }
}

#[test]
fn render_cup_hides_block() {
    let block = solid(
        20,
        [200, 30, 30],
        SolidGeometry::Box { size_m: [0.03, 0.03, 0.03] },
        pose([0.5, 0.005, 0.015], [0.0, 0.0, 0.7]),
    );
    let cup = solid(
        21,
        [40, 40, 200],
        SolidGeometry::Cup { radius_m: 0.04, height_m: 0.08, wall_m: 0.004 },
        pose([0.5, 0.0, 0.0], [0.0, 0.0, 0.0]),
    );
    let cams = [
        camera(),
        CameraModel::look_at(
            "low",
            Intrinsics::from_hfov(640, 480, 40f64.to_radians()),
            Point3::new(0.9, 0.3, 0.05),
            Point3::new(0.5, 0.0, 0.03),
        ),
        CameraModel::look_at(
            "top",
            Intrinsics::from_hfov(640, 480, 40f64.to_radians()),
            Point3::new(0.52, 0.01, 0.6),
            Point3::new(0.5, 0.0, 0.0),
        ),
    ];
    let mut r = Renderer::new();
    for cam in &cams {
        let count = |o: &RenderOutput, id: u16| o.instance.data.iter().filter(|&&i| i == id).count();
        let bare = r.render(cam, &table(), std::slice::from_ref(&block), &Appearance::default());
        assert!(count(&bare, 20) > 50, "{}: block visible without the cup", cam.name);
        let covered = r.render(cam, &table(), &[block.clone(), cup.clone()], &Appearance::default());
        assert_eq!(count(&covered, 20), 0, "{}: block seen through the cup", cam.name);
        assert!(count(&covered, 21) > 200, "{}", cam.name);
    }
}

fn mean_rgb(out: &RenderOutput, id: u16) -> [f64; 3] {
    let mut sum = [0.0; 3];
    let mut n = 0.0;
    for (px, &i) in out.rgb.data.chunks_exact(3).zip(&out.instance.data) {
        if i == id {
            for k in 0..3 {
                sum[k] += f64::from(px[k]);
            }
            n += 1.0;
        }
    }
    assert!(n > 0.0, "no pixels of {id}");
    sum.map(|s| s / n)
}

#[test]
fn render_lighting_and_textures() {
    let cam = camera();
    let grey = vec![
        solid(30, [128, 128, 128], SolidGeometry::Sphere { radius_m: 0.05 }, pose([0.5, 0.0, 0.05], [0.0; 3])),
        solid(
            31,
            [128, 128, 128],
            SolidGeometry::Box { size_m: [0.06, 0.06, 0.06] },
            pose([0.45, 0.2, 0.03], [0.0, 0.0, 0.6]),
        ),
    ];
    let mut r = Renderer::new();
    let dim = Appearance { light_intensity: 0.3, ..Appearance::default() };
    let bright = Appearance { light_intensity: 1.2, ..Appearance::default() };
    let a = r.render(&cam, &table(), &grey, &dim);
    let b = r.render(&cam, &table(), &grey, &bright);
    for id in [30, 31] {
        let (ma, mb) = (mean_rgb(&a, id), mean_rgb(&b, id));
        assert!(mb[0] > ma[0] + 10.0, "brighter light, brighter object {id}: {ma:?} -> {mb:?}");
    }
    // The geometry does not depend on the light.
    assert_eq!(a.instance.data, b.instance.data);
    // A red-tinted light raises red relative to blue on a grey object.
    let neutral = mean_rgb(&r.render(&cam, &table(), &grey, &Appearance::default()), 30);
    assert!((neutral[0] - neutral[2]).abs() < 0.5);
    let warm = Appearance { light_rgb: [1.3, 1.0, 0.7], ..Appearance::default() };
    let tinted = mean_rgb(&r.render(&cam, &table(), &grey, &warm), 30);
    assert!(tinted[0] > tinted[2] + 20.0, "{tinted:?}");
    // Smooth shading: the sphere is not one flat colour.
    let sphere_px: Vec<u8> =
        a.rgb.data.chunks_exact(3).zip(&a.instance.data).filter(|(_, &i)| i == 30).map(|(p, _)| p[0]).collect();
    let (lo, hi) = (sphere_px.iter().min().copied(), sphere_px.iter().max().copied());
    assert!(hi.unwrap_or(0) > lo.unwrap_or(0) + 15, "{lo:?}..{hi:?}");

    // Textures: a checker table differs from a plain one and shows both colours.
    let plain = Appearance { table: Surface::Plain { rgb: [200, 200, 200] }, ..Appearance::default() };
    let checker = Appearance {
        table: Surface::Checker { rgb_a: [200, 200, 200], rgb_b: [60, 60, 60], cell_m: 0.1 },
        ..Appearance::default()
    };
    let p = r.render(&cam, &table(), &grey, &plain);
    let c = r.render(&cam, &table(), &grey, &checker);
    assert_eq!(p.instance.data, c.instance.data);
    assert_ne!(p.rgb.data, c.rgb.data);
    let table_reds = |o: &RenderOutput| -> Vec<u8> {
        o.rgb.data.chunks_exact(3).zip(&o.instance.data).filter(|(_, &i)| i == TABLE_ID).map(|(px, _)| px[0]).collect()
    };
    let pr = table_reds(&p);
    let cr = table_reds(&c);
    let dark = cr.iter().filter(|&&v| v < 100).count();
    assert!(dark * 5 > cr.len() && dark * 5 < 4 * cr.len(), "checker: {dark} dark of {}", cr.len());
    assert!(pr.iter().all(|&v| v > 150));
    // Background textures show on the floor, without depth or instance.
    let stripes = Appearance {
        background: Surface::Stripes { rgb_a: [20, 20, 20], rgb_b: [220, 220, 220], period_m: 0.4, angle_rad: 0.3 },
        ..Appearance::default()
    };
    let s = r.render(&cam, &table(), &grey, &stripes);
    assert_eq!(s.instance.data, p.instance.data);
    let bg: Vec<u8> =
        s.rgb.data.chunks_exact(3).zip(&s.instance.data).filter(|(_, &i)| i == 0).map(|(px, _)| px[0]).collect();
    assert!(bg.iter().any(|&v| v < 30) && bg.iter().any(|&v| v > 150));
    let noise = Appearance {
        background: Surface::Noise { rgb_a: [20, 20, 20], rgb_b: [220, 220, 220], scale_m: 0.2, seed: 5 },
        ..Appearance::default()
    };
    assert_ne!(r.render(&cam, &table(), &grey, &noise).rgb.data, s.rgb.data);
}

#[test]
fn render_near_plane_clipping() {
    let cam = camera();
    let eye = cam.T_base_camera().translation.vector;
    let forward = cam.T_base_camera().rotation * Vector3::z();
    let at = |d: f64| {
        let c = eye + forward * d;
        [c.x, c.y, c.z]
    };
    let beside = Isometry3::from_parts(
        Translation3::from(eye + cam.T_base_camera().rotation * Vector3::new(0.25, 0.0, 0.05)),
        cam.T_base_camera().rotation,
    );
    let solids = vec![
        // A box and a cylinder straddling the camera plane, a sphere around the eye.
        solid(40, [100, 200, 100], SolidGeometry::Box { size_m: [0.3, 0.2, 0.4] }, beside),
        solid(
            41,
            [200, 100, 100],
            SolidGeometry::Cylinder { radius_m: 0.05, length_m: 3.0 },
            pose([eye.x - 0.3, eye.y + 0.15, eye.z - 0.1], [0.0, 1.2, 0.3]),
        ),
        solid(42, [100, 100, 200], SolidGeometry::Sphere { radius_m: 0.2 }, pose(at(-0.1), [0.0; 3])),
    ];
    let mut all = robot_solids(&robot_shapes());
    all.extend(objects());
    all.extend(solids.clone());
    let out = Renderer::new().render(&cam, &table(), &all, &Appearance::default());
    // `hits` asserts finite, positive depth on every hit pixel.
    let pts = hits(&cam, &out);
    for s in &solids {
        for (_, p) in pts.iter().filter(|(id, _)| *id == s.instance_id) {
            assert!(inside(s, p, MARGIN_M), "solid {} pixel at {p:?}", s.instance_id);
        }
    }
    assert!(pts.iter().filter(|(id, _)| *id == 40).count() > 5_000);
    assert!(pts.iter().any(|(id, _)| *id == 41));
    // Camera far away, behind, inside the table, degenerate poses: no panic.
    let mut r = Renderer::new();
    let nan_solid = solid(50, [1, 2, 3], SolidGeometry::Box { size_m: [0.1; 3] }, pose([f64::NAN, 0.0, 0.0], [0.0; 3]));
    let bad_size = solid(
        51,
        [1, 2, 3],
        SolidGeometry::Cup { radius_m: -0.1, height_m: 0.1, wall_m: 0.0 },
        pose([0.5, 0.0, 0.0], [0.0; 3]),
    );
    for eye in [Point3::new(40.0, 3.0, 2.0), Point3::new(0.3, 0.0, -0.02), Point3::new(0.45, 0.0, 0.3)] {
        let c = CameraModel::look_at("x", Intrinsics::from_hfov(64, 48, 1.5), eye, Point3::new(0.45, 0.01, 0.0));
        let o = r.render(&c, &table(), &[nan_solid.clone(), bad_size.clone()], &Appearance::default());
        let _ = hits(&c, &o);
    }
}

#[test]
fn render_is_watertight() {
    // The table filling the whole view: every pixel is the table (no cracks).
    let down = CameraModel::look_at(
        "down",
        Intrinsics::from_hfov(320, 240, 50f64.to_radians()),
        Point3::new(0.37, 0.013, 0.4),
        Point3::new(0.371, 0.0, 0.0),
    );
    let mut r = Renderer::new();
    let out = r.render(&down, &table(), &[], &Appearance::default());
    assert!(out.instance.data.iter().all(|&i| i == TABLE_ID));
    // Convex solids close to the camera, no table: each row of a silhouette is one
    // unbroken run of pixels.
    let cam = camera();
    let eye = cam.T_base_camera().translation.vector;
    let forward = cam.T_base_camera().rotation * Vector3::z();
    let c = eye + forward * 0.5;
    let none = TableSpec { x_range_m: [0.0, 0.0], ..table() };
    let shapes = [
        SolidGeometry::Sphere { radius_m: 0.1 },
        SolidGeometry::Cylinder { radius_m: 0.08, length_m: 0.2 },
        SolidGeometry::Box { size_m: [0.1, 0.15, 0.2] },
    ];
    for g in shapes {
        let s = solid(60, [200, 200, 200], g, pose([c.x, c.y, c.z], [0.3, 0.7, 0.2]));
        let out = r.render(&cam, &none, std::slice::from_ref(&s), &Appearance::default());
        let mut n = 0;
        for row in out.instance.data.chunks_exact(640) {
            let cols: Vec<usize> = (0..640).filter(|&x| row[x] == 60).collect();
            if let (Some(&a), Some(&b)) = (cols.first(), cols.last()) {
                assert_eq!(cols.len(), b - a + 1, "{g:?}: crack in a row");
                n += cols.len();
            }
        }
        assert!(n > 5000, "{g:?}: {n} px");
    }
}

/// The benchmark scene: robot at ready, table, 8 objects.
fn speed_scene() -> Vec<Solid> {
    let mut s = robot_solids(&robot_shapes());
    let block = |id, x, y, yaw| {
        solid(
            id,
            [200, 60, 40],
            SolidGeometry::Box { size_m: [0.045, 0.045, 0.045] },
            pose([x, y, 0.0225], [0.0, 0.0, yaw]),
        )
    };
    let bowl = SolidGeometry::Bowl { outer_radius_m: 0.075, height_m: 0.06, wall_m: 0.006 };
    let cup = SolidGeometry::Cup { radius_m: 0.04, height_m: 0.09, wall_m: 0.004 };
    s.extend([
        block(10, 0.4, 0.1, 0.3),
        block(11, 0.5, -0.1, 0.9),
        block(12, 0.62, 0.05, 0.0),
        solid(
            13,
            [60, 60, 200],
            SolidGeometry::Box { size_m: [0.04, 0.05, 0.04] },
            pose([0.35, -0.25, 0.02], [0.0, 0.0, 0.2]),
        ),
        solid(14, [220, 200, 60], bowl, pose([0.6, 0.25, 0.0], [0.0; 3])),
        solid(15, [60, 200, 200], bowl, pose([0.45, -0.28, 0.0], [0.0; 3])),
        solid(16, [200, 60, 200], cup, pose([0.65, -0.15, 0.0], [0.0; 3])),
        solid(17, [120, 200, 60], cup, pose([0.35, 0.28, 0.0], [0.0; 3])),
    ]);
    s
}

#[test]
#[ignore = "timing: cargo test --release -p gam-sim render_timing -- --ignored --nocapture"]
fn render_timing() {
    let cam = camera();
    let solids = speed_scene();
    let ap = Appearance::default();
    let mut r = Renderer::new();
    let mut out = r.render(&cam, &table(), &solids, &ap);
    let mut medians = Vec::new();
    for _ in 0..3 {
        let mut ms: Vec<f64> = (0..50)
            .map(|_| {
                let t = std::time::Instant::now();
                out = r.render(&cam, &table(), &solids, &ap);
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        ms.sort_by(f64::total_cmp);
        medians.push(ms[ms.len() / 2]);
    }
    let mut into = RenderOutput::zeroed(1, 1);
    let mut ms_into: Vec<f64> = (0..50)
        .map(|_| {
            let t = std::time::Instant::now();
            r.render_into(&cam, &table(), &solids, &ap, &mut into);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms_into.sort_by(f64::total_cmp);
    let noisy = Appearance {
        table: Surface::Noise { rgb_a: [150, 110, 70], rgb_b: [190, 150, 100], scale_m: 0.05, seed: 3 },
        background: Surface::Noise { rgb_a: [40, 40, 40], rgb_b: [90, 90, 90], scale_m: 0.3, seed: 4 },
        ..Appearance::default()
    };
    let mut ms_noise: Vec<f64> = (0..50)
        .map(|_| {
            let t = std::time::Instant::now();
            r.render_into(&cam, &table(), &solids, &noisy, &mut into);
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms_noise.sort_by(f64::total_cmp);
    eprintln!("render_timing: noise table and background: median {:.2} ms", ms_noise[ms_noise.len() / 2]);
    let best = medians.iter().copied().fold(f64::INFINITY, f64::min);
    eprintln!(
        "render_timing: 640x480, {} solids: median {best:.2} ms per frame (medians of 3 x 50: {medians:.2?}); render_into median {:.2} ms",
        solids.len(),
        ms_into[ms_into.len() / 2]
    );
    assert!(out.instance.data.contains(&17));
    assert!(best <= 10.0, "median {best:.2} ms > 10 ms");
}
