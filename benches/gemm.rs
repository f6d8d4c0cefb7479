//! The machine's f32 GEMM rate through candle, the GEMMs seeq-serve runs, on given shapes: with torch's, the
//! roofline of benches/peer/bench.py (on a CPU whose AVX-512 units are full width, candle's AVX-512 kernels
//! outrun the MKL build torch ships, which runs AVX2 there).
//!
//! `cargo bench --bench gemm -- SHAPES OUT`: SHAPES a JSON list of {"name", "m", "k", "n"}, OUT the JSON
//! written (each shape with best_ms, median_ms, reps, gflops); threads from RAYON_NUM_THREADS, as the server.

use std::time::Instant;

use candle_core::{Device, Tensor};
use serde_json::{json, Value};

/// Times [m, k] @ [k, n]: two warm-up products, then until at least 3 and at least one second of them.
fn time_gemm(m: usize, k: usize, n: usize) -> (f64, f64, usize) {
    let a = Tensor::randn(0f32, 1.0, (m, k), &Device::Cpu).unwrap();
    let b = Tensor::randn(0f32, 1.0, (k, n), &Device::Cpu).unwrap();
    for _ in 0..2 {
        drop(a.matmul(&b).unwrap());
    }
    let (mut times, start) = (Vec::new(), Instant::now());
    while times.len() < 3 || start.elapsed().as_secs_f64() < 1.0 {
        let t = Instant::now();
        drop(a.matmul(&b).unwrap());
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    (times[0], times[times.len() / 2], times.len())
}

fn main() {
    seeq::allocator::tune();
    // `cargo test --all-targets` runs this without --bench: then one small product, checked, and nothing written.
    if !std::env::args().any(|a| a == "--bench") {
        let a = Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap();
        let product = a.matmul(&a).unwrap().to_vec2::<f32>().unwrap();
        assert_eq!(product, [[7.0, 10.0], [15.0, 22.0]]);
        assert!(time_gemm(16, 8, 4).0 > 0.0);
        return;
    }
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let [shapes, out] = args.as_slice() else { panic!("usage: cargo bench --bench gemm -- SHAPES_JSON OUT") };
    let mut shapes: Vec<Value> = serde_json::from_str(shapes).expect("SHAPES: a JSON list of {name, m, k, n}");
    for shape in &mut shapes {
        let dim = |d: &str| shape[d].as_u64().unwrap_or_else(|| panic!("{shape}: no {d}")) as usize;
        let (m, k, n) = (dim("m"), dim("k"), dim("n"));
        let (best, median, reps) = time_gemm(m, k, n);
        let gflops = 2.0 * (m * n * k) as f64 / best / 1e9;
        eprintln!("{}: {gflops:.1} GFLOP/s", shape["name"]);
        shape.as_object_mut().unwrap().extend([
            ("best_ms".into(), json!(best * 1e3)),
            ("median_ms".into(), json!(median * 1e3)),
            ("reps".into(), json!(reps)),
            ("gflops".into(), json!(gflops)),
        ]);
    }
    let threads = candle_core::utils::get_num_threads();
    std::fs::write(out, serde_json::to_string_pretty(&json!({"threads": threads, "shapes": shapes})).unwrap()).unwrap();
}
