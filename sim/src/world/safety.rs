//! The safety filter and lockstep execution of action chunks.

use super::*;

impl World {
    /// Checks a chunk against the safety filter without running it: finite values,
    /// joint limits, velocity limits between consecutive targets (starting from the
    /// current state), gripper range, and fingertips and held object above the table.
    pub fn check_chunk(&mut self, targets: &[ActionTarget]) -> Result<(), WorldError> {
        if targets.is_empty() {
            return Err(WorldError::new(ErrorCode::BadRequest, "the chunk has no targets", "targets"));
        }
        let dt = self.config.control_period_s;
        let max_width = self.config.robot.max_gripper_width_m();
        let mut prev = self.q_rad;
        // A held object that already touches the table (a physics contact rests a
        // millimetre or two deep) may stay as deep, but go no deeper.
        let floor_z = match self.held {
            Some(h) => self.objects[h].box_base().corners().iter().map(|c| c.z).fold(-0.002, f64::min) - 1e-4,
            None => -0.002,
        };
        for (step, t) in targets.iter().enumerate() {
            if let Err(e) = self.config.robot.check_limits(&t.q_rad) {
                let (j, msg) = match &e {
                    gam_core::robot::RobotError::OutOfLimits { index, joint, value, lower, upper } => (
                        *index,
                        format!(
                            "step {step}, joint {index} (`{joint}`): target {value} rad is outside [{lower}, {upper}]"
                        ),
                    ),
                    gam_core::robot::RobotError::NotFinite { index, joint } => {
                        (*index, format!("step {step}, joint {index} (`{joint}`): target is not finite"))
                    }
                    other => (0, format!("step {step}: {other}")),
                };
                return Err(WorldError::new(ErrorCode::SafetyRejected, msg, format!("targets[{step}].q_rad[{j}]")));
            }
            for (j, (limits, (q, q_prev))) in
                self.config.robot.limits().iter().zip(t.q_rad.iter().zip(&prev)).enumerate()
            {
                let limit = limits.velocity_rad_s;
                let speed = (q - q_prev).abs() / dt;
                if speed > limit * (1.0 + 1e-6) {
                    return Err(WorldError::new(
                        ErrorCode::SafetyRejected,
                        format!(
                            "step {step}, joint {j} (`{}`): moving {:.4} rad to {} in {dt} s is {speed:.3} rad/s, over the {limit} rad/s limit",
                            limits.name,
                            q - q_prev,
                            q
                        ),
                        format!("targets[{step}].q_rad[{j}]"),
                    ));
                }
            }
            if !t.gripper_width_m.is_finite() || t.gripper_width_m < 0.0 || t.gripper_width_m > max_width + 1e-9 {
                return Err(WorldError::new(
                    ErrorCode::SafetyRejected,
                    format!("step {step}: gripper width {} m is outside [0, {max_width}]", t.gripper_width_m),
                    format!("targets[{step}].gripper_width_m"),
                ));
            }
            let tcp = self.config.robot.tcp_pose(&t.q_rad);
            let tip = tcp * Point3::new(0.0, 0.0, FINGERTIP_PAST_TCP_M);
            let lowest = if let Some(h) = self.held {
                let pose = tcp * self.T_tcp_held;
                let b = OrientedBox3::new(
                    (pose * Point3::new(0.0, 0.0, 0.5 * self.objects[h].height())).coords,
                    Vector3::from(self.objects[h].spec.size_m),
                    pose.rotation,
                );
                b.corners().iter().map(|c| c.z).fold(tip.z, f64::min)
            } else {
                tip.z
            };
            if lowest < -0.002 && lowest < floor_z {
                return Err(WorldError::new(
                    ErrorCode::SafetyRejected,
                    format!("step {step}: the gripper (or what it holds) would reach z = {lowest:.3} m, below the table top"),
                    format!("targets[{step}].q_rad"),
                ));
            }
            prev = t.q_rad;
        }
        Ok(())
    }

    /// Runs a chunk in lockstep, one target per control period; the whole chunk is
    /// checked first and refused as a whole.
    pub fn execute(&mut self, targets: &[ActionTarget]) -> Result<u32, WorldError> {
        self.check_chunk(targets)?;
        for t in targets {
            self.step(t);
        }
        Ok(targets.len() as u32)
    }
}
