//! The head's config: every size of the architecture, with the paper's values as defaults.

use std::path::Path;

use serde::{Deserialize, Serialize};

use gam_core::layout::{descriptor_len, ObservationShape, POINT_FEATURE_DIM, STATE_HISTORY_LEN};

use crate::MmditError;
use gam_core::robot::ARM_DOF;

/// The sentence encoder whose 768-d embeddings the paper's language projection takes.
pub const DEFAULT_SENTENCE_ENCODER: &str = "sentence-transformers/all-mpnet-base-v2";

/// Sizes of the MM-DiT head (`config.json`). [`Default`] is the paper's configuration
/// (Sec. 3.3; sizes the paper does not state are marked "ours").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MmditConfig {
    /// Transformer blocks (12).
    pub depth: usize,
    /// Token width `d` (576).
    pub width: usize,
    /// Attention heads of the blocks and the fusion layer (9, head width 64; ours).
    pub heads: usize,
    /// Feed-forward hidden width = `mlp_ratio * width` (4.0, as SD3).
    pub mlp_ratio: f64,
    /// Chunk length `H` (16; ours).
    pub horizon: usize,
    /// Values per action: 7 joint targets (rad) and the gripper width command (m) (8).
    pub action_dim: usize,
    /// Channels `C` of the dense backbone features the image adapter takes (256; ours).
    pub feature_dim: usize,
    /// Object slots `N` (2).
    pub max_objects: usize,
    /// Detection tokens `M` per object (8).
    pub tokens_per_object: usize,
    /// Grid side `G` of the image tokens (16).
    pub grid: usize,
    /// Points `P` per object cloud (512).
    pub points_per_object: usize,
    /// Euler steps `K` of the flow (10; ours).
    pub euler_steps: usize,
    /// Fourier frequencies `F` of the box centre in the descriptor (8).
    pub fourier_freqs: usize,
    /// Widths of the point encoder's shared per-point MLP, input 3 (ours: 64, 128, 128).
    pub point_mlp: Vec<usize>,
    /// Width `d_t` of the conditioning vector `h` that drives adaLN (576).
    pub cond_dim: usize,
    /// Sinusoidal channels of the timestep embedding (256, as SD3).
    pub time_freq_dim: usize,
    /// `tau` is multiplied by this before the sinusoid (1000, as SD3's timesteps).
    pub time_scale: f64,
    /// Width of the sentence embedding `e_s` (768).
    pub sentence_dim: usize,
    /// The encoder that made the sentence embeddings these weights were trained with.
    pub sentence_encoder: String,
    /// Hidden width of the final MLP (576).
    pub final_hidden: usize,
    /// Epsilon of the blocks' LayerNorms (1e-6, as SD3).
    pub ln_eps: f64,
    /// Epsilon of the final RMSNorm (1e-6).
    pub rms_eps: f64,
    /// Seed of the initial noise; query `i` of a goal draws from stream `i`.
    pub seed: u64,
}

impl Default for MmditConfig {
    fn default() -> Self {
        Self {
            depth: 12,
            width: 576,
            heads: 9,
            mlp_ratio: 4.0,
            horizon: 16,
            action_dim: ARM_DOF + 1,
            feature_dim: 256,
            max_objects: 2,
            tokens_per_object: 8,
            grid: 16,
            points_per_object: 512,
            euler_steps: 10,
            fourier_freqs: 8,
            point_mlp: vec![64, 128, 128],
            cond_dim: 576,
            time_freq_dim: 256,
            time_scale: 1000.0,
            sentence_dim: 768,
            sentence_encoder: DEFAULT_SENTENCE_ENCODER.to_owned(),
            final_hidden: 576,
            ln_eps: 1e-6,
            rms_eps: 1e-6,
            seed: 0,
        }
    }
}

impl MmditConfig {
    /// The paper's configuration (the default).
    pub fn paper() -> Self {
        Self::default()
    }

    /// The smallest configuration that exercises every part (2 blocks of width 16 on a
    /// 4 x 4 grid): for tests.
    pub fn tiny() -> Self {
        Self {
            depth: 2,
            width: 16,
            heads: 2,
            horizon: 4,
            feature_dim: 4,
            grid: 4,
            points_per_object: 32,
            euler_steps: 3,
            point_mlp: vec![8, 8],
            cond_dim: 16,
            time_freq_dim: 8,
            final_hidden: 16,
            sentence_dim: 768,
            ..MmditConfig::default()
        }
    }

    /// A configuration small enough for the sim on a CPU: 2 blocks of width 64, 4 Euler
    /// steps, and the 4 feature channels of the sim's grounders.
    pub fn reduced() -> Self {
        Self {
            depth: 2,
            width: 64,
            heads: 4,
            feature_dim: gam_core::layout::PIXEL_FEATURE_CHANNELS,
            euler_steps: 4,
            point_mlp: vec![32, 64],
            cond_dim: 64,
            time_freq_dim: 64,
            final_hidden: 64,
            ..Self::default()
        }
    }

    /// Reads `config.json`; a syntax error or an unknown key names the file, line and
    /// column, a size that cannot work names the key.
    pub fn load(path: &Path) -> Result<Self, MmditError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| MmditError::Io { path: path.to_path_buf(), message: e.to_string() })?;
        let config: Self = serde_json::from_str(&text).map_err(|e| MmditError::Config {
            path: path.to_path_buf(),
            message: format!("line {}, column {}: {e}", e.line(), e.column()),
        })?;
        config.validate().map_err(|message| MmditError::Config { path: path.to_path_buf(), message })?;
        Ok(config)
    }

    /// Checks that the sizes fit together; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("depth", self.depth),
            ("width", self.width),
            ("heads", self.heads),
            ("horizon", self.horizon),
            ("feature_dim", self.feature_dim),
            ("max_objects", self.max_objects),
            ("tokens_per_object", self.tokens_per_object),
            ("grid", self.grid),
            ("points_per_object", self.points_per_object),
            ("euler_steps", self.euler_steps),
            ("cond_dim", self.cond_dim),
            ("sentence_dim", self.sentence_dim),
            ("final_hidden", self.final_hidden),
        ];
        if let Some((key, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(format!("`{key}` must be at least 1"));
        }
        if self.width % self.heads != 0 {
            return Err(format!("`width` ({}) must be a multiple of `heads` ({})", self.width, self.heads));
        }
        if self.action_dim != ARM_DOF + 1 {
            return Err(format!(
                "`action_dim` is {}, but an action is {ARM_DOF} joint targets and a gripper width ({})",
                self.action_dim,
                ARM_DOF + 1
            ));
        }
        if self.time_freq_dim == 0 || self.time_freq_dim % 2 != 0 {
            return Err(format!("`time_freq_dim` ({}) must be even and at least 2", self.time_freq_dim));
        }
        if !(self.mlp_ratio.is_finite() && self.mlp_ratio > 0.0) {
            return Err(format!("`mlp_ratio` ({}) must be positive", self.mlp_ratio));
        }
        if self.point_mlp.is_empty() || self.point_mlp.contains(&0) {
            return Err("`point_mlp` needs at least one layer, each at least 1 wide".to_owned());
        }
        for (key, v) in [("time_scale", self.time_scale), ("ln_eps", self.ln_eps), ("rms_eps", self.rms_eps)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("`{key}` ({v}) must be positive"));
            }
        }
        Ok(())
    }

    /// Head width of attention.
    pub fn head_dim(&self) -> usize {
        self.width / self.heads
    }

    /// Feed-forward hidden width.
    pub fn ff_dim(&self) -> usize {
        (self.width as f64 * self.mlp_ratio).round() as usize
    }

    /// Image tokens `G^2`.
    pub fn image_tokens(&self) -> usize {
        self.grid * self.grid
    }

    /// Detection tokens `M * N`.
    pub fn detection_tokens(&self) -> usize {
        self.tokens_per_object * self.max_objects
    }

    /// Condition tokens `L = G^2 + M*N + 1`.
    pub fn condition_tokens(&self) -> usize {
        self.image_tokens() + self.detection_tokens() + 1
    }

    /// Length of the descriptor `z_i`.
    pub fn descriptor_dim(&self) -> usize {
        descriptor_len(self.fourier_freqs)
    }

    /// Width of the point encoder's pooled features: global max, global mean and 8
    /// octant maxima of the last per-point width.
    pub fn pooled_dim(&self) -> usize {
        10 * self.point_mlp.last().copied().unwrap_or(0)
    }

    /// Width of `phi(P_i)`.
    pub const fn point_feature_dim(&self) -> usize {
        POINT_FEATURE_DIM
    }

    /// Length of the state-history token's input.
    pub const fn state_dim(&self) -> usize {
        STATE_HISTORY_LEN
    }

    /// Checks that the observation builder's config gives what these weights take.
    pub fn check_observation(&self, obs: &ObservationShape) -> Result<(), String> {
        let pairs = [
            ("grid", self.grid, obs.grid),
            ("max_objects", self.max_objects, obs.max_objects),
            ("points_per_object", self.points_per_object, obs.points_per_object),
            ("fourier_freqs", self.fourier_freqs, obs.fourier_freqs),
        ];
        for (key, head, builder) in pairs {
            if head != builder {
                return Err(format!("the head's `{key}` is {head}, the observation builder's is {builder}"));
            }
        }
        Ok(())
    }

    /// Multiply-accumulates x 2 of one velocity evaluation (one Euler step), and of the
    /// condition encoding done once per chunk.
    pub fn flops(&self) -> HeadFlops {
        let d = self.width as f64;
        let ff = self.ff_dim() as f64;
        let l = self.condition_tokens() as f64;
        let h = self.horizon as f64;
        let n = l + h;
        let dt = self.cond_dim as f64;
        // Per full stream token: qkv 3d^2, out d^2, ff 2*d*ff; a pre-only token: qkv only.
        let full_token = 4.0 * d * d + 2.0 * d * ff;
        let attention = 2.0 * n * n * d;
        let block = |last: bool| {
            let cond = if last { l * 3.0 * d * d } else { l * full_token };
            cond + h * full_token + attention
        };
        let blocks: f64 = (0..self.depth).map(|b| block(b + 1 == self.depth)).sum();
        let head_out = h * (d * self.final_hidden as f64 + self.final_hidden as f64 * self.action_dim as f64);
        let action_in = h * self.action_dim as f64 * d;
        let per_step = 2.0 * (blocks + head_out + action_in);
        // adaLN of every block and stream, and the time embedding, at each of the K steps.
        let modulation: f64 =
            (0..self.depth).map(|b| if b + 1 == self.depth { 3.0 * 2.0 + 6.0 } else { 4.0 * 6.0 } * d * dt).sum();
        let time = self.time_freq_dim as f64 * dt + dt * dt;
        let modulations = 2.0 * (self.euler_steps as f64 * (modulation + time) + self.sentence_dim as f64 * dt);
        let p = self.points_per_object as f64 * self.max_objects as f64;
        let mut point = 0.0;
        let mut prev = 3.0;
        for w in &self.point_mlp {
            point += p * prev * *w as f64;
            prev = *w as f64;
        }
        point += self.max_objects as f64 * self.pooled_dim() as f64 * POINT_FEATURE_DIM as f64;
        let adapters = self.image_tokens() as f64 * self.feature_dim as f64 * d
            + self.max_objects as f64 * self.descriptor_dim() as f64 * self.tokens_per_object as f64 * d
            + self.state_dim() as f64 * d;
        let fusion = l * full_token + 2.0 * l * l * d;
        let condition = 2.0 * (point + adapters + fusion);
        HeadFlops { per_step, condition, modulations, per_chunk: condition + self.euler_steps as f64 * per_step }
    }
}

/// Floating-point operations of the head (a multiply-add counts 2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadFlops {
    /// One velocity evaluation.
    pub per_step: f64,
    /// The condition sequence (adapters, point encoder, fusion), once per chunk.
    pub condition: f64,
    /// The adaLN modulations of all `K` steps (and the language projection): once per
    /// goal, since they depend on the operation and the step only.
    pub modulations: f64,
    /// One chunk: the condition and `K` velocity evaluations (modulations not counted).
    pub per_chunk: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_config_has_the_papers_sizes() {
        let c = MmditConfig::paper();
        assert_eq!((c.depth, c.width, c.cond_dim, c.sentence_dim), (12, 576, 576, 768));
        assert_eq!((c.grid, c.tokens_per_object, c.points_per_object), (16, 8, 512));
        assert_eq!(c.condition_tokens(), 256 + 16 + 1);
        assert_eq!(c.descriptor_dim(), 576);
        c.validate().unwrap();
        MmditConfig::reduced().validate().unwrap();
        let paper = ObservationShape { grid: 16, max_objects: 2, points_per_object: 512, fourier_freqs: 8 };
        c.check_observation(&paper).unwrap();
    }

    #[test]
    fn a_bad_config_names_the_file_line_and_key() {
        let dir = std::env::temp_dir().join(format!("gam-mmdit-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("config.json");
        std::fs::write(&path, "{\n  \"depth\": 2,\n  \"widht\": 64\n}\n").unwrap();
        let e = MmditConfig::load(&path).unwrap_err().to_string();
        assert!(e.contains("config.json") && e.contains("line 3") && e.contains("widht"), "{e}");
        std::fs::write(&path, "{\"width\": 64, \"heads\": 5}").unwrap();
        let e = MmditConfig::load(&path).unwrap_err().to_string();
        assert!(e.contains("`width` (64) must be a multiple of `heads` (5)"), "{e}");
        std::fs::write(&path, "{\"action_dim\": 7}").unwrap();
        let e = MmditConfig::load(&path).unwrap_err().to_string();
        assert!(e.contains("`action_dim` is 7"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_paper_config_costs_hundreds_of_gflop_per_chunk() {
        let f = MmditConfig::paper().flops();
        // 12 blocks x ~2.5 GFLOP per step at 289 tokens of width 576.
        assert!(f.per_step > 20e9 && f.per_step < 40e9, "{f:?}");
        assert!(f.per_chunk > 10.0 * f.per_step);
    }
}
