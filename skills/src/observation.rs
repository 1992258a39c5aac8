//! The observation builder: it owns the step from grounded objects, a metric depth map
//! and dense image features to GAM's object-centric observation (paper Sec. 3.2), the
//! input of every action head. It owns the layout of that observation too, written out
//! below, so that weights trained elsewhere can rely on it.
//!
//! # Inputs
//!
//! [`ObservationInput`]: the calibrated camera ([`CameraModel`]: intrinsics, `T_base_camera`),
//! the depth map (metres along the camera z axis, NaN = invalid; the size of the intrinsics),
//! a dense [`FeatureMap`] covering the whole image (any resolution), one
//! `Option<GroundedObject>` per object slot (`None` = ungrounded), and the joint state at
//! the current and the previous frame.
//!
//! # Output layout ([`Observation`])
//!
//! **Grid.** The image (`W` x `H` pixels) is split into `G` x `G` cells (`G` =
//! [`ObservationConfig::grid`], 16), each `W/G` x `H/G` pixels (40 x 30 for 640 x 480).
//! Cell `(r, c)` (row 0 at the image top) has index `r * G + c` and spans
//! `x in [c*W/G - 0.5, (c+1)*W/G - 0.5]`, `y in [r*H/G - 0.5, (r+1)*H/G - 0.5]` in
//! continuous pixel coordinates (OpenCV: the centre of the top-left pixel is (0, 0)).
//!
//! - `box_cover[r*G + c]`: `max_i area(u_i ∩ cell) / area(cell)` over the present objects'
//!   2D boxes `u_i` (continuous areas);
//! - `silhouette_cover[r*G + c]`: the fraction of the cell's pixels whose centre lies in the
//!   robot silhouette (the robot's URDF primitives posed by forward kinematics at `q_rad`,
//!   `gripper_width_m`, projected with the camera calibration; geometry, not visibility:
//!   robot parts hidden behind objects count, parts nearer than 1 cm to the camera are
//!   clipped away);
//! - `cell_kept[r*G + c]` = `box_cover >= 0.30 || silhouette_cover > 0.10`
//!   ([`cell_is_kept`]; thresholds [`ObservationConfig::box_cover_min`],
//!   [`ObservationConfig::silhouette_cover_min`]; decided in f64 before the covers are
//!   stored as f32).
//!
//! **Image tokens.** `image_tokens`: `G*G*C` f32, cell-major then channel
//! (`image_tokens[(r*G + c)*C + k]`), `C` = `feature_channels` = the feature map's
//! channels. A kept cell holds the area-weighted average of the feature map over the
//! cell's region of the feature map (the feature map spans the image: cell `(r, c)`
//! covers feature columns `[c*Wf/G, (c+1)*Wf/G)` and rows `[r*Hf/G, (r+1)*Hf/G)`, with
//! fractional pixels weighted by their overlap); a cell that is not kept is all zeros.
//!
//! **Detection tokens.** `objects`: exactly [`ObservationConfig::max_objects`] slots
//! ([`ObjectTokenInput`]), in the order of [`ObservationInput::objects`]; slots beyond the
//! given objects are absent. For a present object, the depth map is back-projected with the
//! intrinsics, transformed to the base frame with `T_base_camera`, and cropped to the
//! points inside `box_base` inflated by [`ObservationConfig::box_inflation_m`] on every side
//! (faces included; pixels with NaN or non-positive depth are skipped). Of the
//! `points_in_box` cropped points, `P` = [`ObservationConfig::points_per_object`] are
//! sampled into `points_base` (base frame, metres, f32): without replacement when there
//! are at least `P`, `P` draws with replacement when there are fewer, none when there are
//! none. Slot `i` samples with `ChaCha8Rng::seed_from_u64(seed)` on stream `i`
//! (`set_stream(i)`): `rand::seq::index::sample(rng, n, P)` (rand 0.8) picks the indices
//! into the crop (in row-major pixel order) without replacement, `P` calls of
//! `rng.gen_range(0..n)` with replacement; so a seed gives the same sample bit for bit.
//! An absent slot has `present = false`, an all-zero descriptor and no points (the head
//! puts its learned null token in all of the slot's token positions).
//!
//! The descriptor `z_i` (f32, [`descriptor_len`]`(F)` values, 576 for `F` = 8;
//! offsets in [`DescriptorLayout`]):
//!
//! | offset (F = 8) | offset (any F) | len     | content |
//! |---------------:|---------------:|--------:|---------|
//! | 0              | 0              | 4       | normalized 2D box `[x0/W, y0/H, x1/W, y1/H]` (`W`, `H` of the intrinsics) |
//! | 4              | 4              | 3       | box centre `c_i`, base frame, metres `[x, y, z]` |
//! | 7              | 7              | 6F = 48 | Fourier features `γ(c_i)`: value `7 + 6k + 2a` is `sin(2^k π c_a)`, `7 + 6k + 2a + 1` is `cos(2^k π c_a)`, for frequency `k = 0..F-1` (outer) and axis `a = x, y, z` (inner) |
//! | 55             | 7 + 6F         | 512     | point-cloud feature `φ(P_i)` ([`POINT_FEATURE_DIM`]): zeros here; the head's point encoder fills it from `points_base` |
//! | 567            | 519 + 6F       | 3       | extents `e_i`: full side lengths along the box axes, metres |
//! | 570            | 522 + 6F       | 6       | 6D rotation `r_i` = first two columns of the box rotation (base frame), `[r00, r10, r20, r01, r11, r21]` ([`OrientedBox3::rotation_6d`]) |
//!
//! **State-history token.** `state_history`: 16 f32 = `[q_rad (7), gripper_width_m (1),
//! prev_q_rad (7), prev_gripper_width_m (1)]` (radians, metres).
//!
//! With `M` tokens per object the head sees `L = G^2 + M*N + 1` condition tokens.

mod builder;
mod silhouette;

pub use builder::ObservationBuilder;

use gam_core::camera::CameraModel;
use gam_core::geometry::{Box2, OrientedBox3, PixelPoint};
use gam_core::image::DepthImage;
use gam_core::robot::{RobotModel, ARM_DOF};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use silhouette::SilhouetteRaster;

pub use gam_core::layout::{descriptor_len, DescriptorLayout, POINT_FEATURE_DIM, STATE_HISTORY_LEN};

/// Camera z (metres) under which a box corner counts as behind the camera for the crop
/// rectangle (the whole image is visited then).
const CROP_NEAR_M: f64 = 1e-6;

/// The observation builder's constants; [`Default`] holds the paper's values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObservationConfig {
    /// Grid side `G`: the image is split into `G` x `G` cells (16).
    pub grid: usize,
    /// A cell is kept if some object's 2D box covers at least this fraction of it (0.30).
    pub box_cover_min: f64,
    /// ... or if the robot silhouette covers more than this fraction of it (0.10).
    pub silhouette_cover_min: f64,
    /// Points `P` sampled per object (512).
    pub points_per_object: usize,
    /// Margin added to each side of the 3D box before cropping, metres (0.01).
    pub box_inflation_m: f64,
    /// Fourier frequencies `F` of the centre encoding (8).
    pub fourier_freqs: usize,
    /// Object slots `N` (2: roles "object" and "destination").
    pub max_objects: usize,
    /// Seed of the point sampler.
    pub seed: u64,
}

impl ObservationConfig {
    /// The sizes a head's weights fix.
    pub fn shape(&self) -> gam_core::layout::ObservationShape {
        gam_core::layout::ObservationShape {
            grid: self.grid,
            max_objects: self.max_objects,
            points_per_object: self.points_per_object,
            fourier_freqs: self.fourier_freqs,
        }
    }
}

impl Default for ObservationConfig {
    fn default() -> Self {
        Self {
            grid: 16,
            box_cover_min: 0.30,
            silhouette_cover_min: 0.10,
            points_per_object: 512,
            box_inflation_m: 0.01,
            fourier_freqs: 8,
            max_objects: 2,
            seed: 0,
        }
    }
}

/// Dense image features covering the whole image, row-major HWC f32
/// (`data[(y * width + x) * channels + k]`).
#[derive(Clone, PartialEq)]
pub struct FeatureMap {
    /// Feature pixels per row.
    pub width: usize,
    /// Feature rows.
    pub height: usize,
    /// Channels `C` per feature pixel.
    pub channels: usize,
    /// `width * height * channels` values, HWC.
    pub data: Vec<f32>,
}

impl std::fmt::Debug for FeatureMap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "FeatureMap({}x{}x{}, {} values)", self.width, self.height, self.channels, self.data.len())
    }
}

impl FeatureMap {
    /// A feature map from raw HWC values; checks that it is non-empty and sized right.
    pub fn new(width: usize, height: usize, channels: usize, data: Vec<f32>) -> Result<Self, ObservationError> {
        let map = Self { width, height, channels, data };
        map.check()?;
        Ok(map)
    }

    /// An all-zero feature map.
    pub fn zeros(width: usize, height: usize, channels: usize) -> Self {
        Self { width, height, channels, data: vec![0.0; width * height * channels] }
    }

    /// The `channels` values of feature pixel (x, y).
    pub fn pixel(&self, x: usize, y: usize) -> &[f32] {
        let i = (y * self.width + x) * self.channels;
        &self.data[i..i + self.channels]
    }

    fn check(&self) -> Result<(), ObservationError> {
        if self.width == 0 || self.height == 0 || self.channels == 0 {
            return Err(ObservationError::EmptyFeatureMap {
                width: self.width,
                height: self.height,
                channels: self.channels,
            });
        }
        let expected = self.width * self.height * self.channels;
        if self.data.len() != expected {
            return Err(ObservationError::FeatureDataLength {
                width: self.width,
                height: self.height,
                channels: self.channels,
                expected,
                got: self.data.len(),
            });
        }
        Ok(())
    }
}

/// One grounded object, as a grounder returns it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundedObject {
    /// The slot's role, e.g. "object" or "destination".
    pub role: String,
    /// The grounder's label (the query text or category).
    pub label: String,
    /// 2D box `u_i` in pixels of the image.
    pub box_2d: Box2,
    /// Metric oriented 3D box `b_i` in the robot base frame.
    pub box_base: OrientedBox3,
    /// The grounder's confidence.
    pub score: f64,
}

/// Everything one observation is built from.
#[derive(Debug, Clone, Copy)]
pub struct ObservationInput<'a> {
    /// Calibrated camera of the image: intrinsics and `T_base_camera`.
    pub camera: &'a CameraModel,
    /// Metric depth along the camera z axis, the size of the intrinsics; NaN = invalid.
    pub depth: &'a DepthImage,
    /// Dense features covering the whole image.
    pub features: &'a FeatureMap,
    /// One entry per object slot (at most `max_objects`); `None` = ungrounded.
    pub objects: &'a [Option<GroundedObject>],
    /// Arm joints now, radians.
    pub q_rad: [f64; ARM_DOF],
    /// Gripper width now, metres.
    pub gripper_width_m: f64,
    /// Arm joints at the previous frame.
    pub prev_q_rad: [f64; ARM_DOF],
    /// Gripper width at the previous frame.
    pub prev_gripper_width_m: f64,
}

/// The detection-token input of one object slot.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectTokenInput {
    /// Whether the slot holds a grounded object.
    pub present: bool,
    /// `z_i` (layout in the module docs and [`DescriptorLayout`]); all zeros when absent.
    pub descriptor: Vec<f32>,
    /// `P` sampled points of the cropped cloud, base frame, metres; empty when absent or
    /// when no point was inside the box.
    pub points_base: Vec<[f32; 3]>,
    /// How many points the crop found before sampling.
    pub points_in_box: usize,
}

/// GAM's object-centric observation (layout in the module docs).
#[derive(Clone, PartialEq)]
pub struct Observation {
    /// Grid side `G`.
    pub grid: usize,
    /// `G*G`, row-major (row 0 at the image top): whether the cell's image token is kept.
    pub cell_kept: Vec<bool>,
    /// `G*G`: largest fraction of the cell covered by a present object's 2D box.
    pub box_cover: Vec<f32>,
    /// `G*G`: fraction of the cell's pixels covered by the robot silhouette.
    pub silhouette_cover: Vec<f32>,
    /// `G*G*C`: pooled features, `[(r*G + c)*C + k]`, zero where the cell is not kept.
    pub image_tokens: Vec<f32>,
    /// `C`, the feature channels.
    pub feature_channels: usize,
    /// Exactly `max_objects` slots.
    pub objects: Vec<ObjectTokenInput>,
    /// `[q (7), gripper (1), prev q (7), prev gripper (1)]`.
    pub state_history: Vec<f32>,
}

impl std::fmt::Debug for Observation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Observation")
            .field("grid", &self.grid)
            .field("cells_kept", &self.cell_kept.iter().filter(|k| **k).count())
            .field("feature_channels", &self.feature_channels)
            .field(
                "objects",
                &self.objects.iter().map(|o| (o.present, o.points_in_box, o.points_base.len())).collect::<Vec<_>>(),
            )
            .field("state_history", &self.state_history)
            .finish()
    }
}

impl Observation {
    /// The `C` pooled features of cell (row, col).
    pub fn image_token(&self, row: usize, col: usize) -> &[f32] {
        let i = (row * self.grid + col) * self.feature_channels;
        &self.image_tokens[i..i + self.feature_channels]
    }

    /// How many cells are kept.
    pub fn kept_cells(&self) -> usize {
        self.cell_kept.iter().filter(|k| **k).count()
    }
}

/// Why an observation could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObservationError {
    /// The builder's config cannot work (for example `grid = 0`).
    #[error("observation config: {0}")]
    InvalidConfig(String),
    /// The camera's intrinsics or extrinsics are not usable.
    #[error("camera `{camera}`: intrinsics are invalid (need finite fx, fy > 0, cx, cy, a non-empty image and a finite pose)")]
    InvalidIntrinsics {
        /// The camera's name.
        camera: String,
    },
    /// The depth map's size differs from the image size of the intrinsics.
    #[error(
        "depth map is {depth_width_px}x{depth_height_px} but the intrinsics of camera `{camera}` are \
         {intrinsics_width_px}x{intrinsics_height_px}"
    )]
    DepthSizeMismatch {
        /// The camera's name.
        camera: String,
        /// Depth map width.
        depth_width_px: u32,
        /// Depth map height.
        depth_height_px: u32,
        /// Image width of the intrinsics.
        intrinsics_width_px: u32,
        /// Image height of the intrinsics.
        intrinsics_height_px: u32,
    },
    /// The depth map's data does not match its size.
    #[error("depth map {width_px}x{height_px} needs {expected} values, has {got}")]
    DepthDataLength {
        /// Depth map width.
        width_px: u32,
        /// Depth map height.
        height_px: u32,
        /// `width_px * height_px`.
        expected: usize,
        /// Values present.
        got: usize,
    },
    /// The feature map has no pixels or no channels.
    #[error("feature map is empty ({width}x{height}x{channels})")]
    EmptyFeatureMap {
        /// Feature map width.
        width: usize,
        /// Feature map height.
        height: usize,
        /// Channels per feature pixel.
        channels: usize,
    },
    /// The feature map's data does not match its size.
    #[error("feature map {width}x{height}x{channels} needs {expected} values, has {got}")]
    FeatureDataLength {
        /// Feature map width.
        width: usize,
        /// Feature map height.
        height: usize,
        /// Channels per feature pixel.
        channels: usize,
        /// `width * height * channels`.
        expected: usize,
        /// Values present.
        got: usize,
    },
    /// More objects than object slots.
    #[error("{given} objects for {max} object slots")]
    TooManyObjects {
        /// Objects given.
        given: usize,
        /// `max_objects` of the config.
        max: usize,
    },
    /// A grounded object's boxes are not usable.
    #[error("object slot {slot} (`{role}`): {reason}")]
    InvalidObject {
        /// The object's slot.
        slot: usize,
        /// The object's role.
        role: String,
        /// What is wrong.
        reason: String,
    },
    /// A joint position or gripper width is NaN or infinite.
    #[error("state history: {what} is not finite")]
    NonFiniteState {
        /// Which input field.
        what: &'static str,
    },
}

/// The keep rule: `box_cover >= box_cover_min` or `silhouette_cover > silhouette_cover_min`.
pub fn cell_is_kept(box_cover: f64, silhouette_cover: f64, config: &ObservationConfig) -> bool {
    box_cover >= config.box_cover_min || silhouette_cover > config.silhouette_cover_min
}

/// Per-cell box coverage on a `grid` x `grid` split of a `width_px` x `height_px` image:
/// `max_i area(box_i ∩ cell) / area(cell)`, row-major.
pub fn box_cover_cells(boxes: &[Box2], width_px: u32, height_px: u32, grid: usize) -> Vec<f64> {
    let mut out = vec![0.0; grid * grid];
    if grid == 0 {
        return out;
    }
    let cw = f64::from(width_px) / grid as f64;
    let ch = f64::from(height_px) / grid as f64;
    let area = cw * ch;
    if area <= 0.0 {
        return out;
    }
    for b in boxes {
        for r in 0..grid {
            let (y0, y1) = (r as f64 * ch - 0.5, (r + 1) as f64 * ch - 0.5);
            let dy = b.y1_px.min(y1) - b.y0_px.max(y0);
            if dy.is_nan() || dy <= 0.0 {
                continue;
            }
            for c in 0..grid {
                let (x0, x1) = (c as f64 * cw - 0.5, (c + 1) as f64 * cw - 0.5);
                let dx = b.x1_px.min(x1) - b.x0_px.max(x0);
                if dx > 0.0 {
                    let cover = dx * dy / area;
                    let cell = &mut out[r * grid + c];
                    *cell = cell.max(cover);
                }
            }
        }
    }
    out
}

/// The descriptor `z_i` of a present object (layout in the module docs), for an image of
/// `width_px` x `height_px` and `fourier_freqs` frequencies; the point-feature slot is zero.
pub fn object_descriptor(object: &GroundedObject, width_px: u32, height_px: u32, fourier_freqs: usize) -> Vec<f32> {
    let layout = DescriptorLayout::new(fourier_freqs);
    let mut z = vec![0.0f32; layout.len];
    let ub = object.box_2d.normalized(width_px, height_px);
    for (dst, v) in z[layout.box_2d..layout.box_2d + 4].iter_mut().zip(ub) {
        *dst = v as f32;
    }
    let c = object.box_base.center_m;
    for (dst, v) in z[layout.center..layout.center + 3].iter_mut().zip(c) {
        *dst = v as f32;
    }
    for k in 0..fourier_freqs {
        let scale = 2f64.powi(k as i32) * std::f64::consts::PI;
        for (a, v) in c.iter().enumerate() {
            let (s, co) = (scale * v).sin_cos();
            let i = layout.fourier + 6 * k + 2 * a;
            z[i] = s as f32;
            z[i + 1] = co as f32;
        }
    }
    for (dst, v) in z[layout.extents..layout.extents + 3].iter_mut().zip(object.box_base.extents_m) {
        *dst = v as f32;
    }
    for (dst, v) in z[layout.rotation_6d..layout.rotation_6d + 6].iter_mut().zip(object.box_base.rotation_6d()) {
        *dst = v as f32;
    }
    z
}

/// Inclusive pixel rectangle `(col0, col1, row0, row1)` that holds the image of every
/// point of `box_base`, clamped to a `width` x `height` image; `None` when it misses the
/// image. When a corner is (nearly) behind the camera the whole image is returned.
fn crop_rect(camera: &CameraModel, box_base: &OrientedBox3, width: usize, height: usize) -> Option<[usize; 4]> {
    if width == 0 || height == 0 {
        return None;
    }
    let full = Some([0, width - 1, 0, height - 1]);
    let T_camera_base = camera.T_base_camera().inverse();
    let intr = &camera.intrinsics;
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for corner in box_base.corners() {
        let p = T_camera_base * corner;
        if p.z.is_nan() || p.z <= CROP_NEAR_M {
            return full;
        }
        let x = intr.fx_px * p.x / p.z + intr.cx_px;
        let y = intr.fy_px * p.y / p.z + intr.cy_px;
        if !x.is_finite() || !y.is_finite() {
            return full;
        }
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    // One pixel of margin against rounding; the box's image is the hull of its corners'.
    let c0 = (x0.floor() - 1.0).max(0.0);
    let c1 = (x1.ceil() + 1.0).min((width - 1) as f64);
    let r0 = (y0.floor() - 1.0).max(0.0);
    let r1 = (y1.ceil() + 1.0).min((height - 1) as f64);
    if c0 > c1 || r0 > r1 {
        return None;
    }
    // All four are clamped to the image above.
    Some([c0 as usize, c1 as usize, r0 as usize, r1 as usize])
}

/// Back-projects `depth` with the camera, transforms it to the base frame and keeps the
/// points inside `box_base` (faces included) into `out` (cleared first, base frame, f32);
/// returns how many. Pixels with NaN or non-positive depth are skipped. Only pixels inside
/// the bounding rectangle of the box's projected corners are visited, which gives the same
/// points as back-projecting the whole map. The depth map should have the intrinsics' size;
/// pixels beyond either are not visited.
pub fn crop_points_in_box(
    camera: &CameraModel,
    depth: &DepthImage,
    box_base: &OrientedBox3,
    out: &mut Vec<[f32; 3]>,
) -> usize {
    out.clear();
    let intr = &camera.intrinsics;
    let width = (depth.width_px.min(intr.width_px)) as usize;
    let height = (depth.height_px.min(intr.height_px)) as usize;
    let stride = depth.width_px as usize;
    if depth.data.len() < stride * depth.height_px as usize {
        return 0;
    }
    let Some([c0, c1, r0, r1]) = crop_rect(camera, box_base, width, height) else {
        return 0;
    };
    let T_base_camera = camera.T_base_camera();
    let T_box_camera = box_base.pose().inverse() * T_base_camera;
    let m = T_box_camera.rotation.to_rotation_matrix().into_inner();
    let t = T_box_camera.translation.vector;
    let h = box_base.extents() * 0.5;
    // Box-frame direction of the pixel ray (camera z = 1): a0 + col * ax + row * ay.
    let ax = m.column(0) / intr.fx_px;
    let ay = m.column(1) / intr.fy_px;
    let a0 = m.column(2) - ax * intr.cx_px - ay * intr.cy_px;
    for row in r0..=r1 {
        let base = a0 + ay * row as f64;
        let line = &depth.data[row * stride + c0..=row * stride + c1];
        for (col, &d) in (c0..).zip(line) {
            if d.is_nan() || d <= 0.0 || d.is_infinite() {
                continue;
            }
            let d = f64::from(d);
            let fc = col as f64;
            let lx = d * (base.x + ax.x * fc) + t.x;
            let ly = d * (base.y + ax.y * fc) + t.y;
            let lz = d * (base.z + ax.z * fc) + t.z;
            if lx.abs() <= h.x && ly.abs() <= h.y && lz.abs() <= h.z {
                let p = T_base_camera * intr.backproject(PixelPoint::new(fc, row as f64), d);
                out.push([p.x as f32, p.y as f32, p.z as f32]);
            }
        }
    }
    out.len()
}

#[cfg(test)]
mod tests;
