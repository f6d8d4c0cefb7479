//! CPU kernels for the elementwise work between the GEMMs: tanh-GELU (alone, and fused with GeGLU's product)
//! and the attention softmax (fused with its scale and additive mask).
//!
//! candle runs GELU on one thread through scalar libm `tanhf`, and scale, mask and softmax as three passes over
//! the scores; with the GEMMs on every core, that serial work was a fifth of a call on two cores. Here each is
//! one pass over memory, split across rayon's pool (the one candle's GEMMs use), with an exp the compiler
//! vectorizes, compiled for AVX-512 / AVX2+FMA / NEON and chosen at run time (`multiversion`). Inputs and
//! outputs are those of candle's ops; only the last bits differ (the exp below is within 2 ulp of libm's, and
//! sums run in a different order). The critic (`seeq::model::ops`) uses them on the CPU; other devices keep
//! candle's ops. GELU and GeGLU have a backward pass (through [`GeluGrad`], GELU's derivative fused with the
//! incoming gradient), so training runs them too; the softmax has none, and training keeps candle's.
//!
//! Three kernels are not elementwise: [`TiledAttention`], the attention with each tile of scores kept in cache
//! (f32 inference); [`Gemv`], a single row times a weight in one parallel pass over it (a decode step); and
//! [`Int8Screen`], an int8 pass over the LM head that rules rows out of a decode step's argmax, so that greedy
//! decoding reads a quarter of the head and stays exact.

mod attention;
mod gemv;
mod screen;

pub use attention::TiledAttention;
pub use gemv::Gemv;
pub use screen::Int8Screen;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use half::{bf16, f16};
use multiversion::multiversion;
use rayon::prelude::*;

/// Elements per parallel task: big enough to amortize a task, small enough to keep every core busy.
const CHUNK: usize = 1 << 14;

/// e^x for f32: Cephes' expf (x = n ln2 + r with |r| <= ln2 / 2, e^r by a degree-6 polynomial, 2^n written into
/// the exponent), branch-free so that loops over it vectorize. Exactly 0 below e^-87.3 (masked scores are -inf)
/// and +inf above e^88.3 (a little early: those are beyond anything a softmax, whose inputs are <= 0, or a GELU
/// can use).
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const LOW: f32 = -87.3;
    const HIGH: f32 = 88.3;
    let clamped = x.clamp(LOW, HIGH);
    let n = (clamped * std::f32::consts::LOG2_E + 0.5).floor();
    let r = clamped - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e_r = p * r * r + r + 1.0;
    // 2^n from n's bits: adding 1.5 * 2^23 puts the integer n (|n| <= 128) in the low mantissa bits. Integer
    // arithmetic on bits vectorizes; `n as i32`, which must saturate and map NaN to 0, does not.
    const SHIFTER: f32 = 12_582_912.0;
    let n_int = (n + SHIFTER).to_bits().wrapping_sub(SHIFTER.to_bits());
    let two_n = f32::from_bits(n_int.wrapping_add(127) << 23);
    if x < LOW {
        0.0
    } else if x > HIGH {
        f32::INFINITY
    } else {
        e_r * two_n
    }
}

/// transformers' `gelu_pytorch_tanh`, 0.5 v (1 + tanh u) with u = sqrt(2/pi) (v + 0.044715 v^3), written as
/// v * sigmoid(2u) = v / (1 + e^(-2u)): the same function, one exp and no cancellation for negative v.
#[inline(always)]
fn gelu(v: f32) -> f32 {
    const TWO_SQRT_2_OVER_PI: f32 = 2.0 * 0.797_884_6;
    v / (1.0 + exp(-TWO_SQRT_2_OVER_PI * (v + 0.044_715 * v * v * v)))
}

/// d gelu / dv = s + v s (1 - s) 2u', with s = sigmoid(2u) and u' = sqrt(2/pi) (1 + 3 0.044715 v^2).
#[inline(always)]
fn gelu_derivative(v: f32) -> f32 {
    const TWO_SQRT_2_OVER_PI: f32 = 2.0 * 0.797_884_6;
    let s = 1.0 / (1.0 + exp(-TWO_SQRT_2_OVER_PI * (v + 0.044_715 * v * v * v)));
    s + v * s * (1.0 - s) * TWO_SQRT_2_OVER_PI * (1.0 + 3.0 * 0.044_715 * v * v)
}

#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn gelu_grad_slice(x: &[f32], grad: &[f32], out: &mut [f32]) {
    for ((o, &v), &g) in out.iter_mut().zip(x).zip(grad) {
        *o = g * gelu_derivative(v);
    }
}

#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn gelu_slice(x: &[f32], out: &mut [f32]) {
    for (o, &v) in out.iter_mut().zip(x) {
        *o = gelu(v);
    }
}

#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn gelu_mul_slice(gate: &[f32], up: &[f32], out: &mut [f32]) {
    for ((o, &g), &u) in out.iter_mut().zip(gate).zip(up) {
        *o = gelu(g) * u;
    }
}

/// Lanes of the reductions below: independent accumulators, so that they vectorize without reassociating.
const LANES: usize = 16;

/// softmax(scale * scores + mask) of one row of scores, in place, in three passes: scale, mask and the maximum;
/// the exponentials and their sum; the normalization.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn softmax_row(row: &mut [f32], mask: Option<&[f32]>, scale: f32) {
    let mut lane_max = [f32::NEG_INFINITY; LANES];
    let full = row.len() / LANES * LANES;
    match mask {
        Some(mask) => {
            for (chunk, mask) in row[..full].chunks_exact_mut(LANES).zip(mask.chunks_exact(LANES)) {
                for ((o, &m), max) in chunk.iter_mut().zip(mask).zip(lane_max.iter_mut()) {
                    *o = *o * scale + m;
                    *max = max.max(*o);
                }
            }
            for (o, &m) in row[full..].iter_mut().zip(&mask[full..]) {
                *o = *o * scale + m;
            }
        }
        None => {
            for chunk in row[..full].chunks_exact_mut(LANES) {
                for (o, max) in chunk.iter_mut().zip(lane_max.iter_mut()) {
                    *o *= scale;
                    *max = max.max(*o);
                }
            }
            for o in row[full..].iter_mut() {
                *o *= scale;
            }
        }
    }
    let max = row[full..].iter().chain(&lane_max).fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let mut lane_sum = [0.0f32; LANES];
    for chunk in row[..full].chunks_exact_mut(LANES) {
        for (o, sum) in chunk.iter_mut().zip(lane_sum.iter_mut()) {
            *o = exp(*o - max);
            *sum += *o;
        }
    }
    let mut sum = 0.0;
    for o in row[full..].iter_mut() {
        *o = exp(*o - max);
        sum += *o;
    }
    let inv = 1.0 / (lane_sum.iter().sum::<f32>() + sum);
    for o in row.iter_mut() {
        *o *= inv;
    }
}

/// The contiguous part of `storage` that `layout` describes; these kernels take contiguous inputs only.
fn contiguous<'a, T>(op: &str, data: &'a [T], layout: &Layout) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("{op}: the input must be contiguous"),
    }
}

/// The f32 data of a contiguous score or mask tensor.
fn f32_slice<'a>((storage, layout): (&'a CpuStorage, &Layout)) -> Result<&'a [f32]> {
    match storage {
        CpuStorage::F32(data) => contiguous("seeq-softmax", data, layout),
        other => bail!("seeq-softmax: scores and mask must be f32, not {:?}", other.dtype()),
    }
}

/// Runs an f32 kernel over `inputs` (equal lengths) in parallel chunks, into a new vector.
fn parallel_map(inputs: &[&[f32]], kernel: impl Fn(&[&[f32]], &mut [f32]) + Sync) -> Vec<f32> {
    let len = inputs.first().map_or(0, |x| x.len());
    let mut out = vec![0.0f32; len];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(i, out)| {
        let start = i * CHUNK;
        let parts: Vec<&[f32]> = inputs.iter().map(|x| &x[start..start + out.len()]).collect();
        kernel(&parts, out);
    });
    out
}

/// The same for f16 / bf16 data: each chunk converted to f32, run, and converted back.
fn parallel_map_half<T: Copy + Send + Sync>(
    inputs: &[&[T]],
    to_f32: impl Fn(T) -> f32 + Sync,
    from_f32: impl Fn(f32) -> T + Sync,
    kernel: impl Fn(&[&[f32]], &mut [f32]) + Sync,
) -> Vec<T> {
    let len = inputs.first().map_or(0, |x| x.len());
    let mut out = vec![from_f32(0.0); len];
    out.par_chunks_mut(CHUNK).enumerate().for_each(|(i, out)| {
        let start = i * CHUNK;
        let parts: Vec<Vec<f32>> =
            inputs.iter().map(|x| x[start..start + out.len()].iter().map(|&v| to_f32(v)).collect()).collect();
        let parts: Vec<&[f32]> = parts.iter().map(Vec::as_slice).collect();
        let mut result = vec![0.0f32; out.len()];
        kernel(&parts, &mut result);
        for (o, r) in out.iter_mut().zip(result) {
            *o = from_f32(r);
        }
    });
    out
}

/// An elementwise kernel over one or two same-shaped tensors, on any float storage.
fn elementwise(
    op: &str,
    inputs: &[(&CpuStorage, &Layout)],
    kernel: impl Fn(&[&[f32]], &mut [f32]) + Sync,
) -> Result<(CpuStorage, Shape)> {
    let shape = inputs[0].1.shape().clone();
    if inputs.iter().any(|(_, l)| l.shape() != &shape) {
        bail!("{op}: the inputs' shapes differ");
    }
    macro_rules! slices {
        ($variant:ident) => {
            inputs
                .iter()
                .map(|(s, l)| match s {
                    CpuStorage::$variant(data) => contiguous(op, data, l),
                    other => bail!("{op}: mixed dtypes ({:?})", other.dtype()),
                })
                .collect::<Result<Vec<_>>>()?
        };
    }
    let storage = match inputs[0].0 {
        CpuStorage::F32(_) => CpuStorage::F32(parallel_map(&slices!(F32), kernel)),
        CpuStorage::F16(_) => CpuStorage::F16(parallel_map_half(&slices!(F16), f16::to_f32, f16::from_f32, kernel)),
        CpuStorage::BF16(_) => {
            CpuStorage::BF16(parallel_map_half(&slices!(BF16), bf16::to_f32, bf16::from_f32, kernel))
        }
        other => bail!("{op}: unsupported dtype {:?}", other.dtype()),
    };
    Ok((storage, shape))
}

/// tanh-GELU.
pub struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "seeq-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        elementwise(self.name(), &[(storage, layout)], |x, out| gelu_slice(x[0], out))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(&grad_res.contiguous()?, &GeluGrad)?))
    }
}

/// GELU's backward: `grad * gelu'(x)` for (x, grad).
pub struct GeluGrad;

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "seeq-gelu-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        elementwise(self.name(), &[(s1, l1), (s2, l2)], |x, out| gelu_grad_slice(x[0], x[1], out))
    }
}

/// GeGLU's GELU(gate) * up, in one pass.
pub struct GeluMul;

impl CustomOp2 for GeluMul {
    fn name(&self) -> &'static str {
        "seeq-gelu-mul"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        elementwise(self.name(), &[(s1, l1), (s2, l2)], |x, out| gelu_mul_slice(x[0], x[1], out))
    }

    /// d gate = grad * up * gelu'(gate), d up = grad * gelu(gate).
    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (gate, grad) = (gate.contiguous()?, grad_res.contiguous()?);
        let d_gate = gate.apply_op2_no_bwd(&(&grad * up)?, &GeluGrad)?;
        let d_up = (gate.apply_op1_no_bwd(&Gelu)? * grad)?;
        Ok((Some(d_gate), Some(d_up)))
    }
}

/// softmax(scale * scores + mask) over the last dimension of f32 scores; the mask (CustomOp2) has the scores'
/// shape.
pub struct ScaledSoftmax {
    pub scale: f32,
}

impl ScaledSoftmax {
    fn run(&self, scores: (&CpuStorage, &Layout), mask: Option<(&CpuStorage, &Layout)>) -> Result<(CpuStorage, Shape)> {
        let op = "seeq-softmax";
        let shape = scores.1.shape().clone();
        if mask.is_some_and(|(_, l)| l.shape() != &shape) {
            bail!("{op}: the mask's shape {:?} is not the scores' {shape:?}", mask.map(|(_, l)| l.shape()));
        }
        let row = shape.dims().last().copied().unwrap_or(1).max(1);
        let scores = f32_slice(scores)?;
        let mask = mask.map(f32_slice).transpose()?;
        let rows_per_task = (CHUNK / row).max(1);
        let mut out = vec![0.0f32; scores.len()];
        out.par_chunks_mut(rows_per_task * row).enumerate().for_each(|(i, out)| {
            let start = i * rows_per_task * row;
            out.copy_from_slice(&scores[start..start + out.len()]);
            for (j, out) in out.chunks_mut(row).enumerate() {
                let at = start + j * row;
                softmax_row(out, mask.map(|m| &m[at..at + row]), self.scale);
            }
        });
        Ok((CpuStorage::F32(out), shape))
    }
}

impl CustomOp1 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "seeq-softmax"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run((storage, layout), None)
    }
}

impl CustomOp2 for ScaledSoftmax {
    fn name(&self) -> &'static str {
        "seeq-softmax"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), Some((s2, l2)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor, D};

    /// f64 references: libm's exp and tanh, the formulas as transformers writes them.
    fn gelu_reference(v: f64) -> f64 {
        0.5 * v * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (v + 0.044715 * v.powi(3))).tanh())
    }

    fn grid() -> Vec<f32> {
        // Dense around 0, out to where exp under/overflows, and the special values.
        let mut x: Vec<f32> = (-20_000..=20_000).map(|i| i as f32 * 1e-3).collect();
        x.extend((-200..=200).map(|i| i as f32 * 0.5));
        x.extend([f32::NEG_INFINITY, f32::MIN, -87.3, -87.4, 88.0, 88.7, f32::MAX, 1e-30, -1e-30, 0.0, -0.0]);
        x
    }

    #[test]
    fn exp_is_within_two_ulp_of_libm_and_saturates_outside_its_range() {
        for x in grid() {
            let (got, want) = (exp(x), (x as f64).exp());
            if x < -87.3 {
                assert_eq!(got, 0.0, "exp({x})");
            } else if x > 88.3 {
                assert_eq!(got, f32::INFINITY, "exp({x})");
            } else {
                let rel = ((got as f64 - want) / want).abs();
                assert!(rel <= 2.0 * f32::EPSILON as f64, "exp({x}) = {got}, libm {want}: {rel:.2e}");
            }
        }
        assert!(exp(f32::NAN).is_nan());
    }

    #[test]
    fn gelu_and_geglu_gradients_are_candles() {
        // candle's gelu backward (its own formula, composed of tensor ops) as the reference, on values where the
        // derivative is not flat, for both ops and both of GeGLU's inputs.
        let device = Device::Cpu;
        let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 2.0, (7, 333), &device).unwrap()).unwrap();
        let up = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (7, 333), &device).unwrap()).unwrap();
        let weight = Tensor::randn(0f32, 1.0, (7, 333), &device).unwrap();
        let loss = |y: Tensor| (y * &weight).unwrap().sum_all().unwrap();
        let ours = loss(x.as_tensor().apply_op1(Gelu).unwrap()).backward().unwrap();
        let theirs = loss(x.as_tensor().gelu().unwrap()).backward().unwrap();
        let close = |a: &Tensor, b: &Tensor| {
            let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            let scale = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff <= 1e-5 * scale.max(1.0), "max |diff| {diff} (scale {scale})");
        };
        close(ours.get(&x).unwrap(), theirs.get(&x).unwrap());
        let ours = loss(x.as_tensor().apply_op2(up.as_tensor(), GeluMul).unwrap()).backward().unwrap();
        let theirs = loss((x.as_tensor().gelu().unwrap() * up.as_tensor()).unwrap()).backward().unwrap();
        close(ours.get(&x).unwrap(), theirs.get(&x).unwrap());
        close(ours.get(&up).unwrap(), theirs.get(&up).unwrap());
    }

    #[test]
    fn gelu_matches_the_tanh_formula_in_f64() {
        let x = grid();
        let mut got = vec![0.0; x.len()];
        gelu_slice(&x, &mut got);
        for (&v, &g) in x.iter().zip(&got) {
            let want = gelu_reference(v as f64);
            if want.is_nan() {
                assert!(g.is_nan(), "gelu({v}) = {g}, reference NaN");
                continue;
            }
            // f32 conditioning: u is rounded before the exp (torch's f32 tanh form is worse, from 1 + tanh u).
            let err = (g as f64 - want).abs();
            assert!(err <= 2e-6 * want.abs().max(1e-3), "gelu({v}) = {g}, reference {want}: {err:.2e}");
        }
    }

    #[test]
    fn the_ops_agree_with_candles_on_every_float_dtype() {
        let dev = Device::Cpu;
        // Not a multiple of the chunk, so that a partial last chunk runs too.
        let gate = (Tensor::randn(0f32, 3.0, (3, CHUNK + 77), &dev).unwrap()).contiguous().unwrap();
        let up = Tensor::randn(0f32, 1.0, (3, CHUNK + 77), &dev).unwrap();
        for (dtype, tol) in [(DType::F32, 1e-6), (DType::F16, 2e-3), (DType::BF16, 1.6e-2)] {
            let (g, u) = (gate.to_dtype(dtype).unwrap(), up.to_dtype(dtype).unwrap());
            let want = (g.gelu().unwrap() * &u).unwrap();
            let got = g.apply_op2_no_bwd(&u, &GeluMul).unwrap();
            assert_eq!(got.dtype(), dtype);
            assert_close(&got, &want, tol, &format!("gelu-mul {dtype:?}"));
            let got = g.apply_op1_no_bwd(&Gelu).unwrap();
            assert_close(&got, &g.gelu().unwrap(), tol, &format!("gelu {dtype:?}"));
        }
    }

    #[test]
    fn softmax_equals_scale_mask_softmax() {
        let dev = Device::Cpu;
        let scores = Tensor::randn(0f32, 4.0, (2, 3, 5, 37), &dev).unwrap();
        // Every row keeps at least one key, as the layout guarantees; some rows lose most of theirs.
        let keep = Tensor::rand(0f32, 1.0, (2, 3, 5, 37), &dev).unwrap().ge(0.6).unwrap();
        let first = Tensor::ones((2, 3, 5, 1), DType::U8, &dev).unwrap();
        let keep = Tensor::cat(&[&first, &keep.narrow(3, 1, 36).unwrap()], 3).unwrap();
        let mask = keep
            .where_cond(
                &Tensor::zeros((2, 3, 5, 37), DType::F32, &dev).unwrap(),
                &Tensor::full(f32::NEG_INFINITY, (2, 3, 5, 37), &dev).unwrap(),
            )
            .unwrap();
        let scale = 0.125;
        let want = candle_nn::ops::softmax_last_dim(&((&scores * scale as f64).unwrap() + &mask).unwrap()).unwrap();
        let got = scores.apply_op2_no_bwd(&mask, &ScaledSoftmax { scale }).unwrap();
        assert_close(&got, &want, 1e-6, "masked softmax");
        let masked_out = (got.clone() * keep.eq(0u8).unwrap().to_dtype(DType::F32).unwrap()).unwrap();
        assert_eq!(masked_out.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        let rows = got.sum(D::Minus1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(rows.iter().all(|s| (s - 1.0).abs() < 1e-6), "rows sum to 1: {rows:?}");

        let want = candle_nn::ops::softmax_last_dim(&(&scores * scale as f64).unwrap()).unwrap();
        let got = scores.apply_op1_no_bwd(&ScaledSoftmax { scale }).unwrap();
        assert_close(&got, &want, 1e-6, "unmasked softmax");
    }

    #[test]
    fn non_contiguous_and_mismatched_inputs_are_refused() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (4, 6), &dev).unwrap();
        let err = x.t().unwrap().apply_op1_no_bwd(&Gelu).unwrap_err().to_string();
        assert!(err.contains("contiguous"), "{err}");
        let err = x.apply_op2_no_bwd(&x.narrow(1, 0, 3).unwrap().contiguous().unwrap(), &GeluMul).unwrap_err();
        assert!(err.to_string().contains("shapes differ"), "{err}");
        let err = x.to_dtype(DType::F16).unwrap().apply_op1_no_bwd(&ScaledSoftmax { scale: 1.0 }).unwrap_err();
        assert!(err.to_string().contains("f32"), "{err}");
    }

    fn assert_close(got: &Tensor, want: &Tensor, rel: f32, what: &str) {
        let (got, want) = (got.to_dtype(DType::F32).unwrap(), want.to_dtype(DType::F32).unwrap());
        let diff = (&got - &want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        let scale = want.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        let diff = diff.to_scalar::<f32>().unwrap();
        assert!(diff <= rel * scale.max(1.0), "{what}: max diff {diff:.3e} (scale {scale})");
    }
}
