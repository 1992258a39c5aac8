//! The physics world's side of the world state: building the rapier scene at a reset,
//! stepping it through a control period, and reading objects, grasp and gripper back.

use super::*;
use crate::physics::{default_friction, default_mass_kg, default_restitution, BodySpec, Physics};

pub use gam_core::wire::WorldKind;

/// How far (metres) a physics object's bottom may sit below a cup's rim and still count as
/// under it: contacts rest with a millimetre or two of penetration.
pub(super) const PHYSICS_COVER_SLACK_M: f64 = 0.003;

impl World {
    /// Which rules this world runs.
    pub fn kind(&self) -> WorldKind {
        self.config.kind
    }

    /// Builds the physics scene from the objects as [`World::reset`] placed them; on an
    /// error the scene before stays.
    pub(super) fn build_physics(&mut self) -> Result<(), WorldError> {
        if self.config.kind != WorldKind::Physics {
            self.physics = None;
            return Ok(());
        }
        let bodies: Vec<BodySpec> = self
            .objects
            .iter()
            .map(|o| BodySpec {
                id: o.spec.id.clone(),
                kind: o.spec.kind,
                size_m: o.spec.size_m,
                wall_m: wall_of(o.spec.kind),
                pose: o.pose,
                mass_kg: o.spec.mass_kg.unwrap_or_else(|| default_mass_kg(o.spec.kind, o.spec.size_m)),
                friction: o.spec.friction.unwrap_or_else(|| default_friction(o.spec.kind)),
                restitution: default_restitution(o.spec.kind),
            })
            .collect();
        let table = &self.config.table;
        let physics = Physics::new(
            &mut self.config.robot,
            &self.q_rad,
            self.gripper_width_m,
            [table.x_range_m, table.y_range_m],
            table.thickness_m,
            &bodies,
            self.config.control_period_s,
        )
        .map_err(|e| {
            let field = match (e.object, e.field) {
                (Some(i), Some(f)) => format!("scene.objects[{i}].{f}"),
                _ => "scene.objects".to_owned(),
            };
            WorldError::new(ErrorCode::BadRequest, e.message, field)
        })?;
        self.physics = Some(physics);
        Ok(())
    }

    /// One control period of the physics world.
    pub(super) fn step_physics(&mut self, t: &ActionTarget) {
        let Some(physics) = self.physics.as_mut() else { return };
        physics.step_period(&mut self.config.robot, &t.q_rad, t.gripper_width_m);
        for (i, o) in self.objects.iter_mut().enumerate() {
            if physics.touched_by_robot(i) {
                o.robot_contact_periods += 1;
            }
        }
        self.q_rad = t.q_rad;
        self.sync_from_physics();
        self.advance(self.config.control_period_s);
    }

    /// Waits, with the arm holding still, until the objects have settled (bounded); the
    /// time it takes passes in the world. Nothing happens in the kinematic world.
    pub fn settle(&mut self) -> f64 {
        let q = self.q_rad;
        let Some(physics) = self.physics.as_mut() else { return 0.0 };
        let waited_s = physics.settle(&mut self.config.robot, &q);
        if waited_s > 0.0 {
            self.sync_from_physics();
            self.time_s += waited_s;
            self.version += 1;
        }
        waited_s
    }

    /// Puts the physics bodies where the objects are now (after a scripted event moved
    /// them, as a person would: at rest).
    pub(super) fn push_to_physics(&mut self) {
        if let Some(physics) = self.physics.as_mut() {
            for (i, o) in self.objects.iter().enumerate() {
                physics.set_object_pose(i, &o.pose);
            }
        }
    }

    /// Reads object poses, supports, the grasp and the gripper opening back from physics.
    fn sync_from_physics(&mut self) {
        let Some(physics) = self.physics.as_ref() else { return };
        for (i, o) in self.objects.iter_mut().enumerate() {
            if let Some(pose) = physics.object_pose(i) {
                o.pose = pose;
            }
            o.resting_on = physics.support_of(i).flatten();
        }
        let was_held = self.held;
        self.held = physics.held();
        // An object in a container that no contact shows resting on anything from below
        // (leaning on a wall, wedged between a wall and another object) is in the
        // container: what rests on it and the `inside` predicate agree.
        for i in 0..self.objects.len() {
            if self.objects[i].resting_on.is_none() && self.held != Some(i) {
                let container = (0..self.objects.len()).find(|&c| self.inside(i, c));
                if container.is_some() {
                    self.objects[i].resting_on = container;
                }
            }
        }
        if let Some(h) = was_held.filter(|&h| self.held != Some(h)) {
            let o = &mut self.objects[h];
            o.released_at = Some(o.pose * Point3::new(0.0, 0.0, 0.5 * o.spec.size_m[2]));
        }
        self.gripper_width_m = physics.gripper_width_m();
        if let Some(h) = self.held {
            let tcp = self.config.robot.tcp_pose(&self.q_rad);
            self.T_tcp_held = tcp.inverse() * self.objects[h].pose;
        }
        self.update_covers();
    }

    /// The physics world's fingers as drawn: each finger shape where its body is.
    pub(super) fn finger_shape_poses(&self) -> Vec<(usize, Isometry3<f64>)> {
        self.physics.as_ref().map(Physics::finger_shape_poses).unwrap_or_default()
    }
}
