//! The kinematic contact rules: what an object rests on, cups covering blocks, the
//! gripper closing, grasping, carrying and releasing.

use super::*;

impl World {
    /// The height of the highest support surface under (x, y) for object `i`, and the
    /// support's index (`None` = table). Ignores `i` itself, anything resting on `i`,
    /// and the held object.
    pub(super) fn support_under(&self, i: usize, xy: [f64; 2]) -> (f64, Option<usize>) {
        let mut best = (0.0, None);
        let me = &self.objects[i];
        for (j, o) in self.objects.iter().enumerate() {
            if j == i || Some(j) == self.held || self.rests_on_transitively(j, i) {
                continue;
            }
            if !o.footprint_contains(xy, 0.0) {
                continue;
            }
            let bottom = o.bottom_z();
            let surface = match o.spec.kind {
                ObjectKind::Ball => continue,
                ObjectKind::Bowl | ObjectKind::Bin => {
                    if o.inner_contains(xy, 0.0) {
                        bottom + wall_of(o.spec.kind)
                    } else {
                        bottom + o.height()
                    }
                }
                ObjectKind::Cup => {
                    // An upside-down cup covers what fits inside it: the cup then
                    // rests on what is under the covered object, not on it.
                    if me.spec.kind == ObjectKind::Cup {
                        continue;
                    }
                    bottom + o.height()
                }
                _ => bottom + o.height(),
            };
            if me.spec.kind == ObjectKind::Cup && self.fits_under_cup(j, i, xy) {
                continue;
            }
            if surface > best.0 + 1e-9 {
                best = (surface, Some(j));
            }
        }
        best
    }

    /// Whether object `j` fits under cup `cup` placed at `xy`.
    pub(super) fn fits_under_cup(&self, j: usize, cup: usize, xy: [f64; 2]) -> bool {
        let c = &self.objects[cup];
        let o = &self.objects[j];
        let inner_r = c.radius() - CUP_WALL_M;
        let d = (o.xy()[0] - xy[0]).hypot(o.xy()[1] - xy[1]);
        o.spec.kind != ObjectKind::Cup && d + o.footprint_radius() <= inner_r && o.height() <= c.height() - CUP_WALL_M
    }

    pub(super) fn rests_on_transitively(&self, j: usize, i: usize) -> bool {
        let mut cur = self.objects[j].resting_on;
        let mut hops = 0;
        while let Some(k) = cur {
            if k == i {
                return true;
            }
            hops += 1;
            if hops > self.objects.len() {
                return false;
            }
            cur = self.objects[k].resting_on;
        }
        false
    }

    /// Puts object `i` upright at (x, y) on the highest support there; objects resting
    /// on it come along; covers and uncovers blocks as cups move.
    pub(super) fn place(&mut self, i: usize, xy: [f64; 2], yaw_rad: f64) {
        let old = self.objects[i].pose;
        let (z, support) = self.support_under(i, xy);
        let new = upright(xy, z, yaw_rad);
        // Carry whatever rests on it.
        let delta = new * old.inverse();
        let riders: Vec<usize> =
            (0..self.objects.len()).filter(|&j| j != i && self.rests_on_transitively(j, i)).collect();
        for j in riders {
            self.objects[j].pose = delta * self.objects[j].pose;
        }
        let o = &mut self.objects[i];
        o.pose = new;
        o.resting_on = support;
        self.update_covers();
        self.version += 1;
    }

    pub(super) fn update_covers(&mut self) {
        let n = self.objects.len();
        let mut covered = vec![None; n];
        let slack = if self.physics.is_some() { dynamics::PHYSICS_COVER_SLACK_M } else { 1e-6 };
        for c in 0..n {
            if self.objects[c].spec.kind != ObjectKind::Cup || Some(c) == self.held {
                continue;
            }
            // A cup covers only while it stands on its rim (upside down, as it is placed).
            if (self.objects[c].pose.rotation * Vector3::z()).z < 0.9 {
                continue;
            }
            let xy = self.objects[c].xy();
            for (j, slot) in covered.iter_mut().enumerate() {
                if j == c || Some(j) == self.held {
                    continue;
                }
                let under = self.objects[j].bottom_z() >= self.objects[c].bottom_z() - slack
                    && self.objects[j].bottom_z() + self.objects[j].height()
                        <= self.objects[c].bottom_z() + self.objects[c].height() + slack;
                if under && self.fits_under_cup(j, c, xy) {
                    *slot = Some(c);
                }
            }
        }
        for (o, c) in self.objects.iter_mut().zip(covered) {
            o.covered_by = c;
        }
    }

    pub(super) fn step(&mut self, t: &ActionTarget) {
        if self.physics.is_some() {
            self.step_physics(t);
            return;
        }
        let dt = self.config.control_period_s;
        self.q_rad = t.q_rad;
        let max_step = GRIPPER_SPEED_M_S * dt;
        let tcp = self.config.robot.tcp_pose(&self.q_rad);
        if let Some(h) = self.held {
            let w_obj = self.object_width_across(h, &tcp);
            if t.gripper_width_m > w_obj + 0.002 {
                // Opening: release it.
                self.gripper_width_m = (self.gripper_width_m + max_step).min(t.gripper_width_m);
                self.release(&tcp);
            } else {
                self.objects[h].pose = tcp * self.T_tcp_held;
            }
        } else {
            let target = t.gripper_width_m;
            let before = self.gripper_width_m;
            let after = if target < before { (before - max_step).max(target) } else { (before + max_step).min(target) };
            if after < before {
                // Closing: does it close on an object between the pads?
                if let Some((i, w_obj)) = self.object_between_pads(&tcp, before) {
                    if after <= w_obj {
                        self.gripper_width_m = w_obj;
                        self.grasp(i, &tcp);
                        self.advance(dt);
                        return;
                    }
                }
            }
            self.gripper_width_m = after;
        }
        self.advance(dt);
    }

    pub(super) fn advance(&mut self, dt: f64) {
        self.seq += 1;
        self.time_s += dt;
        self.version += 1;
    }

    /// The object's width along the closing axis (TCP y).
    pub(super) fn object_width_across(&self, i: usize, tcp: &Isometry3<f64>) -> f64 {
        2.0 * self.objects[i].half_extent_along(&(tcp.rotation * Vector3::y()))
    }

    /// The object the pads would close on at opening `width_m`: it must fit between
    /// the open fingers, overlap the pads along the approach axis and across it.
    pub(super) fn object_between_pads(&self, tcp: &Isometry3<f64>, width_m: f64) -> Option<(usize, f64)> {
        let x_axis = tcp.rotation * Vector3::x();
        let z_axis = tcp.rotation * Vector3::z();
        let mut best: Option<(usize, f64, f64)> = None;
        for (i, o) in self.objects.iter().enumerate() {
            if o.covered_by.is_some() {
                continue;
            }
            let w = self.object_width_across(i, tcp);
            if w >= width_m - 1e-4 {
                continue;
            }
            let local = tcp.inverse_transform_point(&o.centre());
            // Fits between the open fingers.
            if local.y.abs() + 0.5 * w > 0.5 * width_m {
                continue;
            }
            // Overlaps the pads across the closing direction.
            if local.x.abs() > o.half_extent_along(&x_axis) + PAD_HALF_DEPTH_M {
                continue;
            }
            // Overlaps the pads along the approach axis.
            let hz = o.half_extent_along(&z_axis);
            let lo = (local.z - hz).max(-PAD_BEHIND_TCP_M);
            let hi = (local.z + hz).min(FINGERTIP_PAST_TCP_M);
            if hi - lo < MIN_PAD_OVERLAP_M {
                continue;
            }
            let dist = local.coords.norm();
            if best.is_none_or(|b| dist < b.2) {
                best = Some((i, w, dist));
            }
        }
        best.map(|(i, w, _)| (i, w))
    }

    pub(super) fn grasp(&mut self, i: usize, tcp: &Isometry3<f64>) {
        // Closing fingers centre the object between them (along TCP y).
        let centre_local = tcp
            .inverse_transform_point(&(self.objects[i].pose * Point3::new(0.0, 0.0, 0.5 * self.objects[i].height())));
        let shift = tcp.rotation * Vector3::new(0.0, -centre_local.y, 0.0);
        self.objects[i].pose.translation.vector += shift;
        self.held = Some(i);
        self.objects[i].resting_on = None;
        self.T_tcp_held = tcp.inverse() * self.objects[i].pose;
        // Whatever rested on it stays where it was, now on what is below.
        let riders: Vec<usize> = (0..self.objects.len()).filter(|&j| self.objects[j].resting_on == Some(i)).collect();
        for j in riders {
            let xy = self.objects[j].xy();
            let yaw = yaw_of(&self.objects[j].pose.rotation);
            self.objects[j].resting_on = None;
            self.place(j, xy, yaw);
        }
        self.update_covers();
    }

    pub(super) fn release(&mut self, tcp: &Isometry3<f64>) {
        let Some(h) = self.held.take() else { return };
        let pose = tcp * self.T_tcp_held;
        self.objects[h].pose = pose;
        let centre = pose * Point3::new(0.0, 0.0, 0.5 * self.objects[h].height());
        self.objects[h].released_at = Some(centre);
        let yaw = yaw_of(&pose.rotation);
        self.place(h, [centre.x, centre.y], yaw);
    }
}
