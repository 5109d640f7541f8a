//! The matcher: two images and query points in, correspondences out, in the original
//! images' pixel coordinates (x = column, y = row).
//!
//! CNN features and the target-only projections are computed once per pair; queries run
//! in batches of L, in a shuffled (deterministic) order as in the paper's training, and
//! come back in the caller's order.

use image::DynamicImage;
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
    /// (by logit) of those that do, or the best of all when none does.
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
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions { engine: EngineOptions::default(), mutual: false, mutual_px: 5.0, shuffle_seed: 0, fill_below: 48 }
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
    src: EncodedImage<E>,
    tgt: EncodedImage<E>,
    out: BatchMatches,
}

impl<E: Elem> Matcher<E> {
    pub fn new(spec: &Spec, weights: &Weights, opts: MatchOptions) -> Result<Matcher<E>, MatchError> {
        let engine = Engine::new(spec, weights, &opts.engine)?;
        let ws = engine.workspace();
        Ok(Matcher { engine, opts, ws, src: EncodedImage::default(), tgt: EncodedImage::default(), out: BatchMatches::default() })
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
        let spec = self.engine.spec().clone();
        let ps = prepare(&spec, source, "source")?;
        let pt = prepare(&spec, target, "target")?;
        let (sw, sh) = (source.width(), source.height());
        for (index, &[x, y]) in queries.iter().enumerate() {
            if !(x >= 0.0 && y >= 0.0 && x < sw as f32 && y < sh as f32) {
                return Err(MatchError::QueryOutside { index, x, y, width: sw, height: sh });
            }
        }
        let (rs, rt) = (prepare_refinement(&spec, source, "source")?, prepare_refinement(&spec, target, "target")?);
        for (p, r, enc) in [(&ps, &rs, &mut self.src), (&pt, &rt, &mut self.tgt)] {
            self.engine.encode_backbone(p, &mut self.ws, enc)?;
            self.engine.encode_refinement_from(r.as_ref(), &mut self.ws, enc)?;
        }
        let net: Vec<[usize; 2]> = queries.iter().map(|&q| to_network(q, &ps)).collect();
        let (per, fwd) = self.run(&net, false)?;
        // Which candidate each query keeps: the best by logit, or with the mutual check the
        // best whose back-match lands within the tolerance (every candidate is matched
        // back, so `refinement.candidates = k` costs k times the back pass).
        let mut pick: Vec<(usize, Option<bool>)> = vec![(0, None); queries.len()];
        if self.opts.mutual {
            let back_q: Vec<[usize; 2]> =
                fwd.iter().map(|c| [(c.refined[0].round() as usize).min(pt.width - 1), (c.refined[1].round() as usize).min(pt.height - 1)]).collect();
            let (bper, back) = self.run(&back_q, true)?;
            for (i, (p, &q)) in pick.iter_mut().zip(queries).enumerate() {
                let ok = |j: usize| {
                    let b = to_original(back[(i * per + j) * bper].refined, &ps);
                    ((b[0] - q[0]).powi(2) + (b[1] - q[1]).powi(2)).sqrt() <= self.opts.mutual_px
                };
                *p = match (0..per).find(|&j| ok(j)) {
                    Some(j) => (j, Some(true)),
                    None => (0, Some(false)),
                };
            }
        }
        let matches = queries
            .iter()
            .zip(&pick)
            .enumerate()
            .map(|(i, (&q, &(j, mutual)))| {
                let c = &fwd[i * per + j];
                Match { source: q, target: to_original(c.refined, &pt), coarse: to_original(c.coarse, &pt), score: c.score, mutual }
            })
            .collect();
        Ok(Matches { matches, source_size: [sw, sh], target_size: [target.width(), target.height()] })
    }

    /// Runs queries (network pixels) in shuffled batches of L; `reverse` swaps the roles.
    /// Every query's refinement candidates, `per` each in turn, best first.
    fn run(&mut self, queries: &[[usize; 2]], reverse: bool) -> Result<(usize, Vec<Candidate>), MatchError> {
        let l = self.engine.spec().latent.queries;
        let mut order: Vec<usize> = (0..queries.len()).collect();
        let mut rng = SplitMix::new(self.opts.shuffle_seed);
        for i in (1..order.len()).rev() {
            order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
        }
        let mut res = Vec::new();
        let mut per = 1;
        let mut batch = Vec::with_capacity(l);
        for chunk in order.chunks(l) {
            batch.clear();
            batch.extend(chunk.iter().map(|&i| queries[i]));
            let (s, t) = if reverse { (&self.tgt, &mut self.src) } else { (&self.src, &mut self.tgt) };
            if batch.len() < self.opts.fill_below.min(l) {
                let mut r = SplitMix::new(self.opts.shuffle_seed ^ 0xC0_47E7);
                while batch.len() < l {
                    batch.push([(r.next_u64() % s.width as u64) as usize, (r.next_u64() % s.height as u64) as usize]);
                }
            }
            self.engine.match_batch(&mut self.ws, s, t, &batch, &mut self.out, None)?;
            per = self.out.per_query;
            res.resize(queries.len() * per, Candidate::default());
            for (k, &i) in chunk.iter().enumerate() {
                res[i * per..(i + 1) * per].copy_from_slice(&self.out.candidates[k * per..(k + 1) * per]);
            }
        }
        Ok((per, res))
    }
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
