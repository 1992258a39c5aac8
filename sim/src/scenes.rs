//! Ready-made scenes for demos, tests and benchmarks. Scenario files (scenarios/) build
//! their own scenes; these are fixed examples in the shape of the paper's Franka tasks.

use gam_core::wire::{Appearance, ObjectKind, ObjectSpec, SceneSpec};

fn obj(id: &str, kind: ObjectKind, rgb: [u8; 3], size_m: [f64; 3], xy: [f64; 2], yaw_rad: f64) -> ObjectSpec {
    ObjectSpec { id: id.into(), kind, color_rgb: rgb, size_m, position_m: xy, yaw_rad, mass_kg: None, friction: None }
}

/// Red, green, blue and yellow block colours.
pub const RED: [u8; 3] = [200, 40, 40];
pub const GREEN: [u8; 3] = [40, 160, 60];
pub const BLUE: [u8; 3] = [40, 70, 200];
pub const YELLOW: [u8; 3] = [220, 190, 40];

/// Three bowls and four blocks (the sorting task's layout), plus a cup and a plate:
/// eight objects, the benchmark scene.
pub fn sort_into_bowls() -> SceneSpec {
    let block = [0.04, 0.04, 0.04];
    let bowl = [0.15, 0.15, 0.06];
    SceneSpec {
        objects: vec![
            obj("bowl_red", ObjectKind::Bowl, [180, 60, 60], bowl, [0.62, -0.25], 0.0),
            obj("bowl_green", ObjectKind::Bowl, [60, 150, 80], bowl, [0.66, 0.0], 0.0),
            obj("bowl_blue", ObjectKind::Bowl, [60, 80, 180], bowl, [0.62, 0.25], 0.0),
            obj("block_red", ObjectKind::Block, RED, block, [0.42, 0.12], 0.3),
            obj("block_green", ObjectKind::Block, GREEN, block, [0.38, -0.05], -0.2),
            obj("block_blue", ObjectKind::Block, BLUE, block, [0.45, -0.18], 0.1),
            obj("block_yellow", ObjectKind::Block, YELLOW, block, [0.36, 0.26], 0.0),
            obj("cup", ObjectKind::Cup, [230, 230, 225], [0.07, 0.07, 0.07], [0.48, 0.34], 0.0),
        ],
        appearance: Appearance::default(),
        robot_q_rad: None,
        camera: None,
    }
}

/// Three blocks and three cups (the uncover task before the cups go over the blocks).
pub fn blocks_and_cups() -> SceneSpec {
    let block = [0.04, 0.04, 0.04];
    let cup = [0.07, 0.07, 0.07];
    SceneSpec {
        objects: vec![
            obj("red", ObjectKind::Block, RED, block, [0.45, -0.15], 0.0),
            obj("green", ObjectKind::Block, GREEN, block, [0.5, 0.0], 0.4),
            obj("blue", ObjectKind::Block, BLUE, block, [0.45, 0.15], -0.3),
            obj("cup_a", ObjectKind::Cup, [210, 210, 205], cup, [0.65, -0.3], 0.0),
            obj("cup_b", ObjectKind::Cup, [210, 210, 205], cup, [0.7, 0.0], 0.0),
            obj("cup_c", ObjectKind::Cup, [210, 210, 205], cup, [0.65, 0.3], 0.0),
        ],
        appearance: Appearance::default(),
        robot_q_rad: None,
        camera: None,
    }
}
