//! GEMM microkernels, one per ISA: `C[rows × cols] (+)= A[rows × k] · P[k × NR]`, with A
//! row-major (stride `lda`) and P one packed panel of B (`NR` columns per k, zero-padded).
//! The scalar kernel is the oracle; the SIMD ones use FMA, so they agree with it within a
//! tolerance (the reduction order along k is the same, the rounding is not).

/// `(k, a, lda, panel, c, ldc, rows, cols, accumulate)`.
pub type MicroFn = unsafe fn(usize, *const f32, usize, *const f32, *mut f32, usize, usize, usize, bool);
/// The same on a panel stored as half (widened to f32 as it is loaded; f32 accumulation).
pub type MicroFnH = unsafe fn(usize, *const f32, usize, *const f16, *mut f32, usize, usize, usize, bool);
/// Grouped: `C (+)= Σ_g A_g · P_g` over `groups` depth groups of `k`, `A_g = a + g·gstride`
/// and `P_g` the panel's rows `g·k..(g+1)·k`: `(groups, k, a, lda, gstride, panel, c, ldc,
/// rows, cols, accumulate)`. A convolution's kernel rows read in place from the image.
pub type MicroGFn = unsafe fn(usize, usize, *const f32, usize, usize, *const f32, *mut f32, usize, usize, usize, bool);
pub type MicroGFnH = unsafe fn(usize, usize, *const f32, usize, usize, *const f16, *mut f32, usize, usize, usize, bool);

use half::f16;

/// Entry points of one ISA's tile: `kernel`/`kernel_k` on f32 panels, `kernel_h`/`kernel_hk`
/// on half panels, `kernel_g*` grouped (`k`: the depth fixed to `K` at compile time; `k` must
/// equal it).
macro_rules! entry_points {
    ($dispatch:ident) => {
        /// # Safety
        /// `a` holds `rows` rows of `k` values at stride `lda`, `p` holds `k * NR` values,
        /// `c` holds `rows` rows of `cols` values at stride `ldc`, and the CPU runs this ISA.
        pub unsafe fn kernel(k: usize, a: *const f32, lda: usize, p: *const f32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
            $dispatch::<0, false>(1, k, a, lda, 0, p as *const u8, c, ldc, rows, cols, acc)
        }
        /// # Safety
        /// As [`kernel`].
        pub unsafe fn kernel_k<const K: usize>(k: usize, a: *const f32, lda: usize, p: *const f32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
            debug_assert!(K == 0 || k == K);
            $dispatch::<K, false>(1, k, a, lda, 0, p as *const u8, c, ldc, rows, cols, acc)
        }
        /// # Safety
        /// As [`kernel`], `p` holding half values.
        pub unsafe fn kernel_h(k: usize, a: *const f32, lda: usize, p: *const super::f16, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
            $dispatch::<0, true>(1, k, a, lda, 0, p as *const u8, c, ldc, rows, cols, acc)
        }
        /// # Safety
        /// As [`kernel_h`].
        pub unsafe fn kernel_hk<const K: usize>(k: usize, a: *const f32, lda: usize, p: *const super::f16, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
            debug_assert!(K == 0 || k == K);
            $dispatch::<K, true>(1, k, a, lda, 0, p as *const u8, c, ldc, rows, cols, acc)
        }
        /// # Safety
        /// As [`kernel`] for each of the `groups` row blocks `a + g·gstride` and panel rows
        /// `g·k..(g+1)·k`.
        pub unsafe fn kernel_g(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const f32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
            $dispatch::<0, false>(groups, k, a, lda, gstride, p as *const u8, c, ldc, rows, cols, acc)
        }
        /// # Safety
        /// As [`kernel_g`].
        pub unsafe fn kernel_gk<const K: usize>(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const f32, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
            debug_assert!(K == 0 || k == K);
            $dispatch::<K, false>(groups, k, a, lda, gstride, p as *const u8, c, ldc, rows, cols, acc)
        }
        /// # Safety
        /// As [`kernel_g`], `p` holding half values.
        pub unsafe fn kernel_ghk<const K: usize>(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const super::f16, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
            debug_assert!(K == 0 || k == K);
            $dispatch::<K, true>(groups, k, a, lda, gstride, p as *const u8, c, ldc, rows, cols, acc)
        }
        /// # Safety
        /// As [`kernel_g`], `p` holding half values.
        pub unsafe fn kernel_gh(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const super::f16, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
            $dispatch::<0, true>(groups, k, a, lda, gstride, p as *const u8, c, ldc, rows, cols, acc)
        }
    };
}

/// Scalar tile: NR = 16, MR = 4.
pub mod scalar {
    pub const MR: usize = 4;
    pub const NR: usize = 16;

    entry_points!(dispatch);

    #[allow(clippy::too_many_arguments)]
    unsafe fn dispatch<const K: usize, const H: bool>(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const u8, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        let k = if K > 0 { K } else { k };
        let mut t = [[0f32; NR]; MR];
        for g in 0..groups {
            let (a, p) = (a.add(g * gstride), p.add(g * k * NR * if H { 2 } else { 4 }));
            for kk in 0..k {
                let mut b = [0f32; NR];
                for (j, v) in b.iter_mut().enumerate() {
                    *v = if H { (*(p as *const super::f16).add(kk * NR + j)).to_f32_const() } else { *(p as *const f32).add(kk * NR + j) };
                }
                for (r, row) in t.iter_mut().enumerate().take(rows) {
                    let av = *a.add(r * lda + kk);
                    for (j, v) in row.iter_mut().enumerate() {
                        *v += av * b[j];
                    }
                }
            }
        }
        for (r, row) in t.iter().enumerate().take(rows) {
            let cr = c.add(r * ldc);
            for (j, &v) in row.iter().enumerate().take(cols) {
                *cr.add(j) = if acc { *cr.add(j) + v } else { v };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub mod avx2 {
    use core::arch::x86_64::*;

    pub const MR: usize = 6;
    pub const NR: usize = 16;

    #[target_feature(enable = "avx2,fma,f16c")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const K: usize, const H: bool>(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const u8, c: *mut f32, ldc: usize, cols: usize, acc: bool) {
        // K > 0 fixes the depth at compile time (the generated, specialised kernels); H:
        // the panel holds half values, widened as they are loaded.
        let k = if K > 0 { K } else { k };
        let mut t = [[_mm256_setzero_ps(); 2]; R];
        if R == MR && !H {
            let full = full_tile(groups, k, a, lda, gstride, p as *const f32);
            t.copy_from_slice(&full[..R]);
        } else {
            for g in 0..groups {
                let (a, p) = (a.add(g * gstride), p.add(g * k * NR * if H { 2 } else { 4 }));
                for kk in 0..k {
                    let (b0, b1) = if H {
                        let h = p as *const u16;
                        (_mm256_cvtph_ps(_mm_loadu_si128(h.add(kk * NR) as *const __m128i)), _mm256_cvtph_ps(_mm_loadu_si128(h.add(kk * NR + 8) as *const __m128i)))
                    } else {
                        let f = p as *const f32;
                        (_mm256_loadu_ps(f.add(kk * NR)), _mm256_loadu_ps(f.add(kk * NR + 8)))
                    };
                    for (r, row) in t.iter_mut().enumerate() {
                        let av = _mm256_broadcast_ss(&*a.add(r * lda + kk));
                        row[0] = _mm256_fmadd_ps(av, b0, row[0]);
                        row[1] = _mm256_fmadd_ps(av, b1, row[1]);
                    }
                }
            }
        }
        for (r, row) in t.iter().enumerate() {
            let cr = c.add(r * ldc);
            if cols == NR {
                let (mut v0, mut v1) = (row[0], row[1]);
                if acc {
                    v0 = _mm256_add_ps(v0, _mm256_loadu_ps(cr));
                    v1 = _mm256_add_ps(v1, _mm256_loadu_ps(cr.add(8)));
                }
                _mm256_storeu_ps(cr, v0);
                _mm256_storeu_ps(cr.add(8), v1);
            } else {
                let mut buf = [0f32; NR];
                _mm256_storeu_ps(buf.as_mut_ptr(), row[0]);
                _mm256_storeu_ps(buf.as_mut_ptr().add(8), row[1]);
                for (j, &v) in buf.iter().enumerate().take(cols) {
                    *cr.add(j) = if acc { *cr.add(j) + v } else { v };
                }
            }
        }
    }

    /// One k step of the full tile: the panel row, then a broadcast and two FMAs per A row
    /// (row r at `a{3·(r/3)} + (r%3)·lda`); `$u` is the step within the unrolled body.
    macro_rules! step {
        ($u:literal) => {
            concat!(
                "vmovups {b0}, [{p} + 64*", $u, "]\n",
                "vmovups {b1}, [{p} + 64*", $u, " + 32]\n",
                "vbroadcastss {t}, [{a0} + 4*", $u, "]\n", "vfmadd231ps {c0}, {t}, {b0}\n", "vfmadd231ps {c1}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a0} + {l} + 4*", $u, "]\n", "vfmadd231ps {c2}, {t}, {b0}\n", "vfmadd231ps {c3}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a0} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c4}, {t}, {b0}\n", "vfmadd231ps {c5}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a3} + 4*", $u, "]\n", "vfmadd231ps {c6}, {t}, {b0}\n", "vfmadd231ps {c7}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a3} + {l} + 4*", $u, "]\n", "vfmadd231ps {c8}, {t}, {b0}\n", "vfmadd231ps {c9}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a3} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c10}, {t}, {b0}\n", "vfmadd231ps {c11}, {t}, {b1}\n",
            )
        };
    }

    /// The full 6 × 16 tile on f32 panels, in assembly, as AVX-512's: two row pointers,
    /// `lda` in a register, the k steps unrolled by four.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn full_tile(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const f32) -> [[__m256; 2]; MR] {
        let z = _mm256_setzero_ps();
        let (mut c0, mut c1, mut c2, mut c3, mut c4, mut c5) = (z, z, z, z, z, z);
        let (mut c6, mut c7, mut c8, mut c9, mut c10, mut c11) = (z, z, z, z, z, z);
        for g in 0..groups {
            let a0 = a.add(g * gstride);
            let a3 = a0.add(3 * lda);
            // SAFETY: the caller's bounds cover rows a + r·lda, r < 6, k values each, and
            // k panel rows of 16 floats; only the named registers change.
            std::arch::asm!(
                "test {n4}, {n4}",
                "jz 3f",
                "2:",
                step!(0), step!(1), step!(2), step!(3),
                "add {a0}, 16", "add {a3}, 16",
                "add {p}, 256",
                "dec {n4}",
                "jnz 2b",
                "3:",
                "test {n1}, {n1}",
                "jz 5f",
                "4:",
                step!(0),
                "add {a0}, 4", "add {a3}, 4",
                "add {p}, 64",
                "dec {n1}",
                "jnz 4b",
                "5:",
                a0 = inout(reg) a0 => _, a3 = inout(reg) a3 => _,
                p = inout(reg) p.add(g * k * NR) => _, n4 = inout(reg) k / 4 => _, n1 = inout(reg) k % 4 => _, l = in(reg) lda * 4,
                b0 = out(ymm_reg) _, b1 = out(ymm_reg) _, t = out(ymm_reg) _,
                c0 = inout(ymm_reg) c0, c1 = inout(ymm_reg) c1, c2 = inout(ymm_reg) c2, c3 = inout(ymm_reg) c3,
                c4 = inout(ymm_reg) c4, c5 = inout(ymm_reg) c5, c6 = inout(ymm_reg) c6, c7 = inout(ymm_reg) c7,
                c8 = inout(ymm_reg) c8, c9 = inout(ymm_reg) c9, c10 = inout(ymm_reg) c10, c11 = inout(ymm_reg) c11,
                options(nostack, readonly),
            );
        }
        [[c0, c1], [c2, c3], [c4, c5], [c6, c7], [c8, c9], [c10, c11]]
    }

    entry_points!(dispatch);

    #[allow(clippy::too_many_arguments)]
    unsafe fn dispatch<const K: usize, const H: bool>(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const u8, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        match rows {
            6 => tile::<6, K, H>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            5 => tile::<5, K, H>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            4 => tile::<4, K, H>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            3 => tile::<3, K, H>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            2 => tile::<2, K, H>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            1 => tile::<1, K, H>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            _ => {}
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub mod avx512 {
    use core::arch::x86_64::*;

    // 12 × 32: 24 accumulators of the 32 registers (two hold the panel row, one the
    // broadcast), 14 loads per 24 FMAs (8 × 32: 10 per 16).
    pub const MR: usize = 12;
    pub const NR: usize = 32;

    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const K: usize, const H: bool, const V: usize>(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const u8, c: *mut f32, ldc: usize, cols: usize, acc: bool) {
        // K > 0 fixes the depth at compile time (the generated, specialised kernels); H:
        // the panel holds half values, widened as they are loaded. V: the panel's vectors
        // computed, 1 where at most 16 columns are stored (the second's sums would be
        // dropped; the first's are the same either way).
        let k = if K > 0 { K } else { k };
        let mut t = [[_mm512_setzero_ps(); 2]; R];
        if R == MR && !H {
            let full = if V == 2 { full_tile(groups, k, a, lda, gstride, p as *const f32) } else { full_tile16(groups, k, a, lda, gstride, p as *const f32) };
            t.copy_from_slice(&full[..R]);
        } else {
            for g in 0..groups {
                let (a, p) = (a.add(g * gstride), p.add(g * k * NR * if H { 2 } else { 4 }));
                for kk in 0..k {
                    let load = |j: usize| {
                        if H {
                            _mm512_cvtph_ps(_mm256_loadu_si256((p as *const u16).add(kk * NR + j) as *const __m256i))
                        } else {
                            _mm512_loadu_ps((p as *const f32).add(kk * NR + j))
                        }
                    };
                    let (b0, b1) = (load(0), if V == 2 { load(16) } else { _mm512_setzero_ps() });
                    for (r, row) in t.iter_mut().enumerate() {
                        let av = _mm512_set1_ps(*a.add(r * lda + kk));
                        row[0] = _mm512_fmadd_ps(av, b0, row[0]);
                        if V == 2 {
                            row[1] = _mm512_fmadd_ps(av, b1, row[1]);
                        }
                    }
                }
            }
        }
        store(&t, c, ldc, cols, acc);
    }

    /// A tile's rows of 32 sums into `c` (added to it with `acc`), its first `cols` columns.
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn store(t: &[[__m512; 2]], c: *mut f32, ldc: usize, cols: usize, acc: bool) {
        let m0: __mmask16 = if cols >= 16 { 0xffff } else { ((1u32 << cols) - 1) as u16 };
        let m1: __mmask16 = if cols >= 32 { 0xffff } else if cols > 16 { ((1u32 << (cols - 16)) - 1) as u16 } else { 0 };
        for (r, row) in t.iter().enumerate() {
            let cr = c.add(r * ldc);
            let (mut v0, mut v1) = (row[0], row[1]);
            if acc {
                v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, cr));
                v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, cr.add(16)));
            }
            _mm512_mask_storeu_ps(cr, m0, v0);
            _mm512_mask_storeu_ps(cr.add(16), m1, v1);
        }
    }

    /// One k step of the full tile: the panel row, then a broadcast and two FMAs per A row
    /// (row r at `a{3·(r/3)} + (r%3)·lda`); `$u` is the step within the unrolled body.
    macro_rules! step {
        ($u:literal) => {
            concat!(
                "vmovups {b0}, [{p} + 128*", $u, "]\n",
                "vmovups {b1}, [{p} + 128*", $u, " + 64]\n",
                "vbroadcastss {t}, [{a0} + 4*", $u, "]\n", "vfmadd231ps {c0}, {t}, {b0}\n", "vfmadd231ps {c1}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a0} + {l} + 4*", $u, "]\n", "vfmadd231ps {c2}, {t}, {b0}\n", "vfmadd231ps {c3}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a0} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c4}, {t}, {b0}\n", "vfmadd231ps {c5}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a3} + 4*", $u, "]\n", "vfmadd231ps {c6}, {t}, {b0}\n", "vfmadd231ps {c7}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a3} + {l} + 4*", $u, "]\n", "vfmadd231ps {c8}, {t}, {b0}\n", "vfmadd231ps {c9}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a3} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c10}, {t}, {b0}\n", "vfmadd231ps {c11}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a6} + 4*", $u, "]\n", "vfmadd231ps {c12}, {t}, {b0}\n", "vfmadd231ps {c13}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a6} + {l} + 4*", $u, "]\n", "vfmadd231ps {c14}, {t}, {b0}\n", "vfmadd231ps {c15}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a6} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c16}, {t}, {b0}\n", "vfmadd231ps {c17}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a9} + 4*", $u, "]\n", "vfmadd231ps {c18}, {t}, {b0}\n", "vfmadd231ps {c19}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a9} + {l} + 4*", $u, "]\n", "vfmadd231ps {c20}, {t}, {b0}\n", "vfmadd231ps {c21}, {t}, {b1}\n",
                "vbroadcastss {t}, [{a9} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c22}, {t}, {b0}\n", "vfmadd231ps {c23}, {t}, {b1}\n",
            )
        };
    }

    /// A full tile's k loop in assembly, one `$step` a k step (unrolled by four, then the
    /// rest one at a time) from row pointers `$a0..$a9` (rows 0, 3, 6, 9) and panel `$p`;
    /// the tile's own operands (its accumulators, a second panel register) follow.
    macro_rules! k_loop {
        ($step:ident, $a0:expr, $a3:expr, $a6:expr, $a9:expr, $p:expr, $k:expr, $lda:expr, $($regs:tt)*) => {
            std::arch::asm!(
                "test {n4}, {n4}",
                "jz 3f",
                "2:",
                $step!(0), $step!(1), $step!(2), $step!(3),
                "add {a0}, 16", "add {a3}, 16", "add {a6}, 16", "add {a9}, 16",
                "add {p}, 512",
                "dec {n4}",
                "jnz 2b",
                "3:",
                "test {n1}, {n1}",
                "jz 5f",
                "4:",
                $step!(0),
                "add {a0}, 4", "add {a3}, 4", "add {a6}, 4", "add {a9}, 4",
                "add {p}, 128",
                "dec {n1}",
                "jnz 4b",
                "5:",
                a0 = inout(reg) $a0 => _, a3 = inout(reg) $a3 => _, a6 = inout(reg) $a6 => _, a9 = inout(reg) $a9 => _,
                p = inout(reg) $p => _, n4 = inout(reg) $k / 4 => _, n1 = inout(reg) $k % 4 => _, l = in(reg) $lda * 4,
                b0 = out(zmm_reg) _, t = out(zmm_reg) _,
                $($regs)*
                options(nostack, readonly),
            )
        };
    }

    /// The full 12 × 32 tile on f32 panels with a run-time depth, in assembly: LLVM
    /// recomputes the twelve row addresses every k step (some 16 integer ops per 24 FMAs,
    /// competing for the FMA ports); here four row pointers, `lda` in a register and the
    /// k steps unrolled by four leave about 1.5.
    #[target_feature(enable = "avx512f")]
    unsafe fn full_tile(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const f32) -> [[__m512; 2]; MR] {
        let z = _mm512_setzero_ps();
        let (mut c0, mut c1, mut c2, mut c3, mut c4, mut c5, mut c6, mut c7) = (z, z, z, z, z, z, z, z);
        let (mut c8, mut c9, mut c10, mut c11, mut c12, mut c13, mut c14, mut c15) = (z, z, z, z, z, z, z, z);
        let (mut c16, mut c17, mut c18, mut c19, mut c20, mut c21, mut c22, mut c23) = (z, z, z, z, z, z, z, z);
        for g in 0..groups {
            let a0 = a.add(g * gstride);
            let (a3, a6, a9) = (a0.add(3 * lda), a0.add(6 * lda), a0.add(9 * lda));
            // SAFETY: the caller's bounds cover rows a + r·lda, r < 12, k values each, and
            // k panel rows of 32 floats; only the named registers change.
            k_loop!(step, a0, a3, a6, a9, p.add(g * k * NR), k, lda,
                b1 = out(zmm_reg) _,
                c0 = inout(zmm_reg) c0, c1 = inout(zmm_reg) c1, c2 = inout(zmm_reg) c2, c3 = inout(zmm_reg) c3,
                c4 = inout(zmm_reg) c4, c5 = inout(zmm_reg) c5, c6 = inout(zmm_reg) c6, c7 = inout(zmm_reg) c7,
                c8 = inout(zmm_reg) c8, c9 = inout(zmm_reg) c9, c10 = inout(zmm_reg) c10, c11 = inout(zmm_reg) c11,
                c12 = inout(zmm_reg) c12, c13 = inout(zmm_reg) c13, c14 = inout(zmm_reg) c14, c15 = inout(zmm_reg) c15,
                c16 = inout(zmm_reg) c16, c17 = inout(zmm_reg) c17, c18 = inout(zmm_reg) c18, c19 = inout(zmm_reg) c19,
                c20 = inout(zmm_reg) c20, c21 = inout(zmm_reg) c21, c22 = inout(zmm_reg) c22, c23 = inout(zmm_reg) c23,
            );
        }
        [[c0, c1], [c2, c3], [c4, c5], [c6, c7], [c8, c9], [c10, c11], [c12, c13], [c14, c15], [c16, c17], [c18, c19], [c20, c21], [c22, c23]]
    }

    /// [`step`] for the tile's first 16 columns only: the panel row's first vector, a
    /// broadcast and one FMA per A row.
    macro_rules! step16 {
        ($u:literal) => {
            concat!(
                "vmovups {b0}, [{p} + 128*", $u, "]\n",
                "vbroadcastss {t}, [{a0} + 4*", $u, "]\n", "vfmadd231ps {c0}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a0} + {l} + 4*", $u, "]\n", "vfmadd231ps {c1}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a0} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c2}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a3} + 4*", $u, "]\n", "vfmadd231ps {c3}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a3} + {l} + 4*", $u, "]\n", "vfmadd231ps {c4}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a3} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c5}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a6} + 4*", $u, "]\n", "vfmadd231ps {c6}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a6} + {l} + 4*", $u, "]\n", "vfmadd231ps {c7}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a6} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c8}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a9} + 4*", $u, "]\n", "vfmadd231ps {c9}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a9} + {l} + 4*", $u, "]\n", "vfmadd231ps {c10}, {t}, {b0}\n",
                "vbroadcastss {t}, [{a9} + 2*{l} + 4*", $u, "]\n", "vfmadd231ps {c11}, {t}, {b0}\n",
            )
        };
    }

    /// [`full_tile`] for at most 16 columns (a 16-channel convolution): half the FMAs, the
    /// same sums in the first 16 columns.
    #[target_feature(enable = "avx512f")]
    unsafe fn full_tile16(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const f32) -> [[__m512; 2]; MR] {
        let z = _mm512_setzero_ps();
        let (mut c0, mut c1, mut c2, mut c3, mut c4, mut c5) = (z, z, z, z, z, z);
        let (mut c6, mut c7, mut c8, mut c9, mut c10, mut c11) = (z, z, z, z, z, z);
        for g in 0..groups {
            let a0 = a.add(g * gstride);
            let (a3, a6, a9) = (a0.add(3 * lda), a0.add(6 * lda), a0.add(9 * lda));
            // SAFETY: as in `full_tile`.
            k_loop!(step16, a0, a3, a6, a9, p.add(g * k * NR), k, lda,
                c0 = inout(zmm_reg) c0, c1 = inout(zmm_reg) c1, c2 = inout(zmm_reg) c2, c3 = inout(zmm_reg) c3,
                c4 = inout(zmm_reg) c4, c5 = inout(zmm_reg) c5, c6 = inout(zmm_reg) c6, c7 = inout(zmm_reg) c7,
                c8 = inout(zmm_reg) c8, c9 = inout(zmm_reg) c9, c10 = inout(zmm_reg) c10, c11 = inout(zmm_reg) c11,
            );
        }
        [[c0, z], [c1, z], [c2, z], [c3, z], [c4, z], [c5, z], [c6, z], [c7, z], [c8, z], [c9, z], [c10, z], [c11, z]]
    }

    entry_points!(dispatch);

    #[allow(clippy::too_many_arguments)]
    unsafe fn dispatch<const K: usize, const H: bool>(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const u8, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        if cols <= 16 {
            return rows_of::<K, H, 1>(groups, k, a, lda, gstride, p, c, ldc, rows, cols, acc);
        }
        rows_of::<K, H, 2>(groups, k, a, lda, gstride, p, c, ldc, rows, cols, acc)
    }

    #[allow(clippy::too_many_arguments)]
    unsafe fn rows_of<const K: usize, const H: bool, const V: usize>(groups: usize, k: usize, a: *const f32, lda: usize, gstride: usize, p: *const u8, c: *mut f32, ldc: usize, rows: usize, cols: usize, acc: bool) {
        match rows {
            12 => tile::<12, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            11 => tile::<11, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            10 => tile::<10, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            9 => tile::<9, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            8 => tile::<8, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            7 => tile::<7, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            6 => tile::<6, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            5 => tile::<5, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            4 => tile::<4, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            3 => tile::<3, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            2 => tile::<2, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            1 => tile::<1, K, H, V>(groups, k, a, lda, gstride, p, c, ldc, cols, acc),
            _ => {}
        }
    }
}
