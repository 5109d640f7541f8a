//! The matcher: two images and query points in, correspondences out, in the original
//! images' pixel coordinates (x = column, y = row).
//!
//! CNN features and the target-only projections are computed once per pair; queries run
//! in batches of L, in a shuffled (deterministic) order as in the paper's training, and
//! come back in the caller's order.

use image::DynamicImage;
#[cfg(feature = "geometry")]
use std::rc::Rc;
use sam_spec::Spec;

use super::preprocess::{prepare, prepare_refinement, ImageError, Prepared};
use crate::engine::{BatchMatches, Candidate, EncodedImage, Engine, EngineError, EngineOptions, Workspace};
use crate::kernels::Elem;
use crate::weights::{SplitMix, Weights, WeightsError};

#[derive(Debug, thiserror::Error)]
pub enum MatchError {
    #[error(transparent)]
    Image(#[from] ImageError),
    #[error(transparent)]
    Engine(#[from] EngineError),
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("query {index} at ({x}, {y}) is outside the {width}x{height} source image")]
    QueryOutside { index: usize, x: f32, y: f32, width: u32, height: u32 },
    #[error("this build has no default model: pass weights (sam match --weights FILE), or train one (sam train)")]
    NoDefaultModel,
    #[error("grid stride must be at least 1")]
    Stride,
    #[error("the correspondence maps of {queries} queries x {cells} target cells ({bytes} bytes), averaged over batch contexts, do not fit in memory: fewer queries, smaller images, or one context")]
    MapsTooLarge { queries: usize, cells: usize, bytes: usize },
}

/// One correspondence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// The query, source pixels.
    pub source: [f32; 2],
    /// The refined match, target pixels.
    pub target: [f32; 2],
    /// The coarse (1/4 cell centre) match, target pixels.
    pub coarse: [f32; 2],
    /// The correspondence map's value at the coarse match.
    pub score: f32,
    /// With the mutual check: whether matching the target point back lands within the
    /// tolerance of the query. With several refinement candidates, the match is the best
    /// (by logit) of those that do; when none does, the best of all, or with
    /// [`MatchOptions::neighbour_support`] the one most mutual neighbours agree with.
    /// Without the check, the best by logit, or with the support the one most neighbours
    /// agree with.
    pub mutual: Option<bool>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Matches {
    pub matches: Vec<Match>,
    pub source_size: [u32; 2],
    pub target_size: [u32; 2],
}

#[derive(Debug, Clone)]
pub struct MatchOptions {
    pub engine: EngineOptions,
    /// Mutual nearest-neighbour check (match each target point back to the source; every
    /// candidate's, with `refinement.candidates` > 1).
    pub mutual: bool,
    /// Tolerance of the mutual check, source pixels (the paper: 5).
    pub mutual_px: f32,
    /// Seed of the query shuffle.
    pub shuffle_seed: u64,
    /// A batch of fewer queries than this is filled up to L with context queries at
    /// random source pixels, whose matches are dropped: queries attend to each other, and
    /// the matcher, trained on batches of L, matches a handful of queries alone far worse.
    /// sam-tiny on 40 synthetic pairs of unseen photographs (`examples/synth_probe`, refined
    /// MA@5, alone / filled): 16 queries 0.152 / 0.323, 32: 0.260 / 0.332, 64: 0.383 /
    /// 0.342, 128: 0.479 / 0.384 (random context hurts once enough real queries are
    /// there); 256: 0.515. 0 never fills.
    pub fill_below: usize,
    /// Batch contexts each query's correspondence map is averaged over (None: the spec's
    /// `head.contexts`; 0 or 1: the paper's single shuffle). Each costs one more run of the
    /// latent stack over every query. With 4 (and `refinement.rank_scale` 1.5,
    /// `refinement.edge_snap` 2) sam-tiny keeps every match of graf and boat matched with
    /// themselves (`models/README.md`, session 34), but fits homographies worse (session
    /// 35's 12-pair AUC@10 0.275 against the default's 0.287).
    pub contexts: Option<usize>,
    /// With the mutual check: in every pass, the queries it rejects are checked again with
    /// each map the mean over this many batch contexts (default 2; 0: never). First a
    /// rejected query's kept match is matched back alone: where that lands within
    /// `mutual_px`, the match stays as it was, now mutual. Only a query that still fails is
    /// matched again, forward and back, and takes its new candidates if that makes it
    /// mutual. The retried queries fill whole batches, topped up to L with random queries
    /// of the same pass as context. The prewarp's passes compete, and fit their
    /// homographies, on their first checks alone: the second check's rescues must not
    /// choose the pass (session 36 retried the first pass only, whose rescues then won over
    /// better warped passes; session 37 retried after the choice, on the pair unwarped,
    /// which re-matched MegaDepth's queries without the prewarp;
    /// `docs/measurements/amd-zen3-2026-12-24-s37-rules.md`). On a pair matched with itself
    /// a back-match is a coin flip that its batch decides for a query on a line or at an
    /// edge, and the averaged check removes it: with 2 (and `refinement.rank_scale` 1.5,
    /// `refinement.edge_snap` 2) sam-tiny keeps every match of graf and boat matched with
    /// themselves, but fits homographies worse (session 38: the set's 12-pair AUC@10 0.281
    /// against 0.287 over three shuffle seeds, rule 2 of the rules file above). Under the
    /// prewarp the second check runs once its passes are chosen, on the winner and the
    /// passes it keeps matches of (session 38: the same matches as checking every pass
    /// twice): `sam match --mnn` on graf 1 -> 2 in 13.15 and 13.63 s
    /// against one check's 11.19 and 7.04 s, on the MegaDepth pair (the prewarp weak,
    /// eleven passes) in 23.04 s against 20.06 s (53.24 s with every pass checked twice).
    /// The default since session 40 (candidate B1: two contexts at 1 px, sam-tiny's
    /// `refinement.edge_snap = 2` and `back_rank_scale = 1.5`, the forward ranking left
    /// alone): graf and boat with themselves keep every match, and over twelve shuffle
    /// seeds the homography set's 12-pair AUC@10 is 0.2784 against the old default's 0.2819
    /// (within two standard errors), its MA@5 0.2961 against 0.2888
    /// (`docs/measurements/amd-zen5-2026-12-25-s40-rules.md`).
    pub retry_contexts: usize,
    /// The second check's tolerance, source pixels (None: `mutual_px`; default 1). On a pair matched
    /// with itself its rescues land on their queries; on real pairs most of those within
    /// 5 px are wrong (session 38, `sam match --mnn --retry 2` with c1's spec lines:
    /// homogr-adam rescues 27, 5 of them within 5 px of the truth, homogr-city 91 and 30),
    /// and with 1 px few are left (1 and 0, 14 and 4), graf and boat with themselves still
    /// keeping 1280 / 1280.
    pub retry_px: Option<f32>,
    /// With several refinement candidates: a query takes the candidate most of its
    /// neighbours agree with (see [`neighbour_support`]). With the mutual check, only the
    /// queries none of whose candidates matches back, by their mutual neighbours' votes;
    /// they stay marked not mutual, so what the mutual matches feed (homography, pose)
    /// does not change. Without it, every query, by every neighbour's best-ranked match.
    pub neighbour_support: bool,
    /// With the mutual check: match again with one image warped into the other's frame by
    /// the homography (RANSAC, 3 px) of the first pass's mutual matches, in both
    /// directions (the target into the source's frame, the source into the target's), and
    /// keep whichever of the three passes has the most mutual matches; where the best has
    /// fewer inliers of the same homography fit than 5% of the queries, also the same from
    /// the pair matched at half and at twice the scale (the target's central half zoomed,
    /// or the target shrunk), that rescue ranking the passes by their inliers and ending
    /// with one more prewarp from its winner. Not the paper's: the matcher, trained on
    /// near-centred warps, matches a pair far better once it is roughly aligned (a guided
    /// second pass, as coarse-to-fine matchers re-match after a global fit); the homography
    /// is only a prior, so a non-planar scene still gains where it is roughly planar. Three passes'
    /// cost, up to eleven where the prewarp is weak (a homography needs 16 inliers). Needs
    /// the `geometry` feature.
    #[cfg(feature = "geometry")]
    pub prewarp: bool,
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions {
            engine: EngineOptions::default(),
            mutual: false,
            mutual_px: 5.0,
            shuffle_seed: 0,
            fill_below: 48,
            contexts: None,
            retry_contexts: 2,
            retry_px: Some(1.0),
            neighbour_support: true,
            #[cfg(feature = "geometry")]
            prewarp: true,
        }
    }
}

/// The default model compiled into this build, if any (`models/`, see issue 6).
pub fn default_model() -> Option<(Spec, &'static [u8])> {
    let (name, bytes) = crate::engine::compiled::DEFAULT_MODEL?;
    Some((Spec::shipped(name).ok()?, bytes))
}

/// A matcher on an engine storing `E` (`f32`, or `f16` for the half variant).
pub struct Matcher<E: Elem = f32> {
    engine: Engine<E>,
    opts: MatchOptions,
    ws: Workspace<E>,
    /// The pair's source, its target, and a warped image (see [`Pass`]).
    enc: [EncodedImage<E>; 3],
    /// The slots this pass matches from and to.
    slots: [usize; 2],
    out: BatchMatches,
    /// The mean correspondence maps of a pass's queries, then one batch's maps (with
    /// several contexts).
    maps: Vec<f32>,
}

/// Which images of a pass are the pair's own, already encoded by its first pass: the
/// prewarp's passes warp one image and keep the other, which is then not encoded again.
#[derive(Clone, Copy, PartialEq)]
#[cfg_attr(not(feature = "geometry"), allow(dead_code))] // the warped passes: the prewarp's
enum Pass {
    First,
    WarpedTarget,
    WarpedSource,
}

/// Matching points, whatever the storage type: what the evaluator runs.
pub trait PointMatcher {
    /// [`Matcher::match_points`].
    fn match_points(&mut self, source: &DynamicImage, target: &DynamicImage, queries: &[[f32; 2]]) -> Result<Matches, MatchError>;
}

impl<E: Elem> PointMatcher for Matcher<E> {
    fn match_points(&mut self, source: &DynamicImage, target: &DynamicImage, queries: &[[f32; 2]]) -> Result<Matches, MatchError> {
        Matcher::match_points(self, source, target, queries)
    }
}

impl<E: Elem> Matcher<E> {
    pub fn new(spec: &Spec, weights: &Weights, opts: MatchOptions) -> Result<Matcher<E>, MatchError> {
        let engine = Engine::new(spec, weights, &opts.engine)?;
        let ws = engine.workspace();
        Ok(Matcher { engine, opts, ws, enc: Default::default(), slots: [0, 1], out: BatchMatches::default(), maps: Vec::new() })
    }

    /// From safetensors bytes (a file's contents or `include_bytes!`).
    pub fn from_bytes(spec: &Spec, bytes: &[u8], opts: MatchOptions) -> Result<Matcher<E>, MatchError> {
        Matcher::new(spec, &Weights::from_bytes(spec, bytes)?, opts)
    }

    /// The shipped default model compiled into the binary.
    pub fn embedded(opts: MatchOptions) -> Result<Matcher<E>, MatchError> {
        let (spec, bytes) = default_model().ok_or(MatchError::NoDefaultModel)?;
        Matcher::from_bytes(&spec, bytes, opts)
    }

    pub fn engine(&self) -> &Engine<E> {
        &self.engine
    }

    pub fn spec(&self) -> &Spec {
        self.engine.spec()
    }

    /// The stride grid `(stride·c, stride·r)` of the network-resolution source image, in
    /// source pixels.
    pub fn grid(&self, source: &DynamicImage, stride: usize) -> Result<Vec<[f32; 2]>, MatchError> {
        if stride == 0 {
            return Err(MatchError::Stride);
        }
        let size = self
            .spec()
            .input_size(source.width() as usize, source.height() as usize)
            .map_err(|e| ImageError::Size { path: "source".into(), source: e })?;
        let (sx, sy) = (source.width() as f32 / size.width as f32, source.height() as f32 / size.height as f32);
        let mut v = Vec::new();
        for r in (0..size.height).step_by(stride) {
            for c in (0..size.width).step_by(stride) {
                v.push([c as f32 * sx, r as f32 * sy]);
            }
        }
        Ok(v)
    }

    /// Matches on the semi-dense grid (see [`grid`](Self::grid)).
    pub fn match_grid(&mut self, source: &DynamicImage, target: &DynamicImage, stride: usize) -> Result<Matches, MatchError> {
        let q = self.grid(source, stride)?;
        self.match_points(source, target, &q)
    }

    /// Each query's correspondent in the target.
    pub fn match_points(&mut self, source: &DynamicImage, target: &DynamicImage, queries: &[[f32; 2]]) -> Result<Matches, MatchError> {
        #[cfg(feature = "geometry")]
        if self.opts.prewarp && self.opts.mutual {
            return self.prewarp_search(source, target, queries);
        }
        Ok(self.match_once(source, target, queries, Pass::First)?.0)
    }

    /// [`MatchOptions::prewarp`]: the prewarp from the first pass's homography; where that
    /// leaves fewer than [`PREWARP_WEAK`] inliers (or the first pass has no homography),
    /// also the pair matched under each of [`PREWARP_ZOOMS`] and prewarped from there (the
    /// matcher, trained on scale changes of 0.75-1.35, misses a pair at half or twice the
    /// scale). The first prewarp's passes compete on their mutual count, the first pass
    /// where none has more. The inliers, not the mutual count, say when to try the zooms: a
    /// changed refinement can give a wrong first pass just enough inliers for a homography.
    /// The rescue ranks every pass by its inliers and prewarps its winner once more (session
    /// 26's G4, the default with the max-norm window argmax since session 28): a matcher
    /// whose matches are more consistent both ways makes a wrong zoom's matches mutual
    /// too, and the mutual count then picked it (the MegaDepth pair, MA@5 0.891 by inliers
    /// against 0.174 by the mutual count, `models/README.md`).
    ///
    /// With [`MatchOptions::retry_contexts`], every pass runs its first check only; the
    /// second runs after the choice, on the winner and on the passes it keeps matches of
    /// ([`second_check`](Self::second_check)): the same matches as checking every pass
    /// twice, at the cost of one.
    #[cfg(feature = "geometry")]
    fn prewarp_search(&mut self, source: &DynamicImage, target: &DynamicImage, queries: &[[f32; 2]]) -> Result<Matches, MatchError> {
        let p = self.check_once(source, target, queries, Pass::First)?;
        let first = Rc::new(self.fitted(queries, p, None)?);
        let mut best = self.prewarped(source, target, queries, first, false)?;
        if !best.weak(queries.len()) {
            return Ok(self.second_check(queries, &best)?.0);
        }
        let (cs, ct) = ([source.width() as f64 / 2.0, source.height() as f64 / 2.0], [target.width() as f64 / 2.0, target.height() as f64 / 2.0]);
        for k in PREWARP_ZOOMS {
            // Source pixel p sees the target at ct + k (p - cs).
            let h = [k, 0.0, ct[0] - k * cs[0], 0.0, k, ct[1] - k * cs[1], 0.0, 0.0, 1.0];
            let Some(h_inv) = invert(&h) else { continue };
            let zoomed = Rc::new(self.warped_pass(source, target, queries, &best, &h, &h_inv, false)?);
            let m = self.prewarped(source, target, queries, zoomed, true)?;
            if m.beats(&best, true) {
                best = m;
            }
        }
        // The winner's own homography, once more: a zoom's is rougher than a prewarp's.
        let best = self.prewarped(source, target, queries, best, true)?;
        Ok(self.second_check(queries, &best)?.0)
    }

    /// A pass's matches under the first check; with [`MatchOptions::retry_contexts`], what
    /// its second check needs, for [`second_check`](Self::second_check).
    #[cfg(feature = "geometry")]
    fn fitted(&mut self, queries: &[[f32; 2]], p: Pending, merge: Option<(Merge, Rc<Fitted>)>) -> Result<Fitted, MatchError> {
        let own = self.finish(&p, false)?;
        let checked = match &merge {
            Some((mg, parent)) => mg.apply(queries, parent.checked(), own),
            None => own,
        };
        let mut f = Fitted::new(checked);
        if self.opts.retry_contexts > 0 {
            f.redo = Some(Box::new(Redo { pending: p, merge }));
        }
        Ok(f)
    }

    /// A prewarp pass's matches with the second check ([`MatchOptions::retry_contexts`]),
    /// as [`match_once`](Self::match_once) gives them: its own pass checked again (the
    /// warped image encoded again, later passes having taken its slot), merged with its
    /// parent's where it has no match of its own. The parent's second check runs only where
    /// one of those was rejected: a kept match is the same under both checks.
    #[cfg(feature = "geometry")]
    fn second_check(&mut self, queries: &[[f32; 2]], f: &Fitted) -> Result<Checked, MatchError> {
        let Some(r) = &f.redo else { return Ok(f.checked()) };
        let p = &r.pending;
        self.slots = p.slots;
        if let Some((side, img)) = &p.warped {
            let prep = if *side == 0 { &p.ps } else { &p.pt };
            self.encode(*side, img, prep)?;
        }
        let own = self.finish(p, true)?;
        let Some((mg, parent)) = &r.merge else { return Ok(own) };
        let covered = mg.covered(queries, &own.0);
        let base = if (0..queries.len()).any(|i| !covered[i] && !parent.kept[i]) {
            self.second_check(queries, parent)?
        } else {
            parent.checked()
        };
        Ok(mg.apply(queries, base, own))
    }

    /// The second pass of [`MatchOptions::prewarp`]: from the homography of a pass's
    /// mutual matches, the pair matched again twice, once with the target warped into the
    /// source's frame and once with the source warped into the target's; of the three,
    /// the one with the most mutual matches, or `by_inliers` homography inliers (the given
    /// pass where none has more).
    #[cfg(feature = "geometry")]
    fn prewarped(&mut self, source: &DynamicImage, target: &DynamicImage, queries: &[[f32; 2]], first: Rc<Fitted>, by_inliers: bool) -> Result<Rc<Fitted>, MatchError> {
        let Some((h, h_inv)) = first.h else { return Ok(first) };
        let a = Rc::new(self.warped_pass(source, target, queries, &first, &h, &h_inv, false)?);
        let b = Rc::new(self.warped_pass(source, target, queries, &first, &h, &h_inv, true)?);
        Ok([a, b].into_iter().fold(first, |best, m| if m.beats(&best, by_inliers) { m } else { best }))
    }

    /// One pass of [`prewarped`](Self::prewarped). In the source's frame: the target
    /// resampled through `h`, the queries as they are, the matches mapped by `h`. In the
    /// target's frame: the source resampled through `h_inv`, the queries moved by `h` (those
    /// it moves outside the target keep `first`'s match), the matches as they are, at the
    /// target's own resolution.
    #[cfg(feature = "geometry")]
    #[allow(clippy::too_many_arguments)]
    fn warped_pass(
        &mut self,
        source: &DynamicImage,
        target: &DynamicImage,
        queries: &[[f32; 2]],
        first: &Rc<Fitted>,
        h: &[f64; 9],
        h_inv: &[f64; 9],
        in_target: bool,
    ) -> Result<Fitted, MatchError> {
        use crate::geometry::apply;
        if !in_target {
            let warped = warp(target, h, source.width(), source.height());
            let p = self.check_once(source, &warped, queries, Pass::WarpedTarget)?;
            let p = self.keep_warped(p, 1, warped);
            return self.fitted(queries, p, Some((Merge::Target(*h), first.clone())));
        }
        let (tw, th) = (target.width(), target.height());
        let (mut moved, mut which) = (Vec::new(), Vec::new());
        for (i, &q) in queries.iter().enumerate() {
            if let Some([x, y]) = apply(h, f64x2(q)) {
                if x >= 0.0 && y >= 0.0 && x < tw as f64 && y < th as f64 {
                    moved.push([x as f32, y as f32]);
                    which.push(i);
                }
            }
        }
        let warped = warp(source, h_inv, tw, th);
        let p = self.check_once(&warped, target, &moved, Pass::WarpedSource)?;
        let p = self.keep_warped(p, 0, warped);
        let size = self.spec().input_size(tw as usize, th as usize).map_err(|e| ImageError::Size { path: "target".into(), source: e })?;
        let step = [tw as f32 / size.width as f32, th as f32 / size.height as f32];
        self.fitted(queries, p, Some((Merge::Source { which, step, size: [size.width, size.height] }, first.clone())))
    }

    /// With [`MatchOptions::retry_contexts`], a warped pass keeps its warped image (on
    /// `side`) for its second check after the prewarp's choice, when later passes will have
    /// taken the third slot.
    #[cfg(feature = "geometry")]
    fn keep_warped(&self, mut p: Pending, side: usize, img: DynamicImage) -> Pending {
        if self.opts.retry_contexts > 0 {
            p.warped = Some((side, img));
        }
        p
    }

    /// One pass: each query's correspondent in the target, and whether the first mutual
    /// check kept it (what the prewarp's passes compete on).
    fn match_once(&mut self, source: &DynamicImage, target: &DynamicImage, queries: &[[f32; 2]], pass: Pass) -> Result<Checked, MatchError> {
        let p = self.check_once(source, target, queries, pass)?;
        self.finish(&p, true)
    }

    /// Encodes `img` (prepared as `p`) into the slot of this pass's side (0 source, 1 target).
    fn encode(&mut self, side: usize, img: &DynamicImage, p: &Prepared) -> Result<(), MatchError> {
        let name = ["source", "target"][side];
        let r = prepare_refinement(self.engine.spec(), img, name)?;
        let enc = &mut self.enc[self.slots[side]];
        self.engine.encode_backbone(p, &mut self.ws, enc)?;
        self.engine.encode_refinement_from(r.as_ref(), &mut self.ws, enc)?;
        Ok(())
    }

    /// A pass up to its first mutual check: each query's candidates, and which one each
    /// keeps, the best by logit, or with the mutual check the best whose back-match lands
    /// within the tolerance (every candidate is matched back, so `refinement.candidates =
    /// k` costs k times the back pass).
    fn check_once(&mut self, source: &DynamicImage, target: &DynamicImage, queries: &[[f32; 2]], pass: Pass) -> Result<Pending, MatchError> {
        let spec = self.engine.spec().clone();
        let ps = prepare(&spec, source, "source")?;
        let pt = prepare(&spec, target, "target")?;
        let (sw, sh) = (source.width(), source.height());
        for (index, &[x, y]) in queries.iter().enumerate() {
            if !(x >= 0.0 && y >= 0.0 && x < sw as f32 && y < sh as f32) {
                return Err(MatchError::QueryOutside { index, x, y, width: sw, height: sh });
            }
        }
        // A warped image goes to the third slot; the pair's own stay encoded in theirs.
        self.slots = match pass {
            Pass::First => [0, 1],
            Pass::WarpedTarget => [0, 2],
            Pass::WarpedSource => [2, 1],
        };
        for (side, (img, p)) in [(source, &ps), (target, &pt)].into_iter().enumerate() {
            if pass == Pass::First || self.slots[side] == 2 {
                self.encode(side, img, p)?;
            }
        }
        let net: Vec<[usize; 2]> = queries.iter().map(|&q| to_network(q, &ps)).collect();
        let (per, fwd) = self.run(&net, false)?;
        let mut pick: Vec<(usize, Option<bool>)> = vec![(0, None); queries.len()];
        let mut back_q = Vec::new();
        if self.opts.mutual {
            back_q = back_queries(&fwd, &pt);
            let (bper, back) = self.run(&back_q, true)?;
            let tol = self.opts.mutual_px;
            for (i, (p, &q)) in pick.iter_mut().zip(queries).enumerate() {
                *p = match (0..per).find(|&j| lands_within(back[(i * per + j) * bper].refined, q, &ps, tol)) {
                    Some(j) => (j, Some(true)),
                    None => (0, Some(false)),
                };
            }
        }
        let sizes = [[sw, sh], [target.width(), target.height()]];
        Ok(Pending { queries: queries.to_vec(), net, back_q, ps, pt, per, fwd, pick, sizes, slots: self.slots, warped: None })
    }

    /// The rest of a pass from its first check: with `retry` (and
    /// [`MatchOptions::retry_contexts`]) the second check, then with the neighbour support
    /// the candidate its neighbours agree with where the checks left a query unverified.
    fn finish(&mut self, p: &Pending, retry: bool) -> Result<Checked, MatchError> {
        let kept = p.pick.iter().map(|k| k.1 == Some(true)).collect();
        // The candidates are copied only where the second check changes them.
        let (mut fwd, mut pick) = (std::borrow::Cow::Borrowed(&p.fwd[..]), p.pick.clone());
        if retry && self.opts.mutual && self.opts.retry_contexts > 0 {
            self.retry_rejected(&p.queries, &p.net, &p.back_q, &p.ps, &p.pt, p.per, fwd.to_mut(), &mut pick)?;
        }
        if self.opts.neighbour_support && p.per > 1 {
            neighbour_support(&p.net, &fwd, p.per, &mut pick);
        }
        let matches = p
            .queries
            .iter()
            .zip(&pick)
            .enumerate()
            .map(|(i, (&q, &(j, mutual)))| {
                let c = &fwd[i * p.per + j];
                Match { source: q, target: to_original(c.refined, &p.pt), coarse: to_original(c.coarse, &p.pt), score: c.score, mutual }
            })
            .collect();
        Ok((Matches { matches, source_size: p.sizes[0], target_size: p.sizes[1] }, kept))
    }

    /// The refinement logit's weight in the candidates' ranking: a back pass
    /// (`reverse`) has its own.
    fn rank(&self, reverse: bool) -> f64 {
        let r = &self.engine.spec().refinement;
        if reverse { r.back_rank_scale() } else { r.rank_scale() }
    }

    /// Runs queries (network pixels) in shuffled batches of L; `reverse` swaps the roles.
    /// Every query's refinement candidates, `per` each in turn, best first.
    fn run(&mut self, queries: &[[usize; 2]], reverse: bool) -> Result<(usize, Vec<Candidate>), MatchError> {
        let contexts = self.opts.contexts.unwrap_or(self.engine.spec().head.contexts);
        if contexts > 1 && !queries.is_empty() {
            return self.run_averaged(queries, reverse, contexts, None);
        }
        let l = self.engine.spec().latent.queries;
        let order = shuffled(queries.len(), self.opts.shuffle_seed);
        // Every batch's candidates (of its own queries, not the context filling it), in
        // the shuffled order, refined together at the end: one sweep over the target's
        // features instead of one a batch (the same bits, a third of the time).
        let mut all = BatchMatches::default();
        let mut gathered = Vec::with_capacity(queries.len());
        let mut batch = Vec::with_capacity(l);
        for chunk in order.chunks(l) {
            let [a, b] = self.enc.get_disjoint_mut(self.slots).expect("two slots");
            let (s, t) = if reverse { (&*b, a) } else { (&*a, b) };
            fill_batch(&mut batch, chunk, queries, &self.opts, l, s);
            self.engine.match_batch_unrefined(&mut self.ws, s, t, &batch, &mut self.out, None)?;
            all.extend_from(&self.out, chunk.len());
            gathered.extend_from_slice(&batch[..chunk.len()]);
        }
        if gathered.is_empty() {
            return Ok((1, Vec::new()));
        }
        let (per, rank) = (all.per_query, self.rank(reverse));
        let [a, b] = self.slots.map(|i| &self.enc[i]);
        let (s, t) = if reverse { (b, a) } else { (a, b) };
        self.engine.refine_batch_ranked(&mut self.ws, s, t, &gathered, &mut all, rank)?;
        let mut res = vec![Candidate::default(); queries.len() * per];
        for (k, &i) in order.iter().enumerate() {
            res[i * per..(i + 1) * per].copy_from_slice(&all.candidates[k * per..(k + 1) * per]);
        }
        Ok((per, res))
    }

    /// [`run`](Self::run) with each query's correspondence map the mean of its maps in
    /// `contexts` shuffles (`head.contexts`; shuffle k seeded `shuffle_seed + k ·
    /// 0x9E3779B9`, the first `run`'s own), its candidates the mean map's best cells. The
    /// mean maps of every query are kept (queries × target cells): an error, not an abort,
    /// where they do not fit in memory. With a `pool`, every batch is topped up to L with
    /// random members of it (seeded by the shuffle), not by [`fill_batch`]'s rule.
    fn run_averaged(&mut self, queries: &[[usize; 2]], reverse: bool, contexts: usize, pool: Option<&[[usize; 2]]>) -> Result<(usize, Vec<Candidate>), MatchError> {
        let l = self.engine.spec().latent.queries;
        // The target's slot: the source's with the roles swapped.
        let target = self.slots[usize::from(!reverse)];
        let t = self.enc[target].tokens_len();
        let n = queries.len();
        let need = n * t + l * t;
        self.maps.clear();
        self.maps.try_reserve_exact(need).map_err(|_| MatchError::MapsTooLarge { queries: n, cells: t, bytes: need * 4 })?;
        self.maps.resize(need, 0.0);
        let (mean, batch_maps) = self.maps.split_at_mut(n * t);
        let mut batch = Vec::with_capacity(l);
        for k in 0..contexts {
            let seed = self.opts.shuffle_seed.wrapping_add(0x9E37_79B9 * k as u64);
            let order = shuffled(n, seed);
            let mut r = SplitMix::new(seed ^ 0x5EED);
            for chunk in order.chunks(l) {
                let [a, b] = self.enc.get_disjoint_mut(self.slots).expect("two slots");
                let (s, tg) = if reverse { (&*b, a) } else { (&*a, b) };
                match pool {
                    Some(pool) => {
                        batch.clear();
                        batch.extend(chunk.iter().map(|&i| queries[i]));
                        while batch.len() < l && !pool.is_empty() {
                            batch.push(pool[(r.next_u64() % pool.len() as u64) as usize]);
                        }
                    }
                    None => fill_batch(&mut batch, chunk, queries, &self.opts, l, s),
                }
                let bm = &mut batch_maps[..batch.len() * t];
                self.engine.match_batch_unrefined(&mut self.ws, s, tg, &batch, &mut self.out, Some(&mut *bm))?;
                for (j, &i) in chunk.iter().enumerate() {
                    for (a, m) in mean[i * t..(i + 1) * t].iter_mut().zip(&bm[j * t..(j + 1) * t]) {
                        *a += m / contexts as f32;
                    }
                }
            }
        }
        let mut all = BatchMatches::default();
        self.engine.candidates_from_maps(&mut self.ws, &self.enc[target], mean, &mut all)?;
        let rank = self.rank(reverse);
        let [a, b] = self.slots.map(|i| &self.enc[i]);
        let (s, tg) = if reverse { (b, a) } else { (a, b) };
        self.engine.refine_batch_ranked(&mut self.ws, s, tg, queries, &mut all, rank)?;
        Ok((all.per_query, all.candidates))
    }

    /// [`MatchOptions::retry_contexts`]: the rejected queries (`pick` `(0, Some(false))`)
    /// checked again under averaged maps. `net` and `back_q` are the pass's forward and back
    /// queries (network pixels), the pools the retried batches are topped up from.
    #[allow(clippy::too_many_arguments)]
    fn retry_rejected(&mut self, queries: &[[f32; 2]], net: &[[usize; 2]], back_q: &[[usize; 2]], ps: &Prepared, pt: &Prepared, per: usize, fwd: &mut [Candidate], pick: &mut [(usize, Option<bool>)]) -> Result<(), MatchError> {
        let k = self.opts.retry_contexts;
        let tol = self.opts.retry_px.unwrap_or(self.opts.mutual_px);
        let lands = |b: [f32; 2], q: [f32; 2]| lands_within(b, q, ps, tol);
        let fails: Vec<usize> = (0..queries.len()).filter(|&i| pick[i].1 == Some(false)).collect();
        if fails.is_empty() {
            return Ok(());
        }
        // The kept match's back-match alone: no forward match moves.
        let bq: Vec<[usize; 2]> = fails.iter().map(|&i| back_q[i * per]).collect();
        let (bper, back) = self.run_averaged(&bq, true, k, Some(back_q))?;
        let mut still = Vec::new();
        for (f, &i) in fails.iter().enumerate() {
            if lands(back[f * bper].refined, queries[i]) {
                pick[i] = (0, Some(true));
            } else {
                still.push(i);
            }
        }
        if still.is_empty() {
            return Ok(());
        }
        // The rest matched again, forward and back.
        let sub: Vec<[usize; 2]> = still.iter().map(|&i| net[i]).collect();
        let (_, fwd2) = self.run_averaged(&sub, false, k, Some(net))?;
        let back2_q = back_queries(&fwd2, pt);
        let (bper2, back2) = self.run_averaged(&back2_q, true, k, Some(back_q))?;
        for (f, &i) in still.iter().enumerate() {
            if let Some(j) = (0..per).find(|&j| lands(back2[(f * per + j) * bper2].refined, queries[i])) {
                fwd[i * per..(i + 1) * per].copy_from_slice(&fwd2[f * per..(f + 1) * per]);
                pick[i] = (j, Some(true));
            }
        }
        Ok(())
    }
}

/// The back pass's queries: each candidate's refined match (target network pixels),
/// rounded to a pixel inside the target.
fn back_queries(fwd: &[Candidate], pt: &Prepared) -> Vec<[usize; 2]> {
    fwd.iter().map(|c| [(c.refined[0].round() as usize).min(pt.width - 1), (c.refined[1].round() as usize).min(pt.height - 1)]).collect()
}

/// The mutual test: whether back-match `b` (source network pixels) lands within `tol`
/// original pixels of query `q`.
fn lands_within(b: [f32; 2], q: [f32; 2], ps: &Prepared, tol: f32) -> bool {
    let b = to_original(b, ps);
    ((b[0] - q[0]).powi(2) + (b[1] - q[1]).powi(2)).sqrt() <= tol
}

/// `0..n` shuffled (Fisher-Yates) by `seed`: the order that batches the queries.
fn shuffled(n: usize, seed: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    let mut rng = SplitMix::new(seed);
    for i in (1..order.len()).rev() {
        order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
    }
    order
}

/// The batch of `chunk`'s queries, filled up to `l` with context queries at random
/// source pixels when it holds fewer than `fill_below` (see [`MatchOptions::fill_below`]).
fn fill_batch<E: Elem>(batch: &mut Vec<[usize; 2]>, chunk: &[usize], queries: &[[usize; 2]], opts: &MatchOptions, l: usize, source: &EncodedImage<E>) {
    batch.clear();
    batch.extend(chunk.iter().map(|&i| queries[i]));
    if batch.len() < opts.fill_below.min(l) {
        let mut r = SplitMix::new(opts.shuffle_seed ^ 0xC0_47E7);
        while batch.len() < l {
            batch.push([(r.next_u64() % source.width as u64) as usize, (r.next_u64() % source.height as u64) as usize]);
        }
    }
}

/// Neighbours within this many source network pixels vote (four token cells).
const SUPPORT_RADIUS: f32 = 16.0;
/// One token cell: the matches' own error.
const SUPPORT_SLACK: f32 = 4.0;

/// Each query that may move (with the mutual check, those with no mutual candidate,
/// `pick` `(0, Some(false))`; without it, every query, `(0, None)`) takes the candidate
/// that the most of its voting neighbours support, ties to the better-ranked, if at least
/// half of them do. Voters: the mutual queries, or without the check every query, with the
/// pick each had before this pass. A voter `n` at distance `d` from query `i` supports a
/// candidate within `d + 4` target network pixels of `n`'s match: where `i`'s match lies
/// if the pair's local scale is at most `1 + 4 / d`, under any rotation. Not the paper's:
/// it uses the smoothness of the pair's motion, as GMS (Bian et al., CVPR 2017) filters
/// matches by their neighbours' support. Neighbours are found through buckets of the
/// radius' size. The constants were chosen with the mutual check on synthetic pairs of
/// photographs never trained on (dense queries, `examples/synth_probe` with
/// `SYNTH_PER_PAIR=4800`): queries with no mutual candidate within 5 px of the truth, of
/// 36,719: 13,832 without, 14,735 with `2d + 4` and any support, 16,336 with `d + 4` and
/// half the neighbours (`d / 2 + 4`: 12,551, worse than none: it favours the neighbour's
/// own match); an affine fit to the neighbours: 15,929.
fn neighbour_support(net: &[[usize; 2]], fwd: &[Candidate], per: usize, pick: &mut [(usize, Option<bool>)]) {
    let r = SUPPORT_RADIUS;
    let key = |q: [usize; 2]| ((q[0] as f32 / r) as usize, (q[1] as f32 / r) as usize);
    let (bw, bh) = net.iter().map(|&q| key(q)).fold((1, 1), |(w, h), (x, y)| (w.max(x + 1), h.max(y + 1)));
    let mut buckets: Vec<Vec<usize>> = vec![Vec::new(); bw * bh];
    for (n, &q) in net.iter().enumerate() {
        if pick[n].1 != Some(false) {
            let (x, y) = key(q);
            buckets[y * bw + x].push(n);
        }
    }
    let dist = |a: [f32; 2], b: [f32; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    let fl = |q: [usize; 2]| [q[0] as f32, q[1] as f32];
    let mut moves = Vec::new();
    let mut support = vec![0u32; per];
    for (i, &q) in net.iter().enumerate() {
        if pick[i].1 == Some(true) {
            continue;
        }
        let (kx, ky) = key(q);
        support.fill(0);
        let mut voters = 0u32;
        for by in ky.saturating_sub(1)..(ky + 2).min(bh) {
            for bx in kx.saturating_sub(1)..(kx + 2).min(bw) {
                for &n in &buckets[by * bw + bx] {
                    let d = dist(fl(q), fl(net[n]));
                    if n == i || d > r {
                        continue;
                    }
                    voters += 1;
                    let m = fwd[n * per + pick[n].0].refined;
                    for (j, s) in support.iter_mut().enumerate() {
                        if dist(fwd[i * per + j].refined, m) <= d + SUPPORT_SLACK {
                            *s += 1;
                        }
                    }
                }
            }
        }
        // The first of the most supported: the best-ranked among ties.
        let best = (0..per).fold(0, |b, j| if support[j] > support[b] { j } else { b });
        if best != 0 && 2 * support[best] >= voters {
            moves.push((i, best));
        }
    }
    // After the pass: votes read the picks as they were.
    for (i, j) in moves {
        pick[i].0 = j;
    }
}

/// The inverse of a row-major 3×3 homography, `None` if singular.
pub fn invert(h: &[f64; 9]) -> Option<[f64; 9]> {
    let m = h;
    let det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6]);
    if det.abs() < 1e-15 {
        return None;
    }
    let inv = [
        m[4] * m[8] - m[5] * m[7],
        m[2] * m[7] - m[1] * m[8],
        m[1] * m[5] - m[2] * m[4],
        m[5] * m[6] - m[3] * m[8],
        m[0] * m[8] - m[2] * m[6],
        m[2] * m[3] - m[0] * m[5],
        m[3] * m[7] - m[4] * m[6],
        m[1] * m[6] - m[0] * m[7],
        m[0] * m[4] - m[1] * m[3],
    ];
    Some(inv.map(|v| v / det))
}

/// A pass's matches and which of them its first mutual check kept.
type Checked = (Matches, Vec<bool>);

/// A pass after its first mutual check ([`Matcher::check_once`]): what the rest of it
/// ([`Matcher::finish`]) needs, the second check included.
#[cfg_attr(not(feature = "geometry"), allow(dead_code))] // `slots`, `warped`: the prewarp's
struct Pending {
    queries: Vec<[f32; 2]>,
    /// The queries in network pixels.
    net: Vec<[usize; 2]>,
    /// The back pass's queries (empty without the mutual check).
    back_q: Vec<[usize; 2]>,
    ps: Prepared,
    pt: Prepared,
    per: usize,
    fwd: Vec<Candidate>,
    pick: Vec<(usize, Option<bool>)>,
    sizes: [[u32; 2]; 2],
    slots: [usize; 2],
    /// With [`MatchOptions::retry_contexts`], a warped pass's warped image and its side.
    warped: Option<(usize, DynamicImage)>,
}

/// How a warped pass's own matches replace its parent's ([`Matcher::warped_pass`]).
#[cfg(feature = "geometry")]
enum Merge {
    /// The target warped by `h`: every match mapped by `h`, where `h` maps it.
    Target([f64; 9]),
    /// The source warped into the target's frame: the queries `which` moved there (the
    /// rest keep the parent's), at the target's network `size` of pixel `step`.
    Source { which: Vec<usize>, step: [f32; 2], size: [usize; 2] },
}

#[cfg(feature = "geometry")]
impl Merge {
    /// `own`'s matches in the pair's frame, each with the pair's query it replaces and its
    /// index in `own`: the one test of which queries a warped pass covers.
    fn mapped(&self, queries: &[[f32; 2]], own: &Matches) -> Vec<(usize, usize, Match)> {
        use crate::geometry::apply;
        let to_f32 = |p: [f64; 2]| [p[0] as f32, p[1] as f32];
        match self {
            Merge::Target(h) => (own.matches.iter().enumerate())
                .filter_map(|(k, m)| {
                    let (t, c) = (apply(h, f64x2(m.target))?, apply(h, f64x2(m.coarse))?);
                    Some((k, k, Match { target: to_f32(t), coarse: to_f32(c), ..*m }))
                })
                .collect(),
            Merge::Source { which, step, size } => {
                // A moved query runs at its nearest network pixel: its match moves by the
                // rest (the warped source is in the target's frame, the local scale about one).
                let snap = |v: f32, s: f32, n: usize| (v / s).round().min((n - 1) as f32) * s;
                (own.matches.iter().zip(which).enumerate())
                    .map(|(k, (m, &i))| {
                        let [x, y] = m.source;
                        let d = [x - snap(x, step[0], size[0]), y - snap(y, step[1], size[1])];
                        (i, k, Match { source: queries[i], target: [m.target[0] + d[0], m.target[1] + d[1]], ..*m })
                    })
                    .collect()
            }
        }
    }

    /// Which of the pair's queries take a match from `own`.
    fn covered(&self, queries: &[[f32; 2]], own: &Matches) -> Vec<bool> {
        let mut c = vec![false; queries.len()];
        self.mapped(queries, own).into_iter().for_each(|(i, _, _)| c[i] = true);
        c
    }

    /// `parent`'s matches, each replaced by `own`'s where it has one.
    fn apply(&self, queries: &[[f32; 2]], (mut out, mut kept): Checked, (own, own_kept): Checked) -> Checked {
        for (i, k, m) in self.mapped(queries, &own) {
            (out.matches[i], kept[i]) = (m, own_kept[k]);
        }
        (out, kept)
    }
}

/// A pass's second check, deferred until the prewarp has chosen ([`Matcher::second_check`]).
#[cfg(feature = "geometry")]
struct Redo {
    pending: Pending,
    /// A warped pass's merge and the pass it came from.
    merge: Option<(Merge, Rc<Fitted>)>,
}

/// A pass of [`MatchOptions::prewarp`]: its mutual count (what the first prewarp ranks by),
/// and the homography (RANSAC, 3 px) of its mutual matches (those its first check kept):
/// the inlier count, and the homography with its inverse where it has at least
/// [`PREWARP_MIN_INLIERS`] inliers. The DLT's fit, without the evaluation's
/// Levenberg–Marquardt steps: the gate's thresholds were chosen with it (session 26).
#[cfg(feature = "geometry")]
struct Fitted {
    m: Matches,
    /// Whether the first mutual check kept each match (the second check's rescues left out).
    kept: Vec<bool>,
    mutual: usize,
    inliers: usize,
    h: Option<([f64; 9], [f64; 9])>,
    /// With [`MatchOptions::retry_contexts`]: the pass as it was before its second check.
    redo: Option<Box<Redo>>,
}

#[cfg(feature = "geometry")]
impl Fitted {
    /// Its matches and which the first check kept, copied.
    fn checked(&self) -> Checked {
        (self.m.clone(), self.kept.clone())
    }

    /// The pass's homography and counts from the matches its first check kept: with
    /// [`MatchOptions::retry_contexts`], the second check's rescues neither sway the
    /// passes' competition nor the homography (session 37).
    fn new((m, kept): Checked) -> Fitted {
        use crate::geometry::{find_homography, RansacOptions};
        let (s, t): (Vec<[f64; 2]>, Vec<[f64; 2]>) =
            m.matches.iter().zip(&kept).filter(|(_, &k)| k).map(|(m, _)| (f64x2(m.source), f64x2(m.target))).unzip();
        let mutual = s.len();
        let Some((h, mask)) = find_homography(&s, &t, &RansacOptions { lm_iters: 0, ..Default::default() }) else { return Fitted { m, kept, mutual, inliers: 0, h: None, redo: None } };
        let inliers = mask.iter().filter(|&&b| b).count();
        let h = if inliers >= PREWARP_MIN_INLIERS { invert(&h).map(|hi| (h, hi)) } else { None };
        Fitted { m, kept, mutual, inliers, h, redo: None }
    }

    /// Whether the prewarp tries [`PREWARP_ZOOMS`] after this pass: fewer inliers than
    /// max([`PREWARP_MIN_INLIERS`], one query in [`PREWARP_WEAK`]).
    fn weak(&self, queries: usize) -> bool {
        self.inliers < PREWARP_MIN_INLIERS.max(queries / PREWARP_WEAK)
    }

    /// Whether this pass ranks above `other`: more mutual matches, or `by_inliers` more
    /// homography inliers (ties keep `other`).
    fn beats(&self, other: &Fitted, by_inliers: bool) -> bool {
        if by_inliers { self.inliers > other.inliers } else { self.mutual > other.mutual }
    }
}

/// The scales [`MatchOptions::prewarp`] tries where the first pass's prewarp is weak: the
/// target's central half at twice the scale, and the target at half the scale.
#[cfg(feature = "geometry")]
const PREWARP_ZOOMS: [f64; 2] = [0.5, 2.0];

/// The fewest RANSAC inliers whose homography [`MatchOptions::prewarp`] warps by.
#[cfg(feature = "geometry")]
const PREWARP_MIN_INLIERS: usize = 16;

/// [`MatchOptions::prewarp`] tries [`PREWARP_ZOOMS`] where the first pass's prewarp has
/// fewer inliers than one query in this many (5%). The shipped model's best passes on
/// the homography set: 8-68% of the queries on the pairs it matches (homogr-LePoint1 to
/// boat), under 1% on those it fails; a refinement fine-tuned on identity pairs gave
/// evd-adam's wrong first pass 23 inliers, enough for a homography (session 26).
#[cfg(feature = "geometry")]
const PREWARP_WEAK: usize = 20;

/// `img` resampled (bilinear, black outside, as the training pairs) into a `width × height`
/// image whose pixel `p` shows `img` at `h(p)`.
#[cfg(feature = "geometry")]
fn warp(img: &DynamicImage, h: &[f64; 9], width: u32, height: u32) -> DynamicImage {
    let img = img.to_rgb8();
    let (tw, th) = (img.width() as f64, img.height() as f64);
    let mut out = image::RgbImage::new(width, height);
    for (x, y, px) in out.enumerate_pixels_mut() {
        let (xf, yf) = (x as f64, y as f64);
        let w = h[6] * xf + h[7] * yf + h[8];
        let (u, v) = ((h[0] * xf + h[1] * yf + h[2]) / w, (h[3] * xf + h[4] * yf + h[5]) / w);
        if !(u >= 0.0 && v >= 0.0 && u <= tw - 1.0 && v <= th - 1.0) {
            continue;
        }
        let (x0, y0) = (u.floor() as u32, v.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(img.width() - 1), (y0 + 1).min(img.height() - 1));
        let (fx, fy) = (u - x0 as f64, v - y0 as f64);
        let p = |xx, yy| img.get_pixel(xx, yy).0;
        let (a, b, c, d) = (p(x0, y0), p(x1, y0), p(x0, y1), p(x1, y1));
        for k in 0..3 {
            let top = a[k] as f64 * (1.0 - fx) + b[k] as f64 * fx;
            let bot = c[k] as f64 * (1.0 - fx) + d[k] as f64 * fx;
            px.0[k] = (top * (1.0 - fy) + bot * fy).round() as u8;
        }
    }
    DynamicImage::ImageRgb8(out)
}

#[cfg(feature = "geometry")]
fn f64x2(p: [f32; 2]) -> [f64; 2] {
    [p[0] as f64, p[1] as f64]
}

/// Original pixels → the network input's integer pixel (nearest, clamped).
fn to_network(q: [f32; 2], p: &Prepared) -> [usize; 2] {
    let x = (q[0] as f64 / p.scale_x).round().max(0.0) as usize;
    let y = (q[1] as f64 / p.scale_y).round().max(0.0) as usize;
    [x.min(p.width - 1), y.min(p.height - 1)]
}

/// Network pixels → original pixels (`x · scale`, the LoFTR convention).
fn to_original(q: [f32; 2], p: &Prepared) -> [f32; 2] {
    [(q[0] as f64 * p.scale_x) as f32, (q[1] as f64 * p.scale_y) as f32]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n` queries on a 40-wide grid, of which `right` (every `n / right`-th, spread over
    /// the rows) are mutual and on a homography (a shift), then `scattered` mutual and
    /// scattered, the rest not mutual.
    #[cfg(feature = "geometry")]
    fn pass(n: usize, right: usize, scattered: usize) -> Fitted {
        let on = |i: usize| i % (n / right) == 0 && i / (n / right) < right;
        let mut others = 0;
        let matches: Vec<Match> = (0..n)
            .map(|i| {
                let q = [(i % 40) as f32 * 16.0, (i / 40) as f32 * 16.0];
                let mutual = on(i) || {
                    others += 1;
                    others <= scattered
                };
                // Scattered: each moved by its own 100-400 px (a multiplicative hash), never
                // within the RANSAC's 3 px of the shift.
                let h = (i as u32).wrapping_mul(2_654_435_761);
                let t = if on(i) { [q[0] + 7.0, q[1] - 3.0] } else { [q[0] + 100.0 + (h % 300) as f32, q[1] + 100.0 + ((h >> 10) % 300) as f32] };
                Match { source: q, target: t, coarse: t, score: 0.0, mutual: Some(mutual) }
            })
            .collect();
        let kept = matches.iter().map(|m| m.mutual == Some(true)).collect();
        Fitted::new((Matches { matches, source_size: [640, 480], target_size: [640, 480] }, kept))
    }

    /// The zoom hypotheses' trigger (session 26's G3): a pass with a homography of 40
    /// inliers among 1000 queries (100 mutual) is weak (under 5%), so is one of 12 among
    /// 100 (under the 16 a warp needs); 60 among 1000 is not.
    #[cfg(feature = "geometry")]
    #[test]
    fn the_zooms_run_where_the_best_pass_has_too_few_inliers() {
        let f = pass(1000, 40, 60);
        assert_eq!((f.mutual, f.inliers), (100, 40));
        assert!(f.h.is_some() && f.weak(1000), "40 inliers, a homography, still weak");
        let f = pass(1000, 60, 60);
        assert_eq!(f.inliers, 60);
        assert!(!f.weak(1000));
        let f = pass(100, 12, 0);
        assert!(f.h.is_none() && f.weak(100), "12 inliers: no homography");
        assert!(!pass(100, 20, 0).weak(100), "20 of 100: at least 16 and 5%");
    }

    /// The first prewarp ranks passes by their mutual count, the rescue by their inliers:
    /// a rougher pass with 400 mutual matches, 100 of them on one homography, beats one with
    /// 200 mutual matches all on it only by the count.
    #[cfg(feature = "geometry")]
    #[test]
    fn the_rescue_ranks_passes_by_inliers() {
        let (wrong, right) = (pass(1000, 100, 300), pass(1000, 200, 0));
        assert_eq!((wrong.mutual, wrong.inliers, right.mutual, right.inliers), (400, 100, 200, 200));
        assert!(wrong.beats(&right, false) && !right.beats(&wrong, false));
        assert!(right.beats(&wrong, true) && !wrong.beats(&right, true));
        assert!(!right.beats(&pass(1000, 200, 0), true), "a tie keeps the pass it is compared with");
    }

    fn cand(x: f32, y: f32) -> Candidate {
        Candidate { refined: [x, y], ..Candidate::default() }
    }

    /// A 5×5 grid of queries 4 network pixels apart, all moved by (+30, +10), each with
    /// two candidates: mutual queries picked the right one; the middle query and a corner
    /// query matched nothing back.
    #[test]
    fn queries_without_a_mutual_candidate_take_the_one_their_neighbours_support() {
        let net: Vec<[usize; 2]> = (0..25).map(|i| [20 + 4 * (i % 5), 20 + 4 * (i / 5)]).collect();
        let right = |q: [usize; 2]| cand(q[0] as f32 + 30.0, q[1] as f32 + 10.0);
        let mut fwd = Vec::new();
        for (i, &q) in net.iter().enumerate() {
            match i {
                // Top-ranked wrong (100 px away), second right: the second wins.
                12 => fwd.extend([cand(200.0, 150.0), right(q)]),
                // Both wrong, far from every neighbour: no support, the top-ranked stays.
                0 => fwd.extend([cand(250.0, 200.0), cand(10.0, 200.0)]),
                // Mutual queries whose pick is their second candidate.
                _ => fwd.extend([cand(0.0, 0.0), right(q)]),
            }
        }
        let mut pick: Vec<(usize, Option<bool>)> = (0..25).map(|i| if i == 12 || i == 0 { (0, Some(false)) } else { (1, Some(true)) }).collect();
        let before = pick.clone();
        neighbour_support(&net, &fwd, 2, &mut pick);
        assert_eq!(pick[12], (1, Some(false)), "supported by its neighbours, still marked not mutual");
        assert_eq!(pick[0], (0, Some(false)));
        for i in (0..25).filter(|&i| i != 12) {
            assert_eq!(pick[i], before[i], "query {i}");
        }
        // A tie goes to the better-ranked: both candidates of the middle query right.
        fwd[24] = right(net[12]);
        fwd[25] = cand(right(net[12]).refined[0] + 1.0, right(net[12]).refined[1]);
        pick[12] = (0, Some(false));
        neighbour_support(&net, &fwd, 2, &mut pick);
        assert_eq!(pick[12], (0, Some(false)));
    }

    /// One of three mutual neighbours supports the second candidate, so the top-ranked
    /// stays; two of three move it.
    #[test]
    fn neighbour_support_needs_half_the_neighbours() {
        let net: Vec<[usize; 2]> = vec![[50, 50], [54, 50], [50, 54], [46, 50]];
        let mut fwd = vec![cand(0.0, 0.0), cand(84.0, 50.0)];
        fwd.extend([cand(0.0, 0.0), cand(84.0, 50.0)]);
        fwd.extend([cand(0.0, 0.0), cand(200.0, 200.0)]);
        fwd.extend([cand(0.0, 0.0), cand(150.0, 10.0)]);
        let mut pick = vec![(0, Some(false)), (1, Some(true)), (1, Some(true)), (1, Some(true))];
        neighbour_support(&net, &fwd, 2, &mut pick);
        assert_eq!(pick[0], (0, Some(false)));
        fwd[5] = cand(80.0, 54.0);
        neighbour_support(&net, &fwd, 2, &mut pick);
        assert_eq!(pick[0], (1, Some(false)));
    }

    /// Without the mutual check every query votes with its pick before the pass and may
    /// move: a row of five queries moved by (+30, 0), the middle one's best-ranked
    /// candidate wrong, the others right; a voter does not vote for itself.
    #[test]
    fn without_the_mutual_check_every_query_votes_and_may_move() {
        let net: Vec<[usize; 2]> = (0..5).map(|i| [40 + 4 * i, 40]).collect();
        let mut fwd = Vec::new();
        for (i, &q) in net.iter().enumerate() {
            let right = cand(q[0] as f32 + 30.0, q[1] as f32);
            fwd.extend(if i == 2 { [cand(150.0, 150.0), right] } else { [right, cand(0.0, 100.0)] });
        }
        let mut pick = vec![(0, None); 5];
        neighbour_support(&net, &fwd, 2, &mut pick);
        assert_eq!(pick, vec![(0, None), (0, None), (1, None), (0, None), (0, None)]);
        // Two wrong in the middle: each sees three right voters of four, so both move.
        fwd[2] = cand(150.0, 150.0);
        fwd[3] = cand(41.0 + 30.0 + 3.0, 40.0);
        let mut pick = vec![(0, None); 5];
        neighbour_support(&net, &fwd, 2, &mut pick);
        assert_eq!(pick, vec![(0, None), (1, None), (1, None), (0, None), (0, None)]);
    }

    /// Neighbours farther than the radius do not vote, however many agree.
    #[test]
    fn neighbour_support_ignores_queries_beyond_its_radius() {
        let r = SUPPORT_RADIUS as usize;
        let net: Vec<[usize; 2]> = vec![[100, 100], [100 + r + 1, 100], [100, 100 + r + 1], [99 - r, 100]];
        let mut fwd = vec![cand(5.0, 5.0), cand(100.0, 100.0)];
        for _ in 1..4 {
            fwd.extend([cand(0.0, 0.0), cand(100.0, 100.0)]);
        }
        let mut pick = vec![(0, Some(false)), (1, Some(true)), (1, Some(true)), (1, Some(true))];
        neighbour_support(&net, &fwd, 2, &mut pick);
        assert_eq!(pick[0], (0, Some(false)));
        // One step closer, one neighbour votes.
        let mut net = net;
        net[1][0] -= 1;
        neighbour_support(&net, &fwd, 2, &mut pick);
        assert_eq!(pick[0], (1, Some(false)));
    }

    #[cfg(feature = "geometry")]
    #[test]
    fn warp_by_a_translation_moves_every_pixel_and_blacks_out_the_rest() {
        let img = image::RgbImage::from_fn(9, 7, |x, y| image::Rgb([(10 * x + y) as u8, (3 * y) as u8, 200]));
        // Pixel p shows the image at p + (2, 1).
        let h = [1.0, 0.0, 2.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0];
        let out = warp(&DynamicImage::ImageRgb8(img.clone()), &h, 8, 8).to_rgb8();
        assert_eq!((out.width(), out.height()), (8, 8));
        for (x, y, p) in out.enumerate_pixels() {
            let want = if x + 2 < 9 && y + 1 < 7 { *img.get_pixel(x + 2, y + 1) } else { image::Rgb([0, 0, 0]) };
            assert_eq!(*p, want, "({x}, {y})");
        }
        // Half a pixel: the mean of two neighbours.
        let h = [1.0, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let out = warp(&DynamicImage::ImageRgb8(img.clone()), &h, 8, 7).to_rgb8();
        assert_eq!(out.get_pixel(3, 2).0[0], (32 + 42) / 2);
    }

    #[test]
    fn invert_undoes_a_homography_and_refuses_a_singular_one() {
        let h = [0.9, 0.05, 12.0, -0.04, 1.1, -7.0, 1e-4, -2e-4, 1.0];
        let g = invert(&h).unwrap();
        for (r, c) in (0..3).flat_map(|r| (0..3).map(move |c| (r, c))) {
            let v: f64 = (0..3).map(|k| h[r * 3 + k] * g[k * 3 + c]).sum();
            assert!((v - f64::from(u8::from(r == c))).abs() < 1e-12, "({r}, {c}) {v}");
        }
        assert!(invert(&[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0]).is_none());
    }
}
