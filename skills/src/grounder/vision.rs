//! The "vision" grounder: prompts + RGB + depth (+ the robot's joint state, when the
//! caller gives it) -> per object a 2D box and a metric oriented 3D box, with no instance
//! ids and no simulator truth.
//!
//! Per frame: the white balance (shades of gray) and the table plane (the lowest large
//! horizontal surface, least squares on its inliers; not assumed at z = 0) are estimated
//! from the frame; the robot's own pixels come from its joint state
//! ([`gam_perception::robot`]). Per prompt:
//! 1. Seeds: the prompt points (or the centre of its 2D box). A seed on the robot or on
//!    invalid depth is dropped. A seed on the table plane makes a `destination` prompt a
//!    place on the table: a flat 5 cm x 5 cm spot at the back-projected point (as the
//!    sim-truth grounder does). Otherwise a seed may snap to an object pixel within
//!    [`VisionConfig::seed_snap_px`] (within the box, for box prompts).
//! 2. Segment: region growing ([`gam_perception::grow`]) from the seeds with the
//!    seeds' colour ([`gam_perception::ShadedColor`]: robust to shading, light colour
//!    and saturation), colour and depth continuity, table and robot pixels left out,
//!    bounded in radius and size. While the gripper holds something, a segment seeded
//!    next to the TCP (the held object) stays within [`PerceptionParams::held_radius_m`] of
//!    it, and any other leaves that sphere out, so that a destination never swallows the
//!    carried object and the carried object never swallows the destination.
//! 3. Boxes: the 2D box around the segment; the 3D box from the segment's points
//!    ([`gam_perception::fit_box`]): MAD outliers out, minimum-area rectangle of the
//!    footprint, from the local table height (when the object meets the table, or
//!    something in front hides its lower part) or the lowest visible point (an object in
//!    the air) to the visible top. Score: `n / (n + 100)` for `n` segment pixels.
//! 4. Occlusion by the robot: a segment bordering robot pixels shows the object in part
//!    and its box is biased towards the camera; while the object is not in the hand and
//!    what is seen still lies in the role's last box seen whole, that box is kept
//!    ([`VisionConfig::keep_occluded_boxes`]). This is the grounder's only state.
//!
//! A prompt without a segment of at least [`VisionConfig::min_support_px`] pixels is not
//! grounded (`None`), never guessed. The depth map is passed through; the features are
//! [`pixel_features`](super::pixel_features).

use std::sync::Mutex;

use async_trait::async_trait;
use gam_core::geometry::{Box2, OrientedBox3, PixelPoint};
use gam_core::nalgebra::{UnitQuaternion, Vector3};
use gam_core::wire::Frame;

use super::{pixel_features, Grounder, GrounderError, Grounding, GroundingInput, Prompt};
use crate::observation::GroundedObject;
use gam_perception::segment::{median, FrameView, PixelInfo, Scratch, ShadedColor};
use gam_perception::{fit_box, grow, FitParams, PerceptionParams, RobotView, Support};

/// Settings of the [`VisionGrounder`].
#[derive(Debug, Clone, PartialEq)]
pub struct VisionConfig {
    /// The settings shared with the segment tracker: table tolerance, colour distance,
    /// region limits, the hand's sphere (a segment seeded within `held_seed_m` of a
    /// closed gripper's TCP is kept within `held_radius_m` of it; any other leaves that
    /// sphere out).
    pub perception: PerceptionParams,
    /// Smallest segment that grounds a prompt, pixels.
    pub min_support_px: usize,
    /// A seed off every object may move to the nearest object pixel this close, pixels.
    pub seed_snap_px: u32,
    /// Size of the flat spot a destination prompt on the table grounds to, metres.
    pub spot_size_m: [f64; 3],
    pub fit: FitParams,
    /// Keep a role's last box seen whole while the robot occludes the object and what is
    /// seen still lies in that box (the box of the visible part of an object under the
    /// hand is biased towards the camera).
    pub keep_occluded_boxes: bool,
    /// A segment with at least this share of its pixels next to robot pixels (or to the
    /// hand's sphere) counts as occluded by the robot.
    pub occluded_share: f32,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            perception: PerceptionParams::default(),
            min_support_px: 12,
            seed_snap_px: 2,
            spot_size_m: [0.05, 0.05, 0.001],
            fit: FitParams::default(),
            keep_occluded_boxes: true,
            occluded_share: 0.02,
        }
    }
}

/// Grounds from pixels and depth alone ("vision"); see the module docs.
#[derive(Debug, Default)]
pub struct VisionGrounder {
    config: VisionConfig,
    scratch: Mutex<Scratch>,
    /// Per role, the last box seen whole.
    memory: Mutex<Vec<(String, OrientedBox3)>>,
}

/// What one prompt's seeds came to.
#[derive(Debug)]
enum Seeds {
    /// Object pixels to grow from.
    Object(Vec<usize>),
    /// The prompt is on the bare table at this pixel.
    Table(usize),
    /// Nothing to ground.
    None,
}

impl VisionGrounder {
    /// The grounder's name.
    pub const NAME: &'static str = "vision";

    pub fn new(config: VisionConfig) -> Self {
        Self { config, scratch: Mutex::new(Scratch::default()), memory: Mutex::new(Vec::new()) }
    }

    pub fn config(&self) -> &VisionConfig {
        &self.config
    }

    /// Forgets the boxes kept for occlusion (see [`VisionConfig::keep_occluded_boxes`]).
    pub fn forget(&self) {
        if let Ok(mut m) = self.memory.lock() {
            m.clear();
        }
    }

    /// Occlusion by the robot: a segment the robot (or what the hand holds) borders is
    /// seen in part, and the box of the part is biased towards the camera. While the
    /// object is not in the hand and what is seen still lies in the role's last box seen
    /// whole, that box stands; a box seen whole becomes the role's last box.
    fn remember(&self, role: &str, b: &mut OrientedBox3, seg: &gam_perception::Segment, held: bool) {
        let cfg = &self.config;
        let Ok(mut memory) = self.memory.lock() else { return };
        let slot = memory.iter().position(|(r, _)| r == role);
        if held || !cfg.keep_occluded_boxes {
            if let Some(k) = slot {
                memory.remove(k);
            }
            return;
        }
        let occluded = seg.occluded_px as f32 >= (cfg.occluded_share * seg.len() as f32).max(4.0);
        if !occluded {
            match slot {
                Some(k) => memory[k].1 = *b,
                None => memory.push((role.to_owned(), *b)),
            }
            return;
        }
        if let Some(k) = slot {
            let kept = memory[k].1.inflated(0.01);
            let inside = seg
                .points
                .iter()
                .filter(|p| {
                    kept.contains(&gam_core::nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
                })
                .count();
            if inside as f32 >= 0.9 * seg.len() as f32 {
                *b = memory[k].1;
            }
        }
    }

    /// Grounds `prompts` on `frame`, leaving out the robot's pixels when `robot` is
    /// given (synchronous; [`Grounder::ground_with`] calls it).
    pub fn ground_frame(
        &self,
        frame: &Frame,
        prompts: &[Prompt],
        robot: Option<&RobotView>,
    ) -> Result<Grounding, GrounderError> {
        let err = |message: String| GrounderError::Backend { grounder: Self::NAME.into(), message };
        let (w, h) = (frame.rgb.width_px as usize, frame.rgb.height_px as usize);
        if frame.rgb.data.len() != w * h * 3 || frame.depth.data.len() != w * h {
            return Err(err(format!(
                "frame {}x{}: rgb has {} values, depth {}",
                w,
                h,
                frame.rgb.data.len(),
                frame.depth.data.len()
            )));
        }
        let mut scratch = self.scratch.lock().map_err(|_| err("scratch buffers poisoned".into()))?;
        scratch.begin_frame(w * h);
        let view = FrameView::estimate(frame, robot.map(|r| &r.mask), self.config.perception.table_tol_m);
        let objects = prompts.iter().map(|p| self.ground_prompt(&view, &mut scratch, p, robot)).collect();
        Ok(Grounding { objects, depth: frame.depth.clone(), features: pixel_features(frame) })
    }

    fn ground_prompt(
        &self,
        view: &FrameView<'_>,
        s: &mut Scratch,
        prompt: &Prompt,
        robot: Option<&RobotView>,
    ) -> Option<GroundedObject> {
        let cfg = &self.config;
        let seeds = match self.seeds(view, s, prompt) {
            Seeds::Object(seeds) => seeds,
            Seeds::Table(i) => return self.table_spot(view, s, prompt, i),
            Seeds::None => return None,
        };
        let model = seed_color(view, s, &seeds)?;
        let mut params = cfg.perception.grow_params();
        if let Some(r) = robot.filter(|r| r.is_holding()) {
            // The hand holds something: a segment seeded on it stays around the TCP; any
            // other (the destination it is lowered into) leaves that sphere out.
            let tcp = r.tcp_base_m.map(|v| v as f32);
            let first = view.pixel(s, seeds[0]).p;
            let d = ((first[0] - tcp[0]).powi(2) + (first[1] - tcp[1]).powi(2) + (first[2] - tcp[2]).powi(2)).sqrt();
            let sphere = Some((tcp, cfg.perception.held_radius_m));
            if d < cfg.perception.held_seed_m {
                params.include_sphere = sphere;
            } else {
                params.exclude_sphere = sphere;
            }
        }
        let seg = grow(view, s, &seeds, &model, &params);
        if seg.len() < cfg.min_support_px.max(3) {
            tracing::debug!(role = %prompt.role, pixels = seg.len(), "vision: no segment under the prompt");
            return None;
        }
        let mut depths: Vec<f32> = seg.pixels.iter().map(|&i| view.pixel(s, i as usize).depth_m).collect();
        // Pixel centres lie inside the outline by up to half a pixel where only a top face
        // bounds the footprint (visible side faces reach the outline exactly).
        let pixel_m = 0.5 * median(&mut depths) / view.cam.fx();
        let held = params.include_sphere.is_some();
        // What the hand holds is in the air whatever its outline says.
        let support = Support {
            touches_table: !held && seg.table_contact_px >= 3,
            hidden_below_z_m: (!held && seg.occluded_in_front_min_z_m.is_finite())
                .then_some(seg.occluded_in_front_min_z_m),
        };
        let mut box_base = fit_box(&seg.points, view.plane.as_ref(), pixel_m, support, &cfg.fit)?;
        self.remember(&prompt.role, &mut box_base, &seg, held);
        let [x0, y0, x1, y1] = seg.bounds;
        let n = seg.len() as f64;
        Some(GroundedObject {
            role: prompt.role.clone(),
            label: prompt.label.clone(),
            box_2d: Box2::new(x0 as f64 - 0.5, y0 as f64 - 0.5, x1 as f64 + 0.5, y1 as f64 + 0.5),
            box_base,
            score: n / (n + 100.0),
        })
    }

    /// The prompt's seeds (see the module docs, step 1).
    fn seeds(&self, view: &FrameView<'_>, s: &mut Scratch, prompt: &Prompt) -> Seeds {
        let (w, h) = (view.width as u32, view.height as u32);
        let mut pixels: Vec<(u32, u32)> = prompt.points.iter().filter_map(|p| p.pixel(w, h)).collect();
        let bounds = if prompt.points.is_empty() {
            prompt.box_2d.filter(|b| b.is_valid()).map(|b| {
                if let Some(c) = b.center().pixel(w, h) {
                    pixels.push(c);
                }
                let px = |v: f64, hi: u32| ((v + 0.5).floor().max(0.0) as u32).min(hi.saturating_sub(1));
                [px(b.x0_px + 0.5, w), px(b.y0_px + 0.5, h), px(b.x1_px - 0.5, w), px(b.y1_px - 0.5, h)]
            })
        } else {
            None
        };
        let mut objects = Vec::new();
        let mut table = None;
        for &(c, r) in &pixels {
            let i = view.index(c as usize, r as usize);
            let info = view.pixel(s, i);
            if info.object() {
                objects.push(i);
            } else if info.table() && table.is_none() {
                table = Some(i);
            }
        }
        if !objects.is_empty() {
            return Seeds::Object(objects);
        }
        if let (Some(i), "destination") = (table, prompt.role.as_str()) {
            return Seeds::Table(i);
        }
        // Snap: the nearest object pixel (within the box, for box prompts).
        let reach = match bounds {
            Some([x0, y0, x1, y1]) => (x1 - x0).max(y1 - y0) / 2 + 1,
            None => self.config.seed_snap_px,
        };
        let mut best: Option<(u32, usize)> = None;
        for &(c, r) in &pixels {
            let (c0, r0) = (c.saturating_sub(reach), r.saturating_sub(reach));
            let (c1, r1) = ((c + reach).min(w - 1), (r + reach).min(h - 1));
            for y in r0..=r1 {
                for x in c0..=c1 {
                    if bounds.is_some_and(|[bx0, by0, bx1, by1]| x < bx0 || x > bx1 || y < by0 || y > by1) {
                        continue;
                    }
                    let d2 = x.abs_diff(c).pow(2) + y.abs_diff(r).pow(2);
                    if best.is_some_and(|b| b.0 <= d2) {
                        continue;
                    }
                    let i = view.index(x as usize, y as usize);
                    if view.pixel(s, i).object() {
                        best = Some((d2, i));
                    }
                }
            }
        }
        match best {
            Some((_, i)) => Seeds::Object(vec![i]),
            None => Seeds::None,
        }
    }

    /// A flat spot on the table at pixel `i`.
    fn table_spot(&self, view: &FrameView<'_>, s: &mut Scratch, prompt: &Prompt, i: usize) -> Option<GroundedObject> {
        let info: PixelInfo = view.pixel(s, i);
        let p = prompt
            .points
            .first()
            .copied()
            .unwrap_or_else(|| PixelPoint::new((i % view.width) as f64, (i / view.width) as f64));
        let at = view.frame.camera().backproject_base(p, f64::from(info.depth_m));
        if !at.coords.iter().all(|v| v.is_finite()) {
            return None;
        }
        Some(GroundedObject {
            role: prompt.role.clone(),
            label: prompt.label.clone(),
            box_2d: Box2::new(p.x_px - 8.0, p.y_px - 8.0, p.x_px + 8.0, p.y_px + 8.0),
            box_base: OrientedBox3::new(at.coords, Vector3::from(self.config.spot_size_m), UnitQuaternion::identity()),
            score: 1.0,
        })
    }
}

/// The component-wise median colour of the object pixels in the 3 x 3 neighbourhoods of
/// `seeds`.
pub(crate) fn seed_color(view: &FrameView<'_>, s: &mut Scratch, seeds: &[usize]) -> Option<ShadedColor> {
    let mut colors = Vec::new();
    for &i in seeds {
        let (x, y) = (i % view.width, i / view.width);
        for yy in y.saturating_sub(1)..=(y + 1).min(view.height - 1) {
            for xx in x.saturating_sub(1)..=(x + 1).min(view.width - 1) {
                let info = view.pixel(s, view.index(xx, yy));
                if info.object() {
                    colors.push(info.color);
                }
            }
        }
    }
    ShadedColor::summarize(&colors)
}

#[async_trait]
impl Grounder for VisionGrounder {
    fn name(&self) -> &str {
        Self::NAME
    }

    fn begin_goal(&self, _goal_id: &str) {
        self.forget();
    }

    async fn ground(&self, frame: &Frame, prompts: &[Prompt]) -> Result<Grounding, GrounderError> {
        self.ground_frame(frame, prompts, None)
    }

    async fn ground_with(&self, input: GroundingInput<'_>) -> Result<Grounding, GrounderError> {
        self.ground_frame(input.frame, input.prompts, input.robot)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
pub(crate) mod tests {
    use super::*;
    use gam_core::wire::{Appearance, ObjectKind};
    use gam_perception::test_scenes::*;

    fn prompt(role: &str, points: Vec<PixelPoint>) -> Prompt {
        Prompt { role: role.into(), label: role.into(), points, box_2d: None }
    }

    fn ground_one(frame: &Frame, p: Prompt, robot: Option<&RobotView>) -> Option<GroundedObject> {
        VisionGrounder::default().ground_frame(frame, &[p], robot).unwrap().objects.remove(0)
    }

    /// Centre error (m), yaw error mod 90 (rad), footprint extents error (m, sorted), height error (m).
    fn errors(g: &OrientedBox3, t: &OrientedBox3) -> (f64, f64, f64, f64) {
        let c = (g.center() - t.center()).norm();
        let yaw = yaw_error_mod_90(yaw_of(&g.rotation()), yaw_of(&t.rotation()));
        let mut ge = [g.extents().x, g.extents().y];
        let mut te = [t.extents().x, t.extents().y];
        ge.sort_by(f64::total_cmp);
        te.sort_by(f64::total_cmp);
        let e = (ge[0] - te[0]).abs().max((ge[1] - te[1]).abs());
        (c, yaw, e, (g.extents().z - t.extents().z).abs())
    }

    #[test]
    fn vision_grounds_blocks_within_1cm_and_10_degrees_on_a_clean_frame() {
        let blocks = [
            block("a", RED, [0.42, 0.12], 0.3),
            block("b", GREEN, [0.38, -0.05], -0.2),
            block("c", BLUE, [0.55, -0.2], 0.7),
            block("d", YELLOW, [0.6, 0.25], 0.0),
            obj("e", ObjectKind::Block, [235, 120, 30], [0.05, 0.03, 0.045], [0.5, 0.02], 1.1),
        ];
        let mut w = world(&scene(blocks.to_vec(), Appearance::default()));
        let frame = w.render_now();
        let robot = robot_view(&w, &frame);
        for b in &blocks {
            let t = truth(&w, &b.id);
            let p = visible_point(&frame, t.instance_id).unwrap();
            let g = ground_one(&frame, prompt("object", vec![p]), Some(&robot)).expect("grounded");
            let (c, yaw, e, hz) = errors(&g.box_base, &t.box_base);
            eprintln!(
                "{}: centre {:.1} mm, yaw {:.1} deg, extents {:.1} mm, height {:.1} mm, box {:?}",
                b.id,
                c * 1e3,
                yaw.to_degrees(),
                e * 1e3,
                hz * 1e3,
                g.box_base
            );
            assert!(c < 0.01, "{}: centre off by {c}", b.id);
            assert!(yaw < 10f64.to_radians(), "{}: yaw off by {}", b.id, yaw.to_degrees());
            assert!(e < 0.01 && hz < 0.01, "{}: extents off by {e}, height by {hz}", b.id);
            let inst = frame.instance.as_ref().unwrap();
            let tb = {
                let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
                for (i, &v) in inst.data.iter().enumerate() {
                    if v == t.instance_id {
                        let (x, y) = ((i % 640) as f64, (i / 640) as f64);
                        x0 = x0.min(x - 0.5);
                        y0 = y0.min(y - 0.5);
                        x1 = x1.max(x + 0.5);
                        y1 = y1.max(y + 0.5);
                    }
                }
                Box2::new(x0, y0, x1, y1)
            };
            assert!(g.box_2d.iou(&tb) > 0.8, "{}: 2D box {:?} vs {:?}", b.id, g.box_2d, tb);
        }
    }

    #[test]
    fn vision_grounds_containers_whole_footprint_and_rim() {
        let objects = vec![
            obj("bowl", ObjectKind::Bowl, RED, [0.15, 0.15, 0.06], [0.62, -0.22], 0.0),
            obj("bin", ObjectKind::Bin, GRAY, [0.22, 0.18, 0.12], [0.55, 0.2], 0.25),
            block("in_bowl", GREEN, [0.62, -0.22], 0.4),
            block("red", RED, [0.4, 0.0], 0.2),
            obj("plate", ObjectKind::Plate, GREEN, [0.12, 0.12, 0.012], [0.42, -0.2], 0.0),
            obj("ball", ObjectKind::Ball, YELLOW, [0.045, 0.045, 0.045], [0.35, -0.35], 0.0),
        ];
        let mut w = world(&scene(objects, Appearance::default()));
        let frame = w.render_now();
        let robot = robot_view(&w, &frame);
        for id in ["bowl", "bin", "plate", "ball"] {
            let t = truth(&w, id);
            assert!(instance_pixels(&frame, t.instance_id) > 300, "{id} is hidden: test setup");
            let p = visible_point(&frame, t.instance_id).unwrap();
            let g = ground_one(&frame, prompt("destination", vec![p]), Some(&robot)).expect("grounded");
            let (c, yaw, e, hz) = errors(&g.box_base, &t.box_base);
            eprintln!(
                "{id}: centre {:.1} mm, yaw {:.1} deg, extents {:.1} mm, height {:.1} mm, box {:?}",
                c * 1e3,
                yaw.to_degrees(),
                e * 1e3,
                hz * 1e3,
                g.box_base
            );
            assert!(c < 0.015, "{id}: centre off by {c}");
            assert!(e < 0.015, "{id}: footprint off by {e}");
            assert!(hz < 0.01, "{id}: height off by {hz}");
        }
    }

    #[test]
    fn vision_table_prompt_is_a_flat_spot_and_robot_prompt_is_none() {
        let mut w = world(&scene(vec![block("red", RED, [0.45, 0.1], 0.0)], Appearance::default()));
        let frame = w.render_now();
        let robot = robot_view(&w, &frame);
        let spot = gam_core::nalgebra::Point3::new(0.5, -0.15, 0.0);
        let (p, _) = frame.camera().project_base(&spot).unwrap();
        let g = ground_one(&frame, prompt("destination", vec![p]), Some(&robot)).expect("a spot");
        let c = g.box_base.center();
        eprintln!("spot {c:?} extents {:?}", g.box_base.extents());
        assert!((c - spot.coords).norm() < 0.005, "{c:?}");
        assert!(g.box_base.extents().z < 0.011 && (g.box_base.extents().x - 0.05).abs() < 1e-9);
        // The same point as an object prompt: nothing there.
        assert!(ground_one(&frame, prompt("object", vec![p]), Some(&robot)).is_none());
        // A prompt on the robot: not grounded.
        let inst = frame.instance.as_ref().unwrap();
        let on_robot: Vec<PixelPoint> = (0..inst.data.len())
            .filter(|&i| inst.data[i] == gam_sim::world::ROBOT_INSTANCE_ID)
            .step_by(97)
            .map(|i| PixelPoint::new((i % 640) as f64, (i / 640) as f64))
            .collect();
        assert!(on_robot.len() > 20);
        for p in on_robot {
            for role in ["object", "destination"] {
                let g = ground_one(&frame, prompt(role, vec![p]), Some(&robot));
                assert!(g.is_none(), "{role} prompt on the robot at {p:?} grounded: {g:?}");
            }
        }
        // A box prompt (no points) seeds from the box centre, or the object pixel nearest it.
        let t = truth(&w, "red");
        let b = ground_one(&frame, prompt("object", vec![visible_point(&frame, t.instance_id).unwrap()]), Some(&robot))
            .unwrap();
        let boxed = Prompt { role: "object".into(), label: "red".into(), points: vec![], box_2d: Some(b.box_2d) };
        let g = ground_one(&frame, boxed, Some(&robot)).expect("box prompt grounded");
        assert!((g.box_base.center() - t.box_base.center()).norm() < 0.01, "{g:?}");
        // Nothing valid under the prompt: not grounded.
        let mut blank = frame.clone();
        blank.depth.data.iter_mut().for_each(|d| *d = f32::NAN);
        let p = visible_point(&frame, truth(&w, "red").instance_id).unwrap();
        assert!(ground_one(&blank, prompt("object", vec![p]), Some(&robot)).is_none());
        // The vision grounder never reads the instance ids.
        let mut no_ids = frame.clone();
        no_ids.instance = None;
        assert!(ground_one(&no_ids, prompt("object", vec![p]), Some(&robot)).is_some());
    }

    #[test]
    fn vision_grounds_a_block_under_a_dim_warm_light() {
        let blocks = vec![
            block("red", RED, [0.45, 0.1], 0.3),
            block("blue", BLUE, [0.5, -0.15], -0.4),
            block("green", GREEN, [0.38, -0.02], 0.1),
            obj("cyl", ObjectKind::Cylinder, [235, 120, 30], [0.04, 0.04, 0.05], [0.6, 0.05], 0.0),
        ];
        let mut w = world(&scene(blocks, dim_warm()));
        let frame = w.render_now();
        let robot = robot_view(&w, &frame);
        for id in ["red", "blue", "green", "cyl"] {
            let t = truth(&w, id);
            let p = visible_point(&frame, t.instance_id).unwrap();
            let g = ground_one(&frame, prompt("object", vec![p]), Some(&robot)).expect("grounded");
            let (c, yaw, e, hz) = errors(&g.box_base, &t.box_base);
            eprintln!(
                "dim {id}: centre {:.1} mm, yaw {:.1} deg, extents {:.1} mm, height {:.1} mm",
                c * 1e3,
                yaw.to_degrees(),
                e * 1e3,
                hz * 1e3
            );
            assert!(c < 0.015, "{id}: centre off by {c}");
            assert!(hz < 0.01 && e < 0.015, "{id}: extents off by {e}, height by {hz}");
        }
    }

    /// A layout of `objects` (kind, colour, size) at random free places, yaw random.
    pub(crate) fn random_layout(
        seed: u64,
        objects: &[(&str, ObjectKind, [u8; 3], [f64; 3])],
    ) -> Vec<gam_core::wire::ObjectSpec> {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let mut placed: Vec<([f64; 2], f64)> = Vec::new();
        let mut out = Vec::new();
        for (id, kind, rgb, size) in objects {
            let r = 0.5 * size[0].hypot(size[1]);
            for _ in 0..500 {
                let xy = [rng.gen_range(0.34..0.66), rng.gen_range(-0.34..0.34)];
                if placed.iter().all(|(p, q)| (p[0] - xy[0]).hypot(p[1] - xy[1]) > r + q + 0.04) {
                    placed.push((xy, r));
                    out.push(obj(id, *kind, *rgb, *size, xy, rng.gen_range(-0.8..0.8)));
                    break;
                }
            }
        }
        out
    }

    /// Grounds every object of random OOD scenes from the planners' point; returns the
    /// failures (scene seed, object, errors) and the number of groundings.
    pub(crate) const SWEEP_OBJECTS: [(&str, ObjectKind, [u8; 3], [f64; 3]); 8] = [
        ("block_a", ObjectKind::Block, RED, [0.04, 0.04, 0.04]),
        ("block_b", ObjectKind::Block, GREEN, [0.04, 0.04, 0.04]),
        ("block_c", ObjectKind::Block, [130, 50, 170], [0.045, 0.045, 0.04]),
        ("block_d", ObjectKind::Block, YELLOW, [0.04, 0.04, 0.04]),
        ("cyl", ObjectKind::Cylinder, [235, 120, 30], [0.04, 0.04, 0.05]),
        ("bowl", ObjectKind::Bowl, BLUE, [0.15, 0.15, 0.06]),
        ("cup", ObjectKind::Cup, WHITE, [0.07, 0.07, 0.07]),
        ("bin", ObjectKind::Bin, GRAY, [0.22, 0.18, 0.12]),
    ];

    /// Returns the failures, the number of groundings and the largest centre error per kind.
    fn ood_sweep(seeds: std::ops::Range<u64>) -> (Vec<String>, usize, std::collections::BTreeMap<String, f64>) {
        let objects = SWEEP_OBJECTS;
        let mut worst = std::collections::BTreeMap::new();
        let colours: Vec<[u8; 3]> = objects.iter().map(|o| o.2).collect();
        let (mut failures, mut n) = (Vec::new(), 0);
        for seed in seeds {
            let mut w = world(&scene(random_layout(seed, &objects), ood_appearance(seed, &colours)));
            let frame = w.render_now();
            let robot = robot_view(&w, &frame);
            for (id, kind, _, _) in &objects {
                let Some(t) = w.objects().into_iter().find(|o| o.id == *id) else { continue };
                let Some(p) = visible_point(&frame, t.instance_id) else { continue };
                if instance_pixels(&frame, t.instance_id) < 150 {
                    continue; // mostly hidden behind another object
                }
                n += 1;
                let role = if matches!(kind, ObjectKind::Bowl | ObjectKind::Bin) { "destination" } else { "object" };
                let g = ground_one(&frame, prompt(role, vec![p]), Some(&robot));
                let Some(g) = g else {
                    failures.push(format!("seed {seed} {id}: not grounded"));
                    continue;
                };
                let (c, yaw, e, hz) = errors(&g.box_base, &t.box_base);
                worst.entry(format!("{kind:?}")).and_modify(|w: &mut f64| *w = w.max(c)).or_insert(c);
                let (tol_c, tol_e) = match kind {
                    ObjectKind::Block => (0.015, 0.015),
                    ObjectKind::Bowl | ObjectKind::Bin => (0.02, 0.02),
                    _ => (0.015, 0.015),
                };
                let yaw_bad = *kind == ObjectKind::Block && yaw > 10f64.to_radians();
                if c > tol_c || e > tol_e || hz > 0.01 || yaw_bad {
                    failures.push(format!(
                        "seed {seed} {id}: centre {:.1} mm, yaw {:.1} deg, extents {:.1} mm, height {:.1} mm ({:?})",
                        c * 1e3,
                        yaw.to_degrees(),
                        e * 1e3,
                        hz * 1e3,
                        w.objects().iter().find(|o| o.id == *id).map(|o| o.pose.translation_m)
                    ));
                }
            }
        }
        (failures, n, worst)
    }

    #[test]
    fn vision_grounds_objects_in_random_ood_scenes() {
        let (failures, n, worst) = ood_sweep(0..6);
        for f in &failures {
            eprintln!("{f}");
        }
        eprintln!("{} of {n} groundings off; largest centre error per kind (m): {worst:?}", failures.len());
        assert!(failures.len() * 20 <= n, "{} of {n} groundings off: {failures:?}", failures.len());
    }

    #[test]
    #[ignore = "a longer sweep; prints the failure rate"]
    fn vision_ood_sweep_long() {
        let (failures, n, worst) = ood_sweep(0..60);
        for f in &failures {
            eprintln!("{f}");
        }
        eprintln!("ood sweep: {} of {n} groundings off; largest centre error per kind (m): {worst:?}", failures.len());
    }

    /// The benchmark scene: the sorting layout (three bowls, four blocks, a cylinder).
    pub(crate) fn sorting_scene() -> gam_core::wire::SceneSpec {
        let bowl = [0.15, 0.15, 0.06];
        scene(
            vec![
                obj("bowl_red", ObjectKind::Bowl, RED, bowl, [0.62, -0.25], 0.0),
                obj("bowl_green", ObjectKind::Bowl, GREEN, bowl, [0.66, 0.0], 0.0),
                obj("bowl_blue", ObjectKind::Bowl, BLUE, bowl, [0.62, 0.25], 0.0),
                block("block_red", RED, [0.42, 0.12], 0.3),
                block("block_green", GREEN, [0.38, -0.05], -0.2),
                block("block_blue", BLUE, [0.45, -0.18], 0.1),
                block("block_yellow", YELLOW, [0.36, 0.26], 0.0),
                obj("cyl", ObjectKind::Cylinder, RED, [0.04, 0.04, 0.05], [0.5, 0.05], 0.0),
            ],
            Appearance::default(),
        )
    }

    #[test]
    #[ignore = "timing; run in release with --ignored --nocapture"]
    fn vision_timing() {
        let mut w = world(&sorting_scene());
        let frame = w.render_now();
        let robot = robot_view(&w, &frame);
        let prompts = [
            prompt("object", vec![visible_point(&frame, truth(&w, "block_red").instance_id).unwrap()]),
            prompt("destination", vec![visible_point(&frame, truth(&w, "bowl_green").instance_id).unwrap()]),
        ];
        let g = VisionGrounder::default();
        let mut robot_model = gam_core::robot::RobotModel::panda().unwrap();
        let s = w.state();
        let (mut ground_ms, mut mask_ms, mut view_ms, mut feat_ms) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..41 {
            let t0 = std::time::Instant::now();
            std::hint::black_box(FrameView::estimate(&frame, Some(&robot.mask), 0.003));
            view_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            let t0 = std::time::Instant::now();
            std::hint::black_box(pixel_features(&frame));
            feat_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            let t0 = std::time::Instant::now();
            let out = g.ground_frame(&frame, &prompts, Some(&robot)).unwrap();
            ground_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            assert!(out.objects.iter().all(Option::is_some));
            let t0 = std::time::Instant::now();
            let v = RobotView::compute(&mut robot_model, &frame.camera(), &s.q_rad, s.gripper_width_m, 0.005);
            mask_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            assert!(v.mask.covered_px() > 0);
        }
        for v in [&mut ground_ms, &mut mask_ms, &mut view_ms, &mut feat_ms] {
            v.sort_by(f64::total_cmp);
        }
        eprintln!(
            "vision_timing: of which white balance + table plane {:.3} ms, pixel features {:.3} ms (medians)",
            view_ms[20], feat_ms[20]
        );
        eprintln!(
            "vision_timing: grounding 2 prompts on 640x480: median {:.3} ms (min {:.3}, max {:.3}); robot view: median {:.3} ms",
            ground_ms[20], ground_ms[0], ground_ms[40], mask_ms[20]
        );
    }
}
