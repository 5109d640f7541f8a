//! One thread, operands in L1: the AVX-512 GEMM tile (12 × 32) at depth 256 against the
//! machine's one-thread FMA peak, best of several runs. A measured try for the microkernel,
//! not a benchmark to guard (the criterion benches do that):
//! `cargo run --release -p sam-runtime --example micro_tile`.
use std::time::Instant;

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        use sam_runtime::kernels::micro::avx512;
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("no AVX-512 on this CPU");
            return;
        }
        let k = 256;
        let a: Vec<f32> = (0..12 * k).map(|i| (i % 7) as f32 * 0.1).collect();
        let p: Vec<f32> = (0..k * 32).map(|i| (i % 5) as f32 * 0.1).collect();
        let mut c = vec![0f32; 12 * 32];
        let reps = 100_000;
        let mut best = 0f64;
        for _ in 0..7 {
            let t = Instant::now();
            for _ in 0..reps {
                // SAFETY: a holds 12 rows of k, p k rows of 32, c 12 rows of 32; AVX-512 checked.
                unsafe { avx512::kernel(k, a.as_ptr(), k, p.as_ptr(), c.as_mut_ptr(), 32, 12, 32, true) };
            }
            let s = t.elapsed().as_secs_f64();
            best = best.max(2.0 * 12.0 * 32.0 * k as f64 * reps as f64 / s / 1e9);
        }
        let peak = sam_runtime::kernels::peak::fma_peak_gflops(sam_runtime::kernels::Isa::Avx512, 1, 300);
        println!("12x32 tile, k = {k}: {best:.1} GFLOP/s on one thread; FMA peak {peak:.1} ({:.0}%) [{}]", 100.0 * best / peak, c[0]);
    }
}
