//! The MM-DiT network: adapters, point encoder, fusion, time and language conditioning,
//! the joint blocks and the velocity MLP (layout in the [module docs](super)).

use std::collections::HashMap;

use candle_core::{Device, Tensor, D};

use super::block::{attention, get, JointBlock, Linear, StreamNames, StreamParams};
use super::weights::{is_pre_only, STREAMS};
use super::{flow, MmditConfig, MmditError};
use crate::observation::DescriptorLayout;

/// What one query feeds the network: the observation's tokens and the sentence embedding.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadInputs {
    /// `G^2 * C` pooled features, cell-major.
    pub image_tokens: Vec<f32>,
    /// Per slot: present, descriptor `z_i` (its point-feature slot is overwritten), points.
    pub objects: Vec<(bool, Vec<f32>, Vec<[f32; 3]>)>,
    /// The 16 state-history values.
    pub state: Vec<f32>,
    /// `e_s`, `sentence_dim` values.
    pub sentence: Vec<f32>,
}

/// A LayerNorm with weight and bias.
#[derive(Debug, Clone)]
struct AffineNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f32,
}

impl AffineNorm {
    fn load(t: &HashMap<String, Tensor>, prefix: &str, eps: f64) -> Result<Self, MmditError> {
        Ok(Self {
            weight: get(t, &format!("{prefix}.weight"))?.clone(),
            bias: get(t, &format!("{prefix}.bias"))?.clone(),
            eps: eps as f32,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor, MmditError> {
        Ok(candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps)?)
    }
}

/// The shared condition-fusion layer.
#[derive(Debug, Clone)]
struct Fusion {
    norm1: AffineNorm,
    qkv: Linear,
    out: Linear,
    norm2: AffineNorm,
    fc1: Linear,
    fc2: Linear,
    heads: usize,
}

impl Fusion {
    fn forward(&self, x: &Tensor) -> Result<Tensor, MmditError> {
        let n = self.norm1.forward(x)?;
        let qkv = self.qkv.forward(&n)?;
        let d = qkv.dim(D::Minus1)? / 3;
        let a = attention(
            &qkv.narrow(D::Minus1, 0, d)?.contiguous()?,
            &qkv.narrow(D::Minus1, d, d)?.contiguous()?,
            &qkv.narrow(D::Minus1, 2 * d, d)?.contiguous()?,
            self.heads,
        )?;
        let x = (x + self.out.forward(&a)?)?;
        let f = self.fc2.forward(&self.fc1.forward(&self.norm2.forward(&x)?)?.gelu()?)?;
        Ok((x + f)?)
    }
}

/// The condition sequence of one query, split into its streams, and the language
/// projection: everything that does not change across Euler steps.
#[derive(Debug, Clone)]
pub struct Condition {
    streams: [Tensor; 3],
    lang: Tensor,
}

/// The loaded network.
#[derive(Debug, Clone)]
pub struct MmditModel {
    config: MmditConfig,
    image_adapter: Linear,
    point_mlp: Vec<Linear>,
    point_proj: Linear,
    det_adapter: Linear,
    det_null: Tensor,
    state_proj: Linear,
    modality: Tensor,
    cond_pos: Tensor,
    fusion: Fusion,
    action_in: Linear,
    action_pos: Tensor,
    time1: Linear,
    time2: Linear,
    lang_proj: Linear,
    blocks: Vec<JointBlock>,
    final_norm: Tensor,
    final1: Linear,
    final2: Linear,
    time_freqs: Tensor,
}

impl MmditModel {
    /// Builds the network from checked tensors ([`super::weights::load`] or `random`).
    pub fn new(config: MmditConfig, t: &HashMap<String, Tensor>) -> Result<Self, MmditError> {
        let c = &config;
        let point_mlp = (0..c.point_mlp.len())
            .map(|i| Linear::load(t, &format!("point_encoder.mlp.{i}")))
            .collect::<Result<_, _>>()?;
        let w = |p: &str| get(t, &format!("{p}.weight"));
        let b = |p: &str| get(t, &format!("{p}.bias"));
        let fusion = Fusion {
            norm1: AffineNorm::load(t, "fusion.norm1", c.ln_eps)?,
            qkv: Linear::fused(&[
                (w("fusion.attn.to_q")?, b("fusion.attn.to_q")?),
                (w("fusion.attn.to_k")?, b("fusion.attn.to_k")?),
                (w("fusion.attn.to_v")?, b("fusion.attn.to_v")?),
            ])?,
            out: Linear::load(t, "fusion.attn.to_out")?,
            norm2: AffineNorm::load(t, "fusion.norm2", c.ln_eps)?,
            fc1: Linear::load(t, "fusion.ff.fc1")?,
            fc2: Linear::load(t, "fusion.ff.fc2")?,
            heads: c.heads,
        };
        let mut blocks = Vec::with_capacity(c.depth);
        for bi in 0..c.depth {
            let streams = STREAMS
                .iter()
                .map(|s| StreamParams::load(t, &StreamNames::gam(bi, s, is_pre_only(c, bi, s))))
                .collect::<Result<Vec<_>, _>>()?;
            blocks.push(JointBlock::new(streams, c.width, c.heads, c.ln_eps)?);
        }
        let half = c.time_freq_dim / 2;
        let freqs: Vec<f32> = (0..half).map(|j| (-(10000f64.ln()) * j as f64 / half as f64).exp() as f32).collect();
        Ok(Self {
            image_adapter: Linear::load(t, "image_adapter")?,
            point_mlp,
            point_proj: Linear::load(t, "point_encoder.proj")?,
            det_adapter: Linear::load(t, "det_adapter")?,
            det_null: get(t, "det_null_token")?.clone(),
            state_proj: Linear::load(t, "state_proj")?,
            modality: get(t, "modality_embed")?.clone(),
            cond_pos: get(t, "cond_pos_embed")?.clone(),
            fusion,
            action_in: Linear::load(t, "action_in")?,
            action_pos: get(t, "action_pos_embed")?.clone(),
            time1: Linear::load(t, "time_embed.linear_1")?,
            time2: Linear::load(t, "time_embed.linear_2")?,
            lang_proj: Linear::load(t, "lang_proj")?,
            blocks,
            final_norm: get(t, "final.norm.weight")?.clone(),
            final1: Linear::load(t, "final.mlp.fc1")?,
            final2: Linear::load(t, "final.mlp.fc2")?,
            time_freqs: Tensor::from_vec(freqs, half, &Device::Cpu)?,
            config,
        })
    }

    pub fn config(&self) -> &MmditConfig {
        &self.config
    }

    /// `phi(P)`: the point encoder on one cloud (base frame, metres).
    pub fn encode_points(&self, points: &[[f32; 3]]) -> Result<Tensor, MmditError> {
        let width = self.config.point_mlp.last().copied().unwrap_or(0);
        let mut pooled = vec![0f32; 10 * width];
        if !points.is_empty() {
            let n = points.len() as f32;
            let mut centroid = [0f32; 3];
            for p in points {
                for a in 0..3 {
                    centroid[a] += p[a] / n;
                }
            }
            let rel: Vec<f32> = points.iter().flat_map(|p| (0..3).map(move |a| p[a] - centroid[a])).collect();
            let mut f = Tensor::from_vec(rel.clone(), (points.len(), 3), &Device::Cpu)?;
            for layer in &self.point_mlp {
                f = layer.forward(&f)?.relu()?;
            }
            let f: Vec<Vec<f32>> = f.to_vec2()?;
            // Global max, global mean, then the max in each octant (ReLU features are >= 0,
            // so an empty octant's zeros are the neutral start of its max).
            for (i, row) in f.iter().enumerate() {
                let octant = usize::from(rel[3 * i] >= 0.0)
                    + 2 * usize::from(rel[3 * i + 1] >= 0.0)
                    + 4 * usize::from(rel[3 * i + 2] >= 0.0);
                for (k, v) in row.iter().enumerate() {
                    if i == 0 || *v > pooled[k] {
                        pooled[k] = *v;
                    }
                    pooled[width + k] += v / n;
                    let o = (2 + octant) * width + k;
                    pooled[o] = pooled[o].max(*v);
                }
            }
        }
        self.point_proj
            .forward(&Tensor::from_vec(pooled, (1, 10 * width), &Device::Cpu)?)?
            .squeeze(0)
            .map_err(Into::into)
    }

    fn check_inputs(&self, inputs: &HeadInputs) -> Result<(), MmditError> {
        let c = &self.config;
        let want = |what: &'static str, got: usize, want: usize, unit: &str| {
            if got == want {
                Ok(())
            } else {
                Err(MmditError::Input { what, message: format!("{got} values, the head takes {want} ({unit})") })
            }
        };
        want("image_tokens", inputs.image_tokens.len(), c.image_tokens() * c.feature_dim, "grid^2 * feature_dim")?;
        want("objects", inputs.objects.len(), c.max_objects, "max_objects slots")?;
        for (present, z, _) in &inputs.objects {
            if *present {
                want("descriptor", z.len(), c.descriptor_dim(), "the descriptor length for fourier_freqs")?;
            }
        }
        want("state", inputs.state.len(), c.state_dim(), "q, gripper, previous q, previous gripper")?;
        want("sentence", inputs.sentence.len(), c.sentence_dim, "sentence_dim")?;
        Ok(())
    }

    /// The fused condition sequence and the language projection of one query.
    pub fn condition(&self, inputs: &HeadInputs) -> Result<Condition, MmditError> {
        self.check_inputs(inputs)?;
        let c = &self.config;
        let dev = Device::Cpu;
        let img = Tensor::from_vec(inputs.image_tokens.clone(), (c.image_tokens(), c.feature_dim), &dev)?;
        let img = self.image_adapter.forward(&img)?;
        let layout = DescriptorLayout::new(c.fourier_freqs);
        let mut det = Vec::with_capacity(c.max_objects);
        for (present, z, points) in &inputs.objects {
            if *present {
                let phi: Vec<f32> = self.encode_points(points)?.to_vec1()?;
                let mut z = z.clone();
                z[layout.point_feature..layout.point_feature + phi.len()].copy_from_slice(&phi);
                let z = Tensor::from_vec(z, (1, c.descriptor_dim()), &dev)?;
                det.push(self.det_adapter.forward(&z)?.reshape((c.tokens_per_object, c.width))?);
            } else {
                det.push(self.det_null.unsqueeze(0)?.repeat((c.tokens_per_object, 1))?);
            }
        }
        let det = Tensor::cat(&det, 0)?;
        let state = self.state_proj.forward(&Tensor::from_vec(inputs.state.clone(), (1, c.state_dim()), &dev)?)?;
        let modality =
            |i: usize, n: usize| -> Result<Tensor, MmditError> { Ok(self.modality.narrow(0, i, 1)?.repeat((n, 1))?) };
        let tokens = Tensor::cat(
            &[
                (img + modality(0, c.image_tokens())?)?,
                (det + modality(1, c.detection_tokens())?)?,
                (state + modality(2, 1)?)?,
            ],
            0,
        )?;
        let tokens = (tokens + &self.cond_pos)?.unsqueeze(0)?;
        let fused = self.fusion.forward(&tokens)?;
        let (g2, md) = (c.image_tokens(), c.detection_tokens());
        let streams = [fused.narrow(1, 0, g2)?, fused.narrow(1, g2, md)?, fused.narrow(1, g2 + md, 1)?];
        let sentence = Tensor::from_vec(inputs.sentence.clone(), (1, c.sentence_dim), &dev)?;
        Ok(Condition {
            streams: streams.map(|s| s.contiguous()).try_map_ok()?,
            lang: self.lang_proj.forward(&sentence)?,
        })
    }

    /// `TimeEmbed(tau)`, `[1, cond_dim]`.
    fn time_embed(&self, tau: f64) -> Result<Tensor, MmditError> {
        let args = (&self.time_freqs * (tau * self.config.time_scale))?;
        let sinusoid = Tensor::cat(&[args.cos()?, args.sin()?], 0)?.unsqueeze(0)?;
        let h = candle_nn::ops::silu(&self.time1.forward(&sinusoid)?)?;
        self.time2.forward(&h)
    }

    /// The velocity `v(x, tau | C, e_s)` for a normalized chunk `x` (`H * A` values,
    /// step-major).
    pub fn velocity(&self, cond: &Condition, x: &[f32], tau: f64) -> Result<Vec<f32>, MmditError> {
        let c = &self.config;
        let xt = Tensor::from_vec(x.to_vec(), (1, c.horizon, c.action_dim), &Device::Cpu)?;
        let mut action = self.action_in.forward(&xt)?.broadcast_add(&self.action_pos)?;
        let h = (self.time_embed(tau)? + &cond.lang)?;
        let mut streams: Vec<Tensor> = cond.streams.to_vec();
        streams.push(action.clone());
        for block in &self.blocks {
            let out = block.forward(&streams, &h)?;
            let mut next = Vec::with_capacity(out.len());
            for o in out.into_iter().flatten() {
                next.push(o);
            }
            if let Some(a) = next.last() {
                action = a.clone();
            }
            streams = next;
        }
        let normed = candle_nn::ops::rms_norm(&action.contiguous()?, &self.final_norm, c.rms_eps as f32)?;
        let v = self.final2.forward(&self.final1.forward(&normed)?.gelu()?)?;
        Ok(v.flatten_all()?.to_vec1()?)
    }

    /// The normalized chunk `x_1` from the noise `x_0` (`H * A` values) in `K` Euler steps.
    pub fn sample(&self, inputs: &HeadInputs, noise: Vec<f32>) -> Result<Vec<f32>, MmditError> {
        let c = &self.config;
        if noise.len() != c.horizon * c.action_dim {
            return Err(MmditError::Input {
                what: "noise",
                message: format!(
                    "{} values, the head takes {} (horizon * action_dim)",
                    noise.len(),
                    c.horizon * c.action_dim
                ),
            });
        }
        let cond = self.condition(inputs)?;
        flow::euler(noise, c.euler_steps, |x, tau| self.velocity(&cond, x, tau))
    }

    /// `H * A` standard normal values, deterministic in the config's seed and `stream`.
    pub fn noise(&self, stream: u64) -> Vec<f32> {
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.config.seed);
        rng.set_stream(stream);
        let n = self.config.horizon * self.config.action_dim;
        (0..n).map(|_| rand_distr::StandardNormal.sample(&mut rng)).collect()
    }
}

/// `[Result<T>; 3]` -> `Result<[T; 3]>`.
trait TryMapOk<T> {
    fn try_map_ok(self) -> Result<[T; 3], MmditError>;
}

impl TryMapOk<Tensor> for [candle_core::Result<Tensor>; 3] {
    fn try_map_ok(self) -> Result<[Tensor; 3], MmditError> {
        let [a, b, c] = self;
        Ok([a?, b?, c?])
    }
}
