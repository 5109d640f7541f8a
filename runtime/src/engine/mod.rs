//! The engine: packed weights, a workspace planned once per input size, and the forward
//! pass of a spec on the kernels of one ISA, without candle.
//!
//! Data path: an image becomes NHWC planes, the backbone gives `[T × C]` visual features
//! (NHWC *is* token-major), the positional MLP fills the other half of the `[T × D]` tokens,
//! the refinement CNN's FPN sums every stage's lateral into `[H·W × F]`. A target also
//! gets its target-only projections (input-CA keys and values, output-CA queries), once.
//! Each batch of queries then runs the latent stack, the output cross-attention, the fused
//! correlation + argmax, and the window refinement (`match_batch`); or the refinement is
//! left for `refine_batch` to run over many batches' candidates at once
//! (`match_batch_unrefined`), as the matcher does: the refinement reads the target's
//! full-resolution features, and one sorted sweep reads them about once.

pub mod ops;
pub mod pack;
pub mod threads;
pub mod winograd;

use sam_spec::{Layout, Spec, TOKEN_STRIDE};

use crate::kernels::buf::Zeroed;
use crate::kernels::{pack_b_transposed, packed_len, Buf, Elem, Isa, Kernels, Panels};
use crate::pipeline::Prepared;
use crate::weights::{Weights, WeightsError};
use ops::{AttnScratch, Stage, ROWS};
use pack::{Attention, Cnn, Layer, Model};
use threads::{PerThread, SyncPtr, Threads};

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Weights(#[from] WeightsError),
    #[error("instruction set {0:?} is not available on this CPU")]
    Isa(Isa),
    #[error("cannot start threads: {0}")]
    Threads(String),
    #[error("input {width}x{height}x{channels} does not fit the spec: {why}")]
    Input { width: usize, height: usize, channels: usize, why: String },
    #[error("query ({x}, {y}) is outside the {width}x{height} network input")]
    QueryOutside { x: usize, y: usize, width: usize, height: usize },
    #[error("a batch has 1 to {max} queries, got {got}")]
    BatchSize { max: usize, got: usize },
    #[error("an image has no refinement features: encode it (encode, or encode_backbone then encode_refinement or encode_refinement_from)")]
    NotRefined,
    #[error("candidates do not fit their queries: {queries} queries, {per} candidates each (1 to 7), {cells} matches and {candidates} candidates given (each batch's as `match_batch_unrefined` left them)")]
    Candidates { queries: usize, per: usize, cells: usize, candidates: usize },
    #[error("correspondence maps of {len} values: {why}")]
    Maps { len: usize, why: String },
}

/// The most refinement candidates a query has (the spec allows 1 to 7).
const MAX_CANDIDATES: usize = 7;

/// The kernels specialised to a spec's static sizes (generated, see `sam-codegen`), or
/// the generic ones for a spec that was not compiled in. One attention kernel, at the
/// three element-type combinations the engine calls it with: the input cross-attention
/// (f32 queries, stored target keys and values), self-attention (all f32) and the output
/// cross-attention (stored target queries and output, f32 latent keys and values).
#[derive(Clone, Copy)]
pub struct SpecKernels<E> {
    pub attention_name: &'static str,
    pub attn_in: AttentionFn<f32, E, f32>,
    pub attn_self: AttentionFn<f32, f32, f32>,
    pub attn_out: AttentionFn<E, f32, E>,
    /// The linear layers' GEMM for a depth (generated: the spec's depths fixed).
    pub linear_gemm: fn(usize, crate::kernels::Gemm) -> crate::kernels::Gemm,
    /// The convolutions' GEMM for a depth (generated: the spec's depths fixed).
    pub conv_gemm: fn(usize, crate::kernels::Gemm) -> crate::kernels::Gemm,
}

pub type AttentionFn<Q, P, O> =
    fn(&Kernels, &Threads, &[Q], usize, usize, usize, &[P], &[P], usize, &mut [O], &PerThread<AttnScratch>);

impl<E: Elem> SpecKernels<E> {
    pub fn generic() -> SpecKernels<E> {
        SpecKernels {
            attention_name: if E::IS_F32 { "attn_online_f32_dyn" } else { "attn_online_f16_dyn" },
            attn_in: ops::attention::<f32, E, f32>,
            attn_self: ops::attention::<f32, f32, f32>,
            attn_out: ops::attention::<E, f32, E>,
            linear_gemm: crate::kernels::gemm::any_depth,
            conv_gemm: crate::kernels::gemm::any_depth,
        }
    }
}

/// A spec variant compiled into this build.
pub struct Compiled<E> {
    pub name: &'static str,
    pub sizes: sam_spec::StaticSizes,
    pub kernels: fn(Isa) -> SpecKernels<E>,
}

/// The generated modules and their registry (`runtime/build.rs`).
pub mod compiled {
    include!(concat!(env!("OUT_DIR"), "/compiled.rs"));
}

/// How to build an engine.
#[derive(Debug, Clone, Default)]
pub struct EngineOptions {
    /// `None`: the best this CPU runs.
    pub isa: Option<Isa>,
    /// 0: one thread per core.
    pub threads: usize,
    /// Direct (implicit-GEMM) convolution everywhere instead of Winograd F(4×4, 3×3) for
    /// 3×3 stride-1 convolutions.
    pub direct_conv: bool,
    /// The linear layers multiply in bf16 (both operands rounded to bfloat16, sums in
    /// f32), and on a CPU with AVX512-BF16 (and the AVX-512 tile) so do attention's two
    /// products; softmax, norms and convolutions stay as they are. There, about twice
    /// the f32 GEMM's rate; elsewhere the linear layers run its scalar oracle, far
    /// slower. Not the f16 variant's precision: bf16 keeps 8 significant bits to half's 11.
    pub bf16_products: bool,
}

/// A spec compiled onto one ISA's kernels with its weights packed, storing weights and
/// activations as `E` (`f32`, or `f16` for the half variant).
pub struct Engine<E: Elem = f32> {
    spec: Spec,
    kern: Kernels,
    sk: SpecKernels<E>,
    compiled: Option<&'static str>,
    th: Threads,
    model: Model<E>,
    /// `EngineOptions::bf16_products`.
    bf16: bool,
}

impl<E: Elem> std::fmt::Debug for Engine<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Engine({}, {}, {:?}, {:?})", self.spec.name, E::DTYPE, self.kern.isa, self.th)
    }
}

/// One image's features: tokens, refinement features and, for a target, its projections.
#[derive(Debug, Clone, Default)]
pub struct EncodedImage<E = f32> {
    pub width: usize,
    pub height: usize,
    /// `[T × D]` tokens, T = (height/4)·(width/4), row-major over the grid.
    pub tokens: Buf<E>,
    /// `[refine_height·refine_width × F]` refinement features (empty without refinement),
    /// at the network input's size or, with a refinement input of its own, at that one's.
    pub refine: Buf<E>,
    pub refine_width: usize,
    pub refine_height: usize,
    /// Each refinement pixel's inverse feature norm, for the max-norm window argmax (empty
    /// with the dot's).
    refine_inv: Buf<f32>,
    target_ready: bool,
    in_kp: Buf<E>,
    in_vp: Buf<E>,
    out_q: Buf<E>,
}

impl<E: Zeroed> EncodedImage<E> {
    pub fn grid(&self) -> (usize, usize) {
        (self.height / TOKEN_STRIDE, self.width / TOKEN_STRIDE)
    }
    pub fn tokens_len(&self) -> usize {
        let (h, w) = self.grid();
        h * w
    }
    /// Bytes of the buffers' capacity.
    pub fn bytes(&self) -> usize {
        let n: usize = [&self.tokens, &self.refine, &self.in_kp, &self.in_vp, &self.out_q].iter().map(|v| v.capacity()).sum();
        n * std::mem::size_of::<E>() + self.refine_inv.capacity() * 4
    }
}

/// Buffers reused across calls; they grow to the largest input seen and then stay.
/// Image-sized ones hold `E`; the per-batch latent buffers (`(M + L) × D`) stay f32.
pub struct Workspace<E = f32> {
    img: Buf<f32>,
    cnn: [Buf<E>; 4],
    lat: Buf<E>,
    /// FPN sums of the coarser resolutions (the finest sum is the output itself).
    levels: Vec<Buf<E>>,
    pe: [Buf<f32>; 2],
    x: Buf<f32>,
    q: Buf<f32>,
    k: Buf<f32>,
    v: Buf<f32>,
    att: Buf<f32>,
    tmp: Buf<f32>,
    kp: Buf<f32>,
    vp: Buf<f32>,
    tk: Buf<E>,
    tv: Buf<E>,
    tq: Buf<E>,
    hp: Buf<E>,
    best: Vec<(usize, f32)>,
    /// Refinement candidates (target cells, per query in turn), their queries and
    /// centres scaled to the refinement input, their refined matches and window scores.
    cand: Vec<usize>,
    fine_q: Vec<[usize; 2]>,
    fine_c: Vec<[f32; 2]>,
    fine_r: Vec<[f32; 2]>,
    fine_s: Vec<f32>,
    fine_o: Vec<[usize; 3]>,
    /// Candidates in their ranked order, swapped into the output.
    ranked: Vec<Candidate>,
    /// Correspondence maps when re-ranking needs them and the caller asked for none.
    maps: Buf<f32>,
    attn: PerThread<AttnScratch>,
    conv: PerThread<Buf<f32>>,
    mlp: PerThread<Buf<f32>>,
    stage: Stage,
}

impl<E: Elem> Workspace<E> {
    /// Bytes of the buffers' capacity (activations; the engine's weights are not counted).
    pub fn bytes(&self) -> usize {
        let e: usize = self.cnn.iter().chain(&self.levels).chain([&self.lat, &self.tk, &self.tv, &self.tq, &self.hp]).map(|v| v.capacity()).sum();
        let f: usize = [&self.img, &self.pe[0], &self.pe[1], &self.x, &self.q, &self.k, &self.v, &self.att, &self.tmp, &self.kp, &self.vp]
            .iter()
            .map(|v| v.capacity())
            .sum();
        e * std::mem::size_of::<E>() + f * 4
    }
}

/// Each query's candidate cells, ranked by map logit until refined, appended to `out`
/// (`per_query` set): its map's `kc` best cells, none beside another (queries in
/// parallel, a scan of the whole map each), or without maps its argmax cell, `out.cells`.
fn push_candidates(th: &Threads, maps: Option<&[f32]>, t: usize, (gh, gw): (usize, usize), kc: usize, cand: &mut Vec<usize>, out: &mut BatchMatches) {
    cand.clear();
    match maps {
        Some(mp) => {
            let lq = mp.len() / t;
            cand.resize(lq * kc, 0);
            let cp = SyncPtr::new(cand);
            th.run(lq, &|i, _| {
                // SAFETY: task i writes query i's slots only.
                let n = ops::top_cells_into(&mp[i * t..(i + 1) * t], gh, gw, kc, unsafe { cp.slice(i * kc, kc) });
                debug_assert_eq!(n, kc, "the spec's grid rule ensures k candidates");
            });
        }
        None => cand.extend(out.cells.iter().copied()),
    }
    let per = if maps.is_some() { kc } else { 1 };
    for (j, &cell) in cand.iter().enumerate() {
        let score = match maps {
            Some(mp) => mp[(j / per) * t + cell],
            None => out.scores[j],
        };
        let c = cell_centre(cell / gw, cell % gw);
        out.candidates.push(Candidate { cell, score, coarse: c, refined: c });
    }
    out.per_query = per;
}

/// The matches of one batch, in query order. Capacity is reused across batches.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BatchMatches {
    /// Argmax cell (row-major index into the target grid) and its map score.
    pub cells: Vec<usize>,
    pub scores: Vec<f32>,
    /// Cell centres, network pixels (x, y).
    pub coarse: Vec<[f32; 2]>,
    /// Refined matches (the coarse ones without refinement), network pixels.
    pub refined: Vec<[f32; 2]>,
    /// Every refinement candidate (`refinement.candidates`), `per_query` for each query in
    /// turn, the best (highest map logit + refinement logit, the one above) first: a
    /// caller can re-rank them, as the matcher's mutual check does. One per query, the
    /// match above, with a single candidate or no refinement.
    pub candidates: Vec<Candidate>,
    pub per_query: usize,
}

/// A cell of a query's correspondence map and its refinement (network pixels).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Candidate {
    pub cell: usize,
    pub score: f32,
    pub coarse: [f32; 2],
    pub refined: [f32; 2],
}

impl BatchMatches {
    /// Appends `b`'s first `n` queries, their matches and candidates: several batches'
    /// gathered for one [`Engine::refine_batch`].
    pub fn extend_from(&mut self, b: &BatchMatches, n: usize) {
        self.cells.extend_from_slice(&b.cells[..n]);
        self.scores.extend_from_slice(&b.scores[..n]);
        self.coarse.extend_from_slice(&b.coarse[..n]);
        self.refined.extend_from_slice(&b.refined[..n]);
        self.candidates.extend_from_slice(&b.candidates[..n * b.per_query]);
        self.per_query = b.per_query;
    }

    fn clear(&mut self) {
        self.cells.clear();
        self.scores.clear();
        self.coarse.clear();
        self.refined.clear();
        self.candidates.clear();
    }
}

impl<E: Elem> Engine<E> {
    pub fn new(spec: &Spec, weights: &Weights, opts: &EngineOptions) -> Result<Engine<E>, EngineError> {
        let isa = opts.isa.unwrap_or_else(Isa::detect);
        let mut kern = isa.kernels().ok_or(EngineError::Isa(isa))?;
        let th = Threads::new(opts.threads).map_err(EngineError::Threads)?;
        let mut model = Model::load(spec, weights, kern.gemm.nr, !opts.direct_conv);
        if opts.bf16_products {
            model.use_bf16();
            // (attention_with takes it only on 32-wide panels.)
            kern.bf16_attention = kern.bf16.native();
        }
        let sizes = sam_spec::StaticSizes::of(spec);
        let found = E::compiled().iter().find(|c| c.sizes == sizes);
        let sk = found.map_or_else(SpecKernels::generic, |c| (c.kernels)(isa));
        kern.linear_gemm = sk.linear_gemm;
        kern.conv_gemm = sk.conv_gemm;
        Ok(Engine { spec: spec.clone(), kern, sk, compiled: found.map(|c| c.name), th, model, bf16: opts.bf16_products })
    }

    /// From safetensors bytes (a file read, or `include_bytes!`), checked against the schema.
    pub fn from_bytes(spec: &Spec, bytes: &[u8], opts: &EngineOptions) -> Result<Engine<E>, EngineError> {
        let w = Weights::from_bytes(spec, bytes)?;
        Engine::new(spec, &w, opts)
    }

    pub fn spec(&self) -> &Spec {
        &self.spec
    }
    pub fn isa(&self) -> Isa {
        self.kern.isa
    }
    pub fn threads(&self) -> usize {
        self.th.count()
    }
    /// The compiled variant whose specialised kernels this engine runs, if any.
    pub fn compiled(&self) -> Option<&'static str> {
        self.compiled
    }
    /// The name of the attention kernel in use (`attn_online_f32_d32__avx512`).
    pub fn attention_kernel(&self) -> &'static str {
        self.sk.attention_name
    }
    /// With `EngineOptions::bf16_products`, the bf16 GEMM that runs the products (its
    /// scalar oracle where the CPU lacks AVX512-BF16).
    pub fn bf16_products(&self) -> Option<&'static str> {
        self.bf16.then_some(self.kern.bf16.name)
    }
    /// The storage type of weights and activations: `f32` or `f16`.
    pub fn dtype(&self) -> &'static str {
        E::DTYPE
    }
    /// Bytes of the packed weights.
    pub fn weight_bytes(&self) -> usize {
        self.model.bytes()
    }

    pub fn workspace(&self) -> Workspace<E> {
        let n = self.th.count();
        let dh = self.spec.head_dim();
        let (d, f) = (self.spec.d_model(), self.spec.latent.mlp_hidden);
        let mut conv = 0;
        let mut widest = d;
        let mut coarse_levels = 0;
        let mut cnns = vec![&self.model.backbone];
        if let Some((c, _)) = &self.model.refinement {
            cnns.push(c);
        }
        for cnn in cnns {
            for l in &cnn.layers {
                match l {
                    Layer::Conv(c) => conv = conv.max(ops::conv_scratch(c)),
                    Layer::Residual(bs) => {
                        for b in bs {
                            conv = conv.max(ops::conv_scratch(&b.conv1)).max(ops::conv_scratch(&b.conv2));
                            if let Some(ds) = &b.downsample {
                                conv = conv.max(ops::conv_scratch(ds));
                            }
                        }
                    }
                }
            }
            widest = cnn.taps.iter().fold(widest, |m, &(c, _)| m.max(c));
            // Distinct strides above 1 (each stage's stride is 1 or 2: they only grow).
            let mut strides: Vec<usize> = cnn.taps.iter().map(|&(_, s)| s).filter(|&s| s > 1).collect();
            strides.dedup();
            coarse_levels = coarse_levels.max(strides.len());
        }
        let lin = self.model.widest_linear();
        // Linear staging and the output cross-attention's fused tail; or FPN adds;
        // or the refinement's two descriptors.
        let stage = (ROWS * lin + 2 * ROWS * d).max(ops::up_stage(self.spec.refinement.fpn_channels.max(widest)));
        Workspace {
            img: Buf::new(),
            cnn: Default::default(),
            lat: Buf::new(),
            levels: (0..coarse_levels).map(|_| Buf::new()).collect(),
            pe: Default::default(),
            x: Buf::new(),
            q: Buf::new(),
            k: Buf::new(),
            v: Buf::new(),
            att: Buf::new(),
            tmp: Buf::new(),
            kp: Buf::new(),
            vp: Buf::new(),
            tk: Buf::new(),
            tv: Buf::new(),
            tq: Buf::new(),
            hp: Buf::new(),
            best: vec![],
            cand: vec![],
            fine_q: vec![],
            fine_c: vec![],
            fine_r: vec![],
            fine_s: vec![],
            fine_o: vec![],
            ranked: vec![],
            maps: Buf::default(),
            attn: PerThread::new(n, || AttnScratch::new(dh)),
            conv: PerThread::new(n, || Buf::zeroed(conv)),
            mlp: PerThread::new(n, || Buf::zeroed(ROWS * (f + d))),
            stage: PerThread::new(n, || Buf::zeroed(stage)),
        }
    }

    /// Backbone, positional encoding and refinement features of one prepared image.
    pub fn encode(&self, img: &Prepared, ws: &mut Workspace<E>, out: &mut EncodedImage<E>) -> Result<(), EngineError> {
        self.encode_backbone(img, ws, out)?;
        self.encode_refinement(ws, out);
        Ok(())
    }

    /// [`encode`](Self::encode) without the refinement features (timed on its own by
    /// `sam bench`); [`encode_refinement_from`](Self::encode_refinement_from) adds them.
    pub fn encode_backbone(&self, img: &Prepared, ws: &mut Workspace<E>, out: &mut EncodedImage<E>) -> Result<(), EngineError> {
        let s = &self.spec;
        self.load_input(img, ws)?;
        let (w, h, c) = (img.width, img.height, img.channels);
        let (k, th) = (&self.kern, &self.th);
        out.width = w;
        out.height = h;
        out.target_ready = false;
        // Features of the previous image must not be refined against.
        (out.refine_width, out.refine_height) = (0, 0);
        let (gh, gw) = out.grid();
        let t = gh * gw;
        let d = s.d_model();
        // Backbone → visual half of the tokens.
        out.tokens.ensure(t * d);
        let cv = s.visual_channels();
        self.run_cnn(&self.model.backbone, h, w, c, ws, None);
        {
            let feats = &ws.cnn[0];
            for (ti, row) in out.tokens[..t * d].chunks_exact_mut(d).enumerate() {
                row[..cv].copy_from_slice(&feats[ti * cv..(ti + 1) * cv]);
            }
        }
        // Positional encoding of the grid (f32: T × a few dozen channels).
        let [pa, pb] = &mut ws.pe;
        let widest = self.model.positional.iter().map(|l| l.n).max().unwrap_or(2).max(2);
        pa.ensure(t * widest);
        pb.ensure(t * widest);
        let (cx, cy, sc) = (w as f32 / 2.0, h as f32 / 2.0, 0.7 * w.max(h) as f32);
        for r in 0..gh {
            for col in 0..gw {
                let [x, y] = crate::engine::cell_centre(r, col);
                pa[(r * gw + col) * 2] = (x - cx) / sc;
                pa[(r * gw + col) * 2 + 1] = (y - cy) / sc;
            }
        }
        let nl = self.model.positional.len();
        let mut width = 2;
        for (i, l) in self.model.positional.iter().enumerate() {
            ops::linear(k, th, l, &pa[..], width, t, &mut pb[..], l.n, &ws.stage);
            if i + 1 < nl {
                for v in &mut pb[..t * l.n] {
                    *v = v.max(0.0);
                }
            }
            std::mem::swap(pa, pb);
            width = l.n;
        }
        let cp = width;
        for (ti, row) in out.tokens[..t * d].chunks_exact_mut(d).enumerate() {
            let pe = &pa[ti * cp..(ti + 1) * cp];
            match self.model.layout {
                Layout::Concat => E::store(k, pe, &mut row[cv..]),
                Layout::Add => {
                    let sum = &mut pb[..d];
                    E::load(k, row, sum);
                    sum.iter_mut().zip(pe).for_each(|(a, b)| *a += b);
                    E::store(k, sum, row);
                }
            }
        }
        Ok(())
    }

    /// The refinement CNN + FPN features of the image the last `encode_backbone` saw.
    pub fn encode_refinement(&self, ws: &mut Workspace<E>, out: &mut EncodedImage<E>) {
        if let Some((cnn, laterals)) = &self.model.refinement {
            let (w, h, c) = (out.width, out.height, self.spec.input.color.channels());
            let fc = self.spec.refinement.fpn_channels;
            out.refine.ensure(w * h * fc);
            self.run_cnn(cnn, h, w, c, ws, Some((laterals, &mut out.refine)));
            (out.refine_width, out.refine_height) = (w, h);
            self.refine_norms(ws, out);
        }
    }

    /// [`ops::inv_norms`] of the refinement features, for the max-norm window argmax.
    fn refine_norms(&self, ws: &Workspace<E>, out: &mut EncodedImage<E>) {
        if self.spec.refinement.argmax == sam_spec::WindowArgmax::MaxNorm {
            let n = out.refine_width * out.refine_height;
            out.refine_inv.ensure(n);
            ops::inv_norms(&self.kern, &self.th, &out.refine, self.spec.refinement.fpn_channels, &mut out.refine_inv[..n], &ws.stage);
        }
    }

    /// The refinement features after `encode_backbone`: from an input of their own where
    /// given (the same image prepared at the refinement's size, [`Spec::refinement_size`]:
    /// refined matches are then found at that resolution), else from the network input.
    pub fn encode_refinement_from(&self, fine: Option<&Prepared>, ws: &mut Workspace<E>, out: &mut EncodedImage<E>) -> Result<(), EngineError> {
        let (Some(img), Some((cnn, laterals))) = (fine, &self.model.refinement) else {
            self.encode_refinement(ws, out);
            return Ok(());
        };
        let (w, h, c) = (img.width, img.height, img.channels);
        if w < out.width || h < out.height {
            return Err(EngineError::Input { width: w, height: h, channels: c, why: format!("a refinement input is at least the network input's {}x{}", out.width, out.height) });
        }
        self.load_input(img, ws)?;
        let fc = self.spec.refinement.fpn_channels;
        out.refine.ensure(w * h * fc);
        self.run_cnn(cnn, h, w, c, ws, Some((laterals, &mut out.refine)));
        (out.refine_width, out.refine_height) = (w, h);
        self.refine_norms(ws, out);
        Ok(())
    }

    /// Checks a prepared image against the spec's input rule and stores it in `ws.img` as
    /// NHWC, the layout every CNN reads.
    fn load_input(&self, img: &Prepared, ws: &mut Workspace<E>) -> Result<(), EngineError> {
        let inp = &self.spec.input;
        let (w, h, c) = (img.width, img.height, img.channels);
        let div = inp.divisible_by;
        if c != inp.color.channels() || w % div != 0 || h % div != 0 || w * h > inp.max_pixels || w == 0 || h == 0 || img.data.len() != w * h * c {
            return Err(EngineError::Input {
                width: w,
                height: h,
                channels: c,
                why: format!("needs {} channels, sides divisible by {div}, at most {} pixels", inp.color.channels(), inp.max_pixels),
            });
        }
        ws.img.ensure(w * h * c);
        for (i, px) in ws.img[..w * h * c].chunks_exact_mut(c).enumerate() {
            for (ch, v) in px.iter_mut().enumerate() {
                *v = img.data[ch * w * h + i];
            }
        }
        Ok(())
    }

    /// Runs a CNN on `ws.img`; the last stage's output ends in `ws.cnn[0]`. With an FPN,
    /// every stage's lateral is added, upsampled (the spec's mode), into `fpn`. A first plain
    /// convolution reads the f32 image itself (its few channels would make widening
    /// patch by patch costly); otherwise the image is stored as `E` first.
    #[allow(clippy::type_complexity)]
    fn run_cnn(&self, cnn: &Cnn<E>, h: usize, w: usize, cin: usize, ws: &mut Workspace<E>, mut fpn: Option<(&Vec<pack::Linear<E>>, &mut Buf<E>)>) {
        let (k, th, up) = (&self.kern, &self.th, self.spec.refinement.fpn_upsample);
        // The largest activation: any stage's input or output, at the input's resolution.
        let mut max_px_c = 0;
        let (mut c, mut s) = (cin, 1);
        for &(ch, st) in &cnn.taps {
            max_px_c = max_px_c.max((h / s) * (w / s) * c.max(ch));
            c = ch;
            s = st;
        }
        for b in ws.cnn.iter_mut() {
            b.ensure(max_px_c);
        }
        let Workspace { img, cnn: bufs, lat, levels: lvl, conv: scratch, stage, .. } = ws;
        // FPN: the strides of the coarse sums started so far, `lvl[i]` at `1/strides[i]` (the
        // taps' strides only grow; a 33rd stride-2 resolution would be narrower than any image).
        let mut strides = [0usize; 32];
        let (mut nl, mut prev) = (0, 0);
        let [cur, t1, ds, nxt] = bufs;
        let direct_first = matches!(cnn.layers.first(), Some(Layer::Conv(_)));
        if !direct_first {
            E::store(k, &img[..h * w * cin], &mut cur[..h * w * cin]);
        }
        let (mut ch, mut cw) = (h, w);
        for (i, layer) in cnn.layers.iter().enumerate() {
            match layer {
                Layer::Conv(c) => {
                    if i == 0 && direct_first {
                        ops::conv(k, th, c, &img[..h * w * cin], ch, cw, nxt, None, c.relu, scratch);
                    } else {
                        ops::conv(k, th, c, cur, ch, cw, nxt, None, c.relu, scratch);
                    }
                    std::mem::swap(cur, nxt);
                    ch /= c.stride;
                    cw /= c.stride;
                }
                Layer::Residual(blocks) => {
                    for b in blocks {
                        let s = b.conv1.stride;
                        ops::conv(k, th, &b.conv1, cur, ch, cw, t1, None, true, scratch);
                        let short: &[E] = match &b.downsample {
                            Some(dc) => {
                                ops::conv(k, th, dc, cur, ch, cw, ds, None, false, scratch);
                                ds
                            }
                            None => cur,
                        };
                        ops::conv(k, th, &b.conv2, t1, ch / s, cw / s, nxt, Some(short), b.relu, scratch);
                        std::mem::swap(cur, nxt);
                        ch /= s;
                        cw /= s;
                    }
                }
            }
            if let Some((laterals, out)) = fpn.as_mut() {
                // Each stage's lateral goes into the sum of its resolution (the first one
                // there writes it); the sums are merged coarse to fine at the end, so the
                // full-resolution sum is written once and updated once, not once per stage.
                let l = &laterals[i];
                let (st, n) = (h / ch, ch * cw * l.n);
                let fresh = st != prev;
                prev = st;
                if fresh && st > 1 {
                    strides[nl] = st;
                    nl += 1;
                }
                let dst: &mut [E] = if st == 1 {
                    &mut out[..n]
                } else {
                    lvl[nl - 1].ensure(n);
                    &mut lvl[nl - 1][..n]
                };
                if fresh {
                    ops::linear(k, th, l, cur, l.k, ch * cw, dst, l.n, stage);
                } else {
                    lat.ensure(n);
                    ops::linear(k, th, l, cur, l.k, ch * cw, lat, l.n, stage);
                    ops::add_upsampled(k, th, dst, ch, cw, l.n, lat, 1, up, stage);
                }
            }
        }
        if let Some((laterals, out)) = fpn {
            let fc = laterals[0].n;
            for j in (1..nl).rev() {
                let (sf, sc) = (strides[j - 1], strides[j]);
                let (fine, coarse) = lvl.split_at_mut(j);
                ops::add_upsampled(k, th, &mut fine[j - 1][..(h / sf) * (w / sf) * fc], h / sf, w / sf, fc, &coarse[0], sc / sf, up, stage);
            }
            if nl > 0 {
                // No full-resolution stage wrote the output: it is the finest sum upsampled.
                if cnn.taps[0].1 > 1 {
                    out[..h * w * fc].fill(E::default());
                }
                ops::add_upsampled(k, th, &mut out[..h * w * fc], h, w, fc, &lvl[0], strides[0], up, stage);
            }
        }
    }

    /// Computes the target-only projections of an encoded image, once.
    pub fn prepare_target(&self, ws: &mut Workspace<E>, enc: &mut EncodedImage<E>) {
        if enc.target_ready {
            return;
        }
        let (k, th) = (&self.kern, &self.th);
        let s = &self.spec;
        let (d, heads) = (s.d_model(), s.latent.heads);
        let t = enc.tokens_len();
        if let Some(a) = &self.model.input_ca {
            ws.tk.ensure(t * d);
            ws.tv.ensure(t * d);
            ops::linear(k, th, &a.k, &enc.tokens, d, t, &mut ws.tk, d, &ws.stage);
            ops::slinear(k, th, &a.v, &enc.tokens, t, &mut ws.tv, &ws.stage);
            let (kl, vl) = ops::heads_len(k, t, d, heads);
            enc.in_kp.ensure(kl);
            enc.in_vp.ensure(vl);
            ops::pack_heads(k, th, &ws.tk, &ws.tv, t, d, heads, &mut enc.in_kp, &mut enc.in_vp);
        }
        if let Some(a) = &self.model.output_ca {
            enc.out_q.ensure(t * d);
            ops::linear(k, th, &a.q, &enc.tokens, d, t, &mut enc.out_q, d, &ws.stage);
        }
        enc.target_ready = true;
    }

    /// Matches one batch of at most L queries `(x, y)` (network pixels of the source).
    /// With `maps`, the `[Lq × T]` correspondence maps are written there too.
    pub fn match_batch(
        &self,
        ws: &mut Workspace<E>,
        source: &EncodedImage<E>,
        target: &mut EncodedImage<E>,
        queries: &[[usize; 2]],
        out: &mut BatchMatches,
        maps: Option<&mut [f32]>,
    ) -> Result<(), EngineError> {
        self.match_batch_unrefined(ws, source, target, queries, out, maps)?;
        self.refine_batch(ws, source, target, queries, out)
    }

    /// [`match_batch`](Self::match_batch) up to the refinement: each query's candidate
    /// cells (ranked by map logit) with their refined matches at their cell centres, for
    /// [`refine_batch`](Self::refine_batch) to refine, this batch's alone or gathered with
    /// others'.
    pub fn match_batch_unrefined(
        &self,
        ws: &mut Workspace<E>,
        source: &EncodedImage<E>,
        target: &mut EncodedImage<E>,
        queries: &[[usize; 2]],
        out: &mut BatchMatches,
        maps: Option<&mut [f32]>,
    ) -> Result<(), EngineError> {
        let s = &self.spec;
        let lq = queries.len();
        if lq == 0 || lq > s.latent.queries {
            return Err(EngineError::BatchSize { max: s.latent.queries, got: lq });
        }
        for &[x, y] in queries {
            if x >= source.width || y >= source.height {
                return Err(EngineError::QueryOutside { x, y, width: source.width, height: source.height });
            }
        }
        if self.model.refinement.is_some() && (source.refine_width == 0 || target.refine_width == 0) {
            return Err(EngineError::NotRefined);
        }
        // (The kernel writes the maps' rows unchecked.)
        if let Some(mp) = &maps {
            let t = target.tokens_len();
            if mp.len() < lq * t {
                return Err(EngineError::Maps { len: mp.len(), why: format!("{lq} queries need {} ({t} target cells each)", lq * t) });
            }
        }
        self.prepare_target(ws, target);
        let (k, th) = (&self.kern, &self.th);
        let (d, heads, eps) = (s.d_model(), s.latent.heads, s.latent.norm_eps as f32);
        let m = s.latent.latents;
        let n = m + lq;
        let t = target.tokens_len();
        let (_, sgw) = source.grid();
        for b in [&mut ws.x, &mut ws.q, &mut ws.k, &mut ws.v, &mut ws.att, &mut ws.tmp] {
            b.ensure(n * d);
        }
        // Latents, then the query descriptors.
        ws.x[..m * d].copy_from_slice(&self.model.latents);
        for (i, &[x, y]) in queries.iter().enumerate() {
            let cell = (y / TOKEN_STRIDE) * sgw + x / TOKEN_STRIDE;
            E::load(k, &source.tokens[cell * d..(cell + 1) * d], &mut ws.x[(m + i) * d..(m + i + 1) * d]);
        }
        if let Some(a) = &self.model.input_ca {
            ops::linear(k, th, &a.q, &ws.x, d, n, &mut ws.q, d, &ws.stage);
            (self.sk.attn_in)(k, th, &ws.q, n, d, heads, &target.in_kp, &target.in_vp, t, &mut ws.att, &ws.attn);
            self.attention_tail(a, ws, n, eps);
        }
        let (kl, vl) = ops::heads_len(k, n, d, heads);
        ws.kp.ensure(kl);
        ws.vp.ensure(vl);
        for a in &self.model.self_layers {
            ops::linear(k, th, &a.q, &ws.x, d, n, &mut ws.q, d, &ws.stage);
            ops::linear(k, th, &a.k, &ws.x, d, n, &mut ws.k, d, &ws.stage);
            ops::slinear(k, th, &a.v, &ws.x, n, &mut ws.v, &ws.stage);
            ops::pack_heads(k, th, &ws.k, &ws.v, n, d, heads, &mut ws.kp, &mut ws.vp);
            (self.sk.attn_self)(k, th, &ws.q, n, d, heads, &ws.kp, &ws.vp, n, &mut ws.att, &ws.attn);
            self.attention_tail(a, ws, n, eps);
        }
        // Output cross-attention: the target reads the latents; its output projection and
        // norm are fused with the packing of the correlation's panels, block by block.
        let nr = k.gemm.nr;
        ws.hp.ensure(packed_len(d, t, nr));
        match &self.model.output_ca {
            Some(a) => {
                ops::linear(k, th, &a.k, &ws.x, d, n, &mut ws.k, d, &ws.stage);
                ops::slinear(k, th, &a.v, &ws.x, n, &mut ws.v, &ws.stage);
                ops::pack_heads(k, th, &ws.k, &ws.v, n, d, heads, &mut ws.kp, &mut ws.vp);
                ws.tq.ensure(t * d);
                (self.sk.attn_out)(k, th, &target.out_q, t, d, heads, &ws.kp, &ws.vp, n, &mut ws.tq, &ws.attn);
                let hptr = SyncPtr::new(&mut ws.hp);
                let (tq, stage) = (&ws.tq, &ws.stage);
                th.run(t.div_ceil(ROWS), &|task, slot| {
                    let (r0, r1) = (task * ROWS, ((task + 1) * ROWS).min(t));
                    let rows = r1 - r0;
                    // SAFETY: ROWS is a multiple of nr, so the task owns the panels of
                    // rows r0..r1, and its slot's staging.
                    let buf = unsafe { stage.get(slot) };
                    let (hb, rest) = buf.split_at_mut(ROWS * d);
                    let (pb, lbuf) = rest.split_at_mut(ROWS * d);
                    let hb = &mut hb[..rows * d];
                    ops::slinear_rows(k, &a.o, &tq[r0 * d..r1 * d], rows, hb, lbuf);
                    ops::norm_rows(k, &a.norm1, hb, d, eps);
                    let len = packed_len(d, rows, nr);
                    let dst = unsafe { hptr.slice((r0 / nr) * d * nr, len) };
                    match E::as_f32_mut(dst) {
                        Some(df) => pack_b_transposed(df, hb, d, rows, d, nr),
                        None => {
                            pack_b_transposed(&mut pb[..len], hb, d, rows, d, nr);
                            E::store(k, &pb[..len], dst);
                        }
                    }
                });
            }
            None => {
                let hptr = SyncPtr::new(&mut ws.hp);
                let tokens = &target.tokens;
                th.run(t.div_ceil(ROWS), &|task, _| {
                    let (r0, r1) = (task * ROWS, ((task + 1) * ROWS).min(t));
                    let len = packed_len(d, r1 - r0, nr);
                    // SAFETY: as above.
                    let dst = unsafe { hptr.slice((r0 / nr) * d * nr, len) };
                    pack_b_transposed(dst, &tokens[r0 * d..], d, r1 - r0, d, nr);
                });
            }
        }
        if ws.best.len() < lq {
            ws.best.resize(lq, (0, 0.0));
        }
        let hp = Panels::new(&ws.hp, d, t, nr);
        // Re-ranking the map's top cells by their refinement needs the maps themselves.
        let kc = self.candidates_per_query();
        let mut own = std::mem::take(&mut ws.maps);
        let mut maps: Option<&mut [f32]> = match maps {
            Some(m) => Some(m),
            None if kc > 1 => {
                own.ensure(lq * t);
                Some(&mut own[..lq * t])
            }
            None => None,
        };
        ops::correlate_argmax(k, th, &ws.x[m * d..], lq, d, hp, s.head.scale as f32, &mut ws.best[..lq], maps.as_deref_mut(), &ws.attn);
        out.clear();
        let (_, tgw) = target.grid();
        for &(cell, score) in &ws.best[..lq] {
            out.cells.push(cell);
            out.scores.push(score);
            out.coarse.push(cell_centre(cell / tgw, cell % tgw));
        }
        let maps = maps.as_deref().filter(|_| kc > 1).map(|m| &m[..lq * t]);
        push_candidates(th, maps, t, target.grid(), kc, &mut ws.cand, out);
        out.refined.extend_from_slice(&out.coarse);
        ws.maps = own;
        Ok(())
    }

    /// Map cells each query keeps as refinement candidates (one without refinement).
    fn candidates_per_query(&self) -> usize {
        if self.model.refinement.is_some() { self.spec.refinement.candidates.max(1) } else { 1 }
    }

    /// `out` as [`match_batch_unrefined`](Self::match_batch_unrefined) would leave it for
    /// [`refine_batch`](Self::refine_batch) had its queries' maps (`maps`, one row of the
    /// target's cells a query) been these, made by the caller: the matcher's maps averaged
    /// over batch contexts. Each query's match is its map's best cell.
    pub fn candidates_from_maps(&self, ws: &mut Workspace<E>, target: &EncodedImage<E>, maps: &[f32], out: &mut BatchMatches) -> Result<(), EngineError> {
        let t = target.tokens_len();
        if t == 0 || maps.len() % t != 0 {
            let why = if t == 0 { "the target is not encoded".to_string() } else { format!("not whole rows of the target's {t} cells") };
            return Err(EngineError::Maps { len: maps.len(), why });
        }
        let kc = self.candidates_per_query();
        out.clear();
        push_candidates(&self.th, Some(maps), t, target.grid(), kc, &mut ws.cand, out);
        for c in out.candidates.iter().step_by(kc) {
            out.cells.push(c.cell);
            out.scores.push(c.score);
            out.coarse.push(c.coarse);
        }
        out.refined.extend_from_slice(&out.coarse);
        Ok(())
    }

    /// Refines `out`'s candidates as [`match_batch_unrefined`](Self::match_batch_unrefined)
    /// left them, `queries` being their queries (network pixels of the source), and ranks
    /// each query's by map logit + refinement logit, best first; each query's match is
    /// then its best. Any number of queries: the candidates of several batches gathered
    /// into one `out` are refined in one sweep over the target's features, which, sorted,
    /// then come from memory about once instead of once a batch (the window correlation is
    /// bound by memory). A window's result does not depend on the others: the same bits as
    /// batch by batch. Without refinement in the spec, nothing to do.
    pub fn refine_batch(&self, ws: &mut Workspace<E>, source: &EncodedImage<E>, target: &EncodedImage<E>, queries: &[[usize; 2]], out: &mut BatchMatches) -> Result<(), EngineError> {
        self.refine_batch_ranked(ws, source, target, queries, out, self.spec.refinement.rank_scale())
    }

    /// [`refine_batch`](Self::refine_batch) with the refinement logit weighted by `rank`
    /// in the ranking, not by `refinement.rank_scale` (the matcher's back passes:
    /// `refinement.back_rank_scale`).
    pub fn refine_batch_ranked(&self, ws: &mut Workspace<E>, source: &EncodedImage<E>, target: &EncodedImage<E>, queries: &[[usize; 2]], out: &mut BatchMatches, rank: f64) -> Result<(), EngineError> {
        if self.model.refinement.is_none() {
            return Ok(());
        }
        let (lq, per) = (queries.len(), out.per_query);
        if per == 0 || per > MAX_CANDIDATES || [out.cells.len(), out.scores.len(), out.coarse.len(), out.refined.len()].iter().any(|&n| n != lq) || out.candidates.len() != lq * per {
            return Err(EngineError::Candidates { queries: lq, per, cells: out.cells.len(), candidates: out.candidates.len() });
        }
        let max_norm = self.spec.refinement.argmax == sam_spec::WindowArgmax::MaxNorm;
        // (Norms missing: encoded by an engine of another spec.)
        if source.refine_width == 0 || target.refine_width == 0 || (max_norm && target.refine_inv.len() < target.refine_width * target.refine_height) {
            return Err(EngineError::NotRefined);
        }
        for &[x, y] in queries {
            if x >= source.width || y >= source.height {
                return Err(EngineError::QueryOutside { x, y, width: source.width, height: source.height });
            }
        }
        let s = &self.spec;
        let (k, th) = (&self.kern, &self.th);
        // Refinement features may be finer than the network input: queries and candidate
        // centres scaled to them (x · scale both ways, as `to_original`), the result
        // scaled back (a ratio of 1 leaves every value exact).
        let ratio = |e: &EncodedImage<E>| (e.refine_width as f32 / e.width as f32, e.refine_height as f32 / e.height as f32);
        let ((sx, sy), (tx, ty)) = (ratio(source), ratio(target));
        ws.fine_q.clear();
        ws.fine_c.clear();
        for (j, c) in out.candidates.iter().enumerate() {
            let [x, y] = queries[j / per];
            ws.fine_q.push([((x as f32 * sx).round() as usize).min(source.refine_width - 1), ((y as f32 * sy).round() as usize).min(source.refine_height - 1)]);
            ws.fine_c.push([c.coarse[0] * tx, c.coarse[1] * ty]);
        }
        let nc = out.candidates.len();
        ws.fine_r.resize(nc, [0.0; 2]);
        ws.fine_s.resize(nc, 0.0);
        ops::refine(k, th, &source.refine, &target.refine, source.refine_width, target.refine_width, target.refine_height,
            s.refinement.fpn_channels, s.refinement_window(tx.max(ty)), s.refinement.edge_snap, &ws.fine_q, &ws.fine_c, max_norm.then(|| &target.refine_inv[..]), &mut ws.fine_r, &mut ws.fine_s, &mut ws.fine_o, &ws.stage);
        let rs = rank as f32;
        ws.ranked.clear();
        for i in 0..lq {
            // Candidates by map logit + `refinement.rank_scale` x refinement logit, highest
            // first (a stable insertion sort: the first on ties).
            let logit = |j: usize| if per > 1 { out.candidates[j].score + rs * ws.fine_s[j] } else { 0.0 };
            let mut order = [0usize; MAX_CANDIDATES];
            for (n, j) in (i * per..(i + 1) * per).enumerate() {
                let mut p = n;
                while p > 0 && logit(order[p - 1]) < logit(j) {
                    order[p] = order[p - 1];
                    p -= 1;
                }
                order[p] = j;
            }
            for &j in &order[..per] {
                let r = ws.fine_r[j];
                ws.ranked.push(Candidate { refined: [r[0] / tx, r[1] / ty], ..out.candidates[j] });
            }
            let best = ws.ranked[i * per];
            (out.cells[i], out.scores[i], out.coarse[i], out.refined[i]) = (best.cell, best.score, best.coarse, best.refined);
        }
        std::mem::swap(&mut out.candidates, &mut ws.ranked);
        Ok(())
    }

    /// `x = norm1(x + o(att))`, then (with an MLP) `x = norm2(x + down(gelu(up(x))))`,
    /// fused per block of rows (all f32: `(M + L) × D`).
    fn attention_tail(&self, a: &Attention<E>, ws: &mut Workspace<E>, n: usize, eps: f32) {
        let (k, th) = (&self.kern, &self.th);
        let d = self.spec.d_model();
        ops::slinear(k, th, &a.o, &ws.att, n, &mut ws.tmp, &ws.stage);
        let xp = SyncPtr::new(&mut ws.x);
        let (tmp, mlp) = (&ws.tmp, &ws.mlp);
        let f = self.spec.latent.mlp_hidden;
        let gelu = self.spec.latent.activation == sam_spec::Activation::Gelu;
        th.run(n.div_ceil(ROWS), &|task, slot| {
            let (r0, r1) = (task * ROWS, ((task + 1) * ROWS).min(n));
            let rows = r1 - r0;
            // SAFETY: the task owns rows r0..r1 of x and its slot's scratch.
            let x = unsafe { xp.slice(r0 * d, rows * d) };
            for (v, o) in x.iter_mut().zip(&tmp[r0 * d..r1 * d]) {
                *v += o;
            }
            ops::norm_rows(k, &a.norm1, x, d, eps);
            if let Some(mm) = &a.mlp {
                let sc = unsafe { mlp.get(slot) };
                let (hbuf, ybuf) = sc.split_at_mut(ROWS * f);
                ops::slinear_rows(k, &mm.up, x, rows, hbuf, &mut []);
                if gelu {
                    (k.gelu)(&mut hbuf[..rows * f]);
                } else {
                    hbuf[..rows * f].iter_mut().for_each(|v| *v = v.max(0.0));
                }
                ops::slinear_rows(k, &mm.down, hbuf, rows, ybuf, &mut []);
                for (v, y) in x.iter_mut().zip(&ybuf[..rows * d]) {
                    *v += y;
                }
                ops::norm_rows(k, &mm.norm2, x, d, eps);
            }
        });
    }
}

/// Pixel position (network pixels) of token cell `(row, col)`: its centre.
pub fn cell_centre(row: usize, col: usize) -> [f32; 2] {
    let off = (TOKEN_STRIDE as f32 - 1.0) / 2.0;
    [(col * TOKEN_STRIDE) as f32 + off, (row * TOKEN_STRIDE) as f32 + off]
}
