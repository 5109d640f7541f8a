//! One thread, operands in L1: the GEMM tile of each ISA the CPU has (AVX-512 12 × 32,
//! AVX2 6 × 16) at depth 256 against the machine's one-thread FMA peak of that ISA, best
//! of several runs. A measured try for the microkernels, not a benchmark to guard (the
//! criterion benches do that): `cargo run --release -p sam-runtime --example micro_tile`.
use std::time::Instant;

use sam_runtime::kernels::micro::MicroFn;
use sam_runtime::kernels::Isa;

/// Best GFLOP/s of `kernel` on an mr × nr tile at depth k, operands in L1.
fn measure(mr: usize, nr: usize, kernel: MicroFn) -> f64 {
    let k = 256;
    let a: Vec<f32> = (0..mr * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let p: Vec<f32> = (0..k * nr).map(|i| (i % 5) as f32 * 0.1).collect();
    let mut c = vec![0f32; mr * nr];
    let reps = 100_000;
    let mut best = 0f64;
    for _ in 0..7 {
        let t = Instant::now();
        for _ in 0..reps {
            // SAFETY: a holds mr rows of k, p k rows of nr, c mr rows of nr; the caller
            // checked the ISA.
            unsafe { kernel(k, a.as_ptr(), k, p.as_ptr(), c.as_mut_ptr(), nr, mr, nr, true) };
        }
        let s = t.elapsed().as_secs_f64();
        best = best.max(2.0 * (mr * nr * k) as f64 * reps as f64 / s / 1e9);
    }
    std::hint::black_box(&c);
    best
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        use sam_runtime::kernels::micro::{avx2, avx512};
        let have = Isa::available();
        let tiles: [(Isa, usize, usize, MicroFn); 2] =
            [(Isa::Avx512, avx512::MR, avx512::NR, avx512::kernel), (Isa::Avx2, avx2::MR, avx2::NR, avx2::kernel)];
        for (isa, mr, nr, kernel) in tiles {
            if !have.contains(&isa) {
                println!("{isa:?}: not on this CPU");
                continue;
            }
            let best = measure(mr, nr, kernel);
            let peak = sam_runtime::kernels::peak::fma_peak_gflops(isa, 1, 300);
            println!("{isa:?} {mr}x{nr} tile, k = 256: {best:.1} GFLOP/s on one thread; FMA peak {peak:.1} ({:.0}%)", 100.0 * best / peak);
        }
    }
}
