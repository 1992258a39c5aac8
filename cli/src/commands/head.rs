//! `gam head init` (a head directory with random weights) and `gam bench head` (the
//! MM-DiT head's time per chunk in candle, and in PyTorch on the same machine).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use gam_mmdit::{weights, HeadFiles, HeadInputs, MmditConfig, MmditModel};
use rand::{Rng, SeedableRng};

/// A named configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// The paper's sizes: 12 blocks of width 576 (for a GPU, or benchmarks).
    Paper,
    /// 2 blocks of width 64 on the sim's 4 feature channels: runs in the sim on a CPU.
    Reduced,
}

impl Preset {
    fn config(self) -> MmditConfig {
        match self {
            Preset::Paper => MmditConfig::paper(),
            Preset::Reduced => MmditConfig::reduced(),
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct InitArgs {
    /// The directory to write config.json, model.safetensors, stats.json and
    /// embeddings.json into.
    pub dir: PathBuf,
    /// Which sizes.
    #[arg(long, value_enum, default_value = "reduced")]
    pub preset: Preset,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Overwrite a directory that already holds a head.
    #[arg(long)]
    pub force: bool,
}

/// Writes a head directory with random weights.
#[allow(clippy::print_stdout)]
pub fn init(args: InitArgs) -> Result<()> {
    let config_path = args.dir.join(gam_mmdit::head::CONFIG_FILE);
    anyhow::ensure!(
        args.force || !config_path.exists(),
        "{} already exists; pass --force to overwrite the head in {}",
        config_path.display(),
        args.dir.display()
    );
    let config = args.preset.config();
    HeadFiles::write_random(&args.dir, &config, args.seed)?;
    // Read back as `--head mmdit=DIR` will.
    HeadFiles::load(&args.dir).context("reading the written head back")?;
    let bytes = std::fs::metadata(args.dir.join(gam_mmdit::head::WEIGHTS_FILE)).map(|m| m.len()).unwrap_or(0);
    println!(
        "wrote {}: {:?} config ({} blocks, width {}), {:.2} M parameters, {:.1} MB of weights, random (seed {}); serve it with --head mmdit={}",
        args.dir.display(),
        args.preset,
        config.depth,
        config.width,
        weights::parameter_count(&config) as f64 / 1e6,
        bytes as f64 / 1e6,
        args.seed,
        args.dir.display()
    );
    Ok(())
}

#[derive(Debug, clap::Args)]
pub struct BenchHeadArgs {
    /// Chunks timed per config, after one warm-up chunk.
    #[arg(long, default_value_t = 3)]
    pub runs: usize,
    /// Only the reduced config (the paper config takes seconds per chunk on a CPU).
    #[arg(long)]
    pub reduced_only: bool,
    /// The Python that has torch and safetensors ($GAM_TORCH_PYTHON, else `python3`).
    #[arg(long)]
    pub python: Option<String>,
    /// Skip the PyTorch comparison.
    #[arg(long)]
    pub no_torch: bool,
}

/// Inputs of the size a config takes: about half the cells kept, two objects of `P`
/// points, the ready pose.
fn bench_inputs(c: &MmditConfig, seed: u64) -> HeadInputs {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let g2 = c.image_tokens();
    let mut image_tokens = vec![0f32; g2 * c.feature_dim];
    for cell in 0..g2 {
        if rng.gen_bool(0.5) {
            for v in &mut image_tokens[cell * c.feature_dim..(cell + 1) * c.feature_dim] {
                *v = rng.gen_range(-1.0..1.0);
            }
        }
    }
    let objects = (0..c.max_objects)
        .map(|_| {
            let z: Vec<f32> = (0..c.descriptor_dim()).map(|_| rng.gen_range(-1.0..1.0)).collect();
            let centre = [rng.gen_range(0.3..0.6), rng.gen_range(-0.2..0.2), 0.03];
            let points: Vec<[f32; 3]> =
                (0..c.points_per_object).map(|_| [0, 1, 2].map(|a| centre[a] + rng.gen_range(-0.03..0.03))).collect();
            (true, z, points)
        })
        .collect();
    let mut state: Vec<f32> = gam_core::robot::PANDA_READY_Q.iter().map(|q| *q as f32).collect();
    state.push(0.04);
    state.extend_from_within(..);
    let sentence = (0..c.sentence_dim).map(|_| rng.gen_range(-0.1..0.1)).collect();
    HeadInputs { image_tokens, objects, state, sentence }
}

/// Writes the inputs as the PyTorch reference reads them.
fn write_torch_inputs(c: &MmditConfig, inputs: &HeadInputs, noise: &[f32], path: &Path) -> Result<()> {
    let dev = Device::Cpu;
    let n = c.max_objects;
    let mut t: HashMap<String, Tensor> = HashMap::new();
    t.insert(
        "image_tokens".into(),
        Tensor::from_vec(inputs.image_tokens.clone(), (c.image_tokens(), c.feature_dim), &dev)?,
    );
    let mut desc = Vec::new();
    let mut present = Vec::new();
    let mut points = Vec::new();
    let mut counts = Vec::new();
    for (p, z, pts) in &inputs.objects {
        desc.extend_from_slice(z);
        present.push(if *p { 1f32 } else { 0.0 });
        counts.push(pts.len() as f32);
        for i in 0..c.points_per_object {
            points.extend_from_slice(&pts.get(i).copied().unwrap_or([0.0; 3]));
        }
    }
    t.insert("descriptors".into(), Tensor::from_vec(desc, (n, c.descriptor_dim()), &dev)?);
    t.insert("present".into(), Tensor::from_vec(present, n, &dev)?);
    t.insert("points".into(), Tensor::from_vec(points, (n, c.points_per_object, 3), &dev)?);
    t.insert("point_counts".into(), Tensor::from_vec(counts, n, &dev)?);
    t.insert("state".into(), Tensor::from_vec(inputs.state.clone(), inputs.state.len(), &dev)?);
    t.insert("sentence".into(), Tensor::from_vec(inputs.sentence.clone(), c.sentence_dim, &dev)?);
    t.insert("noise".into(), Tensor::from_vec(noise.to_vec(), (c.horizon, c.action_dim), &dev)?);
    candle_core::safetensors::save(&t, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// This CPU's f32 peak, GFLOP/s, and how it was estimated.
fn cpu_peak() -> (f64, String) {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mhz = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("cpu MHz"))
                .and_then(|l| l.split(':').nth(1))
                .and_then(|v| v.trim().parse::<f64>().ok())
        })
        .unwrap_or(0.0);
    #[cfg(target_arch = "x86_64")]
    let (lanes, isa) = if std::arch::is_x86_feature_detected!("avx512f") {
        (16.0, "AVX-512")
    } else if std::arch::is_x86_feature_detected!("fma") {
        (8.0, "AVX2 FMA")
    } else {
        (4.0, "SSE")
    };
    #[cfg(not(target_arch = "x86_64"))]
    let (lanes, isa) = (4.0, "128-bit SIMD");
    // Two FMA units per core (server cores since Skylake-SP); 2 FLOP per lane per FMA.
    let per_cycle = lanes * 2.0 * 2.0;
    let peak = cores as f64 * mhz / 1000.0 * per_cycle;
    (peak, format!("{cores} cores x {:.2} GHz x {per_cycle} FLOP/cycle ({isa}, 2 FMA units assumed)", mhz / 1000.0))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Finds a Python with torch and safetensors; `None` (with the reason) when there is none.
fn torch_python(args: &BenchHeadArgs) -> std::result::Result<String, String> {
    let python =
        args.python.clone().or_else(|| std::env::var("GAM_TORCH_PYTHON").ok()).unwrap_or_else(|| "python3".into());
    match std::process::Command::new(&python)
        .args(["-c", "import torch, safetensors, numpy; print(torch.__version__)"])
        .output()
    {
        Ok(o) if o.status.success() => Ok(python),
        Ok(_) => Err(format!("`{python}` has no torch, safetensors and numpy (set GAM_TORCH_PYTHON or --python)")),
        Err(e) => Err(format!("`{python}` does not run: {e}")),
    }
}

#[derive(Debug, serde::Deserialize)]
struct TorchTiming {
    ms_per_chunk: f64,
    threads: usize,
    torch: String,
}

/// `gam bench head`: ms per chunk for the paper and the reduced config in candle, and the
/// same architecture, weights and inputs in PyTorch when torch is installed.
#[allow(clippy::print_stdout)]
pub fn bench(args: BenchHeadArgs) -> Result<()> {
    let root = std::env::temp_dir().join(format!("gam-bench-head-{}", std::process::id()));
    let result = bench_in(&args, &root);
    let _ = std::fs::remove_dir_all(&root);
    result
}

#[allow(clippy::print_stdout)]
fn bench_in(args: &BenchHeadArgs, root: &Path) -> Result<()> {
    let runs = args.runs.max(1);
    let (peak, peak_how) = cpu_peak();
    let torch = if args.no_torch { Err("--no-torch".to_owned()) } else { torch_python(args) };
    let script = root.join("torch_head.py");
    std::fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
    std::fs::write(&script, gam_mmdit::TORCH_REFERENCE).with_context(|| format!("writing {}", script.display()))?;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("f32 peak of this CPU: {peak:.0} GFLOP/s ({peak_how}); candle on {threads} threads");
    let presets: &[Preset] = if args.reduced_only { &[Preset::Reduced] } else { &[Preset::Paper, Preset::Reduced] };
    for preset in presets {
        let config = preset.config();
        let dir = root.join(format!("{preset:?}").to_lowercase());
        HeadFiles::write_random(&dir, &config, 7)?;
        let t0 = Instant::now();
        let files = HeadFiles::load(&dir)?;
        let load_ms = t0.elapsed().as_secs_f64() * 1e3;
        let model: &MmditModel = &files.model;
        let inputs = bench_inputs(&config, 11);
        let noise = model.noise(0);
        let chunk = model.sample(&inputs, noise.clone())?;
        let mut first_ms = Vec::new();
        let mut chunk_ms = Vec::new();
        let mut cond_ms = Vec::new();
        for _ in 0..runs {
            // A goal's first query also computes its operation's modulations.
            let t = Instant::now();
            let mods = model.modulations(&inputs.sentence)?;
            model.sample_with(&inputs, noise.clone(), &mods)?;
            first_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            model.sample_with(&inputs, noise.clone(), &mods)?;
            chunk_ms.push(t.elapsed().as_secs_f64() * 1e3);
            let t = Instant::now();
            model.condition(&inputs)?;
            cond_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let first = median(first_ms);
        let ms = median(chunk_ms);
        let cond = median(cond_ms);
        let flops = config.flops();
        let gflops = flops.per_chunk / (ms * 1e-3) / 1e9;
        println!(
            "head {preset:?}: {} blocks, width {}, {} heads, {} + {} tokens, K = {}, {:.2} M parameters (load {load_ms:.0} ms)",
            config.depth,
            config.width,
            config.heads,
            config.condition_tokens(),
            config.horizon,
            config.euler_steps,
            weights::parameter_count(&config) as f64 / 1e6
        );
        println!(
            "  candle: {ms:.1} ms per chunk (median of {runs}; condition {cond:.1} ms, {:.1} ms per Euler step; a goal's first chunk {first:.1} ms with its modulations); {:.2} GFLOP per chunk -> {gflops:.1} GFLOP/s = {:.0}% of peak",
            (ms - cond) / config.euler_steps as f64,
            flops.per_chunk / 1e9,
            100.0 * gflops / peak.max(1e-9)
        );
        match &torch {
            Ok(python) => {
                let input_path = dir.join("inputs.safetensors");
                let out_path = dir.join("torch_out.safetensors");
                write_torch_inputs(&config, &inputs, &noise, &input_path)?;
                let out = std::process::Command::new(python)
                    .arg(&script)
                    .arg("--dir")
                    .arg(&dir)
                    .arg("--inputs")
                    .arg(&input_path)
                    .arg("--out")
                    .arg(&out_path)
                    .args(["--bench", &runs.to_string(), "--threads", &threads.to_string()])
                    .output()
                    .with_context(|| format!("running {python} {}", script.display()))?;
                anyhow::ensure!(
                    out.status.success(),
                    "the PyTorch reference failed ({}): {}",
                    out.status,
                    String::from_utf8_lossy(&out.stderr).trim()
                );
                let stdout = String::from_utf8_lossy(&out.stdout);
                let line = stdout.lines().rev().find(|l| l.trim_start().starts_with('{')).unwrap_or_default();
                let timing: TorchTiming = serde_json::from_str(line)
                    .with_context(|| format!("reading the PyTorch reference's timing from {stdout:?}"))?;
                let theirs = candle_core::safetensors::load(&out_path, &Device::Cpu)?;
                let diff = match theirs.get("actions_normalized") {
                    Some(t) => {
                        let v: Vec<f32> = t.flatten_all()?.to_vec1()?;
                        v.iter().zip(&chunk).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max)
                    }
                    None => f32::NAN,
                };
                println!(
                    "  torch {} ({} threads, same weights and inputs): {:.1} ms per chunk; candle / torch = {:.2} (target <= 1.0); max |candle - torch| over the chunk = {diff:.2e}",
                    timing.torch,
                    timing.threads,
                    timing.ms_per_chunk,
                    ms / timing.ms_per_chunk.max(1e-9)
                );
            }
            Err(why) => println!("  torch: not compared: {why}"),
        }
    }
    Ok(())
}
