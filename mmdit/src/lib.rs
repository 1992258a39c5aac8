//! gam-mmdit: the MM-DiT action head of GAM in candle. It owns the network (adapters,
//! condition fusion, the multi-stream joint-attention transformer, flow-matching
//! inference), its weights (a directory of `config.json`, `model.safetensors`,
//! `stats.json` and `embeddings.json`) and the CPU kernels of its hot path, the only
//! unsafe code of gam ([`kernels`]). The skill (`gam-skills`, feature `mmdit`) wraps it
//! as an action head over its observation.
//!
//! # Architecture (every size from [`MmditConfig`])
//!
//! Per policy query, once:
//! - **Image tokens**: `image_adapter` (Linear `C -> d`) over the `G^2` pooled cells of
//!   the observation (cells that are not kept are zeros, so they carry only the bias).
//! - **Point encoder phi**: the object's `P` points minus their centroid go through the
//!   shared per-point MLP `point_encoder.mlp.{i}` (Linear, ReLU after every layer); the
//!   per-point features are pooled by global max, global mean and the max within each of
//!   the 8 octants around the centroid (octant `o = [x >= 0] + 2 [y >= 0] + 4 [z >= 0]`;
//!   an empty octant pools to zeros), concatenated in that order (`10 * w_last` values),
//!   and `point_encoder.proj` (Linear `10 w_last -> 512`) gives `phi(P_i)`. An object
//!   without points pools to zeros.
//! - **Detection tokens**: `phi(P_i)` is written into the descriptor's point-feature slot
//!   (offsets in `gam_core::layout::DescriptorLayout`) and
//!   `det_adapter` (Linear `Z -> M d`) maps `z_i` to `M` tokens (token `m` = values
//!   `[m d, (m + 1) d)`); an absent slot puts `det_null_token` in all `M` positions.
//! - **State token**: `state_proj` (Linear `16 -> d`) of the state history.
//! - The `L = G^2 + M N + 1` condition tokens (image, detection slot-major, state) get
//!   `modality_embed[0|1|2]` and `cond_pos_embed[l]` added, then pass through the shared
//!   fusion layer, a pre-norm transformer layer:
//!   `x += attn(LN(x))`, `x += ff(LN(x))` (LayerNorms with weight and bias, eps `ln_eps`;
//!   `heads` heads; ff = fc1, tanh-GELU, fc2).
//! - **Language**: `lang_proj(e_s)` (Linear `768 -> d_t`, zero at initialization).
//!
//! Per Euler step `k` of `K` (`tau = k / K`):
//! - `h = TimeEmbed(tau) + lang_proj(e_s)`: `TimeEmbed` is SD3's: the sinusoid of
//!   `t = tau * time_scale` over `time_freq_dim` channels, `[cos(t f_j), sin(t f_j)]`
//!   with `f_j = exp(-ln(10000) j / (time_freq_dim / 2))`, then `time_embed.linear_1`,
//!   SiLU, `time_embed.linear_2`.
//! - **Action tokens**: `action_in` (Linear `A -> d`) of the noisy chunk plus
//!   `action_pos_embed[j]`.
//! - `depth` joint blocks over four streams, in this order: `image` (`G^2` tokens),
//!   `detection` (`M N`), `state` (1), `action` (`H`). Each stream has its own adaLN,
//!   q/k/v, output projection and feed-forward; attention is joint over the
//!   concatenation in stream order. A block is SD3's `JointTransformerBlock` generalised
//!   from two streams to four (see [`block`]): a full stream's `norm1.linear(SiLU(h))`
//!   chunks into shift, scale, gate (attention) and shift, scale, gate (feed-forward); in
//!   the last block the three condition streams are *pre-only* (their outputs are not
//!   needed): `norm1.linear` gives scale, shift and they have no output projection or
//!   feed-forward.
//! - **Velocity**: `final.norm` (RMSNorm, eps `rms_eps`) of the action tokens, then
//!   `final.mlp` (fc1 `d -> final_hidden`, tanh-GELU, fc2 `-> A`).
//! - Euler: `x <- x + v / K`, from `x_0 ~ N(0, I)` (seeded: [`MmditConfig::seed`], stream =
//!   the query index within the goal).
//!
//! `h` depends only on the step and the sentence, so every block's `norm1.linear(SiLU(h))`
//! for all `K` steps is computed once per goal, in one matmul
//! ([`MmditModel::modulations`]), and reused by every query of the goal.
//!
//! The chunk `x_1` is normalized; `a = x_1 * action_std + action_mean` (`stats.json`)
//! gives 7 absolute joint targets (rad) and the gripper width (m) per step. The head then
//! makes the chunk executable, as a robot driver would: joint targets are clamped to the
//! URDF limits, each step's change to `velocity limit * control period`, starting at the
//! measured joints, and the gripper into its range; how much was clamped is logged.
//!
//! # Files of a head directory (`--head mmdit=DIR`)
//!
//! - `config.json`: [`MmditConfig`]; missing keys take the paper's values, unknown keys
//!   are an error.
//! - `model.safetensors`: every tensor of [`weights::expected`], by name, f32 (f16, bf16
//!   and f64 are converted); PyTorch Linear layout `[out, in]`, `y = x W^T + b`. Loading checks
//!   every name and shape and reports the first mismatch with both shapes; a tensor the
//!   config does not name is an error too.
//! - `stats.json`: `{"action_mean": [A], "action_std": [A]}`.
//! - `embeddings.json`: the sentence embeddings of the operations the weights were trained
//!   on, made with the encoder named in the config (`sentence_encoder`,
//!   all-mpnet-base-v2 by default, 768-d, mean-pooled and L2-normalized as
//!   sentence-transformers does): `{"encoder": NAME, "texts": {TEXT: [768]}, "default":
//!   [768] | null}`. The head looks the goal's operation text up exactly, then
//!   lower-cased with whitespace collapsed, then takes `default`; with none it fails the
//!   goal naming the text.

pub mod block;
pub mod config;
pub mod flow;
pub mod head;
pub mod kernels;
pub mod model;
pub mod weights;

#[cfg(test)]
mod tests;

use std::path::PathBuf;

pub use config::{HeadFlops, MmditConfig};
pub use head::{executable_chunk, ActionStats, Clamped, Embeddings, HeadFiles};
pub use model::{HeadInputs, MmditModel};

/// An independent PyTorch implementation of this head (`mmdit/fixtures/torch_head.py`):
/// `gam bench head` runs it on the same weights and inputs to time torch and compare.
pub const TORCH_REFERENCE: &str = include_str!("../fixtures/torch_head.py");

/// Why a head directory could not be loaded or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MmditError {
    /// A file could not be read or written.
    #[error("{}: {message}", path.display())]
    Io { path: PathBuf, message: String },
    /// `config.json` is not valid.
    #[error("{}: {message}", path.display())]
    Config { path: PathBuf, message: String },
    /// `stats.json` or `embeddings.json` is not valid.
    #[error("{}: {message}", path.display())]
    Sidecar { path: PathBuf, message: String },
    /// The safetensors file could not be parsed.
    #[error("{}: not a readable safetensors file: {message}", path.display())]
    Weights { path: PathBuf, message: String },
    /// A tensor the config needs is not in the file.
    #[error("{}: tensor `{name}` is missing (the config expects shape {expected:?}, {dims})", path.display())]
    MissingTensor { path: PathBuf, name: String, expected: Vec<usize>, dims: String },
    /// A tensor has another shape than the config gives.
    #[error(
        "{}: tensor `{name}` has shape {found:?}, the config expects {expected:?} ({dims}); \
         the config and the weights disagree",
        path.display()
    )]
    ShapeMismatch { path: PathBuf, name: String, expected: Vec<usize>, found: Vec<usize>, dims: String },
    /// A tensor the config does not name.
    #[error("{}: tensor `{name}` (shape {found:?}) is not part of this config's head", path.display())]
    UnexpectedTensor { path: PathBuf, name: String, found: Vec<usize> },
    /// A tensor is not a float tensor.
    #[error("{}: tensor `{name}` has dtype {dtype}, expected f32, f16, bf16 or f64", path.display())]
    DType { path: PathBuf, name: String, dtype: String },
    /// An input does not have the size the config gives.
    #[error("input `{what}`: {message}")]
    Input { what: &'static str, message: String },
    /// A candle operation failed (a bug: shapes are checked before).
    #[error("candle: {0}")]
    Candle(String),
}

impl From<candle_core::Error> for MmditError {
    fn from(e: candle_core::Error) -> Self {
        MmditError::Candle(e.to_string())
    }
}
