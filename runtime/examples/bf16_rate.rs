//! A measured try, not an engine path: the issue rate of AVX512-BF16's `vdpbf16ps` (32 bf16
//! products summed into 16 f32 lanes, 64 FLOP) against the f32 `vfmadd231ps` (32 FLOP) on
//! one thread, registers only (12 independent accumulators, no loads): the ceiling a
//! bf16-compute variant could reach, before its packing and rounding costs.
//!
//! ```text
//! cargo run --release -p sam-runtime --example bf16_rate
//! ```

#[cfg(target_arch = "x86_64")]
mod probe {
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn dpbf16(n: usize) -> f32 {
        let a = _mm512_cvtne2ps_pbh(_mm512_set1_ps(1e-3), _mm512_set1_ps(1e-3));
        let mut acc = [_mm512_setzero_ps(); 12];
        for _ in 0..n {
            for c in acc.iter_mut() {
                *c = _mm512_dpbf16_ps(*c, a, a);
            }
        }
        _mm512_reduce_add_ps(acc.into_iter().fold(_mm512_setzero_ps(), |s, c| _mm512_add_ps(s, c)))
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma(n: usize) -> f32 {
        let a = _mm512_set1_ps(1e-3);
        let mut acc = [_mm512_setzero_ps(); 12];
        for _ in 0..n {
            for c in acc.iter_mut() {
                *c = _mm512_fmadd_ps(a, a, *c);
            }
        }
        _mm512_reduce_add_ps(acc.into_iter().fold(_mm512_setzero_ps(), |s, c| _mm512_add_ps(s, c)))
    }
}

#[cfg(target_arch = "x86_64")]
fn main() {
    use std::time::Instant;
    if !(is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16")) {
        println!("this CPU has no AVX512-BF16");
        return;
    }
    let n = 20_000_000;
    let ops = (n * 12) as f64;
    for _ in 0..3 {
        let t = Instant::now();
        // SAFETY: both features were detected above.
        let x = unsafe { probe::fma(n) };
        let f = ops * 32.0 / t.elapsed().as_secs_f64() / 1e9;
        let t = Instant::now();
        // SAFETY: as above.
        let y = unsafe { probe::dpbf16(n) };
        let b = ops * 64.0 / t.elapsed().as_secs_f64() / 1e9;
        println!("f32 FMA {f:.1} GFLOP/s, vdpbf16ps {b:.1} f32-equivalent GFLOP/s, {:.2}x (sums {x} {y})", b / f);
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn main() {
    println!("x86_64 only");
}
