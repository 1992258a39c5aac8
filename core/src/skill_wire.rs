//! Wire messages of the skill, tracker and grounder protocols (PROTOCOL.md, "Skill",
//! "Tracker", "Grounder"). The skill is a long-running action: goal -> feedback... ->
//! result, cancellable by goal id.

use serde::{Deserialize, Serialize};

use crate::camera::Intrinsics;
use crate::geometry::{Box2, OrientedBox3, PixelPoint};
use crate::wire::{ActionTarget, RobotState};

/// Target roles a skill goal may use.
pub const ROLES: [&str; 2] = ["object", "destination"];

/// Which frame a target's pixels belong to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameRef {
    /// Camera name (`front`).
    pub camera: String,
    /// The frame's sequence number, when the selection was made on a known frame.
    #[serde(default)]
    pub seq: Option<u64>,
}

/// One target of a goal: a role, a label, and points or a box in a named frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillTarget {
    /// `object` or `destination`.
    pub role: String,
    /// What the target is, in words ("the red block").
    #[serde(default)]
    pub label: String,
    pub frame: FrameRef,
    #[serde(default)]
    pub points: Vec<PixelPoint>,
    #[serde(default, rename = "box")]
    pub box_2d: Option<Box2>,
}

/// Limits of one goal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillLimits {
    /// Policy queries (chunks) at most.
    pub max_chunks: u32,
    /// Wall-clock seconds at most.
    pub max_duration_s: f64,
}

impl Default for SkillLimits {
    fn default() -> Self {
        Self { max_chunks: 40, max_duration_s: 120.0 }
    }
}

/// `skill/<name>/goal`: the query payload.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SkillGoal {
    pub v: u32,
    pub goal_id: String,
    /// The operation in language ("pick up the object and place it in the bowl").
    pub operation: String,
    pub targets: Vec<SkillTarget>,
    #[serde(default)]
    pub limits: SkillLimits,
    /// Cancel a running goal and start this one instead of being refused.
    #[serde(default)]
    pub preempt: bool,
    /// Put the object point clouds the skill cropped into every feedback (for
    /// recordings; about 12 KB of points per object and chunk). Off by default.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub report_clouds: bool,
}

/// Where the skill is in its sub-task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Grounding,
    Approach,
    Descend,
    Grasp,
    Lift,
    Transfer,
    Place,
    Release,
    Retreat,
    Done,
}

/// What the grounder made of one target at this query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundedTarget {
    pub role: String,
    pub label: String,
    /// `None` when the target was not grounded at this query.
    pub box_2d: Option<Box2>,
    /// Oriented metric box in the robot base frame.
    pub box_base: Option<OrientedBox3>,
    pub score: f64,
}

/// A prompt point as the tracker gave it at this query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromptPoint {
    pub role: String,
    pub point: PixelPoint,
    pub visible: bool,
}

/// The cropped point cloud of one target, as the observation builder sampled it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectCloud {
    pub role: String,
    /// Sampled points in the robot base frame, metres.
    pub points_base: Vec<[f32; 3]>,
}

/// One feedback message, sent after every executed chunk.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkillFeedback {
    pub goal_id: String,
    pub chunk_index: u32,
    pub phase: Phase,
    pub grounded: Vec<GroundedTarget>,
    pub prompts: Vec<PromptPoint>,
    /// The frame the chunk was computed from.
    pub frame_seq: u64,
    /// The robot state after the chunk.
    pub state: RobotState,
    /// The targets executed for this chunk, one per control period, in order (the
    /// first `n_exec` of the head's chunk).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub executed: Vec<ActionTarget>,
    /// The cropped object clouds, when the goal asked for them (`report_clouds`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub clouds: Vec<ObjectCloud>,
}

/// Why a goal failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "kebab-case")]
pub enum FailureCause {
    TargetNotGrounded,
    Unreachable,
    GraspMissed,
    /// The object left the fingers while it was carried (the opening fell to empty, or
    /// the object was seen away from the gripper).
    Slipped,
    /// The object was lost from the gripper, the skill cannot say how (kept for skills
    /// that do not tell `slipped`).
    Dropped,
    /// The world's safety filter refused a chunk: the arm (or what it holds) would have
    /// pressed on something it must not (the table), moved too fast or left its limits.
    Collision,
    Timeout,
    Cancelled,
    Internal,
}

impl FailureCause {
    pub fn as_str(self) -> &'static str {
        match self {
            FailureCause::TargetNotGrounded => "target-not-grounded",
            FailureCause::Unreachable => "unreachable",
            FailureCause::GraspMissed => "grasp-missed",
            FailureCause::Slipped => "slipped",
            FailureCause::Dropped => "dropped",
            FailureCause::Collision => "collision",
            FailureCause::Timeout => "timeout",
            FailureCause::Cancelled => "cancelled",
            FailureCause::Internal => "internal",
        }
    }
}

/// How a goal ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Succeeded,
    Failed,
    Cancelled,
}

/// The last message of a goal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkillResult {
    pub goal_id: String,
    pub outcome: Outcome,
    /// Set when `outcome` is `failed` (and `cancelled` for cancelled goals).
    pub cause: Option<FailureCause>,
    pub message: String,
    pub chunks: u32,
    pub duration_s: f64,
}

impl SkillResult {
    pub fn succeeded(goal_id: &str, chunks: u32, duration_s: f64) -> Self {
        Self {
            goal_id: goal_id.into(),
            outcome: Outcome::Succeeded,
            cause: None,
            message: String::new(),
            chunks,
            duration_s,
        }
    }

    pub fn failed(
        goal_id: &str,
        cause: FailureCause,
        message: impl Into<String>,
        chunks: u32,
        duration_s: f64,
    ) -> Self {
        let outcome = if cause == FailureCause::Cancelled { Outcome::Cancelled } else { Outcome::Failed };
        Self { goal_id: goal_id.into(), outcome, cause: Some(cause), message: message.into(), chunks, duration_s }
    }
}

/// One reply to a goal: accepted first, then feedback, then one result; or a single
/// `refused` (only on the put form: the query form refuses with an error reply).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum SkillReply {
    Refused {
        v: u32,
        /// The goal's id; empty when the goal could not be read.
        goal_id: String,
        error: crate::wire::ErrorBody,
    },
    Accepted {
        v: u32,
        goal_id: String,
    },
    Feedback {
        v: u32,
        #[serde(flatten)]
        feedback: SkillFeedback,
    },
    Result {
        v: u32,
        #[serde(flatten)]
        result: SkillResult,
    },
}

impl SkillReply {
    pub fn version(&self) -> u32 {
        match self {
            SkillReply::Refused { v, .. }
            | SkillReply::Accepted { v, .. }
            | SkillReply::Feedback { v, .. }
            | SkillReply::Result { v, .. } => *v,
        }
    }
}

/// `skill/<name>/cancel`: a put with this payload.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CancelRequest {
    pub v: u32,
    pub goal_id: String,
}

/// A labelled point for a tracker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelledPoint {
    /// The role of the point; several points may share one.
    pub label: String,
    pub point: PixelPoint,
}

impl LabelledPoint {
    /// A labelled point at (`x_px`, `y_px`).
    pub fn new(label: impl Into<String>, x_px: f64, y_px: f64) -> Self {
        Self { label: label.into(), point: PixelPoint::new(x_px, y_px) }
    }
}

/// `tracker/<name>/reinit`: replace all tracks with these points on the named frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackerReinit {
    pub v: u32,
    pub frame: FrameRef,
    pub points: Vec<LabelledPoint>,
}

/// The ack of a reinit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackerAck {
    pub v: u32,
    pub tracker: String,
    pub points: usize,
    /// The frame the tracks were initialised on.
    pub frame_seq: u64,
}

/// A tracked point as of the tracker's latest frame (the rows of [`TrackReply`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackedPoint {
    /// The label it was given at reinit.
    pub label: String,
    /// Where the point is; for a point that is not visible, where it was last seen.
    pub point: PixelPoint,
    /// Whether the tracker sees the point on the latest frame. A point that is not
    /// visible must not be used as if its position were current.
    pub visible: bool,
    /// The tracker's residual for the point, always finite; its unit depends on the
    /// tracker (PROTOCOL.md, "Tracker").
    pub error: f32,
}

/// The reinit part of a [`TrackRequest`]: replace all tracks with these points on the
/// request's frame, unless the tracks were already initialised on frame `keep_seq` with
/// the same roles (then they are kept).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackReinit {
    pub points: Vec<LabelledPoint>,
    #[serde(default)]
    pub keep_seq: Option<u64>,
}

/// `tracker/<name>/track` request header (bulk): follow the tracks into the frame whose
/// header this is and whose arrays travel as blobs `frame.rgb`, `frame.depth` and
/// (optional) `frame.instance`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackRequest {
    pub v: u32,
    pub frame: crate::wire::FrameHeader,
    /// The robot's state on this frame, so that the tracker leaves the robot's own pixels
    /// out; without it the tracker sees the arm as part of the scene.
    #[serde(default)]
    pub state: Option<RobotState>,
    /// Reinitialise on this frame first.
    #[serde(default)]
    pub reinit: Option<TrackReinit>,
}

/// The reply of `tracker/<name>/track`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackReply {
    pub v: u32,
    pub tracker: String,
    /// The frame the points are on.
    pub frame_seq: u64,
    /// Whether this request reinitialised the tracks.
    pub reinitialised: bool,
    /// The tracks, in the order of the reinit points.
    pub points: Vec<TrackedPoint>,
}

/// The reply of `tracker/<name>/info`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackerInfo {
    pub v: u32,
    pub tracker: String,
    /// Whether the tracker needs the simulator's instance ids in every frame.
    pub needs_instance_ids: bool,
}

/// Encodes a track request; `header.frame` is written from `frame`.
pub fn encode_track_request(header: &TrackRequest, frame: &crate::wire::Frame) -> Vec<u8> {
    let mut header = header.clone();
    header.frame = frame.header.clone();
    let bytes = crate::wire::FrameBlobs::new("frame", frame);
    let mut blobs = Vec::new();
    bytes.push(frame, &mut blobs);
    crate::codec::encode_bulk(&header, &blobs)
}

/// Decodes a track request: the header (a bad field is named by its path) and the frame
/// (a missing or misshapen blob is named, `frame.rgb`).
pub fn decode_track_request(bytes: &[u8]) -> Result<(TrackRequest, crate::wire::Frame), crate::codec::CodecError> {
    let (header, blobs): (TrackRequest, _) = crate::codec::decode_bulk(bytes)?;
    let frame = crate::wire::frame_from_blobs("frame", &header.frame, &blobs)?;
    Ok((header, frame))
}

/// A prompt to a remote grounder, WildDet3D style: a text, a box `[x0, y0, x1, y1]`, or
/// points `(x, y, 1 | 0)` (1 = on the object, 0 = background), original pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GrounderPrompt {
    #[serde(default)]
    pub text: Option<String>,
    #[serde(default, rename = "box")]
    pub box_xyxy: Option<[f64; 4]>,
    #[serde(default)]
    pub points: Vec<[f64; 3]>,
}

/// `grounder/<name>/detect` request header; the image travels as blob `rgb` (u8, [h, w, 3]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GrounderRequest {
    pub v: u32,
    pub intrinsics: Intrinsics,
    pub prompts: Vec<GrounderPrompt>,
}

/// `grounder/<name>/detect` reply header: one row per prompt, in order; blob `depth`
/// (f32, [h, w], metres) carries the predicted depth map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GrounderReply {
    pub v: u32,
    /// (N, 4) xyxy pixels.
    pub boxes: Vec<[f64; 4]>,
    /// (N, 10): centre xyz, size w h l, quaternion wxyz; camera frame, metres.
    pub boxes3d: Vec<[f64; 10]>,
    /// (N): a score <= 0 means "not found" for that prompt.
    pub scores: Vec<f64>,
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::image::{DepthImage, InstanceImage, Rgb8Image};
    use crate::wire::{Frame, FrameHeader, PROTOCOL_VERSION};
    use crate::{Intrinsics, Pose};

    fn frame(seq: u64) -> Frame {
        let (w, h) = (4, 3);
        let mut rgb = Rgb8Image::filled(w, h, 7);
        rgb.put(1, 2, [1, 2, 3]);
        Frame {
            header: FrameHeader {
                v: PROTOCOL_VERSION,
                camera: "front".into(),
                seq,
                stamp_s: 0.5,
                intrinsics: Intrinsics::from_hfov(w, h, 1.0),
                T_base_camera: Pose::identity(),
            },
            rgb,
            depth: DepthImage::filled(w, h, 1.5),
            instance: Some(InstanceImage::filled(w, h, 11)),
        }
    }

    #[test]
    fn a_track_request_round_trips_with_its_frame() {
        let f = frame(9);
        let req = TrackRequest {
            v: PROTOCOL_VERSION,
            frame: frame(0).header,
            state: None,
            reinit: Some(TrackReinit { points: vec![LabelledPoint::new("object", 1.0, 2.0)], keep_seq: Some(8) }),
        };
        let (back, back_frame) = decode_track_request(&encode_track_request(&req, &f)).unwrap();
        assert_eq!(back_frame, f);
        assert_eq!(back.frame.seq, 9, "the header's frame is the frame sent");
        assert_eq!(back.reinit, req.reinit);
    }

    #[test]
    fn a_track_request_without_its_depth_names_the_blob() {
        let f = frame(1);
        let header = TrackRequest { v: PROTOCOL_VERSION, frame: f.header.clone(), state: None, reinit: None };
        let shape = [3usize, 4, 3];
        let blobs = [crate::codec::BlobRef {
            name: "frame.rgb",
            dtype: crate::codec::DType::U8,
            shape: &shape,
            bytes: &f.rgb.data,
        }];
        let err = decode_track_request(&crate::codec::encode_bulk(&header, &blobs)).unwrap_err();
        assert!(err.to_string().contains("frame.depth"), "{err}");
    }
}
