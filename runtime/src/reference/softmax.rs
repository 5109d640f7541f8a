//! Softmax over the last dimension as one op with its own backward. Candle's fused
//! `softmax_last_dim` has no backward (gradients silently stop), and its differentiable
//! composite is five ops over the attention scores whose backward adds as many again, each
//! with a zero-filled gradient to accumulate into: a fifth of a sam-tiny training step.
//! Here the forward is one pass per row and the backward one more,
//! `dx = scale · y ⊙ (g − Σ g ⊙ y)`.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

use crate::kernels::elementwise::exp_f32;

/// `softmax(x · scale, -1)`, differentiable. The scale is applied inside the op (the same
/// f32 product as a separate multiply, so the same bits) so that the scores are not a full
/// tensor more, forward and backward.
pub fn softmax_last(x: &Tensor, scale: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op1(SoftmaxLast { scale })
}

struct SoftmaxLast {
    scale: f32,
}

/// Partial sums and maxima run over this many lanes, so that LLVM vectorises them (a
/// sequential f32 reduction cannot be reordered, and is latency-bound).
const LANES: usize = 8;

#[inline(always)]
fn row_max_impl(row: &[f32]) -> f32 {
    let mut m = [f32::NEG_INFINITY; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in m.iter_mut().zip(c) {
            *a = a.max(v);
        }
    }
    chunks.remainder().iter().chain(&m).copied().fold(f32::NEG_INFINITY, f32::max)
}

/// `Σ f(v)` over the row: partial sums over the lanes, then the tail in order.
#[inline(always)]
fn lane_sum_f32(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut s = [0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in s.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    let mut tail = 0f32;
    for &v in chunks.remainder() {
        tail += f(v);
    }
    s.iter().sum::<f32>() + tail
}

fn row_max(row: &[f32]) -> f32 {
    super::vectorised(#[inline(always)] || row_max_impl(row))
}

/// `Σ exp(v − max)` with Cephes' branch-free `exp_f32`, which vectorises (libm's scalar
/// `expf` was 6% of a training step).
fn exp_sum(row: &[f32], max: f32) -> f32 {
    super::vectorised(#[inline(always)] || lane_sum_f32(row, |v| exp_f32(v - max)))
}

/// One row's softmax, in place: the exponentials shifted by the row's maximum, over their sum.
pub(crate) fn softmax_row(row: &mut [f32]) {
    let max = row_max(row);
    let sum = super::vectorised(#[inline(always)] || {
        row.iter_mut().for_each(|v| *v = exp_f32(*v - max));
        lane_sum_f32(row, |v| v)
    });
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|v| *v *= inv);
}

/// `log Σ exp(row)`, shifted by the row's maximum.
pub(crate) fn logsumexp(row: &[f32]) -> f32 {
    let max = row_max(row);
    max + exp_sum(row, max).ln()
}

impl CustomOp1 for SoftmaxLast {
    fn name(&self) -> &'static str {
        "softmax-last"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = super::cpu_f32(s, l, "softmax_last")?;
        let n = l.shape().dims().last().copied().unwrap_or(1).max(1);
        let mut y: Vec<f32> = x.iter().map(|&v| v * self.scale).collect();
        y.chunks_exact_mut(n).for_each(softmax_row);
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let n = y.dims().last().copied().unwrap_or(1).max(1);
        let dx = super::with_data(&y.detach(), |ys| {
            super::with_data(&g.detach(), |gs| {
                let mut dx = vec![0f32; ys.len()];
                for ((yr, gr), dr) in ys.chunks_exact(n).zip(gs.chunks_exact(n)).zip(dx.chunks_exact_mut(n)) {
                    let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
                    dr.iter_mut().zip(yr.iter().zip(gr)).for_each(|(d, (&yv, &gv))| *d = self.scale * yv * (gv - dot));
                }
                Ok(dx)
            })
        })?;
        Ok(Some(Tensor::from_vec(dx, y.shape(), y.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var, D};

    /// The AVX2 build of the row helpers (`vectorised`) gives the portable build's bits, on
    /// lengths with and without a tail.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn avx2_row_helpers_give_the_portable_bits() {
        if !std::arch::is_x86_feature_detected!("avx2") {
            return;
        }
        for n in [1usize, 7, 8, 9, 300, 4803] {
            let row: Vec<f32> = (0..n).map(|i| ((i * 7919 % 113) as f32 - 56.0) * 0.37).collect();
            let (m, m2) = (row_max_impl(&row), row_max(&row));
            assert_eq!(m.to_bits(), m2.to_bits(), "max, {n}");
            let (sa, sb) = (lane_sum_f32(&row, |v| exp_f32(v - m)), exp_sum(&row, m));
            assert_eq!(sa.to_bits(), sb.to_bits(), "sum, {n}");
            let (mut a, mut b) = (row.clone(), row.clone());
            a.iter_mut().for_each(|v| *v = exp_f32(*v - m) * (1.0 / sa));
            softmax_row(&mut b);
            assert!(a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits()), "terms, {n}");
        }
    }

    /// Values and gradient against candle's differentiable composite (a multiply, then its
    /// softmax), on rows of several lengths and scales, with large and masked (very
    /// negative) scores.
    #[test]
    fn softmax_last_matches_candles_composite() {
        let dev = Device::Cpu;
        for (i, dims) in [vec![3usize, 7], vec![2, 5, 33], vec![1, 1], vec![4, 300]].into_iter().enumerate() {
            let mut t = (Tensor::randn(0f32, 4.0, dims.as_slice(), &dev).unwrap()).flatten_all().unwrap().to_vec1::<f32>().unwrap();
            t[0] = -1e9;
            let x = Var::from_tensor(&Tensor::from_vec(t, dims.as_slice(), &dev).unwrap()).unwrap();
            let scale = [1.0f32, 0.17, 2.5, 0.35][i];
            let ours = softmax_last(x.as_tensor(), scale).unwrap();
            let theirs = candle_nn::ops::softmax(&(x.as_tensor() * scale as f64).unwrap(), D::Minus1).unwrap();
            let err = |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err(&ours, &theirs) < 1e-6, "case {i}: values off by {}", err(&ours, &theirs));
            let probe = Tensor::randn(0f32, 1.0, ours.shape(), &dev).unwrap();
            let go = (ours * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let gt = (theirs * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let (a, b) = (go.get(&x).unwrap(), gt.get(&x).unwrap());
            assert!(err(a, b) < 1e-5, "case {i}: gradient off by {}", err(a, b));
        }
    }
}
