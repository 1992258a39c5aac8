//! Scripted motions from known poses: joint targets from IK for a top-down pick and
//! place. Tests and demos use it to drive the world without a skill; it is not a policy
//! (the skill's expert head plans from its grounded observation instead).

use gam_core::geometry::OrientedBox3;
use gam_core::nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use gam_core::robot::{RobotError, RobotModel, ARM_DOF};
use gam_core::wire::ActionTarget;

/// Share of each joint's velocity limit the scripted motions use.
const SPEED_FRACTION: f64 = 0.5;

/// A top-down TCP pose at `p` with the fingers closing along base-frame yaw `yaw_rad`.
pub fn top_down(p: Vector3<f64>, yaw_rad: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(p),
        UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad)
            * UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
    )
}

/// The yaw of the object's box folded into (-pi/4, pi/4] (a box is symmetric under
/// quarter turns), so the wrist turns as little as possible.
pub fn grasp_yaw(b: &OrientedBox3) -> f64 {
    let x = b.rotation() * Vector3::x();
    let mut yaw = x.y.atan2(x.x);
    let q = std::f64::consts::FRAC_PI_2;
    while yaw > q / 2.0 {
        yaw -= q;
    }
    while yaw <= -q / 2.0 {
        yaw += q;
    }
    yaw
}

/// Builds chunks of targets step by step.
#[derive(Debug)]
pub struct Motion<'a> {
    robot: &'a mut RobotModel,
    dt_s: f64,
    q: [f64; ARM_DOF],
    gripper_m: f64,
    targets: Vec<ActionTarget>,
}

impl<'a> Motion<'a> {
    pub fn new(robot: &'a mut RobotModel, q: [f64; ARM_DOF], gripper_m: f64, dt_s: f64) -> Self {
        Self { robot, dt_s, q, gripper_m, targets: Vec::new() }
    }

    /// Moves the TCP to `pose` along a joint-space line.
    pub fn move_to(&mut self, pose: &Isometry3<f64>) -> Result<&mut Self, RobotError> {
        let q = self.robot.ik_tcp(pose, &self.q)?;
        for q in self.robot.joint_path(&self.q, &q, self.dt_s, SPEED_FRACTION) {
            self.targets.push(ActionTarget { q_rad: q, gripper_width_m: self.gripper_m });
        }
        self.q = q;
        Ok(self)
    }

    /// Holds the arm still for `steps` periods with a gripper command.
    pub fn gripper(&mut self, width_m: f64, steps: usize) -> &mut Self {
        self.gripper_m = width_m;
        for _ in 0..steps {
            self.targets.push(ActionTarget { q_rad: self.q, gripper_width_m: width_m });
        }
        self
    }

    pub fn finish(self) -> Vec<ActionTarget> {
        self.targets
    }
}

/// Targets that pick the object in `object` (base frame) from above and release it over
/// (x, y) at `release_z_m` (height of the object's bottom), then retreat.
pub fn pick_and_place(
    robot: &mut RobotModel,
    q: [f64; ARM_DOF],
    dt_s: f64,
    object: &OrientedBox3,
    dest_xy_m: [f64; 2],
    release_z_m: f64,
) -> Result<Vec<ActionTarget>, RobotError> {
    let open = robot.max_gripper_width_m();
    let c = object.center();
    let half_h = 0.5 * object.extents().z;
    let yaw = grasp_yaw(object);
    let mut m = Motion::new(robot, q, open, dt_s);
    m.gripper(open, 1);
    m.move_to(&top_down(Vector3::new(c.x, c.y, c.z + half_h + 0.12), yaw))?;
    m.move_to(&top_down(Vector3::new(c.x, c.y, c.z + half_h + 0.04), yaw))?;
    m.move_to(&top_down(Vector3::new(c.x, c.y, c.z), yaw))?;
    m.gripper(0.0, 6);
    m.move_to(&top_down(Vector3::new(c.x, c.y, c.z + 0.2), yaw))?;
    let dest = Vector3::new(dest_xy_m[0], dest_xy_m[1], release_z_m + half_h);
    m.move_to(&top_down(dest + Vector3::new(0.0, 0.0, 0.12), yaw))?;
    m.move_to(&top_down(dest, yaw))?;
    m.gripper(open, 4);
    m.move_to(&top_down(dest + Vector3::new(0.0, 0.0, 0.15), yaw))?;
    Ok(m.finish())
}
