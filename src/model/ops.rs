//! Small numerical building blocks shared by the vision tower and the decoder.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use seeq_kernels as kernels;

/// Scaled dot-product attention with grouped key/value heads.
///
/// `q` is [b, heads, t, d]; `k` and `v` are [b, kv_heads, l, d] with `heads` a multiple of `kv_heads`
/// (query head h reads kv head h / (heads / kv_heads), as transformers' `repeat_kv` does). Grouping the
/// query heads of one kv head into the row dimension avoids materialising repeated keys, which matters for
/// Gemma-2B's single kv head. `mask` is additive, [b, 1, t, l] or [b, heads, t, l], as [`attention_mask`]
/// prepares it. Inference in f32 on the CPU runs [`kernels::TiledAttention`] (the scores of a tile of queries
/// never leave the cache); elsewhere the scores are a tensor and the softmax runs in f32, on the CPU fused with
/// the scale and the mask.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>) -> Result<Tensor> {
    let (b, heads, t, d) = q.dims4()?;
    let (_, kv_heads, l, _) = k.dims4()?;
    let group = heads / kv_heads;
    let q = q.contiguous()?.reshape((b, kv_heads, group * t, d))?;
    if tiled(&[&q, k, v]) {
        let mask = mask.map(|m| m.to_dtype(DType::F32)?.contiguous()).transpose()?;
        let op = kernels::TiledAttention { scale: scale as f32, group, mask };
        return q.apply_op3_no_bwd(&k.contiguous()?, &v.contiguous()?, &op)?.reshape((b, heads, t, d));
    }
    let scores = q.matmul(&k.contiguous()?.t()?)?.reshape((b, heads, t, l))?.to_dtype(DType::F32)?;
    let probs = if cpu_inference(&[&scores]) {
        let softmax = kernels::ScaledSoftmax { scale: scale as f32 };
        match mask {
            // A full-size contiguous mask is used as it is (broadcast_as and contiguous are then no-ops).
            Some(m) => scores.apply_op2_no_bwd(&m.broadcast_as(scores.shape())?.contiguous()?, &softmax)?,
            None => scores.apply_op1_no_bwd(&softmax)?,
        }
    } else {
        let scores = (scores * scale)?;
        let scores = match mask {
            Some(m) if m.dims() == scores.dims() => (scores + m)?,
            Some(m) => scores.broadcast_add(m)?,
            None => scores,
        };
        if tracked(&[&scores]) {
            candle_nn::ops::softmax(&scores, D::Minus1)?
        } else {
            candle_nn::ops::softmax_last_dim(&scores)?
        }
    };
    let probs = probs.to_dtype(v.dtype())?;
    let probs = probs.reshape((b, kv_heads, group * t, l))?;
    probs.matmul(&v.contiguous()?)?.reshape((b, heads, t, d))
}

/// Whether a model's weights may change once it is built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Weights {
    /// A loaded checkpoint, never changed: the model may lay its weights out for speed and compute what it derives
    /// from them once.
    Fixed,
    /// A trainer's networks, changed in place by the optimizer (the online one) and by the moving average (the
    /// target, whose tensors share the storage of its variables): every pass reads the weights as they are now.
    Live,
}

/// A linear layer ([`linear`] builds it): candle's, a single row multiplied by [`kernels::Gemv`] where the weight
/// is laid out for it.
#[derive(Debug, Clone)]
pub struct Linear {
    inner: candle_nn::Linear,
    /// The weight is f32 and stored transposed on the CPU: a single row goes through [`kernels::Gemv`].
    gemv: bool,
}

/// A linear layer of `in_dim` -> `out_dim` (with a bias when `bias`). [`Weights::Fixed`] weights on the CPU are
/// stored transposed: the same [out, in] tensor to every reader, laid out [in, out] in memory. candle multiplies by
/// weight^T, which the `gemm` crate takes as its left operand and packs on every call: from [out, in] rows that is
/// a strided gather, from [in, out] ones a plain copy. The same bits, 10-30% less time per projection on this
/// machine (the model's shapes, side by side), 6x less at 2-8 rows (a batched decode step's). A single row is
/// multiplied in one parallel pass over the weight instead (the `gemm` crate's GEMV runs on one thread).
pub fn linear(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder, weights: Weights) -> Result<Linear> {
    let inner = match bias {
        true => candle_nn::linear(in_dim, out_dim, vb)?,
        false => candle_nn::linear_no_bias(in_dim, out_dim, vb)?,
    };
    let weight = inner.weight();
    if weights == Weights::Live || !weight.device().is_cpu() {
        return Ok(Linear { inner, gemv: false });
    }
    let gemv = weight.dtype() == DType::F32;
    let inner = candle_nn::Linear::new(weight.t()?.contiguous()?.t()?, inner.bias().cloned());
    Ok(Linear { inner, gemv })
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (k, n) = (x.dim(D::Minus1)?, self.inner.weight().dim(0)?);
        if !self.gemv || x.elem_count() != k || x.dtype() != DType::F32 || tracked(&[x]) {
            return self.inner.forward(x);
        }
        let y = x.reshape((1, k))?.contiguous()?.apply_op2_no_bwd(self.inner.weight(), &kernels::Gemv)?;
        let y = match self.inner.bias() {
            Some(bias) => y.broadcast_add(bias)?,
            None => y,
        };
        let mut dims = x.dims().to_vec();
        *dims.last_mut().expect("x has a last dimension") = n;
        y.reshape(dims)
    }
}

/// transformers' `gelu_pytorch_tanh` (differentiable: the CPU kernel has a backward pass).
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() {
        return x.contiguous()?.apply_op1(kernels::Gelu);
    }
    x.gelu()
}

/// GeGLU's gelu(gate) * up (differentiable: the CPU kernel has a backward pass).
pub fn gelu_mul(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if gate.device().is_cpu() && up.device().is_cpu() {
        return gate.contiguous()?.apply_op2(&up.contiguous()?, kernels::GeluMul);
    }
    gate.gelu()? * up
}

/// RoPE cos/sin tables [b, t, head_dim / 2] for explicit per-token positions [b, t] (f32).
///
/// Computed on the fly (a handful of flops per token) so positions are unbounded and may differ per row.
pub fn rope_tables(positions: &Tensor, head_dim: usize, theta: f64, dtype: DType) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let inv_freq: Vec<f32> = (0..half).map(|i| 1.0 / theta.powf(2.0 * i as f64 / head_dim as f64) as f32).collect();
    let inv_freq = Tensor::from_vec(inv_freq, (1, 1, half), positions.device())?;
    let freqs = positions.unsqueeze(D::Minus1)?.broadcast_mul(&inv_freq)?;
    Ok((freqs.cos()?.to_dtype(dtype)?.contiguous()?, freqs.sin()?.to_dtype(dtype)?.contiguous()?))
}

// candle's fused softmax / rope / rms-norm / layer-norm kernels have no backward pass. When gradients are tracked
// (training: the weights are `Var`s) the same maths runs as differentiable tensor ops instead; inference
// keeps the fused kernels.
fn tracked(tensors: &[&Tensor]) -> bool {
    tensors.iter().any(|t| t.track_op())
}

/// Inference on the CPU, where the project's own kernels (`seeq_kernels`) run; they have no backward pass.
fn cpu_inference(tensors: &[&Tensor]) -> bool {
    !tracked(tensors) && tensors.iter().all(|t| t.device().is_cpu())
}

/// Attention that [`kernels::TiledAttention`] runs: CPU inference in f32.
fn tiled(tensors: &[&Tensor]) -> bool {
    cpu_inference(tensors) && tensors.iter().all(|t| t.dtype() == DType::F32)
}

/// An additive mask [b, 1, t, l] made ready for [`attention`] over `heads` query heads with queries like `x`: f32
/// and contiguous, as it is where the tiled kernel reads one row per query; elsewhere also expanded over the
/// heads, once per pass, since a contiguous add in each layer is several times faster than a broadcast one.
pub fn attention_mask(mask: &Tensor, heads: usize, x: &Tensor) -> Result<Tensor> {
    let mask = mask.to_dtype(DType::F32)?;
    if tiled(&[x]) {
        return mask.contiguous();
    }
    let (b, _, t, l) = mask.dims4()?;
    mask.broadcast_as((b, heads, t, l))?.contiguous()
}

/// Applies rotate-half RoPE (transformers' and openpi's convention) to [b, heads, t, head_dim], with
/// tables [b, t, head_dim / 2].
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if !tracked(&[x]) {
        return candle_nn::rotary_emb::rope(&x.contiguous()?, cos, sin);
    }
    let half = x.dim(D::Minus1)? / 2;
    let (x1, x2) = (x.narrow(D::Minus1, 0, half)?, x.narrow(D::Minus1, half, half)?);
    let (cos, sin) = (cos.unsqueeze(1)?, sin.unsqueeze(1)?);
    let first = (x1.broadcast_mul(&cos)? - x2.broadcast_mul(&sin)?)?;
    let second = (x2.broadcast_mul(&cos)? + x1.broadcast_mul(&sin)?)?;
    Tensor::cat(&[first, second], D::Minus1)
}

/// RMSNorm with `weight` applied as is (Gemma's (1 + w) is formed by the caller).
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    if tracked(&[x, weight]) {
        return candle_nn::ops::rms_norm_slow(x, weight, eps as f32);
    }
    candle_nn::ops::rms_norm(&x.contiguous()?, weight, eps as f32)
}

/// LayerNorm with weight and bias.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if tracked(&[x, weight, bias]) {
        return candle_nn::ops::layer_norm_slow(x, weight, bias, eps as f32);
    }
    candle_nn::ops::layer_norm(&x.contiguous()?, weight, bias, eps as f32)
}
