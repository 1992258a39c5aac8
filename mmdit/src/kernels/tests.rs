use super::*;
use candle_core::{Device, D};

fn rand(shape: &[usize], seed: u64) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.gen_range(-2.0..2.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
}

#[test]
fn exp_fast_is_within_a_few_ulps_of_libm_over_its_range() {
    let mut worst = 0f32;
    for i in -87_000..88_000 {
        let x = i as f32 * 1e-3 + 0.000_37;
        let want = x.exp();
        worst = worst.max(((exp_fast(x) - want) / want).abs());
    }
    assert!(worst < 5e-7, "relative error {worst}");
    // Clamped, not inf or zero.
    assert!(exp_fast(200.0).is_finite() && exp_fast(-200.0) > 0.0);
}

#[test]
fn gelu_matches_the_tanh_formula() {
    let x = rand(&[4099], 1);
    let mut got: Vec<f32> = (&x * 4.0).unwrap().to_vec1().unwrap();
    let xs = got.clone();
    gelu_in_place(&mut got);
    for (x, g) in xs.iter().zip(&got) {
        let want = 0.5 * x * (1.0 + ((2.0 / std::f32::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh());
        assert!((g - want).abs() <= 2e-6 * (1.0 + x.abs()), "gelu({x}) = {g}, want {want}");
    }
}

/// The portable code (what a CPU without AVX2 runs) agrees with what this CPU runs.
#[test]
fn the_portable_bodies_agree_with_the_dispatched_ones() {
    let xs: Vec<f32> = rand(&[1000], 13).to_vec1().unwrap();
    let (mut a, mut b) = (xs.clone(), xs.clone());
    gelu_in_place(&mut a);
    gelu_body(&mut b);
    assert!(a.iter().zip(&b).all(|(a, b)| (a - b).abs() <= 1e-6));
    let (mut a, mut b) = (xs.clone(), xs.clone());
    softmax_in_place(&mut a);
    softmax_body(&mut b);
    assert!(a.iter().zip(&b).all(|(a, b)| (a - b).abs() <= 1e-7));
    let (m, k) = (6, 20);
    let x: Vec<f32> = rand(&[m * k], 14).to_vec1().unwrap();
    let tile: Vec<f32> = rand(&[k * TILE], 15).to_vec1().unwrap();
    let bias = [0.5f32; TILE];
    let (mut a, mut b) = (vec![0f32; m * TILE], vec![0f32; m * TILE]);
    tile_product(&x, m, k, &tile, &bias, &mut a);
    tile_body::<false>(&x, m, k, &tile, &bias, &mut b);
    assert!(a.iter().zip(&b).all(|(a, b)| (a - b).abs() <= 1e-4));
    let (scale1, shift) = (vec![1.5f32; 40], vec![0.25f32; 40]);
    let (mut a, mut b) = (vec![0f32; 1000], vec![0f32; 1000]);
    ln_modulate_rows(&xs, &mut a, 40, &scale1, &shift, 1e-6);
    ln_modulate_body(&xs, &mut b, 40, &scale1, &shift, 1e-6);
    assert!(a.iter().zip(&b).all(|(a, b)| (a - b).abs() <= 1e-5));
}

#[test]
fn linear_matches_candle_matmul_in_both_gemm_modes() {
    for (m, k, n) in [(3, 5, 7), (256, 64, 200), (1, 33, 17)] {
        let x = rand(&[1, m, k], 2);
        let w_t = rand(&[k, n], 3);
        let b = rand(&[n], 4);
        let want = x.squeeze(0).unwrap().matmul(&w_t).unwrap().broadcast_add(&b).unwrap().unsqueeze(0).unwrap();
        assert!(max_diff(&linear(&x, &w_t, &b, false).unwrap(), &want) < 1e-4);
        assert!(max_diff(&linear(&x, &w_t, &b, true).unwrap(), &want.gelu().unwrap()) < 1e-4);
    }
}

#[test]
fn the_tiled_linear_matches_the_gemm_one_for_any_row_and_column_count() {
    for (m, k, n) in [(16, 40, 200), (1, 64, 64), (7, 3, 129), (33, 17, 65)] {
        let x = rand(&[1, m, k], 10);
        let w_t = rand(&[k, n], 11);
        let b = rand(&[n], 12);
        let tiled = tile_weight(&w_t).unwrap();
        for gelu in [false, true] {
            let want = linear(&x, &w_t, &b, gelu).unwrap();
            assert!(max_diff(&linear_tiled(&x, &tiled, &b, gelu).unwrap(), &want) < 1e-4, "{m}x{k}x{n}");
        }
    }
}

#[test]
fn ln_modulate_and_the_gated_residual_match_their_composition() {
    let (b, n, d) = (2, 5, 40);
    let x = rand(&[b, n, d], 5);
    let y = rand(&[b, n, d], 6);
    let mods = rand(&[b, 6 * d], 7);
    let m = mods.chunk(6, D::Minus1).unwrap();
    let ones = Tensor::ones(d, candle_core::DType::F32, &Device::Cpu).unwrap();
    let zeros = Tensor::zeros(d, candle_core::DType::F32, &Device::Cpu).unwrap();
    let ln = candle_nn::ops::layer_norm(&x, &ones, &zeros, 1e-6).unwrap();
    let want = ln
        .broadcast_mul(&(m[4].unsqueeze(1).unwrap() + 1.0).unwrap())
        .unwrap()
        .broadcast_add(&m[3].unsqueeze(1).unwrap())
        .unwrap();
    let got = ln_modulate(&x, &mods, ModChunks { chunks: 6, shift: 3, scale: 4 }, 1e-6).unwrap();
    assert!(max_diff(&got, &want) < 1e-5);
    let want = (&x + y.broadcast_mul(&m[2].unsqueeze(1).unwrap()).unwrap()).unwrap();
    assert!(max_diff(&gated_residual(&x, &y, &mods, 6, 2).unwrap(), &want) < 1e-6);
    // A modulation row of the wrong width is refused, naming both shapes.
    let e = ln_modulate(&x, &rand(&[b, 5 * d], 8), ModChunks { chunks: 6, shift: 0, scale: 1 }, 1e-6)
        .unwrap_err()
        .to_string();
    assert!(e.contains("input [2, 5, 40] with modulations [2, 200], expected [2, 240]"), "{e}");
}

#[test]
fn joint_attention_matches_the_composed_softmax_attention() {
    let (b, n, d, heads) = (2, 37, 48, 4);
    let qkv = rand(&[b, n, 3 * d], 9);
    let hd = d / heads;
    let split = |i: usize| {
        qkv.narrow(2, i * d, d)
            .unwrap()
            .reshape((b, n, heads, hd))
            .unwrap()
            .transpose(1, 2)
            .unwrap()
            .contiguous()
            .unwrap()
    };
    let (q, k, v) = (split(0), split(1), split(2));
    let scores = (q.matmul(&k.t().unwrap()).unwrap() / (hd as f64).sqrt()).unwrap();
    let p = candle_nn::ops::softmax_last_dim(&scores).unwrap();
    let want = p.matmul(&v).unwrap().transpose(1, 2).unwrap().contiguous().unwrap().reshape((b, n, d)).unwrap();
    assert!(max_diff(&joint_attention(&qkv, heads).unwrap(), &want) < 1e-5);
}
