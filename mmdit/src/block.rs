//! The multi-stream joint-attention block: SD3's MM-DiT block (`JointTransformerBlock`
//! of diffusers) for any number of streams.
//!
//! For each stream `s` with tokens `x_s` and the conditioning vector `h`:
//! - full stream: `norm1.linear(SiLU(h))` chunks into `shift_a, scale_a, gate_a, shift_f,
//!   scale_f, gate_f`; `n_s = LN(x_s) (1 + scale_a) + shift_a`;
//! - pre-only stream (the condition streams of the last block): `norm1.linear(SiLU(h))`
//!   chunks into `scale, shift`; `n_s = LN(x_s) (1 + scale) + shift`; no output;
//! - `q_s, k_s, v_s` = the stream's own projections of `n_s`; attention is joint over the
//!   streams concatenated in order, `softmax(q k^T / sqrt(head_dim)) v` per head, and is
//!   split back per stream;
//! - full stream: `x_s += gate_a * to_out(attn_s)`;
//!   `x_s += gate_f * ff(LN(x_s) (1 + scale_f) + shift_f)`, ff = fc1, tanh-GELU, fc2.
//!
//! LayerNorms have no affine parameters (eps from the config, 1e-6 in SD3).

use std::collections::HashMap;

use candle_core::Tensor;
use rayon::prelude::*;

use super::kernels::{self, ModChunks};

use super::MmditError;

/// The chunks of a full stream's modulation row, in SD3's order: `shift_a, scale_a,
/// gate_a, shift_f, scale_f, gate_f`.
const FULL_CHUNKS: usize = 6;
const ATTN_NORM: ModChunks = ModChunks { chunks: FULL_CHUNKS, shift: 0, scale: 1 };
const ATTN_GATE: usize = 2;
const FF_NORM: ModChunks = ModChunks { chunks: FULL_CHUNKS, shift: 3, scale: 4 };
const FF_GATE: usize = 5;
/// A pre-only stream's row: `scale, shift`.
const PRE_ONLY_NORM: ModChunks = ModChunks { chunks: 2, shift: 1, scale: 0 };

/// A Linear layer. The weight is kept transposed (`[in, out]`, contiguous) for `gemm`,
/// or re-laid in column tiles ([`kernels::tile_weight`]) for a stream of few tokens.
#[derive(Debug, Clone)]
pub struct Linear {
    w: Tensor,
    b: Tensor,
    tiled: bool,
}

impl Linear {
    /// From PyTorch's `[out, in]` weight and `[out]` bias.
    pub fn new(weight: &Tensor, bias: &Tensor) -> Result<Self, MmditError> {
        Ok(Self { w: weight.t()?.contiguous()?, b: bias.clone(), tiled: false })
    }

    /// The same layer with its weight laid out for inputs of few rows.
    pub fn for_few_tokens(self) -> Result<Self, MmditError> {
        if self.tiled {
            return Ok(self);
        }
        Ok(Self { w: kernels::tile_weight(&self.w)?, b: self.b, tiled: true })
    }

    /// Several Linear layers with the same input fused into one (outputs concatenated).
    pub fn fused(parts: &[(&Tensor, &Tensor)]) -> Result<Self, MmditError> {
        let ws: Vec<&Tensor> = parts.iter().map(|p| p.0).collect();
        let bs: Vec<&Tensor> = parts.iter().map(|p| p.1).collect();
        Self::new(&Tensor::cat(&ws, 0)?, &Tensor::cat(&bs, 0)?)
    }

    /// Loads `prefix.weight` and `prefix.bias`.
    pub fn load(t: &HashMap<String, Tensor>, prefix: &str) -> Result<Self, MmditError> {
        Self::new(get(t, &format!("{prefix}.weight"))?, get(t, &format!("{prefix}.bias"))?)
    }

    /// `x W^T + b` over the last dimension of `x`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, MmditError> {
        self.apply(x, false)
    }

    /// `GELU(x W^T + b)` (tanh approximation), fused.
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor, MmditError> {
        self.apply(x, true)
    }

    fn apply(&self, x: &Tensor, gelu: bool) -> Result<Tensor, MmditError> {
        Ok(match self.tiled {
            true => kernels::linear_tiled(x, &self.w, &self.b, gelu)?,
            false => kernels::linear(x, &self.w, &self.b, gelu)?,
        })
    }
}

/// A tensor by name (the names were checked at load time; a miss is a bug).
pub fn get<'a>(t: &'a HashMap<String, Tensor>, name: &str) -> Result<&'a Tensor, MmditError> {
    t.get(name).ok_or_else(|| MmditError::Candle(format!("tensor `{name}` was not loaded")))
}

/// The names of one stream's parameters (each a prefix of `.weight` / `.bias`).
#[derive(Debug, Clone)]
pub struct StreamNames {
    pub norm1: String,
    pub q: String,
    pub k: String,
    pub v: String,
    /// `None` for a pre-only stream.
    pub out: Option<String>,
    /// Feed-forward `(fc1, fc2)`; `None` for a pre-only stream.
    pub ff: Option<(String, String)>,
}

impl StreamNames {
    /// The naming of `model.safetensors`: `blocks.{b}.{stream}.*`.
    pub fn gam(block: usize, stream: &str, pre_only: bool) -> Self {
        let p = format!("blocks.{block}.{stream}");
        Self {
            norm1: format!("{p}.norm1.linear"),
            q: format!("{p}.attn.to_q"),
            k: format!("{p}.attn.to_k"),
            v: format!("{p}.attn.to_v"),
            out: (!pre_only).then(|| format!("{p}.attn.to_out")),
            ff: (!pre_only).then(|| (format!("{p}.ff.fc1"), format!("{p}.ff.fc2"))),
        }
    }
}

/// One stream's parameters in a block.
#[derive(Debug, Clone)]
pub struct StreamParams {
    /// `None` when the owner computes the modulations itself (the head fuses every
    /// block's `norm1.linear` into one matmul).
    norm1: Option<Linear>,
    qkv: Linear,
    out: Option<Linear>,
    ff: Option<(Linear, Linear)>,
}

impl StreamParams {
    /// Loads the stream's parameters; without `with_norm1` its `norm1.linear` is left to
    /// the caller (see [`JointBlock::forward_modulated`]). With `few_tokens` the
    /// projections are laid out for a stream of few tokens ([`Linear::for_few_tokens`]).
    pub fn load(
        t: &HashMap<String, Tensor>,
        n: &StreamNames,
        with_norm1: bool,
        few_tokens: bool,
    ) -> Result<Self, MmditError> {
        let w = |p: &str| get(t, &format!("{p}.weight"));
        let b = |p: &str| get(t, &format!("{p}.bias"));
        let lay = |l: Linear| if few_tokens { l.for_few_tokens() } else { Ok(l) };
        let qkv = lay(Linear::fused(&[(w(&n.q)?, b(&n.q)?), (w(&n.k)?, b(&n.k)?), (w(&n.v)?, b(&n.v)?)])?)?;
        let out = n.out.as_deref().map(|p| lay(Linear::load(t, p)?)).transpose()?;
        let ff = match &n.ff {
            Some((f1, f2)) => Some((lay(Linear::load(t, f1)?)?, lay(Linear::load(t, f2)?)?)),
            None => None,
        };
        let norm1 = if with_norm1 { Some(Linear::load(t, &n.norm1)?) } else { None };
        Ok(Self { norm1, qkv, out, ff })
    }

    fn pre_only(&self) -> bool {
        self.out.is_none()
    }
}

/// One joint-attention block over `streams.len()` streams.
#[derive(Debug, Clone)]
pub struct JointBlock {
    streams: Vec<StreamParams>,
    heads: usize,
    ln_eps: f32,
}

impl JointBlock {
    pub fn new(streams: Vec<StreamParams>, heads: usize, ln_eps: f64) -> Self {
        Self { streams, heads, ln_eps: ln_eps as f32 }
    }

    /// Every stream's `norm1.linear(SiLU(temb))`, `[B, 6d]` (or `[B, 2d]` when pre-only).
    pub fn modulations(&self, temb: &Tensor) -> Result<Vec<Tensor>, MmditError> {
        let act = candle_nn::ops::silu(temb)?;
        self.streams
            .iter()
            .map(|p| match &p.norm1 {
                Some(l) => l.forward(&act),
                None => Err(MmditError::Candle("the block was loaded without its norm1 layers".into())),
            })
            .collect()
    }

    /// Runs the block: `xs[s]` is `[B, N_s, d]`, `temb` is `[B, d_t]`. A pre-only
    /// stream's output is `None`.
    pub fn forward(&self, xs: &[Tensor], temb: &Tensor) -> Result<Vec<Option<Tensor>>, MmditError> {
        self.forward_modulated(xs, &self.modulations(temb)?)
    }

    /// Runs the block with the modulations computed elsewhere: `mods[s]` is stream `s`'s
    /// `norm1.linear(SiLU(h))`.
    pub fn forward_modulated(&self, xs: &[Tensor], mods_in: &[Tensor]) -> Result<Vec<Option<Tensor>>, MmditError> {
        if xs.len() != self.streams.len() || mods_in.len() != self.streams.len() {
            return Err(MmditError::Input {
                what: "streams",
                message: format!(
                    "{} streams and {} modulations given, the block has {}",
                    xs.len(),
                    mods_in.len(),
                    self.streams.len()
                ),
            });
        }
        // The streams run side by side (rayon): the image stream's products are bound by
        // compute, the few-token streams' by memory, so the two overlap.
        let jobs: Vec<_> = xs.iter().zip(&self.streams).zip(mods_in).collect();
        // Each stream's q|k|v rows, joined along the tokens: attention is joint.
        let qkvs = jobs
            .par_iter()
            .map(|((x, p), emb)| {
                let at = if p.pre_only() { PRE_ONLY_NORM } else { ATTN_NORM };
                p.qkv.forward(&kernels::ln_modulate(x, emb, at, self.ln_eps)?)
            })
            .collect::<Result<Vec<_>, MmditError>>()?;
        let attn = kernels::joint_attention(&Tensor::cat(&qkvs, 1)?, self.heads)?;
        let mut starts = Vec::with_capacity(xs.len());
        let mut start = 0;
        for x in xs {
            starts.push(start);
            start += x.dim(1)?;
        }
        let out = jobs
            .par_iter()
            .zip(&starts)
            .map(|(((x, p), emb), start)| {
                let (Some(to_out), Some((fc1, fc2))) = (&p.out, &p.ff) else {
                    return Ok(None);
                };
                let a = attn.narrow(1, *start, x.dim(1)?)?;
                let x = kernels::gated_residual(x, &to_out.forward(&a)?, emb, FULL_CHUNKS, ATTN_GATE)?;
                let n2 = kernels::ln_modulate(&x, emb, FF_NORM, self.ln_eps)?;
                let f = fc2.forward(&fc1.forward_gelu(&n2)?)?;
                Ok(Some(kernels::gated_residual(&x, &f, emb, FULL_CHUNKS, FF_GATE)?))
            })
            .collect::<Result<Vec<_>, MmditError>>()?;
        Ok(out)
    }
}
