//! Scripted human events: covering with cups, moving objects away, shuffling.

use super::*;

/// Simulated seconds a person takes per object they put down in an event (a cup over a
/// block, an object moved); shuffling the blocks under cups takes as long again per block.
pub const EVENT_S_PER_OBJECT: f64 = 3.0;

/// How long `event` takes the person doing it, in simulated seconds.
pub fn event_duration_s(event: &SimEvent) -> f64 {
    let objects = match event {
        SimEvent::CoverBlocks { covers, shuffle_blocks, .. } => covers.len() * if *shuffle_blocks { 2 } else { 1 },
        SimEvent::MoveObjects { moves } => moves.len(),
    };
    objects as f64 * EVENT_S_PER_OBJECT
}

impl World {
    /// Applies a scripted event, advancing simulated time by [`event_duration_s`]. Nothing
    /// changes when the event is invalid.
    pub fn apply_event(&mut self, event: &SimEvent) -> Result<(), WorldError> {
        self.apply_event_now(event)?;
        self.push_to_physics();
        self.time_s += event_duration_s(event);
        Ok(())
    }

    fn apply_event_now(&mut self, event: &SimEvent) -> Result<(), WorldError> {
        match event {
            SimEvent::CoverBlocks { covers, shuffle_blocks, seed } => {
                let mut pairs = Vec::new();
                for (k, c) in covers.iter().enumerate() {
                    let cup = self.index_of(&c.cup, &format!("event.covers[{k}].cup"))?;
                    let block = self.index_of(&c.block, &format!("event.covers[{k}].block"))?;
                    if self.objects[cup].spec.kind != ObjectKind::Cup {
                        return Err(WorldError::new(
                            ErrorCode::InvalidState,
                            format!("`{}` is a {}, not a cup", c.cup, self.objects[cup].spec.kind.name()),
                            format!("event.covers[{k}].cup"),
                        ));
                    }
                    for (idx, f) in [(cup, "cup"), (block, "block")] {
                        if Some(idx) == self.held {
                            return Err(WorldError::new(
                                ErrorCode::InvalidState,
                                format!("`{}` is held by the gripper", self.objects[idx].spec.id),
                                format!("event.covers[{k}].{f}"),
                            ));
                        }
                    }
                    let (b, cp) = (&self.objects[block], &self.objects[cup]);
                    if b.footprint_radius() > cp.radius() - CUP_WALL_M || b.height() > cp.height() - CUP_WALL_M {
                        return Err(WorldError::new(
                            ErrorCode::InvalidState,
                            format!("cup `{}` is too small to cover `{}`", c.cup, c.block),
                            format!("event.covers[{k}]"),
                        ));
                    }
                    pairs.push((cup, block));
                }
                if *shuffle_blocks {
                    let blocks: Vec<usize> = pairs.iter().map(|p| p.1).collect();
                    let places: Vec<([f64; 2], f64)> = blocks
                        .iter()
                        .map(|&b| (self.objects[b].xy(), yaw_of(&self.objects[b].pose.rotation)))
                        .collect();
                    let mut order: Vec<usize> = (0..blocks.len()).collect();
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(*seed);
                    order.shuffle(&mut rng);
                    // Lift all first so that no block lands on another.
                    for &b in &blocks {
                        self.objects[b].pose.translation.z = -10.0;
                    }
                    for (k, &b) in blocks.iter().enumerate() {
                        let (xy, yaw) = places[order[k]];
                        self.objects[b].pose.translation.z = 0.0;
                        self.place(b, xy, yaw);
                    }
                }
                for (cup, block) in pairs {
                    let xy = self.objects[block].xy();
                    let yaw = yaw_of(&self.objects[cup].pose.rotation);
                    self.place(cup, xy, yaw);
                }
                Ok(())
            }
            SimEvent::MoveObjects { moves } => {
                let table = &self.config.table;
                let mut idx = Vec::new();
                for (k, m) in moves.iter().enumerate() {
                    let i = self.index_of(&m.id, &format!("event.moves[{k}].id"))?;
                    if Some(i) == self.held {
                        return Err(WorldError::new(
                            ErrorCode::InvalidState,
                            format!("`{}` is held by the gripper", m.id),
                            format!("event.moves[{k}].id"),
                        ));
                    }
                    let [x, y] = m.position_m;
                    if !(x.is_finite() && y.is_finite() && m.yaw_rad.is_finite())
                        || x < table.x_range_m[0]
                        || x > table.x_range_m[1]
                        || y < table.y_range_m[0]
                        || y > table.y_range_m[1]
                    {
                        return Err(WorldError::new(
                            ErrorCode::BadRequest,
                            format!("`{}`: position ({x}, {y}) is off the table", m.id),
                            format!("event.moves[{k}].position_m"),
                        ));
                    }
                    idx.push(i);
                }
                for (m, i) in moves.iter().zip(idx) {
                    self.place(i, m.position_m, m.yaw_rad);
                }
                Ok(())
            }
        }
    }
}
