//! The f16 variant (half storage of weights and activations, f32 accumulation) against
//! independent computations: the converters against the `half` crate's software
//! conversion (`*_const`: its plain `from_f32`/`to_f32` use the CPU's F16C where there is
//! one, the instruction the SIMD paths use) (bit-exact); the half-panel GEMM against the f32 GEMM on the widened panel
//! (bit-exact: widening is exact); the generated f16 kernels against the generic ones; the
//! whole sam-tiny graph against the f32 engine within the tolerances of `tolerances.rs`,
//! and so is the f32 engine with bf16 products (`EngineOptions::bf16_products`).

#![allow(clippy::needless_range_loop)]

mod common;

use sam_runtime::engine::ops::{self, AttnScratch};
use sam_runtime::engine::pack::SLinear;
use sam_runtime::engine::threads::{PerThread, Threads};
use sam_runtime::engine::{BatchMatches, EncodedImage, Engine, EngineOptions};
use sam_runtime::kernels::{f16, pack_b, packed_len, Buf, Elem, Isa, Panels};
use sam_runtime::pipeline::{load_image, prepare, Prepared};
use sam_runtime::weights::{self, SplitMix};
use sam_spec::{Spec, WindowArgmax};

use common::tolerances::{BF16_MAP_REL, BF16_WINDOW_REL, F16_MAP_REL, F16_WINDOW_REL};

fn rand(n: usize, rng: &mut SplitMix, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.normal() as f32 * scale).collect()
}

fn same_bits(a: f32, b: f32) -> bool {
    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
}

#[test]
fn converters_are_bit_exact_with_the_software_conversion() {
    let mut rng = SplitMix::new(3);
    // Every half bit pattern, and floats of every magnitude: subnormal halves, ties,
    // overflow to infinity, signed zeros.
    let halves: Vec<f16> = (0..=u16::MAX).map(f16::from_bits).collect();
    let mut floats: Vec<f32> = vec![0.0, -0.0, 1.0, -1.0, 65504.0, 65519.0, 65520.0, 1e6, -1e6, 5.96e-8, 2.98e-8, 6.1e-5, f32::INFINITY, f32::NEG_INFINITY];
    for e in -30..18 {
        floats.extend((0..200).map(|_| rng.normal() as f32 * 2f32.powi(e)));
    }
    // Exact ties between neighbouring halves (round to even).
    floats.extend((0..2000u16).map(|b| (f16::from_bits(b + 0x3c00).to_f32_const() + f16::from_bits(b + 0x3c01).to_f32_const()) / 2.0));
    for isa in Isa::available() {
        let k = isa.kernels().unwrap();
        for len in [0usize, 1, 7, 8, 15, 16, 17, 33, halves.len()] {
            let mut got = vec![0f32; len];
            (k.gemm.h2f)(&halves[..len], &mut got);
            for (h, g) in halves[..len].iter().zip(&got) {
                assert!(same_bits(h.to_f32_const(), *g), "{isa:?} h2f {:#06x}: {g} vs {}", h.to_bits(), h.to_f32_const());
            }
        }
        for len in [1usize, 7, 8, 15, 16, 17, 33, floats.len()] {
            let mut got = vec![f16::ZERO; len];
            (k.f2h)(&floats[..len], &mut got);
            for (f, g) in floats[..len].iter().zip(&got) {
                assert_eq!(g.to_bits(), f16::from_f32_const(*f).to_bits(), "{isa:?} f2h {f:e}");
            }
        }
    }
}

#[test]
fn half_panel_gemm_equals_the_f32_gemm_on_the_widened_panel() {
    let mut rng = SplitMix::new(11);
    // Tails of every tile: 1×N, sizes not divisible by MR / NR, depths across KC.
    // 12 rows (one AVX-512 tile, not widened first) with 16 and 33 columns reach the half
    // panels' assembly tiles.
    let shapes = [(1usize, 1usize, 1usize), (1, 33, 5), (7, 31, 17), (8, 32, 32), (9, 33, 255), (12, 16, 41), (12, 33, 64), (13, 64, 256), (50, 70, 257), (96, 17, 600)];
    for isa in Isa::available() {
        let kern = isa.kernels().unwrap();
        let nr = kern.gemm.nr;
        for &(m, n, k) in &shapes {
            let a = rand(m * k, &mut rng, 1.0);
            let b: Vec<f16> = rand(k * n, &mut rng, 1.0).into_iter().map(f16::from_f32).collect();
            let wide: Vec<f32> = b.iter().map(|h| h.to_f32()).collect();
            let (mut ph, mut pf) = (vec![f16::ZERO; packed_len(k, n, nr)], vec![0f32; packed_len(k, n, nr)]);
            pack_b(&mut ph, &b, k, n, n, nr);
            pack_b(&mut pf, &wide, k, n, n, nr);
            for acc in [false, true] {
                let init = rand(m * n, &mut rng, 1.0);
                let (mut ch, mut cf) = (init.clone(), init);
                kern.gemm.run(m, &a, k, Panels::new(&ph, k, n, nr), &mut ch, n, acc);
                kern.gemm.run(m, &a, k, Panels::new(&pf, k, n, nr), &mut cf, n, acc);
                assert_eq!(ch, cf, "{isa:?} {m}x{n}x{k} acc {acc}");
                // Grouped (a convolution's kernel rows, never widened first): one group of
                // depth k, rows `k` apart.
                kern.gemm.run_grouped(m, &a, k, 1, k, 0, Panels::new(&ph, k, n, nr), &mut ch, n, acc);
                kern.gemm.run_grouped(m, &a, k, 1, k, 0, Panels::new(&pf, k, n, nr), &mut cf, n, acc);
                assert_eq!(ch, cf, "{isa:?} grouped {m}x{n}x{k} acc {acc}");
            }
        }
    }
}

#[test]
fn generated_f16_attention_is_bit_identical_to_the_generic_kernel() {
    use sam_runtime::engine::compiled::sam_tiny_f16 as gen;
    let (d, heads) = (gen::D_MODEL, gen::HEADS);
    let mut rng = SplitMix::new(5);
    for isa in Isa::available() {
        let kern = isa.kernels().unwrap();
        let th = Threads::new(2).unwrap();
        for &(nq, nk) in &[(1usize, 1usize), (70, 300), (130, 257)] {
            let h = |v: Vec<f32>| -> Vec<f16> { v.into_iter().map(f16::from_f32).collect() };
            let (q, kk, v) = (rand(nq * d, &mut rng, 1.0), rand(nk * d, &mut rng, 1.0), rand(nk * d, &mut rng, 1.0));
            let (kl, vl) = ops::heads_len(&kern, nk, d, heads);
            let (mut kp, mut vp) = (vec![f16::ZERO; kl], vec![f16::ZERO; vl]);
            ops::pack_heads(&kern, &th, &h(kk.clone()), &h(v.clone()), nk, d, heads, &mut kp, &mut vp);
            let (mut kpf, mut vpf) = (vec![0f32; kl], vec![0f32; vl]);
            ops::pack_heads(&kern, &th, &kk, &v, nk, d, heads, &mut kpf, &mut vpf);
            let sc = PerThread::new(2, || AttnScratch::new(gen::HEAD_DIM));
            let g = gen::kernels(isa);
            // Input cross-attention: f32 queries, half keys and values.
            let (mut a, mut b) = (vec![0f32; nq * d], vec![0f32; nq * d]);
            ops::attention::<f32, f16, f32>(&kern, &th, &q, nq, d, heads, &kp, &vp, nk, &mut a, &sc);
            (g.attn_in)(&kern, &th, &q, nq, d, heads, &kp, &vp, nk, &mut b, &sc);
            assert_eq!(a, b, "{isa:?} in {nq}x{nk}");
            // Output cross-attention: half queries and output, f32 keys and values.
            let qh = h(q.clone());
            let (mut a, mut b) = (vec![f16::ZERO; nq * d], vec![f16::ZERO; nq * d]);
            ops::attention::<f16, f32, f16>(&kern, &th, &qh, nq, d, heads, &kpf, &vpf, nk, &mut a, &sc);
            (g.attn_out)(&kern, &th, &qh, nq, d, heads, &kpf, &vpf, nk, &mut b, &sc);
            assert_eq!(a, b, "{isa:?} out {nq}x{nk}");
        }
    }
}

#[test]
fn shipped_specs_compile_an_f16_variant() {
    for name in ["sam", "sam-tiny"] {
        let spec = Spec::shipped(name).unwrap();
        let eng = Engine::<f16>::new(&spec, &weights::init(&spec, 1), &EngineOptions { isa: Some(Isa::Scalar), threads: 1, ..Default::default() }).unwrap();
        assert_eq!((eng.compiled(), eng.attention_kernel(), eng.dtype()), (Some(name), "attn_online_f16_d32__scalar", "f16"));
    }
}

#[test]
fn f16_structured_kernels_keep_positional_halves_bit_identical() {
    let spec = common::tiny_spec(128);
    let w = weights::init(&spec, 13);
    let (d, f) = (spec.d_model(), spec.latent.mlp_hidden);
    let half = d / 2;
    let mut rng = SplitMix::new(78);
    let n = 70;
    let x: Vec<f16> = rand(n * d, &mut rng, 1.0).into_iter().map(f16::from_f32).collect();
    let mut x2 = x.clone();
    for r in 0..n {
        for v in &mut x2[r * d..r * d + half] {
            *v = f16::from_f32(rng.normal() as f32);
        }
    }
    fn pos<T: Copy>(y: &[T], width: usize) -> Vec<T> {
        y.chunks(width).flat_map(|r| r[width / 2..].to_vec()).collect()
    }
    for isa in Isa::available() {
        let kern = isa.kernels().unwrap();
        let th = Threads::new(2).unwrap();
        for (name, out, inp) in [("latent.self.0.v", [half, half], [half, half]), ("latent.self.0.mlp.up", [f / 2, f / 2], [half, half])] {
            let s = SLinear::<f16>::load(&w, name, &spec.structure.value, out, inp, kern.gemm.nr);
            let stage = PerThread::new(2, || Buf::zeroed(ops::ROWS * 2 * (d + f)));
            // Half in, half out (the target projections) and half in, f32 out.
            let (mut a, mut b) = (vec![f16::ZERO; n * s.out], vec![f16::ZERO; n * s.out]);
            ops::slinear(&kern, &th, &s, &x, n, &mut a, &stage);
            ops::slinear(&kern, &th, &s, &x2, n, &mut b, &stage);
            assert_eq!(pos(&a, s.out), pos(&b, s.out), "{isa:?} {name}");
            assert_ne!(a, b, "{isa:?} {name}: the visual halves should differ");
            let (mut a, mut b) = (vec![0f32; n * s.out], vec![0f32; n * s.out]);
            ops::slinear(&kern, &th, &s, &x, n, &mut a, &stage);
            ops::slinear(&kern, &th, &s, &x2, n, &mut b, &stage);
            assert_eq!(pos(&a, s.out), pos(&b, s.out), "{isa:?} {name} f32 out");
        }
    }
}

fn prepared(spec: &Spec, rel: &str, crop: (u32, u32, u32, u32)) -> Prepared {
    let img = load_image(common::data_dir().join(rel)).unwrap().crop_imm(crop.0, crop.1, crop.2, crop.3);
    prepare(spec, &img, rel).unwrap()
}

struct Run<E> {
    src: EncodedImage<E>,
    tgt: EncodedImage<E>,
    matches: BatchMatches,
    maps: Vec<f32>,
    bytes: (usize, usize),
}

#[allow(clippy::too_many_arguments)]
fn run<E: Elem>(spec: &Spec, w: &weights::Weights, isa: Isa, threads: usize, bf16_products: bool, s: &Prepared, t: &Prepared, q: &[[usize; 2]]) -> Run<E> {
    let eng = Engine::<E>::new(spec, w, &EngineOptions { isa: Some(isa), threads, direct_conv: false, bf16_products }).unwrap();
    let mut ws = eng.workspace();
    let (mut es, mut et) = (EncodedImage::default(), EncodedImage::default());
    eng.encode(s, &mut ws, &mut es).unwrap();
    eng.encode(t, &mut ws, &mut et).unwrap();
    let mut out = BatchMatches::default();
    let mut maps = vec![0.0; q.len() * et.tokens_len()];
    eng.match_batch(&mut ws, &es, &mut et, q, &mut out, Some(&mut maps)).unwrap();
    let bytes = (eng.weight_bytes(), ws.bytes() + es.bytes() + et.bytes());
    Run { src: es, tgt: et, matches: out, maps, bytes }
}

/// The f32 window scores of query `i` around its coarse match: the gap between the best
/// and second-best, relative to the best's magnitude, to tell a tie from an error (window
/// scores are unnormalised dot products, so their rounding error scales with them).
fn window_gap(r: &Run<f32>, spec: &Spec, q: [usize; 2], centre: [f32; 2]) -> f32 {
    let (f, win) = (spec.refinement.fpn_channels, spec.refinement.window as isize);
    let (w, h) = (r.tgt.width, r.tgt.height);
    let desc = &r.src.refine[(q[1] * r.src.width + q[0]) * f..][..f];
    let c = ops::window_centre(centre, w, h, (win / 2) as usize, spec.refinement.edge_snap);
    let norm = |v: &[f32]| v.iter().map(|a| a * a).sum::<f32>().sqrt();
    let desc_norm = norm(desc);
    let mut s: Vec<f32> = Vec::new();
    for dy in -(win / 2)..=win / 2 {
        for dx in -(win / 2)..=win / 2 {
            let (x, y) = (c[0] as isize + dx, c[1] as isize + dy);
            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                let p = &r.tgt.refine[(y as usize * w + x as usize) * f..][..f];
                let dot: f32 = desc.iter().zip(p).map(|(a, b)| a * b).sum();
                // What the window's argmax ranks.
                s.push(match spec.refinement.argmax {
                    WindowArgmax::Dot => dot,
                    WindowArgmax::MaxNorm => dot / desc_norm.max(norm(p)),
                });
            }
        }
    }
    s.sort_by(|a, b| b.total_cmp(a));
    (s[0] - s[1]) / s[0].abs().max(1e-6)
}

#[test]
fn f16_engine_agrees_with_f32_and_halves_the_memory() {
    let spec = common::tiny_spec(192);
    let (wr, ar) = agree(&spec, 21, ("homography/graf/1.png", "homography/graf/2.png"), (220, 160, 320, 240), Half::F16);
    assert!(wr < 0.52 && ar < 0.55, "f16 memory is not about half: weights {wr:.3}, activations {ar:.3}");
}

/// `EngineOptions::bf16_products` (the linear layers' products in bf16) against the plain
/// f32 engine, within bf16's tolerances; its linear weights take half the memory.
#[test]
fn bf16_products_agree_with_f32() {
    let spec = common::tiny_spec(192);
    let (wr, _) = agree(&spec, 21, ("homography/graf/1.png", "homography/graf/2.png"), (220, 160, 320, 240), Half::Bf16Products);
    assert!(wr < 0.9, "bf16 weights take {wr:.3} of f32's");
    for (_, spec) in common::tiny_ablations() {
        agree(&spec, 4, ("homography/boat/1.png", "homography/boat/2.png"), (300, 200, 256, 192), Half::Bf16Products);
    }
}

/// What [`agree`] compares with the f32 engine.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Half {
    /// The f16 variant.
    F16,
    /// The f32 variant with `bf16_products`.
    Bf16Products,
}

#[test]
fn f16_ablation_variants_agree_with_f32() {
    // Dense masks, the positional encoding added, no latents / output CA / refinement:
    // the other data paths.
    for (_, spec) in common::tiny_ablations() {
        agree(&spec, 4, ("homography/boat/1.png", "homography/boat/2.png"), (300, 200, 256, 192), Half::F16);
    }
}

/// f16 (or bf16 products) against f32 on one pair, every ISA; returns the memory ratios to
/// f32 (weights, activations).
fn agree(spec: &Spec, seed: u64, pair: (&str, &str), crop: (u32, u32, u32, u32), how: Half) -> (f64, f64) {
    let (map_rel, window_rel) = match how {
        Half::F16 => (F16_MAP_REL, F16_WINDOW_REL),
        Half::Bf16Products => (BF16_MAP_REL, BF16_WINDOW_REL),
    };
    // The map's own argmax, so that only near-ties of the map may differ (re-ranking
    // candidates by map + window logits is checked against the reference in engine.rs).
    let mut one = spec.clone();
    one.refinement.candidates = 1;
    let spec = &one;
    let w = weights::init(spec, seed);
    let s = prepared(spec, pair.0, crop);
    let t = prepared(spec, pair.1, crop);
    let q: Vec<[usize; 2]> = (0..spec.latent.queries).map(|i| [(i * 37 + 5) % s.width, (i * 23 + 3) % s.height]).collect();
    // Matches, maps and memory of the half side.
    let half = |isa, threads| match how {
        Half::F16 => {
            let r = run::<f16>(spec, &w, isa, threads, false, &s, &t, &q);
            (r.matches, r.maps, r.bytes)
        }
        Half::Bf16Products => {
            let r = run::<f32>(spec, &w, isa, threads, true, &s, &t, &q);
            (r.matches, r.maps, r.bytes)
        }
    };
    let mut ratios = (0.0, 0.0);
    for isa in Isa::available() {
        let rf = run::<f32>(spec, &w, isa, 2, false, &s, &t, &q);
        let (rh_matches, rh_maps, rh_bytes) = half(isa, 2);
        let tn = rf.tgt.tokens_len();
        // Relative to the largest map value: unnormalised tokens (no output cross-attention)
        // give larger scores and proportionally larger rounding.
        let scale = rf.maps.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = rf.maps.iter().zip(&rh_maps).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max) / scale;
        let (mut agree, mut refined_same, mut worst_gap) = (0, 0, 0f32);
        for i in 0..q.len() {
            let (cf, ch) = (rf.matches.cells[i], rh_matches.cells[i]);
            let row = &rf.maps[i * tn..(i + 1) * tn];
            if cf != ch {
                // Only a near-tie of the f32 map may flip the argmax.
                assert!(row[cf] - row[ch] < map_rel * scale, "{isa:?} query {i}: argmax {ch} vs f32 {cf} (gap {} of {scale})", row[cf] - row[ch]);
                continue;
            }
            agree += 1;
            let (a, b) = (rf.matches.refined[i], rh_matches.refined[i]);
            if a == b {
                refined_same += 1;
            } else {
                let gap = window_gap(&rf, spec, q[i], rf.matches.coarse[i]);
                worst_gap = worst_gap.max(gap);
                assert!(gap < window_rel, "{isa:?} query {i}: refined {b:?} vs f32 {a:?}, f32 window gap {gap} (relative)");
            }
        }
        ratios = (rh_bytes.0 as f64 / rf.bytes.0 as f64, rh_bytes.1 as f64 / rf.bytes.1 as f64);
        eprintln!(
            "{} {how:?} {isa:?}: worst map diff {worst:e} of the largest |value| {scale:e}, argmax agree {agree}/{}, refined same {refined_same}/{agree} (largest relative f32 window gap at a difference {worst_gap:e}); memory {how:?}/f32: weights {:.3}, activations {:.3}",
            spec.name,
            q.len(),
            ratios.0,
            ratios.1
        );
        assert!(worst < map_rel, "{isa:?}: maps differ by {worst} of the largest value");
        assert!(agree * 10 >= q.len() * 9, "{isa:?}: only {agree} argmax agree");
        // Bit-identical for another thread count.
        let (m1, maps1, _) = half(isa, 1);
        assert!(m1 == rh_matches && maps1 == rh_maps, "{how:?} {isa:?}: 1 vs 2 threads");
    }
    ratios
}
