//! Winograd F(2×2, 3×3) transforms: the arithmetic written once (`transforms!`) over each
//! ISA's vector type, loads and stores (AVX-512, AVX2, and portable 16-lane arrays, the
//! scalar oracle and the AVX2 tail). No FMA, so every ISA gives the scalar path's bits.
#![allow(non_snake_case)]

use super::elem::Elem;
use super::Kernels;
use crate::engine::threads::SyncPtr;

/// Tiles per task (rows of each of the 16 GEMMs).
pub const TILES: usize = 32;

/// Input transform of tiles `t0..t1` (tile grid `tw` wide) into `v[16][TILES][cin]`;
/// half inputs are widened into `rows` (`32 × cin`: widened, then gathered) first.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn input_block<X: Elem, const REG: usize>(k: &Kernels, x: &[X], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], rows: &mut [f32], v: &mut [f32]) {
    let xf = X::as_f32(x);
    for (i, t) in (t0..t1).enumerate() {
        let (ty, tx) = (t / tw, t % tw);
        let mut off: [Option<usize>; 16] = [None; 16];
        for r in 0..4 {
            let iy = (2 * ty + r) as isize - 1;
            for c in 0..4 {
                let ix = (2 * tx + c) as isize - 1;
                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                    off[r * 4 + c] = Some((iy as usize * w + ix as usize) * cin);
                }
            }
        }
        if xf.is_none() {
            // Gather the 16 positions in the storage type, widen them in one call.
            let (wide, narrow) = rows.split_at_mut(16 * cin);
            let g: &mut [X] = super::elem::view_as(narrow, 16 * cin);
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
        let mut d: [&[f32]; 16] = [zeros; 16];
        for (pos, dp) in d.iter_mut().enumerate() {
            *dp = match (off[pos], xf) {
                (None, _) => zeros,
                (Some(o), Some(xf)) => &xf[o..o + cin],
                (Some(_), None) => &rows[pos * cin..(pos + 1) * cin],
            };
        }
        // SAFETY: REG is set only by the instantiations of these ISAs; every `d[k]` holds
        // `cin` floats and `v` 16 planes of `TILES × cin`.
        unsafe {
            let dst = v.as_mut_ptr().add(i * cin);
            #[allow(unused_mut)]
            let mut c0 = 0;
            #[cfg(target_arch = "x86_64")]
            match REG {
                16 => c0 = avx512::input_tile(&d, 0, cin, dst, TILES * cin),
                8 => c0 = avx2::input_tile(&d, 0, cin, dst, TILES * cin),
                _ => {}
            }
            portable::input_tile(&d, c0, cin, dst, TILES * cin);
        }
    }
}

/// Output transform of `m[16][TILES][cout]` for tiles `t0..t1`, plus bias, residual, ReLU;
/// each 2×2 tile goes through `buf` (`6 × cout`) and is stored row by row.
///
/// # Safety
/// `y` points at the `[h·w × cout]` output and no other thread writes these tiles' pixels.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn output_block<Y: Elem, const REG: usize>(k: &Kernels, m: &[f32], cout: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[Y]>, relu: bool, y: SyncPtr<Y>, buf: &mut [f32]) {
    let (tile, res) = buf.split_at_mut(4 * cout);
    for (i, t) in (t0..t1).enumerate() {
        let (ty, tx) = (t / tw, t % tw);
        // SAFETY: REG is set only by the instantiations of these ISAs; `m` holds 16 planes
        // of `TILES × cout`, `tile` four rows of `cout`.
        let src = m.as_ptr().add(i * cout);
        #[allow(unused_mut)]
        let mut c0 = 0;
        #[cfg(target_arch = "x86_64")]
        match REG {
            16 => c0 = avx512::output_tile(src, TILES * cout, 0, cout, tile.as_mut_ptr()),
            8 => c0 = avx2::output_tile(src, TILES * cout, 0, cout, tile.as_mut_ptr()),
            _ => {}
        }
        portable::output_tile(src, TILES * cout, c0, cout, tile.as_mut_ptr());
        // Each row of the 2×2 tile is two neighbouring pixels: one read, one store.
        for r in 0..2 {
            let px = (2 * ty + r) * w + 2 * tx;
            let vals = &mut tile[2 * r * cout..2 * (r + 1) * cout];
            for px_vals in vals.chunks_exact_mut(cout) {
                for (v, b) in px_vals.iter_mut().zip(bias) {
                    *v += b;
                }
            }
            if let Some(rs) = residual {
                let rs = super::elem::read(k, &rs[px * cout..(px + 2) * cout], res);
                for (v, b) in vals.iter_mut().zip(rs) {
                    *v += b;
                }
            }
            if relu {
                for v in vals.iter_mut() {
                    *v = v.max(0.0);
                }
            }
            Y::store(k, vals, y.slice(px * cout, 2 * cout));
        }
    }
}

pub type InputFn<X> = fn(&Kernels, &[X], usize, usize, usize, usize, usize, usize, &[f32], &mut [f32], &mut [f32]);
pub type OutputFn<Y> = unsafe fn(&Kernels, &[f32], usize, usize, usize, usize, usize, &[f32], Option<&[Y]>, bool, SyncPtr<Y>, &mut [f32]);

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
        pub(crate) unsafe fn $output<Y: Elem>(k: &Kernels, m: &[f32], cout: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[Y]>, relu: bool, y: SyncPtr<Y>, buf: &mut [f32]) {
            output_block::<Y, $reg>(k, m, cout, w, tw, t0, t1, bias, residual, relu, y, buf)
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
pub(crate) unsafe fn wino_output__scalar<Y: Elem>(k: &Kernels, m: &[f32], cout: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[Y]>, relu: bool, y: SyncPtr<Y>, buf: &mut [f32]) {
    output_block::<Y, 0>(k, m, cout, w, tw, t0, t1, bias, residual, relu, y, buf)
}

#[cfg(target_arch = "x86_64")]
wino_isa!(wino_input__avx2, wino_output__avx2, "avx2,fma", 8);
#[cfg(target_arch = "x86_64")]
wino_isa!(wino_input__avx512, wino_output__avx512, "avx512f", 16);

/// The transforms, straight from the input rows to the 16 planes and back (on registers
/// in the SIMD modules; generic lanes copied through the stack cost as much as the
/// arithmetic). Each module gives its vector type, `zero`, `add`, `sub`, loads and stores
/// of `min(rest, LANES)` lanes, and whether a partial group is done (`MASKED`) or left to
/// the portable module (AVX2); both functions start at channel `c0` and return the
/// channels done.
macro_rules! transforms {
    ($(#[$attr:meta])*) => {
        /// `Bᵀ d B` of one tile: `d[r·4 + c]` is input row r, column c (`n` channels);
        /// plane ξ is written at `v + ξ · plane`.
        $(#[$attr])*
        pub(super) unsafe fn input_tile(d: &[&[f32]; 16], mut c0: usize, n: usize, v: *mut f32, plane: usize) -> usize {
            while c0 < n && (MASKED || c0 + LANES <= n) {
                // Plain loops, not `array::from_fn`: a std function is not inlined into a
                // `target_feature` one, and its arrays then go through memory.
                let mut e = [zero(); 16];
                for k in 0..16 {
                    e[k] = ld(d[k].as_ptr().add(c0), n - c0);
                }
                let mut r = [zero(); 16];
                for c in 0..4 {
                    r[c] = sub(e[c], e[8 + c]);
                    r[4 + c] = add(e[4 + c], e[8 + c]);
                    r[8 + c] = sub(e[8 + c], e[4 + c]);
                    r[12 + c] = sub(e[4 + c], e[12 + c]);
                }
                for row in 0..4 {
                    let q = &r[row * 4..row * 4 + 4];
                    let o = [sub(q[0], q[2]), add(q[1], q[2]), sub(q[2], q[1]), sub(q[1], q[3])];
                    for (j, o) in o.into_iter().enumerate() {
                        st(v.add((row * 4 + j) * plane + c0), n - c0, o);
                    }
                }
                c0 += LANES;
            }
            c0.min(n)
        }

        /// `Aᵀ m A` of one tile: plane k at `m + k · plane` (`n` channels); the four
        /// outputs (row-major in the 2×2 tile) to `out + q · n`.
        $(#[$attr])*
        pub(super) unsafe fn output_tile(m: *const f32, plane: usize, mut c0: usize, n: usize, out: *mut f32) -> usize {
            while c0 < n && (MASKED || c0 + LANES <= n) {
                let mut g = [zero(); 16];
                for k in 0..16 {
                    g[k] = ld(m.add(k * plane + c0), n - c0);
                }
                let mut t0 = [zero(); 4];
                let mut t1 = [zero(); 4];
                for c in 0..4 {
                    t0[c] = add(add(g[c], g[4 + c]), g[8 + c]);
                    t1[c] = sub(sub(g[4 + c], g[8 + c]), g[12 + c]);
                }
                let o = [add(add(t0[0], t0[1]), t0[2]), sub(sub(t0[1], t0[2]), t0[3]), add(add(t1[0], t1[1]), t1[2]), sub(sub(t1[1], t1[2]), t1[3])];
                for (q, o) in o.into_iter().enumerate() {
                    st(out.add(q * n + c0), n - c0, o);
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
