//! The default model on the training distribution: synthetic pairs drawn exactly as `sam
//! train` draws them (photographs, random homography, photometric changes), matched by
//! the engine; MA of the coarse and refined matches at the evaluation's thresholds (network
//! pixels; the pairs are at the training crop size, which sam-tiny does not resize). Next to
//! `sam eval homography`, it says whether the model misses real pairs for want of fit or
//! for the gap between synthetic and real pairs; the coarse misses by position say whether
//! it fails at the borders. Training photographs only.
//! `cargo run --release -p sam-runtime --example synth_probe -- PHOTOS [PAIRS] [WARP] [WxH] [SHIFT] [WEIGHTS [SPEC]]`
//! (WEIGHTS: a sam-tiny weights file instead of the compiled-in model; SPEC: a spec file
//! for them instead of sam-tiny.toml; `SYNTH_QUERIES=N`: only each pair's first N of its
//! queries; `SYNTH_PER_PAIR=N`: N queries a pair instead of 256 (4800 is the density of
//! `sam eval`'s grid); `SYNTH_FILL_BELOW=N`: `MatchOptions::fill_below`; `SYNTH_MUTUAL=1`: with
//! the mutual check, which chooses among the refinement candidates; `SYNTH_SUPPORT=0`:
//! without `MatchOptions::neighbour_support`; `SYNTH_PREWARP=0`: without `MatchOptions::prewarp`;
//! `SYNTH_SHUFFLE_SEED=N`: `MatchOptions::shuffle_seed`; `SYNTH_RETRY=N`: `MatchOptions::retry_contexts`;
//! `SYNTH_RETRY_PX=P`: `MatchOptions::retry_px`;
//! `SYNTH_HOMOGRAPHY=R` with `SYNTH_MUTUAL=1`: each pair's homography from its mutual matches
//! as `sam eval homography --ransac-runs R` fits it, its corner error against the pair's
//! exact warp doubled to the evaluation's 640x480 frame, and the AUC@3/5/10 over the pairs:
//! a homography judge whose ground truth cannot be off)
use image::{DynamicImage, GrayImage, RgbImage};
use sam_runtime::eval::metrics::{auc, ma, MA_ETAS};
use sam_runtime::geometry::{corner_error, find_homography, RansacOptions};
use sam_runtime::pipeline::{MatchOptions, Matcher};
use sam_runtime::train::synth::{make_pair, Pair, Photos, Warp};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let photos = Photos::load_dir(std::path::Path::new(args.get(1).expect("usage: synth_probe PHOTOS [PAIRS] [WARP] [WxH] [SHIFT] [WEIGHTS [SPEC]]"))).unwrap();
    let pairs: u64 = args.get(2).map_or(20, |s| s.parse().unwrap());
    let warp: f64 = args.get(3).map_or(1.0, |s| s.parse().unwrap());
    let (w, h) = args.get(4).and_then(|s| s.split_once('x')).map_or((320, 240), |(a, b)| (a.parse().unwrap(), b.parse().unwrap()));
    let shift: f64 = args.get(5).map_or(0.0, |s| s.parse().unwrap());
    let mut opts = MatchOptions::default();
    let opts_mutual = std::env::var("SYNTH_MUTUAL").is_ok_and(|v| v == "1");
    opts.mutual = opts_mutual;
    opts.neighbour_support = !std::env::var("SYNTH_SUPPORT").is_ok_and(|v| v == "0");
    opts.prewarp = !std::env::var("SYNTH_PREWARP").is_ok_and(|v| v == "0");
    if let Ok(v) = std::env::var("SYNTH_FILL_BELOW") {
        opts.fill_below = v.parse().expect("a count");
    }
    if let Ok(v) = std::env::var("SYNTH_SHUFFLE_SEED") {
        opts.shuffle_seed = v.parse().expect("a seed");
    }
    if let Ok(v) = std::env::var("SYNTH_RETRY") {
        opts.retry_contexts = v.parse().expect("a count");
    }
    if let Ok(v) = std::env::var("SYNTH_RETRY_PX") {
        opts.retry_px = Some(v.parse().expect("pixels"));
    }
    let mut m = match args.get(6) {
        Some(w) => {
            let spec = match args.get(7) {
                Some(f) => sam_spec::Spec::load(f).unwrap(),
                None => sam_spec::Spec::shipped("sam-tiny").unwrap(),
            };
            Matcher::<f32>::new(&spec, &sam_runtime::weights::Weights::load(&spec, w).unwrap(), opts).unwrap()
        }
        None => Matcher::<f32>::embedded(opts).unwrap(),
    };
    let spec = m.spec().clone();
    let env = |k: &str| std::env::var(k).ok().map(|v| v.parse::<usize>().expect("a count"));
    let nq = env("SYNTH_QUERIES").unwrap_or(usize::MAX);
    let per_pair = env("SYNTH_PER_PAIR").unwrap_or(256);
    // Errors of every query of every pair, coarse and refined (all have ground truth).
    let (mut coarse, mut refined, mut kept, mut dropped) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // Coarse misses by where the query sits (eighths of the height, of the width): a miss is
    // more than two 1/4-resolution cells (8 px) off, the evaluation's 20 px at its 2.5x scale.
    let (mut rows, mut cols) = ([(0usize, 0usize); 8], [(0usize, 0usize); 8]);
    let runs = env("SYNTH_HOMOGRAPHY").unwrap_or(0) as u64;
    // Per pair: its exact homography and its mutual matches.
    let mut fits = Vec::new();
    for i in 0..pairs {
        // Seeds far from training's step seeds, so these exact pairs were not trained on.
        let p = make_pair(&spec, &photos, w, h, per_pair, Warp { strength: warp, shift, ..Warp::default() }, 0x5EED_0000_0000 + i);
        let (s, t) = (image_of(&spec, &p, &p.source), image_of(&spec, &p, &p.target));
        let q: Vec<[f32; 2]> = p.queries.iter().take(nq).map(|&[x, y]| [x as f32, y as f32]).collect();
        let out = m.match_points(&s, &t, &q).unwrap();
        if runs > 0 {
            // The pair's warp, fitted to its exact correspondences (the truth in f32).
            let (qs, ts): (Vec<[f64; 2]>, Vec<[f64; 2]>) = p.queries.iter().zip(&p.truth).map(|(a, b)| ([a[0] as f64, a[1] as f64], [b[0] as f64, b[1] as f64])).unzip();
            let exact = find_homography(&qs, &ts, &RansacOptions { threshold: 0.05, ..Default::default() }).expect("the warp").0;
            let (ms, mt): (Vec<[f64; 2]>, Vec<[f64; 2]>) =
                out.matches.iter().filter(|m| m.mutual == Some(true)).map(|m| ([m.source[0] as f64, m.source[1] as f64], [m.target[0] as f64, m.target[1] as f64])).unzip();
            fits.push((exact, ms, mt));
        }
        for (mt, gt) in out.matches.iter().zip(&p.truth) {
            let err = |a: [f32; 2]| Some(((a[0] - gt[0]) as f64).hypot((a[1] - gt[1]) as f64));
            let e = err(mt.coarse);
            coarse.push(e);
            let miss = usize::from(e.is_some_and(|e| e > 8.0));
            let (r, c) = ((mt.source[1] as usize * 8 / h).min(7), (mt.source[0] as usize * 8 / w).min(7));
            rows[r] = (rows[r].0 + 1, rows[r].1 + miss);
            cols[c] = (cols[c].0 + 1, cols[c].1 + miss);
            refined.push(err(mt.target));
            if mt.mutual == Some(true) {
                kept.push(err(mt.target));
            } else if mt.mutual == Some(false) {
                dropped.push(err(mt.target));
            }
        }
    }
    println!("{pairs} synthetic pairs {w}x{h}, warp {warp}, shift {shift}, {} queries", coarse.len());
    println!("eta (px)   {}", MA_ETAS.map(|e| format!("{e:>6}")).join(""));
    for (name, errors) in [("coarse", &coarse), ("refined", &refined)] {
        println!("{name:<10} {}", MA_ETAS.map(|e| format!("{:>6.3}", ma(errors, e).unwrap_or(0.0))).join(""));
    }
    if opts_mutual {
        // Precision of what the check keeps.
        println!("mutual: {} of {}, refined MA@5 of those {:.3}", kept.len(), coarse.len(), ma(&kept, 5.0).unwrap_or(0.0));
        // What `neighbour_support` changes: the matches of queries with no mutual candidate.
        let right = dropped.iter().filter(|e| e.is_some_and(|e| e <= 5.0)).count();
        println!("not mutual: {}, within 5 px {right}", dropped.len());
    }
    if runs > 0 {
        let by_run: Vec<[f64; 3]> = (0..runs)
            .map(|seed| {
                let e: Vec<f64> = fits
                    .iter()
                    .map(|(gt, s, t)| 2.0 * corner_error(find_homography(s, t, &RansacOptions { seed, ..Default::default() }).map(|f| f.0).as_ref(), gt, w, h))
                    .collect();
                [3.0, 5.0, 10.0].map(|th| auc(&e, th))
            })
            .collect();
        let mean = |k: usize| by_run.iter().map(|a| a[k]).sum::<f64>() / runs as f64;
        println!("homography AUC @3: {:.3}  @5: {:.3}  @10: {:.3}  (mean of {runs} RANSAC runs, corner errors x2)", mean(0), mean(1), mean(2));
        println!("  AUC@10 by run: {}", by_run.iter().map(|a| format!("{:.3}", a[2])).collect::<Vec<_>>().join(" "));
    }
    let shares = |b: [(usize, usize); 8]| b.map(|(n, m)| format!("{:>6.2}", m as f64 / n.max(1) as f64)).join("");
    println!("coarse misses (> 8 px) by eighth of the source");
    println!("top to bottom {}", shares(rows));
    println!("left to right {}", shares(cols));
}

/// The pair's normalised planes back to 8-bit pixels (`v · std + mean`, over the scale).
fn image_of(spec: &sam_runtime::spec::Spec, p: &Pair, planes: &[f32]) -> DynamicImage {
    let inp = &spec.input;
    let px = |c: usize, i: usize| ((planes[c * p.width * p.height + i] as f64 * inp.std[c] + inp.mean[c]) / inp.scale).round().clamp(0.0, 255.0) as u8;
    let n = p.width * p.height;
    if p.channels == 1 {
        DynamicImage::ImageLuma8(GrayImage::from_raw(p.width as u32, p.height as u32, (0..n).map(|i| px(0, i)).collect()).unwrap())
    } else {
        DynamicImage::ImageRgb8(RgbImage::from_raw(p.width as u32, p.height as u32, (0..n).flat_map(|i| [px(0, i), px(1, i), px(2, i)]).collect()).unwrap())
    }
}
