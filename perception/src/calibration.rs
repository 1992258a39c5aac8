//! Camera-calibration check: whether the camera calibration a robot advertises (its
//! intrinsics and `T_base_camera`) matches what one live RGB-D frame shows of the robot
//! itself, and by how much the camera's position is off if it does not. Run before the
//! first episode on a real robot, where a wrong extrinsic calibration would otherwise
//! show up only as missed grasps.
//!
//! The check, from the joint state, the advertised calibration and one frame:
//! 1. The robot's silhouette: its URDF primitives posed at the joint state and ray-cast
//!    with the advertised calibration ([`robot_mask`], no margin), which gives per pixel
//!    the depth at which the robot should be seen.
//! 2. The mismatch: the share of silhouette pixels without a depth-consistent measured
//!    pixel under them (measured depth valid and within [`DEPTH_TOLERANCE_M`] of the
//!    silhouette's depth there).
//! 3. The calibration error, a translation `offset_base_m` (base frame) such that
//!    `T_base_camera_advertised = Translation(offset_base_m) * T_base_camera_true`; the
//!    rotation is assumed right. Measured depth pixels in a window around the silhouette
//!    (the robot inflated by [`WINDOW_MARGIN_M`]) are back-projected into the base frame
//!    with the advertised calibration; they are the true robot surface shifted by the
//!    offset. The offset is fitted by Gauss-Newton on the signed distances of the shifted
//!    points to the posed primitives (boxes, capped cylinders, spheres: point-to-surface
//!    residuals along the surface normal), with Tukey weights whose cut-off shrinks from
//!    6 cm to 1 cm; points on the table plane are left out.
//! 4. The mismatch again with the corrected calibration (the residual), and an overlay
//!    image: the frame's RGB with the silhouette's outline at the advertised calibration
//!    in red ([`ADVERTISED_RGB`]) and at the corrected one in green ([`CORRECTED_RGB`]),
//!    yellow where the two coincide ([`BOTH_RGB`]).

use gam_core::camera::CameraModel;
use gam_core::nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use gam_core::robot::{PosedShape, RobotModel, Shape, ARM_DOF};
use gam_core::wire::Frame;
use gam_core::PixelPoint;

use crate::robot::{robot_mask, RobotMask};

/// A measured depth within this many metres of the silhouette's predicted depth at a
/// pixel counts as seeing the robot there.
pub const DEPTH_TOLERANCE_M: f32 = 0.015;

/// Fewest silhouette pixels (at the advertised calibration) the check works with.
pub const MIN_SILHOUETTE_PX: usize = 400;

/// Fewest measured points matching the robot that the offset fit works with.
pub const MIN_FIT_POINTS: usize = 150;

/// Metres by which the robot is inflated for the window of measured pixels the fit
/// uses: the largest calibration error the check can find is about this.
pub const WINDOW_MARGIN_M: f64 = 0.05;

/// Outline colour of the silhouette at the advertised calibration.
pub const ADVERTISED_RGB: [u8; 3] = [255, 0, 0];
/// Outline colour of the silhouette at the corrected calibration.
pub const CORRECTED_RGB: [u8; 3] = [0, 255, 0];
/// Colour where the two outlines coincide.
pub const BOTH_RGB: [u8; 3] = [255, 255, 0];

/// Every `SAMPLE_STRIDE_PX`-th pixel of every `SAMPLE_STRIDE_PX`-th row of the window
/// goes into the fit.
const SAMPLE_STRIDE_PX: usize = 2;

/// Tukey cut-offs (metres) of the fit's first iterations; the last one holds after.
const CUTOFF_SCHEDULE_M: [f64; 7] = [0.06, 0.045, 0.035, 0.025, 0.018, 0.013, 0.01];

/// Most Gauss-Newton iterations of the fit.
const MAX_ITERATIONS: usize = 60;

/// The fit has converged when a step at the last cut-off is shorter than this (metres).
const CONVERGED_STEP_M: f64 = 1e-5;

/// Points within this many metres of the table plane's height are left out of the fit.
const TABLE_BAND_M: f64 = 0.012;

/// The table plane is looked for within this many metres of the base frame's z = 0
/// (where the robot stands), shifted by the calibration error.
const TABLE_SEARCH_M: f64 = 0.1;

/// Height bins (metres) of the table plane's search.
const TABLE_BIN_M: f64 = 0.002;

/// Fewest points in the peak height bin for a table plane to be taken as seen.
const MIN_TABLE_POINTS: usize = 30;

/// Pixels the outlines extend to either side of the silhouette's boundary (the lines are
/// `2 * OUTLINE_RADIUS_PX + 1` pixels thick).
const OUTLINE_RADIUS_PX: usize = 1;

/// What stopped a calibration check.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// The frame's image size is not the one the intrinsics are for.
    #[error(
        "the frame is {frame_width_px}x{frame_height_px} px (rgb) / {depth_width_px}x{depth_height_px} px (depth), \
         the camera's intrinsics are for {width_px}x{height_px} px"
    )]
    FrameSize {
        frame_width_px: u32,
        frame_height_px: u32,
        depth_width_px: u32,
        depth_height_px: u32,
        width_px: u32,
        height_px: u32,
    },
    /// An image of the frame holds a different number of values than its size needs.
    #[error("the frame's {what} image holds {got} values, its size needs {expected}")]
    FrameData { what: &'static str, expected: usize, got: usize },
    /// The intrinsics, extrinsics or joint state are not usable numbers.
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The robot's silhouette at the advertised calibration covers too few pixels.
    #[error(
        "the robot is out of view: its silhouette at the advertised calibration covers {found_px} pixels, \
         at least {needed_px} are needed (move the arm into the camera's view)"
    )]
    RobotOutOfView { found_px: usize, needed_px: usize },
    /// Too few measured points lie on or near the robot for a fit.
    #[error(
        "only {found} measured depth points lie near the robot, at least {needed} are needed: the depth is \
         missing there, something hides the robot, or the calibration is off by more than about {window_m} m"
    )]
    TooFewDepthPoints { found: usize, needed: usize, window_m: f64 },
    /// The offset fit did not settle.
    #[error(
        "the calibration fit did not converge in {iterations} iterations (last step {last_step_m:.6} m, \
         {points} points matched the robot)"
    )]
    NotConverged { iterations: usize, last_step_m: f64, points: usize },
}

/// The outcome of a calibration check.
#[derive(Clone, PartialEq)]
pub struct CalibrationCheck {
    /// Pixels of the robot's silhouette at the advertised calibration.
    pub silhouette_px: usize,
    /// Share (0..1) of those pixels without a depth-consistent measured pixel under them.
    pub mismatch_share: f64,
    /// The estimated calibration error, base frame, metres: the advertised camera is the
    /// true camera translated by this (`T_base_camera_advertised = Translation(offset) *
    /// T_base_camera_true`), so subtracting it from the advertised translation corrects it.
    pub offset_base_m: [f64; 3],
    /// [`Self::mismatch_share`] with the corrected calibration.
    pub corrected_mismatch_share: f64,
    /// Measured points the final fit iteration matched to the robot.
    pub points_used: usize,
    /// RMS distance (metres) of those points to the robot's surface after the correction.
    pub residual_rms_m: f64,
    /// The overlay: the frame's RGB with the silhouette outlines, raw RGB8, row-major.
    pub overlay_rgb: Vec<u8>,
    /// Width of the overlay, pixels.
    pub width_px: u32,
    /// Height of the overlay, pixels.
    pub height_px: u32,
}

impl std::fmt::Debug for CalibrationCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CalibrationCheck")
            .field("silhouette_px", &self.silhouette_px)
            .field("mismatch_share", &self.mismatch_share)
            .field("offset_base_m", &self.offset_base_m)
            .field("corrected_mismatch_share", &self.corrected_mismatch_share)
            .field("points_used", &self.points_used)
            .field("residual_rms_m", &self.residual_rms_m)
            .field("width_px", &self.width_px)
            .field("height_px", &self.height_px)
            .finish_non_exhaustive()
    }
}

impl CalibrationCheck {
    /// The length of [`Self::offset_base_m`], metres.
    pub fn offset_norm_m(&self) -> f64 {
        Vector3::from(self.offset_base_m).norm()
    }

    /// `camera` (the advertised calibration) with the estimated error taken out.
    pub fn corrected_camera(&self, camera: &CameraModel) -> CameraModel {
        corrected(camera, &Vector3::from(self.offset_base_m))
    }
}

/// Checks the advertised calibration `camera` against `frame` with the robot posed at
/// `q_rad` / `gripper_width_m`: the silhouette mismatch, the estimated translation error
/// of the camera, the mismatch after correcting it, and an overlay image (see the module
/// documentation). `frame`'s header calibration is not read.
pub fn check_calibration(
    robot: &mut RobotModel,
    camera: &CameraModel,
    frame: &Frame,
    q_rad: &[f64; ARM_DOF],
    gripper_width_m: f64,
) -> Result<CalibrationCheck, CalibrationError> {
    validate(camera, frame, q_rad, gripper_width_m)?;
    let depth = &frame.depth.data;
    let silhouette = robot_mask(robot, camera, q_rad, gripper_width_m, 0.0);
    if silhouette.covered_px() < MIN_SILHOUETTE_PX {
        return Err(CalibrationError::RobotOutOfView {
            found_px: silhouette.covered_px(),
            needed_px: MIN_SILHOUETTE_PX,
        });
    }
    let mismatch_share = mismatch(&silhouette, depth);

    let window = robot_mask(robot, camera, q_rad, gripper_width_m, WINDOW_MARGIN_M);
    let mut points = window_points(camera, &window, depth);
    if let Some(table_z) = table_height_m(&points) {
        points.retain(|p| (p.z - table_z).abs() > TABLE_BAND_M);
    }
    let surface = RobotSurface::new(&robot.posed_shapes(q_rad, gripper_width_m));
    let fit = fit_offset(&surface, &points)?;

    let fixed = corrected(camera, &fit.offset_m);
    let corrected_silhouette = robot_mask(robot, &fixed, q_rad, gripper_width_m, 0.0);
    let corrected_mismatch_share = mismatch(&corrected_silhouette, depth);
    let overlay_rgb = overlay(&frame.rgb.data, &silhouette, &corrected_silhouette);
    let o = fit.offset_m;
    Ok(CalibrationCheck {
        silhouette_px: silhouette.covered_px(),
        mismatch_share,
        offset_base_m: [o.x, o.y, o.z],
        corrected_mismatch_share,
        points_used: fit.points,
        residual_rms_m: fit.rms_m,
        overlay_rgb,
        width_px: camera.intrinsics.width_px,
        height_px: camera.intrinsics.height_px,
    })
}

/// Checks that the frame fits the intrinsics and that every number is usable.
fn validate(
    camera: &CameraModel,
    frame: &Frame,
    q_rad: &[f64; ARM_DOF],
    gripper_width_m: f64,
) -> Result<(), CalibrationError> {
    let intr = &camera.intrinsics;
    if !intr.is_valid() {
        return Err(CalibrationError::InvalidInput(format!("the camera's intrinsics are not valid: {intr:?}")));
    }
    if !camera.T_base_camera.is_finite() {
        return Err(CalibrationError::InvalidInput("the camera's T_base_camera is not finite".into()));
    }
    if q_rad.iter().any(|q| !q.is_finite()) || !gripper_width_m.is_finite() {
        return Err(CalibrationError::InvalidInput("the joint state is not finite".into()));
    }
    let (rgb, d) = (&frame.rgb, &frame.depth);
    let same = |w: u32, h: u32| w == intr.width_px && h == intr.height_px;
    if !same(rgb.width_px, rgb.height_px) || !same(d.width_px, d.height_px) {
        return Err(CalibrationError::FrameSize {
            frame_width_px: rgb.width_px,
            frame_height_px: rgb.height_px,
            depth_width_px: d.width_px,
            depth_height_px: d.height_px,
            width_px: intr.width_px,
            height_px: intr.height_px,
        });
    }
    let n = intr.width_px as usize * intr.height_px as usize;
    if rgb.data.len() != 3 * n {
        return Err(CalibrationError::FrameData { what: "rgb", expected: 3 * n, got: rgb.data.len() });
    }
    if d.data.len() != n {
        return Err(CalibrationError::FrameData { what: "depth", expected: n, got: d.data.len() });
    }
    Ok(())
}

/// `camera` with its position moved by `-offset_m` (base frame).
fn corrected(camera: &CameraModel, offset_m: &Vector3<f64>) -> CameraModel {
    let mut c = camera.clone();
    for (t, o) in c.T_base_camera.translation_m.iter_mut().zip(offset_m.iter()) {
        *t -= o;
    }
    c
}

/// Share of `silhouette`'s pixels without a measured depth within [`DEPTH_TOLERANCE_M`]
/// of its predicted depth (0 for an empty silhouette).
fn mismatch(silhouette: &RobotMask, depth_m: &[f32]) -> f64 {
    let (mut covered, mut missing) = (0usize, 0usize);
    for (i, &d) in depth_m.iter().enumerate() {
        if let Some(near) = silhouette.near_depth_m(i) {
            covered += 1;
            let seen = d.is_finite() && (d - near).abs() <= DEPTH_TOLERANCE_M;
            missing += usize::from(!seen);
        }
    }
    if covered == 0 {
        0.0
    } else {
        missing as f64 / covered as f64
    }
}

/// The valid measured pixels of `window` (every [`SAMPLE_STRIDE_PX`]-th), back-projected
/// into the base frame with `camera`.
fn window_points(camera: &CameraModel, window: &RobotMask, depth_m: &[f32]) -> Vec<Point3<f64>> {
    let (w, h) = (camera.intrinsics.width_px as usize, camera.intrinsics.height_px as usize);
    let T_base_camera = camera.T_base_camera();
    let mut out = Vec::new();
    for row in (0..h).step_by(SAMPLE_STRIDE_PX) {
        for col in (0..w).step_by(SAMPLE_STRIDE_PX) {
            let i = row * w + col;
            let Some(&d) = depth_m.get(i) else { continue };
            if !window.covers(i) || !d.is_finite() || d <= 0.0 {
                continue;
            }
            let p = camera.intrinsics.backproject(PixelPoint::new(col as f64, row as f64), f64::from(d));
            out.push(T_base_camera * p);
        }
    }
    out
}

/// The height of the table plane among `points` (base frame, advertised calibration): the
/// most populated height bin near z = 0, refined by the mean height around it; `None`
/// when no bin holds [`MIN_TABLE_POINTS`].
fn table_height_m(points: &[Point3<f64>]) -> Option<f64> {
    let bins = (2.0 * TABLE_SEARCH_M / TABLE_BIN_M).round() as usize;
    let mut count = vec![0usize; bins];
    let bin_of = |z: f64| {
        let b = ((z + TABLE_SEARCH_M) / TABLE_BIN_M).floor();
        (b >= 0.0 && b < bins as f64).then_some(b as usize)
    };
    for p in points {
        if let Some(b) = bin_of(p.z) {
            count[b] += 1;
        }
    }
    let (peak, &n) = count.iter().enumerate().max_by_key(|&(_, n)| *n)?;
    if n < MIN_TABLE_POINTS {
        return None;
    }
    let centre = (peak as f64 + 0.5) * TABLE_BIN_M - TABLE_SEARCH_M;
    let near: Vec<f64> = points.iter().map(|p| p.z).filter(|z| (z - centre).abs() <= 1.5 * TABLE_BIN_M).collect();
    Some(near.iter().sum::<f64>() / near.len().max(1) as f64)
}

/// One robot primitive ready for distance queries.
#[derive(Debug, Clone)]
struct Primitive {
    shape: Shape,
    /// Maps base-frame points into the shape's frame.
    T_shape_base: Isometry3<f64>,
    /// Maps the shape's frame into the base frame (for normals).
    T_base_shape: Isometry3<f64>,
    /// Radius (metres) of a sphere about the shape's origin that holds it.
    bound_m: f64,
}

/// The posed robot's surface: the union of its primitives, queried for signed distance.
#[derive(Debug, Clone)]
struct RobotSurface {
    primitives: Vec<Primitive>,
}

impl RobotSurface {
    fn new(shapes: &[PosedShape]) -> Self {
        let primitives = shapes
            .iter()
            .map(|s| {
                let bound_m = match s.shape {
                    Shape::Box { size_m } => 0.5 * Vector3::from(size_m).norm(),
                    Shape::Cylinder { radius_m, length_m } => radius_m.hypot(0.5 * length_m),
                    Shape::Sphere { radius_m } => radius_m,
                };
                Primitive {
                    shape: s.shape,
                    T_shape_base: s.T_base_shape.inverse(),
                    T_base_shape: s.T_base_shape,
                    bound_m,
                }
            })
            .collect();
        Self { primitives }
    }

    /// The signed distance (metres, negative inside) of base-frame point `p` to the
    /// nearest primitive and the outward unit normal there (base frame); `None` without
    /// primitives. Outside the robot this is the exact distance to the union's surface.
    fn distance(&self, p: &Point3<f64>) -> Option<(f64, Vector3<f64>)> {
        let mut best: Option<(f64, Vector3<f64>)> = None;
        for prim in &self.primitives {
            let local = prim.T_shape_base * p;
            // A lower bound of the distance: skip shapes that cannot be nearer.
            if let Some((d, _)) = best {
                if local.coords.norm() - prim.bound_m >= d {
                    continue;
                }
            }
            let (d, n) = shape_distance(&prim.shape, &local.coords);
            if best.is_none_or(|(b, _)| d < b) {
                best = Some((d, prim.T_base_shape.rotation * n));
            }
        }
        best
    }
}

/// `1` for non-negative values, `-1` otherwise.
fn sign(v: f64) -> f64 {
    if v < 0.0 {
        -1.0
    } else {
        1.0
    }
}

/// The signed distance of `p` (shape frame) to a shape's surface and the outward unit
/// normal there (shape frame). Cylinders are capped, along the shape's z axis.
fn shape_distance(shape: &Shape, p: &Vector3<f64>) -> (f64, Vector3<f64>) {
    match *shape {
        Shape::Sphere { radius_m } => {
            let r = p.norm();
            let n = if r > 1e-12 { p / r } else { Vector3::z() };
            (r - radius_m, n)
        }
        Shape::Box { size_m } => {
            let q = Vector3::new(p.x.abs() - 0.5 * size_m[0], p.y.abs() - 0.5 * size_m[1], p.z.abs() - 0.5 * size_m[2]);
            let s = Vector3::new(sign(p.x), sign(p.y), sign(p.z));
            if q.max() > 0.0 {
                let out = q.map(|v| v.max(0.0));
                let d = out.norm();
                (d, out.component_mul(&s) / d)
            } else {
                let k = q.imax();
                let mut n = Vector3::zeros();
                n[k] = s[k];
                (q[k], n)
            }
        }
        Shape::Cylinder { radius_m, length_m } => {
            let rho = p.x.hypot(p.y);
            let radial = if rho > 1e-12 { Vector3::new(p.x / rho, p.y / rho, 0.0) } else { Vector3::x() };
            let axial = Vector3::new(0.0, 0.0, sign(p.z));
            let (dr, dz) = (rho - radius_m, p.z.abs() - 0.5 * length_m);
            if dr > 0.0 || dz > 0.0 {
                let (a, b) = (dr.max(0.0), dz.max(0.0));
                let d = a.hypot(b);
                (d, (radial * a + axial * b) / d)
            } else if dr > dz {
                (dr, radial)
            } else {
                (dz, axial)
            }
        }
    }
}

/// The offset fit's result.
#[derive(Debug, Clone, PartialEq)]
struct OffsetFit {
    /// The calibration error, base frame, metres.
    offset_m: Vector3<f64>,
    /// Points matched to the robot in the last iteration.
    points: usize,
    /// RMS signed distance (metres) of those points at the offset.
    rms_m: f64,
}

/// Fits the translation `o` that brings the measured `points` (base frame, advertised
/// calibration) onto the robot's surface: Gauss-Newton on the signed distances of
/// `p - o`, each point weighted by Tukey's biweight of its distance with a cut-off that
/// shrinks along [`CUTOFF_SCHEDULE_M`].
fn fit_offset(surface: &RobotSurface, points: &[Point3<f64>]) -> Result<OffsetFit, CalibrationError> {
    let mut o = Vector3::zeros();
    let mut last_step_m = f64::INFINITY;
    let mut used = 0;
    for it in 0..MAX_ITERATIONS {
        let cutoff = CUTOFF_SCHEDULE_M[it.min(CUTOFF_SCHEDULE_M.len() - 1)];
        let mut h = Matrix3::zeros();
        let mut g = Vector3::zeros();
        let (mut sum_w, mut sum_sq) = (0.0, 0.0);
        used = 0;
        for p in points {
            let Some((d, n)) = surface.distance(&(p - o)) else { continue };
            if d.abs() >= cutoff {
                continue;
            }
            let u = d / cutoff;
            let w = (1.0 - u * u).powi(2);
            h += n * n.transpose() * w;
            g += n * (w * d);
            sum_w += w;
            sum_sq += d * d;
            used += 1;
        }
        if used < MIN_FIT_POINTS {
            return Err(CalibrationError::TooFewDepthPoints {
                found: used,
                needed: MIN_FIT_POINTS,
                window_m: WINDOW_MARGIN_M,
            });
        }
        // A little damping keeps directions the points do not constrain where they are.
        h += Matrix3::identity() * (1e-6 * sum_w);
        let Some(step) = h.cholesky().map(|c| c.solve(&g)) else {
            return Err(CalibrationError::NotConverged { iterations: it + 1, last_step_m, points: used });
        };
        o += step;
        last_step_m = step.norm();
        if !last_step_m.is_finite() {
            break;
        }
        if it + 1 >= CUTOFF_SCHEDULE_M.len() && last_step_m < CONVERGED_STEP_M {
            return Ok(OffsetFit { offset_m: o, points: used, rms_m: (sum_sq / used as f64).sqrt() });
        }
    }
    Err(CalibrationError::NotConverged { iterations: MAX_ITERATIONS, last_step_m, points: used })
}

/// The pixels of `mask`'s outline: silhouette pixels with a 4-neighbour outside it (the
/// image border is no outline), widened by [`OUTLINE_RADIUS_PX`] to either side.
fn outline(mask: &RobotMask) -> Vec<bool> {
    let (w, h) = (mask.width_px() as usize, mask.height_px() as usize);
    let mut edge = vec![false; w * h];
    for row in 0..h {
        for col in 0..w {
            let i = row * w + col;
            if !mask.covers(i) {
                continue;
            }
            let out = (col > 0 && !mask.covers(i - 1))
                || (col + 1 < w && !mask.covers(i + 1))
                || (row > 0 && !mask.covers(i - w))
                || (row + 1 < h && !mask.covers(i + w));
            edge[i] = out;
        }
    }
    let r = OUTLINE_RADIUS_PX;
    let mut thick = vec![false; w * h];
    for row in 0..h {
        for col in 0..w {
            if !edge[row * w + col] {
                continue;
            }
            for rr in row.saturating_sub(r)..=(row + r).min(h - 1) {
                for cc in col.saturating_sub(r)..=(col + r).min(w - 1) {
                    thick[rr * w + cc] = true;
                }
            }
        }
    }
    thick
}

/// `rgb` with the outlines of `advertised` in [`ADVERTISED_RGB`], of `corrected` in
/// [`CORRECTED_RGB`] and of both in [`BOTH_RGB`].
fn overlay(rgb: &[u8], advertised: &RobotMask, corrected: &RobotMask) -> Vec<u8> {
    let (a, c) = (outline(advertised), outline(corrected));
    let mut out = rgb.to_vec();
    for (i, px) in out.chunks_exact_mut(3).enumerate() {
        let colour = match (a.get(i).copied().unwrap_or(false), c.get(i).copied().unwrap_or(false)) {
            (true, true) => BOTH_RGB,
            (true, false) => ADVERTISED_RGB,
            (false, true) => CORRECTED_RGB,
            (false, false) => continue,
        };
        px.copy_from_slice(&colour);
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::test_scenes::*;
    use gam_core::nalgebra::Isometry3;
    use gam_core::robot::PANDA_READY_Q;
    use gam_core::wire::{Appearance, ObjectKind};
    use std::time::Instant;

    /// The robot posed somewhere, its true camera and a frame of it.
    struct Shot {
        name: &'static str,
        q_rad: [f64; ARM_DOF],
        gripper_width_m: f64,
        camera: CameraModel,
        frame: Frame,
    }

    /// A reaching pose: the TCP over the table in front of the robot, pointing down.
    fn reach_q() -> [f64; ARM_DOF] {
        let mut robot = RobotModel::panda().unwrap();
        let ready = robot.tcp_pose(&PANDA_READY_Q);
        let target = Isometry3::from_parts(gam_core::nalgebra::Translation3::new(0.58, -0.18, 0.12), ready.rotation);
        robot.ik_tcp(&target, &PANDA_READY_Q).unwrap()
    }

    /// Renders the robot at `q_rad` in a scene of a few objects, seen by `camera` (the
    /// world's default camera when `None`).
    fn shot(name: &'static str, q_rad: [f64; ARM_DOF], camera: Option<CameraModel>) -> Shot {
        let mut spec = scene(
            vec![
                block("red", RED, [0.45, 0.15], 0.3),
                obj("cup", ObjectKind::Cup, WHITE, [0.07, 0.07, 0.07], [0.4, -0.25], 0.0),
                block("blue", BLUE, [0.7, 0.05], 0.0),
            ],
            Appearance::default(),
        );
        spec.robot_q_rad = Some(q_rad);
        spec.camera = camera;
        let mut w = world(&spec);
        let frame = w.render_now();
        let s = w.state();
        Shot { name, q_rad: s.q_rad, gripper_width_m: s.gripper_width_m, camera: w.camera().clone(), frame }
    }

    /// The true camera translated by `offset` (base frame): what a miscalibrated robot
    /// advertises.
    fn advertised(camera: &CameraModel, offset: [f64; 3]) -> CameraModel {
        corrected(camera, &-Vector3::from(offset))
    }

    fn check(s: &Shot, offset: [f64; 3]) -> Result<CalibrationCheck, CalibrationError> {
        let mut robot = RobotModel::panda().unwrap();
        let t = Instant::now();
        let c = check_calibration(&mut robot, &advertised(&s.camera, offset), &s.frame, &s.q_rad, s.gripper_width_m);
        eprintln!("{} offset {offset:?}: {:.0} ms: {c:?}", s.name, t.elapsed().as_secs_f64() * 1e3);
        c
    }

    /// Estimated minus true offset, metres.
    fn error_m(c: &CalibrationCheck, offset: [f64; 3]) -> f64 {
        (Vector3::from(c.offset_base_m) - Vector3::from(offset)).norm()
    }

    fn shots() -> Vec<Shot> {
        vec![shot("ready", PANDA_READY_Q, None), shot("reach", reach_q(), None)]
    }

    #[test]
    fn calibration_right_and_shifted_at_two_poses() {
        for s in shots() {
            let right = check(&s, [0.0; 3]).unwrap();
            eprintln!("{}: right: offset error {:.2} mm", s.name, 1e3 * right.offset_norm_m());
            assert!(right.silhouette_px > 3000, "{}: {right:?}", s.name);
            assert!(right.offset_norm_m() < 0.002, "{}: {right:?}", s.name);
            assert!(right.mismatch_share < 0.03, "{}: {right:?}", s.name);
            assert!(right.corrected_mismatch_share < 0.03, "{}: {right:?}", s.name);
            assert!(right.points_used >= MIN_FIT_POINTS);
            for offset in [[0.0, 0.02, 0.0], [0.015, 0.0, -0.01], [-0.01, -0.015, 0.02]] {
                let c = check(&s, offset).unwrap();
                let e = error_m(&c, offset);
                eprintln!("{}: {offset:?}: offset error {:.2} mm", s.name, 1e3 * e);
                assert!(e < 0.005, "{}: {offset:?}: {c:?}", s.name);
                assert!(c.mismatch_share > right.mismatch_share + 0.1, "{}: {offset:?}: {c:?}", s.name);
                assert!(c.corrected_mismatch_share < 0.05, "{}: {offset:?}: {c:?}", s.name);
            }
        }
    }

    #[test]
    fn calibration_overlay_shows_both_outlines() {
        let s = shot("ready", PANDA_READY_Q, None);
        let offset = [0.0, 0.02, 0.0];
        let c = check(&s, offset).unwrap();
        let (w, h) = (s.frame.rgb.width_px, s.frame.rgb.height_px);
        assert_eq!((c.width_px, c.height_px), (w, h));
        assert_eq!(c.overlay_rgb.len(), 3 * w as usize * h as usize);
        // The true silhouette, inflated by 1 cm: the corrected outline lies on it.
        let mut robot = RobotModel::panda().unwrap();
        let truth = robot_mask(&mut robot, &s.camera, &s.q_rad, s.gripper_width_m, 0.01);
        let (mut red, mut green, mut green_near) = (0usize, 0usize, 0usize);
        for (i, px) in c.overlay_rgb.chunks_exact(3).enumerate() {
            if px == ADVERTISED_RGB {
                red += 1;
            } else if px == CORRECTED_RGB {
                green += 1;
                green_near += usize::from(truth.covers(i));
            }
        }
        eprintln!("overlay: {red} red, {green} green ({green_near} on the robot)");
        assert!(red > 500 && green > 500, "{red} red, {green} green");
        assert!(green_near * 100 >= green * 95, "{green_near} of {green} green pixels on the robot");
        // Elsewhere the overlay is the frame.
        let same = c.overlay_rgb.iter().zip(&s.frame.rgb.data).filter(|(a, b)| a == b).count();
        assert!(same * 10 > c.overlay_rgb.len() * 9);
    }

    #[test]
    fn calibration_robot_out_of_view_is_an_error() {
        // A camera looking straight down at the table's far corner.
        let corner = CameraModel::look_at(
            "corner",
            gam_core::Intrinsics::from_hfov(640, 480, 60f64.to_radians()),
            Point3::new(0.8, 0.5, 0.6),
            Point3::new(0.9, 0.55, 0.0),
        );
        let s = shot("corner", PANDA_READY_Q, Some(corner));
        let e = check(&s, [0.0; 3]).unwrap_err();
        eprintln!("{e}");
        assert!(
            matches!(e, CalibrationError::RobotOutOfView { found_px, needed_px: MIN_SILHOUETTE_PX } if found_px < 100),
            "{e:?}"
        );
        // A calibration that puts the robot out of view though the frame shows it.
        let s = shot("ready", PANDA_READY_Q, None);
        assert!(matches!(check(&s, [0.0, 1.5, 0.0]), Err(CalibrationError::RobotOutOfView { .. })));
    }

    #[test]
    fn calibration_frame_of_another_size_is_an_error() {
        let s = shot("ready", PANDA_READY_Q, None);
        let mut camera = s.camera.clone();
        camera.intrinsics = gam_core::Intrinsics::from_hfov(320, 240, 60f64.to_radians());
        let mut robot = RobotModel::panda().unwrap();
        let e = check_calibration(&mut robot, &camera, &s.frame, &s.q_rad, s.gripper_width_m).unwrap_err();
        eprintln!("{e}");
        assert!(matches!(e, CalibrationError::FrameSize { width_px: 320, height_px: 240, .. }), "{e:?}");
    }

    #[test]
    fn calibration_distance_to_primitives() {
        let cases = [
            (Shape::Sphere { radius_m: 0.1 }, [0.0, 0.0, 0.3], 0.2, [0.0, 0.0, 1.0]),
            (Shape::Box { size_m: [0.2, 0.4, 0.6] }, [0.3, 0.0, 0.0], 0.2, [1.0, 0.0, 0.0]),
            (Shape::Box { size_m: [0.2, 0.4, 0.6] }, [0.0, -0.15, 0.0], -0.05, [0.0, -1.0, 0.0]),
            (Shape::Box { size_m: [0.2, 0.2, 0.2] }, [0.4, 0.5, 0.0], 0.5, [0.6, 0.8, 0.0]),
            (Shape::Cylinder { radius_m: 0.05, length_m: 0.2 }, [0.0, 0.15, 0.0], 0.1, [0.0, 1.0, 0.0]),
            (Shape::Cylinder { radius_m: 0.05, length_m: 0.2 }, [0.0, 0.0, -0.13], 0.03, [0.0, 0.0, -1.0]),
            (Shape::Cylinder { radius_m: 0.05, length_m: 0.2 }, [0.02, 0.0, 0.05], -0.03, [1.0, 0.0, 0.0]),
            (Shape::Cylinder { radius_m: 0.05, length_m: 0.2 }, [0.08, 0.0, 0.14], 0.05, [0.6, 0.0, 0.8]),
        ];
        for (shape, p, d, n) in cases {
            let (got_d, got_n) = shape_distance(&shape, &Vector3::from(p));
            assert!((got_d - d).abs() < 1e-9 && (got_n - Vector3::from(n)).norm() < 1e-9, "{shape:?} {p:?}");
        }
    }

    #[test]
    fn calibration_survives_depth_noise_dropouts_and_large_errors() {
        let mut s = shot("noisy ready", PANDA_READY_Q, None);
        // 10% of the pixels without depth, the rest off by up to +-0.3% (about +-3.5 mm),
        // from a fixed linear congruential sequence.
        let mut x: u64 = 12345;
        for d in &mut s.frame.depth.data {
            x = x.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            let u = (x >> 33) as f64 / (1u64 << 31) as f64;
            if u < 0.1 {
                *d = f32::NAN;
            } else {
                *d += ((u - 0.55) * 0.006) as f32 * *d;
            }
        }
        for offset in [[0.0, 0.02, 0.0], [0.03, -0.03, 0.02]] {
            let c = check(&s, offset).unwrap();
            let e = error_m(&c, offset);
            eprintln!("{}: {offset:?}: offset error {:.2} mm", s.name, 1e3 * e);
            assert!(e < 0.005, "{offset:?}: {c:?}");
        }
    }
}
