//! Winograd F(4×4, 3×3) transforms (Lavin's points 0, ±1, ±2): the arithmetic written
//! once (`transforms!`) over each ISA's vector type, loads and stores (AVX-512, AVX2, and
//! portable 16-lane arrays, the scalar oracle and the AVX2 tail). Multiplications by the
//! constants and additions, never fused, so every ISA gives the scalar path's bits.
#![allow(non_snake_case)]

use super::elem::Elem;
use super::Kernels;
use crate::engine::threads::SyncPtr;

/// The most tiles per task (rows of each of the 36 GEMMs; the scratch planes' height):
/// `engine::winograd::tiles_per_task` picks how many a task takes.
pub const TILES: usize = 32;
/// Output tile side; an input tile is `T + 2` on a side.
pub const T: usize = 4;
/// Input tile positions, and planes (element-wise GEMMs) per tile.
pub const P: usize = 36;

/// Floats from one plane of `TILES × n` to the next: one cache line more than the plane.
/// Unpadded, 128-channel planes lie 16 KiB apart, so the 36 loads or stores of one tile's
/// transform all fall in one L1 set (and four of the L2's) and evict each other; padded,
/// criterion's 128 → 128 layer2 conv took 56-70 ms against 77-84 (AMD EPYC Zen 2, four
/// alternating rounds), its transforms alone 17 ms against 25.
pub const fn plane(n: usize) -> usize {
    TILES * n + 16
}

/// Input transform of tiles `t0..t1` (tile grid `tw` wide) into 36 planes of `v` ([`plane`]`(cin)` apart, `TILES × cin` each);
/// half inputs are widened into `rows` (`72 × cin`: widened, then gathered) first.
/// Positions outside the image (padding, and past a partial tile at the right or bottom)
/// read zeros.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn input_block<X: Elem, const REG: usize>(k: &Kernels, x: &[X], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], rows: &mut [f32], v: &mut [f32]) {
    let xf = X::as_f32(x);
    for (i, t) in (t0..t1).enumerate() {
        let (ty, tx) = (t / tw, t % tw);
        let mut off: [Option<usize>; P] = [None; P];
        for r in 0..6 {
            let iy = (T * ty + r) as isize - 1;
            for c in 0..6 {
                let ix = (T * tx + c) as isize - 1;
                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                    off[r * 6 + c] = Some((iy as usize * w + ix as usize) * cin);
                }
            }
        }
        if xf.is_none() {
            // Gather the 36 positions in the storage type, widen them in one call.
            let (wide, narrow) = rows.split_at_mut(P * cin);
            let g: &mut [X] = super::elem::view_as(narrow, P * cin);
            for (pos, o) in off.iter().enumerate() {
                let dst = &mut g[pos * cin..(pos + 1) * cin];
                match *o {
                    Some(o) => dst.copy_from_slice(&x[o..o + cin]),
                    None => dst.fill(X::default()),
                }
            }
            X::load(k, g, wide);
        }
        let rows: &[f32] = rows;
        let mut d: [&[f32]; P] = [zeros; P];
        for (pos, dp) in d.iter_mut().enumerate() {
            *dp = match (off[pos], xf) {
                (None, _) => zeros,
                (Some(o), Some(xf)) => &xf[o..o + cin],
                (Some(_), None) => &rows[pos * cin..(pos + 1) * cin],
            };
        }
        // SAFETY: REG is set only by the instantiations of these ISAs; every `d[k]` holds
        // `cin` floats and `v` 36 planes of `plane(cin)`.
        unsafe {
            let dst = v.as_mut_ptr().add(i * cin);
            #[allow(unused_mut)]
            let mut c0 = 0;
            #[cfg(target_arch = "x86_64")]
            match REG {
                16 => c0 = avx512::input_tile(&d, 0, cin, dst, plane(cin)),
                8 => c0 = avx2::input_tile(&d, 0, cin, dst, plane(cin)),
                _ => {}
            }
            portable::input_tile(&d, c0, cin, dst, plane(cin));
        }
    }
}

/// Output transform of the 36 planes of `m` ([`plane`]`(cout)` apart) for tiles `t0..t1`, plus bias, residual, ReLU;
/// each 4×4 tile goes through `buf` (`20 × cout`) and is stored row by row, clipped to
/// the `h × w` image.
///
/// # Safety
/// `y` points at the `[h·w × cout]` output and no other thread writes these tiles' pixels.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn output_block<Y: Elem, const REG: usize>(k: &Kernels, m: &[f32], cout: usize, h: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[Y]>, relu: bool, y: SyncPtr<Y>, buf: &mut [f32]) {
    let (tile, res) = buf.split_at_mut(T * T * cout);
    for (i, t) in (t0..t1).enumerate() {
        let (ty, tx) = (t / tw, t % tw);
        // SAFETY: REG is set only by the instantiations of these ISAs; `m` holds 36 planes
        // of `plane(cout)`, `tile` sixteen rows of `cout`.
        let src = m.as_ptr().add(i * cout);
        #[allow(unused_mut)]
        let mut c0 = 0;
        #[cfg(target_arch = "x86_64")]
        match REG {
            16 => c0 = avx512::output_tile(src, plane(cout), 0, cout, tile.as_mut_ptr()),
            8 => c0 = avx2::output_tile(src, plane(cout), 0, cout, tile.as_mut_ptr()),
            _ => {}
        }
        portable::output_tile(src, plane(cout), c0, cout, tile.as_mut_ptr());
        // Each row of the tile is up to four neighbouring pixels: one read, one store.
        let cols = T.min(w - T * tx);
        for r in 0..T.min(h - T * ty) {
            let px = (T * ty + r) * w + T * tx;
            let vals = &mut tile[T * r * cout..(T * r + cols) * cout];
            let rs = residual.map(|rs| super::elem::read(k, &rs[px * cout..(px + cols) * cout], res));
            super::elementwise::epilogue(vals, bias, rs, relu);
            Y::store(k, vals, y.slice(px * cout, cols * cout));
        }
    }
}

pub type InputFn<X> = fn(&Kernels, &[X], usize, usize, usize, usize, usize, usize, &[f32], &mut [f32], &mut [f32]);
pub type OutputFn<Y> = unsafe fn(&Kernels, &[f32], usize, usize, usize, usize, usize, usize, &[f32], Option<&[Y]>, bool, SyncPtr<Y>, &mut [f32]);

macro_rules! wino_isa {
    ($input:ident, $output:ident, $feat:literal, $reg:literal) => {
        #[allow(clippy::too_many_arguments)]
        pub(crate) fn $input<X: Elem>(k: &Kernels, x: &[X], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], rows: &mut [f32], v: &mut [f32]) {
            #[target_feature(enable = $feat)]
            #[allow(clippy::too_many_arguments)]
            unsafe fn inner<X: Elem>(k: &Kernels, x: &[X], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], rows: &mut [f32], v: &mut [f32]) {
                input_block::<X, $reg>(k, x, h, w, cin, tw, t0, t1, zeros, rows, v)
            }
            // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
            unsafe { inner(k, x, h, w, cin, tw, t0, t1, zeros, rows, v) }
        }

        /// # Safety
        /// As `output_block`.
        #[target_feature(enable = $feat)]
        #[allow(clippy::too_many_arguments)]
        pub(crate) unsafe fn $output<Y: Elem>(k: &Kernels, m: &[f32], cout: usize, h: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[Y]>, relu: bool, y: SyncPtr<Y>, buf: &mut [f32]) {
            output_block::<Y, $reg>(k, m, cout, h, w, tw, t0, t1, bias, residual, relu, y, buf)
        }
    };
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn wino_input__scalar<X: Elem>(k: &Kernels, x: &[X], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], rows: &mut [f32], v: &mut [f32]) {
    input_block::<X, 0>(k, x, h, w, cin, tw, t0, t1, zeros, rows, v)
}

/// # Safety
/// As `output_block`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn wino_output__scalar<Y: Elem>(k: &Kernels, m: &[f32], cout: usize, h: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[Y]>, relu: bool, y: SyncPtr<Y>, buf: &mut [f32]) {
    output_block::<Y, 0>(k, m, cout, h, w, tw, t0, t1, bias, residual, relu, y, buf)
}

#[cfg(target_arch = "x86_64")]
wino_isa!(wino_input__avx2, wino_output__avx2, "avx2,fma", 8);
#[cfg(target_arch = "x86_64")]
wino_isa!(wino_input__avx512, wino_output__avx512, "avx512f", 16);

/// The transforms, straight from the input rows to the 36 planes and back (on registers
/// in the SIMD modules; generic lanes copied through the stack cost as much as the
/// arithmetic). Each module gives its vector type, `zero`, `add`, `sub`, `mul` by a
/// constant, loads and stores of `min(rest, LANES)` lanes, and whether a partial group is
/// done (`MASKED`) or left to the portable module (AVX2); both functions start at channel
/// `c0` and return the channels done.
macro_rules! transforms {
    ($(#[$attr:meta])*) => {
        /// `Bᵀ d`, one column of six: rows 4 0 -5 0 1 0 / 0 -4 -4 1 1 0 / 0 4 -4 -1 1 0 /
        /// 0 -2 -1 2 1 0 / 0 2 -1 -2 1 0 / 0 4 0 -5 0 1.
        $(#[$attr])*
        unsafe fn bt(d: [V; 6]) -> [V; 6] {
            let a = sub(d[4], mul(d[2], 4.0));
            let b = sub(d[3], mul(d[1], 4.0));
            let c = sub(d[4], d[2]);
            let e = mul(sub(d[3], d[1]), 2.0);
            [
                add(sub(mul(d[0], 4.0), mul(d[2], 5.0)), d[4]),
                add(a, b),
                sub(a, b),
                add(c, e),
                sub(c, e),
                add(sub(mul(d[1], 4.0), mul(d[3], 5.0)), d[5]),
            ]
        }

        /// `Aᵀ m`, one column of six: rows 1 1 1 1 1 0 / 0 1 -1 2 -2 0 / 0 1 1 4 4 0 /
        /// 0 1 -1 8 -8 1.
        $(#[$attr])*
        unsafe fn at(m: [V; 6]) -> [V; 4] {
            let (p, q) = (add(m[1], m[2]), sub(m[1], m[2]));
            let (r, s) = (add(m[3], m[4]), sub(m[3], m[4]));
            [add(add(m[0], p), r), add(q, mul(s, 2.0)), add(p, mul(r, 4.0)), add(add(q, mul(s, 8.0)), m[5])]
        }

        /// `Bᵀ d B` of one tile: `d[r·6 + c]` is input row r, column c (`n` channels);
        /// plane ξ is written at `v + ξ · plane`.
        $(#[$attr])*
        pub(super) unsafe fn input_tile(d: &[&[f32]; 36], mut c0: usize, n: usize, v: *mut f32, plane: usize) -> usize {
            while c0 < n && (MASKED || c0 + LANES <= n) {
                // Columns first (`Bᵀ d`), then each row of the result (`· B`). Plain loops,
                // not `array::from_fn`: a std function is not inlined into a
                // `target_feature` one, and its arrays then go through memory.
                let mut t = [[zero(); 6]; 6];
                for c in 0..6 {
                    let mut col = [zero(); 6];
                    for r in 0..6 {
                        col[r] = ld(d[r * 6 + c].as_ptr().add(c0), n - c0);
                    }
                    let o = bt(col);
                    for r in 0..6 {
                        t[r][c] = o[r];
                    }
                }
                for r in 0..6 {
                    let o = bt(t[r]);
                    for (j, o) in o.into_iter().enumerate() {
                        st(v.add((r * 6 + j) * plane + c0), n - c0, o);
                    }
                }
                c0 += LANES;
            }
            c0.min(n)
        }

        /// `Aᵀ m A` of one tile: plane k at `m + k · plane` (`n` channels); the sixteen
        /// outputs (row-major in the 4×4 tile) to `out + q · n`.
        $(#[$attr])*
        pub(super) unsafe fn output_tile(m: *const f32, plane: usize, mut c0: usize, n: usize, out: *mut f32) -> usize {
            while c0 < n && (MASKED || c0 + LANES <= n) {
                let mut t = [[zero(); 6]; 4];
                for c in 0..6 {
                    let mut col = [zero(); 6];
                    for r in 0..6 {
                        col[r] = ld(m.add((r * 6 + c) * plane + c0), n - c0);
                    }
                    let o = at(col);
                    for r in 0..4 {
                        t[r][c] = o[r];
                    }
                }
                for r in 0..4 {
                    let o = at(t[r]);
                    for (j, o) in o.into_iter().enumerate() {
                        st(out.add((r * 4 + j) * n + c0), n - c0, o);
                    }
                }
                c0 += LANES;
            }
            c0.min(n)
        }
    };
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;
    const LANES: usize = 16;
    const MASKED: bool = true;
    type V = __m512;

    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn mul(a: __m512, c: f32) -> __m512 {
        _mm512_mul_ps(a, _mm512_set1_ps(c))
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn mask(n: usize) -> __mmask16 {
        if n >= 16 { 0xffff } else { (1u32 << n) as u16 - 1 }
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn zero() -> __m512 {
        _mm512_setzero_ps()
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn add(a: __m512, b: __m512) -> __m512 {
        _mm512_add_ps(a, b)
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn sub(a: __m512, b: __m512) -> __m512 {
        _mm512_sub_ps(a, b)
    }
    /// The first `min(rest, 16)` lanes at `p`, zeros after.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn ld(p: *const f32, rest: usize) -> __m512 {
        _mm512_maskz_loadu_ps(mask(rest), p)
    }
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn st(p: *mut f32, rest: usize, v: __m512) {
        _mm512_mask_storeu_ps(p, mask(rest), v)
    }
    transforms!(#[target_feature(enable = "avx512f")]);
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    const LANES: usize = 8;
    const MASKED: bool = false;
    type V = __m256;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn mul(a: __m256, c: f32) -> __m256 {
        _mm256_mul_ps(a, _mm256_set1_ps(c))
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn zero() -> __m256 {
        _mm256_setzero_ps()
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn add(a: __m256, b: __m256) -> __m256 {
        _mm256_add_ps(a, b)
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn sub(a: __m256, b: __m256) -> __m256 {
        _mm256_sub_ps(a, b)
    }
    /// Eight lanes at `p` (whole groups only: the tail is the portable path's).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn ld(p: *const f32, _rest: usize) -> __m256 {
        _mm256_loadu_ps(p)
    }
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn st(p: *mut f32, _rest: usize, v: __m256) {
        _mm256_storeu_ps(p, v)
    }
    transforms!(#[target_feature(enable = "avx2,fma")]);
}

/// 16 lanes in arrays: the scalar ISA's path (the oracle) and the AVX2 tail.
mod portable {
    const LANES: usize = 16;
    const MASKED: bool = true;
    type V = [f32; LANES];

    #[inline(always)]
    fn zero() -> V {
        [0.0; LANES]
    }
    #[inline(always)]
    fn add(mut a: V, b: V) -> V {
        for (x, y) in a.iter_mut().zip(b) {
            *x += y;
        }
        a
    }
    #[inline(always)]
    fn sub(mut a: V, b: V) -> V {
        for (x, y) in a.iter_mut().zip(b) {
            *x -= y;
        }
        a
    }
    #[inline(always)]
    fn mul(mut a: V, c: f32) -> V {
        for x in a.iter_mut() {
            *x *= c;
        }
        a
    }
    #[inline(always)]
    unsafe fn ld(p: *const f32, rest: usize) -> V {
        let mut v = zero();
        std::ptr::copy_nonoverlapping(p, v.as_mut_ptr(), rest.min(LANES));
        v
    }
    #[inline(always)]
    unsafe fn st(p: *mut f32, rest: usize, v: V) {
        std::ptr::copy_nonoverlapping(v.as_ptr(), p, rest.min(LANES));
    }
    transforms!(#[inline(always)]);
}
