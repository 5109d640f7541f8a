//! Packed GEMM on top of the microkernels: `C (+)= A · B` with A row-major and B packed in
//! panels of NR columns (weights once at load, activations into arena buffers).

use super::elem::Elem;
use super::micro::{MicroFn, MicroFnH, MicroGFn, MicroGFnH};
use super::Isa;

/// The microkernel of one ISA and its tile.
#[derive(Clone, Copy)]
pub struct Gemm {
    pub isa: Isa,
    pub mr: usize,
    pub nr: usize,
    pub kernel: MicroFn,
    /// The same tile on half panels.
    pub kernel_h: MicroFnH,
    /// Grouped tiles (f32 and half panels): depth groups read from strided row blocks.
    pub kernel_g: MicroGFn,
    pub kernel_gh: MicroGFnH,
    /// Half to f32 conversion (widening panels used by many row tiles).
    pub h2f: super::elem::H2F,
}

impl std::fmt::Debug for Gemm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Gemm({:?}, {}x{})", self.isa, self.mr, self.nr)
    }
}

/// Any depth: the GEMM as it is (the generated `linear_gemm__*` fix their spec's depths).
pub fn any_depth(_: usize, g: Gemm) -> Gemm {
    g
}

/// K block: a packed panel block of KC × NR floats stays in L1/L2 while MR-row tiles stream.
pub const KC: usize = 256;
/// M block: MC rows of A (MC × KC floats) stay in L2 across the panels.
const MC: usize = 96;

/// A packed B: panels of `k × nr` elements, `stride` elements apart, columns past `n` zero.
/// A stride larger than `k × nr` views a row range (keys `k0..k0+k`) of a taller packing.
#[derive(Debug, Clone, Copy)]
pub struct Panels<'a, T = f32> {
    pub data: &'a [T],
    pub k: usize,
    pub n: usize,
    pub nr: usize,
    pub stride: usize,
}

impl<'a, T> Panels<'a, T> {
    pub fn new(data: &'a [T], k: usize, n: usize, nr: usize) -> Self {
        Panels { data, k, n, nr, stride: k * nr }
    }

    /// Rows `k0..k0 + k` of these panels.
    pub fn rows(&self, k0: usize, k: usize) -> Panels<'a, T> {
        Panels { data: &self.data[k0 * self.nr..], k, n: self.n, nr: self.nr, stride: self.stride }
    }

    /// Columns `n0..n0 + n` (`n0` a multiple of `nr`).
    pub fn cols(&self, n0: usize, n: usize) -> Panels<'a, T> {
        debug_assert_eq!(n0 % self.nr, 0);
        Panels { data: &self.data[(n0 / self.nr) * self.stride..], k: self.k, n, nr: self.nr, stride: self.stride }
    }
}

/// Floats a packed `k × n` matrix takes with panels of `nr`.
pub fn packed_len(k: usize, n: usize, nr: usize) -> usize {
    n.div_ceil(nr) * k * nr
}

/// Pack row-major `b[k × n]` (stride `ldb`) into `dst`.
pub fn pack_b<T: Copy + Default>(dst: &mut [T], b: &[T], k: usize, n: usize, ldb: usize, nr: usize) {
    for p in 0..n.div_ceil(nr) {
        let panel = &mut dst[p * k * nr..(p + 1) * k * nr];
        let cols = nr.min(n - p * nr);
        for kk in 0..k {
            let row = &mut panel[kk * nr..(kk + 1) * nr];
            row[..cols].copy_from_slice(&b[kk * ldb + p * nr..kk * ldb + p * nr + cols]);
            row[cols..].fill(T::default());
        }
    }
}

/// Pack `Bᵀ` given row-major `w[n × k]` (stride `ldw`), e.g. a PyTorch `Linear` weight for
/// `y = x wᵀ`, or keys for `q kᵀ`.
pub fn pack_b_transposed<T: Copy + Default>(dst: &mut [T], w: &[T], k: usize, n: usize, ldw: usize, nr: usize) {
    for p in 0..n.div_ceil(nr) {
        let panel = &mut dst[p * k * nr..(p + 1) * k * nr];
        let cols = nr.min(n - p * nr);
        for kk in 0..k {
            let row = &mut panel[kk * nr..(kk + 1) * nr];
            for (j, v) in row.iter_mut().enumerate() {
                *v = if j < cols { w[(p * nr + j) * ldw + kk] } else { T::default() };
            }
        }
    }
}

impl Gemm {
    /// `c[m × n] (+)= a[m × k] · b`, `b` packed with this kernel's `nr` (f32 or half).
    /// Single-threaded: the callers split rows across threads, so results do not depend on
    /// the thread count.
    #[allow(clippy::too_many_arguments)]
    pub fn run<B: Elem>(&self, m: usize, a: &[f32], lda: usize, b: Panels<B>, c: &mut [f32], ldc: usize, acc: bool) {
        let (k, n, nr) = (b.k, b.n, self.nr);
        assert_eq!(b.nr, nr, "panels packed for another kernel");
        if m == 0 || n == 0 {
            return;
        }
        assert!(a.len() >= (m - 1) * lda + k && c.len() >= (m - 1) * ldc + n, "gemm operands too short");
        assert!(b.stride >= k * nr && b.data.len() >= (n.div_ceil(nr) - 1) * b.stride + k * nr, "panels too short");
        if k == 0 {
            if !acc {
                for r in 0..m {
                    c[r * ldc..r * ldc + n].fill(0.0);
                }
            }
            return;
        }
        let panels = n.div_ceil(nr);
        assert!(nr <= WIDE_NR, "tile wider than the widening buffer");
        for m0 in (0..m).step_by(MC) {
            let m1 = (m0 + MC).min(m);
            // Half panels feeding more than one row tile are widened once per block into a
            // thread-local buffer, not once per tile in the microkernel: the conversions
            // share ports with the FMAs.
            let widen = !B::IS_F32 && m1 - m0 > self.mr;
            for k0 in (0..k).step_by(KC) {
                let kc = KC.min(k - k0);
                let accumulate = acc || k0 > 0;
                for p in 0..panels {
                    let cols = nr.min(n - p * nr);
                    let panel = &b.data[p * b.stride + k0 * nr..];
                    let wide = if widen {
                        // SAFETY: this thread's buffer; Gemm::run never nests, so nothing
                        // else holds it while this panel block is in use.
                        let buf = unsafe { &mut *WIDE.with(|w| w.get()) };
                        B::widen(self, &panel[..kc * nr], &mut buf[..kc * nr]);
                        buf.as_ptr()
                    } else {
                        std::ptr::null()
                    };
                    let mut r = m0;
                    while r < m1 {
                        let rows = self.mr.min(m1 - r);
                        // SAFETY: the asserts above bound every row, column and panel read
                        // and written; the kernel matches the CPU (chosen by `Isa::detect`).
                        unsafe {
                            let (ap, cp) = (a.as_ptr().add(r * lda + k0), c.as_mut_ptr().add(r * ldc + p * nr));
                            if widen {
                                (self.kernel)(kc, ap, lda, wide, cp, ldc, rows, cols, accumulate);
                            } else {
                                B::micro(self, kc, ap, lda, panel.as_ptr(), cp, ldc, rows, cols, accumulate);
                            }
                        }
                        r += rows;
                    }
                }
            }
        }
    }
}

impl Gemm {
    /// `c[m × n] (+)= Σ_g a_g[m × kg] · b[g·kg..(g+1)·kg]` with `a_g` starting `g · gstride`
    /// after `a`: an implicit-GEMM convolution reading its kernel rows in place (a kernel
    /// row of an NHWC image is one contiguous run, `lda` apart from pixel to pixel). One
    /// microkernel call per tile and depth block covers all of the block's groups.
    #[allow(clippy::too_many_arguments)]
    pub fn run_grouped<B: Elem>(&self, m: usize, a: &[f32], lda: usize, groups: usize, kg: usize, gstride: usize, b: Panels<B>, c: &mut [f32], ldc: usize, acc: bool) {
        let (n, nr) = (b.n, self.nr);
        assert_eq!(b.nr, nr, "panels packed for another kernel");
        assert_eq!(b.k, groups * kg, "panel depth");
        if m == 0 || n == 0 {
            return;
        }
        if groups == 0 || kg == 0 {
            if !acc {
                for r in 0..m {
                    c[r * ldc..r * ldc + n].fill(0.0);
                }
            }
            return;
        }
        assert!(a.len() >= (m - 1) * lda + (groups - 1) * gstride + kg && c.len() >= (m - 1) * ldc + n, "gemm operands too short");
        assert!(b.stride >= b.k * nr && b.data.len() >= (n.div_ceil(nr) - 1) * b.stride + b.k * nr, "panels too short");
        // Depth blocks of at most KC (whole groups, or KC pieces of a longer group), so that
        // a panel block stays in L1 while the row tiles stream (3×3 stride-2 64→64: 174-194
        // → 196-203 GFLOP/s in alternating runs).
        let (gb, piece) = if kg <= KC { (KC / kg, kg) } else { (1, KC) };
        for g in (0..groups).step_by(gb) {
            let ng = gb.min(groups - g);
            for j in (0..kg).step_by(piece) {
                let kk = piece.min(kg - j);
                let (a0, k0) = (g * gstride + j, g * kg + j);
                let accumulate = acc || g > 0 || j > 0;
                for p in 0..n.div_ceil(nr) {
                    let cols = nr.min(n - p * nr);
                    let panel = &b.data[p * b.stride + k0 * nr..];
                    let mut r = 0;
                    while r < m {
                        let rows = self.mr.min(m - r);
                        // SAFETY: the asserts above bound every row, group, column and panel
                        // read and written; the kernel matches the CPU.
                        unsafe { B::micro_g(self, ng, kk, a.as_ptr().add(r * lda + a0), lda, gstride, panel.as_ptr(), c.as_mut_ptr().add(r * ldc + p * nr), ldc, rows, cols, accumulate) };
                        r += rows;
                    }
                }
            }
        }
    }
}

/// Widest tile (AVX-512's NR) the widening buffer holds.
const WIDE_NR: usize = 32;

thread_local! {
    /// One K block of one widened half panel (const-initialised: no allocation).
    static WIDE: std::cell::UnsafeCell<[f32; KC * WIDE_NR]> = const { std::cell::UnsafeCell::new([0.0; KC * WIDE_NR]) };
}
