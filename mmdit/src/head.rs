//! A head directory's files, the sentence embeddings of the operations, and the
//! executable chunk (de-normalization and clamping into the robot's limits).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gam_core::robot::{RobotModel, ARM_DOF};
use gam_core::wire::ActionTarget;
use serde::{Deserialize, Serialize};

use crate::{weights, MmditConfig, MmditError, MmditModel};

/// File names inside a head directory.
pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const STATS_FILE: &str = "stats.json";
pub const EMBEDDINGS_FILE: &str = "embeddings.json";

/// `stats.json`: the action normalization the weights were trained with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionStats {
    /// Per action value: 7 joints (rad), gripper width (m).
    pub action_mean: Vec<f64>,
    pub action_std: Vec<f64>,
}

impl ActionStats {
    /// Statistics for random weights: around the Panda's ready pose, 0.05 rad per joint and
    /// 1 cm of gripper, half open.
    pub fn around_ready() -> Self {
        let mut mean: Vec<f64> = gam_core::robot::PANDA_READY_Q.to_vec();
        mean.push(0.04);
        let mut std = vec![0.05; ARM_DOF];
        std.push(0.01);
        Self { action_mean: mean, action_std: std }
    }
}

/// `embeddings.json`: sentence embeddings of the operations, made with `encoder`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Embeddings {
    pub encoder: String,
    pub texts: BTreeMap<String, Vec<f32>>,
    /// Used for a text that is not in `texts`; `null` makes such a text an error.
    #[serde(default)]
    pub default: Option<Vec<f32>>,
}

fn normalize_text(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ").to_lowercase()
}

impl Embeddings {
    /// The embedding of `text`: exact, then normalized (lower case, single spaces), then
    /// the default.
    pub fn lookup(&self, text: &str) -> Option<&[f32]> {
        if let Some(e) = self.texts.get(text) {
            return Some(e);
        }
        let key = normalize_text(text);
        self.texts.iter().find(|(k, _)| normalize_text(k) == key).map(|(_, v)| v.as_slice()).or(self.default.as_deref())
    }
}

/// Everything loaded from a head directory, shared by every goal's head.
#[derive(Debug)]
pub struct HeadFiles {
    pub dir: PathBuf,
    pub model: MmditModel,
    pub stats: ActionStats,
    pub embeddings: Embeddings,
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, MmditError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| MmditError::Io { path: path.to_path_buf(), message: e.to_string() })?;
    serde_json::from_str(&text).map_err(|e| MmditError::Sidecar {
        path: path.to_path_buf(),
        message: format!("line {}, column {}: {e}", e.line(), e.column()),
    })
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), MmditError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| MmditError::Io { path: path.to_path_buf(), message: e.to_string() })?;
    std::fs::write(path, text + "\n").map_err(|e| MmditError::Io { path: path.to_path_buf(), message: e.to_string() })
}

impl HeadFiles {
    /// Loads and checks `dir`: the config, every tensor's name and shape, the statistics'
    /// and the embeddings' sizes.
    pub fn load(dir: &Path) -> Result<Self, MmditError> {
        let config = MmditConfig::load(&dir.join(CONFIG_FILE))?;
        let tensors = weights::load(&dir.join(WEIGHTS_FILE), &config)?;
        let stats_path = dir.join(STATS_FILE);
        let stats: ActionStats = read_json(&stats_path)?;
        for (key, v) in [("action_mean", &stats.action_mean), ("action_std", &stats.action_std)] {
            if v.len() != config.action_dim {
                return Err(MmditError::Sidecar {
                    path: stats_path,
                    message: format!(
                        "`{key}` has {} values, the config's action_dim is {}",
                        v.len(),
                        config.action_dim
                    ),
                });
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(MmditError::Sidecar {
                    path: stats_path,
                    message: format!("`{key}` has a value that is not finite"),
                });
            }
        }
        let emb_path = dir.join(EMBEDDINGS_FILE);
        let embeddings: Embeddings = read_json(&emb_path)?;
        if embeddings.encoder != config.sentence_encoder {
            return Err(MmditError::Sidecar {
                path: emb_path,
                message: format!(
                    "`encoder` is `{}`, but the config's sentence_encoder is `{}`",
                    embeddings.encoder, config.sentence_encoder
                ),
            });
        }
        let sized = embeddings
            .texts
            .iter()
            .map(|(k, v)| (format!("texts.{k:?}"), v))
            .chain(embeddings.default.iter().map(|v| ("default".to_owned(), v)));
        for (key, v) in sized {
            if v.len() != config.sentence_dim {
                return Err(MmditError::Sidecar {
                    path: emb_path,
                    message: format!(
                        "`{key}` has {} values, the config's sentence_dim is {}",
                        v.len(),
                        config.sentence_dim
                    ),
                });
            }
        }
        let model = MmditModel::new(config, &tensors)?;
        Ok(Self { dir: dir.to_path_buf(), model, stats, embeddings })
    }

    /// Writes a head directory with random weights (the language projection zero, as the
    /// paper initialises it), [`ActionStats::around_ready`] and an embeddings file whose
    /// default is zeros (so any operation text runs: at initialisation `W_l = 0` and the
    /// embedding has no effect).
    pub fn write_random(dir: &Path, config: &MmditConfig, seed: u64) -> Result<(), MmditError> {
        config.validate().map_err(|message| MmditError::Config { path: dir.join(CONFIG_FILE), message })?;
        std::fs::create_dir_all(dir).map_err(|e| MmditError::Io { path: dir.to_path_buf(), message: e.to_string() })?;
        write_json(&dir.join(CONFIG_FILE), config)?;
        weights::save(&weights::random(config, seed)?, &dir.join(WEIGHTS_FILE))?;
        write_json(&dir.join(STATS_FILE), &ActionStats::around_ready())?;
        let embeddings = Embeddings {
            encoder: config.sentence_encoder.clone(),
            texts: BTreeMap::new(),
            default: Some(vec![0.0; config.sentence_dim]),
        };
        write_json(&dir.join(EMBEDDINGS_FILE), &embeddings)
    }
}

/// What the head did to make a chunk executable.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Clamped {
    /// Joint values moved into the URDF limits.
    pub position: usize,
    /// Joint steps shortened to the velocity limit.
    pub velocity: usize,
    /// Gripper commands moved into the gripper's range.
    pub gripper: usize,
}

/// De-normalizes `x` (`H * A`, step-major) and makes it executable from `q_rad`: joint
/// targets inside the limits, every step within `velocity limit * period`, the gripper
/// in `[0, max]`.
pub fn executable_chunk(
    x: &[f32],
    stats: &ActionStats,
    robot: &RobotModel,
    q_rad: &[f64; ARM_DOF],
    period_s: f64,
) -> (Vec<ActionTarget>, Clamped) {
    let a = stats.action_mean.len();
    let mut clamped = Clamped::default();
    let mut prev = *q_rad;
    let max_width = robot.max_gripper_width_m();
    let mut out = Vec::with_capacity(x.len() / a.max(1));
    for step in x.chunks_exact(a.max(1)) {
        let value = |i: usize| f64::from(step[i]) * stats.action_std[i] + stats.action_mean[i];
        let mut q = [0.0; ARM_DOF];
        for (j, (qj, limit)) in q.iter_mut().zip(robot.limits()).enumerate() {
            let raw = value(j);
            let mut v = raw.clamp(limit.lower_rad, limit.upper_rad);
            if v != raw {
                clamped.position += 1;
            }
            // 1e-3 below the limit: the world's check allows 1e-6 of rounding.
            let max_step = limit.velocity_rad_s * period_s * (1.0 - 1e-3);
            let stepped = v.clamp(prev[j] - max_step, prev[j] + max_step);
            if stepped != v {
                clamped.velocity += 1;
                v = stepped;
            }
            *qj = v;
        }
        let raw = value(ARM_DOF);
        let width = if raw.is_finite() { raw.clamp(0.0, max_width) } else { max_width };
        if width != raw {
            clamped.gripper += 1;
        }
        out.push(ActionTarget { q_rad: q, gripper_width_m: width });
        prev = q;
    }
    (out, clamped)
}
