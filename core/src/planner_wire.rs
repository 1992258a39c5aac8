//! What a planner is asked and what it answers (the `Planner` trait's request and answer,
//! and the planner protocol that carries them over zenoh, PROTOCOL.md "Planner").

use serde::{Deserialize, Serialize};

use crate::codec::{self, CodecError};
use crate::geometry::PixelPoint;
use crate::keys::KeySpace;
use crate::wire::{frame_from_blobs, Frame, FrameBlobs, FrameHeader, ObjectKind, PROTOCOL_VERSION};

/// How a target is asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(rename_all = "snake_case")]
pub enum QueryForm {
    /// An object by colour and kind ("the red block").
    Object,
    /// The cup that now covers a block (memory: where the block was at the start).
    CoveringCup,
    /// Where an object was at the start (memory: a destination point).
    StartPosition,
    /// Any candidate still outside its destination ("clear until none").
    AnyRemaining,
    /// A free spot on the table.
    FreeSpot,
}

/// One target query of a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetQuery {
    /// `object` or `destination`.
    pub role: String,
    /// The query in words ("the red block").
    pub text: String,
    pub form: QueryForm,
    /// The scenario object it refers to. Only oracle planners may use it.
    pub referent: Option<String>,
    /// Candidates of an `any_remaining` query (scenario object ids).
    pub candidates: Vec<String>,
    /// The spot of a `free_spot` query (base x, y).
    pub position_m: Option<[f64; 2]>,
}

/// What a planner is told about an object, in words.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectDescription {
    pub id: String,
    pub kind: ObjectKind,
    pub color: String,
    pub size_m: [f64; 3],
}

/// The planner's choice for one role.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub role: String,
    /// Points in pixels of the current frame; empty when `none`.
    pub points: Vec<PixelPoint>,
    /// The planner says there is no such target.
    pub none: bool,
}

/// A planner's answer to one request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelectAnswer {
    pub selections: Vec<Selection>,
    /// The planner's raw output (text for a VLM).
    pub raw: String,
}

// ---------------------------------------------------------------------------------------
// The planner protocol (PROTOCOL.md "Planner"): `<ns>/planner/<name>/begin` and
// `<ns>/planner/<name>/select`.

/// The key prefix of a planner served under a namespace: `<ns>/planner/<name>`; its
/// queryables are `<prefix>/begin` and `<prefix>/select`.
pub fn planner_prefix(keys: &KeySpace, name: &str) -> String {
    format!("{}/planner/{name}", keys.namespace())
}

/// The last chunk of the begin key.
pub const BEGIN: &str = "begin";
/// The last chunk of the select key.
pub const SELECT: &str = "select";

/// `<prefix>/begin`: an episode starts (the trait's `begin_episode`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlannerBeginRequest {
    pub v: u32,
    /// `<task>_<variant>_<trial:03>`.
    pub episode: String,
}

/// The reply to a begin request: what the served planner is.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlannerInfo {
    pub v: u32,
    /// The served planner's own name (`oracle`).
    pub name: String,
    /// Whether its frames must carry instance ids (simulator-only planners): a client
    /// then asks the world for them and sends them along.
    pub needs_instance_ids: bool,
}

/// A context frame of a select request: what memory says about it; its images are the
/// blobs `context[<i>].rgb`, `context[<i>].depth` (and `context[<i>].instance`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContextFrameHeader {
    /// What the frame is (`start`, `step:red_block:end`).
    pub label: String,
    pub stamp_s: f64,
    pub frame: FrameHeader,
}

/// The header of `<prefix>/select` (bulk): the trait's `SelectRequest`; the current
/// frame's images are the blobs `frame.rgb` (u8 [h, w, 3]), `frame.depth` (f32 [h, w])
/// and, when the frame has them, `frame.instance` (u16 [h, w]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannerSelectRequest {
    pub v: u32,
    pub step: String,
    pub instruction: String,
    pub queries: Vec<TargetQuery>,
    pub objects: Vec<ObjectDescription>,
    pub frame: FrameHeader,
    #[serde(default)]
    pub context: Vec<ContextFrameHeader>,
}

/// The reply to a select request: the trait's `SelectAnswer` with `v`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannerSelectReply {
    pub v: u32,
    pub selections: Vec<Selection>,
    pub raw: String,
    /// What the served planner exchanged with a model for this request (the trait's
    /// `take_transcript`, e.g. Molmo2 chat completions without image bytes); absent when
    /// none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub transcript: Vec<serde_json::Value>,
}

impl From<SelectAnswer> for PlannerSelectReply {
    fn from(a: SelectAnswer) -> Self {
        Self { v: PROTOCOL_VERSION, selections: a.selections, raw: a.raw, transcript: Vec::new() }
    }
}

impl From<PlannerSelectReply> for SelectAnswer {
    fn from(r: PlannerSelectReply) -> Self {
        Self { selections: r.selections, raw: r.raw }
    }
}

/// A decoded select request: the header and the frames rebuilt from its blobs.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedSelect {
    pub header: PlannerSelectRequest,
    pub frame: Frame,
    /// One per `header.context`, in order.
    pub context: Vec<Frame>,
}

/// Encodes a select request; the frame headers of `header` are written from `frame` and
/// `context` (one per `header.context`, in order; extra entries of either are dropped).
pub fn encode_select_request(header: &PlannerSelectRequest, frame: &Frame, context: &[&Frame]) -> Vec<u8> {
    let mut header = header.clone();
    header.frame = frame.header.clone();
    header.context.truncate(context.len());
    for (c, f) in header.context.iter_mut().zip(context) {
        c.frame = f.header.clone();
    }
    let current = FrameBlobs::new("frame", frame);
    let ctx: Vec<FrameBlobs> = context
        .iter()
        .take(header.context.len())
        .enumerate()
        .map(|(i, f)| FrameBlobs::new(&format!("context[{i}]"), f))
        .collect();
    let mut blobs = Vec::new();
    current.push(frame, &mut blobs);
    for (b, f) in ctx.iter().zip(context) {
        b.push(f, &mut blobs);
    }
    codec::encode_bulk(&header, &blobs)
}

/// Decodes a select request: the version, the header (a bad field is named by its path)
/// and every frame's blobs (a missing or misshapen one is named, `blobs.frame.rgb`).
pub fn decode_select_request(bytes: &[u8]) -> Result<DecodedSelect, CodecError> {
    let (header, blobs): (PlannerSelectRequest, _) = codec::decode_bulk(bytes)?;
    let frame = frame_from_blobs("frame", &header.frame, &blobs)?;
    let context = header
        .context
        .iter()
        .enumerate()
        .map(|(i, c)| frame_from_blobs(&format!("context[{i}]"), &c.frame, &blobs))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(DecodedSelect { header, frame, context })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{DepthImage, InstanceImage, Intrinsics, Pose, Rgb8Image};

    fn frame(seq: u64, with_instance: bool) -> Frame {
        let (w, h) = (4, 3);
        let mut rgb = Rgb8Image::filled(w, h, 7);
        rgb.put(1, 2, [1, 2, 3]);
        let mut depth = DepthImage::filled(w, h, 1.5);
        depth.data[5] = f32::NAN;
        Frame {
            header: FrameHeader {
                v: PROTOCOL_VERSION,
                camera: "front".into(),
                seq,
                stamp_s: seq as f64 * 0.1,
                intrinsics: Intrinsics::from_hfov(w, h, 1.0),
                T_base_camera: Pose::identity(),
            },
            rgb,
            depth,
            instance: with_instance.then(|| InstanceImage::filled(w, h, 11)),
        }
    }

    fn header(f: &Frame, context: &[&Frame]) -> PlannerSelectRequest {
        PlannerSelectRequest {
            v: PROTOCOL_VERSION,
            step: "s".into(),
            instruction: "do it".into(),
            queries: vec![TargetQuery {
                role: "object".into(),
                text: "the red block".into(),
                form: QueryForm::Object,
                referent: Some("red_block".into()),
                candidates: vec![],
                position_m: None,
            }],
            objects: vec![],
            frame: f.header.clone(),
            context: context
                .iter()
                .map(|c| ContextFrameHeader { label: "start".into(), stamp_s: 0.5, frame: c.header.clone() })
                .collect(),
        }
    }

    #[test]
    fn select_request_round_trips_with_context_and_instance() {
        let (f, c) = (frame(3, true), frame(1, false));
        let bytes = encode_select_request(&header(&f, &[&c]), &f, &[&c]);
        let back = decode_select_request(&bytes).unwrap();
        assert_eq!(back.header, header(&f, &[&c]));
        assert_eq!(back.frame.rgb, f.rgb);
        assert!(back.frame.depth.data[5].is_nan() && back.frame.depth.data[4] == 1.5);
        assert_eq!(back.frame.instance, f.instance);
        assert_eq!(back.context.len(), 1);
        assert_eq!(back.context[0].header.seq, 1);
        assert!(back.context[0].instance.is_none());
    }

    #[test]
    fn bad_select_requests_name_the_field() {
        let f = frame(3, false);
        let mut bytes = encode_select_request(&header(&f, &[&f]), &f, &[&f]);
        // Drop the last blob (`context[0].depth`) from the payload.
        bytes.truncate(bytes.len() - 4 * 12);
        let err = decode_select_request(&bytes).unwrap_err();
        assert_eq!(err.field().as_deref(), Some("blobs.context[0].depth"), "{err}");
        let mut value = serde_json::to_value(header(&f, &[])).unwrap();
        value["queries"][0]["form"] = "sideways".into();
        let bytes = codec::encode_bulk(&value, &[]);
        let err = decode_select_request(&bytes).unwrap_err();
        assert_eq!(err.field().as_deref(), Some("queries[0].form"), "{err}");
        let bytes = codec::encode_bulk(&header(&f, &[]), &[]);
        let err = decode_select_request(&bytes).unwrap_err();
        assert_eq!(err.field().as_deref(), Some("blobs.frame.rgb"), "{err}");
    }
}
