//! bf16 products, f32 sums: the linear layers' GEMM, and attention's two products, with
//! both operands rounded to bfloat16 (`EngineOptions::bf16_products`). On AVX512-BF16 (`vdpbf16ps`: 32 products of bf16
//! pairs summed into 16 f32 lanes per instruction) it runs at about twice the f32 tile's
//! rate (`examples/bf16_gemm`, `docs/PERFORMANCE.md`); elsewhere the scalar oracle, which
//! sums in the same order, runs instead (slowly: it exists to check the SIMD path).
//!
//! Layout: weights in panels of [`NR`] columns, each pair of depths one row of NR `u32`
//! (the lower depth in the low half), packed once; activations rounded per call, a block
//! of [`MC`] rows × [`KC`] depths at a time, into a thread-local buffer (no allocation).
//! Sums: each KC block from zero in pair order (per pair the odd depth's product first,
//! then the even one's, as Intel's definition of `vdpbf16ps`), added to C after the block.

use super::Buf;

/// Panel width (the AVX-512 tile's).
pub const NR: usize = 32;
/// Rows of the AVX-512 tile.
pub const MR: usize = 12;
/// Depth block (values; even, so that no pair straddles two blocks).
pub const KC: usize = 256;
/// Row block whose rounded activations are held at once.
pub const MC: usize = 96;

/// f32 to bf16 as `vcvtne2ps2bf16` rounds: to nearest even, a subnormal to zero of its
/// sign, NaN to a quiet NaN.
pub fn round(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    if x.is_subnormal() {
        return ((b >> 16) & 0x8000) as u16;
    }
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// bf16 bits to f32 (exact).
pub fn widen(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// Weights packed for [`Bf16Gemm`]: `k × n`, panels of NR columns and `k.div_ceil(2)` pair
/// rows, columns past `n` and the depth past an odd `k` zero.
#[derive(Debug, Clone)]
pub struct Bf16Panels {
    pub data: Buf<u32>,
    pub k: usize,
    pub n: usize,
}

impl Bf16Panels {
    /// From f32 panels of `nr` columns (`gemm::pack_b`'s layout: panel p's row kk at
    /// `(p · k + kk) · nr`), each value rounded once.
    pub fn from_panels(panels: impl Fn(usize) -> f32, k: usize, n: usize, nr: usize) -> Bf16Panels {
        let kp = k.div_ceil(2);
        let mut data = Buf::<u32>::zeroed(n.div_ceil(NR) * kp * NR);
        let at = |kk: usize, c: usize| panels(((c / nr) * k + kk) * nr + c % nr);
        for c in 0..n {
            for j in 0..kp {
                let lo = round(at(2 * j, c)) as u32;
                let hi = if 2 * j + 1 < k { round(at(2 * j + 1, c)) as u32 } else { 0 };
                data[((c / NR) * kp + j) * NR + c % NR] = lo | hi << 16;
            }
        }
        Bf16Panels { data, k, n }
    }
}

/// One tile: `c[rows × cols] (+)= a · panel`, `a` rounded pairs (`lda` pairs a row), `kp`
/// pair rows of the panel from `p`.
pub type TileFn = unsafe fn(kp: usize, a: *const u32, lda: usize, p: *const u32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool);
/// Rounds `n` f32 values to bf16.
pub type RoundFn = unsafe fn(src: *const f32, dst: *mut u16, n: usize);
/// Rounds two rows of `n` f32 values to bf16 pairs: `dst[i]` = (`lo[i]`, `hi[i]`).
pub type PairsFn = unsafe fn(lo: *const f32, hi: *const f32, dst: *mut u32, n: usize);

/// The bf16 GEMM of one ISA.
#[derive(Clone, Copy)]
pub struct Bf16Gemm {
    pub name: &'static str,
    pub mr: usize,
    pub tile: TileFn,
    pub round: RoundFn,
    pub pairs: PairsFn,
}

impl std::fmt::Debug for Bf16Gemm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Bf16Gemm({})", self.name)
    }
}

thread_local! {
    /// One block of rounded activations (const-initialised: no allocation).
    static ROUNDED: std::cell::UnsafeCell<[u16; MC * KC]> = const { std::cell::UnsafeCell::new([0; MC * KC]) };
}

impl Bf16Gemm {
    /// The AVX512-BF16 path where the CPU has it, else the scalar oracle.
    pub fn detect() -> Bf16Gemm {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16") {
            return Bf16Gemm { name: "gemm_bf16_f32acc__avx512bf16", mr: MR, tile: avx512::tile, round: avx512::round_n, pairs: avx512::pairs };
        }
        Bf16Gemm::scalar()
    }

    /// Whether this is the CPU's own bf16 instruction, not the oracle.
    pub fn native(&self) -> bool {
        !self.name.ends_with("__scalar")
    }

    /// The oracle.
    pub fn scalar() -> Bf16Gemm {
        Bf16Gemm { name: "gemm_bf16_f32acc__scalar", mr: 4, tile: scalar_tile, round: scalar_round, pairs: scalar_pairs }
    }

    /// `c[m × n] (+)= a[m × k] · b` (f32 `a` rows `lda` apart, rounded here).
    /// Single-threaded, as `Gemm::run`.
    #[allow(clippy::too_many_arguments)]
    pub fn run(&self, m: usize, a: &[f32], lda: usize, b: &Bf16Panels, c: &mut [f32], ldc: usize, acc: bool) {
        self.run_on(m, a, lda, &b.data, b.k, b.n, c, ldc, acc)
    }

    /// [`run`](Self::run) on panels in `data`, laid out as [`Bf16Panels`]' for `k × n`.
    #[allow(clippy::too_many_arguments)]
    pub fn run_on(&self, m: usize, a: &[f32], lda: usize, data: &[u32], k: usize, n: usize, c: &mut [f32], ldc: usize, acc: bool) {
        if m == 0 || n == 0 {
            return;
        }
        assert!(a.len() >= (m - 1) * lda + k && c.len() >= (m - 1) * ldc + n, "bf16 gemm operands too short");
        if k == 0 {
            if !acc {
                (0..m).for_each(|r| c[r * ldc..r * ldc + n].fill(0.0));
            }
            return;
        }
        let kp = k.div_ceil(2);
        assert!(data.len() >= n.div_ceil(NR) * kp * NR, "bf16 panels too short");
        // SAFETY: this thread's buffer; `run` never nests, so nothing else holds it.
        let buf = unsafe { &mut *ROUNDED.with(|r| r.get()) };
        for m0 in (0..m).step_by(MC) {
            let m1 = (m0 + MC).min(m);
            for k0 in (0..k).step_by(KC) {
                let kc = KC.min(k - k0);
                let (kcp, ld) = (kc.div_ceil(2), kc.div_ceil(2) * 2);
                for r in m0..m1 {
                    let dst = &mut buf[(r - m0) * ld..(r - m0 + 1) * ld];
                    // SAFETY: row r holds kc values from k0 (asserted above); dst holds ld >= kc.
                    unsafe { (self.round)(a.as_ptr().add(r * lda + k0), dst.as_mut_ptr(), kc) };
                    dst[kc..].fill(0);
                }
                for p in 0..n.div_ceil(NR) {
                    let cols = NR.min(n - p * NR);
                    // Pair row k0 / 2 of panel p, a pointer into all of the data (the tile
                    // reads kcp rows on from it).
                    let panel = data.as_ptr().wrapping_add((p * kp + k0 / 2) * NR);
                    let mut r = m0;
                    while r < m1 {
                        let rows = self.mr.min(m1 - r);
                        // SAFETY: the asserts bound every row and column read and written; the
                        // panel holds kcp pair rows from k0 / 2; the tile matches the CPU.
                        unsafe {
                            (self.tile)(kcp, buf.as_ptr().add((r - m0) * ld) as *const u32, ld / 2, panel, c.as_mut_ptr().add(r * ldc + p * NR), ldc, rows, cols, acc || k0 > 0)
                        };
                        r += rows;
                    }
                }
            }
        }
    }
}

/// The oracle's pairs.
unsafe fn scalar_pairs(lo: *const f32, hi: *const f32, dst: *mut u32, n: usize) {
    for i in 0..n {
        *dst.add(i) = round(*lo.add(i)) as u32 | (round(*hi.add(i)) as u32) << 16;
    }
}

/// The oracle's rounding.
unsafe fn scalar_round(src: *const f32, dst: *mut u16, n: usize) {
    for i in 0..n {
        *dst.add(i) = round(*src.add(i));
    }
}

/// The oracle's tile: each output's block sum from zero, pair by pair, the odd depth's
/// product added first (both products exact in f32, so one rounding per add).
#[allow(clippy::too_many_arguments)]
unsafe fn scalar_tile(kp: usize, a: *const u32, lda: usize, p: *const u32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
    for r in 0..rows {
        for col in 0..cols {
            let mut s = 0f32;
            for j in 0..kp {
                let (x, w) = (*a.add(r * lda + j), *p.add(j * NR + col));
                s += widen((x >> 16) as u16) * widen((w >> 16) as u16);
                s += widen(x as u16) * widen(w as u16);
            }
            let o = c.add(r * ldc + col);
            *o = if acc { *o + s } else { s };
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_op_in_unsafe_fn)]
mod avx512 {
    use super::{MR, NR};
    use std::arch::x86_64::*;

    /// [`super::round`] 32 at a time (`vcvtne2ps2bf16`), the tail by the scalar rounding.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn round_n(src: *const f32, dst: *mut u16, n: usize) {
        let mut i = 0;
        while i + 32 <= n {
            let (lo, hi) = (_mm512_loadu_ps(src.add(i)), _mm512_loadu_ps(src.add(i + 16)));
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(dst.add(i) as *mut _, v);
            i += 32;
        }
        super::scalar_round(src.add(i), dst.add(i), n - i);
    }

    /// [`super::scalar_pairs`] sixteen at a time.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub unsafe fn pairs(lo: *const f32, hi: *const f32, dst: *mut u32, n: usize) {
        let mut i = 0;
        while i + 16 <= n {
            let l: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(_mm512_loadu_ps(lo.add(i))));
            let h: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(_mm512_loadu_ps(hi.add(i))));
            let v = _mm512_or_si512(_mm512_cvtepu16_epi32(l), _mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(h)));
            _mm512_storeu_si512(dst.add(i) as *mut _, v);
            i += 16;
        }
        super::scalar_pairs(lo.add(i), hi.add(i), dst.add(i), n - i);
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile_r<const R: usize>(kp: usize, a: *const u32, lda: usize, p: *const u32, c: *mut f32, ldc: usize, cols: usize, acc: bool) {
        let mut t = [[_mm512_setzero_ps(); 2]; R];
        for j in 0..kp {
            let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(p.add(j * NR) as *const _));
            let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(p.add(j * NR + 16) as *const _));
            for (r, row) in t.iter_mut().enumerate() {
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*a.add(r * lda + j) as i32));
                row[0] = _mm512_dpbf16_ps(row[0], av, b0);
                row[1] = _mm512_dpbf16_ps(row[1], av, b1);
            }
        }
        crate::kernels::micro::avx512::store(&t, c, ldc, cols, acc);
    }

    #[allow(clippy::too_many_arguments)]
    pub unsafe fn tile(kp: usize, a: *const u32, lda: usize, p: *const u32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        debug_assert!(rows <= MR);
        match rows {
            12 => tile_r::<12>(kp, a, lda, p, c, ldc, cols, acc),
            11 => tile_r::<11>(kp, a, lda, p, c, ldc, cols, acc),
            10 => tile_r::<10>(kp, a, lda, p, c, ldc, cols, acc),
            9 => tile_r::<9>(kp, a, lda, p, c, ldc, cols, acc),
            8 => tile_r::<8>(kp, a, lda, p, c, ldc, cols, acc),
            7 => tile_r::<7>(kp, a, lda, p, c, ldc, cols, acc),
            6 => tile_r::<6>(kp, a, lda, p, c, ldc, cols, acc),
            5 => tile_r::<5>(kp, a, lda, p, c, ldc, cols, acc),
            4 => tile_r::<4>(kp, a, lda, p, c, ldc, cols, acc),
            3 => tile_r::<3>(kp, a, lda, p, c, ldc, cols, acc),
            2 => tile_r::<2>(kp, a, lda, p, c, ldc, cols, acc),
            _ => tile_r::<1>(kp, a, lda, p, c, ldc, cols, acc),
        }
    }
}
