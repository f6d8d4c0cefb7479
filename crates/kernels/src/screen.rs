//! Exact greedy decoding that reads a quarter of the LM head.
//!
//! A decode step's argmax over a 257152-token vocabulary reads the whole tied embedding (527 MB of f32 at
//! hidden 512, 2.1 GB at 2048), which outweighs a small model's layers. [`Int8Screen`] keeps an int8 copy of
//! the rows (one scale per row) and bounds, for each row, how far its int8 dot product with a query can be
//! from the f32 one. Every row whose bound reaches the best lower bound is a candidate; the caller computes the
//! candidates' logits exactly and takes their argmax, which is the argmax over the whole vocabulary. Nothing
//! is approximated in the answer: the int8 pass only rules rows out.

use candle_core::{bail, DType, Result, Tensor};
use multiversion::multiversion;
use rayon::prelude::*;

/// Rows per parallel task of the screening pass.
const BLOCK_ROWS: usize = 1024;

/// Rows quantized while building at a time: bounds the f32 copy a bf16 or f16 table needs.
const BUILD_ROWS: usize = 8192;

/// Independent accumulators of the int8 dot product: four AVX-512 registers' worth, so that the FMAs of one
/// row do not wait on each other and the loop vectorizes without reassociating.
const DOT_LANES: usize = 64;

/// An int8 copy of a [rows, cols] matrix with a scale per row (max |w| / 127), for ruling rows out of an argmax.
#[derive(Debug)]
pub struct Int8Screen {
    values: Vec<i8>,
    scales: Vec<f32>,
    cols: usize,
}

impl Int8Screen {
    /// Quantizes a 2-D CPU tensor of any float dtype, a few thousand rows at a time. `None` when a value is not
    /// finite: no bound holds then, and the caller keeps the full product.
    pub fn from_tensor(table: &Tensor) -> Result<Option<Self>> {
        let (rows, cols) = table.dims2()?;
        if !table.device().is_cpu() {
            bail!("the int8 screen is a CPU kernel, the table is on {:?}", table.device());
        }
        let mut screen = Self { values: vec![0; rows * cols], scales: vec![0.0; rows], cols };
        for start in (0..rows).step_by(BUILD_ROWS) {
            let n = BUILD_ROWS.min(rows - start);
            let chunk = table.narrow(0, start, n)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            if chunk.iter().any(|v| !v.is_finite()) {
                return Ok(None);
            }
            let values = &mut screen.values[start * cols..(start + n) * cols];
            let scales = &mut screen.scales[start..start + n];
            values.par_chunks_mut(cols).zip(scales.par_iter_mut()).zip(chunk.par_chunks(cols)).for_each(
                |((q, scale), w)| {
                    *scale = w.iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0;
                    let inverse = if *scale > 0.0 { 1.0 / *scale } else { 0.0 };
                    for (q, &w) in q.iter_mut().zip(w) {
                        *q = (w * inverse).round().clamp(-127.0, 127.0) as i8;
                    }
                },
            );
        }
        Ok(Some(screen))
    }

    pub fn rows(&self) -> usize {
        self.scales.len()
    }

    /// For each query (a row of `queries`, row-major [n, cols]), the rows, ascending, whose f32 dot product with
    /// it may be the largest; `None` for a query that rules out too little to be worth it (over a quarter of
    /// the rows, or a value that is not finite), which the caller then scores in full.
    pub fn candidates(&self, queries: &[f32]) -> Vec<Option<Vec<u32>>> {
        let cols = self.cols;
        let n = queries.len() / cols;
        assert_eq!(n * cols, queries.len(), "queries are rows of {cols}");
        // |q s - w| <= s / 2 per weight, so |approx - exact| <= s ||h||_1 / 2 in exact arithmetic; the rest of
        // the slack covers the rounding of both sums (each within cols * eps of its sum of magnitudes, which is
        // at most 127 s ||h||_1).
        let slack = 0.5 + 2.0 * 127.0 * cols as f32 * f32::EPSILON;
        let l1: Vec<f32> = queries.chunks_exact(cols).map(|query| query.iter().map(|v| v.abs()).sum()).collect();
        let margin = |j: usize, k: usize| self.scales[j] * l1[k] * slack;
        let mut approx = vec![0f32; self.rows() * n];
        // Per block of rows and per query, the best lower and the best upper bound of the block's rows: the floor
        // is the best lower bound of all, and a block whose best upper bound is under it holds no candidate.
        let bounds: Vec<Vec<(f32, f32)>> = approx
            .par_chunks_mut(BLOCK_ROWS * n)
            .enumerate()
            .map(|(block, out)| {
                let start = block * BLOCK_ROWS;
                let rows = out.len() / n;
                screen_block(
                    &self.values[start * cols..(start + rows) * cols],
                    &self.scales[start..start + rows],
                    queries,
                    cols,
                    out,
                );
                (0..n)
                    .map(|k| {
                        (0..rows).fold((f32::NEG_INFINITY, f32::NEG_INFINITY), |(low, high), j| {
                            let (at, margin) = (out[j * n + k], margin(start + j, k));
                            (low.max(at - margin), high.max(at + margin))
                        })
                    })
                    .collect()
            })
            .collect();
        (0..n)
            .map(|k| {
                if !l1[k].is_finite() {
                    return None;
                }
                let floor = bounds.iter().map(|b| b[k].0).fold(f32::NEG_INFINITY, f32::max);
                let picked: Vec<u32> = bounds
                    .iter()
                    .enumerate()
                    .filter(|(_, b)| b[k].1 >= floor)
                    .flat_map(|(block, _)| block * BLOCK_ROWS..((block + 1) * BLOCK_ROWS).min(self.rows()))
                    .filter(|&j| approx[j * n + k] + margin(j, k) >= floor)
                    .map(|j| j as u32)
                    .collect();
                (picked.len() <= self.rows() / 4).then_some(picked)
            })
            .collect()
    }
}

/// approx[row * n + k] = scale[row] * (values[row] . queries[k]) for a block of rows against all n queries:
/// each row is read from memory and widened to f32 once, for every query.
#[multiversion(targets("x86_64+avx512f+avx512vl+fma", "x86_64+avx2+fma", "aarch64+neon"))]
fn screen_block(values: &[i8], scales: &[f32], queries: &[f32], cols: usize, out: &mut [f32]) {
    let n = queries.len() / cols;
    let mut widened = vec![0f32; cols];
    for ((row, &scale), out) in values.chunks_exact(cols).zip(scales).zip(out.chunks_exact_mut(n)) {
        for (w, &q) in widened.iter_mut().zip(row) {
            *w = q as f32;
        }
        for (o, query) in out.iter_mut().zip(queries.chunks_exact(cols)) {
            *o = scale * dot(&widened, query);
        }
    }
}

#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; DOT_LANES];
    let (a_chunks, b_chunks) = (a.chunks_exact(DOT_LANES), b.chunks_exact(DOT_LANES));
    let tail: f32 = a_chunks.remainder().iter().zip(b_chunks.remainder()).map(|(&a, &b)| a * b).sum();
    for (ac, bc) in a_chunks.zip(b_chunks) {
        for ((acc, &a), &b) in acc.iter_mut().zip(ac).zip(bc) {
            *acc += a * b;
        }
    }
    // Halving, so that the lanes fold as vectors instead of one long chain of scalar adds.
    let mut width = DOT_LANES / 2;
    while width > 0 {
        let (low, high) = acc.split_at_mut(width);
        for (l, &h) in low.iter_mut().zip(&*high) {
            *l += h;
        }
        width /= 2;
    }
    acc[0] + tail
}

#[cfg(test)]
mod tests {
    use candle_core::Device;
    use rand::SeedableRng;

    use super::*;

    fn exact_argmax(table: &[f32], cols: usize, query: &[f32]) -> usize {
        let dots: Vec<f64> =
            table.chunks(cols).map(|w| w.iter().zip(query).map(|(&w, &h)| w as f64 * h as f64).sum()).collect();
        (0..dots.len()).fold(0, |best, j| if dots[j] > dots[best] { j } else { best })
    }

    /// Seeded Gaussian values, so that every run screens the same tables.
    fn normal(n: usize, std: f32, seed: u64) -> Vec<f32> {
        let normal = rand_distr::Normal::new(0.0, std).unwrap();
        rand::Rng::sample_iter(rand::rngs::StdRng::seed_from_u64(seed), normal).take(n).collect()
    }

    fn tensor(values: &[f32], rows: usize, cols: usize) -> Tensor {
        Tensor::from_slice(values, (rows, cols), &Device::Cpu).unwrap()
    }

    #[test]
    fn the_exact_argmax_is_always_a_candidate_and_few_others_are() {
        // An odd width exercises the dot product's tail; rows with one large outlier have coarse scales.
        for (rows, cols) in [(20_000, 256), (5_000, 100)] {
            let mut w = normal(rows * cols, 0.02, 1);
            for j in (0..rows).step_by(97) {
                w[j * cols + j % cols] = 0.5;
            }
            let screen = Int8Screen::from_tensor(&tensor(&w, rows, cols)).unwrap().unwrap();
            let mut queries = normal(6 * cols, 1.0, 2);
            queries[..cols].iter_mut().for_each(|v| *v *= 1e4); // large activations scale the bound with them
            let picked = screen.candidates(&queries);
            for (k, query) in queries.chunks(cols).enumerate() {
                let picked = picked[k].as_ref().expect("random rows are ruled out");
                assert!(picked.contains(&(exact_argmax(&w, cols, query) as u32)), "query {k}");
                assert!(picked.windows(2).all(|p| p[0] < p[1]), "ascending");
                assert!(picked.len() < rows / 50, "query {k}: {} of {rows} rows kept", picked.len());
            }
        }
    }

    #[test]
    fn rows_that_tie_within_the_bound_are_all_kept() {
        let (rows, cols) = (4_000, 64);
        let mut w = normal(rows * cols, 0.02, 3);
        let query: Vec<f32> = (0..cols).map(|i| if i % 2 == 0 { 1.0 } else { -0.5 }).collect();
        // Rows 10 and 3000 equal the query's direction, 3000 by a hair less: the int8 pass cannot tell them
        // apart, and both must reach the exact comparison.
        for c in 0..cols {
            w[10 * cols + c] = query[c] * 0.1;
            w[3000 * cols + c] = query[c] * 0.1 * (1.0 - 1e-6);
        }
        let picked = Int8Screen::from_tensor(&tensor(&w, rows, cols)).unwrap().unwrap().candidates(&query);
        let picked = picked[0].as_ref().unwrap();
        assert!(picked.contains(&10) && picked.contains(&3000), "{picked:?}");
    }

    #[test]
    fn a_row_that_int8_ranks_second_but_is_the_maximum_is_kept() {
        // Row 0 is exact in int8 (every weight is its scale times 127) and dots to 6.47 with the query; row 1's
        // outlier coarsens its scale, so its int8 dot (6.450) falls below row 0's, while its exact one (6.494)
        // is the largest. Ranking by the int8 pass alone would decode the wrong token.
        let cols = 64;
        let query = vec![1.0f32; cols];
        let mut w = vec![0.0f32; 12 * cols];
        w[..cols].fill(0.10109);
        w[cols..2 * cols].fill(0.0999);
        w[cols] = 0.2;
        let screen = Int8Screen::from_tensor(&tensor(&w, 12, cols)).unwrap().unwrap();
        assert_eq!(exact_argmax(&w, cols, &query), 1);
        assert_eq!(screen.candidates(&query), vec![Some(vec![0, 1])]);
    }

    #[test]
    fn tables_and_queries_without_a_bound_are_left_to_the_full_product() {
        let mut w = normal(100 * 8, 0.02, 4);
        let good = tensor(&w, 100, 8);
        let screen = Int8Screen::from_tensor(&good).unwrap().unwrap();
        let mut query = vec![1.0f32; 8];
        query[3] = f32::NAN;
        assert_eq!(screen.candidates(&query), vec![None]);
        // A zero query ties every row: nothing is ruled out.
        assert_eq!(screen.candidates(&[0.0; 8]), vec![None]);
        w[17] = f32::INFINITY;
        assert!(Int8Screen::from_tensor(&tensor(&w, 100, 8)).unwrap().is_none());
        let half = good.to_dtype(DType::BF16).unwrap();
        assert_eq!(Int8Screen::from_tensor(&half).unwrap().unwrap().rows(), 100, "any float dtype is read");
    }
}
