//! The shipped default model: its bytes match the recorded sha256, it is the model
//! compiled into the binary, and it loads into both the candle reference and the engine
//! with the same coarse and refined matches on a real pair.

mod common;

use candle_core::{Device, Tensor};
use sam_runtime::engine::{BatchMatches, EncodedImage, Engine, EngineOptions};
use sam_runtime::pipeline::{default_model, load_image, prepare, prepare_refinement, Match};
use sam_runtime::reference::{self, Sam};
use sam_runtime::weights::Weights;
use sha2::{Digest, Sha256};

fn models() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models")
}

#[test]
fn shipped_weights_match_their_sha256_and_are_embedded() {
    let bytes = std::fs::read(models().join("sam-tiny.safetensors")).expect("models/sam-tiny.safetensors is shipped");
    let recorded = std::fs::read_to_string(models().join("sam-tiny.safetensors.sha256")).unwrap();
    let recorded = recorded.split_whitespace().next().unwrap();
    let digest: String = Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(digest, recorded);
    assert!(bytes.len() <= 20 << 20, "the shipped model is at most 20 MB");
    let (spec, embedded) = default_model().expect("the default model is compiled in");
    assert_eq!(spec.name, "sam-tiny");
    assert_eq!(embedded, bytes.as_slice());
}

#[test]
fn shipped_weights_give_the_same_matches_in_reference_and_engine() {
    let (spec, bytes) = default_model().expect("the default model is compiled in");
    let w = Weights::from_bytes(&spec, bytes).unwrap();
    // As the matcher runs it: the refinement on its own finer input (480x360, 1.5x).
    let img = |f: &str| {
        let i = load_image(common::data_dir().join(f)).unwrap().crop_imm(150, 100, 480, 360);
        (prepare(&spec, &i, f).unwrap(), prepare_refinement(&spec, &i, f).unwrap().expect("sam-tiny refines finer"))
    };
    let ((s, sr), (t, tr)) = (img("homography/graf/1.png"), img("homography/graf/2.png"));
    let q: Vec<[usize; 2]> = (0..s.height).step_by(24).flat_map(|y| (0..s.width).step_by(24).map(move |x| [x, y])).take(spec.latent.queries).collect();
    let sam = Sam::new(reference::var_builder(&w, &Device::Cpu).unwrap(), &spec).unwrap();
    let tensor = |p: &sam_runtime::pipeline::Prepared| Tensor::from_slice(&p.data, (1, p.channels, p.height, p.width), &Device::Cpu).unwrap();
    let (mut rs, mut rt) = (sam.encode(&tensor(&s)).unwrap(), sam.encode(&tensor(&t)).unwrap());
    sam.refine_from(&mut rs, &tensor(&sr)).unwrap();
    sam.refine_from(&mut rt, &tensor(&tr)).unwrap();
    let ro = sam.match_batch(&rs, &rt, &q, None).unwrap();
    let eng = Engine::<f32>::new(&spec, &w, &EngineOptions::default()).unwrap();
    let mut ws = eng.workspace();
    let (mut es, mut et, mut out) = (EncodedImage::default(), EncodedImage::default(), BatchMatches::default());
    for (p, r, e) in [(&s, &sr, &mut es), (&t, &tr, &mut et)] {
        eng.encode_backbone(p, &mut ws, e).unwrap();
        eng.encode_refinement_from(Some(r), &mut ws, e).unwrap();
    }
    eng.match_batch(&mut ws, &es, &mut et, &q, &mut out, None).unwrap();
    let maps: Vec<Vec<f32>> = ro.maps.to_vec2().unwrap();
    let windows: Vec<Vec<f32>> = ro.window_ranks.as_ref().unwrap().to_vec2().unwrap();
    let (mut same, mut refined_same) = (0, 0);
    for i in 0..q.len() {
        if out.cells[i] == ro.cells[i] {
            same += 1;
            if out.refined[i] == ro.refined[i] {
                refined_same += 1;
            } else {
                let mut w = windows[i].clone();
                w.sort_by(|a, b| b.partial_cmp(a).unwrap());
                assert!(w[0] - w[1] < common::tolerances::WINDOW_TIE, "query {i}: refined {:?} vs {:?}", out.refined[i], ro.refined[i]);
            }
            continue;
        }
        // Only near-ties may differ.
        let row = &maps[i];
        assert!(row[ro.cells[i]] - row[out.cells[i]] < common::tolerances::MAP_ABS, "query {i}");
    }
    assert!(same * 100 >= q.len() * 98, "{same} of {} coarse matches agree", q.len());
    assert!(refined_same * 100 >= same * 98, "{refined_same} of {same} refined matches agree");
}

#[test]
fn mutual_check_keeps_the_best_candidate_that_matches_back() {
    use sam_runtime::pipeline::{MatchOptions, Matcher};
    let (spec, _) = default_model().unwrap();
    assert_eq!(spec.refinement.candidates, 5, "the shipped spec re-ranks five candidates");
    // Without the neighbour support (next test), which changes the unmatched queries' picks.
    let with = |mutual| Matcher::<f32>::embedded(MatchOptions { mutual, neighbour_support: false, prewarp: false, ..Default::default() }).unwrap();
    let img = |f: &str| load_image(common::data_dir().join(f)).unwrap().crop_imm(100, 80, 560, 440);
    let (src, tgt) = (img("homography/graf/1.png"), img("homography/graf/2.png"));
    let plain = with(false).match_grid(&src, &tgt, 12).unwrap();
    let mnn = with(true).match_grid(&src, &tgt, 12).unwrap();
    let (mut moved, mut replaced) = (Vec::new(), Vec::new());
    for (i, (p, m)) in plain.matches.iter().zip(&mnn.matches).enumerate() {
        match m.mutual {
            // No candidate matches back: the best by logit, as without the check.
            Some(false) => assert_eq!(p, &Match { mutual: None, ..*m }, "query {i}"),
            Some(true) if m.target != p.target => {
                moved.push(*m);
                replaced.push(*p);
            }
            Some(true) => {}
            None => panic!("query {i} unchecked"),
        }
    }
    let kept = mnn.matches.iter().filter(|m| m.mutual == Some(true)).count();
    eprintln!("{kept} of {} mutual, {} of them a candidate other than the best", mnn.matches.len(), moved.len());
    assert!(!moved.is_empty(), "never kept another candidate: the selection is not exercised");
    // Independently of the check's own back pass (other batches, so not bit for bit): the
    // kept candidates match back to their queries more often than the best-by-logit ones
    // they replaced.
    let n = moved.len();
    let pts: Vec<[f32; 2]> = moved.iter().chain(&replaced).map(|m| m.target).collect();
    let back = with(false).match_points(&tgt, &src, &pts).unwrap();
    let near = |ms: &[Match], bs: &[Match]| ms.iter().zip(bs).filter(|(m, b)| (m.source[0] - b.target[0]).hypot(m.source[1] - b.target[1]) <= 5.0).count();
    let (a, b) = (near(&moved, &back.matches[..n]), near(&replaced, &back.matches[n..]));
    eprintln!("matched back within 5 px on their own: {a} of the {n} kept, {b} of the {n} replaced");
    assert!(a > 2 * b, "kept {a}, replaced {b} of {n}");
}

#[test]
fn neighbour_support_moves_queries_toward_the_truth() {
    use sam_runtime::eval::{datasets::read_homography, geometry::apply};
    use sam_runtime::pipeline::{MatchOptions, Matcher};
    let with = |mutual, neighbour_support| Matcher::<f32>::embedded(MatchOptions { mutual, neighbour_support, prewarp: false, ..Default::default() }).unwrap();
    let (x0, y0) = (100u32, 80u32);
    let img = |f: &str| load_image(common::data_dir().join(f)).unwrap().crop_imm(x0, y0, 560, 440);
    let (src, tgt) = (img("homography/graf/1.png"), img("homography/graf/2.png"));
    let h = read_homography(&common::data_dir().join("homography/graf/H_1_2")).unwrap();
    // The ground truth in the crops' pixels.
    let truth = |p: [f32; 2]| apply(&h, [(p[0] + x0 as f32) as f64, (p[1] + y0 as f32) as f64]).map(|t| [t[0] as f32 - x0 as f32, t[1] as f32 - y0 as f32]);
    let right = |m: &Match| truth(m.source).is_some_and(|t| (t[0] - m.target[0]).hypot(t[1] - m.target[1]) <= 5.0);
    let (off, on) = (with(true, false).match_grid(&src, &tgt, 8).unwrap(), with(true, true).match_grid(&src, &tgt, 8).unwrap());
    let (mut changed, mut right_off, mut right_on) = (0, 0, 0);
    for (i, (a, b)) in off.matches.iter().zip(&on.matches).enumerate() {
        if a.mutual == Some(true) {
            assert_eq!(a, b, "query {i}: a mutual match changed");
        } else if a != b {
            assert_eq!(b.mutual, Some(false), "query {i}");
            changed += 1;
            right_off += usize::from(right(a));
            right_on += usize::from(right(b));
        }
    }
    eprintln!("{changed} of {} unmatched queries changed; within 5 px of the truth: {right_off} before, {right_on} after", off.matches.iter().filter(|m| m.mutual == Some(false)).count());
    assert!(changed > 0, "the support never changed a pick");
    // Half again as many right (windows ranked by the max-norm score: 22 against 12 of
    // 94; by the dot, session 28: 30 against 10 of 101).
    assert!(2 * right_on > 3 * right_off, "{right_on} right after against {right_off} before, of {changed}");
    // Without the mutual check every query may move, by every neighbour's vote.
    let (off, on) = (with(false, false).match_grid(&src, &tgt, 8).unwrap(), with(false, true).match_grid(&src, &tgt, 8).unwrap());
    let moved: Vec<(&Match, &Match)> = off.matches.iter().zip(&on.matches).filter(|(a, b)| a != b).collect();
    let (a, b) = (moved.iter().filter(|m| right(m.0)).count(), moved.iter().filter(|m| right(m.1)).count());
    eprintln!("without the check {} of {} queries changed; within 5 px of the truth: {a} before, {b} after", moved.len(), off.matches.len());
    assert!(!moved.is_empty() && b > 2 * a, "{b} right after against {a} before, of {}", moved.len());
}

#[test]
fn prewarp_matches_graf_again_aligned_and_gets_more_right() {
    use sam_runtime::eval::{datasets::read_homography, geometry::apply};
    use sam_runtime::pipeline::{MatchOptions, Matcher, Matches};
    let with = |prewarp| Matcher::<f32>::embedded(MatchOptions { mutual: true, prewarp, ..Default::default() }).unwrap();
    let img = |f: &str| load_image(common::data_dir().join(f)).unwrap();
    let (src, tgt) = (img("homography/graf/1.png"), img("homography/graf/2.png"));
    let h = read_homography(&common::data_dir().join("homography/graf/H_1_2")).unwrap();
    let right = |m: &Match| apply(&h, [m.source[0] as f64, m.source[1] as f64]).is_some_and(|t| (t[0] as f32 - m.target[0]).hypot(t[1] as f32 - m.target[1]) <= 5.0);
    let count = |ms: &Matches| (ms.matches.iter().filter(|m| m.mutual == Some(true)).count(), ms.matches.iter().filter(|m| right(m)).count());
    let (off, on) = (with(false).match_grid(&src, &tgt, 8).unwrap(), with(true).match_grid(&src, &tgt, 8).unwrap());
    let ((mo, ro), (mn, rn)) = (count(&off), count(&on));
    eprintln!("of {} queries: mutual {mo} -> {mn}, within 5 px of the truth {ro} -> {rn}", off.matches.len());
    assert_eq!(on.matches.len(), off.matches.len());
    assert!(on.matches.iter().zip(&off.matches).all(|(a, b)| a.source == b.source));
    assert!(mn > mo, "the second pass is kept only with more mutual matches");
    assert!(rn * 4 > ro * 5, "{rn} right with the prewarp against {ro} without");
    // Ten queries: too few mutual matches for a homography; the zoom hypotheses may still
    // win, but only with more mutual matches than the first pass.
    let q: Vec<[f32; 2]> = (0..10).map(|i| [100.0 + 50.0 * i as f32, 300.0]).collect();
    let (on, off) = (with(true).match_points(&src, &tgt, &q).unwrap(), with(false).match_points(&src, &tgt, &q).unwrap());
    assert!(on == off || count(&on).0 > count(&off).0, "{:?} against {:?}", count(&on), count(&off));
}


#[test]
fn prewarp_finds_a_pair_at_a_third_of_the_scale() {
    use sam_runtime::pipeline::{MatchOptions, Matcher};
    let with = |prewarp| Matcher::<f32>::embedded(MatchOptions { mutual: true, prewarp, ..Default::default() }).unwrap();
    let src = load_image(common::data_dir().join("homography/graf/1.png")).unwrap();
    // The target: the source shrunk to a third about its centre, on black; the first pass
    // finds no alignment there, the zoom hypotheses do.
    let (w, h) = (src.width(), src.height());
    let small = src.resize_exact(w / 3, h / 3, image::imageops::FilterType::Triangle).to_rgb8();
    let mut tgt = image::RgbImage::new(w, h);
    let (x0, y0) = ((w - w / 3) / 2, (h - h / 3) / 2);
    image::imageops::overlay(&mut tgt, &small, x0 as i64, y0 as i64);
    let tgt = image::DynamicImage::ImageRgb8(tgt);
    let right = |m: &Match| {
        let t = [m.source[0] / 3.0 + x0 as f32, m.source[1] / 3.0 + y0 as f32];
        (t[0] - m.target[0]).hypot(t[1] - m.target[1]) <= 5.0
    };
    let (off, on) = (with(false).match_grid(&src, &tgt, 8).unwrap(), with(true).match_grid(&src, &tgt, 8).unwrap());
    let (ro, rn) = (off.matches.iter().filter(|m| right(m)).count(), on.matches.iter().filter(|m| right(m)).count());
    eprintln!("of {} queries within 5 px of the truth: {ro} without the prewarp, {rn} with", off.matches.len());
    assert!(rn > 2 * ro && rn * 3 > off.matches.len(), "{rn} right with the prewarp against {ro} without");
}

/// Issue 4 asks that the mutual check keep every match of a pair matched with itself.
/// Under the default (since session 40) the shipped model keeps every match of graf and
/// boat: sam-tiny's max-norm window argmax, whose best pixel for a query's own feature is
/// that pixel; windows 1 or 2 pixels short of an edge moved onto it
/// (`refinement.edge_snap`, which the first column's queries need); back passes that rank
/// their windows mostly by the max-norm score (`refinement.back_rank_scale`); and the
/// queries the first check rejects checked again over two batch contexts at 1 px
/// (`MatchOptions::retry_contexts`, `retry_px`), where a back-match replays its forward
/// match instead of a coin flip that its batch decides. Without the second check it keeps
/// 99 in 100. Each query's map the mean over four contexts (`head.contexts`, session 34's
/// C4, with `refinement.rank_scale` 1.5) keeps every match too. The paper's dot argmax
/// on the shipped weights keeps 1166 of graf's (a neighbour whose feature is larger along
/// the query's wins the window): nine in ten.
#[test]
fn mutual_check_on_a_pair_matched_with_itself() {
    use sam_runtime::pipeline::{default_model, MatchOptions, Matcher};
    use sam_spec::WindowArgmax;
    let opts = |contexts, retry_contexts| MatchOptions { mutual: true, contexts, retry_contexts, ..Default::default() };
    let (spec, bytes) = default_model().unwrap();
    assert_eq!(spec.refinement.argmax, WindowArgmax::MaxNorm);
    let mut dot = spec.clone();
    dot.refinement.argmax = WindowArgmax::Dot;
    let mut c4 = spec.clone();
    c4.refinement.rank_scale = Some(1.5);
    let default = ["graf", "boat"].map(|p| (p, Matcher::<f32>::embedded(MatchOptions { mutual: true, ..Default::default() }).unwrap(), 100));
    let runs = [("graf", Matcher::<f32>::embedded(opts(None, 0)).unwrap(), 99), ("graf", Matcher::from_bytes(&dot, bytes, opts(None, 0)).unwrap(), 90)];
    let c4_runs = ["graf", "boat"].map(|p| (p, Matcher::from_bytes(&c4, bytes, opts(Some(4), 0)).unwrap(), 100));
    for (pair, mut m, floor) in default.into_iter().chain(runs).chain(c4_runs) {
        let src = load_image(common::data_dir().join(format!("homography/{pair}/1.png"))).unwrap();
        let res = m.match_grid(&src, &src, 8).unwrap();
        let kept: Vec<&Match> = res.matches.iter().filter(|x| x.mutual == Some(true)).collect();
        let right = kept.iter().filter(|x| (x.source[0] - x.target[0]).hypot(x.source[1] - x.target[1]) <= 5.0).count();
        let lost: Vec<[f32; 2]> = res.matches.iter().filter(|x| x.mutual != Some(true)).map(|x| x.source).take(8).collect();
        eprintln!("{pair}, floor {floor}%: {} of {} kept, {right} of them within 5 px of their query; lost {lost:?}", kept.len(), res.matches.len());
        assert!(kept.len() * 100 >= res.matches.len() * floor, "{pair}: {} of {} kept, lost {lost:?}", kept.len(), res.matches.len());
        assert!(right * 100 >= kept.len() * 98, "{pair}: {right} of {} kept within 5 px", kept.len());
    }
}

/// `refinement.back_rank_scale` weighs the refinement logit in the back passes alone: the
/// forward matches stay the default's to the bit, while the mutual check, which ranks each
/// back-match's candidates with it, keeps another set.
#[test]
fn the_back_ranking_weight_moves_only_the_mutual_check() {
    use sam_runtime::pipeline::{default_model, MatchOptions, Matcher};
    let img = |f: &str| load_image(common::data_dir().join(f)).unwrap();
    let (s, t) = (img("homography/graf/1.png"), img("homography/graf/2.png"));
    let (spec, bytes) = default_model().unwrap();
    assert_eq!(spec.refinement.back_rank_scale, Some(1.5));
    // The back passes ranked as the forward pass.
    let mut same = spec.clone();
    same.refinement.back_rank_scale = None;
    let run = |spec: &sam_spec::Spec, mutual| Matcher::<f32>::from_bytes(spec, bytes, MatchOptions { mutual, prewarp: false, retry_contexts: 0, ..Default::default() }).unwrap().match_grid(&s, &t, 16).unwrap();
    assert_eq!(run(&same, false), run(&spec, false));
    let kept = |r: &sam_runtime::pipeline::Matches| r.matches.iter().map(|m| m.mutual == Some(true)).collect::<Vec<_>>();
    let (a, b) = (kept(&run(&same, true)), kept(&run(&spec, true)));
    let moved = a.iter().zip(&b).filter(|(x, y)| x != y).count();
    eprintln!("kept {} with the forward pass's back ranking, {} with weight 1.5; {moved} queries differ", a.iter().filter(|&&x| x).count(), b.iter().filter(|&&x| x).count());
    assert!(moved > 0);
}

/// The second check (`MatchOptions::retry_contexts`) only touches what the first check
/// rejected: on a real pair, with the prewarp (whose choice of pass the second check must
/// not sway, session 37), every match the first check keeps is the same with the second,
/// and the second keeps more.
#[test]
fn the_second_check_moves_only_rejected_matches() {
    use sam_runtime::pipeline::{MatchOptions, Matcher};
    let img = |f: &str| load_image(common::data_dir().join(f)).unwrap();
    let (s, t) = (img("homography/graf/1.png"), img("homography/graf/2.png"));
    // Stride 8: of stride 16's 320 queries the second check rescues none.
    let with = |retry_contexts| Matcher::<f32>::embedded(MatchOptions { mutual: true, retry_contexts, ..Default::default() }).unwrap().match_grid(&s, &t, 8).unwrap();
    let (one, two) = (with(0), with(2));
    let kept = |r: &sam_runtime::pipeline::Matches| r.matches.iter().filter(|m| m.mutual == Some(true)).count();
    for (a, b) in one.matches.iter().zip(&two.matches) {
        if a.mutual == Some(true) {
            assert_eq!(a, b);
        }
    }
    eprintln!("kept {} of {} with one check, {} with two", kept(&one), one.matches.len(), kept(&two));
    assert!(kept(&two) > kept(&one), "{} with two checks against {} with one", kept(&two), kept(&one));
}

/// The matcher keeps a pair's encodings between its passes (the prewarp re-encodes only
/// the image it warps): a matcher that matched another pair before gives the same matches
/// as a fresh one.
#[test]
fn a_matcher_reused_on_another_pair_matches_as_a_fresh_one() {
    use sam_runtime::pipeline::{MatchOptions, Matcher};
    let img = |f: &str| load_image(common::data_dir().join(f)).unwrap();
    let opts = || MatchOptions { mutual: true, ..Default::default() };
    let mut used = Matcher::<f32>::embedded(opts()).unwrap();
    used.match_grid(&img("homography/graf/1.png"), &img("homography/graf/2.png"), 16).unwrap();
    let (s, t) = (img("homography/boat/1.png"), img("homography/boat/2.png"));
    let again = used.match_grid(&s, &t, 16).unwrap();
    assert_eq!(again, Matcher::<f32>::embedded(opts()).unwrap().match_grid(&s, &t, 16).unwrap());
    assert!(again.matches.iter().filter(|m| m.mutual == Some(true)).count() * 2 > again.matches.len());
}
