//! Criterion benches: every engine kernel at the real shapes of both shipped specs (the
//! table names the layer each shape comes from), next to the candle op the reference graph
//! runs; `match_grid` end to end for both specs and both variants (f16 with
//! `--features f16`); and the `sam match` pipeline with the shipped model (`matcher/`). Save a baseline and compare against it:
//!
//! ```text
//! cargo bench -p sam-runtime --bench kernels -- --save-baseline main
//! cargo bench -p sam-runtime --bench kernels -- --baseline main
//! ```

use candle_core::{Device, Tensor, D};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use sam_runtime::engine::ops::{self, AttnScratch};
use sam_runtime::engine::threads::{PerThread, Threads};
use sam_runtime::engine::{BatchMatches, EncodedImage, Engine, EngineOptions};
use sam_runtime::kernels::{pack_b_transposed, packed_len, Buf, Elem, Isa, Panels};
use sam_runtime::weights::SplitMix;

fn rand(n: usize, seed: u64) -> Vec<f32> {
    let mut r = SplitMix::new(seed);
    (0..n).map(|_| r.normal() as f32).collect()
}

/// (layer, rows, in, out)
const LINEAR: [(&str, usize, usize, usize); 4] = [
    ("sam latent q/k (1152 x 256 -> 256)", 1152, 256, 256),
    ("sam mlp up (1152 x 256 -> 1024)", 1152, 256, 1024),
    ("sam mlp down (1152 x 1024 -> 256)", 1152, 1024, 256),
    ("sam-tiny latent q/k (288 x 128 -> 128)", 288, 128, 128),
];

/// (layer, spec, queries, keys, D, heads)
const ATTENTION: [(&str, &str, usize, usize, usize, usize); 4] = [
    ("sam input CA 1152q x 19200k", "sam", 1152, 19200, 256, 8),
    ("sam self 1152 x 1152", "sam", 1152, 1152, 256, 8),
    ("sam output CA 19200q x 1152k", "sam", 19200, 1152, 256, 8),
    ("sam-tiny input CA 288q x 10800k", "sam-tiny", 288, 10800, 128, 4),
];

/// The machine's fp32 FMA peak on the bench's threads, measured in the same run as the
/// kernels so that their shares of it (GFLOP/s ÷ this group's) compare like with like.
fn peak(c: &mut Criterion) {
    let (isa, threads) = (Isa::detect(), Threads::new(0).unwrap().count());
    let iters = 1 << 23;
    let mut g = c.benchmark_group("peak");
    g.sample_size(20);
    g.throughput(Throughput::Elements(sam_runtime::kernels::peak::fma_chains(isa, threads, 1) as u64 * iters));
    g.bench_function(format!("fma chains {isa:?} x{threads}"), |b| b.iter(|| sam_runtime::kernels::peak::fma_chains(isa, threads, iters)));
    g.finish();
}

fn linear(c: &mut Criterion) {
    let isa = Isa::detect();
    let th = Threads::new(0).unwrap();
    let mut g = c.benchmark_group("linear");
    g.sample_size(20);
    for &(name, m, k, n) in &LINEAR {
        // The GEMM an engine of the layer's spec runs: its depths fixed by the generator.
        let mut kern = isa.kernels().unwrap();
        let gen = if name.starts_with("sam-tiny") { sam_runtime::engine::compiled::sam_tiny_f32::kernels(isa) } else { sam_runtime::engine::compiled::sam_f32::kernels(isa) };
        kern.linear_gemm = gen.linear_gemm;
        let (x, w) = (rand(m * k, 1), rand(n * k, 2));
        let lin = sam_runtime::engine::pack::Linear::<f32>::new(&w, vec![0.0; n], n, k, kern.gemm.nr);
        let mut y = Buf::<f32>::zeroed(m * n);
        let stage = PerThread::new(th.count(), Buf::new);
        g.throughput(Throughput::Elements((2 * m * n * k) as u64));
        g.bench_function(BenchmarkId::new("engine", name), |b| b.iter(|| ops::linear(&kern, &th, &lin, &x, k, m, &mut y, n, &stage)));
        // bf16 products (`EngineOptions::bf16_products`), where the CPU has them.
        if kern.bf16.native() {
            let mut lb = lin.clone();
            lb.use_bf16();
            g.bench_function(BenchmarkId::new("engine bf16", name), |b| b.iter(|| ops::linear(&kern, &th, &lb, &x, k, m, &mut y, n, &stage)));
        }
        let (xt, wt) = (Tensor::from_slice(&x, (m, k), &Device::Cpu).unwrap(), Tensor::from_slice(&w, (n, k), &Device::Cpu).unwrap());
        g.bench_function(BenchmarkId::new("candle", name), |b| b.iter(|| xt.matmul(&wt.t().unwrap()).unwrap()));
    }
    g.finish();
}

fn attention(c: &mut Criterion) {
    let kern = Isa::detect().kernels().unwrap();
    let th = Threads::new(0).unwrap();
    let mut g = c.benchmark_group("attention");
    g.sample_size(10);
    for &(name, spec, nq, nk, d, heads) in &ATTENTION {
        let (q, k, v) = (rand(nq * d, 3), rand(nk * d, 4), rand(nk * d, 5));
        let (kl, vl) = ops::heads_len(&kern, nk, d, heads);
        let (mut kp, mut vp) = (Buf::zeroed(kl), Buf::zeroed(vl));
        ops::pack_heads(&kern, &th, &k, &v, nk, d, heads, &mut kp, &mut vp);
        let sc = PerThread::new(th.count(), || AttnScratch::new(d / heads));
        let mut out = Buf::zeroed(nq * d);
        g.throughput(Throughput::Elements((4 * nq * nk * d) as u64));
        // The generated kernel the engine runs for this spec (head width and score-tile
        // depth fixed), and the generic one it falls back to for a spec not compiled in.
        if let Some(compiled) = sam_runtime::engine::compiled::COMPILED_F32.iter().find(|cs| cs.name == spec) {
            let gen = (compiled.kernels)(kern.isa).attn_self;
            g.bench_function(BenchmarkId::new("engine", name), |b| b.iter(|| gen(&kern, &th, &q, nq, d, heads, &kp, &vp, nk, &mut out, &sc)));
        }
        g.bench_function(BenchmarkId::new("generic", name), |b| b.iter(|| ops::attention::<f32, f32, f32>(&kern, &th, &q, nq, d, heads, &kp, &vp, nk, &mut out, &sc)));
        // Both products in bf16 (`EngineOptions::bf16_products`), where the CPU has them.
        if kern.bf16.native() && kern.gemm.nr == sam_runtime::kernels::bf16::NR {
            let kb = sam_runtime::kernels::Kernels { bf16_attention: true, ..kern };
            g.bench_function(BenchmarkId::new("engine bf16", name), |b| b.iter(|| ops::attention::<f32, f32, f32>(&kb, &th, &q, nq, d, heads, &kp, &vp, nk, &mut out, &sc)));
        }
        if nq * nk <= 1152 * 1152 {
            // candle's naive attention materialises the scores; only the small shape here.
            let dh = d / heads;
            let t = |x: &[f32], n: usize| Tensor::from_slice(x, (n, heads, dh), &Device::Cpu).unwrap().transpose(0, 1).unwrap().contiguous().unwrap();
            let (qt, kt, vt) = (t(&q, nq), t(&k, nk), t(&v, nk));
            g.bench_function(BenchmarkId::new("candle", name), |b| {
                b.iter(|| {
                    let s = (qt.matmul(&kt.t().unwrap()).unwrap() * (1.0 / (dh as f64).sqrt())).unwrap();
                    candle_nn::ops::softmax(&s, D::Minus1).unwrap().matmul(&vt).unwrap()
                })
            });
        }
    }
    g.finish();
}

fn correlation(c: &mut Criterion) {
    let kern = Isa::detect().kernels().unwrap();
    let th = Threads::new(0).unwrap();
    let mut g = c.benchmark_group("correlate_argmax");
    g.sample_size(10);
    for &(name, lq, t, d) in &[("sam 1024 x 19200", 1024usize, 19200usize, 256usize), ("sam-tiny 256 x 10800", 256, 10800, 128)] {
        let (q, h) = (rand(lq * d, 6), rand(t * d, 7));
        let nr = kern.gemm.nr;
        let mut hp = Buf::zeroed(packed_len(d, t, nr));
        pack_b_transposed(&mut hp, &h, d, t, d, nr);
        let sc = PerThread::new(th.count(), || AttnScratch::new(32));
        let mut best = vec![(0usize, 0f32); lq];
        g.throughput(Throughput::Elements((2 * lq * t * d) as u64));
        g.bench_function(BenchmarkId::new("engine", name), |b| {
            b.iter(|| ops::correlate_argmax(&kern, &th, &q, lq, d, Panels::new(&hp, d, t, nr), 1.0, &mut best, None, &sc))
        });
        let (qt, ht) = (Tensor::from_slice(&q, (lq, d), &Device::Cpu).unwrap(), Tensor::from_slice(&h, (t, d), &Device::Cpu).unwrap());
        g.bench_function(BenchmarkId::new("candle", name), |b| b.iter(|| qt.matmul(&ht.t().unwrap()).unwrap().argmax(D::Minus1).unwrap()));
    }
    // The refinement candidates' scan (`ops::top_cells_into`, one thread) over one batch's
    // maps at sam-tiny's grid of an 800x640 image: smooth, as maps of dot products are,
    // rising along the scan on a random slope, each with one peak.
    let (lq, gh, gw) = (256usize, 64usize, 80usize);
    let mut r = SplitMix::new(8);
    let maps: Vec<f32> = (0..lq)
        .flat_map(|_| {
            let (a, b, s) = (r.normal() as f32, r.normal() as f32, r.normal() as f32 * 0.05);
            let (pr, pc) = ((r.next_u64() % gh as u64) as f32, (r.next_u64() % gw as u64) as f32);
            (0..gh * gw).map(move |i| {
                let (y, x) = ((i / gw) as f32, (i % gw) as f32);
                (y * 0.3 + a).sin() + (x * 0.2 + b).cos() + s * y + 4.0 * (-((y - pr).powi(2) + (x - pc).powi(2)) / 8.0).exp()
            })
        })
        .collect();
    let mut cells = vec![0usize; 5];
    g.throughput(Throughput::Elements((lq * gh * gw) as u64));
    g.bench_function(BenchmarkId::new("top cells", "sam-tiny 256 maps 64x80, 5 candidates"), |b| {
        b.iter(|| maps.chunks(gh * gw).map(|m| ops::top_cells_into(m, gh, gw, 5, &mut cells) + cells[4]).sum::<usize>())
    });
    g.finish();
}

/// The refinement's window correlation + argmax at sam-tiny's shape under `--mnn` on an
/// 800x640 pair: one batch of 256 queries x 5 candidates, 27x27 windows, 32 FPN channels
/// (random centres, so each window's rows come from all over the target, as the back pass
/// finds them). The scalar oracle next to the engine's ISA.
fn refine(c: &mut Criterion) {
    let th = Threads::new(0).unwrap();
    let mut g = c.benchmark_group("refine");
    g.sample_size(10);
    let (w, h, f, win, n) = (800usize, 640usize, 32usize, 27usize, 1280usize);
    let (src, tgt) = (rand(w * h * f, 8), rand(w * h * f, 9));
    let mut r = SplitMix::new(10);
    let queries: Vec<[usize; 2]> = (0..n).map(|_| [(r.next_u64() % w as u64) as usize, (r.next_u64() % h as u64) as usize]).collect();
    let coarse: Vec<[f32; 2]> = (0..n).map(|_| [(r.next_u64() % w as u64) as f32, (r.next_u64() % h as u64) as f32]).collect();
    let (mut out, mut scores, mut order) = (vec![[0f32; 2]; n], vec![0f32; n], Vec::new());
    let stage = PerThread::new(th.count(), || Buf::zeroed(16384));
    let mut inv = vec![0f32; w * h];
    for (name, isa) in [("engine", Isa::detect()), ("scalar", Isa::Scalar)] {
        let kern = isa.kernels().unwrap();
        g.throughput(Throughput::Elements((2 * n * win * win * f) as u64));
        g.bench_function(BenchmarkId::new(name, "sam-tiny 1280 windows 27x27x32 on 800x640"), |b| {
            b.iter(|| ops::refine(&kern, &th, &src, &tgt, w, w, h, f, win, 0, &queries, &coarse, None, &mut out, &mut scores, &mut order, &stage))
        });
        // The max-norm argmax's inverse norms of every target pixel, once per image.
        g.throughput(Throughput::Bytes((w * h * f * 4) as u64));
        g.bench_function(BenchmarkId::new(name, "sam-tiny inverse norms 800x640x32"), |b| b.iter(|| ops::inv_norms(&kern, &th, &tgt, f, &mut inv, &stage)));
    }
    g.finish();
}

/// The FPN's last bilinear upsample + add at sam-tiny's refinement of a 640x480 image
/// (32 channels, 320x240 -> 640x480), the engine's ISA and the scalar oracle next to
/// candle's `upsample_bilinear2d` and add (NCHW, as the reference graph runs it).
fn upsample(c: &mut Criterion) {
    use sam_runtime::spec::Upsample;
    let th = Threads::new(0).unwrap();
    let mut g = c.benchmark_group("upsample");
    g.sample_size(20);
    let (h, w, ch, s) = (480usize, 640usize, 32usize, 2usize);
    let src = rand((h / s) * (w / s) * ch, 11);
    let mut dst = Buf::from_slice(&rand(h * w * ch, 12));
    let stage = PerThread::new(th.count(), || Buf::zeroed(ops::up_stage(ch)));
    g.throughput(Throughput::Bytes((4 * (2 * h * w * ch + (h / s) * (w / s) * ch)) as u64));
    let name = "sam-tiny bilinear 320x240 -> 640x480 x32";
    for (label, isa) in [("engine", Isa::detect()), ("scalar", Isa::Scalar)] {
        let kern = isa.kernels().unwrap();
        g.bench_function(BenchmarkId::new(label, name), |b| b.iter(|| ops::add_upsampled(&kern, &th, &mut dst, h, w, ch, &src, s, Upsample::Bilinear, &stage)));
    }
    let xt = Tensor::from_slice(&src, (1, ch, h / s, w / s), &Device::Cpu).unwrap();
    let dt = Tensor::from_slice(&dst, (1, ch, h, w), &Device::Cpu).unwrap();
    g.bench_function(BenchmarkId::new("candle", name), |b| b.iter(|| (xt.upsample_bilinear2d(h, w, false).unwrap() + &dt).unwrap()));
    g.finish();
}

/// (layer, input H x W, cin, cout, kernel, stride)
const CONV: [(&str, usize, usize, usize, usize, usize, usize); 6] = [
    ("sam refinement stem 7x7 3->64 at 480x640", 480, 640, 3, 64, 7, 1),
    ("sam refinement layer1 3x3 s2 64->64 at 480x640", 480, 640, 64, 64, 3, 2),
    ("sam-tiny refinement stem 7x7 1->16 at 480x640", 480, 640, 1, 16, 7, 1),
    ("sam-tiny refinement layer1 3x3 s2 16->16 at 480x640", 480, 640, 16, 16, 3, 2),
    ("sam layer2 3x3 128->128 at 240x320 (Winograd)", 240, 320, 128, 128, 3, 1),
    ("sam-tiny layer2 3x3 32->32 at 120x160 (Winograd)", 120, 160, 32, 32, 3, 1),
];

fn conv(c: &mut Criterion) {
    use std::collections::BTreeMap;
    let isa = Isa::detect();
    let th = Threads::new(0).unwrap();
    let mut g = c.benchmark_group("conv");
    g.sample_size(10);
    for &(name, h, w, cin, cout, k, stride) in &CONV {
        // The GEMM an engine of the layer's spec runs: its depths fixed by the generator.
        let mut kern = isa.kernels().unwrap();
        let gen = if name.starts_with("sam-tiny") { sam_runtime::engine::compiled::sam_tiny_f32::kernels(isa) } else { sam_runtime::engine::compiled::sam_f32::kernels(isa) };
        kern.conv_gemm = gen.conv_gemm;
        let x = Buf::from_slice(&rand(h * w * cin, 8));
        let wt = rand(cout * cin * k * k, 9);
        let mut t = BTreeMap::new();
        t.insert("p.conv.weight".to_string(), (vec![cout, cin, k, k], wt.clone()));
        for (n, v) in [("weight", 1.0f32), ("bias", 0.0), ("running_mean", 0.0), ("running_var", 1.0)] {
            t.insert(format!("p.bn.{n}"), (vec![cout], vec![v; cout]));
        }
        let weights = sam_runtime::weights::Weights { tensors: t };
        let cv = sam_runtime::engine::pack::Conv::<f32>::load(&weights, "p", "conv", "bn", cin, cout, k, stride, true, kern.gemm.nr, true);
        let sc = PerThread::new(th.count(), || Buf::zeroed(ops::conv_scratch(&cv)));
        let mut y = Buf::<f32>::zeroed((h / stride) * (w / stride) * cout);
        g.throughput(Throughput::Elements((2 * (h / stride) * (w / stride) * cout * cin * k * k) as u64));
        g.bench_function(BenchmarkId::new("engine", name), |b| b.iter(|| ops::conv(&kern, &th, &cv, &x, h, w, &mut y, None, true, &sc)));
        // Half storage (the f16 variant): every window gathered, then widened.
        {
            use sam_runtime::kernels::f16;
            let ch = sam_runtime::engine::pack::Conv::<f16>::load(&weights, "p", "conv", "bn", cin, cout, k, stride, true, kern.gemm.nr, true);
            let xh: Buf<f16> = x.iter().map(|&v| f16::from_f32(v)).collect();
            let mut yh = Buf::<f16>::zeroed(y.len());
            g.bench_function(BenchmarkId::new("engine f16", name), |b| b.iter(|| ops::conv(&kern, &th, &ch, &xh, h, w, &mut yh, None, true, &sc)));
        }
        let xt = Tensor::from_slice(&x, (1, cin, h, w), &Device::Cpu).unwrap();
        let wt = Tensor::from_slice(&wt, (cout, cin, k, k), &Device::Cpu).unwrap();
        g.bench_function(BenchmarkId::new("candle", name), |b| b.iter(|| xt.conv2d(&wt, k / 2, stride, 1, 1).unwrap().relu().unwrap()));
    }
    g.finish();
}

fn match_grid_of<E: Elem>(g: &mut criterion::BenchmarkGroup<criterion::measurement::WallTime>, name: &str) {
    let spec = sam_spec::Spec::shipped(name).unwrap();
    let eng = Engine::<E>::new(&spec, &sam_runtime::weights::init(&spec, 1), &EngineOptions::default()).unwrap();
    let data = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/homography/graf");
    let load = |f: &str| {
        let img = sam_runtime::pipeline::load_image(data.join(f)).unwrap().resize_exact(640, 480, image::imageops::FilterType::Triangle);
        sam_runtime::pipeline::prepare(&spec, &img, f).unwrap()
    };
    let (ps, pt) = (load("1.png"), load("2.png"));
    let q: Vec<[usize; 2]> = (0..ps.height).step_by(8).flat_map(|y| (0..ps.width).step_by(8).map(move |x| [x, y])).collect();
    let mut ws = eng.workspace();
    let (mut es, mut et, mut out) = (EncodedImage::default(), EncodedImage::default(), BatchMatches::default());
    g.bench_function(format!("{name} 640x480 stride 8 {}", E::DTYPE), |b| {
        b.iter(|| {
            eng.encode(&ps, &mut ws, &mut es).unwrap();
            eng.encode(&pt, &mut ws, &mut et).unwrap();
            for chunk in q.chunks(spec.latent.queries) {
                eng.match_batch(&mut ws, &es, &mut et, chunk, &mut out, None).unwrap();
            }
        })
    });
}

fn match_grid(c: &mut Criterion) {
    let mut g = c.benchmark_group("match_grid");
    g.sample_size(10);
    for name in ["sam-tiny", "sam"] {
        match_grid_of::<f32>(&mut g, name);
        if cfg!(feature = "f16") {
            match_grid_of::<sam_runtime::kernels::f16>(&mut g, name);
        }
    }
    g.finish();
}

/// What `sam match` runs: the shipped default model on graf at its own 800x640, the
/// stride-8 grid, plain, with the mutual check (`--mnn --no-prewarp`) and with its prewarp
/// (`--mnn`). Needs the default features (the compiled-in model, `geometry`).
#[cfg(all(feature = "spec-sam-tiny", feature = "geometry"))]
fn matcher(c: &mut Criterion) {
    use sam_runtime::pipeline::{load_image, MatchOptions, Matcher};
    let mut g = c.benchmark_group("matcher");
    g.sample_size(10);
    let data = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/homography/graf");
    let (s, t) = (load_image(data.join("1.png")).unwrap(), load_image(data.join("2.png")).unwrap());
    for (name, mutual, prewarp) in [("sam match", false, false), ("sam match --mnn --no-prewarp", true, false), ("sam match --mnn", true, true)] {
        let mut m = Matcher::<f32>::embedded(MatchOptions { mutual, prewarp, ..Default::default() }).unwrap();
        g.bench_function(format!("{name}, graf 800x640 stride 8"), |b| b.iter(|| m.match_grid(&s, &t, 8).unwrap()));
    }
    g.finish();
}

#[cfg(not(all(feature = "spec-sam-tiny", feature = "geometry")))]
fn matcher(_: &mut Criterion) {}

criterion_group!(benches, peak, linear, attention, correlation, refine, upsample, conv, match_grid, matcher);
criterion_main!(benches);
