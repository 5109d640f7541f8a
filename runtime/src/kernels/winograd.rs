//! Winograd F(2×2, 3×3) transforms, 16 channels at a time in fixed-size lanes; written once
//! and compiled per ISA (`target_feature`) so that LLVM vectorises the lanes. No FMA, so
//! every ISA gives the scalar path's bits.
#![allow(non_snake_case)]

use crate::engine::threads::SyncPtr;

/// Tiles per task (rows of each of the 16 GEMMs).
pub const TILES: usize = 32;

const LANES: usize = 16;
type Lanes = [f32; LANES];

#[inline(always)]
fn add(a: &Lanes, b: &Lanes) -> Lanes {
    std::array::from_fn(|l| a[l] + b[l])
}

#[inline(always)]
fn sub(a: &Lanes, b: &Lanes) -> Lanes {
    std::array::from_fn(|l| a[l] - b[l])
}

/// `Bᵀ d B` on 16 channels: `d[r·4 + c]` is input row r, column c.
#[inline(always)]
fn input_tile(d: &[Lanes; 16]) -> [Lanes; 16] {
    let mut r = [[0f32; LANES]; 16];
    for c in 0..4 {
        r[c] = sub(&d[c], &d[8 + c]);
        r[4 + c] = add(&d[4 + c], &d[8 + c]);
        r[8 + c] = sub(&d[8 + c], &d[4 + c]);
        r[12 + c] = sub(&d[4 + c], &d[12 + c]);
    }
    let mut v = [[0f32; LANES]; 16];
    for row in 0..4 {
        let q = &r[row * 4..row * 4 + 4];
        v[row * 4] = sub(&q[0], &q[2]);
        v[row * 4 + 1] = add(&q[1], &q[2]);
        v[row * 4 + 2] = sub(&q[2], &q[1]);
        v[row * 4 + 3] = sub(&q[1], &q[3]);
    }
    v
}

/// `Aᵀ m A` on 16 channels: the 2×2 outputs, row-major.
#[inline(always)]
fn output_tile(m: &[Lanes; 16]) -> [Lanes; 4] {
    let mut t0 = [[0f32; LANES]; 4];
    let mut t1 = [[0f32; LANES]; 4];
    for c in 0..4 {
        t0[c] = add(&add(&m[c], &m[4 + c]), &m[8 + c]);
        t1[c] = sub(&sub(&m[4 + c], &m[8 + c]), &m[12 + c]);
    }
    [
        add(&add(&t0[0], &t0[1]), &t0[2]),
        sub(&sub(&t0[1], &t0[2]), &t0[3]),
        add(&add(&t1[0], &t1[1]), &t1[2]),
        sub(&sub(&t1[1], &t1[2]), &t1[3]),
    ]
}

/// Input transform of tiles `t0..t1` (tile grid `tw` wide) into `v[16][TILES][cin]`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn input_block(x: &[f32], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], v: &mut [f32]) {
    for (i, t) in (t0..t1).enumerate() {
        let (ty, tx) = (t / tw, t % tw);
        let mut d: [&[f32]; 16] = [zeros; 16];
        for r in 0..4 {
            let iy = (2 * ty + r) as isize - 1;
            for c in 0..4 {
                let ix = (2 * tx + c) as isize - 1;
                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                    let o = (iy as usize * w + ix as usize) * cin;
                    d[r * 4 + c] = &x[o..o + cin];
                }
            }
        }
        let mut c0 = 0;
        while c0 < cin {
            let n = LANES.min(cin - c0);
            let mut e = [[0f32; LANES]; 16];
            for k in 0..16 {
                e[k][..n].copy_from_slice(&d[k][c0..c0 + n]);
            }
            let out = input_tile(&e);
            for (xi, o) in out.iter().enumerate() {
                let dst = (xi * TILES + i) * cin + c0;
                v[dst..dst + n].copy_from_slice(&o[..n]);
            }
            c0 += n;
        }
    }
}

/// Output transform of `m[16][TILES][cout]` for tiles `t0..t1`, plus bias, residual, ReLU.
///
/// # Safety
/// `y` points at the `[h·w × cout]` output and no other thread writes these tiles' pixels.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn output_block(m: &[f32], cout: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[f32]>, relu: bool, y: SyncPtr) {
    for (i, t) in (t0..t1).enumerate() {
        let (ty, tx) = (t / tw, t % tw);
        let mut c0 = 0;
        while c0 < cout {
            let n = LANES.min(cout - c0);
            let mut g = [[0f32; LANES]; 16];
            for (k, gk) in g.iter_mut().enumerate() {
                let src = (k * TILES + i) * cout + c0;
                gk[..n].copy_from_slice(&m[src..src + n]);
            }
            let out = output_tile(&g);
            for (q, o) in out.iter().enumerate() {
                let px = (2 * ty + q / 2) * w + 2 * tx + q % 2;
                let mut vals = *o;
                for l in 0..n {
                    vals[l] += bias[c0 + l];
                }
                if let Some(res) = residual {
                    for l in 0..n {
                        vals[l] += res[px * cout + c0 + l];
                    }
                }
                if relu {
                    for v in vals.iter_mut() {
                        *v = v.max(0.0);
                    }
                }
                y.slice(px * cout + c0, n).copy_from_slice(&vals[..n]);
            }
            c0 += n;
        }
    }
}

pub type InputFn = fn(&[f32], usize, usize, usize, usize, usize, usize, &[f32], &mut [f32]);
pub type OutputFn = unsafe fn(&[f32], usize, usize, usize, usize, usize, &[f32], Option<&[f32]>, bool, SyncPtr);

macro_rules! wino_isa {
    ($input:ident, $output:ident, $feat:literal) => {
        #[allow(clippy::too_many_arguments)]
        pub(crate) fn $input(x: &[f32], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], v: &mut [f32]) {
            #[target_feature(enable = $feat)]
            #[allow(clippy::too_many_arguments)]
            unsafe fn inner(x: &[f32], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], v: &mut [f32]) {
                input_block(x, h, w, cin, tw, t0, t1, zeros, v)
            }
            // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
            unsafe { inner(x, h, w, cin, tw, t0, t1, zeros, v) }
        }

        /// # Safety
        /// As `output_block`.
        #[target_feature(enable = $feat)]
        #[allow(clippy::too_many_arguments)]
        pub(crate) unsafe fn $output(m: &[f32], cout: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[f32]>, relu: bool, y: SyncPtr) {
            output_block(m, cout, w, tw, t0, t1, bias, residual, relu, y)
        }
    };
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn wino_input_f32__scalar(x: &[f32], h: usize, w: usize, cin: usize, tw: usize, t0: usize, t1: usize, zeros: &[f32], v: &mut [f32]) {
    input_block(x, h, w, cin, tw, t0, t1, zeros, v)
}

/// # Safety
/// As `output_block`.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn wino_output_f32__scalar(m: &[f32], cout: usize, w: usize, tw: usize, t0: usize, t1: usize, bias: &[f32], residual: Option<&[f32]>, relu: bool, y: SyncPtr) {
    output_block(m, cout, w, tw, t0, t1, bias, residual, relu, y)
}

#[cfg(target_arch = "x86_64")]
wino_isa!(wino_input_f32__avx2, wino_output_f32__avx2, "avx2,fma");
#[cfg(target_arch = "x86_64")]
wino_isa!(wino_input_f32__avx512, wino_output_f32__avx512, "avx512f");
