//! One row times a weight matrix (a single robot's decode step), in one parallel pass over the weight.
//!
//! A decode step multiplies one row by every weight: the time is reading the weights from memory. The `gemm`
//! crate runs a single row through a GEMV on one thread, which streamed 14-21 GB/s here (the 3B MLP's 2048 x
//! 16384) where both cores stream over 30. Here the weight's columns are split into blocks across rayon's pool;
//! each task reads its block of every weight row once and accumulates into the block of the output, which stays in
//! L1. (From two rows on, candle's GEMM on the transposed weights is as fast: those stay with it.)

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape};
use multiversion::multiversion;
use rayon::prelude::*;

/// Output columns per task: 2 KiB of each weight row.
const BLOCK: usize = 512;

/// x [1, k] @ w, for w an [n, k] tensor stored as [k, n] (the transpose of a contiguous [k, n] matrix, as
/// `seeq::model::ops::linear` stores a weight); f32 only (CustomOp2 over x, w; no backward pass). The output is
/// [1, n].
pub struct Gemv;

/// out[..] = sum over i of x[i] * w[i][first..first + out.len()]: four weight rows at a time, so that the output
/// block is loaded and stored once per four products.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn gemv_block(x: &[f32], w: &[f32], n: usize, first: usize, out: &mut [f32]) {
    let width = out.len();
    let row = |i: usize| &w[i * n + first..i * n + first + width];
    let quads = x.len() / 4 * 4;
    for (i, x) in x[..quads].chunks_exact(4).enumerate() {
        let i = 4 * i;
        let (w0, w1, w2, w3) = (row(i), row(i + 1), row(i + 2), row(i + 3));
        for ((o, (&p, &q)), (&s, &t)) in out.iter_mut().zip(w0.iter().zip(w1)).zip(w2.iter().zip(w3)) {
            *o += x[0] * p + x[1] * q + x[2] * s + x[3] * t;
        }
    }
    for (i, &x) in x.iter().enumerate().skip(quads) {
        for (o, &p) in out.iter_mut().zip(row(i)) {
            *o += x * p;
        }
    }
}

impl CustomOp2 for Gemv {
    fn name(&self) -> &'static str {
        "seeq-gemv"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (rows, k) = xl.shape().dims2()?;
        let (n, wk) = wl.shape().dims2()?;
        if rows != 1 {
            bail!("{op}: one row, not {rows}");
        }
        if wk != k || !wl.transpose(0, 1)?.is_contiguous() {
            bail!(
                "{op}: the weight must be [n, {k}] stored transposed, not {:?} with strides {:?}",
                wl.dims(),
                wl.stride()
            );
        }
        let (x, w) = match (xs, ws) {
            (CpuStorage::F32(x), CpuStorage::F32(w)) => (x, w),
            _ => bail!("{op}: f32 only, not {:?} and {:?}", xs.dtype(), ws.dtype()),
        };
        let x = crate::contiguous(op, x, xl)?;
        let w = &w[wl.start_offset()..wl.start_offset() + k * n];
        let mut out = vec![0.0f32; n];
        out.par_chunks_mut(BLOCK).enumerate().for_each(|(block, out)| gemv_block(x, w, n, block * BLOCK, out));
        Ok((CpuStorage::F32(out), Shape::from((1, n))))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    use super::*;

    #[test]
    fn the_product_equals_the_f64_one() {
        let dev = Device::Cpu;
        // Columns over two blocks and a partial third; an input length that leaves a remainder of the unrolling.
        let (k, n) = (303, 2 * BLOCK + 37);
        let w = Tensor::randn(0f32, 1.0, (k, n), &dev).unwrap().t().unwrap();
        let x = Tensor::randn(0f32, 1.0, (1, k), &dev).unwrap();
        let want = x.to_dtype(DType::F64).unwrap().matmul(&w.to_dtype(DType::F64).unwrap().t().unwrap()).unwrap();
        let got = x.apply_op2_no_bwd(&w, &Gemv).unwrap();
        let diff = (got.to_dtype(DType::F64).unwrap() - want).unwrap().abs().unwrap();
        let diff = diff.flatten_all().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap();
        assert!(diff < 1e-4, "max |diff| {diff:e}");
    }

    #[test]
    fn weights_not_stored_transposed_and_several_rows_are_refused() {
        let dev = Device::Cpu;
        let w = Tensor::zeros((16, 8), DType::F32, &dev).unwrap();
        let x = Tensor::zeros((1, 8), DType::F32, &dev).unwrap();
        let err = x.apply_op2_no_bwd(&w, &Gemv).unwrap_err().to_string();
        assert!(err.contains("stored transposed"), "{err}");
        let w = Tensor::zeros((8, 16), DType::F32, &dev).unwrap().t().unwrap();
        let x = Tensor::zeros((2, 8), DType::F32, &dev).unwrap();
        let err = x.apply_op2_no_bwd(&w, &Gemv).unwrap_err().to_string();
        assert!(err.contains("one row, not 2"), "{err}");
    }
}
