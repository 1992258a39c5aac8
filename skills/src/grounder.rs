//! Grounders: prompts (points or boxes) + a frame -> per object a 2D box, a metric
//! oriented 3D box in the robot base frame and a score, plus the depth map and the dense
//! features the observation builder pools.
//!
//! - [`SimTruthGrounder`] (`sim-truth`): the instance id under the prompt points, the
//!   object's true box from the world's `sim/truth`, with configurable, seeded noise on
//!   boxes and depth. A prompt on no object yields an ungrounded slot, never a guess.
//! - [`VisionGrounder`] (`vision`): from the RGB frame, the depth map and the robot's
//!   joint state alone (no instance ids, no truth): seeded region growing with colour and
//!   depth continuity, table plane and robot pixels removed, then a 2D box and an
//!   oriented 3D box fitted to the back-projected segment (see [`vision`]).
//! - [`RemoteGrounder`] (`remote=<key>`): a WildDet3D-style service over zenoh
//!   (`<key>`, PROTOCOL.md "Grounder").
//!
//! Callers that know the robot's joint state call [`Grounder::ground_with`] with a
//! [`GroundingInput`] carrying a [`RobotView`] (self-filter mask, TCP) for the frame;
//! [`Grounder::ground`] is the same without it.

pub mod vision;

use std::sync::Mutex;
use std::time::Duration;

use async_trait::async_trait;
use gam_bus::world::WorldClient;
use gam_core::codec::{self, BlobRef, DType};
use gam_core::geometry::{Box2, OrientedBox3, PixelPoint};
use gam_core::nalgebra::{Quaternion, UnitQuaternion, Vector3};
use gam_core::skill_wire::{GrounderPrompt, GrounderReply, GrounderRequest};
use gam_core::wire::{instance_ids, Frame, PROTOCOL_VERSION};
use gam_core::DepthImage;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use crate::observation::{FeatureMap, GroundedObject};
use gam_perception::RobotView;

pub use vision::{VisionConfig, VisionGrounder};

/// One object to ground: its role, label and prompt.
#[derive(Debug, Clone, PartialEq)]
pub struct Prompt {
    pub role: String,
    pub label: String,
    /// Visible prompt points (tracked), pixels of the frame.
    pub points: Vec<PixelPoint>,
    pub box_2d: Option<Box2>,
}

/// What a grounder returns for one frame.
#[derive(Debug, Clone)]
pub struct Grounding {
    /// One per prompt, in order; `None` = not grounded.
    pub objects: Vec<Option<GroundedObject>>,
    pub depth: DepthImage,
    pub features: FeatureMap,
}

/// What went wrong grounding.
#[derive(Debug, thiserror::Error)]
pub enum GrounderError {
    #[error("grounder `{grounder}` needs instance ids in the frame (ask the world with instance=true)")]
    NeedsInstanceIds { grounder: String },
    #[error("grounder `{grounder}`: {message}")]
    Backend { grounder: String, message: String },
}

/// Everything a grounder is given for one frame.
#[derive(Debug, Clone, Copy)]
pub struct GroundingInput<'a> {
    pub frame: &'a Frame,
    pub prompts: &'a [Prompt],
    /// What the caller knows of the robot on this frame (its pixels from the joint state,
    /// the TCP); grounders that read pixels leave the robot's out.
    pub robot: Option<&'a RobotView>,
}

/// Grounds prompts on a frame.
#[async_trait]
pub trait Grounder: Send + Sync {
    fn name(&self) -> &str;
    /// Whether frames must carry instance ids (simulator-only grounders).
    fn needs_instance_ids(&self) -> bool {
        false
    }
    async fn ground(&self, frame: &Frame, prompts: &[Prompt]) -> Result<Grounding, GrounderError>;

    /// Grounds with what the caller knows of the robot; the default ignores the robot
    /// and calls [`Grounder::ground`].
    async fn ground_with(&self, input: GroundingInput<'_>) -> Result<Grounding, GrounderError> {
        self.ground(input.frame, input.prompts).await
    }

    /// Goal `goal_id` starts: forget whatever was kept about the previous goal's targets.
    /// Anything drawn at random for the goal is drawn from the goal id, so that an
    /// episode's outcome does not depend on which episodes ran before it on this skill.
    fn begin_goal(&self, _goal_id: &str) {}
}

/// Channels of [`pixel_features`]: mean R, G, B and depth.
pub use gam_core::layout::PIXEL_FEATURE_CHANNELS;

/// Side of the square pixel block pooled into one feature cell.
const FEATURE_BLOCK_PX: usize = 8;

/// Dense features of a frame for grounders without a backbone: per 8x8 pixel block, the
/// mean of R, G, B (0..1) and of the valid depth (metres): 4 channels at 1/8 resolution.
pub fn pixel_features(frame: &Frame) -> FeatureMap {
    let (w, h) = (frame.rgb.width_px as usize, frame.rgb.height_px as usize);
    let (fw, fh) = (w.div_ceil(FEATURE_BLOCK_PX), h.div_ceil(FEATURE_BLOCK_PX));
    let mut sums = vec![0f32; fw * fh * PIXEL_FEATURE_CHANNELS];
    let mut counts = vec![0u32; fw * fh];
    let mut dcounts = vec![0u32; fw * fh];
    // Row by row, one 8-pixel run of a block at a time: each cell adds its pixels in the
    // same order as a plain x, y loop, so the sums are the same to the bit.
    let rows = frame.rgb.data.chunks_exact(3 * w).zip(frame.depth.data.chunks_exact(w)).take(h);
    for (y, (rgb_row, depth_row)) in rows.enumerate() {
        let first = (y / FEATURE_BLOCK_PX) * fw;
        let runs = rgb_row.chunks(3 * FEATURE_BLOCK_PX).zip(depth_row.chunks(FEATURE_BLOCK_PX));
        for (bx, (rgb, depth)) in runs.enumerate() {
            let c = first + bx;
            let Some(cell) = sums.get_mut(c * 4..c * 4 + 4) else { continue };
            let (mut r, mut g, mut b, mut dsum) = (cell[0], cell[1], cell[2], cell[3]);
            let mut valid = 0u32;
            for (px, &d) in rgb.chunks_exact(3).zip(depth) {
                r += f32::from(px[0]);
                g += f32::from(px[1]);
                b += f32::from(px[2]);
                if d.is_finite() {
                    dsum += d;
                    valid += 1;
                }
            }
            cell.copy_from_slice(&[r, g, b, dsum]);
            counts[c] += depth.len() as u32;
            dcounts[c] += valid;
        }
    }
    for c in 0..fw * fh {
        let n = counts[c].max(1) as f32;
        for k in 0..3 {
            sums[c * 4 + k] /= n * 255.0;
        }
        sums[c * 4 + 3] = if dcounts[c] > 0 { sums[c * 4 + 3] / dcounts[c] as f32 } else { 0.0 };
    }
    FeatureMap { width: fw, height: fh, channels: PIXEL_FEATURE_CHANNELS, data: sums }
}

/// Seeded noise a sim-truth grounder adds, to measure what grounding errors do.
#[derive(Debug, Clone, PartialEq)]
pub struct GroundingNoise {
    /// A fixed offset of every 3D box centre, base frame (metres).
    pub box_offset_m: [f64; 3],
    /// Gaussian noise on box centres (metres, per axis).
    pub box_sigma_m: f64,
    /// Gaussian noise on every valid depth pixel (metres).
    pub depth_sigma_m: f64,
    pub seed: u64,
}

impl Default for GroundingNoise {
    fn default() -> Self {
        Self { box_offset_m: [0.0; 3], box_sigma_m: 0.0, depth_sigma_m: 0.0, seed: 0 }
    }
}

/// Grounds from simulator truth: instance ids under the prompts, true boxes.
#[derive(Debug)]
pub struct SimTruthGrounder {
    world: WorldClient,
    noise: GroundingNoise,
    rng: Mutex<rand_chacha::ChaCha8Rng>,
}

impl SimTruthGrounder {
    pub fn new(world: WorldClient, noise: GroundingNoise) -> Self {
        let rng = Mutex::new(rand_chacha::ChaCha8Rng::seed_from_u64(noise.seed));
        Self { world, noise, rng }
    }
}

/// FNV-1a of `text`: a stable 64-bit hash (std's hasher may change between releases, and
/// the noise of a goal must not).
fn fnv1a64(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// The instance most prompt pixels land on (ties: the smallest id), ignoring nothing,
/// table and robot; a box prompt votes with every pixel inside it.
fn prompted_instance(frame: &Frame, prompt: &Prompt) -> Option<u16> {
    let inst = frame.instance.as_ref()?;
    let (w, h) = (inst.width_px, inst.height_px);
    let mut votes: std::collections::BTreeMap<u16, usize> = Default::default();
    let mut vote = |col: u32, row: u32| {
        let id = inst.get(col, row);
        if id >= instance_ids::FIRST_OBJECT {
            *votes.entry(id).or_default() += 1;
        }
    };
    for p in &prompt.points {
        if let Some((c, r)) = p.pixel(w, h) {
            vote(c, r);
        }
    }
    if prompt.points.is_empty() {
        if let Some(b) = &prompt.box_2d {
            let c0 = (b.x0_px + 0.5).floor().max(0.0) as u32;
            let r0 = (b.y0_px + 0.5).floor().max(0.0) as u32;
            let c1 = ((b.x1_px - 0.5).ceil().max(0.0) as u32).min(w.saturating_sub(1));
            let r1 = ((b.y1_px - 0.5).ceil().max(0.0) as u32).min(h.saturating_sub(1));
            for r in r0..=r1 {
                for c in c0..=c1 {
                    vote(c, r);
                }
            }
        }
    }
    votes.into_iter().max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0))).map(|(id, _)| id)
}

/// A destination prompt on the bare table is a place on the table: a flat 5 cm box at the
/// back-projected prompt pixel (so "put it here" can be grounded, as for free spots and
/// start positions).
fn table_spot(frame: &Frame, prompt: &Prompt) -> Option<GroundedObject> {
    let inst = frame.instance.as_ref()?;
    let p = *prompt.points.first()?;
    let (c, r) = p.pixel(inst.width_px, inst.height_px)?;
    if prompted_instance(frame, prompt).is_some() || inst.get(c, r) != instance_ids::TABLE {
        return None;
    }
    let d = frame.depth.get(c, r);
    if !d.is_finite() {
        return None;
    }
    let at = frame.camera().backproject_base(p, f64::from(d));
    Some(GroundedObject {
        role: prompt.role.clone(),
        label: prompt.label.clone(),
        box_2d: Box2::new(p.x_px - 8.0, p.y_px - 8.0, p.x_px + 8.0, p.y_px + 8.0),
        box_base: OrientedBox3::new(at.coords, Vector3::new(0.05, 0.05, 0.001), UnitQuaternion::identity()),
        score: 1.0,
    })
}

/// The 2D box around an instance's pixels (pixel edges), `None` when it has none.
fn instance_box(frame: &Frame, id: u16) -> Option<Box2> {
    let inst = frame.instance.as_ref()?;
    let w = inst.width_px as usize;
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0usize, 0usize);
    for (i, &v) in inst.data.iter().enumerate() {
        if v == id {
            let (x, y) = (i % w, i / w);
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
    }
    (x0 != usize::MAX).then(|| Box2::new(x0 as f64 - 0.5, y0 as f64 - 0.5, x1 as f64 + 0.5, y1 as f64 + 0.5))
}

#[async_trait]
impl Grounder for SimTruthGrounder {
    fn name(&self) -> &str {
        "sim-truth"
    }

    fn needs_instance_ids(&self) -> bool {
        true
    }

    fn begin_goal(&self, goal_id: &str) {
        if let Ok(mut rng) = self.rng.lock() {
            *rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.noise.seed ^ fnv1a64(goal_id));
        }
    }

    async fn ground(&self, frame: &Frame, prompts: &[Prompt]) -> Result<Grounding, GrounderError> {
        if frame.instance.is_none() {
            return Err(GrounderError::NeedsInstanceIds { grounder: self.name().into() });
        }
        let truth = self
            .world
            .truth(&[])
            .await
            .map_err(|e| GrounderError::Backend { grounder: self.name().into(), message: e.to_string() })?;
        let mut rng = self.rng.lock().map_err(|_| GrounderError::Backend {
            grounder: self.name().into(),
            message: "noise generator poisoned".into(),
        })?;
        let box_noise = Normal::new(0.0, self.noise.box_sigma_m.max(0.0)).ok();
        let mut objects = Vec::with_capacity(prompts.len());
        for prompt in prompts {
            if prompt.role == "destination" {
                if let Some(spot) = table_spot(frame, prompt) {
                    objects.push(Some(spot));
                    continue;
                }
            }
            let grounded = prompted_instance(frame, prompt).and_then(|id| {
                let object = truth.objects.iter().find(|o| o.instance_id == id)?;
                let box_2d = instance_box(frame, id)?;
                let mut b: OrientedBox3 = object.box_base;
                for (k, c) in b.center_m.iter_mut().enumerate() {
                    *c += self.noise.box_offset_m[k];
                    if self.noise.box_sigma_m > 0.0 {
                        if let Some(n) = &box_noise {
                            *c += n.sample(&mut *rng);
                        }
                    }
                }
                Some(GroundedObject {
                    role: prompt.role.clone(),
                    label: prompt.label.clone(),
                    box_2d,
                    box_base: b,
                    score: 1.0,
                })
            });
            objects.push(grounded);
        }
        let mut depth = frame.depth.clone();
        if self.noise.depth_sigma_m > 0.0 {
            if let Ok(n) = Normal::new(0.0f32, self.noise.depth_sigma_m as f32) {
                for d in depth.data.iter_mut().filter(|d| d.is_finite()) {
                    *d += n.sample(&mut *rng);
                }
            }
        }
        Ok(Grounding { objects, depth, features: pixel_features(frame) })
    }
}

/// A WildDet3D-style grounding service over zenoh.
#[derive(Debug)]
pub struct RemoteGrounder {
    session: zenoh::Session,
    key: String,
    timeout: Duration,
}

impl RemoteGrounder {
    pub fn new(session: zenoh::Session, key: &str, timeout: Duration) -> Self {
        Self { session, key: key.into(), timeout }
    }
}

fn to_remote_prompt(p: &Prompt) -> GrounderPrompt {
    GrounderPrompt {
        text: (!p.label.is_empty()).then(|| p.label.clone()),
        box_xyxy: p.box_2d.map(|b| b.to_xyxy()),
        points: p.points.iter().map(|q| [q.x_px, q.y_px, 1.0]).collect(),
    }
}

#[async_trait]
impl Grounder for RemoteGrounder {
    fn name(&self) -> &str {
        "remote"
    }

    async fn ground(&self, frame: &Frame, prompts: &[Prompt]) -> Result<Grounding, GrounderError> {
        let err = |message: String| GrounderError::Backend { grounder: format!("remote={}", self.key), message };
        let (h, w) = (frame.rgb.height_px as usize, frame.rgb.width_px as usize);
        let header = GrounderRequest {
            v: PROTOCOL_VERSION,
            intrinsics: frame.header.intrinsics,
            prompts: prompts.iter().map(to_remote_prompt).collect(),
        };
        let shape = [h, w, 3];
        let bytes = codec::encode_bulk(
            &header,
            &[BlobRef { name: "rgb", dtype: DType::U8, shape: &shape, bytes: &frame.rgb.data }],
        );
        let reply =
            gam_bus::query(&self.session, &self.key, bytes, self.timeout).await.map_err(|e| err(e.to_string()))?;
        let (rep, blobs): (GrounderReply, _) = codec::decode_bulk(&reply).map_err(|e| err(e.to_string()))?;
        let n = prompts.len();
        if rep.boxes.len() != n || rep.boxes3d.len() != n || rep.scores.len() != n {
            return Err(err(format!(
                "expected {n} rows, got boxes {}, boxes3d {}, scores {}",
                rep.boxes.len(),
                rep.boxes3d.len(),
                rep.scores.len()
            )));
        }
        let depth = match blobs.iter().find(|b| b.name == "depth") {
            Some(b) if b.dtype == DType::F32 && b.shape == [h, w] => {
                DepthImage::from_raw(w as u32, h as u32, codec::f32_from_le_bytes(&b.bytes))
                    .map_err(|e| err(e.to_string()))?
            }
            Some(b) => return Err(err(format!("depth blob is {:?} {:?}, expected f32 [{h}, {w}]", b.dtype, b.shape))),
            None => frame.depth.clone(),
        };
        let t_base_camera = frame.header.T_base_camera.to_isometry();
        let objects = prompts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if rep.scores[i].is_nan() || rep.scores[i] <= 0.0 {
                    return None;
                }
                let [x0, y0, x1, y1] = rep.boxes[i];
                let b = rep.boxes3d[i];
                let rot = UnitQuaternion::from_quaternion(Quaternion::new(b[6], b[7], b[8], b[9]));
                let cam_box = OrientedBox3::new(Vector3::new(b[0], b[1], b[2]), Vector3::new(b[3], b[4], b[5]), rot);
                Some(GroundedObject {
                    role: p.role.clone(),
                    label: p.label.clone(),
                    box_2d: Box2::new(x0, y0, x1, y1),
                    box_base: cam_box.transformed(&t_base_camera),
                    score: rep.scores[i],
                })
            })
            .collect();
        let mut features_frame = frame.clone();
        features_frame.depth = depth.clone();
        Ok(Grounding { objects, depth, features: pixel_features(&features_frame) })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use gam_core::{DepthImage, Rgb8Image};

    /// The plain per-pixel loop `pixel_features` must equal to the bit.
    fn reference(frame: &Frame) -> Vec<f32> {
        let (w, h) = (frame.rgb.width_px as usize, frame.rgb.height_px as usize);
        let (fw, fh) = (w.div_ceil(FEATURE_BLOCK_PX), h.div_ceil(FEATURE_BLOCK_PX));
        let mut sums = vec![0f32; fw * fh * 4];
        let (mut counts, mut dcounts) = (vec![0u32; fw * fh], vec![0u32; fw * fh]);
        for y in 0..h {
            for x in 0..w {
                let c = (y / FEATURE_BLOCK_PX) * fw + x / FEATURE_BLOCK_PX;
                let i = y * w + x;
                for k in 0..3 {
                    sums[c * 4 + k] += f32::from(frame.rgb.data[i * 3 + k]);
                }
                counts[c] += 1;
                let d = frame.depth.data[i];
                if d.is_finite() {
                    sums[c * 4 + 3] += d;
                    dcounts[c] += 1;
                }
            }
        }
        for c in 0..fw * fh {
            let n = counts[c].max(1) as f32;
            for k in 0..3 {
                sums[c * 4 + k] /= n * 255.0;
            }
            sums[c * 4 + 3] = if dcounts[c] > 0 { sums[c * 4 + 3] / dcounts[c] as f32 } else { 0.0 };
        }
        sums
    }

    #[test]
    fn pixel_features_equal_the_plain_loop_to_the_bit() {
        // A size that is not a multiple of the block, values that round, NaN depths.
        let (w, h) = (37u32, 21u32);
        let n = (w * h) as usize;
        let rgb: Vec<u8> = (0..3 * n).map(|i| ((i * 97 + 13) % 256) as u8).collect();
        let depth: Vec<f32> =
            (0..n).map(|i| if i % 11 == 0 { f32::NAN } else { 0.3 + (i as f32 * 0.377).sin().abs() }).collect();
        let mut frame = crate::tracker::test_frames::frame(0, Rgb8Image { width_px: w, height_px: h, data: rgb });
        frame.depth = DepthImage { width_px: w, height_px: h, data: depth };
        let got = pixel_features(&frame);
        let want = reference(&frame);
        assert_eq!((got.width, got.height), (5, 3));
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got.data), bits(&want));
    }
}
