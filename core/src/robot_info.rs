//! What a world says of itself: `robot/info` ([`RobotInfo`]: the robot, its URDF and
//! limits, the gripper, the control period, the cameras with their calibration, the
//! optional keys served) and `sim/info` ([`SimInfo`]), and the robot model a client
//! builds from it ([`model_from_info`]). PROTOCOL.md is the specification.

use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::Digest;

use crate::camera::CameraModel;
use crate::codec::PROTOCOL_VERSION;
use crate::robot::{ArmSpec, JointLimit, RobotError, RobotModel};

/// Reply to `<ns>/robot/info`: what a world is, so that clients need not assume it.
/// Fields added in protocol version 2 are optional on the wire (a version-1 reply lacks
/// them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotInfo {
    pub v: u32,
    /// The robot's name (`panda`); empty when not said.
    #[serde(default)]
    pub robot: String,
    /// Seconds per action target (one control step).
    pub control_period_s: f64,
    /// The cameras served on `<ns>/camera/<name>/frame`, with their calibration; the
    /// first is the one the orchestrator and the skill look through.
    pub cameras: Vec<CameraInfo>,
    /// The arm's joints in URDF order, with the position and velocity limits that
    /// `robot/execute` enforces.
    pub joints: Vec<JointLimit>,
    /// The narrowest gripper opening, metres (fingers closed).
    #[serde(default)]
    pub gripper_min_width_m: f64,
    /// The widest gripper opening, metres.
    pub gripper_max_width_m: f64,
    /// How fast the opening changes, metres per second of gap (closing and opening);
    /// `None` when not said.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gripper_speed_m_s: Option<f64>,
    /// The robot's URDF: its text, or its content hash and where to fetch it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub urdf: Option<UrdfRef>,
    /// The optional keys served, relative to the namespace (`sim/reset`, `sim/event`,
    /// `sim/truth`, `sim/info`).
    #[serde(default)]
    pub serves: Vec<String>,
    /// The longest an execute reply may take, seconds; `None`: the client's default
    /// (10 s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub execute_timeout_s: Option<f64>,
    /// Whether any `sim/*` key is served (version 1's only word on it).
    pub simulated: bool,
}

/// A camera of [`RobotInfo`]: its calibration plus what a frame header does not say.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    #[serde(flatten)]
    pub model: CameraModel,
    /// The lens distortion of the `rgb` image; frames are served undistorted when
    /// `none`.
    #[serde(default)]
    pub distortion: Distortion,
    /// Whether `depth` is registered to `rgb` (one pixel grid, one calibration).
    #[serde(default = "yes")]
    pub depth_registered: bool,
}

fn yes() -> bool {
    true
}

impl From<CameraModel> for CameraInfo {
    fn from(model: CameraModel) -> Self {
        Self { model, distortion: Distortion::None, depth_registered: true }
    }
}

/// A lens distortion model.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "model", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Distortion {
    /// Undistorted (or already rectified) images.
    #[default]
    None,
    /// OpenCV's five-coefficient model `[k1, k2, p1, p2, k3]`.
    PlumbBob { coefficients: [f64; 5] },
}

/// Where a robot's URDF is: its text inline, or its SHA-256 and a URL to fetch it from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UrdfRef {
    /// Lower-case hex SHA-256 of the URDF text (UTF-8 bytes).
    pub sha256: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub text: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub url: Option<String>,
}

/// Reply to `<ns>/sim/info`: what only a simulator knows of itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimInfo {
    pub v: u32,
    /// What simulates (`gam-sim <version>`).
    pub engine: String,
    /// The cameras as they really are. `robot/info` and frame headers carry the
    /// calibration the robot believes, which differs when a calibration error is
    /// simulated (`gam serve world --camera-offset-m`).
    pub true_cameras: Vec<CameraModel>,
    /// The offset of the advertised camera position from the true one, base frame,
    /// metres (zero when the calibration is right).
    pub camera_offset_m: [f64; 3],
    /// Which rules move the objects: `kinematic` or `physics` (absent from simulators
    /// that predate the physics world).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub world: Option<String>,
}

/// The optional world keys a [`RobotInfo`] can list in `serves`.
pub mod optional_keys {
    pub const SIM_RESET: &str = "sim/reset";
    pub const SIM_EVENT: &str = "sim/event";
    pub const SIM_TRUTH: &str = "sim/truth";
    pub const SIM_INFO: &str = "sim/info";
}

impl RobotInfo {
    /// What a client assumes of a world that does not serve `robot/info` (a bridge
    /// written against an older PROTOCOL.md): control period 0.1 s, camera `front`
    /// (calibration unknown), joints and gripper unknown, no optional keys.
    pub fn assumed() -> Self {
        Self {
            v: PROTOCOL_VERSION,
            robot: String::new(),
            control_period_s: DEFAULT_CONTROL_PERIOD_S,
            cameras: Vec::new(),
            joints: Vec::new(),
            gripper_min_width_m: 0.0,
            gripper_max_width_m: 0.0,
            gripper_speed_m_s: None,
            urdf: None,
            serves: Vec::new(),
            execute_timeout_s: None,
            simulated: false,
        }
    }

    /// The name of the camera to look through: the first served, or `front`.
    pub fn camera_name(&self) -> &str {
        self.cameras.first().map_or(DEFAULT_CAMERA, |c| c.model.name.as_str())
    }

    /// Whether the optional key `key` (one of [`optional_keys`]) is served. A version-1
    /// reply has no `serves`: `simulated` then stands for all of `sim/reset`,
    /// `sim/event` and `sim/truth`.
    pub fn serves(&self, key: &str) -> bool {
        if self.serves.iter().any(|k| k == key) {
            return true;
        }
        self.v < 2 && self.simulated && key != optional_keys::SIM_INFO
    }
}

/// The control period assumed of a world that does not say (`robot/info`).
pub const DEFAULT_CONTROL_PERIOD_S: f64 = 0.1;
/// The camera name assumed of a world that does not say (`robot/info`).
pub const DEFAULT_CAMERA: &str = "front";

/// The robot model a client plans, masks and draws with, and what it had to assume.
#[derive(Debug, Clone)]
pub struct InfoModel {
    pub robot: RobotModel,
    /// Where the URDF came from (`--urdf FILE`, `robot/info`, the embedded Panda).
    pub source: String,
    /// What was assumed for want of the world saying (for a warning each).
    pub assumed: Vec<String>,
    /// Limits narrowed to the robot's (one line each).
    pub narrowed: Vec<String>,
}

/// What went wrong building the robot model from `robot/info`.
#[derive(Debug, thiserror::Error)]
pub enum InfoError {
    #[error(transparent)]
    Robot(#[from] RobotError),
    #[error("robot/info.urdf: the text's SHA-256 is {computed}, the reply says {advertised}")]
    UrdfHash { computed: String, advertised: String },
    #[error("robot/info.urdf: only a URL ({url}) is given and gam fetches nothing at run time; pass --urdf FILE (SHA-256 {sha256})")]
    UrdfNotInline { url: String, sha256: String },
    #[error(
        "--urdf {path}: its SHA-256 is {computed}, robot/info.urdf says {advertised} (a different robot description)"
    )]
    UrdfMismatch { path: String, computed: String, advertised: String },
}

/// Lower-case hex SHA-256 of `text`.
pub fn sha256_hex(text: &str) -> String {
    format!("{:x}", sha2::Sha256::digest(text.as_bytes()))
}

/// The robot model for `info`: the URDF of `urdf_file` if given (checked against the
/// advertised hash, when there is one), else the URDF text `robot/info` carries, else the
/// embedded Panda; then its arm limits narrowed to the joints `robot/info` advertises
/// ([`RobotModel::restrict_limits`]), which must be the arm's joints by name and order.
pub fn model_from_info(info: &RobotInfo, urdf_file: Option<&Path>) -> Result<InfoModel, InfoError> {
    let mut assumed = Vec::new();
    let (mut robot, source) = match (urdf_file, &info.urdf) {
        (Some(path), advertised) => {
            let robot = RobotModel::from_urdf_file(path, ArmSpec::panda())?;
            if let Some(a) = advertised {
                let computed = sha256_hex(robot.urdf_text());
                if computed != a.sha256 {
                    return Err(InfoError::UrdfMismatch {
                        path: path.display().to_string(),
                        computed,
                        advertised: a.sha256.clone(),
                    });
                }
            }
            (robot, format!("--urdf {}", path.display()))
        }
        (None, Some(u)) => match &u.text {
            Some(text) => {
                let computed = sha256_hex(text);
                if computed != u.sha256 {
                    return Err(InfoError::UrdfHash { computed, advertised: u.sha256.clone() });
                }
                (RobotModel::from_urdf_str(text, "robot/info.urdf", ArmSpec::panda())?, "robot/info.urdf".to_owned())
            }
            None => {
                return Err(InfoError::UrdfNotInline {
                    url: u.url.clone().unwrap_or_else(|| "none".into()),
                    sha256: u.sha256.clone(),
                })
            }
        },
        (None, None) => {
            assumed.push("robot/info.urdf is absent: planning with the embedded Panda URDF".to_owned());
            (RobotModel::panda()?, "the embedded Panda".to_owned())
        }
    };
    let narrowed = if info.joints.is_empty() {
        assumed.push("robot/info.joints is absent: planning within the URDF's joint limits".to_owned());
        Vec::new()
    } else {
        robot.restrict_limits(&info.joints)?
    };
    Ok(InfoModel { robot, source, assumed, narrowed })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn panda_info() -> RobotInfo {
        let robot = RobotModel::panda().unwrap();
        RobotInfo {
            joints: robot.limits().to_vec(),
            urdf: Some(UrdfRef {
                sha256: sha256_hex(robot.urdf_text()),
                text: Some(robot.urdf_text().into()),
                url: None,
            }),
            ..RobotInfo::assumed()
        }
    }

    #[test]
    fn the_model_follows_the_robots_limits_and_refuses_other_joints() {
        let mut info = panda_info();
        info.joints[3].upper_rad = -1.5;
        let m = model_from_info(&info, None).unwrap();
        assert_eq!(m.robot.limits()[3].upper_rad, -1.5);
        assert_eq!(m.narrowed.len(), 1, "{:?}", m.narrowed);
        assert!(m.narrowed[0].contains("panda_joint4"), "{:?}", m.narrowed);
        // Clones keep the narrowed limits (the chain is rebuilt from the URDF).
        assert_eq!(m.robot.clone().limits()[3].upper_rad, -1.5);

        let mut info = panda_info();
        info.joints[1].name = "elbow".into();
        let e = model_from_info(&info, None).unwrap_err().to_string();
        assert!(e.contains("elbow") && e.contains("panda_joint2"), "{e}");

        let mut info = panda_info();
        info.joints[0].lower_rad = 3.0;
        info.joints[0].upper_rad = 3.1;
        let e = model_from_info(&info, None).unwrap_err().to_string();
        assert!(e.contains("nothing is allowed by both"), "{e}");
    }

    #[test]
    fn urdf_hashes_are_checked_and_absence_is_said() {
        let mut info = panda_info();
        if let Some(u) = info.urdf.as_mut() {
            u.sha256 = "00".into();
        }
        assert!(matches!(model_from_info(&info, None), Err(InfoError::UrdfHash { .. })));
        let mut info = panda_info();
        info.urdf = Some(UrdfRef { sha256: "ab".into(), text: None, url: Some("https://x/panda.urdf".into()) });
        let e = model_from_info(&info, None).unwrap_err().to_string();
        assert!(e.contains("--urdf FILE") && e.contains("https://x/panda.urdf"), "{e}");
        let m = model_from_info(&RobotInfo::assumed(), None).unwrap();
        assert_eq!(m.assumed.len(), 2, "{:?}", m.assumed);
    }

    #[test]
    fn version_1_info_reads_with_serves_from_simulated() {
        let v1 = r#"{"v": 1, "control_period_s": 0.1, "cameras": [], "joints": [], "gripper_max_width_m": 0.08, "simulated": true}"#;
        let info: RobotInfo = crate::codec::decode_json(v1.as_bytes()).unwrap();
        assert!(info.serves(optional_keys::SIM_RESET) && info.serves(optional_keys::SIM_TRUTH));
        assert!(!info.serves(optional_keys::SIM_INFO));
        let robot = RobotInfo { serves: vec![], simulated: false, ..info.clone() };
        assert!(!robot.serves(optional_keys::SIM_RESET));
        let v2 = RobotInfo { v: 2, serves: vec!["sim/reset".into()], simulated: true, ..info };
        assert!(v2.serves(optional_keys::SIM_RESET) && !v2.serves(optional_keys::SIM_TRUTH));
    }
}
