//! Point trackers: they follow labelled pixel points (the prompts of the GAM skill, such
//! as "object" and "destination") from frame to frame and say honestly when a point is
//! lost.
//!
//! This module owns the [`Tracker`] trait, its point and error types, and the built-in
//! trackers: [`SegmentTracker`] ("segment", the default), which follows the object
//! under each point as a colour-and-depth segment (it keeps an object carried by the
//! gripper and partly covered by the fingers, and loses it honestly when it is gone),
//! [`LkTracker`] ("lk"), a pyramidal Lucas-Kanade tracker on the RGB pixels, and
//! [`SimTruthTracker`] ("sim-truth"), which follows the simulator's instance ids, for
//! ablations. [`by_name`] builds one from its name. Reinit replaces all tracks of a
//! tracker with new labelled points (new points need a fresh first step, as in
//! CoTracker3). A caller that knows the robot's joint state hands the tracker a
//! [`RobotView`] for the next frame ([`Tracker::set_robot_view`]) so that it leaves the
//! robot's pixels out. [`service`] serves a tracker over zenoh (embedded in the skill or
//! in its own process, `gam serve tracker`).

mod lk;
mod segment;
pub mod service;
mod sim_truth;
#[cfg(test)]
pub(crate) mod test_frames;

pub use lk::{LkConfig, LkTracker};
pub use segment::{SegmentConfig, SegmentTracker};
pub use service::{SlotBackend, TrackStepError, TrackerSlot};
pub use sim_truth::SimTruthTracker;

use std::sync::Arc;

use gam_core::wire::Frame;

use gam_perception::RobotView;

/// The names [`by_name`] knows; the first is the default.
pub const KNOWN_TRACKERS: [&str; 3] = [SegmentTracker::NAME, LkTracker::NAME, SimTruthTracker::NAME];

/// The tracker the skill uses unless told otherwise.
pub const DEFAULT_TRACKER: &str = SegmentTracker::NAME;

/// A point given to a tracker, with the target role it belongs to (the wire type of
/// `tracker/<name>/reinit`).
pub use gam_core::skill_wire::LabelledPoint;

/// A tracked point as of the tracker's latest frame (the wire type of
/// `tracker/<name>/track` replies). Its `error` is always finite. "lk": mean absolute
/// gray-level difference (0..255) of the window after alignment, from the latest update
/// that measured it (0 at reinit). "sim-truth": pixels between the predicted position and
/// the instance pixel used (0 when the prediction lies on the instance). "segment": for
/// object points the share of the reference segment not matched, percent; for points on
/// the table the depth change there, millimetres (at most 1000).
pub use gam_core::skill_wire::TrackedPoint;

/// What went wrong in a tracker.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackerError {
    /// [`by_name`] got a name it does not know.
    #[error("unknown tracker {name:?}; known trackers: {known}")]
    UnknownTracker {
        /// The name asked for.
        name: String,
        /// The known names, comma separated.
        known: String,
    },
    /// A point given at reinit is not on the frame (or is not finite).
    #[error("point {label:?} at ({x_px}, {y_px}) px is outside the {width_px}x{height_px} frame")]
    PointOutsideFrame {
        /// The point's label.
        label: String,
        /// Its x coordinate.
        x_px: f64,
        /// Its y coordinate.
        y_px: f64,
        /// Width of the frame.
        width_px: u32,
        /// Height of the frame.
        height_px: u32,
    },
    /// The tracker needs instance ids and the frame has none.
    #[error("tracker {tracker:?} needs instance ids in the frame and frame {seq} has none")]
    NoInstanceIds {
        /// The tracker's name.
        tracker: String,
        /// The frame's sequence number.
        seq: u64,
    },
    /// [`Tracker::update`] was called before any [`Tracker::reinit`].
    #[error("tracker {tracker:?} is not initialised: call reinit first")]
    NotInitialised {
        /// The tracker's name.
        tracker: String,
    },
    /// The frame's size differs from the frame the tracks are on.
    #[error("frame size changed from {expected_width_px}x{expected_height_px} to {width_px}x{height_px}; reinit")]
    FrameSizeChanged {
        /// Width of the tracker's frames.
        expected_width_px: u32,
        /// Height of the tracker's frames.
        expected_height_px: u32,
        /// Width of the new frame.
        width_px: u32,
        /// Height of the new frame.
        height_px: u32,
    },
    /// An image of the frame does not hold as many values as its size says, or the
    /// instance image's size differs from the RGB image's.
    #[error("malformed frame: {0}")]
    MalformedFrame(String),
}

/// A point tracker. Trackers are deterministic: the same frames and points give the
/// same tracks.
pub trait Tracker: Send {
    /// The tracker's name, as [`by_name`] knows it.
    fn name(&self) -> &str;

    /// Replaces all tracks with new labelled points on `frame`. On error the tracker
    /// keeps its previous tracks.
    fn reinit(&mut self, frame: &Frame, points: &[LabelledPoint]) -> Result<(), TrackerError>;

    /// Follows the tracks into `frame`, in the order they were given at reinit. On
    /// error the tracker keeps its previous tracks and frame.
    fn update(&mut self, frame: &Frame) -> Result<Vec<TrackedPoint>, TrackerError>;

    /// The current tracks without a new frame (empty before the first reinit).
    fn points(&self) -> Vec<TrackedPoint>;

    /// What is known of the robot on the frame of the next [`Tracker::reinit`] or
    /// [`Tracker::update`] (its pixels from the joint state, the TCP, the gripper); that
    /// call uses it and drops it. Trackers that do not use it ignore it (the default).
    fn set_robot_view(&mut self, view: Option<Arc<RobotView>>) {
        let _ = view;
    }
}

/// A tracker with its default configuration, by name: "segment", "lk" or "sim-truth".
pub fn by_name(name: &str) -> Result<Box<dyn Tracker>, TrackerError> {
    match name {
        SegmentTracker::NAME => Ok(Box::new(SegmentTracker::default())),
        LkTracker::NAME => Ok(Box::new(LkTracker::new(LkConfig::default()))),
        SimTruthTracker::NAME => Ok(Box::new(SimTruthTracker::new())),
        _ => Err(TrackerError::UnknownTracker { name: name.to_string(), known: KNOWN_TRACKERS.join(", ") }),
    }
}

/// Checks that every point lies on a `width_px` x `height_px` frame.
fn check_points_inside(points: &[LabelledPoint], width_px: u32, height_px: u32) -> Result<(), TrackerError> {
    match points.iter().find(|p| !p.point.is_inside(width_px, height_px)) {
        Some(p) => Err(TrackerError::PointOutsideFrame {
            label: p.label.clone(),
            x_px: p.point.x_px,
            y_px: p.point.y_px,
            width_px,
            height_px,
        }),
        None => Ok(()),
    }
}

/// Checks that the RGB image holds as many values as its size says.
fn check_rgb(frame: &Frame) -> Result<(), TrackerError> {
    let rgb = &frame.rgb;
    let expected = rgb.pixel_count() * gam_core::Rgb8Image::CHANNELS;
    if rgb.data.len() != expected {
        return Err(TrackerError::MalformedFrame(format!(
            "rgb {}x{} needs {expected} values, has {}",
            rgb.width_px,
            rgb.height_px,
            rgb.data.len()
        )));
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gam_core::PixelPoint;

    #[test]
    fn by_name_builds_the_known_trackers() {
        for name in KNOWN_TRACKERS {
            let tracker = by_name(name).unwrap();
            assert_eq!(tracker.name(), name);
            assert!(tracker.points().is_empty());
        }
    }

    #[test]
    fn by_name_error_lists_the_known_names() {
        let err = by_name("cotracker").err().unwrap();
        assert!(matches!(err, TrackerError::UnknownTracker { .. }));
        let msg = err.to_string();
        assert!(msg.contains("\"cotracker\""), "{msg}");
        assert!(msg.contains("lk") && msg.contains("sim-truth"), "{msg}");
    }

    #[test]
    fn tracked_point_round_trips_through_json() {
        let p = TrackedPoint { label: "object".into(), point: PixelPoint::new(1.5, -0.25), visible: false, error: 3.5 };
        let json = serde_json::to_string(&p).unwrap();
        assert_eq!(serde_json::from_str::<TrackedPoint>(&json).unwrap(), p);
        let l = LabelledPoint::new("destination", 2.0, 3.0);
        assert_eq!(serde_json::from_str::<LabelledPoint>(&serde_json::to_string(&l).unwrap()).unwrap(), l);
    }

    #[test]
    fn check_points_inside_names_the_point() {
        let pts = [LabelledPoint::new("a", 0.0, 0.0), LabelledPoint::new("b", 10.0, 0.0)];
        assert!(check_points_inside(&pts[..1], 10, 10).is_ok());
        let err = check_points_inside(&pts, 10, 10).unwrap_err();
        assert!(matches!(err, TrackerError::PointOutsideFrame { ref label, .. } if label == "b"), "{err}");
        assert!(check_points_inside(&[LabelledPoint::new("n", f64::NAN, 1.0)], 10, 10).is_err());
    }
}
