//! Scene set-up: the objects of a scene spec, placed on what is under them.

use super::*;

impl World {
    /// Builds the scene of a reset. Nothing changes when the scene is invalid.
    pub fn reset(&mut self, scene: &SceneSpec, _seed: u64) -> Result<(), WorldError> {
        let field = |i: usize, f: &str| format!("scene.objects[{i}].{f}");
        let table = &self.config.table;
        let mut objects: Vec<Obj> = Vec::with_capacity(scene.objects.len());
        for (i, spec) in scene.objects.iter().enumerate() {
            if spec.id.is_empty() {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    format!("object {i} has an empty id"),
                    field(i, "id"),
                ));
            }
            if let Some(j) = objects.iter().position(|o| o.spec.id == spec.id) {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    format!("object id `{}` is used by objects {j} and {i}", spec.id),
                    field(i, "id"),
                ));
            }
            if let Some(k) = spec.size_m.iter().position(|s| !s.is_finite() || *s <= 0.0 || *s > 1.0) {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    format!("object `{}`: size {} m must be in (0, 1]", spec.id, spec.size_m[k]),
                    format!("scene.objects[{i}].size_m[{k}]"),
                ));
            }
            let [x, y] = spec.position_m;
            let on_table = x.is_finite()
                && y.is_finite()
                && x >= table.x_range_m[0]
                && x <= table.x_range_m[1]
                && y >= table.y_range_m[0]
                && y <= table.y_range_m[1];
            if !on_table {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    format!(
                        "object `{}`: position ({x}, {y}) is off the table (x in {:?}, y in {:?})",
                        spec.id, table.x_range_m, table.y_range_m
                    ),
                    field(i, "position_m"),
                ));
            }
            let ranges = [
                ("mass_kg", spec.mass_kg, crate::physics::MASS_RANGE_KG, " kg"),
                ("friction", spec.friction, crate::physics::FRICTION_RANGE, ""),
            ];
            for (name, value, [lo, hi], unit) in ranges {
                if let Some(v) = value.filter(|v| !(v.is_finite() && (lo..=hi).contains(v))) {
                    return Err(WorldError::new(
                        ErrorCode::BadRequest,
                        format!("object `{}`: {name} {v}{unit} must be in [{lo}, {hi}]", spec.id),
                        field(i, name),
                    ));
                }
            }
            if !spec.yaw_rad.is_finite() {
                return Err(WorldError::new(ErrorCode::BadRequest, "yaw is not finite", field(i, "yaw_rad")));
            }
            let id = u16::try_from(i)
                .ok()
                .and_then(|i| FIRST_OBJECT_INSTANCE_ID.checked_add(i))
                .ok_or_else(|| WorldError::new(ErrorCode::BadRequest, "too many objects", "scene.objects"))?;
            objects.push(Obj {
                spec: spec.clone(),
                instance_id: id,
                pose: upright(spec.position_m, 0.0, spec.yaw_rad),
                resting_on: None,
                covered_by: None,
                robot_contact_periods: 0,
                released_at: None,
            });
        }
        let q = scene.robot_q_rad.unwrap_or(PANDA_READY_Q);
        self.config.robot.check_limits(&q).map_err(|e| {
            let idx = match &e {
                gam_core::robot::RobotError::OutOfLimits { index, .. }
                | gam_core::robot::RobotError::NotFinite { index, .. } => format!("[{index}]"),
                _ => String::new(),
            };
            WorldError::new(ErrorCode::BadRequest, e.to_string(), format!("scene.robot_q_rad{idx}"))
        })?;
        if let Some(cam) = &scene.camera {
            if !cam.intrinsics.is_valid() || !cam.T_base_camera.is_finite() {
                return Err(WorldError::new(
                    ErrorCode::BadRequest,
                    "camera intrinsics or pose invalid",
                    "scene.camera",
                ));
            }
        }
        // Valid: commit (kept to put back should the physics scene not build).
        let before = (
            std::mem::replace(&mut self.objects, objects),
            std::mem::replace(&mut self.appearance, scene.appearance.clone()),
            self.camera.clone(),
            self.q_rad,
            self.gripper_width_m,
            self.held,
            self.seq,
            self.time_s,
        );
        self.camera = scene.camera.clone().unwrap_or_else(|| self.config.camera.clone());
        self.q_rad = q;
        self.gripper_width_m = self.config.robot.max_gripper_width_m();
        self.held = None;
        self.seq = 0;
        self.time_s = 0.0;
        self.frame_cache = None;
        self.version += 1;
        // Settle objects in scene order: each rests on what is already there (objects
        // not yet settled wait below the table, where nothing rests on them).
        for o in &mut self.objects {
            o.pose.translation.z = -10.0;
        }
        for i in 0..self.objects.len() {
            let xy = self.objects[i].xy();
            let yaw = self.objects[i].spec.yaw_rad;
            self.place(i, xy, yaw);
        }
        // A physics scene that cannot be built (solids cutting into each other) leaves the
        // world as it was.
        if let Err(e) = self.build_physics() {
            (
                self.objects,
                self.appearance,
                self.camera,
                self.q_rad,
                self.gripper_width_m,
                self.held,
                self.seq,
                self.time_s,
            ) = before;
            self.version += 1;
            return Err(e);
        }
        Ok(())
    }

    pub(super) fn index_of(&self, id: &str, field: &str) -> Result<usize, WorldError> {
        self.objects.iter().position(|o| o.spec.id == id).ok_or_else(|| {
            let known: Vec<&str> = self.objects.iter().map(|o| o.spec.id.as_str()).collect();
            WorldError::new(
                ErrorCode::UnknownObject,
                format!("unknown object `{id}` (the scene has: {})", known.join(", ")),
                field,
            )
        })
    }
}
