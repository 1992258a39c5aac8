//! The CPU kernels of the MM-DiT hot path, as candle custom ops.
//!
//! candle composes a block out of many small ops (a matmul, then a broadcast bias add, a
//! layer norm, two broadcast ops for the adaLN modulation, head splits and transposes for
//! attention), each a pass over memory with a fresh output, and its f32 GELU and softmax
//! call scalar libm `tanhf` / `expf`. On the paper config that left the matmuls at under
//! half of the time. These ops fuse what a block does between its matmuls:
//! - [`linear`]: `x W^T + b` (optionally tanh-GELU) as one `gemm` call on the bias-filled
//!   output, with the weight pre-transposed (`[in, out]`, contiguous) so that `gemm` packs
//!   it without strided reads;
//! - [`ln_modulate`]: `LN(x) (1 + scale) + shift` in one pass per row;
//! - [`gated_residual`]: `x + gate * y`;
//! - [`joint_attention`]: multi-head attention straight out of the fused `[q | k | v]`
//!   rows, through `gemm` with strides (no head split copies), heads in parallel.
//!
//! `gemm` is the crate candle's own CPU matmul calls, so results agree with candle's to
//! rounding. The element-wise maths ([`exp_fast`]) is written here rather than taken from
//! a crate because it must vectorise inside these loops (a libm call per element does
//! not); it is compiled for AVX-512 and for AVX2 + FMA, chosen at run time.
//!
//! This is the workspace's one module with `unsafe`: the calls into `gemm` (a raw-pointer
//! API; the slices' bounds are asserted before each call) and into the functions
//! compiled for an instruction set (called only after the CPU was seen to have it).
#![allow(unsafe_code)]

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;

/// Products at or above this many multiply-adds run `gemm` on the rayon pool; smaller
/// ones (the one- and sixteen-token streams' narrower layers) run on the calling thread,
/// where splitting costs more than it gains.
const PARALLEL_MIN_MACS: usize = 8 << 20;

/// Few-token products read their weight from memory rather than compute on it: one of
/// at least this many weights is split over the rayon pool, so that both cores stream
/// their share (one core alone does not reach the memory bandwidth).
const PARALLEL_MIN_WEIGHTS: usize = 64 << 10;

fn err(op: &'static str, message: String) -> candle_core::Error {
    candle_core::Error::Msg(format!("{op}: {message}"))
}

/// The f32 slice a contiguous layout covers.
fn contiguous<'a>(op: &'static str, what: &str, s: &'a CpuStorage, l: &Layout) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else {
        return Err(err(op, format!("{what} must be f32")));
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => Err(err(op, format!("{what} must be contiguous (shape {:?}, stride {:?})", l.dims(), l.stride()))),
    }
}

fn last_dim(op: &'static str, what: &str, l: &Layout) -> candle_core::Result<usize> {
    l.dims().last().copied().ok_or_else(|| err(op, format!("{what} is a scalar")))
}

/// Every kernel works on f32 rows; one that is not contiguous is copied first.
fn c(t: &Tensor) -> candle_core::Result<Tensor> {
    t.contiguous()
}

// --- element-wise maths --------------------------------------------------------------

/// `e^x` for f32, branch-free so that loops over it vectorise: Cody-Waite reduction by
/// `ln 2`, Cephes' degree-5 polynomial on `[-ln2/2, ln2/2]` (relative error about 2e-7),
/// then `2^k` put straight into the exponent bits. The input is clamped to
/// `[-87, 88]`, so the result is a finite normal number.
#[inline(always)]
pub fn exp_fast(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to an integer held in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = if x < -87.0 { -87.0 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    let t = x * LOG2E + ROUND;
    let k = t - ROUND;
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // t's bits minus ROUND's bits is k (two's complement); k + 127 is in [1, 254].
    let k_bits = t.to_bits().wrapping_sub(ROUND.to_bits());
    let scale = f32::from_bits(k_bits.wrapping_add(127) << 23);
    y * scale
}

/// tanh-GELU, `0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))`, written as the equal
/// `x / (1 + e^(-2u))`.
#[inline(always)]
fn gelu_one(x: f32) -> f32 {
    const SQRT_2_OVER_PI: f32 = 0.797_884_6;
    let u = SQRT_2_OVER_PI * (x + 0.044_715 * x * x * x);
    x / (1.0 + exp_fast(-2.0 * u))
}

#[inline(always)]
fn gelu_body(xs: &mut [f32]) {
    for v in xs {
        *v = gelu_one(*v);
    }
}

/// Softmax of one row in place, scores already scaled.
#[inline(always)]
fn softmax_body(row: &mut [f32]) {
    let mut lanes = [f32::NEG_INFINITY; 16];
    let mut chunks = row.chunks_exact(16);
    for ch in &mut chunks {
        for (l, v) in lanes.iter_mut().zip(ch) {
            *l = if *v > *l { *v } else { *l };
        }
    }
    let mut max = lanes.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for v in chunks.remainder() {
        max = max.max(*v);
    }
    let mut sums = [0f32; 16];
    let mut chunks = row.chunks_exact_mut(16);
    for ch in &mut chunks {
        for (s, v) in sums.iter_mut().zip(ch.iter_mut()) {
            *v = exp_fast(*v - max);
            *s += *v;
        }
    }
    let mut sum: f32 = sums.iter().sum();
    for v in chunks.into_remainder() {
        *v = exp_fast(*v - max);
        sum += *v;
    }
    let inv = 1.0 / sum;
    for v in row.iter_mut() {
        *v *= inv;
    }
}

/// `sum f(v)` over a row in 16 independent lanes (so that it vectorises).
#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0f32; 16];
    let mut chunks = row.chunks_exact(16);
    for ch in &mut chunks {
        for (l, v) in lanes.iter_mut().zip(ch) {
            *l += f(*v);
        }
    }
    lanes.iter().sum::<f32>() + chunks.remainder().iter().map(|v| f(*v)).sum::<f32>()
}

/// The mean and the reciprocal standard deviation of a row (two passes, 16 lanes).
#[inline(always)]
fn moments(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = lane_sum(row, |v| v) / n;
    let var = lane_sum(row, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

#[inline(always)]
fn ln_modulate_body(x: &[f32], out: &mut [f32], width: usize, scale1: &[f32], shift: &[f32], eps: f32) {
    for (row, o) in x.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
        let (mean, rstd) = moments(row, eps);
        for (((o, v), s), b) in o.iter_mut().zip(row).zip(scale1).zip(shift) {
            *o = (*v - mean) * rstd * *s + *b;
        }
    }
}

/// Defines `$name`, which runs `$fast` compiled for the best instruction set this CPU has
/// (AVX-512, else AVX2 + FMA), else `$portable`.
macro_rules! dispatch {
    ($name:ident, $fast:path, $portable:path, ($($arg:ident: $ty:ty),*)) => {
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                fn v4($($arg: $ty),*) {
                    $fast($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn v3($($arg: $ty),*) {
                    $fast($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has the features `v4` is compiled for.
                    return unsafe { v4($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has the features `v3` is compiled for.
                    return unsafe { v3($($arg),*) };
                }
            }
            $portable($($arg),*)
        }
    };
}

dispatch!(gelu_in_place, gelu_body, gelu_body, (xs: &mut [f32]));
dispatch!(softmax_in_place, softmax_body, softmax_body, (row: &mut [f32]));
dispatch!(ln_modulate_rows, ln_modulate_body, ln_modulate_body, (x: &[f32], out: &mut [f32], width: usize, scale1: &[f32], shift: &[f32], eps: f32));

/// `dst[m x n] (+)= lhs[m x k] rhs[k x n]` with element strides `(row, col)` for each.
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[f32],
    lhs_rs: usize,
    lhs_cs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    rhs_cs: usize,
    scale: f32,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    // The slices cover every element the strides reach (checked by the callers' shapes);
    // these asserts keep the raw pointers below inside them.
    assert!(dst.len() > (m - 1) * dst_rs + (n - 1));
    if k > 0 {
        assert!(lhs.len() > (m - 1) * lhs_rs + (k - 1) * lhs_cs);
        assert!(rhs.len() > (k - 1) * rhs_rs + (n - 1) * rhs_cs);
    }
    let parallelism = match rayon::current_num_threads() {
        t if parallel && t > 1 => gemm::Parallelism::Rayon(t),
        _ => gemm::Parallelism::None,
    };
    // SAFETY: the asserts above bound every index `gemm` forms from these pointers and
    // strides; `dst` is borrowed mutably and does not alias `lhs` or `rhs`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            scale,
            false,
            false,
            false,
            parallelism,
        );
    }
}

// --- linear --------------------------------------------------------------------------

struct LinearOp {
    gelu: bool,
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "gam-linear"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let x = contiguous(op, "the input", xs, xl)?;
        let w = contiguous(op, "the weight", ws, wl)?;
        let b = contiguous(op, "the bias", bs, bl)?;
        let k = last_dim(op, "the input", xl)?;
        let (wk, n) = wl.shape().dims2()?;
        if wk != k || b.len() != n {
            return Err(err(op, format!("input width {k}, weight [in {wk}, out {n}], bias {}", b.len())));
        }
        let m = x.len().checked_div(k).unwrap_or(0);
        let mut out = Vec::with_capacity(m * n);
        for _ in 0..m {
            out.extend_from_slice(b);
        }
        matmul(m, n, k, &mut out, n, true, x, k, 1, w, n, 1, 1.0, m * n * k >= PARALLEL_MIN_MACS);
        Ok(linear_output(out, self.gelu, xl, n))
    }
}

/// A linear op's result: GELU applied when asked, the input's shape with `n` last.
fn linear_output(mut out: Vec<f32>, gelu: bool, xl: &Layout, n: usize) -> (CpuStorage, Shape) {
    if gelu {
        gelu_in_place(&mut out);
    }
    let mut dims = xl.dims().to_vec();
    if let Some(last) = dims.last_mut() {
        *last = n;
    }
    (CpuStorage::F32(out), Shape::from(dims))
}

/// `x w_t + b` over the last dimension of `x`, then tanh-GELU when `gelu`; `w_t` is the
/// transposed weight `[in, out]`.
pub fn linear(x: &Tensor, w_t: &Tensor, b: &Tensor, gelu: bool) -> candle_core::Result<Tensor> {
    c(x)?.apply_op3_no_bwd(&c(w_t)?, &c(b)?, &LinearOp { gelu })
}

// --- few-token linear ----------------------------------------------------------------

/// Output columns per tile of a tiled weight.
pub const TILE: usize = 64;

/// A weight `[in, out]` re-laid for [`linear_tiled`]: `TILE`-column tiles one after the
/// other, each `[in, TILE]` row-major, the last padded with zero columns.
///
/// The streams with few tokens (detection, state, action: 16, 1 and 16 rows) read each
/// weight once per product for only a few rows each, so they are bound by memory, and
/// `gemm` spends longer packing the weight than multiplying it. A tile here is one
/// contiguous run of memory, read once while every row accumulates in registers.
pub fn tile_weight(w_t: &Tensor) -> candle_core::Result<Tensor> {
    let (k, n) = w_t.dims2()?;
    let w: Vec<f32> = w_t.contiguous()?.flatten_all()?.to_vec1()?;
    let tiles = n.div_ceil(TILE);
    let mut packed = vec![0f32; tiles * k * TILE];
    for (t, tile) in packed.chunks_exact_mut(k * TILE).enumerate() {
        let width = TILE.min(n - t * TILE);
        for (kk, row) in tile.chunks_exact_mut(TILE).enumerate() {
            row[..width].copy_from_slice(&w[kk * n + t * TILE..kk * n + t * TILE + width]);
        }
    }
    Tensor::from_vec(packed, (tiles, k, TILE), w_t.device())
}

/// How many tile rows (of `TILE` floats, 256 bytes) ahead [`tile_rows`] prefetches.
const PREFETCH_ROWS: usize = 16;

/// Asks for the cache lines of one tile row ahead of use; a hint, so an address past the
/// tile's end is harmless.
#[inline(always)]
fn prefetch(p: *const f32) {
    #[cfg(target_arch = "x86_64")]
    for line in 0..TILE / 16 {
        // SAFETY: prefetching has no effect on memory and does not fault.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p.wrapping_add(line * 16) as *const i8)
        };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

#[inline(always)]
fn fmadd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// Rows `g..g + R` of one tile: `out[r] = bias + x[g + r] . tile`.
#[inline(always)]
fn tile_rows<const R: usize, const FMA: bool>(
    x: &[f32],
    k: usize,
    g: usize,
    tile: &[f32],
    bias: &[f32; TILE],
    out: &mut [f32],
) {
    let mut acc = [*bias; R];
    for (kk, w) in tile.chunks_exact(TILE).enumerate() {
        prefetch(tile.as_ptr().wrapping_add((kk + PREFETCH_ROWS) * TILE));
        for (r, acc) in acc.iter_mut().enumerate() {
            let xv = x[(g + r) * k + kk];
            for (a, w) in acc.iter_mut().zip(w) {
                *a = fmadd::<FMA>(xv, *w, *a);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        out[(g + r) * TILE..(g + r + 1) * TILE].copy_from_slice(acc);
    }
}

/// All `m` rows of one tile into `out` (`[m, TILE]`).
#[inline(always)]
fn tile_body<const FMA: bool>(x: &[f32], m: usize, k: usize, tile: &[f32], bias: &[f32; TILE], out: &mut [f32]) {
    let mut g = 0;
    while g + 4 <= m {
        tile_rows::<4, FMA>(x, k, g, tile, bias, out);
        g += 4;
    }
    while g < m {
        tile_rows::<1, FMA>(x, k, g, tile, bias, out);
        g += 1;
    }
}

dispatch!(
    tile_product,
    tile_body::<true>,
    tile_body::<false>,
    (x: &[f32], m: usize, k: usize, tile: &[f32], bias: &[f32; TILE], out: &mut [f32])
);

struct TiledLinearOp {
    gelu: bool,
}

impl CustomOp3 for TiledLinearOp {
    fn name(&self) -> &'static str {
        "gam-linear-tiled"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let x = contiguous(op, "the input", xs, xl)?;
        let w = contiguous(op, "the tiled weight", ws, wl)?;
        let b = contiguous(op, "the bias", bs, bl)?;
        let k = last_dim(op, "the input", xl)?;
        let (tiles, wk, tile_w) = wl.shape().dims3()?;
        let n = b.len();
        if wk != k || tile_w != TILE || tiles != n.div_ceil(TILE) {
            return Err(err(op, format!("input width {k}, tiled weight [{tiles}, {wk}, {tile_w}], bias {n}")));
        }
        let m = x.len().checked_div(k).unwrap_or(0);
        let run = |t: usize| {
            let width = TILE.min(n - t * TILE);
            let mut bias = [0f32; TILE];
            bias[..width].copy_from_slice(&b[t * TILE..t * TILE + width]);
            let mut o = vec![0f32; m * TILE];
            tile_product(x, m, k, &w[t * k * TILE..(t + 1) * k * TILE], &bias, &mut o);
            o
        };
        let per_tile: Vec<Vec<f32>> = if tiles > 1 && k * n >= PARALLEL_MIN_WEIGHTS {
            (0..tiles).into_par_iter().map(run).collect()
        } else {
            (0..tiles).map(run).collect()
        };
        let mut out = vec![0f32; m * n];
        for (t, o) in per_tile.iter().enumerate() {
            let width = TILE.min(n - t * TILE);
            for i in 0..m {
                out[i * n + t * TILE..i * n + t * TILE + width].copy_from_slice(&o[i * TILE..i * TILE + width]);
            }
        }
        Ok(linear_output(out, self.gelu, xl, n))
    }
}

/// [`linear`] for a weight laid out by [`tile_weight`]; for inputs of few rows.
pub fn linear_tiled(x: &Tensor, tiled: &Tensor, b: &Tensor, gelu: bool) -> candle_core::Result<Tensor> {
    c(x)?.apply_op3_no_bwd(&c(tiled)?, &c(b)?, &TiledLinearOp { gelu })
}

// --- adaLN ---------------------------------------------------------------------------

/// Which `width`-wide chunks of a stream's modulation row `[B, chunks * width]` hold what.
#[derive(Debug, Clone, Copy)]
pub struct ModChunks {
    pub chunks: usize,
    pub shift: usize,
    pub scale: usize,
}

struct LnModulateOp {
    at: ModChunks,
    eps: f32,
}

/// `(batch, tokens, width)` of a `[B, N, d]` input and its `[B, chunks * d]` modulations.
fn batched(op: &'static str, xl: &Layout, ml: &Layout, chunks: usize) -> candle_core::Result<(usize, usize, usize)> {
    let (b, n, d) = xl.shape().dims3()?;
    let (mb, mw) = ml.shape().dims2()?;
    if mb != b || mw != chunks * d {
        return Err(err(
            op,
            format!("input [{b}, {n}, {d}] with modulations [{mb}, {mw}], expected [{b}, {}]", chunks * d),
        ));
    }
    Ok((b, n, d))
}

impl CustomOp2 for LnModulateOp {
    fn name(&self) -> &'static str {
        "gam-ln-modulate"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ms: &CpuStorage,
        ml: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let x = contiguous(op, "the input", xs, xl)?;
        let m = contiguous(op, "the modulations", ms, ml)?;
        let (b, n, d) = batched(op, xl, ml, self.at.chunks)?;
        let mut out = vec![0f32; x.len()];
        for bi in 0..b {
            let row = &m[bi * self.at.chunks * d..(bi + 1) * self.at.chunks * d];
            let scale1: Vec<f32> = row[self.at.scale * d..(self.at.scale + 1) * d].iter().map(|s| 1.0 + s).collect();
            let shift = &row[self.at.shift * d..(self.at.shift + 1) * d];
            let span = bi * n * d..(bi + 1) * n * d;
            ln_modulate_rows(&x[span.clone()], &mut out[span], d, &scale1, shift, self.eps);
        }
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }
}

/// `LN(x) (1 + scale) + shift` (LayerNorm without affine parameters) for `x` `[B, N, d]`
/// and the modulations `[B, chunks * d]`.
pub fn ln_modulate(x: &Tensor, mods: &Tensor, at: ModChunks, eps: f32) -> candle_core::Result<Tensor> {
    c(x)?.apply_op2_no_bwd(&c(mods)?, &LnModulateOp { at, eps })
}

struct GatedResidualOp {
    chunks: usize,
    gate: usize,
}

impl CustomOp3 for GatedResidualOp {
    fn name(&self) -> &'static str {
        "gam-gated-residual"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ys: &CpuStorage,
        yl: &Layout,
        ms: &CpuStorage,
        ml: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let x = contiguous(op, "the residual", xs, xl)?;
        let y = contiguous(op, "the branch", ys, yl)?;
        let m = contiguous(op, "the modulations", ms, ml)?;
        if xl.dims() != yl.dims() {
            return Err(err(op, format!("residual {:?} and branch {:?} differ", xl.dims(), yl.dims())));
        }
        let (b, n, d) = batched(op, xl, ml, self.chunks)?;
        let mut out = Vec::with_capacity(x.len());
        for bi in 0..b {
            let gate = &m[(bi * self.chunks + self.gate) * d..(bi * self.chunks + self.gate + 1) * d];
            let span = bi * n * d..(bi + 1) * n * d;
            for (xr, yr) in x[span.clone()].chunks_exact(d).zip(y[span].chunks_exact(d)) {
                out.extend(xr.iter().zip(yr).zip(gate).map(|((x, y), g)| x + g * y));
            }
        }
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }
}

/// `x + gate * y` for `x`, `y` `[B, N, d]`, with the gate chunk `gate` of the
/// modulations `[B, chunks * d]`.
pub fn gated_residual(
    x: &Tensor,
    y: &Tensor,
    mods: &Tensor,
    chunks: usize,
    gate: usize,
) -> candle_core::Result<Tensor> {
    c(x)?.apply_op3_no_bwd(&c(y)?, &c(mods)?, &GatedResidualOp { chunks, gate })
}

// --- attention -----------------------------------------------------------------------

/// Query rows per attention task at most (289 tokens: two blocks per head).
const ATTENTION_QUERY_ROWS: usize = 160;

struct AttentionOp {
    heads: usize,
}

impl CustomOp1 for AttentionOp {
    fn name(&self) -> &'static str {
        "gam-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let op = self.name();
        let qkv = contiguous(op, "q|k|v", s, l)?;
        let (b, n, w3) = l.shape().dims3()?;
        let d = w3 / 3;
        if w3 % 3 != 0 || self.heads == 0 || d % self.heads != 0 {
            return Err(err(op, format!("q|k|v width {w3} is not 3 x a multiple of {} heads", self.heads)));
        }
        let hd = d / self.heads;
        let scale = 1.0 / (hd as f32).sqrt();
        // One (batch, head, block of query rows) per task, each returning its output rows
        // `[rows, hd]`; splitting the queries evens the heads out over the threads.
        let row_blocks = n.div_ceil(ATTENTION_QUERY_ROWS).max(1);
        let rows_per_block = n.div_ceil(row_blocks);
        let per_task: Vec<Vec<f32>> = (0..b * self.heads * row_blocks)
            .into_par_iter()
            .map(|task| {
                let (bi, h, r) =
                    (task / (self.heads * row_blocks), (task / row_blocks) % self.heads, task % row_blocks);
                let base = &qkv[bi * n * w3..(bi + 1) * n * w3];
                let (r0, rows) = (r * rows_per_block, rows_per_block.min(n - r * rows_per_block));
                let (q, k, v) = (&base[r0 * w3 + h * hd..], &base[d + h * hd..], &base[2 * d + h * hd..]);
                let mut scores = vec![0f32; rows * n];
                // scores[i, j] = scale * q[i, :] . k[j, :]: rhs[kk, j] = k[j, kk].
                matmul(rows, n, hd, &mut scores, n, false, q, w3, 1, k, 1, w3, scale, false);
                for row in scores.chunks_exact_mut(n) {
                    softmax_in_place(row);
                }
                let mut out = vec![0f32; rows * hd];
                matmul(rows, hd, n, &mut out, hd, false, &scores, n, 1, v, w3, 1, 1.0, false);
                out
            })
            .collect();
        let mut out = vec![0f32; b * n * d];
        for (task, task_out) in per_task.iter().enumerate() {
            let (bi, h, r) = (task / (self.heads * row_blocks), (task / row_blocks) % self.heads, task % row_blocks);
            for (i, row) in task_out.chunks_exact(hd).enumerate() {
                let at = (bi * n + r * rows_per_block + i) * d + h * hd;
                out[at..at + hd].copy_from_slice(row);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, n, d))))
    }
}

/// Multi-head attention from the fused projections `qkv` `[B, N, 3d]` (`q | k | v` along
/// the last dimension, heads contiguous within each): `softmax(q k^T / sqrt(d / heads)) v`,
/// `[B, N, d]`.
pub fn joint_attention(qkv: &Tensor, heads: usize) -> candle_core::Result<Tensor> {
    c(qkv)?.apply_op1_no_bwd(&AttentionOp { heads })
}

#[cfg(test)]
mod tests;
