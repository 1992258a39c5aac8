//! gam-perception: RGB-D perception from pixels and depth alone, shared by the skill's
//! vision grounder and segment tracker and by the vision planner; none of it reads a
//! frame's instance ids.
//!
//! - [`robot`]: robot self-filtering. [`robot_mask`] / [`RobotView::compute`] pose the
//!   robot's URDF primitives at the joint state, inflate them by a margin (about two
//!   pixels: the dilation) and ray-cast them with the camera calibration; a pixel whose
//!   ray hits the robot and whose depth is not clearly in front of that hit is the
//!   robot's (an object between the camera and a link keeps its pixels).
//! - [`segment`]: the per-frame pixel view ([`FrameView`]: base-frame points, the table
//!   plane fitted to the lowest large horizontal surface, heights above it, a colour that
//!   survives shading, light colour and saturation ([`ShadedColor`]: CIELAB chroma of
//!   the white-balanced pixel at a fixed brightness, its lightness weighted low)), and
//!   seeded region growing ([`grow`]) with colour and depth continuity, bounded in radius
//!   and size, leaving out table and robot and optionally everything inside or outside a
//!   sphere (the hand and what it holds).
//! - [`PerceptionParams`]: the one parameter set (table tolerance, colour distance,
//!   region limits, the hand's sphere) that the grounder and the tracker share.
//! - [`fit`]: oriented 3D boxes from segment points ([`fit_box`]): MAD outlier
//!   rejection, minimum-area rectangle of the footprint (rotating calipers on the convex
//!   hull), height from the table (or the lowest visible point of an object in the air)
//!   to the visible top.
//! - [`calibration`]: the camera-calibration check before a first episode on a real robot
//!   ([`check_calibration`]): the robot's silhouette at the advertised calibration against
//!   one live RGB-D frame (the share of its pixels the depth does not confirm), the
//!   camera's translation error fitted from the measured points near the robot
//!   (point-to-surface distances to the posed URDF primitives, robust weights), the
//!   mismatch after correcting it, and an overlay of both silhouette outlines.

pub mod calibration;
pub mod fit;
mod params;
pub mod robot;
pub mod segment;
#[cfg(any(test, feature = "test-scenes"))]
pub mod test_scenes;

pub use calibration::{check_calibration, CalibrationCheck, CalibrationError};
pub use fit::{convex_hull, fit_box, min_area_caliper, CaliperRect, FitParams, Support};
pub use params::PerceptionParams;
pub use robot::{robot_mask, RobotMask, RobotView, DEFAULT_ROBOT_MARGIN_M};
pub use segment::{grow, ColorSpace, FrameView, GrowParams, Scratch, Segment, ShadedColor, TablePlane};
