//! The CNNs' convolution in training. Candle's conv2d is a tiled im2col whose writes are
//! scattered a tile apart, and its backward a direct `conv_transpose2d` loop plus a second
//! tiled im2col; together they took most of a sam-tiny training step (`perf`). Here each
//! pass is one row-major im2col (contiguous runs at stride 1) and one GEMM: the forward
//! `W · col`, the weight gradient `G · colᵀ`, the input gradient `col2im(Wᵀ · G)` (the
//! adjoint of im2col, a scatter-add), the last skipped for an input that needs no gradient
//! (the image).

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use std::sync::Mutex;

/// `x.conv2d(w, padding, stride, 1, 1)` for `x [n, c, h, w]`, `w [cout, c, k, k]`.
pub fn conv2d_train(x: &Tensor, w: &Tensor, padding: usize, stride: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&w.contiguous()?, ConvTrain { padding, stride, cols: Mutex::new(Vec::new()) })
}

struct ConvTrain {
    padding: usize,
    stride: usize,
    /// The forward's im2col per image, kept for the weight gradient (the backward built
    /// them again: 4% of a matcher step).
    cols: Mutex<Vec<Tensor>>,
}

/// One image's convolution geometry.
#[derive(Clone, Copy)]
struct Geometry {
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    p: usize,
    s: usize,
    ho: usize,
    wo: usize,
}

impl Geometry {
    fn new(c: usize, h: usize, w: usize, k: usize, p: usize, s: usize) -> Result<Self> {
        if s == 0 || h + 2 * p < k || w + 2 * p < k {
            bail!("conv2d_train: a {k}x{k} kernel at stride {s}, padding {p} does not fit {h}x{w}");
        }
        Ok(Geometry { c, h, w, k, p, s, ho: (h + 2 * p - k) / s + 1, wo: (w + 2 * p - k) / s + 1 })
    }
    fn rows(&self) -> usize {
        self.c * self.k * self.k
    }
    fn pixels(&self) -> usize {
        self.ho * self.wo
    }
    /// Every run of `col[(c·k + ky)·k + kx][oy·wo + ox] = x[c][oy·s + ky − p][ox·s + kx − p]`
    /// that lies inside the image: `(offset in col, offset in x, length)`, x read at stride s.
    fn for_each_run(&self, mut f: impl FnMut(usize, usize, usize)) {
        let (k, p, s) = (self.k, self.p, self.s);
        for c in 0..self.c {
            for ky in 0..k {
                for kx in 0..k {
                    // Output columns whose input column kx + ox·s − p is inside 0..w.
                    let lo = (p.saturating_sub(kx)).div_ceil(s);
                    let hi = if self.w + p > kx { ((self.w - 1 + p - kx) / s + 1).min(self.wo) } else { 0 };
                    if lo >= hi {
                        continue;
                    }
                    let row = ((c * k + ky) * k + kx) * self.pixels();
                    for oy in 0..self.ho {
                        let Some(iy) = (oy * s + ky).checked_sub(p).filter(|&iy| iy < self.h) else { continue };
                        f(row + oy * self.wo + lo, (c * self.h + iy) * self.w + lo * s + kx - p, hi - lo);
                    }
                }
            }
        }
    }
    fn im2col(&self, x: &[f32]) -> Vec<f32> {
        // The runs come in increasing order, so `col` is written once, front to back: zeros
        // only for the padding between runs (a zero-filled buffer cost a second pass).
        let mut col = Vec::with_capacity(self.rows() * self.pixels());
        let s = self.s;
        self.for_each_run(|co, xo, n| {
            col.resize(co, 0.0);
            if s == 1 {
                col.extend_from_slice(&x[xo..xo + n]);
            } else {
                col.extend((0..n).map(|i| x[xo + i * s]));
            }
        });
        col.resize(self.rows() * self.pixels(), 0.0);
        col
    }
    /// The adjoint of `im2col`: adds every entry of `col` into the pixel it was read from.
    fn col2im(&self, col: &[f32], x: &mut [f32]) {
        let s = self.s;
        self.for_each_run(|co, xo, n| {
            let src = &col[co..co + n];
            if s == 1 {
                // Slices, not indices: bounds-checked indexing kept this loop scalar.
                x[xo..xo + n].iter_mut().zip(src).for_each(|(a, &v)| *a += v);
            } else {
                x[xo..].iter_mut().step_by(s).zip(src).for_each(|(a, &v)| *a += v);
            }
        });
    }
}

impl CustomOp2 for ConvTrain {
    fn name(&self) -> &'static str {
        "conv2d-train"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let ((n, c, h, w), (co, ci, k, k2)) = (l1.shape().dims4()?, l2.shape().dims4()?);
        if ci != c || k != k2 {
            bail!("conv2d_train: kernel {:?} for an input of {c} channels", l2.shape());
        }
        let (x, wt) = (super::cpu_f32(s1, l1, "conv2d_train")?, super::cpu_f32(s2, l2, "conv2d_train")?);
        let g = Geometry::new(c, h, w, k, self.padding, self.stride)?;
        let dev = candle_core::Device::Cpu;
        let wm = Tensor::from_slice(wt, (co, g.rows()), &dev)?;
        let mut out = Vec::with_capacity(n * co * g.pixels());
        for b in 0..n {
            let col = Tensor::from_vec(g.im2col(&x[b * c * h * w..(b + 1) * c * h * w]), (g.rows(), g.pixels()), &dev)?;
            if let Ok(mut cols) = self.cols.lock() {
                cols.push(col.clone());
            }
            super::with_data(&wm.matmul(&col)?, |y| {
                out.extend_from_slice(y);
                Ok(())
            })?;
        }
        Ok((CpuStorage::F32(out), Shape::from((n, co, g.ho, g.wo))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let ((n, c, h, wd), (co, _, k, _)) = (x.dims4()?, w.dims4()?);
        let g = Geometry::new(c, h, wd, k, self.padding, self.stride)?;
        let wm = w.detach().reshape((co, g.rows()))?;
        let grad = grad.detach().contiguous()?;
        let mut gw: Option<Tensor> = None;
        let mut gx = x.track_op().then(|| vec![0f32; n * c * h * wd]);
        let plane = c * h * wd;
        let cached = self.cols.lock().map(|mut c| std::mem::take(&mut *c)).unwrap_or_default();
        for b in 0..n {
            let gb = grad.get(b)?.reshape((co, g.pixels()))?;
            let col = match cached.get(b) {
                Some(col) if cached.len() == n => col.clone(),
                _ => {
                    let col = super::with_data(&x.detach(), |xs| Ok(g.im2col(&xs[b * plane..(b + 1) * plane])))?;
                    Tensor::from_vec(col, (g.rows(), g.pixels()), x.device())?
                }
            };
            let gwb = gb.matmul(&col.t()?)?;
            gw = Some(match gw {
                Some(a) => (a + gwb)?,
                None => gwb,
            });
            if let Some(gx) = gx.as_mut() {
                super::with_data(&wm.t()?.matmul(&gb)?, |gcol| {
                    g.col2im(gcol, &mut gx[b * plane..(b + 1) * plane]);
                    Ok(())
                })?;
            }
        }
        let gx = gx.map(|v| Tensor::from_vec(v, (n, c, h, wd), x.device())).transpose()?;
        Ok((gx, gw.map(|t| t.reshape(w.shape())).transpose()?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// Forward and gradients against candle's own conv2d and its backward, on the kernels,
    /// strides and paddings of the specs, with odd and even sides and a batch of two. (Candle's
    /// backward takes the output padding of both axes from the height, so with stride 2 its
    /// input gradient has the wrong width when the sides' parities differ; those cases are
    /// left out of the comparison.)
    #[test]
    fn conv2d_train_matches_candle() {
        let dev = Device::Cpu;
        let cases = [(1, 1, 4, 7, 1, 13, 10), (1, 3, 5, 3, 2, 12, 10), (2, 4, 6, 3, 2, 11, 13), (1, 5, 3, 1, 2, 9, 7), (1, 2, 3, 1, 2, 8, 12), (2, 2, 3, 3, 1, 7, 7), (1, 3, 4, 1, 1, 5, 6), (1, 2, 2, 3, 1, 1, 9)];
        for (i, &(n, cin, cout, k, s, h, w)) in cases.iter().enumerate() {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (n, cin, h, w), &dev).unwrap()).unwrap();
            let wt = Var::from_tensor(&Tensor::randn(0f32, 1.0, (cout, cin, k, k), &dev).unwrap()).unwrap();
            let ours = conv2d_train(x.as_tensor(), wt.as_tensor(), k / 2, s).unwrap();
            let theirs = x.as_tensor().conv2d(wt.as_tensor(), k / 2, s, 1, 1).unwrap();
            assert_eq!(ours.dims(), theirs.dims(), "case {i}: output shape");
            let err = |a: &Tensor, b: &Tensor| {
                let scale = b.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1.0);
                (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() / scale
            };
            assert!(err(&ours, &theirs) < 1e-5, "case {i}: forward off by {}", err(&ours, &theirs));
            // A loss whose gradient differs at every output position.
            let probe = Tensor::randn(0f32, 1.0, ours.shape(), &dev).unwrap();
            let go = (ours * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            let gt = (theirs * &probe).unwrap().sum_all().unwrap().backward().unwrap();
            for (name, v) in [("input", &x), ("weight", &wt)] {
                let (a, b) = (go.get(v).unwrap(), gt.get(v).unwrap());
                assert_eq!(a.dims(), b.dims(), "case {i}: {name} gradient shape");
                assert!(err(a, b) < 1e-5, "case {i}: {name} gradient off by {}", err(a, b));
            }
        }
    }

    /// An input that needs no gradient (the image) gets none; the kernel still does.
    #[test]
    fn a_constant_input_gets_no_gradient() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 1, 9, 8), &dev).unwrap();
        let wt = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 1, 7, 7), &dev).unwrap()).unwrap();
        let grads = conv2d_train(&x, wt.as_tensor(), 3, 1).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&x).is_none() && grads.get(wt.as_tensor()).is_some());
    }

    #[test]
    fn a_kernel_larger_than_the_padded_input_is_an_error() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 1, 2, 2), candle_core::DType::F32, &dev).unwrap();
        let wt = Tensor::zeros((1, 1, 7, 7), candle_core::DType::F32, &dev).unwrap();
        assert!(conv2d_train(&x, &wt, 1, 1).is_err());
    }
}
