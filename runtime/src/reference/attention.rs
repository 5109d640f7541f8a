//! Structured multi-head attention blocks (input cross-attention, self-attention, output
//! cross-attention).

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use sam_spec::Spec;

use super::linear::Linear;
use super::structured::{Mlp, Norm, StructuredLinear};

/// One attention layer. With an MLP it is the classical post-norm block
/// `x = norm1(x + attn(x, kv)); x = norm2(x + mlp(x))`; without (the output
/// cross-attention, per the appendix) it is `norm1(attn(x, kv))`: no residual, no MLP, no
/// last normalisation.
#[derive(Debug, Clone)]
pub struct AttentionBlock {
    q: Linear,
    k: Linear,
    v: StructuredLinear,
    o: StructuredLinear,
    norm1: Norm,
    mlp: Option<(Mlp, Norm)>,
    heads: usize,
    head_dim: usize,
}

impl AttentionBlock {
    pub fn new(vb: VarBuilder, spec: &Spec, with_mlp: bool) -> Result<Self> {
        let d = spec.d_model();
        let st = &spec.structure;
        let lat = &spec.latent;
        let linear = |name: &str| -> Result<Linear> {
            let v = vb.pp(name);
            Ok(Linear::new(v.get((d, d), "weight")?, v.get(d, "bias")?))
        };
        let halves = [d / 2, d / 2];
        let mlp = if with_mlp {
            Some((
                Mlp::new(vb.pp("mlp"), &st.mlp_up, &st.mlp_down, d, lat.mlp_hidden, lat.activation)?,
                Norm::new(vb.pp("norm2"), st.norm, d, lat.norm_eps)?,
            ))
        } else {
            None
        };
        Ok(Self {
            q: linear("q")?,
            k: linear("k")?,
            v: StructuredLinear::new(vb.pp("v"), &st.value, halves, halves)?,
            o: StructuredLinear::new(vb.pp("o"), &st.output, halves, halves)?,
            norm1: Norm::new(vb.pp("norm1"), st.norm, d, lat.norm_eps)?,
            mlp,
            heads: lat.heads,
            head_dim: spec.head_dim(),
        })
    }

    /// The attention coefficients `softmax(q kᵀ / sqrt(dh))`: `[heads, Nq, Nk]`.
    pub fn coefficients(&self, x: &Tensor, kv: &Tensor) -> Result<Tensor> {
        let (h, dh) = (self.heads, self.head_dim);
        let split = |t: Tensor| -> Result<Tensor> {
            let n = t.dim(0)?;
            t.reshape((n, h, dh))?.transpose(0, 1)?.contiguous()
        };
        let q = split(self.q.forward(x)?)?;
        let k = split(self.k.forward(kv)?)?;
        // Not candle's softmax_last_dim: that fused op has no backward.
        super::softmax::softmax_last(&q.matmul(&k.t()?)?, (1.0 / (dh as f64).sqrt()) as f32)
    }

    /// Attention output before the residual: `o(Σ s·v)`, `[Nq, D]`.
    fn attend(&self, coeff: &Tensor, kv: &Tensor) -> Result<Tensor> {
        let (h, half_dh) = (self.heads, self.head_dim / 2);
        let nk = kv.dim(0)?;
        let d = h * self.head_dim;
        // Values are half-major (see sam_spec::schema): head h owns columns h·dh/2.. of each half.
        let v = self.v.forward(kv)?;
        let v_vis = v.narrow(1, 0, d / 2)?.reshape((nk, h, half_dh))?;
        let v_pos = v.narrow(1, d / 2, d / 2)?.reshape((nk, h, half_dh))?;
        let v = Tensor::cat(&[v_vis, v_pos], 2)?.transpose(0, 1)?.contiguous()?; // [h, nk, dh]
        let a = coeff.matmul(&v)?; // [h, nq, dh]
        let nq = a.dim(1)?;
        let a = a.transpose(0, 1)?; // [nq, h, dh]
        let a_vis = a.narrow(2, 0, half_dh)?.reshape((nq, d / 2))?;
        let a_pos = a.narrow(2, half_dh, half_dh)?.reshape((nq, d / 2))?;
        self.o.forward(&Tensor::cat(&[a_vis, a_pos], 1)?)
    }

    /// `x`: queries `[Nq, D]`, `kv`: keys and values `[Nk, D]`. With `held`, those
    /// coefficients are used instead of the ones `x` and `kv` give (the structure tests hold
    /// them fixed while changing visual features). Returns the output and the coefficients.
    pub fn forward(&self, x: &Tensor, kv: &Tensor, held: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        let coeff = match held {
            Some(c) => c.clone(),
            None => self.coefficients(x, kv)?,
        };
        let a = self.attend(&coeff, kv)?;
        let y = match &self.mlp {
            None => self.norm1.forward(&a)?,
            Some((mlp, norm2)) => {
                let y = self.norm1.forward(&(x + a)?)?;
                norm2.forward(&(&y + mlp.forward(&y)?)?)?
            }
        };
        Ok((y, coeff))
    }
}
