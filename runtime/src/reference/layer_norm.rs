//! LayerNorm over equal groups of the last dimension (one group: a plain LayerNorm; two: the
//! split norm of the structured blocks) as one op with its own backward. Candle's fused
//! layer norm has no backward, and its composite (`layer_norm_slow`) is ten ops whose
//! backward zero-fills and adds a gradient per op and reduces the broadcast scale and shift
//! over every row with a strided sum (`perf` on a sam-tiny matcher step: ~15% of it in
//! candle's sums, fills and adds). Here the forward is one pass per group and the backward
//! one more, with `dx = r · (g γ − mean(g γ) − x̂ · mean(g γ x̂))` per group (`r = 1/σ`).

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::{cpu_f32, with_data};

/// `x [.., D]` normalised over each of `groups` equal, contiguous groups of its last
/// dimension (mean and biased variance), scaled by `gamma` and shifted by `beta` (`D`
/// elements each: the groups' scales one after the other).
pub fn layer_norm_groups(x: &Tensor, gamma: &Tensor, beta: &Tensor, groups: usize, eps: f32) -> Result<Tensor> {
    let d = x.dim(candle_core::D::Minus1)?;
    if groups == 0 || d % groups != 0 {
        bail!("layer_norm_groups: {d} features do not split into {groups} groups");
    }
    if gamma.elem_count() != d || beta.elem_count() != d {
        bail!("layer_norm_groups: {d} features but gamma has {} and beta {} elements", gamma.elem_count(), beta.elem_count());
    }
    x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, LnGroups { eps, group: d / groups })
}

struct LnGroups {
    eps: f32,
    group: usize,
}

/// One group's mean and `1/σ` (the same f32 arithmetic as candle's composite: the mean,
/// then the mean of the squared deviations).
fn moments(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LnGroups {
    fn name(&self) -> &'static str {
        "layer-norm-groups"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let f = |s, l| cpu_f32(s, l, "layer_norm_groups");
        let (x, gamma, beta) = (f(s1, l1)?, f(s2, l2)?, f(s3, l3)?);
        let d = gamma.len();
        let mut out = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            for (j, (xg, yg)) in xr.chunks_exact(self.group).zip(yr.chunks_exact_mut(self.group)).enumerate() {
                let (mean, r) = moments(xg, self.eps);
                let o = j * self.group;
                for (k, (y, &v)) in yg.iter_mut().zip(xg).enumerate() {
                    *y = (v - mean) * r * gamma[o + k] + beta[o + k];
                }
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, gamma: &Tensor, beta: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gm = gamma.detach().flatten_all()?.to_vec1::<f32>()?;
        let d = gm.len();
        let gs = self.group;
        let (dx, dgamma, dbeta) = with_data(&x.detach(), |xs| {
            with_data(&grad.detach(), |g| {
                let mut dx = vec![0f32; xs.len()];
                // f64 column sums: thousands of rows (the output cross-attention's target tokens).
                let mut dgamma = vec![0f64; d];
                let mut dbeta = vec![0f64; d];
                let mut xh = vec![0f32; gs];
                let mut gg = vec![0f32; gs];
                for ((xr, gr), dr) in xs.chunks_exact(d).zip(g.chunks_exact(d)).zip(dx.chunks_exact_mut(d)) {
                    for j in 0..d / gs {
                        let o = j * gs;
                        let (xg, ggr, dg) = (&xr[o..o + gs], &gr[o..o + gs], &mut dr[o..o + gs]);
                        let (mean, r) = moments(xg, self.eps);
                        let (mut a, mut b) = (0f32, 0f32);
                        for k in 0..gs {
                            xh[k] = (xg[k] - mean) * r;
                            gg[k] = ggr[k] * gm[o + k];
                            a += gg[k];
                            b += gg[k] * xh[k];
                            dgamma[o + k] += (ggr[k] * xh[k]) as f64;
                            dbeta[o + k] += ggr[k] as f64;
                        }
                        let (a, b) = (a / gs as f32, b / gs as f32);
                        for k in 0..gs {
                            dg[k] = r * (gg[k] - a - xh[k] * b);
                        }
                    }
                }
                let to32 = |v: Vec<f64>| v.into_iter().map(|s| s as f32).collect::<Vec<f32>>();
                Ok((dx, to32(dgamma), to32(dbeta)))
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dgamma, gamma.shape(), dev)?),
            Some(Tensor::from_vec(dbeta, beta.shape(), dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::assert_close;
    use candle_core::{Device, Var, D};
    use candle_nn::ops::layer_norm_slow;

    /// Forward and all three gradients against candle's composite applied to each group,
    /// on odd widths, one and two groups, a single row and a 3-d input.
    #[test]
    fn layer_norm_groups_matches_candles_composite() {
        let dev = Device::Cpu;
        for (shape, groups) in [(vec![5, 8], 1), (vec![7, 12], 2), (vec![1, 6], 2), (vec![2, 3, 10], 2), (vec![9, 64], 1)] {
            let d = *shape.last().unwrap();
            let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, shape.as_slice(), &dev).unwrap() + 0.7).unwrap()).unwrap();
            let gamma = Var::from_tensor(&Tensor::randn(1f32, 0.5, d, &dev).unwrap()).unwrap();
            let beta = Var::from_tensor(&Tensor::randn(0f32, 0.5, d, &dev).unwrap()).unwrap();
            let wgt = Tensor::randn(0f32, 1.0, shape.as_slice(), &dev).unwrap();
            let ours = layer_norm_groups(x.as_tensor(), gamma.as_tensor(), beta.as_tensor(), groups, 1e-5).unwrap();
            let gsz = d / groups;
            let parts: Vec<Tensor> = (0..groups)
                .map(|j| {
                    let n = |t: &Tensor| t.narrow(D::Minus1, j * gsz, gsz).unwrap();
                    layer_norm_slow(&n(x.as_tensor()), &n(gamma.as_tensor()), &n(beta.as_tensor()), 1e-5).unwrap()
                })
                .collect();
            let theirs = Tensor::cat(&parts, D::Minus1).unwrap();
            let close = |a: &Tensor, b: &Tensor, what: &str| assert_close(a, b, 2e-5, &format!("{shape:?} groups {groups}: {what}"));
            close(&ours, &theirs, "output");
            let go = (&ours * &wgt).unwrap().sum_all().unwrap().backward().unwrap();
            let gt = (&theirs * &wgt).unwrap().sum_all().unwrap().backward().unwrap();
            for (t, what) in [(x.as_tensor(), "input gradient"), (gamma.as_tensor(), "gamma gradient"), (beta.as_tensor(), "beta gradient")] {
                close(go.get(t).unwrap(), gt.get(t).unwrap(), what);
            }
        }
    }

    #[test]
    fn groups_that_do_not_divide_the_width_are_an_error() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 6), candle_core::DType::F32, &dev).unwrap();
        let g = Tensor::ones(6, candle_core::DType::F32, &dev).unwrap();
        assert!(layer_norm_groups(&x, &g, &g, 4, 1e-5).is_err());
        assert!(layer_norm_groups(&x, &g.narrow(0, 0, 5).unwrap(), &g, 1, 1e-5).is_err());
    }
}
