//! Engine ops against the candle ops the reference graph uses, on random shapes that
//! include tails (sizes not divisible by the GEMM tiles, the attention's query and key
//! tiles, the convolution's pixel blocks), for every ISA this CPU runs.

mod common;

use std::collections::BTreeMap;

use candle_core::{Device, Tensor, D};
use proptest::prelude::*;
use sam_runtime::engine::ops::{self, AttnScratch};
use sam_runtime::engine::threads::{PerThread, Threads};
use sam_runtime::kernels::{f16, pack_b_transposed, packed_len, Buf, Isa, Panels};
use sam_runtime::weights::{SplitMix, Weights};

fn rand(n: usize, rng: &mut SplitMix, s: f32) -> Vec<f32> {
    (0..n).map(|_| rng.normal() as f32 * s).collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]

    #[test]
    fn attention_matches_candle(nq in 1usize..150, nk in 1usize..600, heads in 1usize..4, seed in any::<u64>()) {
        let dh = 32;
        let d = heads * dh;
        let mut rng = SplitMix::new(seed);
        let (q, k, v) = (rand(nq * d, &mut rng, 0.3), rand(nk * d, &mut rng, 0.3), rand(nk * d, &mut rng, 1.0));
        // Reference: per head softmax(q kᵀ) v, the values half-major as the engine stores them.
        let t = |x: &[f32], n: usize| Tensor::from_slice(x, (n, heads, dh), &Device::Cpu).unwrap().transpose(0, 1).unwrap().contiguous().unwrap();
        let half = dh / 2;
        let vt = {
            let vv = Tensor::from_slice(&v, (nk, d), &Device::Cpu).unwrap();
            let vis = vv.narrow(1, 0, d / 2).unwrap().reshape((nk, heads, half)).unwrap();
            let pos = vv.narrow(1, d / 2, d / 2).unwrap().reshape((nk, heads, half)).unwrap();
            Tensor::cat(&[vis, pos], 2).unwrap().transpose(0, 1).unwrap().contiguous().unwrap()
        };
        let s = t(&q, nq).matmul(&t(&k, nk).t().unwrap()).unwrap();
        let o = candle_nn::ops::softmax(&s, D::Minus1).unwrap().matmul(&vt).unwrap(); // [h, nq, dh]
        let o = o.transpose(0, 1).unwrap();
        let want = Tensor::cat(&[o.narrow(2, 0, half).unwrap().reshape((nq, d / 2)).unwrap(), o.narrow(2, half, half).unwrap().reshape((nq, d / 2)).unwrap()], 1)
            .unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for isa in Isa::available() {
            let kern = isa.kernels().unwrap();
            let th = Threads::new(2).unwrap();
            let (kl, vl) = ops::heads_len(&kern, nk, d, heads);
            let (mut kp, mut vp) = (vec![0.0; kl], vec![0.0; vl]);
            ops::pack_heads(&kern, &th, &k, &v, nk, d, heads, &mut kp, &mut vp);
            let sc = PerThread::new(2, || AttnScratch::new(dh));
            let mut out = vec![0.0; nq * d];
            // The engine takes queries pre-scaled (the 1/sqrt(dh) lives in the packed query
            // weights); the reference above uses the same unscaled q, so they compare directly.
            ops::attention::<f32, f32, f32>(&kern, &th, &q, nq, d, heads, &kp, &vp, nk, &mut out, &sc);
            let e = max_diff(&out, &want);
            prop_assert!(e < 1e-4, "{:?} {}x{} heads {}: {}", isa, nq, nk, heads, e);
        }
    }

    #[test]
    fn correlation_argmax_matches_candle(lq in 1usize..140, t in 1usize..700, d in 1usize..100, seed in any::<u64>()) {
        let mut rng = SplitMix::new(seed);
        let (q, h) = (rand(lq * d, &mut rng, 1.0), rand(t * d, &mut rng, 1.0));
        let qt = Tensor::from_slice(&q, (lq, d), &Device::Cpu).unwrap();
        let ht = Tensor::from_slice(&h, (t, d), &Device::Cpu).unwrap();
        let maps = qt.matmul(&ht.t().unwrap()).unwrap();
        let want: Vec<Vec<f32>> = maps.to_vec2().unwrap();
        for isa in Isa::available() {
            let kern = isa.kernels().unwrap();
            let th = Threads::new(2).unwrap();
            let nr = kern.gemm.nr;
            let mut hp = vec![0.0; packed_len(d, t, nr)];
            pack_b_transposed(&mut hp, &h, d, t, d, nr);
            let sc = PerThread::new(2, || AttnScratch::new(32));
            let mut best = vec![(0usize, 0f32); lq];
            let mut m = vec![0.0; lq * t];
            ops::correlate_argmax(&kern, &th, &q, lq, d, Panels::new(&hp, d, t, nr), 0.5, &mut best, Some(&mut m), &sc);
            for i in 0..lq {
                let row = &want[i];
                let top = row.iter().cloned().fold(f32::MIN, f32::max);
                prop_assert!(top - row[best[i].0] < 1e-4, "{:?}: argmax {} not a maximum", isa, best[i].0);
                prop_assert!((best[i].1 - 0.5 * top).abs() < 1e-4);
                prop_assert!(max_diff(&m[i * t..(i + 1) * t], &row.iter().map(|v| v * 0.5).collect::<Vec<_>>()) < 1e-4);
            }
        }
    }

    #[test]
    fn convolutions_match_candle(cin in 1usize..20, cout in 1usize..40, k in prop::sample::select(vec![1usize, 3, 5, 7]), stride in 1usize..3,
                                 h in 1usize..6, w in 1usize..40, relu in any::<bool>(), seed in any::<u64>()) {
        // Even sides (the spec guarantees divisibility by the strides); rows up to 156 wide
        // span several of the convolution's pixel tasks, with left and right borders.
        check_conv(cin, cout, k, stride, h * 4, w * 4, relu, seed)?;
    }

    /// Winograd F(4×4, 3×3) on any size (partial tiles at the right and bottom) and on
    /// channel counts up to the shipped specs' 128, against candle.
    #[test]
    fn winograd_convolutions_match_candle_on_any_size(cin in 8usize..140, cout in 1usize..140, h in 1usize..14, w in 1usize..30,
                                                      relu in any::<bool>(), seed in any::<u64>()) {
        check_conv(cin, cout, 3, 1, h, w, relu, seed)?;
    }
}

/// One convolution (BatchNorm folded, residual, optional ReLU) of every ISA, direct and
/// Winograd, f32 and half storage, against candle's conv2d.
#[allow(clippy::too_many_arguments)]
fn check_conv(cin: usize, cout: usize, k: usize, stride: usize, h: usize, w: usize, relu: bool, seed: u64) -> Result<(), TestCaseError> {
    let mut rng = SplitMix::new(seed);
    let x = rand(cin * h * w, &mut rng, 1.0);
    let wt = rand(cout * cin * k * k, &mut rng, 0.3);
    let gamma = rand(cout, &mut rng, 0.5);
    let beta = rand(cout, &mut rng, 0.5);
    let mean = rand(cout, &mut rng, 0.2);
    let var: Vec<f32> = (0..cout).map(|_| 0.5 + rng.uniform() as f32).collect();
    let res = rand(cout * (h / stride) * (w / stride), &mut rng, 1.0);
    // Reference: candle conv2d, BatchNorm with running statistics, residual, ReLU (NCHW).
    let xt = Tensor::from_slice(&x, (1, cin, h, w), &Device::Cpu).unwrap();
    let y = xt.conv2d(&Tensor::from_slice(&wt, (cout, cin, k, k), &Device::Cpu).unwrap(), k / 2, stride, 1, 1).unwrap();
    let c = |v: &[f32]| Tensor::from_slice(v, (1, cout, 1, 1), &Device::Cpu).unwrap();
    let scale = (c(&gamma) / (c(&var) + 1e-5).unwrap().sqrt().unwrap()).unwrap();
    let y = (y.broadcast_sub(&c(&mean)).unwrap().broadcast_mul(&scale).unwrap().broadcast_add(&c(&beta)).unwrap()
        + Tensor::from_slice(&res, (1, cout, h / stride, w / stride), &Device::Cpu).unwrap()).unwrap();
    let y = if relu { y.relu().unwrap() } else { y };
    // NCHW -> NHWC
    let want: Vec<f32> = y.squeeze(0).unwrap().permute((1, 2, 0)).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let mut tensors = BTreeMap::new();
    tensors.insert("p.conv.weight".to_string(), (vec![cout, cin, k, k], wt.clone()));
    for (n, v) in [("weight", &gamma), ("bias", &beta), ("running_mean", &mean), ("running_var", &var)] {
        tensors.insert(format!("p.bn.{n}"), (vec![cout], v.clone()));
    }
    let weights = Weights { tensors };
    let xn: Vec<f32> = (0..h * w).flat_map(|p| (0..cin).map(move |ch| (ch, p))).map(|(ch, p)| x[ch * h * w + p]).collect();
    let rn: Vec<f32> = (0..(h / stride) * (w / stride)).flat_map(|p| (0..cout).map(move |ch| (ch, p))).map(|(ch, p)| res[ch * (h / stride) * (w / stride) + p]).collect();
    for isa in Isa::available() {
        for wino in [false, true] {
            let kern = isa.kernels().unwrap();
            let th = Threads::new(2).unwrap();
            let conv = sam_runtime::engine::pack::Conv::<f32>::load(&weights, "p", "conv", "bn", cin, cout, k, stride, relu, kern.gemm.nr, wino);
            let sc = PerThread::new(2, || Buf::zeroed(ops::conv_scratch(&conv)));
            let mut out = vec![0.0; want.len()];
            ops::conv(&kern, &th, &conv, &xn, h, w, &mut out, Some(&rn), relu, &sc);
            let e = max_diff(&out, &want) / want.iter().fold(1f32, |a, v| a.max(v.abs()));
            prop_assert!(e < common::tolerances::CONV_REL, "{:?} winograd {} {}x{}x{} k{} s{}: {}", isa, wino, cin, h, w, k, stride, e);
            // Half storage (the f16 variant): every window gathered from half values.
            let ch = sam_runtime::engine::pack::Conv::<f16>::load(&weights, "p", "conv", "bn", cin, cout, k, stride, relu, kern.gemm.nr, wino);
            let half = |v: &[f32]| -> Vec<f16> { v.iter().map(|&x| f16::from_f32(x)).collect() };
            let mut oh = vec![f16::from_f32(0.0); want.len()];
            ops::conv(&kern, &th, &ch, &half(&xn), h, w, &mut oh, Some(&half(&rn)), relu, &sc);
            let oh: Vec<f32> = oh.iter().map(|v| v.to_f32()).collect();
            let e = max_diff(&oh, &want) / want.iter().fold(1f32, |a, v| a.max(v.abs()));
            let tol = if ch.wino.is_some() { common::tolerances::F16_WINOGRAD_REL } else { common::tolerances::F16_CONV_REL };
            prop_assert!(e < tol, "{:?} f16 winograd {} {}x{}x{} k{} s{}: {}", isa, ch.wino.is_some(), cin, h, w, k, stride, e);
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// The FPN's upsample + add, nearest and bilinear, f32 and half storage, against
    /// candle's `upsample_nearest2d` / `upsample_bilinear2d` (align_corners = false); and
    /// the reference graph's differentiable bilinear form against candle's op.
    #[test]
    fn upsample_add_matches_candle(hs in 1usize..12, ws in 1usize..80, c in 1usize..40, log_s in 1u32..3, seed in any::<u64>()) {
        use sam_runtime::kernels::f16;
        use sam_runtime::spec::Upsample;
        let s = 1usize << log_s;
        let (h, w) = (hs * s, ws * s);
        let mut rng = SplitMix::new(seed);
        let (src, dst) = (rand(hs * ws * c, &mut rng, 1.0), rand(h * w * c, &mut rng, 1.0));
        let nchw = |x: &[f32], hh: usize, ww: usize| Tensor::from_slice(x, (1, hh, ww, c), &Device::Cpu).unwrap().permute((0, 3, 1, 2)).unwrap();
        let nhwc = |t: &Tensor| t.permute((0, 2, 3, 1)).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let x = nchw(&src, hs, ws);
        for mode in [Upsample::Nearest, Upsample::Bilinear] {
            let up = match mode {
                Upsample::Nearest => x.upsample_nearest2d(h, w).unwrap(),
                Upsample::Bilinear => x.upsample_bilinear2d(h, w, false).unwrap(),
            };
            if mode == Upsample::Bilinear {
                let mine = nhwc(&sam_runtime::reference::upsample(&x, h, w, mode).unwrap());
                let e = max_diff(&mine, &nhwc(&up));
                prop_assert!(e <= common::tolerances::UPSAMPLE_ABS, "reference bilinear {hs}x{ws}x{c} s {s}: {e}");
            }
            let want: Vec<f32> = nhwc(&up).iter().zip(&dst).map(|(u, d)| u + d).collect();
            for isa in Isa::available() {
                let kern = isa.kernels().unwrap();
                let th = Threads::new(2).unwrap();
                let stage = PerThread::new(2, || Buf::zeroed(ops::up_stage(c)));
                let mut out = dst.clone();
                ops::add_upsampled(&kern, &th, &mut out, h, w, c, &src, s, mode, &stage);
                let e = max_diff(&out, &want);
                prop_assert!(e <= common::tolerances::UPSAMPLE_ABS, "{isa:?} {mode:?} {hs}x{ws}x{c} s {s}: {e}");
                // Half storage: the same sums of the rounded operands, rounded once.
                let (sh, mut oh): (Vec<f16>, Vec<f16>) = (src.iter().map(|&v| f16::from_f32(v)).collect(), dst.iter().map(|&v| f16::from_f32(v)).collect());
                ops::add_upsampled(&kern, &th, &mut oh, h, w, c, &sh, s, mode, &stage);
                let oh: Vec<f32> = oh.iter().map(|v| v.to_f32()).collect();
                let e = max_diff(&oh, &want) / want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
                prop_assert!(e <= common::tolerances::F16_UPSAMPLE_REL, "f16 {isa:?} {mode:?} {hs}x{ws}x{c} s {s}: {e}");
            }
        }
    }
}
