//! The "sim-truth" tracker, for ablations: it follows the simulator's instance ids
//! instead of pixels, so it needs frames with `instance` (the simulator renders them on
//! request).
//!
//! Rules. At reinit each point records the instance id under it.
//! - On an object (id >= [`FIRST_OBJECT`]) it records its offset from the instance's
//!   pixel centroid. On update it moves to the instance's new centroid plus that offset;
//!   when that position is not on the instance it takes the instance pixel (centre)
//!   nearest to it, and `error` is the distance in pixels. It is not visible while the
//!   instance has no pixels (occluded or gone), keeping its last position, and visible
//!   again as soon as the instance has pixels: the ids are the truth, so nothing is
//!   guessed. A partly occluded instance moves its centroid, and the point with it.
//! - On anything else (nothing, the table, the robot) it is a fixed pixel: it stays
//!   where it was given and is visible exactly while it was given on the table and the
//!   table is still what the pixel shows (not covered by an object or the robot). A
//!   point given on nothing or on the robot is never visible: what it was meant to mark
//!   is not seen.

use gam_core::wire::instance_ids::{FIRST_OBJECT, TABLE};
use gam_core::wire::Frame;
use gam_core::{InstanceImage, PixelPoint};

use super::{check_points_inside, LabelledPoint, TrackedPoint, Tracker, TrackerError};

/// Tracker that follows instance ids ("sim-truth"); see the module rules.
#[derive(Debug, Default)]
pub struct SimTruthTracker {
    state: Option<State>,
}

#[derive(Debug)]
struct State {
    width_px: u32,
    height_px: u32,
    tracks: Vec<SimTrack>,
}

#[derive(Debug)]
struct SimTrack {
    out: TrackedPoint,
    anchor: Anchor,
}

/// What a point is attached to.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Anchor {
    /// An object instance, at `offset` pixels from its centroid.
    Object { id: u16, offset: [f64; 2] },
    /// A fixed pixel, given on the instance `id` (not an object).
    Fixed { id: u16 },
}

impl SimTruthTracker {
    /// The tracker's name.
    pub const NAME: &'static str = "sim-truth";

    /// A tracker without tracks.
    pub fn new() -> Self {
        Self::default()
    }

    /// The frame's instance image, checked against the RGB image's size.
    fn instance(frame: &Frame) -> Result<&InstanceImage, TrackerError> {
        let inst = frame
            .instance
            .as_ref()
            .ok_or(TrackerError::NoInstanceIds { tracker: Self::NAME.to_string(), seq: frame.header.seq })?;
        if inst.data.len() != inst.pixel_count() {
            return Err(TrackerError::MalformedFrame(format!(
                "instance {}x{} needs {} values, has {}",
                inst.width_px,
                inst.height_px,
                inst.pixel_count(),
                inst.data.len()
            )));
        }
        if (inst.width_px, inst.height_px) != (frame.rgb.width_px, frame.rgb.height_px) {
            return Err(TrackerError::MalformedFrame(format!(
                "instance image is {}x{}, rgb is {}x{}",
                inst.width_px, inst.height_px, frame.rgb.width_px, frame.rgb.height_px
            )));
        }
        Ok(inst)
    }
}

/// Pixel sums of one instance.
#[derive(Debug, Clone, Copy)]
struct Stats {
    id: u16,
    sum_x: f64,
    sum_y: f64,
    count: u64,
}

impl Stats {
    fn centroid(&self) -> Option<[f64; 2]> {
        (self.count > 0).then(|| [self.sum_x / self.count as f64, self.sum_y / self.count as f64])
    }
}

/// Centroid sums of the instances `ids` (object ids) in one pass.
fn instance_stats(inst: &InstanceImage, ids: impl IntoIterator<Item = u16>) -> Vec<Stats> {
    let mut stats: Vec<Stats> = Vec::new();
    for id in ids {
        if !stats.iter().any(|s| s.id == id) {
            stats.push(Stats { id, sum_x: 0.0, sum_y: 0.0, count: 0 });
        }
    }
    if stats.is_empty() || inst.width_px == 0 {
        return stats;
    }
    for (row, line) in inst.data.chunks_exact(inst.width_px as usize).enumerate() {
        for (col, &id) in line.iter().enumerate() {
            if id < FIRST_OBJECT {
                continue;
            }
            if let Some(s) = stats.iter_mut().find(|s| s.id == id) {
                s.sum_x += col as f64;
                s.sum_y += row as f64;
                s.count += 1;
            }
        }
    }
    stats
}

/// The id under `point`, if it is on the image.
fn id_at(inst: &InstanceImage, point: PixelPoint) -> Option<u16> {
    point.pixel(inst.width_px, inst.height_px).map(|(c, r)| inst.get(c, r))
}

impl Tracker for SimTruthTracker {
    fn name(&self) -> &str {
        Self::NAME
    }

    fn reinit(&mut self, frame: &Frame, points: &[LabelledPoint]) -> Result<(), TrackerError> {
        let inst = Self::instance(frame)?;
        check_points_inside(points, inst.width_px, inst.height_px)?;
        let ids: Vec<u16> = points.iter().map(|p| id_at(inst, p.point).unwrap_or(0)).collect();
        let stats = instance_stats(inst, ids.iter().copied().filter(|&id| id >= FIRST_OBJECT));
        let tracks = points
            .iter()
            .zip(ids)
            .map(|(p, id)| {
                let centroid = stats.iter().find(|s| s.id == id).and_then(Stats::centroid);
                let anchor = match centroid {
                    Some([cx, cy]) => Anchor::Object { id, offset: [p.point.x_px - cx, p.point.y_px - cy] },
                    None => Anchor::Fixed { id },
                };
                let visible = matches!(anchor, Anchor::Object { .. }) || id == TABLE;
                SimTrack { out: TrackedPoint { label: p.label.clone(), point: p.point, visible, error: 0.0 }, anchor }
            })
            .collect();
        self.state = Some(State { width_px: inst.width_px, height_px: inst.height_px, tracks });
        Ok(())
    }

    fn update(&mut self, frame: &Frame) -> Result<Vec<TrackedPoint>, TrackerError> {
        let state =
            self.state.as_mut().ok_or(TrackerError::NotInitialised { tracker: SimTruthTracker::NAME.to_string() })?;
        let inst = Self::instance(frame)?;
        if (inst.width_px, inst.height_px) != (state.width_px, state.height_px) {
            return Err(TrackerError::FrameSizeChanged {
                expected_width_px: state.width_px,
                expected_height_px: state.height_px,
                width_px: inst.width_px,
                height_px: inst.height_px,
            });
        }
        let stats = instance_stats(
            inst,
            state.tracks.iter().filter_map(|t| match t.anchor {
                Anchor::Object { id, .. } => Some(id),
                Anchor::Fixed { .. } => None,
            }),
        );
        // Object points whose prediction is off their instance: (track index, id, target).
        let mut off: Vec<(usize, u16, [f64; 2])> = Vec::new();
        for (i, t) in state.tracks.iter_mut().enumerate() {
            match t.anchor {
                Anchor::Object { id, offset } => match stats.iter().find(|s| s.id == id).and_then(Stats::centroid) {
                    None => t.out.visible = false,
                    Some([cx, cy]) => {
                        let target = PixelPoint::new(cx + offset[0], cy + offset[1]);
                        t.out.visible = true;
                        if id_at(inst, target) == Some(id) {
                            t.out.point = target;
                            t.out.error = 0.0;
                        } else {
                            off.push((i, id, [target.x_px, target.y_px]));
                        }
                    }
                },
                Anchor::Fixed { id } => {
                    t.out.visible = id == TABLE && id_at(inst, t.out.point) == Some(TABLE);
                }
            }
        }
        if !off.is_empty() {
            // Nearest instance pixel to each target; the first in raster order wins ties.
            let mut best: Vec<Option<(f64, [f64; 2])>> = vec![None; off.len()];
            for (row, line) in inst.data.chunks_exact(inst.width_px as usize).enumerate() {
                for (col, &id) in line.iter().enumerate() {
                    for ((_, want, target), b) in off.iter().zip(best.iter_mut()) {
                        if id != *want {
                            continue;
                        }
                        let p = [col as f64, row as f64];
                        let d2 = (p[0] - target[0]).powi(2) + (p[1] - target[1]).powi(2);
                        if b.is_none_or(|(bd2, _)| d2 < bd2) {
                            *b = Some((d2, p));
                        }
                    }
                }
            }
            for ((i, _, _), b) in off.iter().zip(best) {
                // An instance with a centroid has pixels, so `b` is always found.
                if let (Some(t), Some((d2, p))) = (state.tracks.get_mut(*i), b) {
                    t.out.point = PixelPoint::new(p[0], p[1]);
                    t.out.error = d2.sqrt() as f32;
                }
            }
        }
        Ok(state.tracks.iter().map(|t| t.out.clone()).collect())
    }

    fn points(&self) -> Vec<TrackedPoint> {
        self.state.as_ref().map_or_else(Vec::new, |s| s.tracks.iter().map(|t| t.out.clone()).collect())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::super::test_frames::{frame, instance_frame};
    use super::*;
    use gam_core::wire::instance_ids::{NOTHING, ROBOT};

    const W: u32 = 64;
    const H: u32 = 48;

    /// Table everywhere, with rectangles `(id, col0, row0, col1, row1)` (exclusive ends)
    /// painted in order.
    fn ids(rects: &[(u16, u32, u32, u32, u32)]) -> InstanceImage {
        let mut img = InstanceImage::filled(W, H, TABLE);
        for &(id, c0, r0, c1, r1) in rects {
            for r in r0..r1.min(H) {
                for c in c0..c1.min(W) {
                    let i = img.index(c, r);
                    img.data[i] = id;
                }
            }
        }
        img
    }

    #[test]
    fn sim_truth_follows_a_moving_instance() {
        let mut t = SimTruthTracker::new();
        // Object 10 over cols 10..20, rows 10..16: centroid (14.5, 12.5).
        t.reinit(&instance_frame(0, ids(&[(10, 10, 10, 20, 16)])), &[LabelledPoint::new("object", 12.0, 11.0)])
            .unwrap();
        assert!(t.points()[0].visible);
        for k in 1..=5u32 {
            let tracks =
                t.update(&instance_frame(u64::from(k), ids(&[(10, 10 + 3 * k, 10 + k, 20 + 3 * k, 16 + k)]))).unwrap();
            assert_eq!(tracks[0].point, PixelPoint::new(12.0 + 3.0 * f64::from(k), 11.0 + f64::from(k)));
            assert!(tracks[0].visible);
            assert_eq!(tracks[0].error, 0.0);
        }
    }

    #[test]
    fn sim_truth_clamps_into_the_instance() {
        let mut t = SimTruthTracker::new();
        // A point at the right end of a 10x6 object.
        t.reinit(&instance_frame(0, ids(&[(10, 10, 10, 20, 16)])), &[LabelledPoint::new("object", 19.0, 12.0)])
            .unwrap();
        // The robot covers the right half: the centroid moves left to (12, 12.5), the
        // prediction (16.5, 12) is on the robot; the nearest object pixel is (14, 12).
        let tracks = t.update(&instance_frame(1, ids(&[(10, 10, 10, 20, 16), (ROBOT, 15, 0, 30, 48)]))).unwrap();
        assert!(tracks[0].visible);
        assert_eq!(tracks[0].point, PixelPoint::new(14.0, 12.0));
        assert!((tracks[0].error - 2.5).abs() < 1e-6, "{:?}", tracks[0]);
    }

    #[test]
    fn sim_truth_reports_a_vanished_instance_as_not_visible() {
        let mut t = SimTruthTracker::new();
        let pts = [LabelledPoint::new("object", 12.0, 11.0), LabelledPoint::new("destination", 40.0, 30.0)];
        t.reinit(&instance_frame(0, ids(&[(10, 10, 10, 20, 16), (11, 35, 25, 45, 35)])), &pts).unwrap();
        t.update(&instance_frame(1, ids(&[(10, 12, 10, 22, 16), (11, 35, 25, 45, 35)]))).unwrap();
        // Object 10 is gone (grasped out of view, or fully occluded).
        let tracks = t.update(&instance_frame(2, ids(&[(11, 35, 25, 45, 35)]))).unwrap();
        assert!(!tracks[0].visible);
        assert_eq!(tracks[0].point, PixelPoint::new(14.0, 11.0), "keeps its last position");
        assert!(tracks[1].visible);
        // It is back: the ids are the truth, so the point is visible again.
        let tracks = t.update(&instance_frame(3, ids(&[(10, 20, 20, 30, 26), (11, 35, 25, 45, 35)]))).unwrap();
        assert!(tracks[0].visible);
        assert_eq!(tracks[0].point, PixelPoint::new(22.0, 21.0));
    }

    #[test]
    fn sim_truth_fixed_points_on_the_table_robot_or_nothing() {
        let mut t = SimTruthTracker::new();
        let pts = [
            LabelledPoint::new("destination", 5.0, 5.0),
            LabelledPoint::new("robot", 50.0, 5.0),
            LabelledPoint::new("nothing", 50.0, 40.0),
        ];
        t.reinit(&instance_frame(0, ids(&[(ROBOT, 48, 0, 64, 10), (NOTHING, 48, 38, 64, 48)])), &pts).unwrap();
        let vis = |ts: &[TrackedPoint]| ts.iter().map(|t| t.visible).collect::<Vec<_>>();
        assert_eq!(vis(&t.points()), [true, false, false]);
        // The robot moves over the table point, and away from its own point.
        let tracks = t.update(&instance_frame(1, ids(&[(ROBOT, 0, 0, 10, 10)]))).unwrap();
        assert_eq!(vis(&tracks), [false, false, false]);
        assert!(tracks.iter().zip(&pts).all(|(t, p)| t.point == p.point), "fixed points do not move");
        // An object put down on the destination covers it too.
        let tracks = t.update(&instance_frame(2, ids(&[(12, 3, 3, 8, 8)]))).unwrap();
        assert_eq!(vis(&tracks), [false, false, false]);
        let tracks = t.update(&instance_frame(3, ids(&[]))).unwrap();
        assert_eq!(vis(&tracks), [true, false, false]);
    }

    #[test]
    fn sim_truth_needs_instance_ids() {
        let mut t = SimTruthTracker::new();
        let rgb_only = frame(4, gam_core::Rgb8Image::filled(W, H, 0));
        let err = t.reinit(&rgb_only, &[LabelledPoint::new("object", 1.0, 1.0)]).unwrap_err();
        assert!(matches!(err, TrackerError::NoInstanceIds { seq: 4, .. }), "{err}");
        assert!(err.to_string().contains("sim-truth"));
        assert!(matches!(t.update(&rgb_only), Err(TrackerError::NotInitialised { .. })));
        t.reinit(&instance_frame(0, ids(&[])), &[LabelledPoint::new("object", 1.0, 1.0)]).unwrap();
        assert!(matches!(t.update(&rgb_only), Err(TrackerError::NoInstanceIds { .. })));
        let mut wrong = instance_frame(1, ids(&[]));
        wrong.rgb = gam_core::Rgb8Image::filled(W + 1, H, 0);
        assert!(matches!(t.update(&wrong), Err(TrackerError::MalformedFrame(_))));
        assert_eq!(t.points().len(), 1);
    }

    #[test]
    fn sim_truth_reinit_replaces_all_tracks() {
        let mut t = SimTruthTracker::new();
        let first = [LabelledPoint::new("a", 12.0, 11.0), LabelledPoint::new("b", 1.0, 1.0)];
        t.reinit(&instance_frame(0, ids(&[(10, 10, 10, 20, 16)])), &first).unwrap();
        let err = t.reinit(&instance_frame(1, ids(&[])), &[LabelledPoint::new("c", -1.0, 0.0)]).unwrap_err();
        assert!(matches!(err, TrackerError::PointOutsideFrame { .. }));
        assert_eq!(t.points().len(), 2, "a failed reinit keeps the tracks");
        t.reinit(&instance_frame(2, ids(&[(11, 30, 30, 40, 40)])), &[LabelledPoint::new("object", 31.0, 31.0)])
            .unwrap();
        let tracks = t.update(&instance_frame(3, ids(&[(11, 32, 30, 42, 40)]))).unwrap();
        assert_eq!(tracks.len(), 1);
        assert_eq!(tracks[0].label, "object");
        assert_eq!(tracks[0].point, PixelPoint::new(33.0, 31.0));
    }
}
