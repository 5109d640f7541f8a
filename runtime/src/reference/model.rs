//! The whole SAM graph in candle, stage by stage, with every intermediate reachable.

use candle_core::{bail, DType, Device, Result, Tensor, D};
use candle_nn::VarBuilder;
use sam_spec::{Layout, Spec, WindowArgmax, TOKEN_STRIDE};

use super::attention::AttentionBlock;
use super::cnn::{Cnn, Fpn, Mode};
use super::linear::Linear;

// The pixel conventions (cell centres, window centres) are the engine's: one definition.
pub use crate::engine::cell_centre;
use crate::engine::ops::window_centre;

/// SuperGlue-style MLP positional encoding of the token grid.
#[derive(Debug, Clone)]
pub struct PositionalEncoding {
    layers: Vec<Linear>,
}

impl PositionalEncoding {
    pub fn new(vb: VarBuilder, spec: &Spec) -> Result<Self> {
        let vb = vb.pp("layers");
        let mut widths = vec![2];
        widths.extend(&spec.positional.hidden);
        widths.push(spec.positional.channels);
        let layers = widths
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let v = vb.pp(i);
                Ok(Linear::new(v.get((w[1], w[0]), "weight")?, v.get(w[1], "bias")?))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers })
    }

    /// Normalised (x, y) of every cell of an `h × w` token grid of a `width × height`
    /// network input: `(p - (W/2, H/2)) / (0.7 max(W, H))`, row-major, `[h·w, 2]`.
    pub fn grid(h: usize, w: usize, width: usize, height: usize, device: &Device) -> Result<Tensor> {
        let (cx, cy) = (width as f32 / 2.0, height as f32 / 2.0);
        let s = 0.7 * width.max(height) as f32;
        let mut v = Vec::with_capacity(h * w * 2);
        for r in 0..h {
            for c in 0..w {
                let [x, y] = cell_centre(r, c);
                v.push((x - cx) / s);
                v.push((y - cy) / s);
            }
        }
        Tensor::from_vec(v, (h * w, 2), device)
    }

    /// `xy`: `[N, 2]` normalised positions → `[N, channels]`.
    pub fn forward(&self, xy: &Tensor) -> Result<Tensor> {
        let mut x = xy.clone();
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(&x)?;
            if i + 1 < n {
                x = x.relu()?;
            }
        }
        Ok(x)
    }
}

/// The coefficients of every attention layer, `[heads, Nq, Nk]` each.
#[derive(Debug, Clone)]
pub struct Coefficients {
    pub input_ca: Option<Tensor>,
    pub self_layers: Vec<Tensor>,
    pub output_ca: Option<Tensor>,
}

/// What the latent stack produces.
#[derive(Debug, Clone)]
pub struct StackOutput {
    /// Latent vectors `[M + Lq, D]`: `layers[0]` is the input (learned latents then query
    /// descriptors), then one entry after the input cross-attention and one per
    /// self-attention layer.
    pub layers: Vec<Tensor>,
    /// The final query descriptors `h^(S)`, `[Lq, D]`.
    pub queries: Tensor,
    /// The target tokens after the output cross-attention, `[T, D]` (the raw target tokens
    /// when the spec has no output cross-attention).
    pub target_out: Tensor,
    pub coefficients: Coefficients,
}

#[derive(Debug, Clone)]
pub struct LatentStack {
    latents: Option<Tensor>,
    input_ca: Option<AttentionBlock>,
    self_layers: Vec<AttentionBlock>,
    output_ca: Option<AttentionBlock>,
}

impl LatentStack {
    pub fn new(vb: VarBuilder, spec: &Spec) -> Result<Self> {
        let lat = &spec.latent;
        let latents = if lat.latents > 0 { Some(vb.get((lat.latents, spec.d_model()), "latents")?) } else { None };
        let input_ca =
            if lat.input_cross_attention { Some(AttentionBlock::new(vb.pp("input_ca"), spec, true)?) } else { None };
        let self_layers = (0..lat.self_layers)
            .map(|s| AttentionBlock::new(vb.pp("self").pp(s), spec, true))
            .collect::<Result<Vec<_>>>()?;
        let output_ca = if lat.output_cross_attention {
            Some(AttentionBlock::new(vb.pp("output_ca"), spec, false)?)
        } else {
            None
        };
        Ok(Self { latents, input_ca, self_layers, output_ca })
    }

    pub fn latents(&self) -> Option<&Tensor> {
        self.latents.as_ref()
    }

    /// `queries`: `[Lq, D]` source descriptors; `target`: `[T, D]` target tokens.
    pub fn forward(&self, queries: &Tensor, target: &Tensor, held: Option<&Coefficients>) -> Result<StackOutput> {
        let x0 = match &self.latents {
            Some(l) => Tensor::cat(&[l, queries], 0)?,
            None => queries.clone(),
        };
        self.forward_latents(&x0, target, held)
    }

    /// As [`forward`](Self::forward), from the full latent set `x0 = [latents; queries]`.
    pub fn forward_latents(&self, x0: &Tensor, target: &Tensor, held: Option<&Coefficients>) -> Result<StackOutput> {
        let m = self.latents.as_ref().map_or(0, |l| l.dim(0).unwrap_or(0));
        let mut layers = vec![x0.clone()];
        let mut x = x0.clone();
        let mut input_coeff = None;
        if let Some(ca) = &self.input_ca {
            let (y, c) = ca.forward(&x, target, held.and_then(|h| h.input_ca.as_ref()))?;
            x = y;
            input_coeff = Some(c);
            layers.push(x.clone());
        }
        let mut self_coeffs = Vec::with_capacity(self.self_layers.len());
        for (s, layer) in self.self_layers.iter().enumerate() {
            let (y, c) = layer.forward(&x, &x, held.and_then(|h| h.self_layers.get(s)))?;
            x = y;
            self_coeffs.push(c);
            layers.push(x.clone());
        }
        let (target_out, output_coeff) = match &self.output_ca {
            Some(ca) => {
                let (y, c) = ca.forward(target, &x, held.and_then(|h| h.output_ca.as_ref()))?;
                (y, Some(c))
            }
            None => (target.clone(), None),
        };
        let n = x.dim(0)?;
        Ok(StackOutput {
            queries: x.narrow(0, m, n - m)?,
            layers,
            target_out,
            coefficients: Coefficients { input_ca: input_coeff, self_layers: self_coeffs, output_ca: output_coeff },
        })
    }
}

/// Features of one image: what is computed once per image, whatever the queries.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// Network input size.
    pub width: usize,
    pub height: usize,
    /// Backbone features `[1, C_vis, h, w]`.
    pub features: Tensor,
    /// Positional encodings of the token grid `[h·w, C_pe]`.
    pub positional: Tensor,
    /// Tokens `[h·w, D]`: `[visual | positional]`, or their sum in the add layout.
    pub tokens: Tensor,
    /// Refinement features `[1, F, height, width]` (when the spec refines), or at the
    /// refinement input's own size after [`Sam::refine_from`].
    pub refinement: Option<Tensor>,
}

impl Encoded {
    pub fn grid(&self) -> (usize, usize) {
        (self.height / TOKEN_STRIDE, self.width / TOKEN_STRIDE)
    }
}

/// One batch of matches and every intermediate.
#[derive(Debug, Clone)]
pub struct Outputs {
    /// Query descriptors extracted from the source tokens `[Lq, D]`.
    pub descriptors: Tensor,
    pub stack: StackOutput,
    /// Correspondence maps `[Lq, T]`, `scale · <h_i, H_out[t]>`.
    pub maps: Tensor,
    /// Argmax cell of each map (row-major index into the target token grid).
    pub cells: Vec<usize>,
    /// Coarse matches: the argmax cell's centre, network pixels (x, y).
    pub coarse: Vec<[f32; 2]>,
    /// Window correlation maps `[Lq, window²]` (masked outside the image) when refining.
    pub window_maps: Option<Tensor>,
    /// What the window's argmax ranks (`[Lq, window²]`): the maps, or the max-norm's scores.
    pub window_ranks: Option<Tensor>,
    /// Refined matches, network pixels (x, y); the coarse ones without refinement.
    pub refined: Vec<[f32; 2]>,
    /// Each query's refinement candidates (cell, refined match), best (map logit + window
    /// logit) first; the match above alone with one candidate or no refinement.
    pub candidates: Vec<Vec<(usize, [f32; 2])>>,
}

/// The refinement head: per query, the source FPN descriptor at the query pixel against the
/// target FPN features in a window around the coarse match.
#[derive(Debug, Clone)]
pub struct Refiner {
    cnn: Cnn,
    fpn: Fpn,
    scale: f64,
    argmax: WindowArgmax,
    snap: usize,
}

/// Masked scores: far below any real score, finite so that softmax stays defined.
const MASKED: f32 = -1e30;

impl Refiner {
    pub fn new(vb: VarBuilder, spec: &Spec) -> Result<Self> {
        let cnn_spec = spec.refinement_cnn();
        let r = &spec.refinement;
        Ok(Self {
            cnn: Cnn::new(vb.pp("cnn"), cnn_spec, spec.input.color.channels())?,
            fpn: Fpn::new(vb.pp("fpn"), cnn_spec, r.fpn_channels, r.fpn_upsample)?,
            scale: r.scale,
            argmax: r.argmax,
            snap: r.edge_snap,
        })
    }

    pub fn features(&self, image: &Tensor, mode: Mode) -> Result<Tensor> {
        let (_, _, h, w) = image.dims4()?;
        let taps = self.cnn.forward_taps_mode(image, mode)?;
        self.fpn.forward(&taps, h, w)
    }

    /// Returns the window maps `[Lq, window²]`, the scores their argmax is taken over (the
    /// maps, or with the max-norm argmax each dot over the larger of the query's and the
    /// pixel's norms, times the scale), the refined pixel of each query, in windows of
    /// side `window` (odd: the spec's, or scaled for finer features), and each window's
    /// logit `[Lq]`: its best score on the dot's scale (the max-norm's times `|q|`).
    pub fn refine(
        &self,
        source: &Tensor,
        target: &Tensor,
        queries: &[[usize; 2]],
        coarse: &[[f32; 2]],
        window: usize,
    ) -> Result<(Tensor, Tensor, Vec<[f32; 2]>, Tensor)> {
        let (_, f, h, w) = target.dims4()?;
        let flat = |t: &Tensor| -> Result<Tensor> { t.reshape((f, h * w))?.t()?.contiguous() };
        let (src, tgt) = (flat(source)?, flat(target)?);
        let r = (window / 2) as isize;
        let ww = window * window;
        let mut idx = Vec::with_capacity(queries.len() * ww);
        let mut mask = Vec::with_capacity(queries.len() * ww);
        for &c in coarse {
            let [cx, cy] = window_centre(c, w, h, r as usize, self.snap);
            for dy in -r..=r {
                for dx in -r..=r {
                    let (x, y) = (cx as isize + dx, cy as isize + dy);
                    let inside = x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h;
                    idx.push(if inside { (y as usize * w + x as usize) as u32 } else { 0 });
                    mask.push(if inside { 0.0 } else { MASKED });
                }
            }
        }
        let dev = target.device();
        let lq = queries.len();
        let idx = Tensor::from_vec(idx, lq * ww, dev)?;
        let mask = Tensor::from_vec(mask, (lq, ww), dev)?;
        let qidx: Vec<u32> = queries.iter().map(|&[x, y]| (y * w + x) as u32).collect();
        let qidx = Tensor::from_vec(qidx, lq, dev)?;
        let win = tgt.index_select(&idx, 0)?.reshape((lq, ww, f))?;
        let desc = src.index_select(&qidx, 0)?.unsqueeze(2)?; // [lq, f, 1]
        let dots = win.matmul(&desc)?.squeeze(2)?;
        let maps = ((&dots * self.scale)? + &mask)?;
        let (ranks, logits) = match self.argmax {
            WindowArgmax::Dot => (maps.clone(), maps.max(D::Minus1)?),
            WindowArgmax::MaxNorm => {
                let inv = |t: &Tensor| -> Result<Tensor> { t.sqr()?.sum(D::Minus1)?.sqrt()?.clamp(f32::MIN_POSITIVE, f32::MAX)?.recip() };
                let (it, iq) = (inv(&win)?, inv(&desc.squeeze(2)?)?.unsqueeze(1)?);
                let ranks = (((dots * it.broadcast_minimum(&iq)?)? * self.scale)? + mask)?;
                let logits = ranks.max_keepdim(D::Minus1)?.broadcast_div(&iq)?.squeeze(1)?;
                (ranks, logits)
            }
        };
        let best: Vec<u32> = ranks.argmax(D::Minus1)?.to_vec1()?;
        let refined = best
            .iter()
            .zip(coarse)
            .map(|(&b, &c)| {
                let [cx, cy] = window_centre(c, w, h, r as usize, self.snap);
                let (dy, dx) = ((b as usize / window) as isize - r, (b as usize % window) as isize - r);
                [(cx as isize + dx) as f32, (cy as isize + dy) as f32]
            })
            .collect();
        Ok((maps, ranks, refined, logits))
    }
}

/// The `k` highest cells of one map, none in or beside (3×3) a higher one taken before.
fn greedy_top(row: &[f32], gh: usize, gw: usize, k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..gh * gw).collect();
    // Stable: equal scores keep the lower index first.
    order.sort_by(|&a, &b| row[b].total_cmp(&row[a]));
    let mut taken: Vec<usize> = Vec::with_capacity(k);
    for c in order {
        if taken.len() == k {
            break;
        }
        let near = |o: &usize| (o / gw).abs_diff(c / gw) <= 1 && (o % gw).abs_diff(c % gw) <= 1;
        if !taken.iter().any(near) {
            taken.push(c);
        }
    }
    taken
}

/// The SAM matcher graph.
#[derive(Debug, Clone)]
pub struct Sam {
    spec: Spec,
    backbone: Cnn,
    positional: PositionalEncoding,
    stack: LatentStack,
    refiner: Option<Refiner>,
    device: Device,
}

impl Sam {
    pub fn new(vb: VarBuilder, spec: &Spec) -> Result<Self> {
        let cin = spec.input.color.channels();
        Ok(Self {
            spec: spec.clone(),
            backbone: Cnn::new(vb.pp("backbone"), &spec.backbone, cin)?,
            positional: PositionalEncoding::new(vb.pp("positional"), spec)?,
            stack: LatentStack::new(vb.pp("latent"), spec)?,
            refiner: if spec.refinement.enabled { Some(Refiner::new(vb.pp("refinement"), spec)?) } else { None },
            device: vb.device().clone(),
        })
    }

    pub fn spec(&self) -> &Spec {
        &self.spec
    }
    pub fn stack(&self) -> &LatentStack {
        &self.stack
    }
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// An image tensor `[1, C, H, W]` from normalised planes.
    pub fn image_tensor(&self, data: &[f32], channels: usize, height: usize, width: usize) -> Result<Tensor> {
        Tensor::from_slice(data, (1, channels, height, width), &self.device)
    }

    pub fn refiner(&self) -> Option<&Refiner> {
        self.refiner.as_ref()
    }

    /// Everything that depends on one image only.
    pub fn encode(&self, image: &Tensor) -> Result<Encoded> {
        self.encode_mode(image, Mode::Eval, true)
    }

    /// [`encode`](Self::encode) with a BatchNorm mode; `refine: false` skips the
    /// refinement CNN (training the matcher does not need it).
    pub fn encode_mode(&self, image: &Tensor, mode: Mode, refine: bool) -> Result<Encoded> {
        let (_, c, height, width) = image.dims4()?;
        let div = self.spec.input.divisible_by;
        if c != self.spec.input.color.channels() || height % div != 0 || width % div != 0 {
            bail!("image tensor {c}x{height}x{width} does not fit the spec (channels {}, sides divisible by {div})",
                self.spec.input.color.channels());
        }
        let features = self.backbone.forward(image, mode)?;
        let (_, cv, h, w) = features.dims4()?;
        let grid = PositionalEncoding::grid(h, w, width, height, &self.device)?;
        let positional = self.positional.forward(&grid)?;
        let visual = features.reshape((cv, h * w))?.t()?;
        let tokens = match self.spec.tokens.layout {
            Layout::Concat => Tensor::cat(&[&visual, &positional], 1)?,
            Layout::Add => (visual + &positional)?,
        }
        .contiguous()?;
        let refinement = match (&self.refiner, refine) {
            (Some(r), true) => Some(r.features(image, mode)?),
            _ => None,
        };
        Ok(Encoded { width, height, features, positional, tokens, refinement })
    }

    /// Replaces an encoding's refinement features with those of `image`, the same
    /// picture prepared at the refinement's own size (`Spec::refinement_size`).
    pub fn refine_from(&self, enc: &mut Encoded, image: &Tensor) -> Result<()> {
        let (_, _, height, width) = image.dims4()?;
        if height < enc.height || width < enc.width || height % self.spec.input.divisible_by != 0 || width % self.spec.input.divisible_by != 0 {
            bail!("refinement input {width}x{height} is smaller than the network input {}x{} or not divisible", enc.width, enc.height);
        }
        if let Some(r) = &self.refiner {
            enc.refinement = Some(r.features(image, Mode::Eval)?);
        }
        Ok(())
    }

    /// Source descriptors at query pixels `(x, y)` (network input pixels, integers).
    pub fn descriptors(&self, source: &Encoded, queries: &[[usize; 2]]) -> Result<Tensor> {
        let (_, w) = source.grid();
        let mut idx = Vec::with_capacity(queries.len());
        for &[x, y] in queries {
            if x >= source.width || y >= source.height {
                bail!("query ({x}, {y}) is outside the {}x{} network input", source.width, source.height);
            }
            idx.push(((y / TOKEN_STRIDE) * w + x / TOKEN_STRIDE) as u32);
        }
        let idx = Tensor::from_vec(idx, queries.len(), &self.device)?;
        source.tokens.index_select(&idx, 0)
    }

    /// Match one batch of at most L queries; `held` replays given attention coefficients.
    pub fn match_batch(
        &self,
        source: &Encoded,
        target: &Encoded,
        queries: &[[usize; 2]],
        held: Option<&Coefficients>,
    ) -> Result<Outputs> {
        if queries.is_empty() || queries.len() > self.spec.latent.queries {
            bail!("a batch has 1 to {} queries, got {}", self.spec.latent.queries, queries.len());
        }
        let descriptors = self.descriptors(source, queries)?;
        let stack = self.stack.forward(&descriptors, &target.tokens, held)?;
        let maps = (stack.queries.matmul(&stack.target_out.t()?)? * self.spec.head.scale)?;
        let cells: Vec<usize> = maps.argmax(D::Minus1)?.to_dtype(DType::U32)?.to_vec1::<u32>()?
            .into_iter().map(|c| c as usize).collect();
        let (_, tw) = target.grid();
        let coarse: Vec<[f32; 2]> = cells.iter().map(|&c| cell_centre(c / tw, c % tw)).collect();
        let (window_maps, refined, cells, coarse, candidates) = match (&self.refiner, &source.refinement, &target.refinement) {
            (Some(r), Some(fs), Some(ft)) => {
                let (_, _, sh, sw) = fs.dims4()?;
                let (_, _, th, tw_) = ft.dims4()?;
                // Finer features of their own (`refine_from`): queries and candidate centres
                // scaled to them, the refined matches scaled back.
                let (rx, ry) = (sw as f32 / source.width as f32, sh as f32 / source.height as f32);
                let (tx, ty) = (tw_ as f32 / target.width as f32, th as f32 / target.height as f32);
                let (gh, _) = target.grid();
                // Candidates: the argmax, or the map's best cells with none beside another.
                let k = self.spec.refinement.candidates;
                let rows: Vec<Vec<f32>> = if k > 1 { maps.to_vec2()? } else { vec![] };
                let cand: Vec<Vec<usize>> = if k > 1 { rows.iter().map(|row| greedy_top(row, gh, tw, k)).collect() } else { cells.iter().map(|&c| vec![c]).collect() };
                let mut q = Vec::new();
                let mut c = Vec::new();
                for (i, cs) in cand.iter().enumerate() {
                    let [x, y] = queries[i];
                    for &cell in cs {
                        q.push([((x as f32 * rx).round() as usize).min(sw - 1), ((y as f32 * ry).round() as usize).min(sh - 1)]);
                        let [cx, cy] = cell_centre(cell / tw, cell % tw);
                        c.push([cx * tx, cy * ty]);
                    }
                }
                let (m, rk, p, best) = r.refine(fs, ft, &q, &c, self.spec.refinement_window(tx.max(ty)))?;
                // The window logits carry `refinement.scale`; the ranking weighs them by
                // `rank_scale` (1 where it is absent: the same bits as before it existed).
                let rw = (self.spec.refinement.rank_scale() / self.spec.refinement.scale) as f32;
                let best: Vec<f32> = best.to_vec1()?;
                // Per query, the candidates by map logit + window logit, highest first (a
                // stable sort: the first on ties).
                // The kept candidate's window map (its index among all windows) per query.
                let (mut pick, mut ranked, mut j0) = (Vec::new(), Vec::<Vec<(usize, [f32; 2])>>::new(), 0);
                for (i, cs) in cand.iter().enumerate() {
                    let mut js: Vec<usize> = (j0..j0 + cs.len()).collect();
                    if k > 1 {
                        js.sort_by(|&a, &b| (rows[i][cs[b - j0]] + rw * best[b]).total_cmp(&(rows[i][cs[a - j0]] + rw * best[a])));
                    }
                    pick.push(js[0] as u32);
                    ranked.push(js.iter().map(|&j| (cs[j - j0], [p[j][0] / tx, p[j][1] / ty])).collect());
                    j0 += cs.len();
                }
                let idx = Tensor::from_vec(pick, ranked.len(), m.device())?;
                let cells: Vec<usize> = ranked.iter().map(|r| r[0].0).collect();
                let coarse = cells.iter().map(|&c| cell_centre(c / tw, c % tw)).collect();
                let refined = ranked.iter().map(|r| r[0].1).collect();
                (Some((m.index_select(&idx, 0)?, rk.index_select(&idx, 0)?)), refined, cells, coarse, ranked)
            }
            _ => {
                let ranked = cells.iter().zip(&coarse).map(|(&c, &x)| vec![(c, x)]).collect();
                (None, coarse.clone(), cells, coarse, ranked)
            }
        };
        let (window_maps, window_ranks) = window_maps.unzip();
        Ok(Outputs { descriptors, stack, maps, cells, coarse, window_maps, window_ranks, refined, candidates })
    }

    /// Source and target images `[1, C, H, W]` and one batch of queries.
    pub fn forward(&self, source: &Tensor, target: &Tensor, queries: &[[usize; 2]]) -> Result<(Encoded, Encoded, Outputs)> {
        let s = self.encode(source)?;
        let t = self.encode(target)?;
        let o = self.match_batch(&s, &t, queries, None)?;
        Ok((s, t, o))
    }
}
