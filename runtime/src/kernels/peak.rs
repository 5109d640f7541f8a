//! The machine's fp32 FMA peak, measured: independent FMA chains on the widest vectors the
//! CPU has, on `threads` threads at once. Benchmarks report GFLOP/s against this number,
//! not against a datasheet.

use std::time::Instant;

use super::Isa;

/// GFLOP/s of `threads` threads each running independent FMA chains for about `millis` ms.
pub fn fma_peak_gflops(isa: Isa, threads: usize, millis: u64) -> f64 {
    let threads = threads.max(1);
    // Calibrate the iteration count on one thread.
    let mut iters = 1u64 << 16;
    loop {
        let t = Instant::now();
        std::hint::black_box(chains(isa, iters));
        let dt = t.elapsed().as_secs_f64();
        if dt * 1e3 > millis as f64 / 4.0 || iters > 1 << 34 {
            iters = ((iters as f64) * (millis as f64 * 1e-3 / dt).max(1.0)) as u64;
            break;
        }
        iters *= 2;
    }
    let mut best = 0f64;
    for _ in 0..3 {
        let t = Instant::now();
        let flops = fma_chains(isa, threads, iters);
        best = best.max(flops / t.elapsed().as_secs_f64() * 1e-9);
    }
    best
}

/// Run `iters` rounds of the independent FMA chains on each of `threads` threads; returns
/// the floating-point operations done (for benchmarks that time the run themselves).
pub fn fma_chains(isa: Isa, threads: usize, iters: u64) -> f64 {
    let threads = threads.max(1);
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| std::hint::black_box(chains(isa, iters)));
        }
    });
    threads as f64 * iters as f64 * flops_per_iter(isa)
}

fn flops_per_iter(isa: Isa) -> f64 {
    match isa {
        Isa::Avx512 => 24.0 * 16.0 * 2.0,
        Isa::Avx2 => 12.0 * 8.0 * 2.0,
        Isa::Scalar => 8.0 * 2.0,
    }
}

fn chains(isa: Isa, iters: u64) -> f32 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if Isa::available().contains(&Isa::Avx512) => unsafe { x86::avx512(iters) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 if Isa::available().contains(&Isa::Avx2) => unsafe { x86::avx2(iters) },
        _ => {
            let mut a = [1.0f32; 8];
            for _ in 0..iters {
                for v in &mut a {
                    *v = *v * 0.999_999 + 1e-7;
                }
            }
            a.iter().sum()
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    pub unsafe fn avx512(iters: u64) -> f32 {
        let mut acc = [_mm512_set1_ps(1.0); 24];
        let (m, a) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(*v, m, a);
            }
        }
        let mut s = _mm512_setzero_ps();
        for v in acc {
            s = _mm512_add_ps(s, v);
        }
        _mm512_reduce_add_ps(s)
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn avx2(iters: u64) -> f32 {
        let mut acc = [_mm256_set1_ps(1.0); 12];
        let (m, a) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
        for _ in 0..iters {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_ps(*v, m, a);
            }
        }
        let mut buf = [0f32; 8];
        let mut s = _mm256_setzero_ps();
        for v in acc {
            s = _mm256_add_ps(s, v);
        }
        _mm256_storeu_ps(buf.as_mut_ptr(), s);
        buf.iter().sum()
    }
}
