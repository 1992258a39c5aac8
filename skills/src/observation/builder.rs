//! The observation builder: the grid with the keep rule, the detection tokens and the
//! state-history token of one policy query.

use super::*;

/// Builds observations; owns the config, the robot model that poses the silhouette, and
/// buffers re-used from call to call (the silhouette mask, the crop).
#[derive(Debug)]
pub struct ObservationBuilder {
    config: ObservationConfig,
    robot: RobotModel,
    raster: SilhouetteRaster,
    sil_cover: Vec<f64>,
    crop: Vec<[f32; 3]>,
    x_spans: Vec<(usize, f32)>,
    x_offsets: Vec<usize>,
    y_spans: Vec<(usize, f32)>,
    y_offsets: Vec<usize>,
}

impl ObservationBuilder {
    /// A builder with `config` that poses `robot` for the silhouette.
    pub fn new(config: ObservationConfig, robot: RobotModel) -> Self {
        Self {
            config,
            robot,
            raster: SilhouetteRaster::default(),
            sil_cover: Vec::new(),
            crop: Vec::new(),
            x_spans: Vec::new(),
            x_offsets: Vec::new(),
            y_spans: Vec::new(),
            y_offsets: Vec::new(),
        }
    }

    /// The builder's config.
    pub fn config(&self) -> &ObservationConfig {
        &self.config
    }

    /// Per-cell fraction (`G*G`, row-major) of pixels covered by the robot silhouette at
    /// `q_rad`, `gripper_width_m`, seen by `camera`. All zeros for invalid intrinsics.
    pub fn silhouette_cover(&mut self, camera: &CameraModel, q_rad: &[f64; ARM_DOF], gripper_width_m: f64) -> Vec<f32> {
        self.compute_silhouette(camera, q_rad, gripper_width_m);
        self.sil_cover.iter().map(|&v| v as f32).collect()
    }

    /// Fills `self.sil_cover` (f64, `G*G`).
    fn compute_silhouette(&mut self, camera: &CameraModel, q_rad: &[f64; ARM_DOF], gripper_width_m: f64) {
        let g = self.config.grid;
        let intr = &camera.intrinsics;
        if !intr.is_valid() || q_rad.iter().any(|q| !q.is_finite()) {
            self.sil_cover.clear();
            self.sil_cover.resize(g * g, 0.0);
            return;
        }
        let shapes = self.robot.posed_shapes(q_rad, gripper_width_m);
        self.raster.reset(intr.width_px as usize, intr.height_px as usize);
        self.raster.draw(intr, &camera.T_base_camera().inverse(), &shapes);
        self.raster.cell_cover(g, &mut self.sil_cover);
    }

    /// Builds the observation of `input` (layout in the module docs).
    pub fn build(&mut self, input: &ObservationInput) -> Result<Observation, ObservationError> {
        self.validate(input)?;
        let cfg = &self.config;
        let g = cfg.grid;
        let intr = input.camera.intrinsics;
        let (w, h) = (intr.width_px, intr.height_px);

        let boxes: Vec<Box2> = input.objects.iter().flatten().map(|o| o.box_2d).collect();
        let box_cover = box_cover_cells(&boxes, w, h, g);
        self.compute_silhouette(input.camera, &input.q_rad, input.gripper_width_m);
        let cfg = &self.config;
        let cell_kept: Vec<bool> =
            box_cover.iter().zip(&self.sil_cover).map(|(&b, &s)| cell_is_kept(b, s, cfg)).collect();

        let image_tokens = self.pool_features(input.features, &cell_kept);

        let mut objects = Vec::with_capacity(self.config.max_objects);
        for slot in 0..self.config.max_objects {
            let token = match input.objects.get(slot).and_then(Option::as_ref) {
                Some(object) => self.object_token(slot, object, input),
                None => ObjectTokenInput {
                    present: false,
                    descriptor: vec![0.0; descriptor_len(self.config.fourier_freqs)],
                    points_base: Vec::new(),
                    points_in_box: 0,
                },
            };
            objects.push(token);
        }

        let mut state_history = Vec::with_capacity(STATE_HISTORY_LEN);
        state_history.extend(input.q_rad.iter().map(|&v| v as f32));
        state_history.push(input.gripper_width_m as f32);
        state_history.extend(input.prev_q_rad.iter().map(|&v| v as f32));
        state_history.push(input.prev_gripper_width_m as f32);

        Ok(Observation {
            grid: g,
            cell_kept,
            box_cover: box_cover.iter().map(|&v| v as f32).collect(),
            silhouette_cover: self.sil_cover.iter().map(|&v| v as f32).collect(),
            image_tokens,
            feature_channels: input.features.channels,
            objects,
            state_history,
        })
    }

    fn validate(&self, input: &ObservationInput) -> Result<(), ObservationError> {
        let cfg = &self.config;
        if cfg.grid == 0 {
            return Err(ObservationError::InvalidConfig("grid must be at least 1".into()));
        }
        if !cfg.box_cover_min.is_finite() || !cfg.silhouette_cover_min.is_finite() {
            return Err(ObservationError::InvalidConfig("coverage thresholds must be finite".into()));
        }
        if !cfg.box_inflation_m.is_finite() {
            return Err(ObservationError::InvalidConfig("box_inflation_m must be finite".into()));
        }
        if cfg.fourier_freqs > 32 {
            return Err(ObservationError::InvalidConfig(format!(
                "fourier_freqs = {} (at most 32: 2^k must stay meaningful)",
                cfg.fourier_freqs
            )));
        }
        let camera = input.camera;
        let intr = &camera.intrinsics;
        if !intr.is_valid() || !camera.T_base_camera.is_finite() {
            return Err(ObservationError::InvalidIntrinsics { camera: camera.name.clone() });
        }
        let depth = input.depth;
        if depth.width_px != intr.width_px || depth.height_px != intr.height_px {
            return Err(ObservationError::DepthSizeMismatch {
                camera: camera.name.clone(),
                depth_width_px: depth.width_px,
                depth_height_px: depth.height_px,
                intrinsics_width_px: intr.width_px,
                intrinsics_height_px: intr.height_px,
            });
        }
        let expected = depth.pixel_count();
        if depth.data.len() != expected {
            return Err(ObservationError::DepthDataLength {
                width_px: depth.width_px,
                height_px: depth.height_px,
                expected,
                got: depth.data.len(),
            });
        }
        input.features.check()?;
        if input.objects.len() > cfg.max_objects {
            return Err(ObservationError::TooManyObjects { given: input.objects.len(), max: cfg.max_objects });
        }
        for (slot, o) in input.objects.iter().enumerate() {
            let Some(o) = o else { continue };
            let bad = |reason: &str| ObservationError::InvalidObject {
                slot,
                role: o.role.clone(),
                reason: reason.to_owned(),
            };
            if !o.box_2d.is_valid() {
                return Err(bad("the 2D box is not finite or has x0 > x1 or y0 > y1"));
            }
            let b = &o.box_base;
            if !b.center_m.iter().all(|v| v.is_finite()) {
                return Err(bad("the 3D box centre is not finite"));
            }
            if !b.extents_m.iter().all(|v| v.is_finite() && *v >= 0.0) {
                return Err(bad("the 3D box extents must be finite and non-negative"));
            }
            let qn: f64 = b.rotation_wxyz.iter().map(|v| v * v).sum();
            if !b.rotation_wxyz.iter().all(|v| v.is_finite()) || qn < 1e-12 {
                return Err(bad("the 3D box rotation is not a finite non-zero quaternion"));
            }
        }
        if input.q_rad.iter().any(|v| !v.is_finite()) {
            return Err(ObservationError::NonFiniteState { what: "q_rad" });
        }
        if !input.gripper_width_m.is_finite() {
            return Err(ObservationError::NonFiniteState { what: "gripper_width_m" });
        }
        if input.prev_q_rad.iter().any(|v| !v.is_finite()) {
            return Err(ObservationError::NonFiniteState { what: "prev_q_rad" });
        }
        if !input.prev_gripper_width_m.is_finite() {
            return Err(ObservationError::NonFiniteState { what: "prev_gripper_width_m" });
        }
        Ok(())
    }

    /// The detection-token input of a present object in `slot`.
    fn object_token(&mut self, slot: usize, object: &GroundedObject, input: &ObservationInput) -> ObjectTokenInput {
        let cfg = &self.config;
        let intr = &input.camera.intrinsics;
        let descriptor = object_descriptor(object, intr.width_px, intr.height_px, cfg.fourier_freqs);
        let crop_box = object.box_base.inflated(cfg.box_inflation_m);
        let n = crop_points_in_box(input.camera, input.depth, &crop_box, &mut self.crop);
        let p = cfg.points_per_object;
        let mut points_base = Vec::with_capacity(if n > 0 { p } else { 0 });
        if n > 0 && p > 0 {
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
            rng.set_stream(slot as u64);
            if n >= p {
                points_base.extend(rand::seq::index::sample(&mut rng, n, p).iter().map(|i| self.crop[i]));
            } else {
                points_base.extend((0..p).map(|_| self.crop[rng.gen_range(0..n)]));
            }
        }
        ObjectTokenInput { present: true, descriptor, points_base, points_in_box: n }
    }

    /// Area-weighted average pooling of the feature map to the grid, for kept cells only.
    fn pool_features(&mut self, features: &FeatureMap, kept: &[bool]) -> Vec<f32> {
        let g = self.config.grid;
        let ch = features.channels;
        let mut out = vec![0.0f32; g * g * ch];
        pooling_spans(features.width, g, &mut self.x_spans, &mut self.x_offsets);
        pooling_spans(features.height, g, &mut self.y_spans, &mut self.y_offsets);
        let row_len = features.width * ch;
        // Weights of a cell sum to (Wf/G) * (Hf/G).
        let inv_area = (g * g) as f32 / (features.width * features.height) as f32;
        for r in 0..g {
            let kept_row = &kept[r * g..(r + 1) * g];
            if !kept_row.iter().any(|k| *k) {
                continue;
            }
            for &(j, wy) in &self.y_spans[self.y_offsets[r]..self.y_offsets[r + 1]] {
                let line = &features.data[j * row_len..(j + 1) * row_len];
                for (c, _) in kept_row.iter().enumerate().filter(|(_, k)| **k) {
                    let cell = &mut out[(r * g + c) * ch..(r * g + c + 1) * ch];
                    for &(i, wx) in &self.x_spans[self.x_offsets[c]..self.x_offsets[c + 1]] {
                        let wgt = wy * wx;
                        for (o, f) in cell.iter_mut().zip(&line[i * ch..(i + 1) * ch]) {
                            *o += wgt * f;
                        }
                    }
                }
            }
            for (c, _) in kept_row.iter().enumerate().filter(|(_, k)| **k) {
                for o in &mut out[(r * g + c) * ch..(r * g + c + 1) * ch] {
                    *o *= inv_area;
                }
            }
        }
        out
    }
}

/// For each of `grid` cells along an axis of `dim` feature pixels, the pixels it overlaps
/// and the overlap lengths: cell `c` spans `[c*dim/grid, (c+1)*dim/grid)`, pixel `i` spans
/// `[i, i+1)`. `spans[offsets[c]..offsets[c+1]]` lists cell `c`.
fn pooling_spans(dim: usize, grid: usize, spans: &mut Vec<(usize, f32)>, offsets: &mut Vec<usize>) {
    spans.clear();
    offsets.clear();
    offsets.push(0);
    let step = dim as f64 / grid as f64;
    for c in 0..grid {
        let (s, e) = (c as f64 * step, (c + 1) as f64 * step);
        // Both bounds lie in [0, dim].
        let first = (s.floor() as usize).min(dim.saturating_sub(1));
        let last = (e.ceil() as usize).min(dim);
        for i in first..last {
            let overlap = (e.min((i + 1) as f64) - s.max(i as f64)).max(0.0);
            if overlap > 0.0 {
                spans.push((i, overlap as f32));
            }
        }
        offsets.push(spans.len());
    }
}
