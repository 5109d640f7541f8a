//! Training with candle autograd on the reference graph, as the paper's appendix does it:
//! the refinement CNN + FPN first and on its own (cross-entropy of its full-resolution
//! maps, constant learning rate), then the matcher (cross-entropy of the 1/4-resolution
//! correspondence maps at the ground-truth cell; linear warm-up then exponential decay),
//! its backbone initialised from the refinement CNN. Adam, one pair per step.
//!
//! Every step's pair is drawn from a generator seeded by `(seed, step)`, and checkpoints
//! hold the weights, BatchNorm statistics, Adam's moments and the step, so a resumed run
//! gives the same next loss as one that never stopped.

pub mod adam;
pub mod plot;
pub mod synth;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use sam_spec::Spec;

use crate::reference::{softmax, BnUpdates, Mode, Sam};
use crate::weights::{self, Weights};
use adam::Adam;
use synth::{make_pair, Pair, Photos};

const BN_MOMENTUM: f64 = 0.1;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// The refinement CNN + FPN alone.
    Refine,
    /// Everything but the refinement network.
    Match,
}

impl Phase {
    pub fn parse(s: &str) -> std::result::Result<Phase, String> {
        match s {
            "refine" => Ok(Phase::Refine),
            "match" => Ok(Phase::Match),
            _ => Err(format!("unknown phase `{s}` (refine, match)")),
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Refine => "refine",
            Phase::Match => "match",
        }
    }
    fn owns(self, name: &str) -> bool {
        name.starts_with("refinement.") == (self == Phase::Refine)
    }
}

/// Training settings. The defaults are ours (the paper trains 100 GPU-hours at 1e-4):
/// a short CPU run needs a larger peak rate and a shorter warm-up.
#[derive(Debug, Clone)]
pub struct Config {
    pub phase: Phase,
    pub seed: u64,
    pub width: usize,
    pub height: usize,
    /// Queries per batch (the spec's L).
    pub queries: usize,
    /// Batches of `queries` per pair in the matcher phase: they share the pair's CNN
    /// encodings, so more supervision costs only the latent stack again.
    pub query_batches: usize,
    /// Peak learning rate (constant in the refinement phase).
    pub lr: f64,
    pub warmup: u64,
    /// Steps over which the rate decays exponentially from `lr` to `lr_floor`.
    pub decay: u64,
    pub lr_floor: f64,
    /// Step at which warm-up and decay start (a warm restart when resuming past the first
    /// schedule's floor).
    pub restart: u64,
    /// The synthetic target's warp (see `synth::Warp`).
    pub warp: synth::Warp,
}

impl Config {
    pub fn new(phase: Phase) -> Config {
        Config {
            phase,
            seed: 0,
            width: 160,
            height: 128,
            queries: 256,
            query_batches: 1,
            lr: if phase == Phase::Refine { 1e-3 } else { 3e-4 },
            warmup: 500,
            decay: 30_000,
            lr_floor: 3e-5,
            restart: 0,
            warp: synth::Warp::default(),
        }
    }

    pub fn lr_at(&self, step: u64) -> f64 {
        match self.phase {
            Phase::Refine => self.lr,
            Phase::Match => {
                let step = step.saturating_sub(self.restart);
                if step < self.warmup {
                    self.lr * (step + 1) as f64 / self.warmup as f64
                } else {
                    let f = ((step - self.warmup) as f64 / self.decay.max(1) as f64).min(1.0);
                    self.lr * (self.lr_floor / self.lr).powf(f)
                }
            }
        }
    }
}

pub struct Trainer {
    pub spec: Spec,
    pub cfg: Config,
    varmap: VarMap,
    sam: Sam,
    adam: Adam,
    pub step: u64,
}

impl Trainer {
    /// A fresh run from `init` weights (seeded random when `None`).
    pub fn new(spec: &Spec, cfg: Config, init: Option<&Weights>) -> Result<Trainer> {
        let w = match init {
            Some(w) => w.clone(),
            None => weights::init(spec, cfg.seed),
        };
        let varmap = VarMap::new();
        {
            let mut data = varmap.data().lock().unwrap();
            for (name, (shape, values)) in &w.tensors {
                let t = Tensor::from_slice(values, shape.as_slice(), &Device::Cpu)?;
                data.insert(name.clone(), Var::from_tensor(&t)?);
            }
        }
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let sam = Sam::new(vb, spec)?;
        let trainable: Vec<(String, Var)> = {
            let data = varmap.data().lock().unwrap();
            let mut v: Vec<(String, Var)> = spec
                .schema()
                .into_iter()
                .filter(|t| t.trainable && cfg.phase.owns(&t.name))
                .map(|t| (t.name.clone(), data[&t.name].clone()))
                .collect();
            v.sort_by(|a, b| a.0.cmp(&b.0));
            v
        };
        let adam = Adam::new(trainable)?;
        Ok(Trainer { spec: spec.clone(), cfg, varmap, sam, adam, step: 0 })
    }

    /// The pair of a step: a pure function of the seed and the step.
    pub fn pair(&self, photos: &Photos, step: u64) -> Pair {
        let seed = self.cfg.seed ^ step.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0x5a5a;
        let n = match self.cfg.phase {
            Phase::Match => self.cfg.queries * self.cfg.query_batches.max(1),
            Phase::Refine => self.cfg.queries,
        };
        make_pair(&self.spec, photos, self.cfg.width, self.cfg.height, n, self.cfg.warp, seed)
    }

    /// The loss of one pair; BatchNorm statistics of the pass go to `bn`.
    pub fn loss(&self, pair: &Pair, bn: &BnUpdates) -> Result<Tensor> {
        let dev = Device::Cpu;
        let shape = (1, pair.channels, pair.height, pair.width);
        let src = Tensor::from_slice(&pair.source, shape, &dev)?;
        let tgt = Tensor::from_slice(&pair.target, shape, &dev)?;
        let (w, h) = (pair.width, pair.height);
        match self.cfg.phase {
            Phase::Match => {
                let es = self.sam.encode_mode(&src, Mode::Train(bn), false)?;
                let et = self.sam.encode_mode(&tgt, Mode::Train(bn), false)?;
                // The pair's queries are drawn at random, so consecutive chunks are the
                // shuffled batches inference runs.
                let maps = pair
                    .queries
                    .chunks(self.cfg.queries.max(1))
                    .map(|q| Ok(self.sam.match_batch(&es, &et, q, None)?.maps))
                    .collect::<Result<Vec<_>>>()?;
                let gw = w / sam_spec::TOKEN_STRIDE;
                let cells: Vec<u32> = pair
                    .truth
                    .iter()
                    .map(|&[u, v]| ((v as usize / sam_spec::TOKEN_STRIDE) * gw + u as usize / sam_spec::TOKEN_STRIDE) as u32)
                    .collect();
                cross_entropy(&Tensor::cat(&maps, 0)?, &cells)
            }
            Phase::Refine => {
                let r = self.sam.refiner().ok_or_else(|| candle_core::Error::Msg("the spec has no refinement".into()))?;
                let fs = r.features(&src, Mode::Train(bn))?;
                let ft = r.features(&tgt, Mode::Train(bn))?;
                let f = fs.dim(1)?;
                let flat = |t: &Tensor| -> Result<Tensor> { t.reshape((f, h * w))?.t()?.contiguous() };
                let (fs, ft) = (flat(&fs)?, flat(&ft)?);
                let qidx: Vec<u32> = pair.queries.iter().map(|&[x, y]| (y * w + x) as u32).collect();
                let desc = fs.index_select(&Tensor::from_vec(qidx, pair.queries.len(), &dev)?, 0)?;
                let logits = (desc.matmul(&ft.t()?)? * self.spec.refinement.scale)?;
                let px: Vec<u32> = pair
                    .truth
                    .iter()
                    .map(|&[u, v]| ((v.round() as usize).min(h - 1) * w + (u.round() as usize).min(w - 1)) as u32)
                    .collect();
                cross_entropy(&logits, &px)
            }
        }
    }

    /// One optimiser step on the step's pair; returns the loss before the update.
    pub fn train_step(&mut self, photos: &Photos) -> Result<f32> {
        let pair = self.pair(photos, self.step);
        self.step_on(&pair)
    }

    /// One optimiser step on a given pair; returns the loss before the update. Fails if
    /// any trained parameter got no gradient.
    pub fn step_on(&mut self, pair: &Pair) -> Result<f32> {
        let bn = BnUpdates::default();
        let loss = self.loss(pair, &bn)?;
        let grads = loss.backward()?;
        let missing = self.adam.missing(&grads);
        if !missing.is_empty() {
            candle_core::bail!("{} parameters got no gradient: {}", missing.len(), missing.join(", "));
        }
        self.adam.step(&grads, self.cfg.lr_at(self.step))?;
        self.update_bn(&bn)?;
        self.step += 1;
        loss.to_scalar::<f32>()
    }

    /// Fold the batch statistics into the running ones (averaging the images of the pair).
    fn update_bn(&self, bn: &BnUpdates) -> Result<()> {
        let mut acc: HashMap<String, (Tensor, Tensor, usize)> = HashMap::new();
        for (name, m, v) in bn.borrow().iter() {
            let e = acc.entry(name.clone()).or_insert_with(|| (m.zeros_like().unwrap(), v.zeros_like().unwrap(), 0));
            e.0 = (&e.0 + m)?;
            e.1 = (&e.1 + v)?;
            e.2 += 1;
        }
        let data = self.varmap.data().lock().unwrap();
        for (name, (m, v, n)) in acc {
            for (key, batch) in [("running_mean", m), ("running_var", v)] {
                let var = &data[&format!("{name}.{key}")];
                let new = ((var.as_tensor().detach() * (1.0 - BN_MOMENTUM))? + ((batch / n as f64)? * BN_MOMENTUM)?)?;
                var.set(&new)?;
            }
        }
        Ok(())
    }

    /// The current weights, in schema order and format.
    pub fn weights(&self) -> Result<Weights> {
        let data = self.varmap.data().lock().unwrap();
        let mut out = std::collections::BTreeMap::new();
        for t in self.spec.schema() {
            let v = data[&t.name].as_tensor().flatten_all()?.to_vec1::<f32>()?;
            out.insert(t.name.clone(), (t.shape.clone(), v));
        }
        Ok(Weights { tensors: out })
    }

    /// Weights, BatchNorm statistics, Adam moments and the step, as safetensors.
    pub fn save_checkpoint(&self, path: &Path) -> std::result::Result<(), String> {
        let w = self.weights().map_err(|e| e.to_string())?;
        let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = w.tensors.into_iter().map(|(n, (s, d))| (n, s, d)).collect();
        for (i, name) in self.adam.names.iter().enumerate() {
            for (kind, t) in [("m", &self.adam.m[i]), ("v", &self.adam.v[i])] {
                let d = t.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(|e| e.to_string())?;
                tensors.push((format!("adam.{kind}.{name}"), t.dims().to_vec(), d));
            }
        }
        let meta: HashMap<String, String> = [
            ("spec".to_string(), self.spec.name.clone()),
            ("phase".to_string(), self.cfg.phase.as_str().to_string()),
            ("step".to_string(), self.step.to_string()),
            ("adam_t".to_string(), self.adam.t.to_string()),
            ("seed".to_string(), self.cfg.seed.to_string()),
        ]
        .into();
        let out = weights::serialize_f32(tensors.iter().map(|(n, s, d)| (n.as_str(), s.as_slice(), d.as_slice())), meta)?;
        // Write then rename: a stop mid-write never leaves a torn checkpoint.
        let tmp = path.with_extension("tmp");
        std::fs::write(&tmp, out).map_err(|e| format!("{}: {e}", tmp.display()))?;
        std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Resume from a checkpoint written by [`save_checkpoint`](Self::save_checkpoint).
    pub fn resume(spec: &Spec, cfg: Config, path: &Path) -> std::result::Result<Trainer, String> {
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| e.to_string())?;
        let meta = meta.metadata().clone().unwrap_or_default();
        let get = |k: &str| meta.get(k).cloned().ok_or_else(|| format!("{}: checkpoint lacks `{k}`", path.display()));
        if get("phase")? != cfg.phase.as_str() {
            return Err(format!("{}: a `{}` checkpoint, not `{}`", path.display(), get("phase")?, cfg.phase.as_str()));
        }
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| e.to_string())?;
        let f32s = |name: &str| -> std::result::Result<(Vec<usize>, Vec<f32>), String> {
            let t = st.tensor(name).map_err(|e| format!("{name}: {e}"))?;
            Ok((t.shape().to_vec(), weights::to_f32(t.data())))
        };
        let mut w = std::collections::BTreeMap::new();
        for t in spec.schema() {
            w.insert(t.name.clone(), f32s(&t.name)?);
        }
        let mut tr = Trainer::new(spec, cfg, Some(&Weights { tensors: w })).map_err(|e| e.to_string())?;
        for i in 0..tr.adam.names.len() {
            let name = tr.adam.names[i].clone();
            for kind in ["m", "v"] {
                let (s, d) = f32s(&format!("adam.{kind}.{name}"))?;
                let t = Tensor::from_vec(d, s.as_slice(), &Device::Cpu).map_err(|e| e.to_string())?;
                if kind == "m" { tr.adam.m[i] = t } else { tr.adam.v[i] = t }
            }
        }
        tr.step = get("step")?.parse().map_err(|e| format!("step: {e}"))?;
        tr.adam.t = get("adam_t")?.parse().map_err(|e| format!("adam_t: {e}"))?;
        Ok(tr)
    }
}

/// Mean cross-entropy of `logits [n × classes]` at `target` (one class per row), one op with
/// its own backward (`(softmax − onehot) / n`): candle's fused softmax has no backward, and
/// its differentiable `log_softmax` is six ops over the maps.
pub fn cross_entropy(logits: &Tensor, target: &[u32]) -> Result<Tensor> {
    let (n, classes) = logits.dims2()?;
    if target.len() != n || target.iter().any(|&t| t as usize >= classes) {
        candle_core::bail!("cross_entropy: {} targets in 0..{classes} for {n} rows", target.len());
    }
    logits.contiguous()?.apply_op1(CrossEntropy { target: target.to_vec() })?.mean_all()
}

/// Per-row `logsumexp(x) − x[target]`.
struct CrossEntropy {
    target: Vec<u32>,
}

impl candle_core::CustomOp1 for CrossEntropy {
    fn name(&self) -> &'static str {
        "cross-entropy"
    }

    fn cpu_fwd(&self, s: &candle_core::CpuStorage, l: &candle_core::Layout) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (n, classes) = l.shape().dims2()?;
        let x = crate::reference::cpu_f32(s, l, "cross_entropy")?;
        let loss = x
            .chunks_exact(classes)
            .zip(&self.target)
            .map(|(row, &t)| softmax::logsumexp(row) - row[t as usize])
            .collect();
        Ok((candle_core::CpuStorage::F32(loss), candle_core::Shape::from(n)))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (_, classes) = x.dims2()?;
        let g = grad.detach().to_vec1::<f32>()?;
        let mut dx = x.detach().flatten_all()?.to_vec1::<f32>()?;
        for ((row, &t), &gr) in dx.chunks_exact_mut(classes).zip(&self.target).zip(&g) {
            softmax::softmax_row(row);
            row.iter_mut().for_each(|v| *v *= gr);
            row[t as usize] -= gr;
        }
        Ok(Some(Tensor::from_vec(dx, x.shape(), x.device())?))
    }
}
