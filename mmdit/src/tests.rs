//! The candle block against diffusers' `JointTransformerBlock` (fixtures made with torch
//! 2.15 and diffusers 0.43, `mmdit/fixtures/`), loading errors, and the executable chunk.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};

use super::block::{JointBlock, StreamNames, StreamParams};
use super::head::{executable_chunk, ActionStats, HeadFiles, WEIGHTS_FILE};
use super::{weights, MmditConfig, MmditError};
use gam_core::robot::{RobotModel, PANDA_READY_Q};

fn fixture(name: &str) -> HashMap<String, Tensor> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures").join(name);
    candle_core::safetensors::load(&path, &Device::Cpu).unwrap()
}

/// The diffusers names of the two streams of a `JointTransformerBlock`.
fn diffusers_streams(context_pre_only: bool) -> [StreamNames; 2] {
    let x = StreamNames {
        norm1: "block.norm1.linear".into(),
        q: "block.attn.to_q".into(),
        k: "block.attn.to_k".into(),
        v: "block.attn.to_v".into(),
        out: Some("block.attn.to_out.0".into()),
        ff: Some(("block.ff.net.0.proj".into(), "block.ff.net.2".into())),
    };
    let c = StreamNames {
        norm1: "block.norm1_context.linear".into(),
        q: "block.attn.add_q_proj".into(),
        k: "block.attn.add_k_proj".into(),
        v: "block.attn.add_v_proj".into(),
        out: (!context_pre_only).then(|| "block.attn.to_add_out".into()),
        ff: (!context_pre_only).then(|| ("block.ff_context.net.0.proj".into(), "block.ff_context.net.2".into())),
    };
    [x, c]
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

fn run_fixture(name: &str, context_pre_only: bool) -> (f32, Option<f32>) {
    let t = fixture(name);
    // The image-like stream through `gemm`, the context through the few-token kernel.
    let streams = diffusers_streams(context_pre_only)
        .into_iter()
        .zip([false, true])
        .map(|(n, few)| StreamParams::load(&t, &n, true, few).unwrap())
        .collect::<Vec<_>>();
    let block = JointBlock::new(streams.to_vec(), 4, 1e-6);
    let x = t["inputs.hidden_states"].clone();
    let c = t["inputs.encoder_hidden_states"].clone();
    let out = block.forward(&[x, c], &t["inputs.temb"]).unwrap();
    let hidden = max_abs_diff(out[0].as_ref().unwrap(), &t["outputs.hidden_states"]);
    let context = match (&out[1], t.get("outputs.encoder_hidden_states")) {
        (Some(o), Some(want)) => Some(max_abs_diff(o, want)),
        (None, None) => None,
        (got, want) => panic!("context output {:?} vs expected {:?}", got.is_some(), want.is_some()),
    };
    (hidden, context)
}

#[test]
fn the_joint_block_matches_diffusers_sd3_block() {
    let (hidden, context) = run_fixture("joint_block.safetensors", false);
    let context = context.unwrap();
    eprintln!("max abs error against diffusers: hidden {hidden:.2e}, context {context:.2e}");
    assert!(hidden <= 1e-4 && context <= 1e-4, "max abs error: hidden {hidden}, context {context}");
}

#[test]
fn the_last_joint_block_matches_diffusers_with_a_pre_only_context() {
    let (hidden, context) = run_fixture("joint_block_last.safetensors", true);
    assert!(context.is_none(), "a pre-only stream has no output");
    eprintln!("max abs error against diffusers (last block): hidden {hidden:.2e}");
    assert!(hidden <= 1e-4, "max abs error: hidden {hidden}");
}

/// A broken block (the gate and the scale swapped) must not pass: the fixture tells.
#[test]
fn the_fixture_tells_a_wrong_chunk_order() {
    let mut t = fixture("joint_block.safetensors");
    let w = t["block.norm1.linear.weight"].chunk(6, 0).unwrap();
    let b = t["block.norm1.linear.bias"].chunk(6, 0).unwrap();
    let order = [0, 2, 1, 3, 4, 5];
    t.insert("block.norm1.linear.weight".into(), Tensor::cat(&order.map(|i| &w[i]), 0).unwrap());
    t.insert("block.norm1.linear.bias".into(), Tensor::cat(&order.map(|i| &b[i]), 0).unwrap());
    let streams = diffusers_streams(false).map(|n| StreamParams::load(&t, &n, true, false).unwrap());
    let block = JointBlock::new(streams.to_vec(), 4, 1e-6);
    let out = block
        .forward(&[t["inputs.hidden_states"].clone(), t["inputs.encoder_hidden_states"].clone()], &t["inputs.temb"])
        .unwrap();
    assert!(max_abs_diff(out[0].as_ref().unwrap(), &t["outputs.hidden_states"]) > 0.1);
}

#[test]
fn loading_names_the_missing_tensor_the_wrong_shape_and_a_disagreeing_config() {
    let dir = tempfile::tempdir().unwrap();
    let c = MmditConfig::tiny();
    HeadFiles::write_random(dir.path(), &c, 1).unwrap();
    HeadFiles::load(dir.path()).unwrap();
    let path = dir.path().join(WEIGHTS_FILE);
    let good = weights::random(&c, 1).unwrap();

    let mut missing = good.clone();
    missing.remove("blocks.1.action.attn.to_v.weight");
    weights::save(&missing, &path).unwrap();
    let e = HeadFiles::load(dir.path()).unwrap_err();
    assert!(matches!(&e, MmditError::MissingTensor { name, .. } if name == "blocks.1.action.attn.to_v.weight"), "{e}");
    assert!(e.to_string().contains("[16, 16]"), "{e}");

    let mut wrong = good.clone();
    wrong.insert(
        "det_adapter.weight".into(),
        Tensor::zeros((8 * 16, 100), candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    weights::save(&wrong, &path).unwrap();
    let e = HeadFiles::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("`det_adapter.weight` has shape [128, 100], the config expects [128, 576]"), "{e}");

    let mut extra = good.clone();
    extra.insert(
        "blocks.7.action.attn.to_q.weight".into(),
        Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    weights::save(&extra, &path).unwrap();
    let e = HeadFiles::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("`blocks.7.action.attn.to_q.weight`") && e.contains("not part of"), "{e}");

    // The weights of width 16 under a config that says 32.
    weights::save(&good, &path).unwrap();
    let wider = MmditConfig { width: 32, cond_dim: 32, final_hidden: 32, ..c };
    std::fs::write(dir.path().join("config.json"), serde_json::to_string(&wider).unwrap()).unwrap();
    let e = HeadFiles::load(dir.path()).unwrap_err().to_string();
    assert!(
        e.contains("`image_adapter.weight` has shape [16, 4], the config expects [32, 4] ([width, feature_dim])"),
        "{e}"
    );
    assert!(e.contains("model.safetensors"), "{e}");
}

#[test]
fn loading_refuses_sidecars_of_the_wrong_size() {
    let dir = tempfile::tempdir().unwrap();
    HeadFiles::write_random(dir.path(), &MmditConfig::tiny(), 2).unwrap();
    std::fs::write(dir.path().join("stats.json"), r#"{"action_mean": [0, 0], "action_std": [1, 1]}"#).unwrap();
    let e = HeadFiles::load(dir.path()).unwrap_err().to_string();
    assert!(e.contains("stats.json") && e.contains("`action_mean` has 2 values"), "{e}");
}

#[test]
fn the_chunk_is_clamped_into_the_limits_step_by_step() {
    let robot = RobotModel::panda().unwrap();
    let stats = ActionStats::around_ready();
    // A normalized value of 1000 std is far outside joint 0's range and a huge step.
    let mut x = vec![0f32; 2 * 8];
    x[0] = 1000.0;
    x[8] = 1000.0;
    x[7] = -1000.0;
    let (t, clamped) = executable_chunk(&x, &stats, &robot, &PANDA_READY_Q, 0.1);
    let l = &robot.limits()[0];
    let step = l.velocity_rad_s * 0.1 * (1.0 - 1e-3);
    assert!((t[0].q_rad[0] - step).abs() < 1e-9 && (t[1].q_rad[0] - 2.0 * step).abs() < 1e-9);
    assert_eq!(t[0].gripper_width_m, 0.0);
    assert_eq!((clamped.position, clamped.velocity, clamped.gripper), (2, 2, 1));
}
