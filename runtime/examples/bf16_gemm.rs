//! A measured try: the bf16-product GEMM (`kernels::bf16`, `EngineOptions::bf16_products`)
//! against the f32 GEMM (`Gemm::run`), one thread, at sam's linear-layer shapes: one call
//! over all 1152 tokens, and the 64-row blocks the engine's threads run. The bf16 side
//! pays for rounding its activations every call (weights are packed once, as the engine
//! packs them). Also the largest difference, relative to the largest |C|.
//!
//! ```text
//! cargo run --release -p sam-runtime --example bf16_gemm
//! ```

use sam_runtime::kernels::bf16::{Bf16Gemm, Bf16Panels};
use sam_runtime::kernels::{pack_b, packed_len, Isa, Panels};
use std::time::Instant;

fn main() {
    let isa = Isa::detect();
    let g = isa.kernels().expect("detected").gemm;
    let h = Bf16Gemm::detect();
    println!("{isa:?} f32 tile {}x{} against {h:?}", g.mr, g.nr);
    // sam's latent q/k, MLP up and MLP down, and a structured half (128 -> 128).
    for (m, k, n) in [(1152, 256, 256), (1152, 256, 1024), (1152, 1024, 256), (64, 256, 256), (64, 256, 1024), (64, 1024, 256), (64, 128, 128)] {
        let mut s = 1u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let a: Vec<f32> = (0..m * k).map(|_| rnd()).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rnd() / (k as f32).sqrt()).collect();
        let mut bp = vec![0f32; packed_len(k, n, g.nr)];
        pack_b(&mut bp, &b, k, n, n, g.nr);
        let bh = Bf16Panels::from_panels(|i| bp[i], k, n, g.nr);
        let (mut c32, mut c16) = (vec![0f32; m * n], vec![0f32; m * n]);
        let flop = 2.0 * (m * k * n) as f64;
        // Enough calls a sample to take a few ms.
        let reps = (2e7 / flop).ceil() as usize;
        let (mut best32, mut best16) = (f64::MAX, f64::MAX);
        for _ in 0..30 {
            let t = Instant::now();
            for _ in 0..reps {
                g.run(m, &a, k, Panels::new(&bp, k, n, g.nr), &mut c32, n, false);
            }
            best32 = best32.min(t.elapsed().as_secs_f64() / reps as f64);
            let t = Instant::now();
            for _ in 0..reps {
                h.run(m, &a, k, &bh, &mut c16, n, false);
            }
            best16 = best16.min(t.elapsed().as_secs_f64() / reps as f64);
        }
        let big = c32.iter().fold(0f32, |x, v| x.max(v.abs()));
        let diff = c32.iter().zip(&c16).fold(0f32, |x, (p, q)| x.max((p - q).abs()));
        println!(
            "{m} x {k} -> {n}: f32 {:.1} us ({:.0} GFLOP/s), bf16 {:.1} us ({:.0} GFLOP/s), {:.2}x; largest difference {:.1e} of the largest |C|",
            best32 * 1e6,
            flop / best32 / 1e9,
            best16 * 1e6,
            flop / best16 / 1e9,
            best32 / best16,
            diff / big
        );
    }
}
