//! The weight schema: every tensor's name, shape, dtype and initialisation, derived from a
//! validated spec. Weights files, the candle reference graph and the generator all read
//! names and shapes from here and nowhere else.
//!
//! Names are prefix paths (`latent.self.3.mlp.up.w_pp`). A structured linear layer
//! `y = x Wᵀ + b` whose input and output are split into (visual, positional) halves stores
//! only the blocks its mask keeps: `w_vv`, `w_vp`, `w_pv`, `w_pp` (output block first, input
//! block second), each `[out_half, in_half]` like a PyTorch `Linear` weight, plus one `bias`
//! over the whole output. `[[1,1],[0,1]]` stores `w_vv`, `w_vp`, `w_pp` and no `w_pv`.
//!
//! Attention values are laid out half-major: the value vector is
//! `[visual (D/2) | positional (D/2)]` and head `h` owns columns `h·dh/2 .. (h+1)·dh/2` of
//! each half. This is the paper's per-head block structure with the columns permuted so
//! that the halves stay contiguous.

use crate::{Cnn, Layout, Mask, NormKind, Spec, Stage};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F32,
}

impl DType {
    pub fn as_str(self) -> &'static str {
        match self {
            DType::F32 => "f32",
        }
    }
}

/// How a tensor is initialised for training from scratch (seeded by the caller).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    Zeros,
    Ones,
    Normal { std: f64 },
    Uniform { bound: f64 },
}

#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: DType,
    pub init: Init,
    /// BatchNorm running statistics are buffers, not parameters.
    pub trainable: bool,
}

impl TensorSpec {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Block names, indexed `[out][in]` with 0 = visual, 1 = positional.
pub const BLOCK_NAMES: [[&str; 2]; 2] = [["w_vv", "w_vp"], ["w_pv", "w_pp"]];

#[derive(Default)]
struct Builder {
    out: Vec<TensorSpec>,
}

impl Builder {
    fn push(&mut self, name: String, shape: Vec<usize>, init: Init, trainable: bool) {
        self.out.push(TensorSpec { name, shape, dtype: DType::F32, init, trainable });
    }

    fn linear(&mut self, p: &str, out: usize, inp: usize) {
        let bound = 1.0 / (inp as f64).sqrt();
        self.push(format!("{p}.weight"), vec![out, inp], Init::Uniform { bound }, true);
        self.push(format!("{p}.bias"), vec![out], Init::Zeros, true);
    }

    /// A linear layer over split halves: `(out_v, out_p) <- (in_v, in_p)` with a block mask.
    fn structured(&mut self, p: &str, mask: &Mask, out: [usize; 2], inp: [usize; 2]) {
        for o in 0..2 {
            let fan_in: usize = (0..2).filter(|&i| mask[o][i] == 1).map(|i| inp[i]).sum();
            let bound = 1.0 / (fan_in as f64).sqrt();
            for i in 0..2 {
                if mask[o][i] == 1 {
                    let name = format!("{p}.{}", BLOCK_NAMES[o][i]);
                    self.push(name, vec![out[o], inp[i]], Init::Uniform { bound }, true);
                }
            }
        }
        self.push(format!("{p}.bias"), vec![out[0] + out[1]], Init::Zeros, true);
    }

    fn norm(&mut self, p: &str, kind: NormKind, d: usize) {
        match kind {
            NormKind::Split => {
                for half in ["vis", "pos"] {
                    self.push(format!("{p}.{half}.weight"), vec![d / 2], Init::Ones, true);
                    self.push(format!("{p}.{half}.bias"), vec![d / 2], Init::Zeros, true);
                }
            }
            NormKind::Full => {
                self.push(format!("{p}.weight"), vec![d], Init::Ones, true);
                self.push(format!("{p}.bias"), vec![d], Init::Zeros, true);
            }
        }
    }

    fn conv_bn(&mut self, p: &str, conv: &str, bn: &str, cin: usize, cout: usize, k: usize) {
        let std = (2.0 / (cin * k * k) as f64).sqrt();
        self.push(format!("{p}.{conv}.weight"), vec![cout, cin, k, k], Init::Normal { std }, true);
        self.push(format!("{p}.{bn}.weight"), vec![cout], Init::Ones, true);
        self.push(format!("{p}.{bn}.bias"), vec![cout], Init::Zeros, true);
        self.push(format!("{p}.{bn}.running_mean"), vec![cout], Init::Zeros, false);
        self.push(format!("{p}.{bn}.running_var"), vec![cout], Init::Ones, false);
    }

    fn cnn(&mut self, p: &str, cnn: &Cnn, cin: usize) {
        let mut c = cin;
        for (s, stage) in cnn.stages.iter().enumerate() {
            let sp = format!("{p}.stages.{s}");
            match *stage {
                Stage::Conv { channels, kernel, .. } => {
                    self.conv_bn(&sp, "conv", "bn", c, channels, kernel);
                }
                Stage::Residual { channels, blocks, stride } => {
                    for b in 0..blocks {
                        let bp = format!("{sp}.blocks.{b}");
                        let bin = if b == 0 { c } else { channels };
                        self.conv_bn(&bp, "conv1", "bn1", bin, channels, 3);
                        self.conv_bn(&bp, "conv2", "bn2", channels, channels, 3);
                        if b == 0 && (stride != 1 || bin != channels) {
                            self.conv_bn(&format!("{bp}.downsample"), "conv", "bn", bin, channels, 1);
                        }
                    }
                }
            }
            c = stage.channels();
        }
    }

    fn attention(&mut self, p: &str, spec: &Spec, with_mlp: bool) {
        let d = spec.tokens.d_model;
        let halves = [d / 2, d / 2];
        let st = &spec.structure;
        self.linear(&format!("{p}.q"), d, d);
        self.linear(&format!("{p}.k"), d, d);
        self.structured(&format!("{p}.v"), &st.value, halves, halves);
        self.structured(&format!("{p}.o"), &st.output, halves, halves);
        self.norm(&format!("{p}.norm1"), st.norm, d);
        if with_mlp {
            let f = spec.latent.mlp_hidden;
            self.structured(&format!("{p}.mlp.up"), &st.mlp_up, [f / 2, f / 2], halves);
            self.structured(&format!("{p}.mlp.down"), &st.mlp_down, halves, [f / 2, f / 2]);
            self.norm(&format!("{p}.norm2"), st.norm, d);
        }
    }
}

/// The weight schema of a validated spec, in a fixed order (the order of the forward pass).
pub fn schema(spec: &Spec) -> Vec<TensorSpec> {
    let mut b = Builder::default();
    let cin = spec.input.color.channels();
    b.cnn("backbone", &spec.backbone, cin);

    let mut w = 2;
    for (i, &h) in spec.positional.hidden.iter().enumerate() {
        b.linear(&format!("positional.layers.{i}"), h, w);
        w = h;
    }
    let last = spec.positional.hidden.len();
    let pe_out = spec.positional.channels;
    // SuperGlue starts the positional encoder's last layer at zero bias.
    b.linear(&format!("positional.layers.{last}"), pe_out, w);

    let d = spec.tokens.d_model;
    let lat = &spec.latent;
    if lat.latents > 0 {
        b.push("latent.latents".into(), vec![lat.latents, d], Init::Normal { std: 0.02 }, true);
    }
    if lat.input_cross_attention {
        b.attention("latent.input_ca", spec, true);
    }
    for s in 0..lat.self_layers {
        b.attention(&format!("latent.self.{s}"), spec, true);
    }
    if lat.output_cross_attention {
        b.attention("latent.output_ca", spec, false);
    }

    if spec.refinement.enabled {
        let cnn = spec.refinement_cnn();
        b.cnn("refinement.cnn", cnn, cin);
        let f = spec.refinement.fpn_channels;
        for (i, stage) in cnn.stages.iter().enumerate() {
            let c = stage.channels();
            let p = format!("refinement.fpn.lateral.{i}");
            let bound = 1.0 / (c as f64).sqrt();
            b.push(format!("{p}.weight"), vec![f, c, 1, 1], Init::Uniform { bound }, true);
            b.push(format!("{p}.bias"), vec![f], Init::Zeros, true);
        }
    }
    debug_assert!(spec.tokens.layout == Layout::Concat || spec.structure.norm == NormKind::Full);
    b.out
}
