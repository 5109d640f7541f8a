//! Structured linear layers and split normalisation: the pieces that keep the positional
//! half of every token free of visual features.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;
use sam_spec::{Activation, Mask, NormKind, BLOCK_NAMES};

use super::layer_norm::layer_norm_groups;
use super::linear::add_bias;

/// `y = x Wᵀ + b` over (visual, positional) halves, computing only the blocks the mask
/// keeps: output block `o` is `Σ_i x_i W_oiᵀ` over the kept input blocks `i`.
#[derive(Debug, Clone)]
pub struct StructuredLinear {
    /// `blocks[o][i]`: `[out_o, in_i]`, present where the mask has a 1.
    blocks: [[Option<Tensor>; 2]; 2],
    bias: Tensor,
    inp: [usize; 2],
}

impl StructuredLinear {
    pub fn new(vb: VarBuilder, mask: &Mask, out: [usize; 2], inp: [usize; 2]) -> Result<Self> {
        let mut blocks: [[Option<Tensor>; 2]; 2] = Default::default();
        for o in 0..2 {
            for i in 0..2 {
                if mask[o][i] == 1 {
                    blocks[o][i] = Some(vb.get((out[o], inp[i]), BLOCK_NAMES[o][i])?);
                }
            }
        }
        let bias = vb.get(out[0] + out[1], "bias")?;
        Ok(Self { blocks, bias, inp })
    }

    /// `x`: `[N, in_v + in_p]` → `[N, out_v + out_p]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let halves = [x.narrow(D::Minus1, 0, self.inp[0])?, x.narrow(D::Minus1, self.inp[0], self.inp[1])?];
        let mut outs = Vec::with_capacity(2);
        for row in &self.blocks {
            let mut acc: Option<Tensor> = None;
            for (w, xi) in row.iter().zip(&halves) {
                if let Some(w) = w {
                    let y = xi.matmul(&w.t()?)?;
                    acc = Some(match acc {
                        None => y,
                        Some(a) => (a + y)?,
                    });
                }
            }
            outs.push(acc.expect("validated mask rows keep a block"));
        }
        add_bias(&Tensor::cat(&outs, D::Minus1)?, &self.bias)
    }
}

/// LayerNorm, either over each half on its own (split) or over the whole token.
/// One op with its own backward (`layer_norm`): candle's fused layer norm has no backward.
#[derive(Debug, Clone)]
pub enum Norm {
    Split { vis: (Tensor, Tensor), pos: (Tensor, Tensor), eps: f32 },
    Full { weight: Tensor, bias: Tensor, eps: f32 },
}

impl Norm {
    pub fn new(vb: VarBuilder, kind: NormKind, d: usize, eps: f64) -> Result<Self> {
        let eps = eps as f32;
        let pair = |v: VarBuilder, n: usize| -> Result<(Tensor, Tensor)> { Ok((v.get(n, "weight")?, v.get(n, "bias")?)) };
        Ok(match kind {
            NormKind::Split => Norm::Split {
                vis: pair(vb.pp("vis"), d / 2)?,
                pos: pair(vb.pp("pos"), d / 2)?,
                eps,
            },
            NormKind::Full => {
                let (weight, bias) = pair(vb, d)?;
                Norm::Full { weight, bias, eps }
            }
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Norm::Split { vis, pos, eps } => {
                let gamma = Tensor::cat(&[&vis.0, &pos.0], 0)?;
                let beta = Tensor::cat(&[&vis.1, &pos.1], 0)?;
                layer_norm_groups(x, &gamma, &beta, 2, *eps)
            }
            Norm::Full { weight, bias, eps } => layer_norm_groups(x, weight, bias, 1, *eps),
        }
    }
}

/// Structured two-layer MLP: up (D → F), activation, down (F → D).
#[derive(Debug, Clone)]
pub struct Mlp {
    up: StructuredLinear,
    down: StructuredLinear,
    act: Activation,
}

impl Mlp {
    pub fn new(vb: VarBuilder, up: &Mask, down: &Mask, d: usize, f: usize, act: Activation) -> Result<Self> {
        Ok(Self {
            up: StructuredLinear::new(vb.pp("up"), up, [f / 2, f / 2], [d / 2, d / 2])?,
            down: StructuredLinear::new(vb.pp("down"), down, [d / 2, d / 2], [f / 2, f / 2])?,
            act,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.up.forward(x)?;
        // GELU is the tanh approximation (candle's `gelu`): cheaper in the fused kernels.
        let h = match self.act {
            Activation::Gelu => h.gelu()?,
            Activation::Relu => h.relu()?,
        };
        self.down.forward(&h)
    }
}
