//! Elementwise and row kernels. Each is written once as plain Rust with no fused
//! multiply-adds, then compiled per ISA with `target_feature` so that LLVM vectorises it;
//! every ISA path therefore gives the same bits as the scalar oracle.
#![allow(non_snake_case)]

/// `exp(x)` for f32: range reduction by ln 2 and a degree-6 polynomial (Cephes `expf`),
/// relative error under 2e-7 on [-87, 88]; written without branches so that it vectorises.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    // max/min, not clamp: the same semantics as the SIMD paths, so the bits match.
    #[allow(clippy::manual_clamp)]
    let x = x.max(-87.336_55).min(88.376_26);
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    // t's low mantissa bits hold n: 2^n from them, with no float-to-int conversion.
    let bits = t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23;
    y * f32::from_bits(bits)
}

/// `2^t` for the softmax's `exp(s - max) = 2^(s log2 e - max log2 e)`, `t` formed by one
/// FMA per score (`exp2_arg`): `n = rne(t)`, `f = t - n` (exact), a degree-5 polynomial
/// for `2^f` on [-1/2, 1/2] (relative error 1.9e-7, fitted to the relative error in f32
/// Horner form), `2^n` applied exactly (`vscalefps` on AVX-512). 11 vector operations per
/// score instead of Cephes' 16: the exponential is a fifth of attention's work. `t` is
/// clamped at -126 (2^-126, nothing next to the row's maximum, 1); valid for `t ≤ 127`.
/// The rounding of `t` adds `|t| · 2^-24 · ln 2` of relative error, largest on terms that
/// are already negligible. `mul_add` is a correctly rounded FMA on every target, so the
/// SIMD paths give these bits.
#[inline(always)]
pub fn exp2_softmax(t: f32) -> f32 {
    let t = t.max(-126.0);
    let n = t.round_ties_even();
    let f = t - n;
    let mut p: f32 = EXP2_POLY[5];
    for &c in EXP2_POLY[..5].iter().rev() {
        p = p.mul_add(f, c);
    }
    p * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

/// `2^f ≈ Σ c_i f^i` on [-1/2, 1/2] (weighted least squares on Chebyshev nodes).
const EXP2_POLY: [f32; 6] = [1.000_000_1, 0.693_146_94, 0.240_221_22, 0.055_507_425, 0.009_675_46, 0.001_326_697];

/// The exponent of `exp(x - max)` in base 2: `x log2 e - max log2 e`, one FMA given
/// `nm = -(max log2 e)`.
#[inline(always)]
fn exp2_arg(x: f32, nm: f32) -> f32 {
    x.mul_add(std::f32::consts::LOG2_E, nm)
}

/// Lanes of the partial sums in [`exp_sub_sum`]: element `i` of a full chunk goes to lane
/// `i % 16`, so the 16-wide AVX-512 and 2×8-wide AVX2 paths add in the scalar order.
const LANES: usize = 16;

fn reduce16(s: &[f32; LANES]) -> f32 {
    let mut t = [0f32; 8];
    for i in 0..8 {
        t[i] = s[i] + s[i + 8];
    }
    ((t[0] + t[4]) + (t[1] + t[5])) + ((t[2] + t[6]) + (t[3] + t[7]))
}

/// Scalar oracle of `x[i] = exp(x[i] - max)`, returning the sum.
fn exp_sub_sum(x: &mut [f32], max: f32) -> f32 {
    let mut s = [0f32; LANES];
    let nm = -(max * std::f32::consts::LOG2_E);
    for (i, v) in x.iter_mut().enumerate() {
        *v = exp2_softmax(exp2_arg(*v, nm));
        s[i % LANES] += *v;
    }
    reduce16(&s)
}

/// Largest element (`-inf` for an empty slice); inputs are never NaN.
fn row_max(x: &[f32]) -> f32 {
    x.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a })
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use super::{reduce16, EXP2_POLY, LANES};
    use core::arch::x86_64::*;

    /// exp2_softmax of `exp2_arg(x)` on 16 lanes, the same operations in the same order.
    #[target_feature(enable = "avx512f")]
    unsafe fn exp16(x: __m512, nm: __m512) -> __m512 {
        let t = _mm512_max_ps(_mm512_fmadd_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E), nm), _mm512_set1_ps(-126.0));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
        let f = _mm512_sub_ps(t, n);
        let mut p = _mm512_set1_ps(EXP2_POLY[5]);
        for &c in EXP2_POLY[..5].iter().rev() {
            p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(c));
        }
        _mm512_scalef_ps(p, n)
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn exp_sub_sum_avx512(x: &mut [f32], max: f32) -> f32 {
        let nm = _mm512_set1_ps(-(max * std::f32::consts::LOG2_E));
        let mut acc = _mm512_setzero_ps();
        let mut chunks = x.chunks_exact_mut(LANES);
        for c in &mut chunks {
            let v = exp16(_mm512_loadu_ps(c.as_ptr()), nm);
            _mm512_storeu_ps(c.as_mut_ptr(), v);
            acc = _mm512_add_ps(acc, v);
        }
        let rem = chunks.into_remainder();
        if !rem.is_empty() {
            let k: __mmask16 = ((1u32 << rem.len()) - 1) as u16;
            let v = exp16(_mm512_maskz_loadu_ps(k, rem.as_ptr()), nm);
            _mm512_mask_storeu_ps(rem.as_mut_ptr(), k, v);
            acc = _mm512_mask_add_ps(acc, k, acc, v);
        }
        let mut s = [0f32; LANES];
        _mm512_storeu_ps(s.as_mut_ptr(), acc);
        reduce16(&s)
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn row_max_avx512(x: &[f32]) -> f32 {
        let mut acc = _mm512_set1_ps(f32::NEG_INFINITY);
        let mut chunks = x.chunks_exact(LANES);
        for c in &mut chunks {
            acc = _mm512_max_ps(acc, _mm512_loadu_ps(c.as_ptr()));
        }
        let m = _mm512_reduce_max_ps(acc);
        chunks.remainder().iter().fold(m, |a, &b| if b > a { b } else { a })
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn exp8(x: __m256, nm: __m256) -> __m256 {
        let t = _mm256_max_ps(_mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), nm), _mm256_set1_ps(-126.0));
        let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(t);
        let f = _mm256_sub_ps(t, n);
        let mut p = _mm256_set1_ps(EXP2_POLY[5]);
        for &c in EXP2_POLY[..5].iter().rev() {
            p = _mm256_fmadd_ps(p, f, _mm256_set1_ps(c));
        }
        let bits = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
        _mm256_mul_ps(p, _mm256_castsi256_ps(bits))
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn exp_sub_sum_avx2(x: &mut [f32], max: f32) -> f32 {
        let nmf = -(max * std::f32::consts::LOG2_E);
        let nm = _mm256_set1_ps(nmf);
        let (mut lo, mut hi) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        let mut chunks = x.chunks_exact_mut(LANES);
        for c in &mut chunks {
            let a = exp8(_mm256_loadu_ps(c.as_ptr()), nm);
            let b = exp8(_mm256_loadu_ps(c.as_ptr().add(8)), nm);
            _mm256_storeu_ps(c.as_mut_ptr(), a);
            _mm256_storeu_ps(c.as_mut_ptr().add(8), b);
            lo = _mm256_add_ps(lo, a);
            hi = _mm256_add_ps(hi, b);
        }
        let mut s = [0f32; LANES];
        _mm256_storeu_ps(s.as_mut_ptr(), lo);
        _mm256_storeu_ps(s.as_mut_ptr().add(8), hi);
        for (i, v) in chunks.into_remainder().iter_mut().enumerate() {
            *v = super::exp2_softmax(super::exp2_arg(*v, nmf));
            s[i] += *v;
        }
        reduce16(&s)
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn row_max_avx2(x: &[f32]) -> f32 {
        let mut acc = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut chunks = x.chunks_exact(8);
        for c in &mut chunks {
            acc = _mm256_max_ps(acc, _mm256_loadu_ps(c.as_ptr()));
        }
        let mut s = [0f32; 8];
        _mm256_storeu_ps(s.as_mut_ptr(), acc);
        let m = s.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a });
        chunks.remainder().iter().fold(m, |a, &b| if b > a { b } else { a })
    }
}

pub(crate) fn exp_sub_sum_f32__scalar(x: &mut [f32], max: f32) -> f32 {
    exp_sub_sum(x, max)
}
pub(crate) fn row_max_f32__scalar(x: &[f32]) -> f32 {
    row_max(x)
}
#[cfg(target_arch = "x86_64")]
pub(crate) fn exp_sub_sum_f32__avx512(x: &mut [f32], max: f32) -> f32 {
    // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
    unsafe { simd::exp_sub_sum_avx512(x, max) }
}
#[cfg(target_arch = "x86_64")]
pub(crate) fn exp_sub_sum_f32__avx2(x: &mut [f32], max: f32) -> f32 {
    // SAFETY: as above.
    unsafe { simd::exp_sub_sum_avx2(x, max) }
}
#[cfg(target_arch = "x86_64")]
pub(crate) fn row_max_f32__avx512(x: &[f32]) -> f32 {
    // SAFETY: as above.
    unsafe { simd::row_max_avx512(x) }
}
#[cfg(target_arch = "x86_64")]
pub(crate) fn row_max_f32__avx2(x: &[f32]) -> f32 {
    // SAFETY: as above.
    unsafe { simd::row_max_avx2(x) }
}

#[inline(always)]
pub fn gelu_f32(x: f32) -> f32 {
    // 0.5 x (1 + tanh(u)) = x · (1 - 1 / (exp(2u) + 1)), u = sqrt(2/π) (x + 0.044715 x³)
    const C: f32 = 0.797_884_6;
    let u = C * (x + 0.044_715 * x * x * x);
    x * (1.0 - 1.0 / (exp_f32(2.0 * u) + 1.0))
}

#[inline(always)]
fn gelu(x: &mut [f32]) {
    for v in x {
        *v = gelu_f32(*v);
    }
}

#[inline(always)]
fn sum8(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut s = [0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (v, acc) in c.iter().zip(s.iter_mut()) {
            *acc += f(*v);
        }
    }
    for (v, acc) in chunks.remainder().iter().zip(s.iter_mut()) {
        *acc += f(*v);
    }
    ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7]))
}

#[inline(always)]
fn layer_norm(x: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
    let n = x.len() as f32;
    let mean = sum8(x, |v| v) / n;
    let var = sum8(x, |v| (v - mean) * (v - mean)) / n;
    let inv = 1.0 / (var + eps).sqrt();
    for ((v, &g), &bb) in x.iter_mut().zip(w).zip(b) {
        *v = (*v - mean) * inv * g + bb;
    }
}

macro_rules! per_isa {
    ($generic:ident: fn($($arg:ident: $ty:ty),*) $(-> $ret:ty)?; $scalar:ident, $avx2:ident, $avx512:ident) => {
        pub(crate) fn $scalar($($arg: $ty),*) $(-> $ret)? { $generic($($arg),*) }

        #[cfg(target_arch = "x86_64")]
        pub(crate) fn $avx2($($arg: $ty),*) $(-> $ret)? {
            #[target_feature(enable = "avx2,fma")]
            unsafe fn inner($($arg: $ty),*) $(-> $ret)? { $generic($($arg),*) }
            // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
            unsafe { inner($($arg),*) }
        }

        #[cfg(target_arch = "x86_64")]
        pub(crate) fn $avx512($($arg: $ty),*) $(-> $ret)? {
            #[target_feature(enable = "avx512f")]
            unsafe fn inner($($arg: $ty),*) $(-> $ret)? { $generic($($arg),*) }
            // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
            unsafe { inner($($arg),*) }
        }
    };
}

per_isa!(gelu: fn(x: &mut [f32]); gelu_f32__scalar, gelu_f32__avx2, gelu_f32__avx512);
per_isa!(layer_norm: fn(x: &mut [f32], w: &[f32], b: &[f32], eps: f32); layer_norm_f32__scalar, layer_norm_f32__avx2, layer_norm_f32__avx512);

/// A convolution's epilogue on its output rows (`bias.len()` channels each): `v + b`,
/// then `+ r`, then ReLU, one loop a row. With a loop each for the bias and the ReLU, on rows
/// of 16-64 channels, the stems ran 5-14% slower (sam and sam-tiny, measured interleaved in
/// one process); 256- and 512-bit vectors gained nothing over SSE. The direct convolutions
/// and the Winograd output transform share it.
#[inline]
pub(crate) fn epilogue(out: &mut [f32], bias: &[f32], res: Option<&[f32]>, relu: bool) {
    if bias.is_empty() {
        return;
    }
    let act = |v: f32| if relu { v.max(0.0) } else { v };
    match res {
        Some(r) => {
            for (row, rr) in out.chunks_exact_mut(bias.len()).zip(r.chunks_exact(bias.len())) {
                for ((v, &b), &x) in row.iter_mut().zip(bias).zip(rr) {
                    *v = act(*v + b + x);
                }
            }
        }
        None => {
            for row in out.chunks_exact_mut(bias.len()) {
                for (v, &b) in row.iter_mut().zip(bias) {
                    *v = act(*v + b);
                }
            }
        }
    }
}

/// One output pixel's bilinear taps in a chunk of the FPN's upsample: the offsets (in
/// floats) of its two source columns within the chunk's source row pieces, and the second
/// column's weight.
#[derive(Debug, Clone, Copy, Default)]
pub struct Tap {
    pub i0: usize,
    pub i1: usize,
    pub w: f32,
}

/// The FPN's bilinear upsample + add on a chunk of one output row, `c = o.len() /
/// taps.len()` channels a pixel: `o += (1 - wy)·top + wy·bot`, `top` and `bot` the
/// horizontal blends of source row pieces `r0` and `r1` at each pixel's taps (the
/// reference's order: horizontal, then vertical). Inlined into each ISA's copy, which
/// LLVM then vectorises (out of line it ran as SSE2 code).
#[inline(always)]
fn bilinear_add(o: &mut [f32], r0: &[f32], r1: &[f32], taps: &[Tap], wy: f32) {
    let Some(c) = o.len().checked_div(taps.len()) else { return };
    let wy0 = 1.0 - wy;
    for (o, t) in o.chunks_exact_mut(c).zip(taps) {
        let (wx0, wx1) = (1.0 - t.w, t.w);
        let (p, q, u, v) = (&r0[t.i0..t.i0 + c], &r0[t.i1..t.i1 + c], &r1[t.i0..t.i0 + c], &r1[t.i1..t.i1 + c]);
        for ((((o, p), q), u), v) in o.iter_mut().zip(p).zip(q).zip(u).zip(v) {
            let top = p * wx0 + q * wx1;
            let bot = u * wx0 + v * wx1;
            *o += top * wy0 + bot * wy;
        }
    }
}

/// [`bilinear_add`]'s signature, a [`super::Kernels`] entry.
pub type BilinearAddFn = fn(&mut [f32], &[f32], &[f32], &[Tap], f32);

per_isa!(bilinear_add: fn(o: &mut [f32], r0: &[f32], r1: &[f32], taps: &[Tap], wy: f32); bilinear_add_f32__scalar, bilinear_add_f32__avx2, bilinear_add_f32__avx512);

/// The refinement's window correlation, one window row: `out[p] = Σ_c d[c] · px[p·F + c]`
/// for `F = d.len()` channels (pixel-major rows, as the NHWC features store them). The
/// oracle's order: eight lane sums over the channels in blocks of eight (a multiply, then
/// an add), the lanes added in order from zero, then the channels past the last block.
#[inline(always)]
fn dot8(d: &[f32], x: &[f32]) -> f32 {
    let mut s = [0f32; 8];
    let (mut cd, mut cx) = (d.chunks_exact(8), x.chunks_exact(8));
    for (a, b) in (&mut cd).zip(&mut cx) {
        for j in 0..8 {
            s[j] += a[j] * b[j];
        }
    }
    let mut t = 0f32;
    for v in s {
        t += v;
    }
    for (a, b) in cd.remainder().iter().zip(cx.remainder()) {
        t += a * b;
    }
    t
}

pub(crate) fn window_dots_f32__scalar(d: &[f32], px: &[f32], out: &mut [f32]) {
    let f = d.len();
    for (p, o) in out.iter_mut().enumerate() {
        *o = dot8(d, &px[p * f..(p + 1) * f]);
    }
}

/// Each pixel's inverse norm for the max-norm window argmax, `out[p] = 1 / max(|x_p|,
/// MIN_POSITIVE)` for the `px.len() / out.len()` channels of pixel `p`: |x|² in
/// [`window_dots`]' oracle order (the same bits as a one-pixel call of it).
#[inline(always)]
fn inv_norms(px: &[f32], out: &mut [f32]) {
    let Some(f) = px.len().checked_div(out.len()) else { return };
    for (o, x) in out.iter_mut().zip(px.chunks_exact(f)) {
        *o = 1.0 / dot8(x, x).sqrt().max(f32::MIN_POSITIVE);
    }
}

per_isa!(inv_norms: fn(px: &[f32], out: &mut [f32]); inv_norms_f32__scalar, inv_norms_f32__avx2, inv_norms_f32__avx512);

/// An 8×8 transpose of eight registers' 8-float groups, written once for the 256- and
/// 512-bit forms: within each 128-bit lane unpack pairs, then shuffle quads; the cross-lane
/// step (`|a, b| ...` for the low and the high halves) is each ISA's own. Element `l` of
/// group `j` of the result is element `j` of group `l` of the input.
#[cfg(target_arch = "x86_64")]
macro_rules! transpose8 {
    ($lo:ident, $hi:ident, $shuffle:ident, |$a:ident, $b:ident| $cross_lo:expr, |$c:ident, $d:ident| $cross_hi:expr, $s:expr) => {{
        let s = $s;
        let (t0, t1, t2, t3) = ($lo(s[0], s[1]), $hi(s[0], s[1]), $lo(s[2], s[3]), $hi(s[2], s[3]));
        let (t4, t5, t6, t7) = ($lo(s[4], s[5]), $hi(s[4], s[5]), $lo(s[6], s[7]), $hi(s[6], s[7]));
        let u = [
            $shuffle::<0x44>(t0, t2),
            $shuffle::<0xEE>(t0, t2),
            $shuffle::<0x44>(t1, t3),
            $shuffle::<0xEE>(t1, t3),
            $shuffle::<0x44>(t4, t6),
            $shuffle::<0xEE>(t4, t6),
            $shuffle::<0x44>(t5, t7),
            $shuffle::<0xEE>(t5, t7),
        ];
        #[rustfmt::skip]
        let r = [
            { let ($a, $b) = (u[0], u[4]); $cross_lo },
            { let ($a, $b) = (u[1], u[5]); $cross_lo },
            { let ($a, $b) = (u[2], u[6]); $cross_lo },
            { let ($a, $b) = (u[3], u[7]); $cross_lo },
            { let ($c, $d) = (u[0], u[4]); $cross_hi },
            { let ($c, $d) = (u[1], u[5]); $cross_hi },
            { let ($c, $d) = (u[2], u[6]); $cross_hi },
            { let ($c, $d) = (u[3], u[7]); $cross_hi },
        ];
        r
    }};
}

/// Eight pixels at a time: their lane sums transposed so that one vector add per lane
/// adds every pixel's lanes in the oracle's order (the same bits, no horizontal sums).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn window_dots_avx2(d: &[f32], px: &[f32], out: &mut [f32]) {
    use core::arch::x86_64::*;
    let (f, n) = (d.len(), out.len());
    assert!(px.len() >= n * f);
    let f8 = f / 8 * 8;
    let (dp, pp) = (d.as_ptr(), px.as_ptr());
    let mut p = 0;
    while p + 8 <= n {
        let mut s = [_mm256_setzero_ps(); 8];
        for c in (0..f8).step_by(8) {
            let dv = _mm256_loadu_ps(dp.add(c));
            for (j, sj) in s.iter_mut().enumerate() {
                *sj = _mm256_add_ps(*sj, _mm256_mul_ps(dv, _mm256_loadu_ps(pp.add((p + j) * f + c))));
            }
        }
        // 8×8 transpose: r[l] holds lane l of the eight pixels' sums.
        let r = transpose8!(
            _mm256_unpacklo_ps,
            _mm256_unpackhi_ps,
            _mm256_shuffle_ps,
            |a, b| _mm256_permute2f128_ps::<0x20>(a, b),
            |a, b| _mm256_permute2f128_ps::<0x31>(a, b),
            s
        );
        let mut t = _mm256_setzero_ps();
        for v in r {
            t = _mm256_add_ps(t, v);
        }
        for c in f8..f {
            let x = [0, 1, 2, 3, 4, 5, 6, 7].map(|j| *pp.add((p + j) * f + c));
            t = _mm256_add_ps(t, _mm256_mul_ps(_mm256_set1_ps(*dp.add(c)), _mm256_loadu_ps(x.as_ptr())));
        }
        _mm256_storeu_ps(out.as_mut_ptr().add(p), t);
        p += 8;
    }
    for q in p..n {
        out[q] = dot8(d, &px[q * f..(q + 1) * f]);
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn window_dots_f32__avx2(d: &[f32], px: &[f32], out: &mut [f32]) {
    // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
    unsafe { window_dots_avx2(d, px, out) }
}

/// Sixteen pixels at a time, two to a register: pixel `p + j` in the low half and `p + 8 +
/// j` in the high half each keep the oracle's eight lane sums, the AVX2 path's transpose
/// runs on both halves at once, and a last block of fewer than sixteen goes to the AVX2
/// path (the same bits: every pixel is summed alone).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2")]
unsafe fn window_dots_avx512(d: &[f32], px: &[f32], out: &mut [f32]) {
    use core::arch::x86_64::*;
    let (f, n) = (d.len(), out.len());
    assert!(px.len() >= n * f);
    let f8 = f / 8 * 8;
    let (dp, pp) = (d.as_ptr(), px.as_ptr());
    // Two 256-bit halves in one register.
    let pair = |lo: *const f32, hi: *const f32| {
        _mm512_castpd_ps(_mm512_insertf64x4::<1>(_mm512_castps_pd(_mm512_castps256_ps512(_mm256_loadu_ps(lo))), _mm256_castps_pd(_mm256_loadu_ps(hi))))
    };
    // The AVX2 path's cross-lane step, per half: 128-bit lanes (a.0, b.0) and (a.1, b.1).
    let (lo_idx, hi_idx) = (
        _mm512_setr_epi32(0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27),
        _mm512_setr_epi32(4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31),
    );
    let mut p = 0;
    while p + 16 <= n {
        let mut s = [_mm512_setzero_ps(); 8];
        for c in (0..f8).step_by(8) {
            let d8 = _mm512_castps256_ps512(_mm256_loadu_ps(dp.add(c)));
            let dv = _mm512_shuffle_f32x4::<0x44>(d8, d8);
            for (j, sj) in s.iter_mut().enumerate() {
                *sj = _mm512_add_ps(*sj, _mm512_mul_ps(dv, pair(pp.add((p + j) * f + c), pp.add((p + 8 + j) * f + c))));
            }
        }
        let r = transpose8!(
            _mm512_unpacklo_ps,
            _mm512_unpackhi_ps,
            _mm512_shuffle_ps,
            |a, b| _mm512_permutex2var_ps(a, lo_idx, b),
            |a, b| _mm512_permutex2var_ps(a, hi_idx, b),
            s
        );
        let mut t = _mm512_setzero_ps();
        for v in r {
            t = _mm512_add_ps(t, v);
        }
        for c in f8..f {
            let x: [f32; 16] = core::array::from_fn(|j| *pp.add((p + j) * f + c));
            t = _mm512_add_ps(t, _mm512_mul_ps(_mm512_set1_ps(*dp.add(c)), _mm512_loadu_ps(x.as_ptr())));
        }
        _mm512_storeu_ps(out.as_mut_ptr().add(p), t);
        p += 16;
    }
    window_dots_avx2(d, &px[p * f..], &mut out[p..]);
}

#[cfg(target_arch = "x86_64")]
pub(crate) fn window_dots_f32__avx512(d: &[f32], px: &[f32], out: &mut [f32]) {
    // SAFETY: only reachable through `Isa::kernels`, which checks the CPU (AVX-512 F, and
    // the AVX2 the tail runs).
    unsafe { window_dots_avx512(d, px, out) }
}
