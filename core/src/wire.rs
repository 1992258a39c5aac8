//! Wire messages of the world protocol (camera, robot, simulator) with their protocol
//! version. PROTOCOL.md is the specification; these types are its Rust form.

use serde::{Deserialize, Serialize};

use crate::camera::{CameraModel, Intrinsics};
use crate::codec::{self, Blob, BlobRef, CodecError, DType};
use crate::geometry::{OrientedBox3, Pose};
use crate::image::{DepthImage, InstanceImage, Rgb8Image};
use crate::robot::ARM_DOF;

/// The protocol version every message carries as `"v"` (checked by the codec).
pub use crate::codec::PROTOCOL_VERSION;
pub use crate::robot_info::{
    optional_keys, CameraInfo, Distortion, RobotInfo, SimInfo, UrdfRef, DEFAULT_CAMERA, DEFAULT_CONTROL_PERIOD_S,
};

/// Instance ids in rendered instance images (simulator only).
pub mod instance_ids {
    /// No surface (beyond the table).
    pub const NOTHING: u16 = 0;
    /// The table top.
    pub const TABLE: u16 = 1;
    /// Every robot link.
    pub const ROBOT: u16 = 2;
    /// The first object; object `i` of the scene gets `FIRST_OBJECT + i`.
    pub const FIRST_OBJECT: u16 = 10;
}

/// Error codes of an error reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ErrorCode {
    /// The message does not parse or a field is invalid.
    BadRequest,
    /// The message's `v` is not one this peer speaks.
    UnsupportedVersion,
    /// An object id names no object of the scene.
    UnknownObject,
    /// The safety filter refused an action chunk.
    SafetyRejected,
    /// The request is valid but cannot be carried out in the current state.
    InvalidState,
    /// The peer is busy with another request of the same kind.
    Busy,
    /// A failure inside the peer.
    Internal,
}

/// The body of an error reply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorBody {
    pub code: ErrorCode,
    pub message: String,
    /// The field the error is about, as a path (`targets[3].q_rad[1]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

/// An error reply: `{"v": 1, "error": {"code", "message", "field"}}`, sent as a zenoh
/// error reply.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ErrorReply {
    pub v: u32,
    pub error: ErrorBody,
}

impl ErrorReply {
    pub fn new(code: ErrorCode, message: impl Into<String>, field: Option<String>) -> Self {
        Self { v: PROTOCOL_VERSION, error: ErrorBody { code, message: message.into(), field } }
    }

    /// The reply for a message that failed to decode.
    pub fn from_codec(err: &CodecError) -> Self {
        let code = match err {
            CodecError::UnsupportedVersion { .. } => ErrorCode::UnsupportedVersion,
            _ => ErrorCode::BadRequest,
        };
        Self::new(code, err.to_string(), err.field())
    }
}

impl std::fmt::Display for ErrorReply {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:?}: {}", self.error.code, self.error.message)?;
        if let Some(field) = &self.error.field {
            write!(f, " (field `{field}`)")?;
        }
        Ok(())
    }
}

/// Joint state of the arm and gripper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    pub v: u32,
    /// Increases by one with every control step.
    pub seq: u64,
    /// Robot (or simulated) time, seconds.
    pub stamp_s: f64,
    pub q_rad: [f64; ARM_DOF],
    pub gripper_width_m: f64,
}

/// One action: absolute joint targets and a gripper width command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ActionTarget {
    pub q_rad: [f64; ARM_DOF],
    /// Commanded finger opening, metres (0 closes; closing on an object stops at it).
    pub gripper_width_m: f64,
}

/// `robot/execute`: run a chunk of targets, one per control period, in lockstep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExecuteRequest {
    pub v: u32,
    pub targets: Vec<ActionTarget>,
    /// Who sends it: a controller that holds (or takes) the world's exclusive lease on the
    /// arm while its liveliness token `<ns>/alive/controller/<id>` lives. Absent: an
    /// anonymous execute, refused `busy` while another controller holds the lease.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub controller: Option<String>,
}

/// The state after a chunk has executed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExecuteReply {
    pub v: u32,
    pub state: RobotState,
    pub executed_steps: u32,
    pub control_period_s: f64,
}

/// Header of a camera frame; the arrays travel as blobs `rgb` (u8, [h, w, 3]),
/// `depth` (f32 metres, [h, w], NaN = unknown) and, from the simulator on request,
/// `instance` (u16, [h, w]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameHeader {
    pub v: u32,
    pub camera: String,
    pub seq: u64,
    pub stamp_s: f64,
    pub intrinsics: Intrinsics,
    #[serde(rename = "T_base_camera")]
    pub T_base_camera: Pose,
}

/// A camera frame: RGB, metric depth, optionally instance ids, with its calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub header: FrameHeader,
    pub rgb: Rgb8Image,
    pub depth: DepthImage,
    pub instance: Option<InstanceImage>,
}

impl Frame {
    pub fn camera(&self) -> CameraModel {
        CameraModel {
            name: self.header.camera.clone(),
            intrinsics: self.header.intrinsics,
            T_base_camera: self.header.T_base_camera,
        }
    }

    pub fn encode(&self) -> Vec<u8> {
        self.encode_with(true)
    }

    /// The bulk encoding, with the instance image only when `with_instance` (and the
    /// frame has one).
    pub fn encode_with(&self, with_instance: bool) -> Vec<u8> {
        let h = self.rgb.height_px as usize;
        let w = self.rgb.width_px as usize;
        let depth = codec::f32_le_bytes(&self.depth.data);
        let inst = self.instance.as_ref().filter(|_| with_instance).map(|i| codec::u16_le_bytes(&i.data));
        let shape3 = [h, w, 3];
        let shape2 = [h, w];
        let mut blobs = vec![
            BlobRef { name: "rgb", dtype: DType::U8, shape: &shape3, bytes: &self.rgb.data },
            BlobRef { name: "depth", dtype: DType::F32, shape: &shape2, bytes: &depth },
        ];
        if let Some(inst) = &inst {
            blobs.push(BlobRef { name: "instance", dtype: DType::U16, shape: &shape2, bytes: inst });
        }
        codec::encode_bulk(&self.header, &blobs)
    }

    pub fn decode(bytes: &[u8]) -> Result<Self, CodecError> {
        let (header, blobs): (FrameHeader, _) = codec::decode_bulk(bytes)?;
        let w = header.intrinsics.width_px;
        let h = header.intrinsics.height_px;
        let find = |name: &str, dtype: DType, shape: &[usize]| -> Result<Option<&codec::Blob>, CodecError> {
            match blobs.iter().find(|b| b.name == name) {
                None => Ok(None),
                Some(b) if b.dtype == dtype && b.shape == shape => Ok(Some(b)),
                Some(b) => Err(CodecError::Blob {
                    name: name.into(),
                    message: format!("expected {dtype:?} {shape:?}, got {:?} {:?}", b.dtype, b.shape),
                }),
            }
        };
        let (hu, wu) = (h as usize, w as usize);
        let missing = |name: &str| CodecError::Blob { name: name.into(), message: "missing".into() };
        let rgb = find("rgb", DType::U8, &[hu, wu, 3])?.ok_or_else(|| missing("rgb"))?;
        let depth = find("depth", DType::F32, &[hu, wu])?.ok_or_else(|| missing("depth"))?;
        let inst = find("instance", DType::U16, &[hu, wu])?;
        let bad = |e: crate::image::ImageError| CodecError::Blob { name: "image".into(), message: e.to_string() };
        Ok(Frame {
            rgb: Rgb8Image::from_raw(w, h, rgb.bytes.clone()).map_err(bad)?,
            depth: DepthImage::from_raw(w, h, codec::f32_from_le_bytes(&depth.bytes)).map_err(bad)?,
            instance: inst
                .map(|b| InstanceImage::from_raw(w, h, codec::u16_from_le_bytes(&b.bytes)))
                .transpose()
                .map_err(bad)?,
            header,
        })
    }
}

/// A frame's arrays as named blobs `<prefix>.rgb`, `<prefix>.depth` and
/// `<prefix>.instance`, for bulk messages that carry frames beside a header.
#[derive(Debug)]
pub struct FrameBlobs {
    rgb_name: String,
    depth_name: String,
    instance_name: String,
    shape3: [usize; 3],
    shape2: [usize; 2],
    depth: Vec<u8>,
    instance: Option<Vec<u8>>,
}

impl FrameBlobs {
    /// The blob bytes of `f` under `prefix`.
    pub fn new(prefix: &str, f: &Frame) -> Self {
        let (h, w) = (f.rgb.height_px as usize, f.rgb.width_px as usize);
        Self {
            rgb_name: format!("{prefix}.rgb"),
            depth_name: format!("{prefix}.depth"),
            instance_name: format!("{prefix}.instance"),
            shape3: [h, w, 3],
            shape2: [h, w],
            depth: codec::f32_to_le_bytes(&f.depth.data),
            instance: f.instance.as_ref().map(|i| codec::u16_to_le_bytes(&i.data)),
        }
    }

    /// Appends the blobs (the RGB bytes are borrowed from `f`).
    pub fn push<'a>(&'a self, f: &'a Frame, out: &mut Vec<BlobRef<'a>>) {
        out.push(BlobRef { name: &self.rgb_name, dtype: DType::U8, shape: &self.shape3, bytes: &f.rgb.data });
        out.push(BlobRef { name: &self.depth_name, dtype: DType::F32, shape: &self.shape2, bytes: &self.depth });
        if let Some(inst) = &self.instance {
            out.push(BlobRef { name: &self.instance_name, dtype: DType::U16, shape: &self.shape2, bytes: inst });
        }
    }
}

/// Rebuilds a frame from the blobs `<prefix>.rgb`, `<prefix>.depth` and, when present,
/// `<prefix>.instance` of a bulk message; a missing or misshapen blob is named.
pub fn frame_from_blobs(prefix: &str, header: &FrameHeader, blobs: &[Blob]) -> Result<Frame, CodecError> {
    let (w, h) = (header.intrinsics.width_px, header.intrinsics.height_px);
    let (hu, wu) = (h as usize, w as usize);
    let find = |suffix: &str, dtype: DType, shape: &[usize]| -> Result<Option<&Blob>, CodecError> {
        let name = format!("{prefix}.{suffix}");
        match blobs.iter().find(|b| b.name == name) {
            None => Ok(None),
            Some(b) if b.dtype == dtype && b.shape == shape => Ok(Some(b)),
            Some(b) => Err(CodecError::Blob {
                name,
                message: format!(
                    "expected {dtype:?} {shape:?} (the frame's intrinsics), got {:?} {:?}",
                    b.dtype, b.shape
                ),
            }),
        }
    };
    let missing = |suffix: &str| CodecError::Blob { name: format!("{prefix}.{suffix}"), message: "missing".into() };
    let bad = |suffix: &str| {
        let name = format!("{prefix}.{suffix}");
        move |e: crate::image::ImageError| CodecError::Blob { name, message: e.to_string() }
    };
    let rgb = find("rgb", DType::U8, &[hu, wu, 3])?.ok_or_else(|| missing("rgb"))?;
    let depth = find("depth", DType::F32, &[hu, wu])?.ok_or_else(|| missing("depth"))?;
    let inst = find("instance", DType::U16, &[hu, wu])?;
    Ok(Frame {
        header: header.clone(),
        rgb: Rgb8Image::from_raw(w, h, rgb.bytes.clone()).map_err(bad("rgb"))?,
        depth: DepthImage::from_raw(w, h, codec::f32_from_le_bytes(&depth.bytes)).map_err(bad("depth"))?,
        instance: inst
            .map(|b| InstanceImage::from_raw(w, h, codec::u16_from_le_bytes(&b.bytes)))
            .transpose()
            .map_err(bad("instance"))?,
    })
}

/// Which rules move the objects of a simulated world (what `sim/info`'s `world` names).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(rename_all = "snake_case")]
pub enum WorldKind {
    /// Kinematic rules: a closed gripper carries what it holds rigidly, opening sets it
    /// down upright on what is below; the arm passes through objects.
    Kinematic,
    /// Rigid-body contacts (rapier3d): grasps hold by friction, objects tilt, roll and
    /// are pushed by the arm.
    Physics,
}

impl WorldKind {
    pub const ALL: [WorldKind; 2] = [WorldKind::Kinematic, WorldKind::Physics];

    pub fn name(self) -> &'static str {
        match self {
            WorldKind::Kinematic => "kinematic",
            WorldKind::Physics => "physics",
        }
    }
}

impl std::fmt::Display for WorldKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for WorldKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        WorldKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| format!("unknown world `{s}` (known: kinematic, physics)"))
    }
}

/// Kinds of objects the world knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(rename_all = "snake_case")]
pub enum ObjectKind {
    /// A cuboid; `size_m` is its sides.
    Block,
    /// An upright solid cylinder; `size_m` = [diameter, diameter, height].
    Cylinder,
    /// A sphere; `size_m` = [diameter, diameter, diameter].
    Ball,
    /// An open bowl; `size_m` = [outer diameter, outer diameter, height].
    Bowl,
    /// A cup, placed upside down so that it can cover a block; [diameter, diameter, height].
    Cup,
    /// An open box; `size_m` = outer sides.
    Bin,
    /// A flat disc; [diameter, diameter, thickness].
    Plate,
}

impl ObjectKind {
    pub const ALL: [ObjectKind; 7] = [
        ObjectKind::Block,
        ObjectKind::Cylinder,
        ObjectKind::Ball,
        ObjectKind::Bowl,
        ObjectKind::Cup,
        ObjectKind::Bin,
        ObjectKind::Plate,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ObjectKind::Block => "block",
            ObjectKind::Cylinder => "cylinder",
            ObjectKind::Ball => "ball",
            ObjectKind::Bowl => "bowl",
            ObjectKind::Cup => "cup",
            ObjectKind::Bin => "bin",
            ObjectKind::Plate => "plate",
        }
    }

    /// Whether other objects can be put inside it.
    pub fn is_container(self) -> bool {
        matches!(self, ObjectKind::Bowl | ObjectKind::Bin)
    }
}

/// The masses an object may be given ([`ObjectSpec::mass_kg`]), kilograms.
pub const MASS_RANGE_KG: [f64; 2] = [0.005, 5.0];
/// The friction coefficients an object may be given ([`ObjectSpec::friction`]).
pub const FRICTION_RANGE: [f64; 2] = [0.0, 2.0];

/// One object of a scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSpec {
    pub id: String,
    pub kind: ObjectKind,
    pub color_rgb: [u8; 3],
    /// Size as described for the kind, metres.
    pub size_m: [f64; 3],
    /// Position of its footprint centre on the table plane (base x, y).
    pub position_m: [f64; 2],
    #[serde(default)]
    pub yaw_rad: f64,
    /// Mass in kilograms (the physics world; each kind has a default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mass_kg: Option<f64>,
    /// Coulomb friction coefficient (the physics world; each kind has a default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub friction: Option<f64>,
}

/// The look of a surface (table top or background).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Surface {
    Plain {
        rgb: [u8; 3],
    },
    Checker {
        rgb_a: [u8; 3],
        rgb_b: [u8; 3],
        cell_m: f64,
    },
    Stripes {
        rgb_a: [u8; 3],
        rgb_b: [u8; 3],
        period_m: f64,
        angle_rad: f64,
    },
    /// Smooth value noise between two colours (wood, cloth, carpet stand-ins).
    Noise {
        rgb_a: [u8; 3],
        rgb_b: [u8; 3],
        scale_m: f64,
        seed: u64,
    },
}

/// Lighting and backgrounds; a field left out takes its default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Appearance {
    /// Ambient light intensity, 0..1.
    pub ambient: f64,
    /// Direction the directional light travels, base frame (pointing down means z < 0).
    pub light_direction_base: [f64; 3],
    /// Directional light intensity, 0..2.
    pub light_intensity: f64,
    /// Light colour (multiplies surface colours), each 0..1.5; colour temperature lives here.
    pub light_rgb: [f64; 3],
    pub table: Surface,
    pub background: Surface,
}

impl Default for Appearance {
    fn default() -> Self {
        Self {
            ambient: 0.45,
            light_direction_base: [-0.3, 0.2, -1.0],
            light_intensity: 0.7,
            light_rgb: [1.0, 1.0, 1.0],
            table: Surface::Plain { rgb: [200, 196, 188] },
            background: Surface::Plain { rgb: [90, 96, 104] },
        }
    }
}

/// The scene a reset builds. The world reads no scenario files: everything is here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    pub objects: Vec<ObjectSpec>,
    #[serde(default)]
    pub appearance: Appearance,
    /// Initial arm configuration; the Panda's ready pose when absent.
    #[serde(default)]
    pub robot_q_rad: Option<[f64; ARM_DOF]>,
    /// Camera calibration; the world's default camera when absent.
    #[serde(default)]
    pub camera: Option<CameraModel>,
}

/// `sim/reset`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResetRequest {
    pub v: u32,
    pub scene: SceneSpec,
    #[serde(default)]
    pub seed: u64,
}

/// Where an object is and what holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectTruth {
    pub id: String,
    pub kind: ObjectKind,
    pub instance_id: u16,
    pub color_rgb: [u8; 3],
    pub size_m: [f64; 3],
    pub pose: Pose,
    /// Its bounding box in the base frame.
    pub box_base: OrientedBox3,
    /// The object it rests on; `None` for the table or when held.
    pub resting_on: Option<String>,
    pub held: bool,
    /// The cup that covers it.
    pub covered_by: Option<String>,
    /// Control periods since the reset in which any part of the robot (a link or a
    /// finger) touched it; from a world with contacts (the physics world), absent from
    /// one without.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_contact_periods: Option<u64>,
    /// Where its centre was (base frame, metres) when the gripper last let go of it;
    /// absent until it has been held and let go.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub released_at_m: Option<[f64; 3]>,
}

/// Reply to `sim/reset` and `sim/event`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldReply {
    pub v: u32,
    pub state: RobotState,
    pub objects: Vec<ObjectTruth>,
    pub camera: CameraModel,
    pub control_period_s: f64,
}

/// A cup to place over a block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cover {
    pub cup: String,
    pub block: String,
}

/// An object to move to a new place on the table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectMove {
    pub id: String,
    pub position_m: [f64; 2],
    #[serde(default)]
    pub yaw_rad: f64,
}

/// Scripted events, the stand-in for the human of the memory tasks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum SimEvent {
    /// Put each cup over its block; with `shuffle_blocks`, first permute the listed
    /// blocks' positions (by `seed`).
    CoverBlocks {
        covers: Vec<Cover>,
        #[serde(default)]
        shuffle_blocks: bool,
        #[serde(default)]
        seed: u64,
    },
    /// Move objects to new table positions (resting on whatever is there).
    MoveObjects { moves: Vec<ObjectMove> },
}

/// `sim/event`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventRequest {
    pub v: u32,
    pub event: SimEvent,
}

/// Ground-truth predicates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Predicate {
    /// The object's centre lies within the container's footprint, above its floor and
    /// below its rim (+ half the object's height), and it is not held.
    Inside { object: String, container: String },
    /// The object's footprint centre is within `tolerance_m` of `position_m` (x, y).
    Near { object: String, position_m: [f64; 2], tolerance_m: f64 },
    /// A cup covers the block.
    Covered { block: String },
    /// The gripper holds the object.
    Held { object: String },
}

/// `sim/truth`: the poses of everything, and the values of the predicates asked for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthRequest {
    pub v: u32,
    #[serde(default)]
    pub predicates: Vec<Predicate>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthReply {
    pub v: u32,
    pub sim_time_s: f64,
    pub state: RobotState,
    pub objects: Vec<ObjectTruth>,
    /// The held object, if any.
    pub held: Option<String>,
    /// One value per predicate asked, in order.
    pub values: Vec<bool>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{decode_json, encode_json};

    #[test]
    fn frame_round_trip() {
        let intr = Intrinsics::from_hfov(4, 3, 1.0);
        let mut depth = DepthImage::filled(4, 3, 1.25);
        depth.data[5] = f32::NAN;
        let frame = Frame {
            header: FrameHeader {
                v: PROTOCOL_VERSION,
                camera: "front".into(),
                seq: 7,
                stamp_s: 0.5,
                intrinsics: intr,
                T_base_camera: Pose::identity(),
            },
            rgb: Rgb8Image::filled(4, 3, 9),
            depth,
            instance: Some(InstanceImage::filled(4, 3, 3)),
        };
        let back = Frame::decode(&frame.encode()).unwrap();
        assert_eq!(back.header, frame.header);
        assert_eq!(back.rgb, frame.rgb);
        assert!(back.depth.data[5].is_nan() && back.depth.data[4] == 1.25);
        assert_eq!(back.instance, frame.instance);
    }

    #[test]
    fn events_and_predicates_are_tagged_json() {
        let e = EventRequest {
            v: PROTOCOL_VERSION,
            event: SimEvent::CoverBlocks {
                covers: vec![Cover { cup: "cup1".into(), block: "red".into() }],
                shuffle_blocks: false,
                seed: 0,
            },
        };
        let json = String::from_utf8(encode_json(&e)).unwrap();
        assert!(json.contains(r#""type":"cover_blocks""#), "{json}");
        let bad = br#"{"v":1,"event":{"type":"cover_blocks","covers":[{"cup":"c","blok":"r"}]}}"#;
        let err = decode_json::<EventRequest>(bad).unwrap_err();
        assert!(err.to_string().contains("blok"), "{err}");
    }

    #[test]
    fn a_partial_appearance_takes_the_other_defaults() {
        let a: Appearance = serde_json::from_str(r#"{"ambient": 0.3}"#).unwrap();
        assert_eq!(a, Appearance { ambient: 0.3, ..Appearance::default() });
        assert!(serde_json::from_str::<Appearance>(r#"{"ambiant": 0.3}"#).is_err(), "a typo is refused");
    }
}
