//! Training: one optimiser step lowers the loss on a fixed pair, every trained parameter
//! receives a gradient (the step fails otherwise), and a resumed run gives the same next
//! loss as one that never stopped. Photographs are procedural here: tests never train on
//! evaluation data.

mod common;

use image::{Rgb, RgbImage};
use sam_runtime::reference::BnUpdates;
use sam_runtime::train::synth::{self, Photos};
use sam_runtime::train::{Config, Phase, Trainer};
use sam_runtime::weights::SplitMix;

/// A textured procedural "photograph": sums of random sinusoids plus noise.
fn photos() -> Photos {
    let mut rng = SplitMix::new(4);
    let waves: Vec<(f64, f64, f64, f64)> =
        (0..12).map(|_| (rng.uniform() * 0.3, rng.uniform() * 0.3, rng.uniform() * 6.0, 20.0 + rng.uniform() * 30.0)).collect();
    let img = RgbImage::from_fn(400, 300, |x, y| {
        let v: f64 = waves.iter().map(|&(a, b, p, amp)| amp * ((a * x as f64 + b * y as f64) + p).sin()).sum();
        let n = ((x * 7919 + y * 104_729) % 31) as f64;
        let g = (128.0 + v + n).clamp(0.0, 255.0) as u8;
        Rgb([g, g.wrapping_add(20), 255 - g])
    });
    Photos { images: vec![img] }
}

fn config(phase: Phase) -> Config {
    let mut c = Config::new(phase);
    c.width = 64;
    c.height = 48;
    c.queries = 64;
    c.warmup = 2;
    c
}

#[test]
fn one_step_lowers_the_loss_on_a_fixed_pair() {
    let spec = common::tiny_spec(64);
    let photos = photos();
    for phase in [Phase::Refine, Phase::Match] {
        let mut cfg = config(phase);
        cfg.lr = 1e-3;
        cfg.warmup = 1;
        let mut tr = Trainer::new(&spec, cfg, None).unwrap();
        let pair = tr.pair(&photos, 0);
        let before = tr.step_on(&pair).unwrap();
        let after = tr.loss(&pair, &BnUpdates::default()).unwrap().to_scalar::<f32>().unwrap();
        assert!(after < before, "{phase:?}: loss {before} -> {after}");
    }
}

#[test]
fn query_batches_share_the_encodings_and_average_the_loss() {
    // Two batches of a pair's queries give the query-weighted mean of each batch's loss
    // computed on its own.
    let spec = common::tiny_spec(64);
    let photos = photos();
    let mut cfg = config(Phase::Match);
    cfg.query_batches = 2;
    let two = Trainer::new(&spec, cfg.clone(), None).unwrap();
    let pair = two.pair(&photos, 0);
    assert!(pair.queries.len() > cfg.queries, "{} queries", pair.queries.len());
    let both = two.loss(&pair, &BnUpdates::default()).unwrap().to_scalar::<f32>().unwrap();
    cfg.query_batches = 1;
    let one = Trainer::new(&spec, cfg.clone(), None).unwrap();
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (q, t) in pair.queries.chunks(cfg.queries).zip(pair.truth.chunks(cfg.queries)) {
        let part = synth::Pair { queries: q.to_vec(), truth: t.to_vec(), ..pair.clone() };
        sum += one.loss(&part, &BnUpdates::default()).unwrap().to_scalar::<f32>().unwrap() as f64 * q.len() as f64;
        n += q.len();
    }
    let mean = (sum / n as f64) as f32;
    assert!((both - mean).abs() <= 2e-6 * mean.abs(), "{both} against {mean}");
}

#[test]
fn resuming_gives_the_same_next_loss() {
    let spec = common::tiny_spec(64);
    let photos = photos();
    let dir = std::env::temp_dir().join(format!("sam-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let ckpt = dir.join("match.ckpt.safetensors");
    let mut a = Trainer::new(&spec, config(Phase::Match), None).unwrap();
    for _ in 0..3 {
        a.train_step(&photos).unwrap();
    }
    a.save_checkpoint(&ckpt).unwrap();
    let next_a = a.train_step(&photos).unwrap();
    let mut b = Trainer::resume(&spec, config(Phase::Match), &ckpt).unwrap();
    assert_eq!(b.step, 3);
    let next_b = b.train_step(&photos).unwrap();
    assert_eq!(next_a, next_b);
    // The weights after that step agree too.
    assert_eq!(a.weights().unwrap(), b.weights().unwrap());
    // A checkpoint of the other phase is refused.
    assert!(Trainer::resume(&spec, config(Phase::Refine), &ckpt).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn learning_rate_warms_up_decays_and_restarts() {
    let mut c = Config::new(Phase::Match);
    c.lr = 3e-4;
    c.lr_floor = 3e-5;
    c.warmup = 10;
    c.decay = 100;
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-12 * b.abs().max(1e-30);
    assert!(close(c.lr_at(0), 3e-5), "first warm-up step is lr / warmup");
    assert!(close(c.lr_at(10), 3e-4), "peak after warm-up");
    // Halfway through the decay the rate is the geometric mean of peak and floor.
    assert!(close(c.lr_at(60), (3e-4f64 * 3e-5).sqrt()));
    assert!(close(c.lr_at(110), 3e-5) && close(c.lr_at(5_000), 3e-5), "floor after the decay");
    c.restart = 1_000;
    assert!(close(c.lr_at(999), 3e-5), "before the restart: still the first schedule's floor");
    assert!(close(c.lr_at(1_000), 3e-5) && close(c.lr_at(1_010), 3e-4), "warm-up again from the restart");
    assert!(close(c.lr_at(1_060), (3e-4f64 * 3e-5).sqrt()));
}

#[test]
fn wider_warps_still_give_valid_pairs() {
    use sam_runtime::train::synth::{make_pair, Warp};
    let spec = common::tiny_spec(64);
    let photos = photos();
    for (strength, shift) in [(0.5, 0.0), (1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (1.0, 0.25), (1.0, 0.5), (2.0, 0.5)] {
        for seed in 0..20 {
            let p = make_pair(&spec, &photos, 64, 48, 64, Warp { strength, shift, ..Warp::default() }, seed);
            assert!(p.queries.len() >= 16 && p.queries.len() == p.truth.len());
            for (q, t) in p.queries.iter().zip(&p.truth) {
                assert!(q[0] < 64 && q[1] < 48, "query {q:?} outside the source");
                assert!(t.iter().all(|v| v.is_finite()) && t[0] >= 0.0 && t[1] >= 0.0 && t[0] <= 63.0 && t[1] <= 47.0, "truth {t:?}");
            }
        }
    }
}

/// The shift moves the target's content: the mean displacement of a pair's queries (truth
/// minus query) spreads over a good part of the crop, where without it it stays near zero.
#[test]
fn shifted_targets_move_the_content() {
    use sam_runtime::train::synth::{make_pair, Warp};
    let spec = common::tiny_spec(64);
    let photos = photos();
    let spread = |shift: f64| {
        let mut worst: f64 = 0.0;
        for seed in 0..40 {
            let p = make_pair(&spec, &photos, 64, 48, 64, Warp { shift, ..Warp::default() }, seed);
            let n = p.queries.len() as f64;
            let dx = p.queries.iter().zip(&p.truth).map(|(q, t)| t[0] as f64 - q[0] as f64).sum::<f64>() / n;
            worst = worst.max(dx.abs() / 64.0);
        }
        worst
    };
    let (still, moved) = (spread(0.0), spread(0.5));
    assert!(still < 0.12 && moved > 0.25, "largest mean horizontal displacement over 40 pairs: {still:.3} of the crop unshifted, {moved:.3} shifted");
}

/// An identity pair is the source crop matched with itself (same pixels, every query its
/// own truth); a fraction of them leaves the other pairs warped, and none draws no extra
/// numbers (old runs resume on the same pairs).
#[test]
fn identity_pairs_are_the_source_matched_with_itself() {
    use sam_runtime::train::synth::{make_pair, Warp};
    let spec = common::tiny_spec(64);
    let photos = photos();
    let w = |identity| Warp { identity, ..Warp::default() };
    let mut same = 0;
    for seed in 0..40 {
        let p = make_pair(&spec, &photos, 64, 48, 64, w(1.0), seed);
        assert!(p.source == p.target && p.queries.len() == 64);
        assert!(p.queries.iter().zip(&p.truth).all(|(q, t)| q[0] < 64 && q[1] < 48 && t[0] == q[0] as f32 && t[1] == q[1] as f32));
        let plain = make_pair(&spec, &photos, 64, 48, 64, Warp::default(), seed);
        assert!(plain.source != plain.target);
        let (a, b) = (make_pair(&spec, &photos, 64, 48, 64, w(0.0), seed), plain);
        assert!(a.source == b.source && a.target == b.target && a.queries == b.queries && a.truth == b.truth);
        let mixed = make_pair(&spec, &photos, 64, 48, 64, w(0.25), seed);
        same += usize::from(mixed.source == mixed.target);
    }
    assert!((3..=20).contains(&same), "{same} of 40 pairs at 0.25 are identity pairs");
}

/// Border queries: at 1 every query of a pair, warped or identity, lies within the ring of
/// the edge; at 0.5 the ring holds more than half the queries (a uniform draw puts 27%
/// there). That 0 draws as before is `synth`'s own test.
#[test]
fn border_queries_lie_near_the_edge() {
    use sam_runtime::train::synth::{make_pair, Warp, BORDER_RING};
    let spec = common::tiny_spec(64);
    let photos = photos();
    let (w, h) = (128, 96);
    let in_ring = |q: &[usize; 2]| q[0].min(q[1]).min(w - 1 - q[0]).min(h - 1 - q[1]) < BORDER_RING;
    let (mut ring, mut all) = (0, 0);
    for seed in 0..20 {
        for identity in [0.0, 1.0] {
            let p = make_pair(&spec, &photos, w, h, 64, Warp { identity, border: 1.0, ..Warp::default() }, seed);
            assert!(!p.queries.is_empty() && p.queries.iter().all(in_ring), "seed {seed}: a query off the ring");
        }
        let p = make_pair(&spec, &photos, w, h, 64, Warp { identity: 1.0, border: 0.5, ..Warp::default() }, seed);
        ring += p.queries.iter().filter(|q| in_ring(q)).count();
        all += p.queries.len();
    }
    let f = ring as f64 / all as f64;
    assert!((0.5..0.8).contains(&f), "{ring} of {all} queries in the ring at 0.5");
}

/// Local repeats: at 1 an identity pair's source is the one drawn without them but for a
/// rectangle of nearby content copied in (at most 32 pixels a side, 6 to 24 pixels away),
/// the target the same image, and half the queries lie on the repeat.
#[test]
fn repeats_copy_nearby_content_into_identity_pairs() {
    use sam_runtime::train::synth::{make_pair, Warp};
    let spec = common::tiny_spec(64);
    let photos = photos();
    let (w, h) = (320, 240);
    let (mut near, mut all, mut changed) = (0, 0, 0);
    for seed in 0..20 {
        let plain = make_pair(&spec, &photos, w, h, 64, Warp { identity: 1.0, ..Warp::default() }, seed);
        let p = make_pair(&spec, &photos, w, h, 64, Warp { identity: 1.0, repeat: 1.0, ..Warp::default() }, seed);
        assert_eq!(p.target, p.source);
        assert!(p.queries.iter().zip(&p.truth).all(|(q, t)| [q[0] as f32, q[1] as f32] == *t));
        let at = |img: &[f32], x: usize, y: usize| (0..p.channels).map(|c| img[c * w * h + y * w + x]).collect::<Vec<f32>>();
        let diff: Vec<[usize; 2]> = (0..h).flat_map(|y| (0..w).map(move |x| [x, y])).filter(|&[x, y]| at(&p.source, x, y) != at(&plain.source, x, y)).collect();
        if diff.is_empty() {
            continue; // a copy of flat content changes nothing
        }
        changed += 1;
        let (x0, x1) = (diff.iter().map(|d| d[0]).min().unwrap(), diff.iter().map(|d| d[0]).max().unwrap());
        let (y0, y1) = (diff.iter().map(|d| d[1]).min().unwrap(), diff.iter().map(|d| d[1]).max().unwrap());
        assert!(x1 - x0 < 32 && y1 - y0 < 32, "seed {seed}: changes span {x0}..={x1} x {y0}..={y1}");
        // Some offset of 6-24 pixels (5-25 once rounded to whole pixels) explains every
        // changed pixel as a copy.
        let copy = (-25isize..=25).flat_map(|dy| (-25isize..=25).map(move |dx| (dx, dy))).find(|&(dx, dy)| {
            (25..=625).contains(&(dx * dx + dy * dy))
                && diff.iter().all(|&[x, y]| {
                    let (sx, sy) = (x as isize - dx, y as isize - dy);
                    sx >= 0 && sy >= 0 && (sx as usize) < w && (sy as usize) < h && at(&p.source, x, y) == at(&plain.source, sx as usize, sy as usize)
                })
        });
        let (dx, dy) = copy.unwrap_or_else(|| panic!("seed {seed}: the changes are no copy of nearby content"));
        // The twin holds the changes and is at most 32 a side: it lies in these bounds.
        let (bx, by) = ((x1 as isize - 31, x0 as isize + 31), (y1 as isize - 31, y0 as isize + 31));
        let on = |q: &[usize; 2], ox: isize, oy: isize| {
            let (x, y) = (q[0] as isize - ox, q[1] as isize - oy);
            (bx.0..=bx.1).contains(&x) && (by.0..=by.1).contains(&y)
        };
        near += p.queries.iter().filter(|q| on(q, 0, 0) || on(q, dx, dy)).count();
        all += p.queries.len();
    }
    assert!(changed >= 15, "only {changed} of 20 pairs changed");
    // Half the queries on the repeat; a uniform draw puts at most a tenth in these bounds.
    let f = near as f64 / all as f64;
    assert!(f > 0.4, "{near} of {all} queries near the repeat");
}

/// Clustered queries: at 1 an identity pair's queries (all valid, so no group is broken)
/// come in groups of five within 12 pixels of the group's first on each axis; uniform
/// queries do not (the same check fails on them).
#[test]
fn clustered_queries_come_in_groups_of_five() {
    use sam_runtime::train::synth::{make_pair, Warp, CLUSTER, CLUSTER_REACH};
    let spec = common::tiny_spec(64);
    let photos = photos();
    let grouped = |qs: &[[usize; 2]]| {
        qs.chunks(CLUSTER).all(|g| g.iter().all(|q| q[0].abs_diff(g[0][0]) <= CLUSTER_REACH && q[1].abs_diff(g[0][1]) <= CLUSTER_REACH))
    };
    let (mut spread, mut uniform_grouped) = (0, 0);
    for seed in 0..10 {
        let p = make_pair(&spec, &photos, 160, 120, 64, Warp { identity: 1.0, cluster: 1.0, ..Warp::default() }, seed);
        assert_eq!(p.queries.len(), 64);
        assert!(grouped(&p.queries), "seed {seed}: {:?}", p.queries);
        spread += p.queries.chunks(CLUSTER).filter(|g| g.iter().any(|q| q != &g[0])).count();
        let u = make_pair(&spec, &photos, 160, 120, 64, Warp { identity: 1.0, ..Warp::default() }, seed);
        uniform_grouped += grouped(&u.queries) as usize;
    }
    assert!(spread > 100, "only {spread} of 130 groups spread out");
    assert_eq!(uniform_grouped, 0, "uniform queries passed as clustered");
}

/// The loss's fused cross-entropy against candle's differentiable composite (log_softmax,
/// gather, mean): value and gradient; a target outside the classes is an error.
#[test]
fn cross_entropy_matches_candles_composite() {
    use candle_core::{Device, Tensor, Var, D};
    let dev = Device::Cpu;
    let mut v = Tensor::randn(0f32, 5.0, (6, 37), &dev).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[3] = -1e9; // a masked score
    let x = Var::from_tensor(&Tensor::from_vec(v, (6, 37), &dev).unwrap()).unwrap();
    let target = [0u32, 36, 5, 5, 17, 3];
    let ours = sam_runtime::train::cross_entropy(x.as_tensor(), &target).unwrap();
    let idx = Tensor::from_slice(&target, (6, 1), &dev).unwrap();
    let theirs = candle_nn::ops::log_softmax(x.as_tensor(), D::Minus1).unwrap().gather(&idx, 1).unwrap().mean_all().unwrap().neg().unwrap();
    let (a, b) = (ours.to_scalar::<f32>().unwrap(), theirs.to_scalar::<f32>().unwrap());
    assert!((a - b).abs() < 1e-5 * b.abs().max(1.0), "{a} vs {b}");
    let (go, gt) = (ours.backward().unwrap(), theirs.backward().unwrap());
    let err = (go.get(&x).unwrap() - gt.get(&x).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(err < 1e-6, "gradient off by {err}");
    assert!(sam_runtime::train::cross_entropy(x.as_tensor(), &[0, 1, 2, 3, 4, 37]).is_err());
}
