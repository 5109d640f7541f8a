//! Linear layers, their bias added to every row as one op. Candle's `broadcast_add` is right
//! forward, but its backward reduces the gradient over the rows with a strided sum
//! (`perf` on a sam-tiny matcher step: 4% in that reduction, the biases of the projections
//! over thousands of target tokens); here it is one contiguous pass of column sums.

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::{cpu_f32, with_data};

/// `x [.., D] + b [D]`, differentiable in both.
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    let d = x.dim(candle_core::D::Minus1)?;
    if b.elem_count() != d {
        bail!("add_bias: {d} features but a bias of {} elements", b.elem_count());
    }
    x.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
}

/// `y = x Wᵀ + b` (`weight`: `[out, in]`), the bias added by [`add_bias`]; in place of
/// `candle_nn::Linear`, whose `broadcast_add` has the slow backward.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Tensor) -> Self {
        Self { weight, bias }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        add_bias(&x.matmul(&self.weight.t()?)?, &self.bias)
    }
}

struct AddBias;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "add-bias"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, b) = (cpu_f32(s1, l1, "add_bias")?, cpu_f32(s2, l2, "add_bias")?);
        let mut out = x.to_vec();
        for row in out.chunks_exact_mut(b.len()) {
            row.iter_mut().zip(b).for_each(|(y, &c)| *y += c);
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let d = b.elem_count();
        let db = with_data(&grad.detach(), |g| {
            let mut s = vec![0f64; d];
            for row in g.chunks_exact(d) {
                s.iter_mut().zip(row).for_each(|(a, &v)| *a += v as f64);
            }
            Ok(s.into_iter().map(|v| v as f32).collect::<Vec<f32>>())
        })?;
        Ok((Some(grad.clone()), Some(Tensor::from_vec(db, b.shape(), b.device())?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::assert_close;
    use candle_core::{Device, Var};

    /// Output and both gradients against candle's `broadcast_add`, on 2-d and 3-d inputs.
    #[test]
    fn add_bias_matches_broadcast_add() {
        let dev = Device::Cpu;
        for shape in [vec![7, 5], vec![1, 3], vec![2, 3, 4], vec![300, 16]] {
            let d = *shape.last().unwrap();
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, shape.as_slice(), &dev).unwrap()).unwrap();
            let b = Var::from_tensor(&Tensor::randn(0f32, 1.0, d, &dev).unwrap()).unwrap();
            let wgt = Tensor::randn(0f32, 1.0, shape.as_slice(), &dev).unwrap();
            let ours = add_bias(x.as_tensor(), b.as_tensor()).unwrap();
            let theirs = x.as_tensor().broadcast_add(b.as_tensor()).unwrap();
            assert_close(&ours, &theirs, 1e-6, &format!("{shape:?}: output"));
            let go = (&ours * &wgt).unwrap().sum_all().unwrap().backward().unwrap();
            let gt = (&theirs * &wgt).unwrap().sum_all().unwrap().backward().unwrap();
            for (t, what) in [(x.as_tensor(), "input gradient"), (b.as_tensor(), "bias gradient")] {
                assert_close(go.get(t).unwrap(), gt.get(t).unwrap(), 1e-5, &format!("{shape:?}: {what}"));
            }
        }
        assert!(add_bias(&Tensor::zeros((2, 3), candle_core::DType::F32, &dev).unwrap(), &Tensor::zeros(2, candle_core::DType::F32, &dev).unwrap()).is_err());
    }
}
