//! The tensor naming of `model.safetensors`: the list of every tensor a config needs,
//! loading with name and shape checks, random initialisation and saving.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::{MmditConfig, MmditError};

/// The four streams of the joint blocks, in the order of the joint sequence.
pub const STREAMS: [&str; 4] = ["image", "detection", "state", "action"];

/// How a random initialisation fills a tensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    /// Linear weight `[out, in]`: N(0, 1 / in).
    Linear,
    /// Bias: N(0, 0.01^2).
    Bias,
    /// Embedding or token: N(0, 0.02^2).
    Embedding,
    /// Norm weight: ones.
    Ones,
    /// Norm bias, and the language projection (zero-initialised in the paper): zeros.
    Zeros,
}

/// One tensor of the file.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    /// The config keys the shape comes from, e.g. `[width, feature_dim]`.
    pub dims: String,
    pub init: Init,
}

struct Specs(Vec<TensorSpec>);

impl Specs {
    fn push(&mut self, name: String, shape: Vec<usize>, dims: &str, init: Init) {
        self.0.push(TensorSpec { name, shape, dims: dims.to_owned(), init });
    }

    /// `name.weight [out, in]` and `name.bias [out]`.
    fn linear(&mut self, name: &str, out: usize, inp: usize, out_dims: &str, in_dims: &str) {
        self.push(format!("{name}.weight"), vec![out, inp], &format!("[{out_dims}, {in_dims}]"), Init::Linear);
        self.push(format!("{name}.bias"), vec![out], &format!("[{out_dims}]"), Init::Bias);
    }
}

/// Every tensor the config needs, in file order.
pub fn expected(c: &MmditConfig) -> Vec<TensorSpec> {
    let d = c.width;
    let mut s = Specs(Vec::new());
    s.linear("image_adapter", d, c.feature_dim, "width", "feature_dim");
    let mut prev = (3, "3".to_owned());
    for (i, w) in c.point_mlp.iter().enumerate() {
        s.linear(&format!("point_encoder.mlp.{i}"), *w, prev.0, &format!("point_mlp[{i}]"), &prev.1);
        prev = (*w, format!("point_mlp[{i}]"));
    }
    s.linear("point_encoder.proj", c.point_feature_dim(), c.pooled_dim(), "512", &format!("10 * {}", prev.1));
    s.linear("det_adapter", c.tokens_per_object * d, c.descriptor_dim(), "tokens_per_object * width", "descriptor");
    s.push("det_null_token".into(), vec![d], "[width]", Init::Embedding);
    s.linear("state_proj", d, c.state_dim(), "width", "16");
    s.push("modality_embed".into(), vec![3, d], "[3, width]", Init::Embedding);
    s.push(
        "cond_pos_embed".into(),
        vec![c.condition_tokens(), d],
        "[grid^2 + tokens_per_object * max_objects + 1, width]",
        Init::Embedding,
    );
    s.push("fusion.norm1.weight".into(), vec![d], "[width]", Init::Ones);
    s.push("fusion.norm1.bias".into(), vec![d], "[width]", Init::Zeros);
    for p in ["to_q", "to_k", "to_v", "to_out"] {
        s.linear(&format!("fusion.attn.{p}"), d, d, "width", "width");
    }
    s.push("fusion.norm2.weight".into(), vec![d], "[width]", Init::Ones);
    s.push("fusion.norm2.bias".into(), vec![d], "[width]", Init::Zeros);
    s.linear("fusion.ff.fc1", c.ff_dim(), d, "mlp_ratio * width", "width");
    s.linear("fusion.ff.fc2", d, c.ff_dim(), "width", "mlp_ratio * width");
    s.linear("action_in", d, c.action_dim, "width", "action_dim");
    s.push("action_pos_embed".into(), vec![c.horizon, d], "[horizon, width]", Init::Embedding);
    s.linear("time_embed.linear_1", c.cond_dim, c.time_freq_dim, "cond_dim", "time_freq_dim");
    s.linear("time_embed.linear_2", c.cond_dim, c.cond_dim, "cond_dim", "cond_dim");
    s.push("lang_proj.weight".into(), vec![c.cond_dim, c.sentence_dim], "[cond_dim, sentence_dim]", Init::Zeros);
    s.push("lang_proj.bias".into(), vec![c.cond_dim], "[cond_dim]", Init::Zeros);
    for b in 0..c.depth {
        for stream in STREAMS {
            let pre_only = is_pre_only(c, b, stream);
            let p = format!("blocks.{b}.{stream}");
            let (n, nd) = if pre_only { (2, "2 * width") } else { (6, "6 * width") };
            s.linear(&format!("{p}.norm1.linear"), n * d, c.cond_dim, nd, "cond_dim");
            for q in ["to_q", "to_k", "to_v"] {
                s.linear(&format!("{p}.attn.{q}"), d, d, "width", "width");
            }
            if !pre_only {
                s.linear(&format!("{p}.attn.to_out"), d, d, "width", "width");
                s.linear(&format!("{p}.ff.fc1"), c.ff_dim(), d, "mlp_ratio * width", "width");
                s.linear(&format!("{p}.ff.fc2"), d, c.ff_dim(), "width", "mlp_ratio * width");
            }
        }
    }
    s.push("final.norm.weight".into(), vec![d], "[width]", Init::Ones);
    s.linear("final.mlp.fc1", c.final_hidden, d, "final_hidden", "width");
    s.linear("final.mlp.fc2", c.action_dim, c.final_hidden, "action_dim", "final_hidden");
    s.0
}

/// Whether `stream` of block `b` is pre-only: the condition streams of the last block.
pub fn is_pre_only(c: &MmditConfig, b: usize, stream: &str) -> bool {
    b + 1 == c.depth && stream != "action"
}

/// Loads `path` and checks it against the config: every expected tensor present with its
/// shape, nothing else. The first problem in file order is the error.
pub fn load(path: &Path, c: &MmditConfig) -> Result<HashMap<String, Tensor>, MmditError> {
    let bytes = std::fs::read(path).map_err(|e| MmditError::Io { path: path.to_path_buf(), message: e.to_string() })?;
    let mut raw = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| MmditError::Weights { path: path.to_path_buf(), message: e.to_string() })?;
    let mut out = HashMap::new();
    for spec in expected(c) {
        let Some(t) = raw.remove(&spec.name) else {
            return Err(MmditError::MissingTensor {
                path: path.to_path_buf(),
                name: spec.name,
                expected: spec.shape,
                dims: spec.dims,
            });
        };
        if t.dims() != spec.shape.as_slice() {
            return Err(MmditError::ShapeMismatch {
                path: path.to_path_buf(),
                name: spec.name,
                expected: spec.shape,
                found: t.dims().to_vec(),
                dims: spec.dims,
            });
        }
        let t = match t.dtype() {
            DType::F32 => t,
            DType::F16 | DType::BF16 | DType::F64 => t.to_dtype(DType::F32)?,
            other => {
                return Err(MmditError::DType {
                    path: path.to_path_buf(),
                    name: spec.name,
                    dtype: format!("{other:?}"),
                })
            }
        };
        out.insert(spec.name, t);
    }
    let mut extra: Vec<_> = raw.into_iter().collect();
    extra.sort_by(|a, b| a.0.cmp(&b.0));
    if let Some((name, t)) = extra.into_iter().next() {
        return Err(MmditError::UnexpectedTensor { path: path.to_path_buf(), name, found: t.dims().to_vec() });
    }
    Ok(out)
}

/// Random weights for a config (deterministic in `seed`), initialised as [`Init`] says.
pub fn random(c: &MmditConfig, seed: u64) -> Result<HashMap<String, Tensor>, MmditError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = HashMap::new();
    for spec in expected(c) {
        let n: usize = spec.shape.iter().product();
        let std = match spec.init {
            Init::Linear => 1.0 / (spec.shape[1] as f32).sqrt(),
            Init::Bias => 0.01,
            Init::Embedding => 0.02,
            Init::Ones | Init::Zeros => 0.0,
        };
        let values: Vec<f32> = match spec.init {
            Init::Ones => vec![1.0; n],
            Init::Zeros => vec![0.0; n],
            _ => {
                let normal = Normal::new(0.0f32, std).map_err(|e| MmditError::Candle(e.to_string()))?;
                (0..n).map(|_| normal.sample(&mut rng)).collect()
            }
        };
        out.insert(spec.name, Tensor::from_vec(values, spec.shape, &Device::Cpu)?);
    }
    Ok(out)
}

/// Writes tensors as safetensors.
pub fn save(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<(), MmditError> {
    candle_core::safetensors::save(tensors, path)
        .map_err(|e| MmditError::Io { path: path.to_path_buf(), message: e.to_string() })
}

/// Number of parameters of a config.
pub fn parameter_count(c: &MmditConfig) -> usize {
    expected(c).iter().map(|s| s.shape.iter().product::<usize>()).sum()
}
