//! The MM-DiT network: adapters, point encoder, fusion, time and language conditioning,
//! the joint blocks and the velocity MLP (layout in the [module docs](super)).

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use super::block::{get, JointBlock, Linear, StreamNames, StreamParams};
use super::kernels;
use super::weights::{is_pre_only, STREAMS};
use super::{flow, MmditConfig, MmditError};
use gam_core::layout::DescriptorLayout;

/// A stream of fewer tokens than this (in the paper's config: detection 16, state 1,
/// action 16; the image stream has 256) runs its projections through the few-token
/// kernel ([`kernels::linear_tiled`]) instead of `gemm`.
const FEW_TOKENS: usize = 64;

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
        let a = kernels::joint_attention(&self.qkv.forward(&n)?, self.heads)?;
        let x = (x + self.out.forward(&a)?)?;
        let f = self.fc2.forward(&self.fc1.forward_gelu(&self.norm2.forward(&x)?)?)?;
        Ok((x + f)?)
    }
}

/// The condition sequence of one query, split into its streams: what does not change
/// across Euler steps.
#[derive(Debug, Clone)]
pub struct Condition {
    streams: [Tensor; 3],
}

/// Every block's adaLN modulations at every Euler step for one sentence embedding:
/// `norm1.linear(SiLU(h_k))` with `h_k = TimeEmbed(k / K) + lang_proj(e_s)`. They depend
/// on the sentence and the step only, so a goal (one operation) computes them once; all
/// `K x depth x 4` of them come from one matmul that reads the modulation weights once.
#[derive(Debug, Clone)]
pub struct Modulations {
    sentence: Vec<f32>,
    /// `[step][block][stream]`, each `[1, 6d]` or `[1, 2d]`.
    per_step: Vec<Vec<Vec<Tensor>>>,
}

impl Modulations {
    /// The sentence embedding they were computed for.
    pub fn sentence(&self) -> &[f32] {
        &self.sentence
    }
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
    /// Every block's and stream's `norm1.linear`, fused in block then stream order.
    modulation: Linear,
    /// `[block][stream]`: (offset, width) of its modulations in `modulation`'s output.
    modulation_layout: Vec<Vec<(usize, usize)>>,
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
        let mut norm1 = Vec::new();
        let mut modulation_layout = Vec::with_capacity(c.depth);
        let mut offset = 0;
        let stream_tokens = [c.image_tokens(), c.detection_tokens(), 1, c.horizon];
        for bi in 0..c.depth {
            let mut streams = Vec::with_capacity(STREAMS.len());
            let mut layout = Vec::with_capacity(STREAMS.len());
            for (s, tokens) in STREAMS.into_iter().zip(stream_tokens) {
                let names = StreamNames::gam(bi, s, is_pre_only(c, bi, s));
                let (w, b) = (get(t, &format!("{}.weight", names.norm1))?, get(t, &format!("{}.bias", names.norm1))?);
                let width = b.dims1()?;
                layout.push((offset, width));
                offset += width;
                norm1.push((w, b));
                streams.push(StreamParams::load(t, &names, false, tokens < FEW_TOKENS)?);
            }
            modulation_layout.push(layout);
            blocks.push(JointBlock::new(streams, c.heads, c.ln_eps));
        }
        let modulation = Linear::fused(&norm1)?;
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
            modulation,
            modulation_layout,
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

    /// The fused condition sequence of one query.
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
        let streams = [
            fused.narrow(1, 0, g2)?.contiguous()?,
            fused.narrow(1, g2, md)?.contiguous()?,
            fused.narrow(1, g2 + md, 1)?.contiguous()?,
        ];
        Ok(Condition { streams })
    }

    /// The modulations of every block at every Euler step for a sentence embedding.
    pub fn modulations(&self, sentence: &[f32]) -> Result<Modulations, MmditError> {
        let c = &self.config;
        if sentence.len() != c.sentence_dim {
            return Err(MmditError::Input {
                what: "sentence",
                message: format!("{} values, the head takes {} (sentence_dim)", sentence.len(), c.sentence_dim),
            });
        }
        let lang = self.lang_proj.forward(&Tensor::from_vec(sentence.to_vec(), (1, c.sentence_dim), &Device::Cpu)?)?;
        let steps = c.euler_steps;
        let taus: Vec<f64> = (0..steps).map(|k| k as f64 * (1.0 / steps as f64)).collect();
        let h = self.time_embed(&taus)?.broadcast_add(&lang)?;
        let all = self.modulation.forward(&candle_nn::ops::silu(&h)?)?;
        let mut per_step = Vec::with_capacity(steps);
        for k in 0..steps {
            let row = all.narrow(0, k, 1)?;
            let blocks = self
                .modulation_layout
                .iter()
                .map(|streams| {
                    streams
                        .iter()
                        .map(|(o, w)| row.narrow(1, *o, *w)?.contiguous())
                        .collect::<candle_core::Result<Vec<_>>>()
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            per_step.push(blocks);
        }
        Ok(Modulations { sentence: sentence.to_vec(), per_step })
    }

    /// `TimeEmbed(tau)` for each `tau`, `[taus, cond_dim]`.
    fn time_embed(&self, taus: &[f64]) -> Result<Tensor, MmditError> {
        let rows = taus
            .iter()
            .map(|tau| {
                let args = (&self.time_freqs * (tau * self.config.time_scale))?;
                Tensor::cat(&[args.cos()?, args.sin()?], 0)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let sinusoid = Tensor::stack(&rows, 0)?;
        let h = candle_nn::ops::silu(&self.time1.forward(&sinusoid)?)?;
        self.time2.forward(&h)
    }

    /// The velocity `v(x, tau_k | C, e_s)` at Euler step `k` for a normalized chunk `x`
    /// (`H * A` values, step-major).
    pub fn velocity(&self, cond: &Condition, mods: &Modulations, k: usize, x: &[f32]) -> Result<Vec<f32>, MmditError> {
        let c = &self.config;
        let step_mods = mods.per_step.get(k).ok_or_else(|| MmditError::Input {
            what: "euler step",
            message: format!("step {k} of {} steps", mods.per_step.len()),
        })?;
        let xt = Tensor::from_vec(x.to_vec(), (1, c.horizon, c.action_dim), &Device::Cpu)?;
        let mut action = self.action_in.forward(&xt)?.broadcast_add(&self.action_pos)?;
        let mut streams: Vec<Tensor> = cond.streams.to_vec();
        streams.push(action.clone());
        for (block, m) in self.blocks.iter().zip(step_mods) {
            let out = block.forward_modulated(&streams, m)?;
            // Pre-only streams (the last block's condition) give no output.
            streams = out.into_iter().flatten().collect();
            if let Some(a) = streams.last() {
                action = a.clone();
            }
        }
        let normed = candle_nn::ops::rms_norm(&action.contiguous()?, &self.final_norm, c.rms_eps as f32)?;
        let v = self.final2.forward(&self.final1.forward_gelu(&normed)?)?;
        Ok(v.flatten_all()?.to_vec1()?)
    }

    /// The normalized chunk `x_1` from the noise `x_0` (`H * A` values) in `K` Euler steps.
    pub fn sample(&self, inputs: &HeadInputs, noise: Vec<f32>) -> Result<Vec<f32>, MmditError> {
        let mods = self.modulations(&inputs.sentence)?;
        self.sample_with(inputs, noise, &mods)
    }

    /// [`Self::sample`] with modulations computed before for the same sentence.
    pub fn sample_with(
        &self,
        inputs: &HeadInputs,
        noise: Vec<f32>,
        mods: &Modulations,
    ) -> Result<Vec<f32>, MmditError> {
        let c = &self.config;
        if mods.sentence != inputs.sentence || mods.per_step.len() != c.euler_steps {
            return Err(MmditError::Input {
                what: "modulations",
                message: "they were computed for another sentence embedding".into(),
            });
        }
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
        flow::euler(noise, c.euler_steps, |x, k, _| self.velocity(&cond, mods, k, x))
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
