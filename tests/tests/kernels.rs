//! Kernels against plain references: GEMM on a curated list of edge shapes (1×N, tails,
//! sizes not divisible by the tiles, K past one K block) for every ISA this CPU runs, and
//! the elementwise SIMD paths and the refinement's window correlation bit-exact against the
//! scalar oracle.

mod common;

use common::tolerances::{EXP_REL, EXP_REL_PER_X, GELU_ABS, GEMM_REL_PER_SQRT_K};
use proptest::prelude::*;
use sam_runtime::kernels::{pack_b, pack_b_transposed, packed_len, Isa, Panels};
use sam_runtime::weights::SplitMix;

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut r = SplitMix::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

fn reference(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f64> {
    let mut c = vec![0f64; m * n];
    for i in 0..m {
        for kk in 0..k {
            for j in 0..n {
                c[i * n + j] += a[i * k + kk] as f64 * b[kk * n + j] as f64;
            }
        }
    }
    c
}

/// Returns the worst error seen, in units of the tolerance's scale.
fn check_gemm(isa: Isa, m: usize, n: usize, k: usize, seed: u64) -> f64 {
    let kern = isa.kernels().unwrap();
    let g = kern.gemm;
    let a = random(m * k, seed);
    let b = random(k * n, seed + 1);
    let mut packed = vec![f32::NAN; packed_len(k, n, g.nr)];
    pack_b(&mut packed, &b, k, n, n, g.nr);
    // Bᵀ packing gives the same panels.
    let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
    let mut packed_t = vec![f32::NAN; packed.len()];
    pack_b_transposed(&mut packed_t, &bt, k, n, k, g.nr);
    assert_eq!(packed, packed_t);
    let panels = Panels::new(&packed, k, n, g.nr);
    // Output with a wider stride; the padding must stay untouched.
    let ldc = n + 3;
    let mut c = vec![7.0f32; m * ldc];
    g.run(m, &a, k, panels, &mut c, ldc, false);
    let want = reference(m, n, k, &a, &b);
    let scale = (k as f64).sqrt().max(1.0);
    let tol = GEMM_REL_PER_SQRT_K * scale;
    let mut worst = 0f64;
    for i in 0..m {
        for j in 0..n {
            let (got, w) = (c[i * ldc + j] as f64, want[i * n + j]);
            worst = worst.max((got - w).abs() / (1.0 + w.abs()) / scale);
            assert!((got - w).abs() <= tol * (1.0 + w.abs()), "{isa:?} {m}x{n}x{k} at ({i},{j}): {got} vs {w}");
        }
        assert!(c[i * ldc + n..i * ldc + ldc].iter().all(|&v| v == 7.0), "{isa:?} wrote past n");
    }
    // Accumulate adds onto C.
    g.run(m, &a, k, panels, &mut c, ldc, true);
    for i in 0..m {
        for j in 0..n {
            let (got, w) = (c[i * ldc + j] as f64, 2.0 * want[i * n + j]);
            assert!((got - w).abs() <= 2.0 * tol * (1.0 + w.abs()), "{isa:?} accumulate {m}x{n}x{k}");
        }
    }
    worst
}

#[test]
fn gemm_edge_shapes_on_every_isa() {
    let shapes = [
        (1, 1, 1), (1, 33, 7), (7, 1, 5), (8, 32, 32), (9, 33, 17), (13, 16, 1), (6, 16, 300),
        (97, 65, 257), (100, 31, 513), (1, 1024, 256), (200, 256, 128), (5, 0, 3), (0, 5, 3), (3, 5, 0),
    ];
    for isa in Isa::available() {
        let mut worst = 0f64;
        for (i, &(m, n, k)) in shapes.iter().enumerate() {
            worst = worst.max(check_gemm(isa, m, n, k, i as u64));
        }
        eprintln!("{isa:?}: worst GEMM error {worst:.2e} (relative to 1+|c|, per sqrt(k))");
    }
}

/// The bf16-product GEMM (`EngineOptions::bf16_products`) on the same edge shapes, against
/// an f64 reference of its rounded operands (the rounding is the one difference it may
/// have from f32; its sums stay f32), for the scalar oracle and this CPU's path; and the
/// AVX512-BF16 path bit-exact against the oracle, which sums in `vdpbf16ps`'s order.
#[test]
fn bf16_gemm_edge_shapes_against_the_rounded_operands() {
    use sam_runtime::kernels::bf16::{round, widen, Bf16Gemm, Bf16Panels, NR};
    let shapes = [
        (1, 1, 1), (1, 33, 7), (7, 1, 5), (8, 32, 32), (9, 33, 17), (13, 16, 1), (6, 16, 300),
        (97, 65, 257), (100, 31, 513), (1, 1024, 256), (200, 256, 128), (5, 0, 3), (0, 5, 3), (3, 5, 0),
    ];
    let (oracle, here) = (Bf16Gemm::scalar(), Bf16Gemm::detect());
    let mut worst = 0f64;
    for (i, &(m, n, k)) in shapes.iter().enumerate() {
        let (a, b) = (random(m * k, 40 + i as u64), random(k * n, 80 + i as u64));
        // The f32 panels of some other tile width, as the engine hands them over.
        let nr = 16;
        let mut f32p = vec![0f32; packed_len(k, n, nr)];
        pack_b(&mut f32p, &b, k, n, n, nr);
        let panels = Bf16Panels::from_panels(|j| f32p[j], k, n, nr);
        assert_eq!(panels.data.len(), n.div_ceil(NR) * k.div_ceil(2) * NR);
        let r = |x: f32| widen(round(x)) as f64;
        let want: Vec<f64> = (0..m * n).map(|e| (0..k).map(|kk| r(a[e / n * k + kk]) * r(b[kk * n + e % n])).sum()).collect();
        let ldc = n + 3;
        let mut outs = Vec::new();
        for g in [oracle, here] {
            let mut c = vec![7.0f32; m * ldc];
            g.run(m, &a, k, &panels, &mut c, ldc, false);
            let scale = (k as f64).sqrt().max(1.0);
            for e in 0..m * n {
                let (got, w) = (c[e / n * ldc + e % n] as f64, want[e]);
                worst = worst.max((got - w).abs() / (1.0 + w.abs()) / scale);
                assert!((got - w).abs() <= GEMM_REL_PER_SQRT_K * scale * (1.0 + w.abs()), "{g:?} {m}x{n}x{k} at {e}: {got} vs {w}");
            }
            for row in 0..m {
                assert!(c[row * ldc + n..(row + 1) * ldc].iter().all(|&v| v == 7.0), "{g:?} wrote past n");
            }
            let once = c.clone();
            g.run(m, &a, k, &panels, &mut c, ldc, true);
            for e in 0..m * n {
                let (x, y) = (c[e / n * ldc + e % n], once[e / n * ldc + e % n]);
                assert!((x - 2.0 * y).abs() <= 1e-5 * (1.0 + y.abs()), "{g:?} accumulate {m}x{n}x{k}");
            }
            outs.push(c);
        }
        assert!(outs[0].iter().zip(&outs[1]).all(|(x, y)| x.to_bits() == y.to_bits()), "{here:?} differs from the oracle at {m}x{n}x{k}");
    }
    eprintln!("{here:?} (and the oracle): worst bf16 GEMM error against its rounded operands {worst:.2e} (relative to 1+|c|, per sqrt(k))");
}

/// Attention with both products in bf16 (`Kernels::bf16_attention`, which
/// `EngineOptions::bf16_products` sets on AVX512-BF16) against the f32 kernel, on key
/// counts that leave partial key tiles (384), partial panels (32) and odd pair rows, and on
/// query counts off the blocks: within bf16's rounding of its operands, relative to the
/// largest |output|.
#[test]
fn bf16_attention_agrees_with_f32_on_edge_shapes() {
    use common::tolerances::BF16_MAP_REL;
    use sam_runtime::engine::ops::{self, AttnScratch};
    use sam_runtime::engine::threads::{PerThread, Threads};
    use sam_runtime::kernels::{bf16, Kernels};
    let kern = Isa::detect().kernels().unwrap();
    if !(kern.bf16.native() && kern.gemm.nr == bf16::NR) {
        eprintln!("this CPU has no AVX512-BF16: the bf16 attention does not run here");
        return;
    }
    let kb = Kernels { bf16_attention: true, ..kern };
    let th = Threads::new(2).unwrap();
    let (d, heads) = (128, 4);
    let mut worst = 0f32;
    for (i, &(nq, nk)) in [(1usize, 1usize), (7, 33), (65, 385), (300, 1000), (257, 768), (12, 31)].iter().enumerate() {
        let s = 1.0 / ((d / heads) as f32).sqrt();
        let q: Vec<f32> = random(nq * d, 200 + i as u64).into_iter().map(|x| x * s).collect();
        let (k, v) = (random(nk * d, 300 + i as u64), random(nk * d, 400 + i as u64));
        let (kl, vl) = ops::heads_len(&kern, nk, d, heads);
        let (mut kp, mut vp) = (vec![0f32; kl], vec![0f32; vl]);
        ops::pack_heads(&kern, &th, &k, &v, nk, d, heads, &mut kp, &mut vp);
        let sc = PerThread::new(2, || AttnScratch::new(d / heads));
        let (mut a, mut b) = (vec![0f32; nq * d], vec![0f32; nq * d]);
        ops::attention::<f32, f32, f32>(&kern, &th, &q, nq, d, heads, &kp, &vp, nk, &mut a, &sc);
        ops::attention::<f32, f32, f32>(&kb, &th, &q, nq, d, heads, &kp, &vp, nk, &mut b, &sc);
        let big = a.iter().fold(0f32, |m, x| m.max(x.abs()));
        let diff = a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / big;
        worst = worst.max(diff);
        assert!(diff < BF16_MAP_REL, "{nq} queries x {nk} keys: bf16 attention {diff} of the largest |output| off f32's");
    }
    eprintln!("bf16 attention: worst difference from f32 {worst:.2e} of the largest |output|");
}

/// bf16 rounding, hand-derived: to nearest, ties to even; subnormals to signed zero;
/// infinities kept, NaN quiet; overflow past the largest bf16 to infinity. The SIMD
/// rounding, and its pairs of two rows, equal it bit for bit on a sweep of every 65,537th
/// f32 and those cases.
#[test]
fn bf16_rounding() {
    use sam_runtime::kernels::bf16::{round, Bf16Gemm};
    let cases = [
        (1.0f32, 0x3f80u16), (f32::from_bits(0x3f80_8000), 0x3f80), (f32::from_bits(0x3f81_8000), 0x3f82),
        (f32::from_bits(0x3f80_8001), 0x3f81), (-1.5, 0xbfc0), (f32::from_bits(0x0000_1234), 0), (f32::from_bits(0x8040_0000), 0x8000),
        (f32::INFINITY, 0x7f80), (f32::NEG_INFINITY, 0xff80), (f32::MAX, 0x7f80), (f32::from_bits(0x7f80_0001), 0x7fc0),
    ];
    for (x, want) in cases {
        assert_eq!(round(x), want, "round({x:e} = {:#x})", x.to_bits());
    }
    let mut xs: Vec<f32> = (0..=u32::MAX / 65_537).map(|i| f32::from_bits(i.wrapping_mul(65_537))).collect();
    xs.extend(cases.iter().map(|c| c.0));
    let mut got = vec![0u16; xs.len()];
    // SAFETY: got holds xs.len() values; the function matches this CPU (`detect`).
    unsafe { (Bf16Gemm::detect().round)(xs.as_ptr(), got.as_mut_ptr(), xs.len()) };
    for (x, g) in xs.iter().zip(&got) {
        assert_eq!(*g, round(*x), "{x:e} = {:#x}", x.to_bits());
    }
    // Pairs of two rows (the attention's keys and values): (lo, hi) in each u32.
    let hi: Vec<f32> = xs.iter().rev().copied().collect();
    let mut pairs = vec![0u32; xs.len()];
    // SAFETY: as above, xs, hi and pairs of one length.
    unsafe { (Bf16Gemm::detect().pairs)(xs.as_ptr(), hi.as_ptr(), pairs.as_mut_ptr(), xs.len()) };
    for ((x, y), p) in xs.iter().zip(&hi).zip(&pairs) {
        assert_eq!(*p, round(*x) as u32 | (round(*y) as u32) << 16, "pair ({x:e}, {y:e})");
    }
}

/// Grouped GEMM (the convolution's in-place kernel rows): `C = Σ_g A_g · B_g` with row
/// blocks `A_g` `gstride` apart, rows `lda` apart, against the f64 reference of the
/// gathered matrix. Shapes: the 7×7 stem's 7 groups of 21, 3×3 kernel rows of 192, groups
/// longer than one K block (300 > 256, split in pieces), several groups per K block with a
/// remainder (5 groups of 100), tails of the tile, overlapping rows (lda < kg, as in a
/// stride-1 convolution).
#[test]
fn grouped_gemm_edge_shapes_on_every_isa() {
    let shapes = [(64, 64, 7, 21, 3), (13, 64, 3, 192, 128), (5, 33, 2, 300, 301), (29, 40, 5, 100, 7), (1, 1, 1, 1, 1), (12, 32, 4, 9, 9)];
    for isa in Isa::available() {
        let g = isa.kernels().unwrap().gemm;
        let mut worst = 0f64;
        for (i, &(m, n, groups, kg, lda)) in shapes.iter().enumerate() {
            let gstride = m * lda + kg + 5;
            let a = random((m - 1) * lda + (groups - 1) * gstride + kg, i as u64);
            let k = groups * kg;
            let b = random(k * n, i as u64 + 100);
            let mut packed = vec![f32::NAN; packed_len(k, n, g.nr)];
            pack_b(&mut packed, &b, k, n, n, g.nr);
            let gathered: Vec<f32> = (0..m * k).map(|x| { let (r, kk) = (x / k, x % k); a[r * lda + (kk / kg) * gstride + kk % kg] }).collect();
            let want = reference(m, n, k, &gathered, &b);
            let ldc = n + 2;
            let mut c = vec![7.0f32; m * ldc];
            g.run_grouped(m, &a, lda, groups, kg, gstride, Panels::new(&packed, k, n, g.nr), &mut c, ldc, false);
            let scale = (k as f64).sqrt().max(1.0);
            for r in 0..m {
                for j in 0..n {
                    let (got, w) = (c[r * ldc + j] as f64, want[r * n + j]);
                    worst = worst.max((got - w).abs() / (1.0 + w.abs()) / scale);
                    assert!((got - w).abs() <= GEMM_REL_PER_SQRT_K * scale * (1.0 + w.abs()), "{isa:?} grouped {m}x{n} {groups}x{kg} at ({r},{j}): {got} vs {w}");
                }
                assert!(c[r * ldc + n..r * ldc + ldc].iter().all(|&v| v == 7.0), "{isa:?} wrote past n");
            }
        }
        eprintln!("{isa:?}: worst grouped GEMM error {worst:.2e} (relative to 1+|c|, per sqrt(k))");
    }
}

/// The refinement window's correlation on edge shapes (one pixel, tails of the 8- and 16-pixel
/// blocks, channels not a multiple of eight): every ISA bit-exact against the scalar oracle,
/// and the oracle within rounding of a plain f64 dot product; the pixels' inverse norms
/// (the max-norm argmax) on every ISA bit-exact against one-pixel correlations.
#[test]
fn window_dots_edge_shapes_on_every_isa() {
    let oracle = Isa::Scalar.kernels().unwrap();
    for &f in &[1usize, 3, 7, 8, 9, 16, 31, 32, 33, 64] {
        for &n in &[1usize, 2, 7, 8, 9, 15, 16, 17, 27, 31, 32, 33, 43, 64] {
            let d = random(f, (f * 100 + n) as u64);
            let px = random(n * f, (f * 100 + n) as u64 + 7);
            let mut want = vec![0f32; n];
            (oracle.window_dots)(&d, &px, &mut want);
            for (p, &w) in want.iter().enumerate() {
                let exact: f64 = (0..f).map(|c| d[c] as f64 * px[p * f + c] as f64).sum();
                let scale: f64 = (0..f).map(|c| (d[c] as f64 * px[p * f + c] as f64).abs()).sum();
                assert!((w as f64 - exact).abs() <= 1e-6 * scale.max(1e-30) * (f as f64), "f {f} n {n} pixel {p}: {w} vs {exact}");
            }
            // The inverse norms of the same pixels: the oracle's one-pixel dot of each with
            // itself, and within rounding of an f64 norm.
            let inv_want: Vec<f32> = (0..n)
                .map(|p| {
                    let (x, mut sq) = (&px[p * f..(p + 1) * f], [0f32]);
                    (oracle.window_dots)(x, x, &mut sq);
                    let exact = 1.0 / x.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt();
                    let v = 1.0 / sq[0].sqrt().max(f32::MIN_POSITIVE);
                    assert!((v as f64 - exact).abs() <= 1e-6 * exact * f as f64, "f {f} pixel {p}: inverse norm {v} vs {exact}");
                    v
                })
                .collect();
            for isa in Isa::available() {
                let k = isa.kernels().unwrap();
                let mut got = vec![0f32; n];
                (k.window_dots)(&d, &px, &mut got);
                assert_eq!(got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "{isa:?} f {f} n {n}");
                (k.inv_norms)(&px, &mut got);
                assert_eq!(got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), inv_want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "{isa:?} inverse norms f {f} n {n}");
            }
        }
    }
}

/// The FPN's bilinear upsample + add on edge shapes (channel counts around the 8- and
/// 16-lane vectors, one pixel to a whole chunk, taps anywhere in the source pieces, weights
/// 0 and 1 included): every ISA bit-exact against the scalar oracle, which
/// `ops_vs_candle::upsample_add_matches_candle` checks against candle's op.
#[test]
fn bilinear_add_edge_shapes_on_every_isa() {
    use sam_runtime::kernels::elementwise::Tap;
    let oracle = Isa::Scalar.kernels().unwrap();
    for &c in &[1usize, 3, 7, 8, 9, 15, 16, 17, 31, 32, 33, 64] {
        for &n in &[1usize, 2, 7, 16, 17, 33, 64] {
            let cols = n / 2 + 2;
            let (r0, r1) = (random(cols * c, (c * 100 + n) as u64), random(cols * c, (c * 100 + n) as u64 + 1));
            let mut rng = SplitMix::new((c * 1000 + n) as u64);
            let taps: Vec<Tap> = (0..n)
                .map(|p| {
                    let i0 = (rng.next_u64() % cols as u64) as usize;
                    let i1 = (i0 + 1).min(cols - 1);
                    let w = [0.0, 1.0, 0.25, 0.75, rng.uniform() as f32][p % 5];
                    Tap { i0: i0 * c, i1: i1 * c, w }
                })
                .collect();
            let o = random(n * c, (c * 100 + n) as u64 + 2);
            for wy in [0.0f32, 0.25, 0.75, 1.0] {
                let mut want = o.clone();
                (oracle.bilinear_add)(&mut want, &r0, &r1, &taps, wy);
                for isa in Isa::available() {
                    let mut got = o.clone();
                    ((isa.kernels().unwrap()).bilinear_add)(&mut got, &r0, &r1, &taps, wy);
                    assert_eq!(got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "{isa:?} c {c} n {n} wy {wy}");
                }
            }
        }
    }
}

/// The refinement's argmax, hand-derived: a query descriptor (1, 0, 0) against a 3×3 target
/// whose centre is the same feature (dot 1, max-norm score 1 / max(1, 1) = 1), with a pixel
/// larger and off its direction, (2, 2, 0) (dot 2, 2 / 2.83 = 0.71), one weaker along it,
/// (0.5, 0, 0) (dot 0.5, 0.5 / 1: a plain cosine would tie it with the centre, and take it,
/// first in raster order), a zero pixel and (0.25, 0.25, 0.25) elsewhere. The dot's argmax
/// takes the larger pixel, the max-norm's the identical one (score 1). A shorter query,
/// (0.8, 0, 0): the dot's argmax the larger pixel again (dot 1.6), the max-norm's the
/// centre (0.8 / max(0.8, 1) = 0.8 against 1.6 / 2.83 = 0.57 and 0.4 / 0.8 = 0.5), its
/// logit on the dot's scale 0.8 x |q| = 0.64, not the dot 0.8; every ISA, and the inverse
/// norms against f64.
#[test]
fn the_window_argmax_by_dot_and_by_max_norm() {
    use sam_runtime::engine::ops;
    use sam_runtime::engine::threads::{PerThread, Threads};
    use sam_runtime::kernels::Buf;
    let (w, h, f) = (3usize, 3usize, 3usize);
    let mut tgt = vec![0.25f32; w * h * f];
    tgt[0..f].fill(0.0);
    tgt[f..2 * f].copy_from_slice(&[0.5, 0.0, 0.0]);
    tgt[4 * f..5 * f].copy_from_slice(&[1.0, 0.0, 0.0]);
    tgt[5 * f..6 * f].copy_from_slice(&[2.0, 2.0, 0.0]);
    let th = Threads::new(2).unwrap();
    let stage = PerThread::new(th.count(), || Buf::zeroed(64));
    for isa in Isa::available() {
        let kern = isa.kernels().unwrap();
        let mut inv = vec![0f32; w * h];
        ops::inv_norms(&kern, &th, &tgt, f, &mut inv, &stage);
        for (p, &v) in inv.iter().enumerate() {
            let n = tgt[p * f..(p + 1) * f].iter().map(|&x| x as f64 * x as f64).sum::<f64>().sqrt();
            let want = if n == 0.0 { 1.0 / f32::MIN_POSITIVE as f64 } else { 1.0 / n };
            assert!((v as f64 - want).abs() <= 1e-6 * want, "{isa:?} pixel {p}: {v} vs {want}");
        }
        let cases = [(1.0, None, [2.0, 1.0], 2.0), (1.0, Some(&inv[..]), [1.0, 1.0], 1.0), (0.8, None, [2.0, 1.0], 1.6), (0.8, Some(&inv[..]), [1.0, 1.0], 0.64)];
        for (q, by, want_px, want_score) in cases {
            let (mut out, mut score, mut order) = ([[0f32; 2]], [0f32], Vec::new());
            ops::refine(&kern, &th, &[q, 0.0, 0.0], &tgt, 1, w, h, f, 3, 0, &[[0, 0]], &[[1.0, 1.0]], by, &mut out, &mut score, &mut order, &stage);
            assert_eq!(out[0], want_px, "{isa:?} |q| {q} max-norm {}", by.is_some());
            assert!((score[0] - want_score).abs() <= 1e-6, "{isa:?} |q| {q} max-norm {}: logit {} vs {want_score}", by.is_some(), score[0]);
        }
    }
}

/// Window centres, derived by hand: on a 100-pixel side with half-side 13, a centre at 14
/// or 15 (a window from pixel 1 or 2) moves to 13 (from pixel 0) under a snap of 2, one at
/// 16 (from 3) stays; at the far edge (last pixel 99) 84 and 85 (windows to 97, 98) move
/// to 86, 83 stays; rounding half up and the clamp come first (-3 -> 0, 200 -> 99, and
/// neither moves: their windows already reach the edge); a window wider than the image
/// stays; a snap of 0 never moves one.
#[test]
fn window_centres_snap_onto_an_edge_1_or_2_pixels_away() {
    use sam_runtime::engine::ops::window_centre;
    let c = |x: f32, snap: usize| window_centre([x, 50.0], 100, 100, 13, snap)[0];
    for (x, want) in [(13.6, 13), (14.0, 13), (14.6, 13), (15.4, 13), (15.5, 16), (84.0, 86), (85.0, 86), (83.0, 83), (86.0, 86), (-3.0, 0), (200.0, 99), (50.0, 50)] {
        assert_eq!(c(x, 2), want, "x {x}");
    }
    for x in [14.0, 15.0, 84.0, 85.0] {
        assert_eq!(c(x, 0), x as usize, "x {x} without a snap");
    }
    assert_eq!(window_centre([5.0, 14.0], 10, 100, 13, 2), [5, 13], "each axis on its own");
    // The refinement itself: a target whose only strong pixel is the first column, the
    // window (half-side 2) centred at column 3 on a 10-pixel row: out of reach without the
    // snap, found with a snap of 1.
    let (w, h, f) = (10usize, 1usize, 1usize);
    let mut tgt = vec![0.1f32; w * h * f];
    tgt[0] = 1.0;
    let th = sam_runtime::engine::threads::Threads::new(1).unwrap();
    let stage = sam_runtime::engine::threads::PerThread::new(th.count(), || sam_runtime::kernels::Buf::zeroed(64));
    let kern = Isa::Scalar.kernels().unwrap();
    for (snap, want) in [(0usize, [1.0f32, 0.0]), (1, [0.0, 0.0])] {
        let (mut out, mut score, mut order) = ([[0f32; 2]], [0f32], Vec::new());
        sam_runtime::engine::ops::refine(&kern, &th, &[1.0f32], &tgt, 1, w, h, f, 5, snap, &[[0, 0]], &[[3.0, 0.0]], None, &mut out, &mut score, &mut order, &stage);
        assert_eq!(out[0], want, "snap {snap}");
    }
}

#[test]
fn exp_and_gelu_worst_errors_on_a_sweep() {
    let oracle = Isa::Scalar.kernels().unwrap();
    let (mut we, mut wg) = (0f64, 0f64);
    for i in 0..=200_000 {
        let x = -87.0 + 175.0 * i as f32 / 200_000.0;
        let mut v = [x];
        (oracle.exp_sub_sum)(&mut v, 0.0);
        let e = (x as f64).exp();
        we = we.max(((v[0] as f64 - e) / e).abs() / (EXP_REL + EXP_REL_PER_X * x.abs() as f64));
        let xg = x / 8.0;
        let mut g = [xg];
        (oracle.gelu)(&mut g);
        let xd = xg as f64;
        let want = 0.5 * xd * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (xd + 0.044715 * xd.powi(3))).tanh());
        wg = wg.max((g[0] as f64 - want).abs() / (1.0 + want.abs()));
    }
    eprintln!("worst exp relative error {we:.2} of its bound, worst GELU error {wg:.2e}");
    assert!(we < 1.0 && wg < GELU_ABS);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    #[test]
    fn gemm_random_shapes(m in 1usize..70, n in 1usize..90, k in 1usize..300, seed in any::<u64>()) {
        for isa in Isa::available() {
            check_gemm(isa, m, n, k, seed);
        }
    }

    #[test]
    fn elementwise_simd_paths_are_bit_exact(n in 1usize..300, seed in any::<u64>()) {
        let x: Vec<f32> = random(n, seed).iter().map(|v| v * 4.0).collect();
        let w = random(n, seed + 1);
        let b = random(n, seed + 2);
        let oracle = Isa::Scalar.kernels().unwrap();
        for isa in Isa::available() {
            let k = isa.kernels().unwrap();
            let (mut a1, mut a2) = (x.clone(), x.clone());
            let s1 = (oracle.exp_sub_sum)(&mut a1, 1.5);
            let s2 = (k.exp_sub_sum)(&mut a2, 1.5);
            prop_assert_eq!(s1.to_bits(), s2.to_bits());
            prop_assert_eq!(&a1, &a2);
            prop_assert_eq!((oracle.row_max)(&x).to_bits(), (k.row_max)(&x).to_bits());
            let (mut g1, mut g2) = (x.clone(), x.clone());
            (oracle.gelu)(&mut g1);
            (k.gelu)(&mut g2);
            prop_assert_eq!(&g1, &g2);
            let (mut l1, mut l2) = (x.clone(), x.clone());
            (oracle.layer_norm)(&mut l1, &w, &b, 1e-5);
            (k.layer_norm)(&mut l2, &w, &b, 1e-5);
            prop_assert_eq!(&l1, &l2);
        }
    }

    /// Winograd transforms of a block of tiles (image borders, partial tiles at the right
    /// and bottom, channel tails, the residual and ReLU epilogue): every ISA's bits equal
    /// the scalar oracle's.
    #[test]
    fn winograd_simd_transforms_are_bit_exact(cin in 1usize..70, h in 1usize..19, w in 1usize..23, t0 in 0usize..4, relu in any::<bool>(), seed in any::<u64>()) {
        use sam_runtime::engine::threads::SyncPtr;
        use sam_runtime::kernels::winograd::{plane, P, T, TILES};
        let (th, tw) = (h.div_ceil(T), w.div_ceil(T));
        let tiles = th * tw;
        let t0 = t0.min(tiles - 1);
        let t1 = (t0 + TILES).min(tiles);
        let x = random(h * w * cin, seed);
        let m = random(P * plane(cin), seed + 1);
        let bias = random(cin, seed + 2);
        let res = random(h * w * cin, seed + 3);
        let zeros = vec![0.0; cin];
        let run = |k: &sam_runtime::kernels::Kernels| {
            let mut rows = vec![0.0; 2 * P * cin];
            let mut v = vec![0.0; P * plane(cin)];
            (k.wino_input)(k, &x, h, w, cin, tw, t0, t1, &zeros, &mut rows, &mut v);
            let mut y = vec![0.0f32; h * w * cin];
            let mut buf = vec![0.0; (T * T + T) * cin];
            // SAFETY: `y` is the whole [h·w × cin] output, written by this thread only.
            unsafe { (k.wino_output)(k, &m, cin, h, w, tw, t0, t1, &bias, Some(&res), relu, SyncPtr(y.as_mut_ptr()), &mut buf) };
            (v.iter().map(|f| f.to_bits()).collect::<Vec<_>>(), y.iter().map(|f| f.to_bits()).collect::<Vec<_>>())
        };
        let want = run(&Isa::Scalar.kernels().unwrap());
        for isa in Isa::available() {
            let got = run(&isa.kernels().unwrap());
            prop_assert!(got.0 == want.0, "{:?} input transform differs", isa);
            prop_assert!(got.1 == want.1, "{:?} output transform differs", isa);
        }
    }

    #[test]
    fn exp_and_gelu_match_libm(x in -87.0f32..88.0) {
        let oracle = Isa::Scalar.kernels().unwrap();
        let mut v = [x];
        (oracle.exp_sub_sum)(&mut v, 0.0);
        let bound = EXP_REL + EXP_REL_PER_X * x.abs() as f64;
        prop_assert!(((v[0] as f64 - (x as f64).exp()) / (x as f64).exp()).abs() < bound, "exp({}) = {}", x, v[0]);
        let mut g = [x / 8.0];
        (oracle.gelu)(&mut g);
        let xd = (x / 8.0) as f64;
        let want = 0.5 * xd * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (xd + 0.044715 * xd.powi(3))).tanh());
        prop_assert!((g[0] as f64 - want).abs() < GELU_ABS * (1.0 + want.abs()), "gelu({}) = {} vs {}", xd, g[0], want);
    }
}
