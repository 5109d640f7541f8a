//! The engine against the candle reference on sam-tiny (random weights, real image crops):
//! tokens, maps and refined matches within tolerance, coarse argmax identical except where
//! the reference's top two scores are closer than the tolerance; bit-identical results for
//! any thread count; every ISA this CPU runs.

mod common;

use candle_core::{Device, Tensor};
use sam_runtime::engine::{BatchMatches, EncodedImage, Engine, EngineOptions, Workspace};
use sam_runtime::kernels::{Buf, Isa};
use sam_runtime::pipeline::{load_image, prepare, prepare_refinement, Prepared};
use sam_runtime::reference::{self, Sam};
use sam_runtime::weights;
use sam_spec::Spec;

use common::tolerances::{MAP_ABS as MAP_TOL, TOKEN_ABS as TOKEN_TOL, WINDOW_TIE};

fn prepared(spec: &Spec, rel: &str, crop: (u32, u32, u32, u32)) -> Prepared {
    let img = load_image(common::data_dir().join(rel)).unwrap().crop_imm(crop.0, crop.1, crop.2, crop.3);
    prepare(spec, &img, rel).unwrap()
}

fn tensor(p: &Prepared) -> Tensor {
    Tensor::from_slice(&p.data, (1, p.channels, p.height, p.width), &Device::Cpu).unwrap()
}

struct Run {
    src: EncodedImage,
    matches: BatchMatches,
    maps: Vec<f32>,
}

#[allow(clippy::too_many_arguments)]
fn run_engine(spec: &Spec, w: &weights::Weights, isa: Isa, threads: usize, direct_conv: bool, s: &Prepared, t: &Prepared, q: &[[usize; 2]]) -> Run {
    let eng = Engine::<f32>::new(spec, w, &EngineOptions { isa: Some(isa), threads, direct_conv, ..Default::default() }).unwrap();
    let mut ws = eng.workspace();
    let (mut es, mut et) = (EncodedImage::default(), EncodedImage::default());
    eng.encode(s, &mut ws, &mut es).unwrap();
    eng.encode(t, &mut ws, &mut et).unwrap();
    let mut out = BatchMatches::default();
    let mut maps = vec![0.0; q.len() * et.tokens_len()];
    eng.match_batch(&mut ws, &es, &mut et, q, &mut out, Some(&mut maps)).unwrap();
    Run { src: es, matches: out, maps }
}

fn check_against_reference(spec: &Spec, seed: u64, pair: (&str, &str), crop: (u32, u32, u32, u32)) {
    let w = weights::init(spec, seed);
    let sam = Sam::new(reference::var_builder(&w, &Device::Cpu).unwrap(), spec).unwrap();
    let s = prepared(spec, pair.0, crop);
    let t = prepared(spec, pair.1, crop);
    let q: Vec<[usize; 2]> = (0..spec.latent.queries.min(70)).map(|i| [(i * 37 + 5) % s.width, (i * 23 + 3) % s.height]).collect();
    let (rs, _, ro) = sam.forward(&tensor(&s), &tensor(&t), &q).unwrap();
    let ref_maps: Vec<Vec<f32>> = ro.maps.to_vec2().unwrap();
    let ref_tokens: Vec<f32> = rs.tokens.flatten_all().unwrap().to_vec1().unwrap();

    let runs = Isa::available().into_iter().flat_map(|isa| [(isa, false), (isa, true)]);
    for (isa, direct) in runs {
        let r = run_engine(spec, &w, isa, 2, direct, &s, &t, &q);
        let dt = r.src.tokens.iter().zip(&ref_tokens).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(dt < TOKEN_TOL, "{isa:?}: tokens differ by {dt}");
        let tn = ref_maps[0].len();
        let mut worst = 0f32;
        for (i, row) in ref_maps.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                worst = worst.max((r.maps[i * tn + j] - v).abs());
            }
            let cell = r.matches.cells[i];
            if cell != ro.cells[i] {
                let top = row[ro.cells[i]];
                assert!(top - row[cell] < MAP_TOL, "{isa:?} query {i}: argmax {cell} vs reference {} (gap {})", ro.cells[i], top - row[cell]);
            } else {
                let (er, rr) = (r.matches.refined[i], ro.refined[i]);
                // Window ties aside, the refined match is the same pixel.
                if er != rr {
                    let wm: Vec<f32> = ro.window_ranks.as_ref().unwrap().get(i).unwrap().to_vec1().unwrap();
                    let best = wm.iter().cloned().fold(f32::MIN, f32::max);
                    let mut sorted = wm.clone();
                    sorted.sort_by(|a, b| b.partial_cmp(a).unwrap());
                    assert!(best - sorted[1] < WINDOW_TIE, "{isa:?} query {i}: refined {er:?} vs {rr:?}");
                }
            }
        }
        let agree = (0..q.len()).filter(|&i| r.matches.cells[i] == ro.cells[i]).count();
        let same_refined = (0..q.len()).filter(|&i| r.matches.refined[i] == ro.refined[i]).count();
        eprintln!("{isa:?} direct conv {direct}: worst map diff {worst:e}, token diff {dt:e}, argmax agree {agree}/{}, refined agree {same_refined}", q.len());
        assert!(worst < MAP_TOL, "{isa:?}: maps differ by {worst}");
        assert!(agree * 10 >= q.len() * 9, "{isa:?}: only {agree} argmax agree");
        // Bit-identical for another thread count.
        let r1 = run_engine(spec, &w, isa, 1, direct, &s, &t, &q);
        assert_eq!(r1.matches, r.matches, "{isa:?}: 1 vs 2 threads");
        assert_eq!(r1.maps, r.maps);
    }
}

#[test]
fn tiny_engine_matches_the_reference() {
    let spec = common::tiny_spec(192);
    check_against_reference(&spec, 21, ("homography/graf/1.png", "homography/graf/2.png"), (220, 160, 320, 240));
}

#[test]
fn ablation_variants_match_the_reference() {
    for (_, spec) in common::tiny_ablations() {
        check_against_reference(&spec, 4, ("homography/boat/1.png", "homography/boat/2.png"), (300, 200, 256, 192));
    }
}

/// sam-tiny with its own refinement CNN: `(kind, channels, stride)` per stage.
fn own_refinement_cnn(stages: &[(&str, usize, usize)]) -> Spec {
    let mut toml = include_str!("../../model-spec/specs/sam-tiny.toml").to_string() + "\n[refinement.cnn]\nlast_relu = false\n";
    for (kind, channels, stride) in stages {
        let extra = if *kind == "conv" { "kernel = 3" } else { "blocks = 1" };
        toml += &format!("\n[[refinement.cnn.stages]]\nkind = \"{kind}\"\nchannels = {channels}\n{extra}\nstride = {stride}\n");
    }
    let mut spec = Spec::from_toml_str(&toml).unwrap();
    assert_eq!(spec.refinement_cnn().stages.len(), stages.len());
    spec.input.longer_side = 128;
    spec
}

#[test]
fn an_own_refinement_cnn_without_a_full_resolution_stage_matches_the_reference() {
    // The FPN's finest sum at 1/2 (upsampled into the zeroed output), two stages summed at
    // 1/4, one at 1/8: every path of the coarse-to-fine merge, with either upsampling.
    let mut spec = own_refinement_cnn(&[("conv", 8, 2), ("residual", 16, 2), ("residual", 16, 1), ("residual", 16, 2)]);
    for mode in [sam_spec::Upsample::Nearest, sam_spec::Upsample::Bilinear] {
        spec.refinement.fpn_upsample = mode;
        spec.validate().unwrap();
        check_against_reference(&spec, 5, ("homography/boat/1.png", "homography/boat/2.png"), (300, 200, 256, 192));
    }
}

#[test]
fn an_own_refinement_cnn_with_two_full_resolution_stages_matches_the_reference() {
    // Two laterals summed at full resolution (the second added to the first's), then the
    // coarser sum upsampled into them; the shipped specs have one full-resolution stage.
    let mut spec = own_refinement_cnn(&[("conv", 8, 1), ("residual", 8, 1), ("residual", 16, 2)]);
    for mode in [sam_spec::Upsample::Nearest, sam_spec::Upsample::Bilinear] {
        spec.refinement.fpn_upsample = mode;
        spec.validate().unwrap();
        check_against_reference(&spec, 5, ("homography/boat/1.png", "homography/boat/2.png"), (300, 200, 256, 192));
    }
}

/// An image's encoding as the matcher makes it: the refinement on its own input if given.
fn encode_as_matcher(eng: &Engine<f32>, ws: &mut Workspace<f32>, p: &Prepared, fine: Option<&Prepared>) -> EncodedImage {
    let mut e = EncodedImage::default();
    eng.encode_backbone(p, ws, &mut e).unwrap();
    eng.encode_refinement_from(fine, ws, &mut e).unwrap();
    e
}

#[test]
fn a_finer_refinement_input_matches_the_reference() {
    // Network input 128x96, refinement input 320x240 (2.5x: a window of 27, fractional
    // refined matches in network pixels).
    let mut spec = common::tiny_spec(128);
    spec.refinement.longer_side = Some(1024);
    let w = weights::init(&spec, 8);
    let sam = Sam::new(reference::var_builder(&w, &Device::Cpu).unwrap(), &spec).unwrap();
    let img = |rel: &str| load_image(common::data_dir().join(rel)).unwrap().crop_imm(300, 200, 320, 240);
    let (si, ti) = (img("homography/boat/1.png"), img("homography/boat/2.png"));
    let (s, t) = (prepare(&spec, &si, "s").unwrap(), prepare(&spec, &ti, "t").unwrap());
    let sr = prepare_refinement(&spec, &si, "s").unwrap().unwrap();
    let tr = prepare_refinement(&spec, &ti, "t").unwrap().unwrap();
    assert_eq!((s.width, s.height, sr.width, sr.height), (128, 96, 320, 240));
    let q: Vec<[usize; 2]> = (0..70).map(|i| [(i * 37 + 5) % s.width, (i * 23 + 3) % s.height]).collect();
    let (mut rs, mut rt) = (sam.encode(&tensor(&s)).unwrap(), sam.encode(&tensor(&t)).unwrap());
    sam.refine_from(&mut rs, &tensor(&sr)).unwrap();
    sam.refine_from(&mut rt, &tensor(&tr)).unwrap();
    let ro = sam.match_batch(&rs, &rt, &q, None).unwrap();
    let wm: Vec<Vec<f32>> = ro.window_ranks.as_ref().unwrap().to_vec2().unwrap();
    assert_eq!(wm[0].len(), 27 * 27);
    for isa in Isa::available() {
        let eng = Engine::<f32>::new(&spec, &w, &EngineOptions { isa: Some(isa), threads: 2, ..Default::default() }).unwrap();
        let mut ws = eng.workspace();
        let (es, mut et) = (encode_as_matcher(&eng, &mut ws, &s, Some(&sr)), encode_as_matcher(&eng, &mut ws, &t, Some(&tr)));
        let mut out = BatchMatches::default();
        eng.match_batch(&mut ws, &es, &mut et, &q, &mut out, None).unwrap();
        let (mut same, mut fractional) = (0, 0);
        for i in 0..q.len() {
            if out.cells[i] != ro.cells[i] {
                continue;
            }
            let (er, rr) = (out.refined[i], ro.refined[i]);
            fractional += (er[0].fract() != 0.0 || er[1].fract() != 0.0) as usize;
            if er == rr {
                same += 1;
            } else {
                let mut sorted = wm[i].clone();
                sorted.sort_by(|a, b| b.partial_cmp(a).unwrap());
                assert!(sorted[0] - sorted[1] < WINDOW_TIE, "{isa:?} query {i}: refined {er:?} vs {rr:?}");
            }
        }
        eprintln!("{isa:?}: {same}/{} refined matches identical, {fractional} between network pixels", q.len());
        assert!(same * 10 >= q.len() * 8, "{isa:?}: only {same} identical");
        assert!(fractional * 2 >= same, "{isa:?}: the finer features were not used");
        // Matching an image whose refinement was not computed is a typed error, never
        // the previous image's features.
        let mut bare = EncodedImage::default();
        eng.encode_backbone(&s, &mut ws, &mut bare).unwrap();
        let err = eng.match_batch(&mut ws, &bare, &mut et, &q, &mut out, None).unwrap_err();
        assert!(err.to_string().contains("no refinement features"), "{err}");
        let mut stale = es.clone();
        eng.encode_backbone(&t, &mut ws, &mut stale).unwrap();
        assert!(eng.match_batch(&mut ws, &stale, &mut et, &q, &mut out, None).is_err());
        // A refinement input smaller than the network input is a typed error.
        assert!(eng.encode_refinement_from(Some(&prepare(&common::tiny_spec(64), &si, "s").unwrap()), &mut ws, &mut es.clone()).is_err());
    }
}

#[test]
fn top_cells_take_the_best_cells_none_beside_another() {
    // A 4 x 5 grid: 9.0 at (1, 1) suppresses its eight neighbours (8.x); then 7.0 at (3, 4),
    // then the tie of 5.0 at (0, 3) and (3, 0): the lower index first.
    let mut map = vec![0.0f32; 20];
    let at = |r: usize, c: usize| r * 5 + c;
    map[at(1, 1)] = 9.0;
    for (r, c) in [(0, 0), (0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1), (2, 2)] {
        map[at(r, c)] = 8.0 + (r * 3 + c) as f32 * 0.01;
    }
    map[at(3, 4)] = 7.0;
    map[at(0, 3)] = 5.0;
    map[at(3, 0)] = 5.0;
    let mut out = vec![99];
    sam_runtime::engine::ops::top_cells(&map, 4, 5, 4, &mut out);
    assert_eq!(out, vec![99, at(1, 1), at(3, 4), at(0, 3), at(3, 0)], "appended after what was there");
    // More than the grid holds (k = 7): stops when every cell is taken or beside one.
    let mut all = Vec::new();
    sam_runtime::engine::ops::top_cells(&map, 4, 5, 7, &mut all);
    assert!(all.len() < 7 && all.len() >= 4, "{all:?}");
    // NaN cells are never taken.
    let mut none = Vec::new();
    sam_runtime::engine::ops::top_cells(&[f32::NAN; 40], 5, 8, 3, &mut none);
    assert!(none.is_empty(), "{none:?}");
    // A block of NaN before one of -inf: the -inf cell is taken.
    let (mut m, mut first) = (vec![f32::NAN; 32], Vec::new());
    m.extend([f32::NEG_INFINITY; 8]);
    sam_runtime::engine::ops::top_cells(&m, 5, 8, 1, &mut first);
    assert_eq!(first, vec![32]);
    // A map shorter than its grid: only its cells.
    let mut short = Vec::new();
    sam_runtime::engine::ops::top_cells(&[1.0, 3.0, 2.0], 2, 40_000, 2, &mut short);
    assert_eq!(short, vec![1], "(0, 1) is beside the others");
    // Against a plain greedy over the fully sorted map, on random maps with ties.
    let greedy = |m: &[f32], gh: usize, gw: usize, k: usize| {
        let mut order: Vec<usize> = (0..gh * gw).filter(|&c| !m[c].is_nan()).collect();
        order.sort_by(|&a, &b| m[b].total_cmp(&m[a]));
        let mut want: Vec<usize> = Vec::new();
        for c in order {
            if want.len() < k && !want.iter().any(|&o| (o / gw).abs_diff(c / gw) <= 1 && (o % gw).abs_diff(c % gw) <= 1) {
                want.push(c);
            }
        }
        want
    };
    let mut rng = sam_runtime::weights::SplitMix::new(3);
    for trial in 0..200 {
        let (gh, gw, k) = (1 + trial % 9, 1 + trial % 13, 1 + trial % 7);
        let m: Vec<f32> = (0..gh * gw).map(|_| (rng.next_u64() % 6) as f32).collect();
        let want = greedy(&m, gh, gw, k);
        let mut got = Vec::new();
        sam_runtime::engine::ops::top_cells(&m, gh, gw, k, &mut got);
        assert_eq!(got, want, "{gh}x{gw}, k {k}");
    }
    // Maps of many blocks (tails not a multiple of the block, blocks of 64 cells on a grid of
    // more than 32K, ties, a map rising along the scan, a peak in the tail, -inf or NaN
    // cells), against the same plain greedy (which passes NaN over).
    for trial in 0..150 {
        let (gh, gw) = [(60, 80), (64, 80), (7, 301), (33, 17), (1, 1000), (17, 1), (181, 203)][trial % 7];
        let k = 1 + trial / 7 % 7;
        let m: Vec<f32> = (0..gh * gw)
            .map(|i| match trial % 4 {
                0 => (rng.next_u64() % 5) as f32,
                1 => i as f32 * 1e-3 + (rng.next_u64() % 1000) as f32 * 1e-4,
                2 => {
                    // -inf or NaN: a third of the cells, or all but one in 500 (picks among
                    // -inf, or fewer than k).
                    let odd = if trial % 3 == 2 { i % 500 != 7 } else { rng.next_u64() % 3 == 0 };
                    if odd { [f32::NEG_INFINITY, f32::NAN][trial % 5 / 4] } else { (rng.next_u64() % 1000) as f32 * 1e-2 }
                }
                _ => (rng.next_u64() % 100_000) as f32 * 1e-3 - 50.0 + if i + 3 == gh * gw { 1e3 } else { 0.0 },
            })
            .collect();
        let want = greedy(&m, gh, gw, k);
        let mut got = Vec::new();
        sam_runtime::engine::ops::top_cells(&m, gh, gw, k, &mut got);
        assert_eq!(got, want, "{gh}x{gw}, k {k}, trial {trial}");
    }
}

#[test]
fn reranked_candidates_match_the_reference() {
    // refinement.candidates = 5, on the network input and on a finer one (2.5x).
    for longer in [None, Some(1024)] {
        let mut spec = common::tiny_spec(128);
        spec.refinement.longer_side = longer;
        spec.refinement.candidates = 5;
        spec.validate().unwrap();
        let w = weights::init(&spec, 9);
        let sam = Sam::new(reference::var_builder(&w, &Device::Cpu).unwrap(), &spec).unwrap();
        let img = |rel: &str| load_image(common::data_dir().join(rel)).unwrap().crop_imm(300, 200, 320, 240);
        let (si, ti) = (img("homography/graf/1.png"), img("homography/graf/2.png"));
        let (s, t) = (prepare(&spec, &si, "s").unwrap(), prepare(&spec, &ti, "t").unwrap());
        let fine = |i| prepare_refinement(&spec, i, "x").unwrap();
        let (sr, tr) = (fine(&si), fine(&ti));
        let q: Vec<[usize; 2]> = (0..90).map(|i| [(i * 37 + 5) % s.width, (i * 23 + 3) % s.height]).collect();
        let (mut rs, mut rt) = (sam.encode(&tensor(&s)).unwrap(), sam.encode(&tensor(&t)).unwrap());
        if let (Some(a), Some(b)) = (&sr, &tr) {
            sam.refine_from(&mut rs, &tensor(a)).unwrap();
            sam.refine_from(&mut rt, &tensor(b)).unwrap();
        }
        let ro = sam.match_batch(&rs, &rt, &q, None).unwrap();
        let argmax: Vec<u32> = ro.maps.argmax(candle_core::D::Minus1).unwrap().to_vec1().unwrap();
        let moved = (0..q.len()).filter(|&i| ro.cells[i] != argmax[i] as usize).count();
        for isa in Isa::available() {
            let eng = Engine::<f32>::new(&spec, &w, &EngineOptions { isa: Some(isa), threads: 2, ..Default::default() }).unwrap();
            let mut ws = eng.workspace();
            let (es, mut et) = (encode_as_matcher(&eng, &mut ws, &s, sr.as_ref()), encode_as_matcher(&eng, &mut ws, &t, tr.as_ref()));
            let mut out = BatchMatches::default();
            eng.match_batch(&mut ws, &es, &mut et, &q, &mut out, None).unwrap();
            let same = (0..q.len()).filter(|&i| out.cells[i] == ro.cells[i] && out.refined[i] == ro.refined[i]).count();
            eprintln!("{isa:?} finer {longer:?}: {same}/{} identical, {moved} moved off the argmax by the re-ranking", q.len());
            assert!(same * 100 >= q.len() * 95, "{isa:?}: only {same} identical");
            // Every candidate, in the reference's order, the kept match first.
            assert_eq!((out.per_query, out.candidates.len()), (5, 5 * q.len()));
            let listed = |i: usize| out.candidates[i * 5..(i + 1) * 5].iter().map(|c| (c.cell, c.refined)).collect::<Vec<_>>();
            for i in 0..q.len() {
                assert_eq!(listed(i)[0], (out.cells[i], out.refined[i]), "query {i}");
            }
            let lists = (0..q.len()).filter(|&i| listed(i) == ro.candidates[i]).count();
            eprintln!("{isa:?} finer {longer:?}: {lists}/{} candidate lists identical", q.len());
            assert!(lists * 100 >= q.len() * 90, "{isa:?}: only {lists} candidate lists identical");
            // Maps asked for or not, the same matches.
            let mut maps = vec![0.0; q.len() * et.tokens_len()];
            let mut again = BatchMatches::default();
            eng.match_batch(&mut ws, &es, &mut et, &q, &mut again, Some(&mut maps)).unwrap();
            assert_eq!(again, out);
            // The same maps handed back as a caller's own (the matcher's averaged ones):
            // refined, the same matches.
            let mut from = BatchMatches::default();
            eng.candidates_from_maps(&mut ws, &et, &maps, &mut from).unwrap();
            assert_eq!((from.per_query, from.cells.len(), from.candidates.len()), (5, q.len(), 5 * q.len()));
            eng.refine_batch(&mut ws, &es, &et, &q, &mut from).unwrap();
            assert_eq!(from, out);
            let e = eng.candidates_from_maps(&mut ws, &et, &maps[1..], &mut from).unwrap_err();
            assert!(e.to_string().contains("not whole rows of the target's"), "{e}");
            let e = eng.candidates_from_maps(&mut ws, &EncodedImage::default(), &maps, &mut from).unwrap_err();
            assert!(e.to_string().contains("the target is not encoded"), "{e}");
            // Maps too short for the batch: an error, not a write past their end.
            let e = eng.match_batch(&mut ws, &es, &mut et, &q, &mut again, Some(&mut maps[1..])).unwrap_err();
            assert!(e.to_string().contains(&format!("{} queries need {}", q.len(), q.len() * et.tokens_len())), "{e}");
            // Two batches' candidates refined in one call (as the matcher does): the same
            // bits as each batch refined on its own.
            let (mut each, mut gathered, mut b) = (BatchMatches::default(), BatchMatches::default(), BatchMatches::default());
            for h in [&q[..50], &q[50..]] {
                eng.match_batch(&mut ws, &es, &mut et, h, &mut b, None).unwrap();
                each.extend_from(&b, h.len());
                eng.match_batch_unrefined(&mut ws, &es, &mut et, h, &mut b, None).unwrap();
                assert!(b.candidates.iter().all(|c| c.refined == c.coarse), "unrefined: at the cell centres");
                gathered.extend_from(&b, h.len());
            }
            assert_ne!(gathered, each);
            let mut short = gathered.clone();
            eng.refine_batch(&mut ws, &es, &et, &q, &mut gathered).unwrap();
            assert_eq!(gathered, each);
            short.candidates.pop();
            let e = eng.refine_batch(&mut ws, &es, &et, &q, &mut short).unwrap_err();
            assert!(e.to_string().contains("candidates do not fit their queries: 90 queries, 5 candidates each"), "{e}");
        }
        assert!(moved > 0, "the re-ranking never chose another cell: not exercised");
    }
}

#[test]
fn bad_queries_and_inputs_are_typed_errors() {
    let spec = common::tiny_spec(128);
    let w = weights::init(&spec, 1);
    let eng = Engine::<f32>::new(&spec, &w, &EngineOptions::default()).unwrap();
    let mut ws = eng.workspace();
    let p = prepared(&spec, "homography/graf/1.png", (0, 0, 256, 192));
    let (mut es, mut et) = (EncodedImage::default(), EncodedImage::default());
    eng.encode(&p, &mut ws, &mut es).unwrap();
    eng.encode(&p, &mut ws, &mut et).unwrap();
    let mut out = BatchMatches::default();
    let e = eng.match_batch(&mut ws, &es, &mut et, &[[p.width, 0]], &mut out, None).unwrap_err();
    assert!(e.to_string().contains("outside"), "{e}");
    assert!(eng.match_batch(&mut ws, &es, &mut et, &[], &mut out, None).is_err());
    let mut bad = p.clone();
    bad.width -= 1;
    assert!(eng.encode(&bad, &mut ws, &mut es).is_err());
}

#[test]
fn shipped_specs_run_their_generated_kernels() {
    for name in ["sam", "sam-tiny"] {
        let spec = Spec::shipped(name).unwrap();
        let eng = Engine::<f32>::new(&spec, &weights::init(&spec, 1), &EngineOptions { isa: Some(Isa::Scalar), threads: 1, ..Default::default() }).unwrap();
        assert_eq!(eng.compiled(), Some(name));
        assert_eq!(eng.attention_kernel(), "attn_online_f32_d32__scalar");
        let best = Engine::<f32>::new(&spec, &weights::init(&spec, 1), &EngineOptions::default()).unwrap();
        assert!(best.attention_kernel().ends_with(Isa::detect().suffix()), "{}", best.attention_kernel());
    }
    // Other static sizes: the generic kernels.
    let text = include_str!("../../model-spec/specs/sam-tiny.toml").replace("heads = 4", "heads = 2");
    let spec = Spec::from_toml_str(&text).unwrap();
    let eng = Engine::<f32>::new(&spec, &weights::init(&spec, 1), &EngineOptions::default()).unwrap();
    assert_eq!((eng.compiled(), eng.attention_kernel()), (None, "attn_online_f32_dyn"));
}

#[test]
fn generated_attention_is_bit_identical_to_the_generic_kernel() {
    use sam_runtime::engine::ops::{self, AttnScratch};
    use sam_runtime::engine::threads::{PerThread, Threads};
    use sam_runtime::engine::compiled::sam_tiny_f32 as gen;
    let (d, heads) = (gen::D_MODEL, gen::HEADS);
    let mut rng = weights::SplitMix::new(9);
    for isa in Isa::available() {
        let kern = isa.kernels().unwrap();
        let th = Threads::new(2).unwrap();
        for &(nq, nk) in &[(1usize, 1usize), (70, 300), (130, 257)] {
            let mut rand = |n: usize| (0..n).map(|_| rng.normal() as f32).collect::<Vec<f32>>();
            let (q, kk, v) = (rand(nq * d), rand(nk * d), rand(nk * d));
            let (kl, vl) = ops::heads_len(&kern, nk, d, heads);
            let (mut kp, mut vp) = (vec![0.0; kl], vec![0.0; vl]);
            ops::pack_heads(&kern, &th, &kk, &v, nk, d, heads, &mut kp, &mut vp);
            let sc = PerThread::new(2, || AttnScratch::new(gen::HEAD_DIM));
            let (mut a, mut b) = (vec![0.0; nq * d], vec![0.0; nq * d]);
            ops::attention::<f32, f32, f32>(&kern, &th, &q, nq, d, heads, &kp, &vp, nk, &mut a, &sc);
            let g = gen::kernels(isa);
            for (which, f) in [("in", g.attn_in), ("self", g.attn_self), ("out", g.attn_out)] {
                f(&kern, &th, &q, nq, d, heads, &kp, &vp, nk, &mut b, &sc);
                assert_eq!(a, b, "{isa:?} {which} {nq}x{nk}");
            }
        }
    }
}

#[test]
fn generated_linear_gemms_are_bit_identical_to_the_generic_ones() {
    // Each of the spec's depths, on row counts with tails (the K loop's order is the same;
    // only its trip count is a constant). sam's 512 and 1024 run whole blocks of 256.
    use sam_runtime::engine::compiled::{sam_f32, sam_tiny_f32};
    use sam_runtime::kernels::{pack_b, packed_len, Panels};
    let mut rng = weights::SplitMix::new(5);
    for isa in Isa::available() {
        let g = isa.kernels().unwrap().gemm;
        let tables = [(sam_tiny_f32::kernels(isa), [64usize, 128, 256]), (sam_f32::kernels(isa), [128, 512, 1024])];
        for (sk, depths) in tables {
            for k in depths {
                let fixed = (sk.linear_gemm)(k, g);
                assert!(fixed.kernel as usize != g.kernel as usize, "{isa:?}: depth {k} not specialised");
                for (m, n) in [(1usize, 1usize), (13, 40), (97, 64)] {
                    let a: Vec<f32> = (0..m * k).map(|_| rng.normal() as f32).collect();
                    let b: Vec<f32> = (0..k * n).map(|_| rng.normal() as f32).collect();
                    let mut p = vec![0.0; packed_len(k, n, g.nr)];
                    pack_b(&mut p, &b, k, n, n, g.nr);
                    let (mut c1, mut c2) = (vec![0.0; m * n], vec![0.0; m * n]);
                    g.run(m, &a, k, Panels::new(&p, k, n, g.nr), &mut c1, n, false);
                    fixed.run(m, &a, k, Panels::new(&p, k, n, g.nr), &mut c2, n, false);
                    assert_eq!(c1, c2, "{isa:?} depth {k}, {m}x{n}");
                }
            }
        }
    }
}

#[test]
fn generated_conv_gemms_are_bit_identical_to_the_generic_ones() {
    // sam-tiny's input widths: 1×1 convolutions (the grouped tile, one group) and Winograd
    // GEMMs (the plain tile), on pixel counts with tails; three groups as well, as a 1 × k
    // kernel row would run. The K loop's order is the same; only its trip count is a constant.
    use sam_runtime::engine::compiled::sam_tiny_f32;
    use sam_runtime::kernels::{pack_b, packed_len, Panels};
    let mut rng = weights::SplitMix::new(6);
    for isa in Isa::available() {
        let g = isa.kernels().unwrap().gemm;
        let sk = sam_tiny_f32::kernels(isa);
        for (kg, groups) in [(16usize, 1usize), (32, 1), (64, 1), (64, 3)] {
            let fixed = (sk.conv_gemm)(kg, g);
            assert!(fixed.kernel_g as usize != g.kernel_g as usize && fixed.kernel as usize != g.kernel as usize, "{isa:?}: depth {kg} not specialised");
            let k = kg * groups;
            for (m, n) in [(1usize, 16usize), (13, 40), (64, 64)] {
                // Rows `lda` apart, groups `gstride` apart: a convolution's layout.
                let (lda, gstride) = (kg / 2 + 1, m * (kg / 2 + 1) + kg);
                let a: Vec<f32> = (0..(m - 1) * lda + (groups - 1) * gstride + kg).map(|_| rng.normal() as f32).collect();
                let b: Vec<f32> = (0..k * n).map(|_| rng.normal() as f32).collect();
                let mut p = vec![0.0; packed_len(k, n, g.nr)];
                pack_b(&mut p, &b, k, n, n, g.nr);
                let (mut c1, mut c2) = (vec![0.0; m * n], vec![0.0; m * n]);
                g.run_grouped(m, &a, lda, groups, kg, gstride, Panels::new(&p, k, n, g.nr), &mut c1, n, false);
                fixed.run_grouped(m, &a, lda, groups, kg, gstride, Panels::new(&p, k, n, g.nr), &mut c2, n, false);
                assert_eq!(c1, c2, "{isa:?} grouped {groups}x{kg}, {m}x{n}");
                if groups == 1 {
                    g.run(m, &a, lda, Panels::new(&p, k, n, g.nr), &mut c1, n, false);
                    fixed.run(m, &a, lda, Panels::new(&p, k, n, g.nr), &mut c2, n, false);
                    assert_eq!(c1, c2, "{isa:?} depth {kg}, {m}x{n}");
                }
            }
        }
    }
}

#[test]
fn engine_structured_kernels_keep_positional_halves_bit_identical() {
    use sam_runtime::engine::ops::{self, AttnScratch};
    use sam_runtime::engine::pack::SLinear;
    use sam_runtime::engine::threads::{PerThread, Threads};
    let spec = common::tiny_spec(128);
    let w = weights::init(&spec, 13);
    let (d, f, heads) = (spec.d_model(), spec.latent.mlp_hidden, spec.latent.heads);
    let half = d / 2;
    let mut rng = weights::SplitMix::new(77);
    let n = 70;
    let x: Vec<f32> = (0..n * d).map(|_| rng.normal() as f32).collect();
    let mut x2 = x.clone();
    for r in 0..n {
        for v in &mut x2[r * d..r * d + half] {
            *v = rng.normal() as f32;
        }
    }
    let pos = |y: &[f32], width: usize| -> Vec<f32> { y.chunks(width).flat_map(|r| r[width / 2..].to_vec()).collect() };
    for isa in Isa::available() {
        let kern = isa.kernels().unwrap();
        let th = Threads::new(2).unwrap();
        let mask = &spec.structure.value;
        for (name, out, inp) in [("latent.self.0.v", [half, half], [half, half]), ("latent.self.0.mlp.up", [f / 2, f / 2], [half, half])] {
            let s = SLinear::<f32>::load(&w, name, mask, out, inp, kern.gemm.nr);
            let (mut a, mut b) = (vec![0.0; n * s.out], vec![0.0; n * s.out]);
            let stage = PerThread::new(2, Buf::new);
            ops::slinear(&kern, &th, &s, &x, n, &mut a, &stage);
            ops::slinear(&kern, &th, &s, &x2, n, &mut b, &stage);
            assert_eq!(pos(&a, s.out), pos(&b, s.out), "{isa:?} {name}");
            assert_ne!(a, b, "{isa:?} {name}: the visual halves should differ");
        }
        // Attention with the coefficients held (same queries and keys), values differing
        // only in their visual halves: positional outputs are bit-identical.
        let (kl, vl) = ops::heads_len(&kern, n, d, heads);
        let (mut kp, mut vp, mut vp2) = (vec![0.0; kl], vec![0.0; vl], vec![0.0; vl]);
        ops::pack_heads(&kern, &th, &x, &x, n, d, heads, &mut kp, &mut vp);
        ops::pack_heads(&kern, &th, &x, &x2, n, d, heads, &mut kp, &mut vp2);
        let sc = PerThread::new(2, || AttnScratch::new(d / heads));
        let (mut a, mut b) = (vec![0.0; n * d], vec![0.0; n * d]);
        ops::attention::<f32, f32, f32>(&kern, &th, &x, n, d, heads, &kp, &vp, n, &mut a, &sc);
        ops::attention::<f32, f32, f32>(&kern, &th, &x, n, d, heads, &kp, &vp2, n, &mut b, &sc);
        assert_eq!(pos(&a, d), pos(&b, d), "{isa:?} attention");
        assert_ne!(a, b);
        // Split norm.
        let norm = sam_runtime::engine::pack::NormW::load(&w, "latent.self.0.norm1", spec.structure.norm);
        let (mut a, mut b) = (x.clone(), x2.clone());
        ops::norm_rows(&kern, &norm, &mut a, d, 1e-5);
        ops::norm_rows(&kern, &norm, &mut b, d, 1e-5);
        assert_eq!(pos(&a, d), pos(&b, d), "{isa:?} norm");
    }
}
