//! Rendered scenes for the perception tests (grounder and tracker): the real world and
//! renderer from gam-sim, instance ids and truth read in the tests only.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use gam_core::robot::RobotModel;
use gam_core::wire::{Appearance, Frame, ObjectKind, ObjectSpec, ObjectTruth, SceneSpec};
use gam_core::PixelPoint;
use gam_sim::world::{World, WorldConfig};

use super::{RobotView, DEFAULT_ROBOT_MARGIN_M};

pub const RED: [u8; 3] = [200, 40, 40];
pub const GREEN: [u8; 3] = [40, 160, 60];
pub const BLUE: [u8; 3] = [40, 70, 200];
pub const YELLOW: [u8; 3] = [220, 190, 40];
pub const WHITE: [u8; 3] = [228, 228, 222];
pub const GRAY: [u8; 3] = [128, 128, 128];

pub fn obj(id: &str, kind: ObjectKind, rgb: [u8; 3], size_m: [f64; 3], xy: [f64; 2], yaw_rad: f64) -> ObjectSpec {
    ObjectSpec { id: id.into(), kind, color_rgb: rgb, size_m, position_m: xy, yaw_rad, mass_kg: None, friction: None }
}

pub fn block(id: &str, rgb: [u8; 3], xy: [f64; 2], yaw_rad: f64) -> ObjectSpec {
    obj(id, ObjectKind::Block, rgb, [0.04, 0.04, 0.04], xy, yaw_rad)
}

pub fn scene(objects: Vec<ObjectSpec>, appearance: Appearance) -> SceneSpec {
    SceneSpec { objects, appearance, robot_q_rad: None, camera: None }
}

pub fn world(scene: &SceneSpec) -> World {
    let mut w = World::new(WorldConfig::panda().unwrap());
    w.reset(scene, 0).unwrap();
    w
}

/// A dim, warm light (3000 K).
pub fn dim_warm() -> Appearance {
    Appearance { light_intensity: 0.4, ambient: 0.3, light_rgb: [1.44, 1.0, 0.62], ..Appearance::default() }
}

/// The robot as the skill knows it on the world's current state.
pub fn robot_view(w: &World, frame: &Frame) -> RobotView {
    let mut robot = RobotModel::panda().unwrap();
    let s = w.state();
    RobotView::compute(&mut robot, &frame.camera(), &s.q_rad, s.gripper_width_m, DEFAULT_ROBOT_MARGIN_M)
}

pub fn truth(w: &World, id: &str) -> ObjectTruth {
    w.objects().into_iter().find(|o| o.id == id).unwrap()
}

/// Pixels of an instance.
pub fn instance_pixels(frame: &Frame, id: u16) -> usize {
    frame.instance.as_ref().unwrap().data.iter().filter(|&&v| v == id).count()
}

/// The instance id under a point.
pub fn id_at(frame: &Frame, p: PixelPoint) -> u16 {
    let inst = frame.instance.as_ref().unwrap();
    let (c, r) = p.pixel(inst.width_px, inst.height_px).unwrap();
    inst.get(c, r)
}

/// The instance pixel nearest the instance's centroid (what the planners point at).
pub fn visible_point(frame: &Frame, id: u16) -> Option<PixelPoint> {
    let inst = frame.instance.as_ref()?;
    inst.visible_pixel(id).map(|(c, r)| PixelPoint::new(f64::from(c), f64::from(r)))
}

/// Yaw difference folded to quarter turns (boxes with square footprints), radians.
pub fn yaw_error_mod_90(a: f64, b: f64) -> f64 {
    let q = std::f64::consts::FRAC_PI_2;
    let d = (a - b).rem_euclid(q);
    d.min(q - d)
}

/// Yaw of a rotation about base z.
pub fn yaw_of(r: &gam_core::nalgebra::UnitQuaternion<f64>) -> f64 {
    let x = r * gam_core::nalgebra::Vector3::x();
    x.y.atan2(x.x)
}

/// The scripted pick-and-place of `object` to `dest_xy` (bottom released at `release_z_m`),
/// as chunks of `chunk` targets.
pub fn pick_place_chunks(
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

/// An out-of-distribution look drawn from `seed` in the scenarios' default OOD ranges
/// (light, ambient, colour temperature, direction, a textured table that is sometimes
/// near one of `near` colours).
pub fn ood_appearance(seed: u64, near: &[[u8; 3]]) -> Appearance {
    gam_scenarios::ood_appearance(seed, near)
}
