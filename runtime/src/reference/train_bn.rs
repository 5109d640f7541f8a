//! BatchNorm with batch statistics, optionally followed by a ReLU, in training as one op.
//! As candle ops it was a chain of full-size tensors (centred, squared, scaled, shifted,
//! rectified), each of whose gradients candle's backprop zero-fills and then adds to (`perf`
//! on a sam-tiny matcher step: 15% in that fill and add). Here the forward is two passes
//! over the input (statistics, then the output) and the backward two (the sums of `g` and
//! `g · x̂`, then the input gradient), with
//! `dx = γ / σ · (g − mean(g) − x̂ · mean(g · x̂))` per channel.

use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::{cpu_f32, lane_sum, vectorised, with_data};
use std::sync::{Arc, Mutex};

/// `y [n, c, h, w]` normalised per channel with the batch's mean and biased variance, scaled
/// by `gamma`, shifted by `beta` (`c` elements each), rectified if `relu`. Also returns the
/// batch's per-channel mean and biased variance (for the running statistics).
pub fn batch_norm_train(y: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f32, relu: bool) -> Result<(Tensor, Vec<f32>, Vec<f32>)> {
    let (_, c, _, _) = y.dims4()?;
    if gamma.elem_count() != c || beta.elem_count() != c {
        bail!("batch_norm_train: {c} channels but gamma has {} and beta {} elements", gamma.elem_count(), beta.elem_count());
    }
    let stats = Arc::new(Mutex::new(Stats::default()));
    let op = BnTrain { eps, relu, stats: stats.clone() };
    let out = y.contiguous()?.apply_op3_arc(&gamma.contiguous()?, &beta.contiguous()?, Arc::new(Box::new(op)))?;
    let s = stats.lock().map_err(|_| candle_core::Error::Msg("batch_norm_train: poisoned statistics".into()))?;
    Ok((out, s.mean.clone(), s.var.clone()))
}

#[derive(Default)]
struct Stats {
    mean: Vec<f32>,
    var: Vec<f32>,
}

struct BnTrain {
    eps: f32,
    relu: bool,
    stats: Arc<Mutex<Stats>>,
}

/// Per-channel mean and biased variance (two passes, [`lane_sum`]s) of `x [n, c, hw]`.
fn moments(x: &[f32], n: usize, c: usize, hw: usize) -> (Vec<f32>, Vec<f32>) {
    let count = (n * hw) as f64;
    let plane = |b: usize, ch: usize| &x[(b * c + ch) * hw..(b * c + ch + 1) * hw];
    let mut mean = vec![0f32; c];
    let mut var = vec![0f32; c];
    // Loops, not iterator chains: those stay out of line, built without AVX2.
    vectorised(#[inline(always)] || {
        for ch in 0..c {
            let mut s = 0f64;
            for b in 0..n {
                let p = plane(b, ch);
                s += lane_sum(p, p, p, |v, _, _| v);
            }
            let m = (s / count) as f32;
            let mut q = 0f64;
            for b in 0..n {
                let p = plane(b, ch);
                q += lane_sum(p, p, p, |v, _, _| (v - m) * (v - m));
            }
            mean[ch] = m;
            var[ch] = (q / count) as f32;
        }
    });
    (mean, var)
}

impl CustomOp3 for BnTrain {
    fn name(&self) -> &'static str {
        "batch-norm-train"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l1.shape().dims4()?;
        let f = |s, l| cpu_f32(s, l, "batch_norm_train");
        let (x, gamma, beta) = (f(s1, l1)?, f(s2, l2)?, f(s3, l3)?);
        let hw = h * w;
        let (mean, var) = moments(x, n, c, hw);
        let mut out = vec![0f32; x.len()];
        vectorised(#[inline(always)] || {
            for b in 0..n {
                for ch in 0..c {
                    let scale = gamma[ch] / (var[ch] + self.eps).sqrt();
                    let shift = beta[ch] - mean[ch] * scale;
                    let o = (b * c + ch) * hw;
                    for (y, &v) in out[o..o + hw].iter_mut().zip(&x[o..o + hw]) {
                        let t = v * scale + shift;
                        *y = if self.relu { t.max(0.0) } else { t };
                    }
                }
            }
        });
        let mut s = self.stats.lock().map_err(|_| candle_core::Error::Msg("batch_norm_train: poisoned statistics".into()))?;
        *s = Stats { mean, var };
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, gamma: &Tensor, beta: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, c, h, w) = x.dims4()?;
        let hw = h * w;
        let count = (n * hw) as f64;
        let (mean, var) = {
            let s = self.stats.lock().map_err(|_| candle_core::Error::Msg("batch_norm_train: poisoned statistics".into()))?;
            (s.mean.clone(), s.var.clone())
        };
        let gm = gamma.detach().flatten_all()?.to_vec1::<f32>()?;
        let inv: Vec<f32> = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        let (dx, dgamma, dbeta) = with_data(&x.detach(), |xs| {
            with_data(&grad.detach(), |g| {
                with_data(&res.detach(), |r| {
                    // The gradient past the ReLU: zero where the output was clipped.
                    let relu = self.relu;
                    let gi = move |g: f32, r: f32| if relu && r <= 0.0 { 0.0 } else { g };
                    let plane = |b: usize, ch: usize| (b * c + ch) * hw..(b * c + ch + 1) * hw;
                    let mut dbeta = vec![0f32; c];
                    let mut dgamma = vec![0f32; c];
                    let mut dx = vec![0f32; xs.len()];
                    vectorised(#[inline(always)] || {
                        for ch in 0..c {
                            let (m, iv) = (mean[ch], inv[ch]);
                            let (mut sg, mut sgx) = (0f64, 0f64);
                            for b in 0..n {
                                let p = plane(b, ch);
                                let (gp, xp, rp) = (&g[p.clone()], &xs[p.clone()], &r[p]);
                                sg += lane_sum(gp, rp, rp, |g, r, _| gi(g, r));
                                sgx += lane_sum(gp, xp, rp, |g, x, r| gi(g, r) * ((x - m) * iv));
                            }
                            dbeta[ch] = sg as f32;
                            dgamma[ch] = sgx as f32;
                            let k = gm[ch] * iv;
                            let (mg, mgx) = ((sg / count) as f32, (sgx / count) as f32);
                            for b in 0..n {
                                let p = plane(b, ch);
                                for (((d, &gv), &xv), &rv) in dx[p.clone()].iter_mut().zip(&g[p.clone()]).zip(&xs[p.clone()]).zip(&r[p]) {
                                    *d = k * (gi(gv, rv) - mg - (xv - m) * iv * mgx);
                                }
                            }
                        }
                    });
                    Ok((dx, dgamma, dbeta))
                })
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
    use candle_core::{Device, Var};

    /// Forward, statistics and all three gradients against candle's composite of the same
    /// normalisation, with and without the ReLU, on odd shapes and a batch of two.
    #[test]
    fn batch_norm_train_matches_candles_composite() {
        let dev = Device::Cpu;
        for &(n, c, h, w) in &[(1, 3, 5, 7), (2, 4, 3, 6), (1, 1, 1, 9), (2, 2, 4, 4)] {
            for relu in [false, true] {
                let x = Var::from_tensor(&(Tensor::randn(0f32, 2.0, (n, c, h, w), &dev).unwrap() + 0.5).unwrap()).unwrap();
                let gamma = Var::from_tensor(&Tensor::randn(1f32, 0.5, (1, c, 1), &dev).unwrap()).unwrap();
                let beta = Var::from_tensor(&Tensor::randn(0f32, 0.5, (1, c, 1), &dev).unwrap()).unwrap();
                // A fixed random weighting of the outputs, so the gradients are not uniform.
                let wgt = Tensor::randn(0f32, 1.0, (n, c, h, w), &dev).unwrap();
                let (ours, mean, var) = batch_norm_train(x.as_tensor(), gamma.as_tensor(), beta.as_tensor(), 1e-5, relu).unwrap();
                let y = x.as_tensor().reshape((n, c, h * w)).unwrap();
                let m = y.mean_keepdim(2).unwrap().mean_keepdim(0).unwrap();
                let centred = y.broadcast_sub(&m).unwrap();
                let v = centred.sqr().unwrap().mean_keepdim(2).unwrap().mean_keepdim(0).unwrap();
                let scale = (gamma.as_tensor() * (&v + 1e-5).unwrap().sqrt().unwrap().recip().unwrap()).unwrap();
                let mut theirs = centred.broadcast_mul(&scale).unwrap().broadcast_add(beta.as_tensor()).unwrap().reshape((n, c, h, w)).unwrap();
                if relu {
                    theirs = theirs.relu().unwrap();
                }
                let close = |a: &Tensor, b: &Tensor, what: &str| assert_close(a, b, 2e-5, &format!("{n}x{c}x{h}x{w} relu {relu}: {what}"));
                close(&ours, &theirs, "output");
                close(&Tensor::new(mean, &dev).unwrap(), &m.flatten_all().unwrap(), "mean");
                close(&Tensor::new(var, &dev).unwrap(), &v.flatten_all().unwrap(), "variance");
                let go = (&ours * &wgt).unwrap().sum_all().unwrap().backward().unwrap();
                let gt = (&theirs * &wgt).unwrap().sum_all().unwrap().backward().unwrap();
                for (t, what) in [(x.as_tensor(), "input gradient"), (gamma.as_tensor(), "gamma gradient"), (beta.as_tensor(), "beta gradient")] {
                    close(go.get(t).unwrap(), gt.get(t).unwrap(), what);
                }
            }
        }
    }

    #[test]
    fn a_wrong_channel_count_is_an_error() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 3, 2, 2), candle_core::DType::F32, &dev).unwrap();
        let g = Tensor::ones(2, candle_core::DType::F32, &dev).unwrap();
        assert!(batch_norm_train(&x, &g, &g, 1e-5, false).is_err());
    }
}
