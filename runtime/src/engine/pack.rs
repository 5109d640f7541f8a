//! Weights packed once for the chosen kernels: GEMM panels, BatchNorm folded into the
//! convolutions, the attention scale folded into the query projection.

use sam_spec::{Cnn as CnnSpec, Layout, Mask, NormKind, Spec, Stage, BLOCK_NAMES};

use crate::kernels::bf16::Bf16Panels;
use crate::kernels::{pack_b, pack_b_transposed, packed_len, Buf, Elem, Panels};
use crate::weights::Weights;

const BN_EPS: f32 = 1e-5;

fn get<'a>(w: &'a Weights, name: &str) -> &'a [f32] {
    // The weights were checked against the schema, which names every tensor read here.
    &w.tensors.get(name).unwrap_or_else(|| panic!("schema-checked weights lack {name}")).1
}

/// `y = x Wᵀ + b` with W packed as `Bᵀ` panels of the storage type (biases stay f32).
#[derive(Debug, Clone)]
pub struct Linear<W = f32> {
    pub packed: Buf<W>,
    pub k: usize,
    pub n: usize,
    pub nr: usize,
    pub bias: Vec<f32>,
    /// The weights as bf16 pairs, with `EngineOptions::bf16_products` (then `packed` is
    /// empty: the layer multiplies in bf16 alone).
    pub bf16: Option<Bf16Panels>,
}

impl<W: Elem> Linear<W> {
    /// From a row-major `[n × k]` weight.
    pub fn new(w: &[f32], bias: Vec<f32>, n: usize, k: usize, nr: usize) -> Self {
        let mut packed = vec![0.0; packed_len(k, n, nr)];
        pack_b_transposed(&mut packed, w, k, n, k, nr);
        Linear::from_packed(&packed, k, n, nr, bias)
    }

    /// From f32 panels, rounded to the storage type once.
    pub fn from_packed(packed: &[f32], k: usize, n: usize, nr: usize, bias: Vec<f32>) -> Self {
        Linear { packed: packed.iter().map(|&v| W::from_f32(v)).collect(), k, n, nr, bias, bf16: None }
    }

    pub fn load(w: &Weights, p: &str, nr: usize, scale: f32) -> Self {
        let weight: Vec<f32> = get(w, &format!("{p}.weight")).iter().map(|v| v * scale).collect();
        let bias: Vec<f32> = get(w, &format!("{p}.bias")).iter().map(|v| v * scale).collect();
        let n = bias.len();
        Linear::new(&weight, bias, n, weight.len() / n, nr)
    }

    pub fn panels(&self) -> Panels<'_, W> {
        Panels::new(&self.packed, self.k, self.n, self.nr)
    }

    /// Repacks the weights as bf16 pairs (from the stored values: f16 ones are rounded
    /// twice) and drops the panels.
    pub fn use_bf16(&mut self) {
        let p = &self.packed;
        self.bf16 = Some(Bf16Panels::from_panels(|i| p[i].to_f32(), self.k, self.n, self.nr));
        self.packed = Buf::new();
    }
}

/// One output half of a structured linear layer: the kept input blocks side by side.
#[derive(Debug, Clone)]
pub struct SBlock<W = f32> {
    pub lin: Linear<W>,
    /// First input column read (0, or the visual width when only the positional half is read).
    pub in_off: usize,
    pub out_off: usize,
}

/// A structured linear layer: per output half, one GEMM over the input halves its mask
/// keeps. Positional outputs under `[[1,1],[0,1]]` read columns `in_v..` only.
#[derive(Debug, Clone)]
pub struct SLinear<W = f32> {
    pub halves: Vec<SBlock<W>>,
    pub out: usize,
    pub inp: usize,
}

impl<W: Elem> SLinear<W> {
    pub fn load(w: &Weights, p: &str, mask: &Mask, out: [usize; 2], inp: [usize; 2], nr: usize) -> Self {
        let bias = get(w, &format!("{p}.bias"));
        let mut halves = Vec::new();
        for o in 0..2 {
            let kept: Vec<usize> = (0..2).filter(|&i| mask[o][i] == 1).collect();
            // Contiguous inputs only: both halves, or one of them.
            let k: usize = kept.iter().map(|&i| inp[i]).sum();
            let mut dense = vec![0.0; out[o] * k];
            let mut col = 0;
            for &i in &kept {
                let blk = get(w, &format!("{p}.{}", BLOCK_NAMES[o][i]));
                for r in 0..out[o] {
                    dense[r * k + col..r * k + col + inp[i]].copy_from_slice(&blk[r * inp[i]..(r + 1) * inp[i]]);
                }
                col += inp[i];
            }
            let out_off = if o == 0 { 0 } else { out[0] };
            let b = bias[out_off..out_off + out[o]].to_vec();
            let in_off = if kept == [1] { inp[0] } else { 0 };
            halves.push(SBlock { lin: Linear::new(&dense, b, out[o], k, nr), in_off, out_off });
        }
        SLinear { halves, out: out[0] + out[1], inp: inp[0] + inp[1] }
    }
}

#[derive(Debug, Clone)]
pub enum NormW {
    Split { vis: (Vec<f32>, Vec<f32>), pos: (Vec<f32>, Vec<f32>) },
    Full { w: Vec<f32>, b: Vec<f32> },
}

impl NormW {
    pub fn load(w: &Weights, p: &str, kind: NormKind) -> Self {
        let pair = |q: &str| (get(w, &format!("{q}.weight")).to_vec(), get(w, &format!("{q}.bias")).to_vec());
        match kind {
            NormKind::Split => NormW::Split { vis: pair(&format!("{p}.vis")), pos: pair(&format!("{p}.pos")) },
            NormKind::Full => {
                let (w, b) = pair(p);
                NormW::Full { w, b }
            }
        }
    }
}

#[derive(Debug, Clone)]
pub struct Mlp<W = f32> {
    pub up: SLinear<W>,
    pub down: SLinear<W>,
    pub norm2: NormW,
}

#[derive(Debug, Clone)]
pub struct Attention<W = f32> {
    /// Query projection with `1/sqrt(dh)` folded in.
    pub q: Linear<W>,
    pub k: Linear<W>,
    pub v: SLinear<W>,
    pub o: SLinear<W>,
    pub norm1: NormW,
    pub mlp: Option<Mlp<W>>,
}

impl<W: Elem> Attention<W> {
    pub fn load(w: &Weights, p: &str, spec: &Spec, with_mlp: bool, nr: usize) -> Self {
        let d = spec.d_model();
        let st = &spec.structure;
        let h = [d / 2, d / 2];
        let qscale = 1.0 / (spec.head_dim() as f32).sqrt();
        let mlp = with_mlp.then(|| {
            let f = spec.latent.mlp_hidden;
            Mlp {
                up: SLinear::load(w, &format!("{p}.mlp.up"), &st.mlp_up, [f / 2, f / 2], h, nr),
                down: SLinear::load(w, &format!("{p}.mlp.down"), &st.mlp_down, h, [f / 2, f / 2], nr),
                norm2: NormW::load(w, &format!("{p}.norm2"), st.norm),
            }
        });
        Attention {
            q: Linear::load(w, &format!("{p}.q"), nr, qscale),
            k: Linear::load(w, &format!("{p}.k"), nr, 1.0),
            v: SLinear::load(w, &format!("{p}.v"), &st.value, h, h, nr),
            o: SLinear::load(w, &format!("{p}.o"), &st.output, h, h, nr),
            norm1: NormW::load(w, &format!("{p}.norm1"), st.norm),
            mlp,
        }
    }
}

/// A convolution with BatchNorm folded in, as an implicit GEMM: `K = kh·kw·cin` ordered
/// (ky, kx, ci), packed panels over `cout`.
#[derive(Debug, Clone)]
pub struct Conv<W = f32> {
    pub lin: Linear<W>,
    /// Winograd weights for 3×3 stride-1 convolutions (unless direct convolution is asked for).
    pub wino: Option<super::winograd::Winograd<W>>,
    pub cin: usize,
    pub cout: usize,
    pub kernel: usize,
    pub stride: usize,
    pub relu: bool,
}

impl<W: Elem> Conv<W> {
    #[allow(clippy::too_many_arguments)]
    pub fn load(w: &Weights, p: &str, conv: &str, bn: &str, cin: usize, cout: usize, kernel: usize, stride: usize, relu: bool, nr: usize, wino: bool) -> Self {
        let wt = get(w, &format!("{p}.{conv}.weight"));
        let g = get(w, &format!("{p}.{bn}.weight"));
        let b = get(w, &format!("{p}.{bn}.bias"));
        let m = get(w, &format!("{p}.{bn}.running_mean"));
        let v = get(w, &format!("{p}.{bn}.running_var"));
        let k = kernel * kernel * cin;
        let mut bmat = vec![0.0; k * cout];
        let mut bias = vec![0.0; cout];
        for co in 0..cout {
            let s = g[co] / (v[co] + BN_EPS).sqrt();
            bias[co] = b[co] - m[co] * s;
            for ci in 0..cin {
                for ky in 0..kernel {
                    for kx in 0..kernel {
                        let src = ((co * cin + ci) * kernel + ky) * kernel + kx;
                        bmat[((ky * kernel + kx) * cin + ci) * cout + co] = wt[src] * s;
                    }
                }
            }
        }
        let mut packed = vec![0.0; packed_len(k, cout, nr)];
        pack_b(&mut packed, &bmat, k, cout, cout, nr);
        let wino = (wino && kernel == 3 && stride == 1 && cin >= 8)
            .then(|| super::winograd::Winograd::new(&bmat, cin, cout, nr));
        Conv { lin: Linear::from_packed(&packed, k, cout, nr, bias), wino, cin, cout, kernel, stride, relu }
    }
}

#[derive(Debug, Clone)]
pub struct Block<W = f32> {
    pub conv1: Conv<W>,
    pub conv2: Conv<W>,
    pub downsample: Option<Conv<W>>,
    pub relu: bool,
}

#[derive(Debug, Clone)]
pub enum Layer<W = f32> {
    Conv(Conv<W>),
    Residual(Vec<Block<W>>),
}

#[derive(Debug, Clone)]
pub struct Cnn<W = f32> {
    pub layers: Vec<Layer<W>>,
    /// Channels and cumulative stride after each stage.
    pub taps: Vec<(usize, usize)>,
}

impl<W: Elem> Cnn<W> {
    pub fn load(w: &Weights, p: &str, spec: &CnnSpec, cin: usize, nr: usize, wino: bool) -> Self {
        let n = spec.stages.len();
        let mut c = cin;
        let mut stride = 1;
        let mut layers = Vec::new();
        let mut taps = Vec::new();
        for (s, st) in spec.stages.iter().enumerate() {
            let last = s + 1 == n;
            let sp = format!("{p}.stages.{s}");
            layers.push(match *st {
                Stage::Conv { channels, kernel, stride } => Layer::Conv(Conv::load(
                    w, &sp, "conv", "bn", c, channels, kernel, stride, !last || spec.last_relu, nr, wino,
                )),
                Stage::Residual { channels, blocks, stride } => Layer::Residual(
                    (0..blocks)
                        .map(|b| {
                            let bp = format!("{sp}.blocks.{b}");
                            let (bin, bs) = if b == 0 { (c, stride) } else { (channels, 1) };
                            Block {
                                conv1: Conv::load(w, &bp, "conv1", "bn1", bin, channels, 3, bs, true, nr, wino),
                                conv2: Conv::load(w, &bp, "conv2", "bn2", channels, channels, 3, 1, false, nr, wino),
                                downsample: (bs != 1 || bin != channels).then(|| {
                                    Conv::load(w, &format!("{bp}.downsample"), "conv", "bn", bin, channels, 1, bs, false, nr, wino)
                                }),
                                relu: !(last && b + 1 == blocks) || spec.last_relu,
                            }
                        })
                        .collect(),
                ),
            });
            c = st.channels();
            stride *= st.stride();
            taps.push((c, stride));
        }
        Cnn { layers, taps }
    }
}

/// Every packed weight of a spec.
#[derive(Debug, Clone)]
pub struct Model<W = f32> {
    pub backbone: Cnn<W>,
    pub positional: Vec<Linear<W>>,
    pub layout: Layout,
    pub latents: Vec<f32>,
    pub input_ca: Option<Attention<W>>,
    pub self_layers: Vec<Attention<W>>,
    pub output_ca: Option<Attention<W>>,
    pub refinement: Option<(Cnn<W>, Vec<Linear<W>>)>,
}

impl<W: Elem> Model<W> {
    pub fn load(spec: &Spec, w: &Weights, nr: usize, wino: bool) -> Self {
        let cin = spec.input.color.channels();
        let np = spec.positional.hidden.len() + 1;
        let lat = &spec.latent;
        Model {
            backbone: Cnn::load(w, "backbone", &spec.backbone, cin, nr, wino),
            positional: (0..np).map(|i| Linear::load(w, &format!("positional.layers.{i}"), nr, 1.0)).collect(),
            layout: spec.tokens.layout,
            latents: if lat.latents > 0 { get(w, "latent.latents").to_vec() } else { vec![] },
            input_ca: lat.input_cross_attention.then(|| Attention::load(w, "latent.input_ca", spec, true, nr)),
            self_layers: (0..lat.self_layers)
                .map(|s| Attention::load(w, &format!("latent.self.{s}"), spec, true, nr))
                .collect(),
            output_ca: lat.output_cross_attention.then(|| Attention::load(w, "latent.output_ca", spec, false, nr)),
            refinement: spec.refinement.enabled.then(|| {
                let cnn_spec = spec.refinement_cnn();
                let cnn = Cnn::load(w, "refinement.cnn", cnn_spec, cin, nr, wino);
                let lat = (0..cnn_spec.stages.len())
                    .map(|i| Linear::load(w, &format!("refinement.fpn.lateral.{i}"), nr, 1.0))
                    .collect();
                (cnn, lat)
            }),
        }
    }
}

/// Every linear layer of a model (convolutions excluded), borrowed by `$r` (`&` or
/// `&mut`, iterated with `$iter`): one traversal for the shared and the mutable walk.
macro_rules! linears {
    ($m:expr, $iter:ident, $($r:tt)+) => {{
        let m = $m;
        let mut v: Vec<$($r)+ Linear<W>> = m.positional.$iter().collect();
        for a in m.input_ca.$iter().chain(m.self_layers.$iter()).chain(m.output_ca.$iter()) {
            v.extend([$($r)+ a.q, $($r)+ a.k]);
            let mut sl = vec![$($r)+ a.v, $($r)+ a.o];
            if let Some(mlp) = $($r)+ a.mlp {
                sl.extend([$($r)+ mlp.up, $($r)+ mlp.down]);
            }
            v.extend(sl.into_iter().flat_map(|s| s.halves.$iter().map(|h| $($r)+ h.lin)));
        }
        if let Some((_, lat)) = $($r)+ m.refinement {
            v.extend(lat.$iter());
        }
        v
    }};
}

impl<W: Elem> Model<W> {
    /// Every packed linear layer (convolutions excluded).
    fn linears(&self) -> Vec<&Linear<W>> {
        linears!(self, iter, &)
    }

    /// [`Linear::use_bf16`] on every linear layer (convolutions excluded: see
    /// `docs/measurements/amd-zen5-2026-12-25-s41-bf16-conv.txt`).
    pub fn use_bf16(&mut self) {
        linears!(self, iter_mut, &mut).into_iter().for_each(Linear::use_bf16);
    }

    /// The largest `k + n` of any linear layer: the staging it needs per row.
    pub fn widest_linear(&self) -> usize {
        self.linears().iter().map(|l| l.k + l.n).max().unwrap_or(0)
    }

    /// Bytes of every packed weight, bias and norm parameter.
    pub fn bytes(&self) -> usize {
        let lin = |l: &Linear<W>| l.packed.len() * std::mem::size_of::<W>() + l.bias.len() * 4 + l.bf16.as_ref().map_or(0, |b| b.data.len() * 4);
        let conv = |c: &Conv<W>| lin(&c.lin) + c.wino.as_ref().map_or(0, |w| w.bytes());
        let cnn = |c: &Cnn<W>| -> usize {
            c.layers
                .iter()
                .map(|l| match l {
                    Layer::Conv(c) => conv(c),
                    Layer::Residual(bs) => bs.iter().map(|b| conv(&b.conv1) + conv(&b.conv2) + b.downsample.as_ref().map_or(0, conv)).sum(),
                })
                .sum()
        };
        let norm = |n: &NormW| match n {
            NormW::Split { vis, pos } => 4 * (vis.0.len() + vis.1.len() + pos.0.len() + pos.1.len()),
            NormW::Full { w, b } => 4 * (w.len() + b.len()),
        };
        let attns = self.input_ca.iter().chain(&self.self_layers).chain(self.output_ca.iter());
        let norms: usize = attns.map(|a| norm(&a.norm1) + a.mlp.as_ref().map_or(0, |m| norm(&m.norm2))).sum();
        let lins: usize = self.linears().into_iter().map(lin).sum();
        cnn(&self.backbone) + self.refinement.as_ref().map_or(0, |(c, _)| cnn(c)) + lins + norms + 4 * self.latents.len()
    }
}

#[cfg(test)]
mod tests {
    use super::Model;

    /// `use_bf16` reaches every linear layer the spec has, counted from the spec: the
    /// positional MLP's layers, per attention q, k and two halves each of v and o (and of
    /// the MLP's up and down where it has one), and the FPN's laterals.
    #[test]
    fn use_bf16_repacks_every_linear_layer() {
        let spec = sam_spec::Spec::shipped("sam-tiny").unwrap();
        let mut m = Model::<f32>::load(&spec, &crate::weights::init(&spec, 1), 16, true);
        m.use_bf16();
        let lat = &spec.latent;
        let (with_mlp, without) = (lat.input_cross_attention as usize + lat.self_layers, lat.output_cross_attention as usize);
        let stages = if spec.refinement.enabled { spec.refinement_cnn().stages.len() } else { 0 };
        let want = spec.positional.hidden.len() + 1 + with_mlp * 10 + without * 6 + stages;
        let lins = m.linears();
        assert_eq!(lins.len(), want);
        assert!(lins.iter().all(|l| l.bf16.is_some() && l.packed.is_empty()));
    }
}
