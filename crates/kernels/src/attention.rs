//! Attention with every tile of scores kept in cache (f32, CPU).
//!
//! The plain path, a GEMM for the scores, the fused softmax and a GEMM with V, writes every head's [t, l] scores to
//! memory: the GEMM's output is zeroed and written, the softmax reads and writes it and reads the mask, the second
//! GEMM reads it again. At 806 prefix tokens and 8 query heads that is 21 MB per layer for each of those passes,
//! more time than the two products take. Here each task takes a tile of query rows of one key/value head, computes
//! their scores into a buffer of its own (a few hundred KiB, which stays in the core's cache), softmaxes them there
//! with the scale and the mask, and multiplies them by V straight into its rows of the output. Tiles run in
//! parallel on rayon's pool (candle's), each product on one thread through the `gemm` crate's kernels (the ones
//! candle's matmul runs). The mask is read per query, not per head: a [b, 1, t, l] mask is read once per group of
//! query heads instead of once per head.

use std::cell::RefCell;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use gemm::{gemm, Parallelism};
use rayon::prelude::*;

use crate::{contiguous, softmax_row};

/// Query rows per task: their scores against 1300 keys are 330 KiB.
const TILE_ROWS: usize = 64;

/// softmax(scale * q k^T + mask) v over grouped key/value heads (CustomOp3 over q, k, v; no backward pass).
///
/// `q` is [b, kv_heads, group * t, d], the rows of query head j of a group being j * t .. (j + 1) * t (as
/// `seeq::model::ops::attention` folds them); `k` and `v` are [b, kv_heads, l, d]; all contiguous f32. The output
/// has the shape of `q`.
pub struct TiledAttention {
    pub scale: f32,
    /// Query heads per key/value head.
    pub group: usize,
    /// Additive, contiguous f32: [b, 1, t, l] (one row per query, for every head) or [b, kv_heads * group, t, l].
    pub mask: Option<Tensor>,
}

thread_local! {
    /// Each pool thread's score tile, kept between calls.
    static SCORES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

fn f32_data<'a>(what: &str, storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
    match storage {
        CpuStorage::F32(data) => contiguous("seeq-attention", data, layout),
        other => bail!("seeq-attention: {what} must be f32, not {:?}", other.dtype()),
    }
}

/// A matrix in a slice: element (i, j) at `data[i * row + j * column]`.
struct Strided<'a> {
    data: &'a [f32],
    row: usize,
    column: usize,
}

impl<'a> Strided<'a> {
    /// Row-major rows of `width`.
    fn rows(data: &'a [f32], width: usize) -> Self {
        Self { data, row: width, column: 1 }
    }

    /// Whether every element of an [m, n] matrix lies in `data`.
    fn holds(&self, m: usize, n: usize) -> bool {
        m == 0 || n == 0 || (m - 1) * self.row + (n - 1) * self.column < self.data.len()
    }
}

/// out [m, n] (row-major) = lhs [m, k] @ rhs [k, n], on the calling thread, by the `gemm` crate's kernels.
fn product(out: &mut [f32], m: usize, n: usize, k: usize, lhs: Strided, rhs: Strided) {
    assert!(out.len() == m * n && lhs.holds(m, k) && rhs.holds(k, n), "the product's operands fit their slices");
    // SAFETY: the assertion above puts every element the strides address inside its slice, and `out`, borrowed
    // mutably, overlaps neither operand.
    unsafe {
        gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.data.as_ptr(),
            lhs.column as isize,
            lhs.row as isize,
            rhs.data.as_ptr(),
            rhs.column as isize,
            rhs.row as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        )
    }
}

impl CustomOp3 for TiledAttention {
    fn name(&self) -> &'static str {
        "seeq-attention"
    }

    fn cpu_fwd(
        &self,
        q_storage: &CpuStorage,
        q_layout: &Layout,
        k_storage: &CpuStorage,
        k_layout: &Layout,
        v_storage: &CpuStorage,
        v_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, kv_heads, rows, d) = q_layout.shape().dims4()?;
        let (_, _, l, _) = k_layout.shape().dims4()?;
        if k_layout.shape().dims() != [b, kv_heads, l, d] || v_layout.shape() != k_layout.shape() {
            bail!(
                "seeq-attention: keys {:?} and values {:?} do not fit queries {:?}",
                k_layout.shape(),
                v_layout.shape(),
                q_layout.shape()
            );
        }
        if self.group == 0 || rows % self.group != 0 {
            bail!("seeq-attention: {rows} query rows are not {} heads of equal length", self.group);
        }
        let t = rows / self.group;
        let (q, k, v) = (
            f32_data("the queries", q_storage, q_layout)?,
            f32_data("the keys", k_storage, k_layout)?,
            f32_data("the values", v_storage, v_layout)?,
        );
        let mask_storage = self.mask.as_ref().map(Tensor::storage_and_layout);
        let mask = match &mask_storage {
            Some((storage, layout)) => {
                let heads = match layout.shape().dims() {
                    &[mb, 1, mt, ml] if (mb, mt, ml) == (b, t, l) => 1,
                    &[mb, mh, mt, ml] if (mb, mh, mt, ml) == (b, kv_heads * self.group, t, l) => mh,
                    other => bail!("seeq-attention: a mask of {other:?} for {b} rows of {t} queries over {l} keys"),
                };
                match &**storage {
                    Storage::Cpu(storage) => Some((f32_data("the mask", storage, layout)?, heads)),
                    _ => bail!("seeq-attention: the mask is not on the CPU"),
                }
            }
            None => None,
        };
        let mut out = vec![0.0f32; q.len()];
        out.par_chunks_mut(rows * d).enumerate().for_each(|(bh, out)| {
            let (batch, kv_head) = (bh / kv_heads, bh % kv_heads);
            let keys = &k[bh * l * d..(bh + 1) * l * d];
            let values = &v[bh * l * d..(bh + 1) * l * d];
            out.par_chunks_mut(TILE_ROWS * d).enumerate().for_each(|(tile, out)| {
                let (first, n) = (tile * TILE_ROWS, out.len() / d);
                let queries = &q[(bh * rows + first) * d..(bh * rows + first + n) * d];
                SCORES.with_borrow_mut(|scores| {
                    scores.resize(TILE_ROWS * l, 0.0);
                    let scores = &mut scores[..n * l];
                    // scores [n, l] = queries [n, d] @ keys^T: keys [l, d] read with a column stride of d.
                    product(scores, n, l, d, Strided::rows(queries, d), Strided { data: keys, row: 1, column: d });
                    for (i, row) in scores.chunks_mut(l).enumerate() {
                        let query_row = first + i;
                        let mask_row = mask.map(|(mask, heads)| {
                            let head = if heads == 1 { 0 } else { kv_head * self.group + query_row / t };
                            let at = ((batch * heads + head) * t + query_row % t) * l;
                            &mask[at..at + l]
                        });
                        softmax_row(row, mask_row, self.scale);
                    }
                    // out [n, d] = probabilities [n, l] @ values [l, d].
                    product(out, n, d, l, Strided::rows(scores, l), Strided::rows(values, d));
                });
            });
        });
        Ok((CpuStorage::F32(out), q_layout.shape().clone()))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor, D};

    use super::*;

    /// The attention of transformers' eager path, in f64: softmax(scale q k^T + mask) v, key/value heads repeated.
    fn reference(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor, scale: f64, group: usize) -> Tensor {
        let f64 = |t: &Tensor| t.to_dtype(DType::F64).unwrap();
        let (b, kv_heads, rows, d) = q.dims4().unwrap();
        let t = rows / group;
        let q = f64(q).reshape((b, kv_heads * group, t, d)).unwrap();
        let repeat = |x: &Tensor| {
            let (_, _, l, _) = x.dims4().unwrap();
            f64(x)
                .unsqueeze(2)
                .unwrap()
                .repeat((1, 1, group, 1, 1))
                .unwrap()
                .reshape((b, kv_heads * group, l, d))
                .unwrap()
        };
        let scores = (q.matmul(&repeat(k).t().unwrap()).unwrap() * scale).unwrap().broadcast_add(&f64(mask)).unwrap();
        let probs = candle_nn::ops::softmax(&scores, D::Minus1).unwrap();
        probs.matmul(&repeat(v)).unwrap().reshape((b, kv_heads, rows, d)).unwrap()
    }

    #[test]
    fn tiled_attention_equals_the_eager_reference() {
        let dev = Device::Cpu;
        // Two rows, two key/value heads of three query heads each, more queries than a tile and a partial last
        // tile; keys masked at random (every query keeps the first), once per query and once per head.
        let (b, kv_heads, group, t, l, d) = (2, 2, 3, TILE_ROWS + 9, 75, 16);
        let q = Tensor::randn(0f32, 1.0, (b, kv_heads, group * t, d), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (b, kv_heads, l, d), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (b, kv_heads, l, d), &dev).unwrap();
        for heads in [1, kv_heads * group] {
            let keep = Tensor::rand(0f32, 1.0, (b, heads, t, l), &dev).unwrap().ge(0.5).unwrap();
            let first = Tensor::ones((b, heads, t, 1), DType::U8, &dev).unwrap();
            let keep = Tensor::cat(&[&first, &keep.narrow(3, 1, l - 1).unwrap()], 3).unwrap();
            let zeros = Tensor::zeros((b, heads, t, l), DType::F32, &dev).unwrap();
            let mask = keep.where_cond(&zeros, &Tensor::full(f32::NEG_INFINITY, (b, heads, t, l), &dev).unwrap());
            let mask = mask.unwrap();
            let scale = 0.25;
            let got = q.apply_op3_no_bwd(&k, &v, &TiledAttention { scale, group, mask: Some(mask.clone()) }).unwrap();
            let want = reference(&q, &k, &v, &mask, scale as f64, group);
            let diff = (got.to_dtype(DType::F64).unwrap() - &want).unwrap().abs().unwrap();
            let diff = diff.flatten_all().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap();
            assert!(diff < 1e-5, "mask over {heads} heads: max |diff| {diff:e}");
        }
    }

    #[test]
    fn mismatched_inputs_are_refused() {
        let dev = Device::Cpu;
        let q = Tensor::zeros((1, 1, 6, 8), DType::F32, &dev).unwrap();
        let k = Tensor::zeros((1, 1, 5, 8), DType::F32, &dev).unwrap();
        let op = |group, mask| TiledAttention { scale: 1.0, group, mask };
        let err = q.apply_op3_no_bwd(&k, &k, &op(4, None)).unwrap_err().to_string();
        assert!(err.contains("6 query rows are not 4 heads"), "{err}");
        let mask = Tensor::zeros((1, 1, 3, 4), DType::F32, &dev).unwrap();
        let err = q.apply_op3_no_bwd(&k, &k, &op(2, Some(mask))).unwrap_err().to_string();
        assert!(err.contains("a mask of [1, 1, 3, 4] for 1 rows of 3 queries over 5 keys"), "{err}");
        let narrow = Tensor::zeros((1, 1, 5, 4), DType::F32, &dev).unwrap();
        let err = q.apply_op3_no_bwd(&narrow, &narrow, &op(2, None)).unwrap_err().to_string();
        assert!(err.contains("do not fit"), "{err}");
        let half = k.to_dtype(DType::F16).unwrap();
        let err = q.apply_op3_no_bwd(&half, &half, &op(2, None)).unwrap_err().to_string();
        assert!(err.contains("f32"), "{err}");
    }
}
