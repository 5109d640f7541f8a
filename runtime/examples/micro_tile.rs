//! One thread, operands in L1 or L2: the GEMM tile of each ISA the CPU has (AVX-512
//! 12 × 32, AVX2 6 × 16) against the machine's one-thread FMA peak of that ISA, best of
//! several runs, at the depths given (default 256), with the panel on a cache line (as
//! the engine's `Buf`s hold it) and 16 bytes off one (where glibc's malloc puts a large
//! block). A measured try for the microkernels, not a benchmark to guard (the criterion
//! benches do that): `cargo run --release -p sam-runtime --example micro_tile -- 64 256`.
use std::time::Instant;

use sam_runtime::kernels::micro::MicroFn;
use sam_runtime::kernels::{Buf, Isa};

/// Best GFLOP/s of `kernel` on an mr × nr tile at depth k, its panel `off` floats past a
/// cache line.
fn measure(mr: usize, nr: usize, k: usize, off: usize, kernel: MicroFn) -> f64 {
    let a: Vec<f32> = (0..mr * k).map(|i| (i % 7) as f32 * 0.1).collect();
    let mut line = Buf::<f32>::zeroed(off + k * nr);
    let p = &mut line[off..];
    for (i, v) in p.iter_mut().enumerate() {
        *v = (i % 5) as f32 * 0.1;
    }
    let mut c = Buf::<f32>::zeroed(mr * nr);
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
        let mut depths: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
        if depths.is_empty() {
            depths.push(256);
        }
        let have = Isa::available();
        let tiles: [(Isa, usize, usize, MicroFn); 2] =
            [(Isa::Avx512, avx512::MR, avx512::NR, avx512::kernel), (Isa::Avx2, avx2::MR, avx2::NR, avx2::kernel)];
        for (isa, mr, nr, kernel) in tiles {
            if !have.contains(&isa) {
                println!("{isa:?}: not on this CPU");
                continue;
            }
            let peak = sam_runtime::kernels::peak::fma_peak_gflops(isa, 1, 300);
            for &k in &depths {
                for (off, what) in [(0, "on a line"), (4, "16 bytes off")] {
                    let best = measure(mr, nr, k, off, kernel);
                    println!("{isa:?} {mr}x{nr} tile, k = {k}, panel {what}: {best:.1} GFLOP/s on one thread; FMA peak {peak:.1} ({:.0}%)", 100.0 * best / peak);
                }
            }
        }
    }
}
