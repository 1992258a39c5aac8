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

use candle_core::{Device, Tensor, D};

use super::MmditError;

/// A Linear layer; the weight is kept transposed (`[in, out]`, contiguous) for matmul.
#[derive(Debug, Clone)]
pub struct Linear {
    w_t: Tensor,
    b: Tensor,
}

impl Linear {
    /// From PyTorch's `[out, in]` weight and `[out]` bias.
    pub fn new(weight: &Tensor, bias: &Tensor) -> Result<Self, MmditError> {
        Ok(Self { w_t: weight.t()?.contiguous()?, b: bias.clone() })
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

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.b.dims1().unwrap_or(0)
    }

    /// `x W^T + b` over the last dimension of `x`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor, MmditError> {
        let dims = x.dims().to_vec();
        let inner = dims.last().copied().unwrap_or(0);
        let rows = x.elem_count() / inner.max(1);
        let y = x.reshape((rows, inner))?.matmul(&self.w_t)?.broadcast_add(&self.b)?;
        let mut out_dims = dims;
        if let Some(last) = out_dims.last_mut() {
            *last = self.out_dim();
        }
        Ok(y.reshape(out_dims)?)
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
    /// the caller (see [`JointBlock::forward_modulated`]).
    pub fn load(t: &HashMap<String, Tensor>, n: &StreamNames, with_norm1: bool) -> Result<Self, MmditError> {
        let w = |p: &str| get(t, &format!("{p}.weight"));
        let b = |p: &str| get(t, &format!("{p}.bias"));
        let qkv = Linear::fused(&[(w(&n.q)?, b(&n.q)?), (w(&n.k)?, b(&n.k)?), (w(&n.v)?, b(&n.v)?)])?;
        let out = n.out.as_deref().map(|p| Linear::load(t, p)).transpose()?;
        let ff = match &n.ff {
            Some((f1, f2)) => Some((Linear::load(t, f1)?, Linear::load(t, f2)?)),
            None => None,
        };
        let norm1 = if with_norm1 { Some(Linear::load(t, &n.norm1)?) } else { None };
        Ok(Self { norm1, qkv, out, ff })
    }

    fn pre_only(&self) -> bool {
        self.out.is_none()
    }
}

/// `LN(x)` without affine parameters, over the last dimension.
#[derive(Debug, Clone)]
pub struct PlainLayerNorm {
    ones: Tensor,
    zeros: Tensor,
    eps: f32,
}

impl PlainLayerNorm {
    pub fn new(width: usize, eps: f64) -> Result<Self, MmditError> {
        Ok(Self {
            ones: Tensor::ones(width, candle_core::DType::F32, &Device::Cpu)?,
            zeros: Tensor::zeros(width, candle_core::DType::F32, &Device::Cpu)?,
            eps: eps as f32,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor, MmditError> {
        Ok(candle_nn::ops::layer_norm(&x.contiguous()?, &self.ones, &self.zeros, self.eps)?)
    }
}

/// `x (1 + scale) + shift` with per-batch `scale`, `shift` of shape `[B, d]`.
fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor, MmditError> {
    Ok(x.broadcast_mul(&(scale.unsqueeze(1)? + 1.0)?)?.broadcast_add(&shift.unsqueeze(1)?)?)
}

/// Multi-head attention of `q, k, v` (`[B, N, d]`): `softmax(q k^T / sqrt(d / heads)) v`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> Result<Tensor, MmditError> {
    let (b, n, d) = q.dims3()?;
    let hd = d / heads;
    let split =
        |t: &Tensor| -> Result<Tensor, MmditError> { Ok(t.reshape((b, n, heads, hd))?.transpose(1, 2)?.contiguous()?) };
    let q = (split(q)? * (1.0 / (hd as f64).sqrt()))?;
    let k = split(k)?;
    let v = split(v)?;
    let scores = q.matmul(&k.t()?)?;
    let p = candle_nn::ops::softmax_last_dim(&scores)?;
    Ok(p.matmul(&v)?.transpose(1, 2)?.contiguous()?.reshape((b, n, d))?)
}

/// One joint-attention block over `streams.len()` streams.
#[derive(Debug, Clone)]
pub struct JointBlock {
    streams: Vec<StreamParams>,
    heads: usize,
    ln: PlainLayerNorm,
}

impl JointBlock {
    pub fn new(streams: Vec<StreamParams>, width: usize, heads: usize, ln_eps: f64) -> Result<Self, MmditError> {
        Ok(Self { streams, heads, ln: PlainLayerNorm::new(width, ln_eps)? })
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
        let mut mods = Vec::with_capacity(xs.len());
        let (mut qs, mut ks, mut vs, mut lens) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for ((x, p), emb) in xs.iter().zip(&self.streams).zip(mods_in) {
            let normed = self.ln.forward(x)?;
            let (n, chunks) = if p.pre_only() {
                let c = emb.chunk(2, D::Minus1)?;
                (modulate(&normed, &c[1], &c[0])?, c)
            } else {
                let c = emb.chunk(6, D::Minus1)?;
                (modulate(&normed, &c[0], &c[1])?, c)
            };
            let qkv = p.qkv.forward(&n)?;
            let d = qkv.dim(D::Minus1)? / 3;
            qs.push(qkv.narrow(D::Minus1, 0, d)?);
            ks.push(qkv.narrow(D::Minus1, d, d)?);
            vs.push(qkv.narrow(D::Minus1, 2 * d, d)?);
            lens.push(x.dim(1)?);
            mods.push(chunks);
        }
        let q = Tensor::cat(&qs, 1)?;
        let k = Tensor::cat(&ks, 1)?;
        let v = Tensor::cat(&vs, 1)?;
        let attn = attention(&q, &k, &v, self.heads)?;
        let mut out = Vec::with_capacity(xs.len());
        let mut start = 0;
        for (((x, p), m), len) in xs.iter().zip(&self.streams).zip(&mods).zip(&lens) {
            let a = attn.narrow(1, start, *len)?;
            start += len;
            let (Some(to_out), Some((fc1, fc2))) = (&p.out, &p.ff) else {
                out.push(None);
                continue;
            };
            let x = (x + to_out.forward(&a)?.broadcast_mul(&m[2].unsqueeze(1)?)?)?;
            let n2 = modulate(&self.ln.forward(&x)?, &m[3], &m[4])?;
            let f = fc2.forward(&fc1.forward(&n2)?.gelu()?)?;
            out.push(Some((x + f.broadcast_mul(&m[5].unsqueeze(1)?)?)?));
        }
        Ok(out)
    }
}
