//! Small numerical building blocks shared by the vision tower and the decoder.

use candle_core::{DType, Result, Tensor, D};

use seeq_kernels as kernels;

/// Scaled dot-product attention with grouped key/value heads.
///
/// `q` is [b, heads, t, d]; `k` and `v` are [b, kv_heads, l, d] with `heads` a multiple of `kv_heads`
/// (query head h reads kv head h / (heads / kv_heads), as transformers' `repeat_kv` does). Grouping the
/// query heads of one kv head into the row dimension avoids materialising repeated keys, which matters for
/// Gemma-2B's single kv head. `mask` is additive, [b, heads, t, l] or broadcastable to it (a full-size
/// contiguous mask is the fast path). The softmax runs in f32, on the CPU fused with the scale and the mask.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, mask: Option<&Tensor>) -> Result<Tensor> {
    let (b, heads, t, d) = q.dims4()?;
    let (_, kv_heads, l, _) = k.dims4()?;
    let group = heads / kv_heads;
    let q = q.contiguous()?.reshape((b, kv_heads, group * t, d))?;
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
