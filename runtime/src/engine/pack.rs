//! Weights packed once for the chosen kernels: GEMM panels, BatchNorm folded into the
//! convolutions, the attention scale folded into the query projection.

use sam_spec::{Cnn as CnnSpec, Layout, Mask, NormKind, Spec, Stage, BLOCK_NAMES};

use crate::kernels::{pack_b, pack_b_transposed, packed_len, Panels};
use crate::weights::Weights;

const BN_EPS: f32 = 1e-5;

fn get<'a>(w: &'a Weights, name: &str) -> &'a [f32] {
    // The weights were checked against the schema, which names every tensor read here.
    &w.tensors.get(name).unwrap_or_else(|| panic!("schema-checked weights lack {name}")).1
}

/// `y = x Wᵀ + b` with W packed as `Bᵀ` panels.
#[derive(Debug, Clone)]
pub struct Linear {
    pub packed: Vec<f32>,
    pub k: usize,
    pub n: usize,
    pub nr: usize,
    pub bias: Vec<f32>,
}

impl Linear {
    /// From a row-major `[n × k]` weight.
    pub fn new(w: &[f32], bias: Vec<f32>, n: usize, k: usize, nr: usize) -> Self {
        let mut packed = vec![0.0; packed_len(k, n, nr)];
        pack_b_transposed(&mut packed, w, k, n, k, nr);
        Linear { packed, k, n, nr, bias }
    }

    pub fn load(w: &Weights, p: &str, nr: usize, scale: f32) -> Self {
        let weight: Vec<f32> = get(w, &format!("{p}.weight")).iter().map(|v| v * scale).collect();
        let bias: Vec<f32> = get(w, &format!("{p}.bias")).iter().map(|v| v * scale).collect();
        let n = bias.len();
        Linear::new(&weight, bias, n, weight.len() / n, nr)
    }

    pub fn panels(&self) -> Panels<'_> {
        Panels::new(&self.packed, self.k, self.n, self.nr)
    }
}

/// One output half of a structured linear layer: the kept input blocks side by side.
#[derive(Debug, Clone)]
pub struct SBlock {
    pub lin: Linear,
    /// First input column read (0, or the visual width when only the positional half is read).
    pub in_off: usize,
    pub out_off: usize,
}

/// A structured linear layer: per output half, one GEMM over the input halves its mask
/// keeps. Positional outputs under `[[1,1],[0,1]]` read columns `in_v..` only.
#[derive(Debug, Clone)]
pub struct SLinear {
    pub halves: Vec<SBlock>,
    pub out: usize,
    pub inp: usize,
}

impl SLinear {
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
pub struct Mlp {
    pub up: SLinear,
    pub down: SLinear,
    pub norm2: NormW,
}

#[derive(Debug, Clone)]
pub struct Attention {
    /// Query projection with `1/sqrt(dh)` folded in.
    pub q: Linear,
    pub k: Linear,
    pub v: SLinear,
    pub o: SLinear,
    pub norm1: NormW,
    pub mlp: Option<Mlp>,
}

impl Attention {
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
pub struct Conv {
    pub lin: Linear,
    /// Winograd weights for 3×3 stride-1 convolutions (unless direct convolution is asked for).
    pub wino: Option<super::winograd::Winograd>,
    pub cin: usize,
    pub cout: usize,
    pub kernel: usize,
    pub stride: usize,
    pub relu: bool,
}

impl Conv {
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
        Conv { lin: Linear { packed, k, n: cout, nr, bias }, wino, cin, cout, kernel, stride, relu }
    }
}

#[derive(Debug, Clone)]
pub struct Block {
    pub conv1: Conv,
    pub conv2: Conv,
    pub downsample: Option<Conv>,
    pub relu: bool,
}

#[derive(Debug, Clone)]
pub enum Layer {
    Conv(Conv),
    Residual(Vec<Block>),
}

#[derive(Debug, Clone)]
pub struct Cnn {
    pub layers: Vec<Layer>,
    /// Channels and cumulative stride after each stage.
    pub taps: Vec<(usize, usize)>,
}

impl Cnn {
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
pub struct Model {
    pub backbone: Cnn,
    pub positional: Vec<Linear>,
    pub layout: Layout,
    pub latents: Vec<f32>,
    pub input_ca: Option<Attention>,
    pub self_layers: Vec<Attention>,
    pub output_ca: Option<Attention>,
    pub refinement: Option<(Cnn, Vec<Linear>)>,
}

impl Model {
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
