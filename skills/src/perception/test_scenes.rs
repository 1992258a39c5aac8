//! Rendered scenes for the perception tests (grounder and tracker): the real world and
//! renderer from gam-sim, instance ids and truth read in the tests only.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use gam_core::robot::RobotModel;
use gam_core::wire::{Appearance, Frame, ObjectKind, ObjectSpec, ObjectTruth, SceneSpec};
use gam_core::PixelPoint;
use gam_sim::world::{World, WorldConfig};

use super::{RobotView, DEFAULT_ROBOT_MARGIN_M};

pub(crate) const RED: [u8; 3] = [200, 40, 40];
pub(crate) const GREEN: [u8; 3] = [40, 160, 60];
pub(crate) const BLUE: [u8; 3] = [40, 70, 200];
pub(crate) const YELLOW: [u8; 3] = [220, 190, 40];
pub(crate) const WHITE: [u8; 3] = [228, 228, 222];
pub(crate) const GRAY: [u8; 3] = [128, 128, 128];

pub(crate) fn obj(
    id: &str,
    kind: ObjectKind,
    rgb: [u8; 3],
    size_m: [f64; 3],
    xy: [f64; 2],
    yaw_rad: f64,
) -> ObjectSpec {
    ObjectSpec { id: id.into(), kind, color_rgb: rgb, size_m, position_m: xy, yaw_rad }
}

pub(crate) fn block(id: &str, rgb: [u8; 3], xy: [f64; 2], yaw_rad: f64) -> ObjectSpec {
    obj(id, ObjectKind::Block, rgb, [0.04, 0.04, 0.04], xy, yaw_rad)
}

pub(crate) fn scene(objects: Vec<ObjectSpec>, appearance: Appearance) -> SceneSpec {
    SceneSpec { objects, appearance, robot_q_rad: None, camera: None }
}

pub(crate) fn world(scene: &SceneSpec) -> World {
    let mut w = World::new(WorldConfig::panda().unwrap());
    w.reset(scene, 0).unwrap();
    w
}

/// A dim, warm light (3000 K).
pub(crate) fn dim_warm() -> Appearance {
    Appearance { light_intensity: 0.4, ambient: 0.3, light_rgb: [1.44, 1.0, 0.62], ..Appearance::default() }
}

/// The robot as the skill knows it on the world's current state.
pub(crate) fn robot_view(w: &World, frame: &Frame) -> RobotView {
    let mut robot = RobotModel::panda().unwrap();
    let s = w.state();
    RobotView::compute(&mut robot, &frame.camera(), &s.q_rad, s.gripper_width_m, DEFAULT_ROBOT_MARGIN_M)
}

pub(crate) fn truth(w: &World, id: &str) -> ObjectTruth {
    w.objects().into_iter().find(|o| o.id == id).unwrap()
}

/// Pixels of an instance.
pub(crate) fn instance_pixels(frame: &Frame, id: u16) -> usize {
    frame.instance.as_ref().unwrap().data.iter().filter(|&&v| v == id).count()
}

/// The instance id under a point.
pub(crate) fn id_at(frame: &Frame, p: PixelPoint) -> u16 {
    let inst = frame.instance.as_ref().unwrap();
    let (c, r) = p.pixel(inst.width_px, inst.height_px).unwrap();
    inst.get(c, r)
}

/// The instance pixel nearest the instance's centroid (what the planners point at).
pub(crate) fn visible_point(frame: &Frame, id: u16) -> Option<PixelPoint> {
    let inst = frame.instance.as_ref()?;
    let w = inst.width_px as usize;
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for (i, &v) in inst.data.iter().enumerate() {
        if v == id {
            sx += (i % w) as f64;
            sy += (i / w) as f64;
            n += 1;
        }
    }
    if n == 0 {
        return None;
    }
    let (cx, cy) = (sx / n as f64, sy / n as f64);
    let mut best: Option<(f64, usize)> = None;
    for (i, &v) in inst.data.iter().enumerate() {
        if v == id {
            let d = ((i % w) as f64 - cx).hypot((i / w) as f64 - cy);
            if best.is_none_or(|b| d < b.0) {
                best = Some((d, i));
            }
        }
    }
    best.map(|(_, i)| PixelPoint::new((i % w) as f64, (i / w) as f64))
}

/// Yaw difference folded to quarter turns (boxes with square footprints), radians.
pub(crate) fn yaw_error_mod_90(a: f64, b: f64) -> f64 {
    let q = std::f64::consts::FRAC_PI_2;
    let d = (a - b).rem_euclid(q);
    d.min(q - d)
}

/// Yaw of a rotation about base z.
pub(crate) fn yaw_of(r: &gam_core::nalgebra::UnitQuaternion<f64>) -> f64 {
    let x = r * gam_core::nalgebra::Vector3::x();
    x.y.atan2(x.x)
}

/// The scripted pick-and-place of `object` to `dest_xy` (bottom released at `release_z_m`),
/// as chunks of `chunk` targets.
pub(crate) fn pick_place_chunks(
    w: &World,
    object: &str,
    dest_xy: [f64; 2],
    release_z_m: f64,
    chunk: usize,
) -> Vec<Vec<gam_core::wire::ActionTarget>> {
    let mut robot = RobotModel::panda().unwrap();
    let o = truth(w, object);
    let targets = gam_sim::script::pick_and_place(
        &mut robot,
        w.state().q_rad,
        w.control_period_s(),
        &o.box_base,
        dest_xy,
        release_z_m,
    )
    .unwrap();
    targets.chunks(chunk).map(<[_]>::to_vec).collect()
}

/// The light colour of a black body at `kelvin`, green 1 (Tanner Helland's fit, as the
/// scenarios' OOD variants draw it).
pub(crate) fn kelvin_rgb(kelvin: f64) -> [f64; 3] {
    let t = kelvin / 100.0;
    let r = if t <= 66.0 { 255.0 } else { 329.698_727_446 * (t - 60.0).powf(-0.133_204_759_2) };
    let g = if t <= 66.0 {
        99.470_802_586_1 * t.ln() - 161.119_568_166_1
    } else {
        288.122_169_528_3 * (t - 60.0).powf(-0.075_514_849_2)
    };
    let b = if t >= 66.0 {
        255.0
    } else if t <= 19.0 {
        0.0
    } else {
        138.517_731_223_1 * (t - 10.0).ln() - 305.044_792_730_7
    };
    let [r, g, b] = [r, g, b].map(|v: f64| v.clamp(0.0, 255.0));
    let g = g.max(1.0);
    [r / g, 1.0, b / g]
}

/// An out-of-distribution look drawn from `seed` in the scenarios' OOD ranges: light
/// 0.4-1.1, ambient 0.3-0.6, 3000-7500 K, a random direction, a textured table that is
/// sometimes near one of `near` colours.
pub(crate) fn ood_appearance(seed: u64, near: &[[u8; 3]]) -> Appearance {
    use gam_core::wire::Surface;
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let surface = |rng: &mut rand_chacha::ChaCha8Rng| {
        let base: [u8; 3] = [rng.gen_range(60..230), rng.gen_range(60..230), rng.gen_range(60..230)];
        let a = if !near.is_empty() && rng.gen_bool(0.4) {
            near[rng.gen_range(0..near.len())].map(|v| (i32::from(v) + rng.gen_range(-25..=25)).clamp(0, 255) as u8)
        } else {
            base
        };
        let b = a.map(|v| (i32::from(v) + rng.gen_range(-70..=70)).clamp(0, 255) as u8);
        match rng.gen_range(0..3) {
            0 => Surface::Checker { rgb_a: a, rgb_b: b, cell_m: rng.gen_range(0.03..0.12) },
            1 => Surface::Stripes {
                rgb_a: a,
                rgb_b: b,
                period_m: rng.gen_range(0.03..0.15),
                angle_rad: rng.gen_range(0.0..std::f64::consts::PI),
            },
            _ => Surface::Noise { rgb_a: a, rgb_b: b, scale_m: rng.gen_range(0.03..0.2), seed: rng.gen() },
        }
    };
    let table = surface(&mut rng);
    let background = surface(&mut rng);
    Appearance {
        ambient: rng.gen_range(0.3..=0.6),
        light_direction_base: [rng.gen_range(-0.8..0.8), rng.gen_range(-0.8..0.8), -1.0],
        light_intensity: rng.gen_range(0.4..=1.1),
        light_rgb: kelvin_rgb(rng.gen_range(3000.0..=7500.0)),
        table,
        background,
    }
}
