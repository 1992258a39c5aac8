//! The "segment" tracker: it follows the object under each point as a segment (colour,
//! depth, table plane and robot pixels, with the grounder's region growing,
//! [`gam_perception::grow`]), so that it keeps an object while the gripper carries it
//! and the fingers cover part of it, and it says honestly when the object is gone.
//!
//! Reinit. The tracker keeps the frame's white balance and table plane. Each point is
//! classified by the pixel under it:
//! - on an object (valid depth, above the table, not the robot): its segment is grown
//!   from the point and the tracker learns the segment's mean colour, its pixel count
//!   (the reference support), its footprint radius, its base-frame centroid and the
//!   point's pixel offset from the segment's centroid;
//! - on the table plane: a background point, a fixed pixel with the table's depth there;
//! - on the robot or on invalid depth: nothing it could follow; never visible.
//!
//! Update (object points). The segment's motion is predicted: with the gripper closed on
//! something and the TCP within [`SegmentConfig::attach_distance_m`] of the object on the
//! previous frame, the object moves with the TCP (its displacement, projected); without a
//! robot view, constant velocity in the image; otherwise it stays. A window around the
//! prediction is searched for pixels of the model colour whose base-frame point lies
//! within the object's reach of the predicted position; the region grown from the nearest
//! of them (and from those on pieces of the object an occluder split off) is the object
//! now: bounded to the object's footprint radius around the prediction, the robot's
//! pixels left out, and while the gripper holds something, kept within
//! [`PerceptionParams::held_radius_m`] of the TCP for the object in the hand and kept out of
//! that sphere for any other (a destination never takes the carried object). The point moves with the segment's centroid plus its offset and is put on the
//! segment pixel nearest to that position. Occlusion: while the segment keeps at least
//! [`SegmentConfig::visible_fraction`] of the reference support the point follows the
//! visible part; below that it is not visible and holds its last position; after
//! [`SegmentConfig::lost_after_frames`] such frames in a row it is lost and stays lost
//! (not visible) until the next reinit.
//!
//! Update (background points). The pixel never moves. It is visible exactly while the
//! depth there is the table's (within [`SegmentConfig::background_depth_tol_m`]) and not
//! the robot's: an arm or a carried object passing in front hides it; it does not drag
//! it.
//!
//! `error`: for object points the share of the reference support not matched, percent
//! (0 = all seen, 100 = nothing); for background points the depth change at the pixel,
//! millimetres (at most 1000).

use std::sync::Arc;

use gam_core::nalgebra::Point3;
use gam_core::wire::Frame;
use gam_core::PixelPoint;

use super::{check_points_inside, check_rgb, LabelledPoint, TrackedPoint, Tracker, TrackerError};
use crate::grounder::vision::seed_color;
use gam_perception::segment::{matches, ColorSpace, FrameView, GrowParams, Scratch, ShadedColor, TablePlane};
use gam_perception::{grow, PerceptionParams, RobotView};

/// Settings of the [`SegmentTracker`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentConfig {
    /// The settings shared with the vision grounder: table tolerance, colour distance,
    /// region limits (`max_radius_m` bounds an object's segment at reinit), the hand's
    /// sphere (a point given within `held_seed_m` of a closed gripper's TCP is on what it
    /// holds, which lies within `held_radius_m` of the TCP; other objects leave that
    /// sphere out).
    pub perception: PerceptionParams,
    /// Below this share of the reference support an object point is not visible.
    pub visible_fraction: f32,
    /// Below this many pixels an object point is not visible.
    pub min_support_px: usize,
    /// Frames in a row without the object after which its point is lost.
    pub lost_after_frames: u32,
    /// Search window around the prediction beyond the object's own radius, pixels.
    pub search_margin_px: f32,
    /// A closed gripper whose TCP is this close to an object's mean visible point holds
    /// it, metres.
    pub attach_distance_m: f32,
    /// How far an object may be from its predicted position, metres: static, in the
    /// hand, or predicted from image velocity alone.
    pub reach_static_m: f32,
    pub reach_held_m: f32,
    pub reach_free_m: f32,
    /// A background point is visible while the depth there is within this of the table's.
    pub background_depth_tol_m: f32,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        Self {
            perception: PerceptionParams::default(),
            visible_fraction: 0.08,
            min_support_px: 6,
            lost_after_frames: 3,
            search_margin_px: 24.0,
            attach_distance_m: 0.045,
            reach_static_m: 0.04,
            reach_held_m: 0.08,
            reach_free_m: 0.15,
            background_depth_tol_m: 0.01,
        }
    }
}

/// What a point follows.
#[derive(Debug, Clone)]
enum Anchor {
    Object(ObjectModel),
    /// A fixed pixel on the table, with the depth the table had there.
    Background {
        index: usize,
        depth_m: f32,
    },
    /// Given on the robot or on invalid depth: never visible.
    Nothing,
}

/// What the tracker knows of an object.
#[derive(Debug, Clone)]
struct ObjectModel {
    color: ShadedColor,
    reference_px: usize,
    radius_m: f32,
    radius_px: f64,
    /// The point minus the segment centroid at reinit, pixels.
    offset_px: [f64; 2],
    centroid_px: [f64; 2],
    velocity_px: [f64; 2],
    /// Mean base-frame point of the segment, metres.
    position_m: [f32; 3],
    unseen: u32,
    lost: bool,
}

#[derive(Debug, Clone)]
struct Track {
    out: TrackedPoint,
    anchor: Anchor,
}

/// What following an object on a frame needs besides the frame and the object.
#[derive(Debug, Clone, Copy)]
struct Follow<'a> {
    config: &'a SegmentConfig,
    params: GrowParams,
    /// The robot on this frame.
    robot: Option<&'a RobotView>,
    /// The robot on the previous frame.
    before: Option<RobotBefore>,
}

/// The robot as of the previous frame: TCP and whether the gripper held something.
#[derive(Debug, Clone, Copy)]
struct RobotBefore {
    tcp_m: [f64; 3],
    holding: bool,
}

/// The segment tracker ("segment"); see the module docs.
#[derive(Debug)]
pub struct SegmentTracker {
    config: SegmentConfig,
    colors: Option<ColorSpace>,
    plane: Option<TablePlane>,
    size: (u32, u32),
    tracks: Vec<Track>,
    robot: Option<Arc<RobotView>>,
    robot_before: Option<RobotBefore>,
    scratch: Scratch,
}

impl Default for SegmentTracker {
    fn default() -> Self {
        Self::new(SegmentConfig::default())
    }
}

impl SegmentTracker {
    /// The tracker's name.
    pub const NAME: &'static str = "segment";

    pub fn new(config: SegmentConfig) -> Self {
        Self {
            config,
            colors: None,
            plane: None,
            size: (0, 0),
            tracks: Vec::new(),
            robot: None,
            robot_before: None,
            scratch: Scratch::default(),
        }
    }

    pub fn config(&self) -> &SegmentConfig {
        &self.config
    }

    fn check_depth(frame: &Frame) -> Result<(), TrackerError> {
        let n = frame.rgb.pixel_count();
        if frame.depth.data.len() != n
            || (frame.depth.width_px, frame.depth.height_px) != (frame.rgb.width_px, frame.rgb.height_px)
        {
            return Err(TrackerError::MalformedFrame(format!(
                "depth {}x{} with {} values for rgb {}x{}",
                frame.depth.width_px,
                frame.depth.height_px,
                frame.depth.data.len(),
                frame.rgb.width_px,
                frame.rgb.height_px
            )));
        }
        Ok(())
    }

    /// The anchor of a point given on `view`.
    fn anchor_at(&mut self, view: &FrameView<'_>, p: PixelPoint, robot: Option<&RobotView>) -> Anchor {
        let Some((c, r)) = p.pixel(view.width as u32, view.height as u32) else {
            return Anchor::Nothing;
        };
        let i = view.index(c as usize, r as usize);
        let info = view.pixel(&mut self.scratch, i);
        if info.table() {
            return Anchor::Background { index: i, depth_m: info.depth_m };
        }
        if !info.object() {
            return Anchor::Nothing;
        }
        let Some(model) = seed_color(view, &mut self.scratch, &[i]) else {
            return Anchor::Nothing;
        };
        let mut params = self.config.perception.grow_params();
        if let Some(r) = robot.filter(|r| r.is_holding()) {
            let tcp = r.tcp_base_m.map(|v| v as f32);
            let sphere = Some((tcp, self.config.perception.held_radius_m));
            if dist3(info.p, tcp) < self.config.perception.held_seed_m {
                params.include_sphere = sphere;
            } else {
                params.exclude_sphere = sphere;
            }
        }
        let seg = grow(view, &mut self.scratch, &[i], &model, &params);
        if seg.is_empty() {
            return Anchor::Nothing;
        }
        let n = seg.len() as f32;
        let mean = seg.points.iter().fold([0f32; 3], |s, q| [s[0] + q[0] / n, s[1] + q[1] / n, s[2] + q[2] / n]);
        let mut radii: Vec<f32> = seg.points.iter().map(|q| (q[0] - mean[0]).hypot(q[1] - mean[1])).collect();
        let radius_m = gam_perception::segment::percentile(&mut radii, 0.95).max(0.01);
        let radius_px = seg
            .pixels
            .iter()
            .map(|&k| {
                let (x, y) = ((k as usize % view.width) as f64, (k as usize / view.width) as f64);
                (x - seg.centroid_px[0]).hypot(y - seg.centroid_px[1])
            })
            .fold(1.0, f64::max);
        Anchor::Object(ObjectModel {
            color: seg.color,
            reference_px: seg.len(),
            radius_m,
            radius_px,
            offset_px: [p.x_px - seg.centroid_px[0], p.y_px - seg.centroid_px[1]],
            centroid_px: seg.centroid_px,
            velocity_px: [0.0; 2],
            position_m: mean,
            unseen: 0,
            lost: false,
        })
    }

    /// Follows one object into `view`, updating its model and its point.
    fn follow(ctx: &Follow<'_>, view: &FrameView<'_>, s: &mut Scratch, m: &mut ObjectModel, out: &mut TrackedPoint) {
        let Follow { config, params, robot, before } = *ctx;
        let camera = view.frame.camera();
        // In the hand: the gripper holds something and the object was at the TCP (now or
        // on the previous frame); it moves with the TCP when it was already held then.
        let near = |tcp: [f64; 3]| dist3(m.position_m, tcp.map(|v| v as f32)) < config.attach_distance_m;
        let in_hand = robot.is_some_and(|r| {
            r.is_holding() && (near(r.tcp_base_m) || before.is_some_and(|b| b.holding && near(b.tcp_m)))
        });
        let held = in_hand && before.is_some_and(|b| b.holding && near(b.tcp_m));
        let (pred_m, pred_px, reach_m, window_px) = match (robot, before) {
            (Some(now), Some(b)) if held => {
                let d =
                    [now.tcp_base_m[0] - b.tcp_m[0], now.tcp_base_m[1] - b.tcp_m[1], now.tcp_base_m[2] - b.tcp_m[2]];
                let from =
                    Point3::new(f64::from(m.position_m[0]), f64::from(m.position_m[1]), f64::from(m.position_m[2]));
                let to = Point3::new(from.x + d[0], from.y + d[1], from.z + d[2]);
                let shift = match (camera.project_base(&from), camera.project_base(&to)) {
                    (Some((a, _)), Some((b, _))) => [b.x_px - a.x_px, b.y_px - a.y_px],
                    _ => [0.0; 2],
                };
                let pred_m = [to.x as f32, to.y as f32, to.z as f32];
                let pred_px = [m.centroid_px[0] + shift[0], m.centroid_px[1] + shift[1]];
                (pred_m, pred_px, config.reach_held_m, 1.5 * m.radius_px + f64::from(config.search_margin_px) + 16.0)
            }
            (Some(_), _) => {
                (m.position_m, m.centroid_px, config.reach_static_m, m.radius_px + f64::from(config.search_margin_px))
            }
            (None, _) => {
                let v = m.velocity_px;
                let pred_px = [m.centroid_px[0] + v[0], m.centroid_px[1] + v[1]];
                let window = m.radius_px + f64::from(config.search_margin_px) + 1.5 * v[0].hypot(v[1]);
                (m.position_m, pred_px, config.reach_free_m, window.min(200.0))
            }
        };
        let mut params = GrowParams {
            origin_xy_m: Some([pred_m[0], pred_m[1]]),
            max_radius_m: 1.2 * m.radius_m + 0.01 + if held { 0.01 } else { 0.0 },
            ..params
        };
        if let Some(r) = robot.filter(|r| r.is_holding()) {
            let tcp = r.tcp_base_m.map(|v| v as f32);
            if in_hand {
                // What the hand holds lies around the TCP.
                params.include_sphere = Some((tcp, config.perception.held_radius_m));
            } else {
                // Anything else leaves out the hand and what it holds.
                params.exclude_sphere = Some((tcp, config.perception.held_radius_m));
            }
        }
        // Candidate seeds: matching pixels in the window whose base-frame point lies within
        // reach of the prediction, nearest to the predicted centroid first.
        let (w, h) = (view.width as i64, view.height as i64);
        let (cx, cy) = (pred_px[0].round() as i64, pred_px[1].round() as i64);
        let r = window_px.ceil() as i64;
        let reach2 = (reach_m + m.radius_m).powi(2);
        let mut seeds: Vec<(f64, usize)> = Vec::new();
        // Large objects need no dense search: every second pixel finds them.
        let stride = if r > 48 { 2 } else { 1 };
        for y in ((cy - r).max(0)..=(cy + r).min(h - 1)).step_by(stride) {
            for x in ((cx - r).max(0)..=(cx + r).min(w - 1)).step_by(stride) {
                let i = (y * w + x) as usize;
                if !matches(view, s, i, &m.color, &params) {
                    continue;
                }
                let q = view.pixel(s, i).p;
                if dist3_sq(q, pred_m) > reach2 {
                    continue;
                }
                let d = (x as f64 - pred_px[0]).hypot(y as f64 - pred_px[1]);
                seeds.push((d, i));
            }
        }
        seeds.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        // The component of the nearest candidate, and the pieces (split by an occluder)
        // whose candidates lie within the object's own pixel radius of the prediction and
        // within its own size of the predicted position.
        let near2 = (m.radius_m + 0.01).powi(2);
        let seed_ix: Vec<usize> = seeds
            .iter()
            .enumerate()
            .filter(|(k, (d, i))| *k == 0 || (*d <= m.radius_px && dist3_sq(view.pixel(s, *i).p, pred_m) <= near2))
            .map(|(_, (_, i))| *i)
            .collect();
        let seg = grow(view, s, &seed_ix, &m.color, &params);
        let need = config.min_support_px.max((config.visible_fraction * m.reference_px as f32).ceil() as usize);
        let share = (seg.len() as f32 / m.reference_px.max(1) as f32).min(1.0);
        if seg.len() < need {
            m.unseen += 1;
            if m.unseen >= config.lost_after_frames {
                m.lost = true;
                tracing::debug!(label = %out.label, "segment: point lost");
            }
            out.visible = false;
            out.error = 100.0 * (1.0 - share);
            return;
        }
        let old = m.centroid_px;
        m.velocity_px = [seg.centroid_px[0] - old[0], seg.centroid_px[1] - old[1]];
        m.centroid_px = seg.centroid_px;
        let n = seg.len() as f32;
        m.position_m = seg.points.iter().fold([0f32; 3], |a, q| [a[0] + q[0] / n, a[1] + q[1] / n, a[2] + q[2] / n]);
        m.unseen = 0;
        let target = [seg.centroid_px[0] + m.offset_px[0], seg.centroid_px[1] + m.offset_px[1]];
        let mut best = (f64::INFINITY, target);
        for &k in &seg.pixels {
            let (x, y) = ((k as usize % view.width) as f64, (k as usize / view.width) as f64);
            let d = (x - target[0]).hypot(y - target[1]);
            if d < best.0 {
                best = (d, [x, y]);
            }
            if d < 0.5 {
                break;
            }
        }
        // On the segment pixel holding the target (or the nearest one).
        let p = if best.0 < 0.75 { target } else { best.1 };
        out.point = PixelPoint::new(p[0], p[1]);
        out.visible = true;
        out.error = 100.0 * (1.0 - share);
    }
}

fn dist3_sq(a: [f32; 3], b: [f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

fn dist3(a: [f32; 3], b: [f32; 3]) -> f32 {
    dist3_sq(a, b).sqrt()
}

impl Tracker for SegmentTracker {
    fn name(&self) -> &str {
        Self::NAME
    }

    fn set_robot_view(&mut self, view: Option<Arc<RobotView>>) {
        self.robot = view;
    }

    fn reinit(&mut self, frame: &Frame, points: &[LabelledPoint]) -> Result<(), TrackerError> {
        let robot = self.robot.take();
        check_rgb(frame)?;
        Self::check_depth(frame)?;
        check_points_inside(points, frame.rgb.width_px, frame.rgb.height_px)?;
        self.scratch.begin_frame(frame.rgb.pixel_count());
        let view = FrameView::estimate(frame, robot.as_deref().map(|r| &r.mask), self.config.perception.table_tol_m);
        let mut tracks = Vec::with_capacity(points.len());
        for p in points {
            let anchor = self.anchor_at(&view, p.point, robot.as_deref());
            let visible = !matches!(anchor, Anchor::Nothing);
            tracks.push(Track {
                out: TrackedPoint { label: p.label.clone(), point: p.point, visible, error: 0.0 },
                anchor,
            });
        }
        self.colors = Some(view.colors.clone());
        self.plane = view.plane.clone();
        self.size = (frame.rgb.width_px, frame.rgb.height_px);
        self.tracks = tracks;
        self.robot_before = robot.map(|r| RobotBefore { tcp_m: r.tcp_base_m, holding: r.is_holding() });
        Ok(())
    }

    fn update(&mut self, frame: &Frame) -> Result<Vec<TrackedPoint>, TrackerError> {
        let robot = self.robot.take();
        let Some(colors) = self.colors.clone() else {
            return Err(TrackerError::NotInitialised { tracker: Self::NAME.to_string() });
        };
        check_rgb(frame)?;
        Self::check_depth(frame)?;
        if (frame.rgb.width_px, frame.rgb.height_px) != self.size {
            return Err(TrackerError::FrameSizeChanged {
                expected_width_px: self.size.0,
                expected_height_px: self.size.1,
                width_px: frame.rgb.width_px,
                height_px: frame.rgb.height_px,
            });
        }
        self.scratch.begin_frame(frame.rgb.pixel_count());
        let view = FrameView::new(
            frame,
            robot.as_deref().map(|r| &r.mask),
            colors,
            self.plane.clone(),
            self.config.perception.table_tol_m,
        );
        let params = self.config.perception.grow_params();
        let before = self.robot_before;
        for t in &mut self.tracks {
            match &mut t.anchor {
                Anchor::Nothing => t.out.visible = false,
                Anchor::Background { index, depth_m } => {
                    let info = view.pixel(&mut self.scratch, *index);
                    let change = (info.depth_m - *depth_m).abs();
                    t.out.visible = info.valid() && !info.robot() && change <= self.config.background_depth_tol_m;
                    t.out.error = if change.is_finite() { (change * 1e3).min(1000.0) } else { 1000.0 };
                }
                Anchor::Object(m) => {
                    if m.lost {
                        t.out.visible = false;
                        continue;
                    }
                    let ctx = Follow { config: &self.config, params, robot: robot.as_deref(), before };
                    Self::follow(&ctx, &view, &mut self.scratch, m, &mut t.out);
                }
            }
        }
        self.robot_before = robot.map(|r| RobotBefore { tcp_m: r.tcp_base_m, holding: r.is_holding() });
        Ok(self.points())
    }

    fn points(&self) -> Vec<TrackedPoint> {
        self.tracks.iter().map(|t| t.out.clone()).collect()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gam_core::wire::instance_ids::TABLE;
    use gam_core::wire::{Appearance, ObjectKind};
    use gam_perception::test_scenes::*;

    /// Runs `chunks` on `w`, updating `tracker` with the robot view after each; calls
    /// `check(k, frame, tracks)`.
    fn run(
        w: &mut gam_sim::world::World,
        tracker: &mut SegmentTracker,
        chunks: &[Vec<gam_core::wire::ActionTarget>],
        mut check: impl FnMut(usize, &Frame, &[TrackedPoint]),
    ) {
        for (k, c) in chunks.iter().enumerate() {
            w.execute(c).unwrap();
            let f = w.render_now();
            tracker.set_robot_view(Some(Arc::new(robot_view(w, &f))));
            let tracks = tracker.update(&f).unwrap();
            check(k, &f, &tracks);
        }
    }

    #[test]
    fn segment_keeps_a_carried_block_and_holds_a_table_point_under_the_arm() {
        let objects = vec![
            block("red", RED, [0.45, 0.12], 0.3),
            block("blue", BLUE, [0.4, -0.05], 0.0),
            obj("bowl", ObjectKind::Bowl, GREEN, [0.15, 0.15, 0.06], [0.62, 0.2], 0.0),
        ];
        let mut w = world(&scene(objects, Appearance::default()));
        let f0 = w.render_now();
        let red = truth(&w, "red");
        let p = visible_point(&f0, red.instance_id).unwrap();
        // The destination: a point on the table where the block goes (it passes over it
        // and is put down on it).
        let (spot, _) = f0.camera().project_base(&Point3::new(0.47, -0.2, 0.0)).unwrap();
        let spot = PixelPoint::new(spot.x_px.round(), spot.y_px.round());
        assert_eq!(id_at(&f0, spot), TABLE);
        let mut tracker = SegmentTracker::default();
        tracker.set_robot_view(Some(Arc::new(robot_view(&w, &f0))));
        tracker
            .reinit(
                &f0,
                &[
                    LabelledPoint::new("object", p.x_px, p.y_px),
                    LabelledPoint::new("destination", spot.x_px, spot.y_px),
                ],
            )
            .unwrap();
        let full = instance_pixels(&f0, red.instance_id);
        let chunks = pick_place_chunks(&w, "red", [0.47, -0.2], 0.0, 4);
        let (mut seen, mut expected, mut hidden_spot) = (0, 0, 0);
        run(&mut w, &mut tracker, &chunks, |k, f, t| {
            let n = instance_pixels(f, red.instance_id);
            let on = id_at(f, t[0].point);
            eprintln!(
                "chunk {k}: red px {n}/{full}, point {:?} visible {} error {:.0} on {on}; spot visible {} on {}",
                t[0].point,
                t[0].visible,
                t[0].error,
                t[1].visible,
                id_at(f, t[1].point)
            );
            if t[0].visible {
                assert_eq!(on, red.instance_id, "chunk {k}: the object point is visible off the block: {:?}", t[0]);
                seen += 1;
            }
            if n * 3 >= full {
                expected += 1;
            }
            // The table point never moves; it is visible only on the table.
            assert_eq!(t[1].point, spot, "chunk {k}: the table point moved");
            if t[1].visible {
                assert_eq!(id_at(f, spot), TABLE, "chunk {k}: table point visible on something else");
            } else {
                hidden_spot += 1;
            }
        });
        eprintln!("seen {seen} of {expected} frames with a third of the block visible; spot hidden {hidden_spot}");
        assert!(seen >= expected, "seen {seen} < {expected}");
        assert!(hidden_spot >= 1, "the arm never hid the table point: test setup");
        // The block now stands on the destination point: that hides it, and the block's
        // point is still on the block.
        let last = tracker.points();
        assert!(last[0].visible && !last[1].visible, "{last:?}");
        assert_eq!(last[1].point, spot);
    }

    #[test]
    fn segment_loses_a_covered_block_honestly_and_does_not_jump() {
        let objects = vec![
            block("red", RED, [0.45, 0.0], 0.2),
            // Same colour, 12 cm away: the point must not move onto it.
            block("red_twin", RED, [0.45, 0.12], -0.3),
            obj("cup", ObjectKind::Cup, WHITE, [0.07, 0.07, 0.07], [0.6, -0.2], 0.0),
        ];
        let mut w = world(&scene(objects, Appearance::default()));
        let f0 = w.render_now();
        let red = truth(&w, "red");
        let p = visible_point(&f0, red.instance_id).unwrap();
        let mut tracker = SegmentTracker::default();
        tracker.set_robot_view(Some(Arc::new(robot_view(&w, &f0))));
        tracker.reinit(&f0, &[LabelledPoint::new("object", p.x_px, p.y_px)]).unwrap();
        let mut chunks = pick_place_chunks(&w, "cup", [0.45, 0.0], 0.0, 4);
        // Then stay still a few frames.
        let last_q = chunks.last().and_then(|c| c.last()).cloned().unwrap();
        chunks.extend(std::iter::repeat_n(vec![last_q], 5));
        let mut gone_since: Option<usize> = None;
        let mut held_at: Option<PixelPoint> = None;
        run(&mut w, &mut tracker, &chunks, |k, f, t| {
            let n = instance_pixels(f, red.instance_id);
            eprintln!(
                "chunk {k}: red px {n}, point {:?} visible {} error {:.0} on {}",
                t[0].point,
                t[0].visible,
                t[0].error,
                id_at(f, t[0].point)
            );
            if t[0].visible {
                assert_eq!(id_at(f, t[0].point), red.instance_id, "chunk {k}: visible off the block: {:?}", t[0]);
            }
            if n == 0 {
                gone_since.get_or_insert(k);
                let at = *held_at.get_or_insert(t[0].point);
                assert!(!t[0].visible, "chunk {k}: the covered block is still visible");
                assert_eq!(t[0].point, at, "chunk {k}: a point that is not visible moved");
            }
        });
        assert!(gone_since.is_some(), "the cup never covered the block: test setup");
        assert!(truth(&w, "red").covered_by.is_some());
        // Lost for good: not visible, where it was last seen (on the block, now under the
        // cup); taking the cup away again does not bring it back before a reinit.
        let last = tracker.points();
        assert!(!last[0].visible);
        let held_at = held_at.unwrap();
        let away = pick_place_chunks(&w, "cup", [0.6, -0.25], 0.0, 4);
        run(&mut w, &mut tracker, &away, |k, f, t| {
            assert!(!t[0].visible && t[0].point == held_at, "uncovering chunk {k}: {:?}", t[0]);
            assert!(t[0].error.is_finite());
            let _ = f;
        });
        assert!(instance_pixels(&w.render_now(), red.instance_id) > 300, "the block is in view again: test setup");
        // A reinit on the block follows it again.
        let f = w.render_now();
        let p = visible_point(&f, red.instance_id).unwrap();
        tracker.reinit(&f, &[LabelledPoint::new("object", p.x_px, p.y_px)]).unwrap();
        assert!(tracker.update(&f).unwrap()[0].visible);
    }

    #[test]
    fn segment_is_deterministic_and_classifies_points() {
        let objects = vec![block("red", RED, [0.45, 0.1], 0.2), block("blue", BLUE, [0.4, -0.1], -0.3)];
        let mut w = world(&scene(objects, Appearance::default()));
        let f0 = w.render_now();
        let p = visible_point(&f0, truth(&w, "red").instance_id).unwrap();
        let (table, _) = f0.camera().project_base(&Point3::new(0.55, -0.2, 0.0)).unwrap();
        let inst = f0.instance.as_ref().unwrap();
        let on_robot = (0..inst.data.len()).find(|&i| inst.data[i] == gam_core::wire::instance_ids::ROBOT).unwrap();
        let points = [
            LabelledPoint::new("object", p.x_px, p.y_px),
            LabelledPoint::new("destination", table.x_px.round(), table.y_px.round()),
            LabelledPoint::new("robot", (on_robot % 640) as f64, (on_robot / 640) as f64),
        ];
        let chunks = pick_place_chunks(&w, "red", [0.55, -0.2], 0.0, 6);
        let mut runs = Vec::new();
        for _ in 0..2 {
            let mut w = world(&scene(
                vec![block("red", RED, [0.45, 0.1], 0.2), block("blue", BLUE, [0.4, -0.1], -0.3)],
                Appearance::default(),
            ));
            let f0 = w.render_now();
            let mut tracker = SegmentTracker::default();
            assert!(matches!(tracker.update(&f0), Err(TrackerError::NotInitialised { .. })));
            tracker.set_robot_view(Some(Arc::new(robot_view(&w, &f0))));
            tracker.reinit(&f0, &points).unwrap();
            let first = tracker.points();
            assert!(first[0].visible && first[1].visible, "{first:?}");
            assert!(!first[2].visible, "a point given on the robot is never visible: {first:?}");
            let mut all = vec![first];
            run(&mut w, &mut tracker, &chunks, |_, _, t| {
                assert!(!t[2].visible);
                all.push(t.to_vec());
            });
            runs.push(all);
        }
        assert_eq!(runs[0], runs[1], "the same frames give the same tracks");
        // Errors leave the tracks alone.
        let mut tracker = SegmentTracker::default();
        tracker.reinit(&f0, &points[..1]).unwrap();
        let before = tracker.points();
        let mut small = f0.clone();
        small.rgb = gam_core::Rgb8Image::filled(320, 240, 0);
        small.depth = gam_core::DepthImage::filled(320, 240, 1.0);
        assert!(matches!(tracker.update(&small), Err(TrackerError::FrameSizeChanged { .. })));
        assert!(tracker.reinit(&f0, &[LabelledPoint::new("x", 900.0, 1.0)]).is_err());
        assert_eq!(tracker.points(), before);
    }

    #[test]
    #[ignore = "timing; run in release with --ignored --nocapture"]
    fn segment_timing() {
        let mut w = world(&crate::grounder::vision::tests::sorting_scene());
        let f0 = w.render_now();
        let p = visible_point(&f0, truth(&w, "block_red").instance_id).unwrap();
        let q = visible_point(&f0, truth(&w, "bowl_green").instance_id).unwrap();
        let mut tracker = SegmentTracker::default();
        tracker.set_robot_view(Some(Arc::new(robot_view(&w, &f0))));
        let points = [LabelledPoint::new("object", p.x_px, p.y_px), LabelledPoint::new("destination", q.x_px, q.y_px)];
        let t0 = std::time::Instant::now();
        tracker.reinit(&f0, &points).unwrap();
        let reinit_ms = t0.elapsed().as_secs_f64() * 1e3;
        let chunks = pick_place_chunks(&w, "block_red", [0.66, 0.0], 0.006, 2);
        let mut ms = Vec::new();
        for c in &chunks {
            w.execute(c).unwrap();
            let f = w.render_now();
            let view = Arc::new(robot_view(&w, &f));
            let t0 = std::time::Instant::now();
            tracker.set_robot_view(Some(view));
            tracker.update(&f).unwrap();
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        ms.sort_by(f64::total_cmp);
        eprintln!(
            "segment_timing: update of 2 points (block carried, bowl) on 640x480 over {} frames: median {:.3} ms (min {:.3}, max {:.3}); reinit {reinit_ms:.3} ms",
            ms.len(),
            ms[ms.len() / 2],
            ms[0],
            ms[ms.len() - 1]
        );
    }
}
