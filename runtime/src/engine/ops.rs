//! Layer ops built from the kernels: every op splits its output into tasks of fixed size
//! (never sized by the thread count), so results are identical for any number of threads.
//!
//! Buffers are of the engine's storage type (f32, or half in the f16 variant); every op
//! widens what it reads into f32 blocks, computes in f32 and rounds what it stores.

use super::pack::{Conv, Linear, NormW, SLinear};
use super::threads::{PerThread, SyncPtr, Threads};
use crate::kernels::elem::{read, view_as, Elem};
use crate::kernels::{elementwise::{exp_f32, Tap}, pack_b_transposed, packed_len, Buf, Gemm, Kernels, Panels};
use sam_spec::Upsample;

/// Per-thread f32 staging for the ops that read or write half buffers.
pub type Stage = PerThread<Buf<f32>>;

/// Rows per task for token-wise ops.
pub const ROWS: usize = 64;
/// Query rows per attention task and keys per tile (384: the 1152 latent keys of sam's
/// self and output cross-attention in three whole tiles; 256 left a 128-key fifth).
pub const BQ: usize = 64;
pub const BK: usize = 384;
/// Query blocks per attention task: each key/value tile serves all of them while it is in
/// L2 (sam's input cross-attention streams 4.9 MB of keys and values per head: from L3
/// once per block before).
pub const GQ: usize = 4;
/// Output pixels per convolution task.
pub const PIX: usize = 64;

/// `y[m × n] = x[m × k] · Wᵀ + b` (stride `ldx` / `ldy`).
#[allow(clippy::too_many_arguments)]
pub fn linear<W: Elem, X: Elem, Y: Elem>(kern: &Kernels, th: &Threads, lin: &Linear<W>, x: &[X], ldx: usize, m: usize, y: &mut [Y], ldy: usize, stage: &Stage) {
    // (Here and below: the tasks write through raw pointers, so a short output is
    // refused before, not written past.)
    assert!(m == 0 || y.len() >= (m - 1) * ldy + lin.n, "linear: output too short for {m} rows");
    let yp = SyncPtr::new(y);
    let ylen = y.len();
    th.run(m.div_ceil(ROWS), &|t, slot| {
        let (r0, r1) = (t * ROWS, ((t + 1) * ROWS).min(m));
        // SAFETY: task t owns rows r0..r1 of y, and its slot's staging.
        let yt = unsafe { yp.slice(r0 * ldy, (ylen - r0 * ldy).min((r1 - r0) * ldy)) };
        let buf = unsafe { stage.get(slot) };
        linear_rows(kern, lin, &x[r0 * ldx..], ldx, r1 - r0, yt, ldy, buf);
    });
}

/// Single-threaded [`linear`] on a block of rows; `buf` holds the widened rows (half `X`)
/// and the f32 output block (half `Y`): up to `m · (k + n)` floats.
#[allow(clippy::too_many_arguments)]
pub fn linear_rows<W: Elem, X: Elem, Y: Elem>(kern: &Kernels, lin: &Linear<W>, x: &[X], ldx: usize, m: usize, y: &mut [Y], ldy: usize, buf: &mut [f32]) {
    let (k, n) = (lin.k, lin.n);
    let (xa, cbuf) = buf.split_at_mut(if X::IS_F32 { 0 } else { m * k });
    let (a, lda): (&[f32], usize) = match X::as_f32(x) {
        Some(xf) => (xf, ldx),
        None => {
            for r in 0..m {
                X::load(kern, &x[r * ldx..r * ldx + k], &mut xa[r * k..(r + 1) * k]);
            }
            (xa, k)
        }
    };
    let add_bias = |row: &mut [f32]| row.iter_mut().zip(&lin.bias).for_each(|(v, b)| *v += b);
    let gemm = (kern.linear_gemm)(k, kern.gemm);
    let run = |c: &mut [f32], ldc: usize| match &lin.bf16 {
        Some(b) => kern.bf16.run(m, a, lda, b, c, ldc, false),
        None => gemm.run(m, a, lda, lin.panels(), c, ldc, false),
    };
    match Y::as_f32_mut(y) {
        Some(yf) => {
            run(yf, ldy);
            (0..m).for_each(|r| add_bias(&mut yf[r * ldy..r * ldy + n]));
        }
        None => {
            let c = &mut cbuf[..m * n];
            run(c, n);
            for (r, row) in c.chunks_exact_mut(n).enumerate() {
                add_bias(row);
                Y::store(kern, row, &mut y[r * ldy..r * ldy + n]);
            }
        }
    }
}

/// Structured linear on a block of rows: each output half from the input halves it keeps.
pub fn slinear_rows<W: Elem, X: Elem, Y: Elem>(kern: &Kernels, s: &SLinear<W>, x: &[X], m: usize, y: &mut [Y], buf: &mut [f32]) {
    for h in &s.halves {
        linear_rows(kern, &h.lin, &x[h.in_off..], s.inp, m, &mut y[h.out_off..], s.out, buf);
    }
}

pub fn slinear<W: Elem, X: Elem, Y: Elem>(kern: &Kernels, th: &Threads, s: &SLinear<W>, x: &[X], m: usize, y: &mut [Y], stage: &Stage) {
    assert!(y.len() >= m * s.out, "slinear: output too short for {m} rows");
    let yp = SyncPtr::new(y);
    th.run(m.div_ceil(ROWS), &|t, slot| {
        let (r0, r1) = (t * ROWS, ((t + 1) * ROWS).min(m));
        // SAFETY: task t owns rows r0..r1 of y, and its slot's staging.
        let yt = unsafe { yp.slice(r0 * s.out, (r1 - r0) * s.out) };
        let buf = unsafe { stage.get(slot) };
        slinear_rows(kern, s, &x[r0 * s.inp..r1 * s.inp], r1 - r0, yt, buf);
    });
}

/// LayerNorm of each row (split: each half on its own).
pub fn norm_rows(kern: &Kernels, n: &NormW, x: &mut [f32], d: usize, eps: f32) {
    for row in x.chunks_exact_mut(d) {
        match n {
            NormW::Split { vis, pos } => {
                let (a, b) = row.split_at_mut(d / 2);
                (kern.layer_norm)(a, &vis.0, &vis.1, eps);
                (kern.layer_norm)(b, &pos.0, &pos.1, eps);
            }
            NormW::Full { w, b } => (kern.layer_norm)(row, w, b, eps),
        }
    }
}

/// Pack `B[k × n]` given element by element (`at(kk, j)`), panels of `nr`.
pub fn pack_with<T: Copy + Default>(dst: &mut [T], k: usize, n: usize, nr: usize, at: impl Fn(usize, usize) -> T) {
    for p in 0..n.div_ceil(nr) {
        let cols = nr.min(n - p * nr);
        for kk in 0..k {
            let row = &mut dst[(p * k + kk) * nr..(p * k + kk + 1) * nr];
            for (j, v) in row.iter_mut().enumerate() {
                *v = if j < cols { at(kk, p * nr + j) } else { T::default() };
            }
        }
    }
}

/// Per-head packing of keys (`Kᵀ`, k = dh) and of half-major values (k = keys).
pub fn pack_heads<T: Copy + Default + Send + Sync>(
    kern: &Kernels,
    th: &Threads,
    kproj: &[T],
    vproj: &[T],
    nk: usize,
    d: usize,
    heads: usize,
    kp: &mut [T],
    vp: &mut [T],
) {
    let (dh, nr) = (d / heads, kern.gemm.nr);
    let (klen, vlen) = (packed_len(dh, nk, nr), packed_len(nk, dh, nr));
    assert!(kp.len() >= heads * klen && vp.len() >= heads * vlen, "pack_heads: packings too short for {nk} keys");
    let (kptr, vptr) = (SyncPtr::new(kp), SyncPtr::new(vp));
    th.run(2 * heads, &|t, _| {
        let h = t / 2;
        if t % 2 == 0 {
            // SAFETY: task (h, keys) owns head h's key panels.
            let dst = unsafe { kptr.slice(h * klen, klen) };
            pack_b_transposed(dst, &kproj[h * dh..], dh, nk, d, nr);
        } else {
            // SAFETY: task (h, values) owns head h's value panels.
            let dst = unsafe { vptr.slice(h * vlen, vlen) };
            let half = dh / 2;
            pack_with(dst, nk, dh, nr, |kk, j| {
                let col = if j < half { h * half + j } else { d / 2 + h * half + j - half };
                vproj[kk * d + col]
            });
        }
    });
}

/// Floats of the per-head packings for `nk` keys.
pub fn heads_len(kern: &Kernels, nk: usize, d: usize, heads: usize) -> (usize, usize) {
    let (dh, nr) = (d / heads, kern.gemm.nr);
    (heads * packed_len(dh, nk, nr), heads * packed_len(nk, dh, nr))
}

/// Per-thread attention scratch (`qb`: a widened query block, `ob`: one output row's half).
pub struct AttnScratch {
    s: Buf<f32>,
    o: Buf<f32>,
    m: Buf<f32>,
    l: Buf<f32>,
    qb: Buf<f32>,
    ob: Buf<f32>,
    /// With `Kernels::bf16_attention`: one key tile's keys and values as bf16 pairs, and two
    /// widened half panel rows.
    kb: Buf<u32>,
    vb: Buf<u32>,
    wide: Buf<f32>,
}

impl AttnScratch {
    pub fn new(dh: usize) -> Self {
        let rows = GQ * BQ;
        let nr = crate::kernels::bf16::NR;
        AttnScratch {
            s: Buf::zeroed(BQ * BK),
            o: Buf::zeroed(rows * dh),
            m: Buf::zeroed(rows),
            l: Buf::zeroed(rows),
            qb: Buf::zeroed(rows * dh),
            ob: Buf::zeroed(dh),
            kb: Buf::zeroed(BK.div_ceil(nr) * dh.div_ceil(2) * nr),
            vb: Buf::zeroed(dh.div_ceil(nr) * BK.div_ceil(2) * nr),
            wide: Buf::zeroed(2 * nr),
        }
    }
}

/// Panel rows `r` and `r + 1` of `pan` (32 wide) as bf16 pairs into `dst` (row `r + 1`
/// zero past the panel's depth); half rows are widened through `wide` first, f32 ones read
/// in place.
fn pair_rows<P: Elem>(kern: &Kernels, pan: &[P], r: usize, k: usize, dst: &mut [u32], wide: &mut [f32]) {
    let nr = crate::kernels::bf16::NR;
    let (lo, hi) = wide.split_at_mut(nr);
    let row = |i: usize, out: &'_ mut [f32]| -> *const f32 {
        if i >= k {
            out.fill(0.0);
            return out.as_ptr();
        }
        let src = &pan[i * nr..(i + 1) * nr];
        match P::as_f32(src) {
            Some(f) => f.as_ptr(),
            None => {
                P::load(kern, src, out);
                out.as_ptr()
            }
        }
    };
    let (a, b) = (row(r, lo), row(r + 1, hi));
    // SAFETY: a, b (rows of pan or of wide) and dst hold nr values each; the function matches
    // the CPU (`detect`).
    unsafe { (kern.bf16.pairs)(a, b, dst.as_mut_ptr(), nr) };
}

/// Every panel of `pan` (32 wide) as bf16 pairs into `dst`, laid out as
/// `bf16::Bf16Panels` of its `k × n` (panel p's pair row j at `(p · k.div_ceil(2) + j) · 32`).
fn pair_panels<P: Elem>(kern: &Kernels, pan: Panels<'_, P>, dst: &mut [u32], wide: &mut [f32]) {
    let nr = crate::kernels::bf16::NR;
    let pairs = pan.k.div_ceil(2);
    for p in 0..pan.n.div_ceil(nr) {
        let rows = &pan.data[p * pan.stride..p * pan.stride + pan.k * nr];
        for j in 0..pairs {
            pair_rows(kern, rows, 2 * j, pan.k, &mut dst[(p * pairs + j) * nr..(p * pairs + j + 1) * nr], wide);
        }
    }
}

/// A size either fixed at compile time (the generated, specialised kernels) or not.
pub trait Dim: Copy + Sync {
    fn get(self) -> usize;
}

/// A compile-time size: loops over it have constant trip counts.
#[derive(Clone, Copy)]
pub struct Const<const N: usize>;
impl<const N: usize> Dim for Const<N> {
    #[inline(always)]
    fn get(self) -> usize {
        N
    }
}

/// A run-time size.
#[derive(Clone, Copy)]
pub struct Dyn(pub usize);
impl Dim for Dyn {
    #[inline(always)]
    fn get(self) -> usize {
        self.0
    }
}

/// Multi-head attention with an online softmax over key tiles: the queries × keys score
/// matrix never exists beyond one `BQ × BK` tile. `q` is pre-scaled by `1/sqrt(dh)`;
/// `out` is half-major `[nq × d]` like the values. The generic entry point; the generated
/// code calls [`attention_with`] with the head width fixed.
#[allow(clippy::too_many_arguments)]
pub fn attention<Q: Elem, P: Elem, O: Elem>(
    kern: &Kernels,
    th: &Threads,
    q: &[Q],
    nq: usize,
    d: usize,
    heads: usize,
    kp: &[P],
    vp: &[P],
    nk: usize,
    out: &mut [O],
    scratch: &PerThread<AttnScratch>,
) {
    attention_with(kern, th, q, nq, d, heads, kp, vp, nk, out, scratch, Dyn(d / heads), kern.gemm)
}

/// [`attention`] with the head width `dh` as a [`Dim`] and the score tile's GEMM `qk` (of
/// the engine's ISA; depth-specialised microkernels in generated code). Queries `Q`, key
/// and value panels `P` and the output `O` are each f32 or half.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub fn attention_with<Q: Elem, P: Elem, O: Elem, H: Dim>(
    kern: &Kernels,
    th: &Threads,
    q: &[Q],
    nq: usize,
    d: usize,
    heads: usize,
    kp: &[P],
    vp: &[P],
    nk: usize,
    out: &mut [O],
    scratch: &PerThread<AttnScratch>,
    head_dim: H,
    qk: Gemm,
) {
    let (dh, nr) = (head_dim.get(), kern.gemm.nr);
    assert_eq!(dh * heads, d, "head width");
    assert!(out.len() >= nq * d, "attention: output too short for {nq} queries");
    let (klen, vlen) = (packed_len(dh, nk, nr), packed_len(nk, dh, nr));
    let groups = nq.div_ceil(BQ * GQ);
    let optr = SyncPtr::new(out);
    th.run(heads * groups, &|t, slot| {
        // Query-group major: a group's query and output rows serve all heads while they
        // are in cache (19,200-query output CA: +10%); within a task, each key/value tile
        // serves the group's blocks in turn. A row's arithmetic is the same either way.
        let (h, g) = (t % heads, t / heads);
        let (g0, grows) = (g * GQ * BQ, (GQ * BQ).min(nq - g * GQ * BQ));
        // SAFETY: one task per slot at a time.
        let sc = unsafe { scratch.get(slot) };
        let AttnScratch { s, o, m, l, qb, ob, kb, vb, wide } = sc;
        let (qa, lda): (&[f32], usize) = match Q::as_f32(q) {
            Some(qf) => (&qf[g0 * d + h * dh..], d),
            None => {
                for r in 0..grows {
                    let src = (g0 + r) * d + h * dh;
                    Q::load(kern, &q[src..src + dh], &mut qb[r * dh..(r + 1) * dh]);
                }
                (&qb[..], dh)
            }
        };
        m[..grows].fill(f32::NEG_INFINITY);
        l[..grows].fill(0.0);
        o[..grows * dh].fill(0.0);
        let kpan = Panels::new(&kp[h * klen..(h + 1) * klen], dh, nk, nr);
        let vpan = Panels::new(&vp[h * vlen..(h + 1) * vlen], nk, dh, nr);
        // (The pairs are read 32 wide: only a 32-wide tile's panels qualify.)
        let bf = kern.bf16_attention && nr == crate::kernels::bf16::NR;
        for k0 in (0..nk).step_by(BK) {
            let kn = BK.min(nk - k0);
            if bf {
                // The tile's keys and values as bf16 pairs, once for all of the group's blocks.
                pair_panels(kern, kpan.cols(k0, kn), kb, wide);
                pair_panels(kern, vpan.rows(k0, kn), vb, wide);
            }
            for b0 in (0..grows).step_by(BQ) {
                let rows = BQ.min(grows - b0);
                if bf {
                    kern.bf16.run_on(rows, &qa[b0 * lda..], lda, kb, dh, kn, s, BK, false);
                } else {
                    qk.run(rows, &qa[b0 * lda..], lda, kpan.cols(k0, kn), s, BK, false);
                }
                for r in 0..rows {
                    let (row, i) = (&mut s[r * BK..r * BK + kn], b0 + r);
                    let mx = (kern.row_max)(row);
                    // Rescale only when the running maximum grows (after the first tiles it
                    // rarely does): otherwise the factor is exp(0) = 1 exactly, a no-op.
                    if mx > m[i] {
                        let corr = exp_f32(m[i] - mx);
                        l[i] *= corr;
                        m[i] = mx;
                        for v in &mut o[i * dh..(i + 1) * dh] {
                            *v *= corr;
                        }
                    }
                    l[i] += (kern.exp_sub_sum)(row, m[i]);
                }
                if bf {
                    kern.bf16.run_on(rows, s, BK, vb, kn, dh, &mut o[b0 * dh..], dh, true);
                } else {
                    kern.gemm.run(rows, s, BK, vpan.rows(k0, kn), &mut o[b0 * dh..], dh, true);
                }
            }
        }
        let half = dh / 2;
        for r in 0..grows {
            let inv = 1.0 / l[r];
            // SAFETY: task (h, g) owns head h's columns of rows g0..g0+grows.
            let dst = unsafe { optr.slice((g0 + r) * d, d) };
            for (v, &x) in ob.iter_mut().zip(&o[r * dh..(r + 1) * dh]) {
                *v = x * inv;
            }
            O::store(kern, &ob[..half], &mut dst[h * half..(h + 1) * half]);
            O::store(kern, &ob[half..], &mut dst[d / 2 + h * half..d / 2 + (h + 1) * half]);
        }
    });
}

/// Convolution (BatchNorm folded) + optional residual + ReLU, NHWC, as an implicit GEMM
/// over tasks of up to `PIX` output pixels of one output row; the whole-image im2col never
/// exists. With an f32 input, a kernel row of the task's pixels is read in place (one
/// contiguous run per pixel, `stride · cin` apart: a grouped GEMM over the kernel rows that
/// fall inside the image); only pixels whose window leaves the image at the left or right
/// are gathered, with zeros. A half input is gathered, then widened.
#[allow(clippy::too_many_arguments)]
pub fn conv<W: Elem, X: Elem, Y: Elem>(
    kern: &Kernels,
    th: &Threads,
    c: &Conv<W>,
    x: &[X],
    h: usize,
    w: usize,
    y: &mut [Y],
    residual: Option<&[Y]>,
    relu: bool,
    scratch: &PerThread<Buf<f32>>,
) {
    if let Some(wg) = &c.wino {
        return wg.run(kern, th, x, h, w, &c.lin.bias, y, residual, relu, scratch);
    }
    let (ho, wo) = (h / c.stride, w / c.stride);
    let (k, cin, cout, ks, st) = (c.lin.k, c.cin, c.cout, c.kernel, c.stride);
    let pad = ks / 2;
    let kg = ks * cin;
    // Output columns whose window stays inside the image horizontally.
    let (in_lo, in_hi) = ((pad.div_ceil(st)).min(wo), if w + pad >= ks { ((w + pad - ks) / st + 1).min(wo) } else { 0 });
    let segs = wo.div_ceil(PIX);
    // The spec's generated GEMMs for a gathered window and a kernel row read in place.
    let (gemm_win, gemm_row) = ((kern.conv_gemm)(k, kern.gemm), (kern.conv_gemm)(kg, kern.gemm));
    assert!(y.len() >= ho * wo * cout, "conv: output too short for {ho}x{wo}x{cout}");
    let yp = SyncPtr::new(y);
    th.run(ho * segs, &|t, slot| {
        let (oy, x0) = (t / segs, (t % segs) * PIX);
        let n = PIX.min(wo - x0);
        let p0 = oy * wo + x0;
        // SAFETY: task t owns output pixels p0..p0+n; one task per slot at a time.
        let yt = unsafe { yp.slice(p0 * cout, n * cout) };
        let buf = unsafe { scratch.get(slot) };
        let (patches, rest) = buf.split_at_mut(PIX * k);
        let (gathered, rest) = rest.split_at_mut(PIX * k);
        let (tile, resbuf) = rest.split_at_mut(PIX * cout);
        // Kernel rows inside the image.
        let iy0 = (oy * st) as isize - pad as isize;
        let (ky0, ky1) = ((-iy0).max(0) as usize, ((h as isize - iy0).max(0) as usize).min(ks));
        // The task's in-place columns i0..i1 (f32 input only); the rest are gathered.
        let xf = X::as_f32(x);
        let (i0, i1) = match xf {
            Some(_) => (in_lo.clamp(x0, x0 + n) - x0, in_hi.clamp(in_lo.clamp(x0, x0 + n), x0 + n) - x0),
            None => (0, 0),
        };
        // Gathers the patches of columns x0+a..x0+b into `patches` (widened to f32).
        let gather = |a: usize, b: usize, patches: &mut [f32], gathered: &mut [f32]| {
            let nb = b - a;
            let g: &mut [X] = if X::IS_F32 { view_as(patches, nb * k) } else { view_as(gathered, nb * k) };
            for (i, ox) in (x0 + a..x0 + b).enumerate() {
                let row = &mut g[i * k..(i + 1) * k];
                // The window's columns inside the image, kx0..kx1: one contiguous run of
                // each kernel row (NHWC), zeros around it.
                let ix0 = (ox * st) as isize - pad as isize;
                let (kx0, kx1) = ((-ix0).max(0) as usize, ((w as isize - ix0).max(0) as usize).min(ks));
                for ky in 0..ks {
                    let iy = (oy * st + ky) as isize - pad as isize;
                    let dst = &mut row[ky * kg..(ky + 1) * kg];
                    if iy < 0 || iy as usize >= h || kx0 >= kx1 {
                        dst.fill(X::default());
                        continue;
                    }
                    dst[..kx0 * cin].fill(X::default());
                    dst[kx1 * cin..].fill(X::default());
                    let s = (iy as usize * w + (ix0 + kx0 as isize) as usize) * cin;
                    dst[kx0 * cin..kx1 * cin].copy_from_slice(&x[s..s + (kx1 - kx0) * cin]);
                }
            }
            if !X::IS_F32 {
                X::load(kern, &view_as::<X>(gathered, nb * k)[..], &mut patches[..nb * k]);
            }
        };
        let res = residual.map(|r| read(kern, &r[p0 * cout..(p0 + n) * cout], resbuf));
        let out: &mut [f32] = match Y::as_f32_mut(yt) {
            Some(yf) => yf,
            None => &mut tile[..n * cout],
        };
        let pan = c.lin.panels();
        for (a, b) in [(0, i0), (i1, n)] {
            if b > a {
                gather(a, b, patches, gathered);
                gemm_win.run(b - a, &patches[..(b - a) * k], k, pan, &mut out[a * cout..], cout, false);
            }
        }
        if let Some(xf) = xf.filter(|_| i1 > i0) {
            let base = ((iy0 + ky0 as isize) as usize * w + (x0 + i0) * st - pad) * cin;
            let groups = ky1 - ky0;
            // The task's input rows are first touched here; a row tile spans more than a
            // 4 KiB page (12 pixels · stride · cin floats), where the hardware prefetcher
            // stops, so fetch them all up front with many misses in flight.
            let span = ((i1 - i0 - 1) * st + ks) * cin;
            for g in 0..groups {
                let row = base + g * w * cin;
                prefetch_l2(&xf[row..row + span]);
            }
            gemm_row.run_grouped(i1 - i0, &xf[base..], st * cin, groups, kg, w * cin, pan.rows(ky0 * kg, groups * kg), &mut out[i0 * cout..], cout, false);
        }
        crate::kernels::elementwise::epilogue(out, &c.lin.bias, res, relu);
        if !Y::IS_F32 {
            Y::store(kern, &tile[..n * cout], yt);
        }
    });
}

/// Ask for every cache line of `x` in L2 (a hint: no effect on results).
#[inline]
fn prefetch_l2(x: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    for i in (0..x.len()).step_by(16) {
        // SAFETY: a prefetch of an address inside `x`; it never faults or writes.
        unsafe { core::arch::x86_64::_mm_prefetch::<{ core::arch::x86_64::_MM_HINT_T1 }>(x.as_ptr().add(i) as *const i8) };
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = x;
}

/// Scratch floats a convolution task needs: patches (widened and gathered), an output
/// tile and the residual block.
pub fn conv_scratch<W: Elem>(c: &Conv<W>) -> usize {
    (PIX * (2 * c.lin.k + 2 * c.cout)).max(c.wino.as_ref().map_or(0, |w| w.scratch()))
}

/// Best column (first on ties) and its score per row of `q[lq × d] · Hᵀ`, `H` packed
/// `[d × t]`; with `maps`, the scaled scores are written too. The maps need not exist.
#[allow(clippy::too_many_arguments)]
pub fn correlate_argmax<P: Elem>(
    kern: &Kernels,
    th: &Threads,
    q: &[f32],
    lq: usize,
    d: usize,
    hp: Panels<P>,
    scale: f32,
    best: &mut [(usize, f32)],
    maps: Option<&mut [f32]>,
    scratch: &PerThread<AttnScratch>,
) {
    let t = hp.n;
    assert!(best.len() >= lq && maps.as_ref().is_none_or(|m| m.len() >= lq * t), "correlate_argmax: buffers too short for {lq} x {t}");
    let blocks = lq.div_ceil(BQ);
    // One task per thread, each a run of query blocks, column tile outer: a tile of the
    // target's panels (BK × d) serves all of a task's blocks while it is in cache, instead
    // of every block streaming the whole target (19.6 MB on sam) again. Each row's
    // arithmetic does not depend on the split, so results do not depend on the threads.
    let tasks = th.count().min(blocks);
    let bptr = best.as_mut_ptr() as usize;
    let mptr = maps.map(SyncPtr::new);
    th.run(tasks, &|task, slot| {
        let (b0, b1) = (task * blocks / tasks, (task + 1) * blocks / tasks);
        let (r0, r1) = (b0 * BQ, (b1 * BQ).min(lq));
        // SAFETY: one task per slot at a time; the task owns rows r0..r1 of best/maps.
        let sc = unsafe { scratch.get(slot) };
        let best = unsafe { std::slice::from_raw_parts_mut((bptr as *mut (usize, f32)).add(r0), r1 - r0) };
        best.fill((0, f32::NEG_INFINITY));
        for c0 in (0..t).step_by(BK) {
            let cn = BK.min(t - c0);
            for q0 in (r0..r1).step_by(BQ) {
                let rows = BQ.min(r1 - q0);
                kern.gemm.run(rows, &q[q0 * d..], d, hp.cols(c0, cn), &mut sc.s, BK, false);
                for (r, bst) in best[q0 - r0..q0 - r0 + rows].iter_mut().enumerate() {
                    let row = &sc.s[r * BK..r * BK + cn];
                    // The tile's maximum (SIMD); its first column only when it wins, so
                    // the first column of the row's maximum is kept on ties.
                    let mx = (kern.row_max)(row);
                    if mx > bst.1 {
                        let j = row.iter().position(|&v| v == mx).unwrap_or(0);
                        *bst = (c0 + j, mx);
                    }
                    if let Some(mp) = &mptr {
                        // SAFETY: row q0 + r belongs to this task.
                        let dst = unsafe { mp.slice((q0 + r) * t + c0, cn) };
                        for (o, &v) in dst.iter_mut().zip(row) {
                            *o = v * scale;
                        }
                    }
                }
            }
        }
        for bst in best.iter_mut() {
            bst.1 *= scale;
        }
    });
}

/// Pixels per chunk of [`add_upsampled`]'s half and bilinear paths.
pub const UP_PIX: usize = 64;

/// Staging floats a thread needs for [`add_upsampled`] of `c` channels: a chunk of output
/// pixels and two source row pieces.
pub fn up_stage(c: usize) -> usize {
    (2 * UP_PIX + 4) * c
}

/// Bilinear taps of output coordinate `o` upsampled `s` times, half-pixel centres
/// (PyTorch's `align_corners = False`, clamped at the near edge): the two source indices
/// and the second one's weight.
#[inline]
pub fn bilinear_taps(o: usize, s: usize, n: usize) -> (usize, usize, f32) {
    let src = ((o as f64 + 0.5) / s as f64 - 0.5).max(0.0);
    // src ≥ 0: truncation is the floor (and no libm call per pixel).
    let i0 = (src as usize).min(n - 1);
    (i0, (i0 + 1).min(n - 1), (src - i0 as f64) as f32)
}

/// `dst[H·W × c] += src[(H/s)·(W/s) × c]` upsampled `s` times (nearest or bilinear);
/// `stage` holds [`up_stage`]`(c)` floats a thread (half buffers are widened a chunk of
/// pixels at a time).
#[allow(clippy::too_many_arguments)]
pub fn add_upsampled<E: Elem>(kern: &Kernels, th: &Threads, dst: &mut [E], h: usize, w: usize, c: usize, src: &[E], s: usize, mode: Upsample, stage: &Stage) {
    assert!(dst.len() >= h * w * c, "add_upsampled: destination too short for {h}x{w}x{c}");
    if mode == Upsample::Bilinear && s > 1 {
        return add_bilinear(kern, th, dst, h, w, c, src, s, stage);
    }
    let dp = SyncPtr::new(dst);
    let ws = w / s;
    th.run(h, &|y, slot| {
        // SAFETY: task y owns row y, and its slot's staging.
        let row = unsafe { dp.slice(y * w * c, w * c) };
        let srow = &src[(y / s) * ws * c..(y / s + 1) * ws * c];
        match (E::as_f32_mut(row), E::as_f32(srow)) {
            (Some(row), Some(srow)) => {
                for x in 0..w {
                    let (o, i) = (&mut row[x * c..(x + 1) * c], &srow[(x / s) * c..(x / s + 1) * c]);
                    o.iter_mut().zip(i).for_each(|(a, b)| *a += b);
                }
            }
            _ => {
                let buf = unsafe { stage.get(slot) };
                let (a, b) = buf.split_at_mut(UP_PIX * c);
                for x0 in (0..w).step_by(UP_PIX) {
                    let x1 = (x0 + UP_PIX).min(w);
                    let (s0, s1) = (x0 / s, (x1 - 1) / s + 1);
                    let (a, b) = (&mut a[..(x1 - x0) * c], &mut b[..(s1 - s0) * c]);
                    E::load(kern, &row[x0 * c..x1 * c], a);
                    E::load(kern, &srow[s0 * c..s1 * c], b);
                    for x in x0..x1 {
                        let si = x / s - s0;
                        let (o, i) = (&mut a[(x - x0) * c..(x - x0 + 1) * c], &b[si * c..(si + 1) * c]);
                        o.iter_mut().zip(i).for_each(|(a, b)| *a += b);
                    }
                    E::store(kern, a, &mut row[x0 * c..x1 * c]);
                }
            }
        }
    });
}

/// [`add_upsampled`]'s bilinear path, a chunk of an output row at a time
/// ([`Kernels::bilinear_add`]); f32 rows in place, half ones widened in the staging.
#[allow(clippy::too_many_arguments)]
fn add_bilinear<E: Elem>(kern: &Kernels, th: &Threads, dst: &mut [E], h: usize, w: usize, c: usize, src: &[E], s: usize, stage: &Stage) {
    let dp = SyncPtr::new(dst);
    let (hs, ws) = (h / s, w / s);
    th.run(h, &|y, slot| {
        let (y0, y1, wy) = bilinear_taps(y, s, hs);
        // SAFETY: task y owns row y, and its slot's staging.
        let row = unsafe { dp.slice(y * w * c, w * c) };
        let buf = unsafe { stage.get(slot) };
        let (a, rest) = buf.split_at_mut(UP_PIX * c);
        let (b0, b1) = rest.split_at_mut((UP_PIX / 2 + 2) * c);
        let mut taps = [Tap::default(); UP_PIX];
        for x0 in (0..w).step_by(UP_PIX) {
            let x1 = (x0 + UP_PIX).min(w);
            // The source columns the chunk's taps reach (s ≥ 2: at most UP_PIX/2 + 2).
            let (s0, s1) = (bilinear_taps(x0, s, ws).0, bilinear_taps(x1 - 1, s, ws).1 + 1);
            let taps = &mut taps[..x1 - x0];
            for (t, x) in taps.iter_mut().zip(x0..x1) {
                let (i0, i1, wx) = bilinear_taps(x, s, ws);
                *t = Tap { i0: (i0 - s0) * c, i1: (i1 - s0) * c, w: wx };
            }
            let r0 = read(kern, &src[(y0 * ws + s0) * c..(y0 * ws + s1) * c], b0);
            let r1 = read(kern, &src[(y1 * ws + s0) * c..(y1 * ws + s1) * c], b1);
            let out = &mut row[x0 * c..x1 * c];
            match E::as_f32_mut(out) {
                Some(o) => (kern.bilinear_add)(o, r0, r1, taps, wy),
                None => {
                    let a = &mut a[..(x1 - x0) * c];
                    E::load(kern, out, a);
                    (kern.bilinear_add)(a, r0, r1, taps, wy);
                    E::store(kern, a, out);
                }
            }
        }
    });
}

/// Window centre for a coarse match: the pixel rounded half up, clamped to the image; a
/// window of half-side `r` that would stop 1 to `snap` pixels short of an edge is moved onto
/// it (`refinement.edge_snap`: otherwise the edge's pixels are out of every window's reach
/// where the coarse match is the cell beside the edge's).
pub fn window_centre(coarse: [f32; 2], w: usize, h: usize, r: usize, snap: usize) -> [usize; 2] {
    let c = |v: f32, n: usize| {
        let c = ((v + 0.5).floor().max(0.0) as usize).min(n - 1);
        // The pixels between the window and each edge.
        match (c.checked_sub(r), (n - 1).checked_sub(c + r)) {
            (Some(gap), _) if (1..=snap).contains(&gap) => r,
            (_, Some(gap)) if (1..=snap).contains(&gap) => n - 1 - r,
            _ => c,
        }
    };
    [c(coarse[0], w), c(coarse[1], h)]
}

/// The `k` best cells of a correspondence map over a `gh × gw` grid, greedily: each the
/// highest not in or beside (3×3) one taken before, first on ties (a NaN cell is never
/// taken); appended to `out` (fewer when the grid runs out).
pub fn top_cells(map: &[f32], gh: usize, gw: usize, k: usize, out: &mut Vec<usize>) {
    let start = out.len();
    out.resize(start + k, 0);
    let n = top_cells_into(map, gh, gw, k, &mut out[start..]);
    out.truncate(start + n);
}

/// [`top_cells`] into `out[..k]`, returning how many it found (k on a grid of at least
/// 9(k - 1) + 1 cells, which the spec ensures; at most [`MAX_PICKS`]): no allocation, so
/// that queries run in parallel.
pub fn top_cells_into(map: &[f32], gh: usize, gw: usize, k: usize, out: &mut [usize]) -> usize {
    // Each block's largest cell not taken or beside a pick: a pick is the first block's
    // with the largest, then the first cell in it with that value, and only the blocks
    // beside it change. One vector pass over the map, then a scan of the block maxima per
    // pick: keeping the 9(k - 1) + 1 best cells in order, as before, spent most of its
    // time inserting (a map rising along the scan inserts often).
    const MAX_BLOCKS: usize = 1024;
    let map = &map[..(gh * gw).min(map.len())];
    let k = k.min(out.len()).min(MAX_PICKS);
    if map.is_empty() || k == 0 {
        return 0;
    }
    let bs = map.len().div_ceil(MAX_BLOCKS).next_multiple_of(32);
    let nb = map.len().div_ceil(bs);
    // NaN: nothing left to take in the block.
    let mut bmax = [f32::NAN; MAX_BLOCKS];
    for (m, blk) in bmax.iter_mut().zip(map.chunks(bs)) {
        *m = block_max(blk);
    }
    // The picks' rows and columns, so that no cell needs a division.
    let mut picks = [(0usize, 0usize); MAX_PICKS];
    let mut found = 0;
    while found < k {
        let (mut b, mut bv) = (usize::MAX, f32::NEG_INFINITY);
        for (i, &v) in bmax[..nb].iter().enumerate() {
            if v > bv {
                (b, bv) = (i, v);
            }
        }
        if b == usize::MAX {
            // Only -inf left, if any.
            match bmax[..nb].iter().position(|&v| v == f32::NEG_INFINITY) {
                Some(i) => b = i,
                None => break,
            }
        }
        let v = bmax[b];
        let Some((cell, r, c)) = Cells::of(b * bs, map.len().min((b + 1) * bs), gw).find(|&(i, r, c)| map[i] == v && !beside(&picks[..found], r, c)) else {
            // Only NaN cells were left (block_max passes them over as -inf).
            bmax[b] = f32::NAN;
            continue;
        };
        (out[found], picks[found]) = (cell, (r, c));
        found += 1;
        for r in r.saturating_sub(1)..=(r + 1).min(gh - 1) {
            let (c0, c1) = (r * gw + c.saturating_sub(1), r * gw + (c + 1).min(gw - 1));
            for b in c0 / bs..=(c1 / bs).min(nb - 1) {
                let mut m = f32::NAN;
                for (i, r, c) in Cells::of(b * bs, map.len().min((b + 1) * bs), gw) {
                    let x = map[i];
                    if (m.is_nan() || x > m) && !beside(&picks[..found], r, c) {
                        m = x;
                    }
                }
                bmax[b] = m;
            }
        }
    }
    found
}

/// The most cells [`top_cells_into`] takes from one map.
pub const MAX_PICKS: usize = 64;

/// Cells `lo..hi` of a grid `gw` wide, each with its row and column.
struct Cells {
    i: usize,
    hi: usize,
    r: usize,
    c: usize,
    gw: usize,
}

impl Cells {
    fn of(lo: usize, hi: usize, gw: usize) -> Self {
        Cells { i: lo, hi, r: lo / gw, c: lo % gw, gw }
    }
}

impl Iterator for Cells {
    type Item = (usize, usize, usize);
    #[inline]
    fn next(&mut self) -> Option<Self::Item> {
        if self.i >= self.hi {
            return None;
        }
        let item = (self.i, self.r, self.c);
        self.i += 1;
        self.c += 1;
        if self.c == self.gw {
            (self.r, self.c) = (self.r + 1, 0);
        }
        Some(item)
    }
}

/// Whether the cell at row `r`, column `c` is one of `picks` or beside one (3×3).
#[inline]
fn beside(picks: &[(usize, usize)], r: usize, c: usize) -> bool {
    picks.iter().any(|&(pr, pc)| pr.abs_diff(r) <= 1 && pc.abs_diff(c) <= 1)
}

/// The largest of a block's cells; -inf where all are NaN or -inf.
#[inline]
fn block_max(blk: &[f32]) -> f32 {
    // Eight lanes a step, which the compiler keeps in vectors.
    let mut m = [f32::NEG_INFINITY; 8];
    let chunks = blk.chunks_exact(8);
    for &x in chunks.remainder() {
        m[0] = if x > m[0] { x } else { m[0] };
    }
    for c in chunks {
        for j in 0..8 {
            m[j] = if c[j] > m[j] { c[j] } else { m[j] };
        }
    }
    m.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a })
}

/// Each pixel's inverse feature norm for the max-norm window argmax: `1 / max(|x|,
/// MIN_POSITIVE)`, |x|² the window correlation's own dot of the pixel with itself
/// ([`Kernels::inv_norms`]: the same bits on every ISA). `stage` holds `UP_PIX · f`
/// floats a thread (half features are widened that many pixels at a time).
pub fn inv_norms<E: Elem>(kern: &Kernels, th: &Threads, feats: &[E], f: usize, out: &mut [f32], stage: &Stage) {
    let n = out.len();
    let optr = SyncPtr::new(out);
    let per = 4096;
    th.run(n.div_ceil(per), &|task, slot| {
        let (p0, p1) = (task * per, ((task + 1) * per).min(n));
        // SAFETY: one task per slot at a time; the task owns out[p0..p1].
        let (buf, o) = unsafe { (stage.get(slot), optr.slice(p0, p1 - p0)) };
        for (i, o) in o.chunks_mut(UP_PIX).enumerate() {
            let q = p0 + i * UP_PIX;
            (kern.inv_norms)(read(kern, &feats[q * f..(q + o.len()) * f], buf), o);
        }
    });
}

/// [`inv_norms`] of one pixel.
#[inline]
fn inv_norm(kern: &Kernels, x: &[f32]) -> f32 {
    let mut v = [0f32];
    (kern.inv_norms)(x, &mut v);
    v[0]
}

/// Refinement: per query, the source FPN descriptor at the query pixel against the target
/// FPN features in the `win × win` window around the coarse match; the best (first on
/// ties, positions outside the image skipped) is the refined match, its score (the dot
/// product) in `scores`. With `inv` (the target's [`inv_norms`]) the best is by the dot
/// over the larger of the query's and the pixel's norms (the smaller inverse norm), its
/// score that times `|q|`: `dot · min(1, |q| / |t|)`, on the dot's scale, so that the
/// criterion that chose each window's pixel also ranks the windows. Windows are centred
/// by [`window_centre`] (`snap`: `refinement.edge_snap`).
#[allow(clippy::too_many_arguments)]
pub fn refine<E: Elem>(
    kern: &Kernels,
    th: &Threads,
    src: &[E],
    tgt: &[E],
    sw: usize,
    tw: usize,
    thh: usize,
    f: usize,
    win: usize,
    snap: usize,
    queries: &[[usize; 2]],
    coarse: &[[f32; 2]],
    inv: Option<&[f32]>,
    out: &mut [[f32; 2]],
    scores: &mut [f32],
    order: &mut Vec<[usize; 3]>,
    stage: &Stage,
) {
    let optr = out.as_mut_ptr() as usize;
    let sptr = scores.as_mut_ptr() as usize;
    let r = (win / 2) as isize;
    // Windows in raster order of their centres, so that neighbours share the target rows
    // they read in cache (in the caller's order each window's rows came from memory:
    // the loads were half the kernel's time). Each window's result is unchanged. The
    // centres are computed once, not in each of the sort's comparisons.
    order.clear();
    order.extend((0..queries.len()).map(|i| {
        let [x, y] = window_centre(coarse[i], tw, thh, r as usize, snap);
        [y, x, i]
    }));
    order.sort_unstable();
    let order = &order[..];
    let per = 32;
    th.run(queries.len().div_ceil(per), &|task, slot| {
        let (i0, i1) = (task * per, ((task + 1) * per).min(queries.len()));
        // SAFETY: one task per slot at a time.
        let buf = unsafe { stage.get(slot) };
        let (da, rest) = buf.split_at_mut(f);
        // A window row's scores, and its target pixels widened (in chunks where the stage
        // is small for them: it is sized for the other ops).
        let (dots, tb) = rest.split_at_mut(win.min(rest.len() / (f + 1)).max(1));
        let chunk = (tb.len() / f).min(dots.len()).max(1);
        for &[cy, cx, i] in &order[i0..i1] {
            let [qx, qy] = queries[i];
            let desc = read(kern, &src[(qy * sw + qx) * f..(qy * sw + qx + 1) * f], da);
            // The target's inverse norms and the query's.
            let by_norm = inv.map(|v| (v, inv_norm(kern, desc)));
            // (rank, dot, pixel)
            let mut best = (f32::NEG_INFINITY, f32::NEG_INFINITY, [cx as f32, cy as f32]);
            let (x0, x1) = ((cx as isize - r).max(0) as usize, ((cx as isize + r + 1) as usize).min(tw));
            for dy in -r..=r {
                let y = cy as isize + dy;
                if y < 0 || y as usize >= thh {
                    continue;
                }
                let y = y as usize;
                for a in (x0..x1).step_by(chunk) {
                    let n = chunk.min(x1 - a);
                    let p = (y * tw + a) * f;
                    (kern.window_dots)(desc, read(kern, &tgt[p..p + n * f], tb), &mut dots[..n]);
                    for (j, &score) in dots[..n].iter().enumerate() {
                        let rank = by_norm.map_or(score, |(v, iq)| score * v[y * tw + a + j].min(iq));
                        if rank > best.0 {
                            best = (rank, score, [(a + j) as f32, y as f32]);
                        }
                    }
                }
            }
            // SAFETY: the task owns entries order[i0..i1] of both.
            unsafe {
                *(optr as *mut [f32; 2]).add(i) = best.2;
                *(sptr as *mut f32).add(i) = by_norm.map_or(best.1, |(_, iq)| best.0 / iq);
            }
        }
    });
}

