//! The CNNs: backbone (ResNet-style stages) and the refinement CNN with its FPN.

use std::cell::RefCell;

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use sam_spec::{Cnn as CnnSpec, Stage, Upsample};

use super::train_bn::batch_norm_train;
use super::train_conv::conv2d_train;

const BN_EPS: f64 = 1e-5;

/// Batch statistics seen in training mode: `(batch norm prefix, mean, variance)`, for the
/// trainer to fold into the running statistics after the step.
pub type BnUpdates = RefCell<Vec<(String, Tensor, Tensor)>>;

/// How BatchNorm normalises: with its running statistics, or (training) with the batch's.
#[derive(Clone, Copy)]
pub enum Mode<'a> {
    Eval,
    Train(&'a BnUpdates),
}

/// conv (no bias) → BatchNorm. ReLU is the caller's.
#[derive(Debug, Clone)]
pub struct ConvBn {
    weight: Tensor,
    scale: Tensor,
    shift: Tensor,
    gamma: Tensor,
    beta: Tensor,
    bn_name: String,
    stride: usize,
    padding: usize,
}

impl ConvBn {
    pub fn new(vb: VarBuilder, conv: &str, bn: &str, cin: usize, cout: usize, k: usize, stride: usize) -> Result<Self> {
        let weight = vb.pp(conv).get((cout, cin, k, k), "weight")?;
        let bn = vb.pp(bn);
        let gamma = bn.get(cout, "weight")?;
        let beta = bn.get(cout, "bias")?;
        let mean = bn.get(cout, "running_mean")?;
        let var = bn.get(cout, "running_var")?;
        // Inference BatchNorm is an affine map per channel: y = x * scale + shift.
        let scale = (&gamma / (var + BN_EPS)?.sqrt()?)?;
        let shift = (&beta - (&mean * &scale)?)?;
        let c = (1, cout, 1, 1);
        Ok(Self {
            weight,
            scale: scale.reshape(c)?,
            shift: shift.reshape(c)?,
            // [1, c, 1]: training normalises [n, c, h·w].
            gamma: gamma.reshape((1, cout, 1))?,
            beta: beta.reshape((1, cout, 1))?,
            bn_name: bn.prefix(),
            stride,
            padding: k / 2,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_mode(x, Mode::Eval)
    }

    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        self.forward_relu(x, mode, false)
    }

    /// Convolution, BatchNorm, then a ReLU if `relu` (fused with the norm in training).
    pub fn forward_relu(&self, x: &Tensor, mode: Mode, relu: bool) -> Result<Tensor> {
        match mode {
            Mode::Eval => {
                let y = x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?;
                let y = y.broadcast_mul(&self.scale)?.broadcast_add(&self.shift)?;
                if relu {
                    y.relu()
                } else {
                    Ok(y)
                }
            }
            Mode::Train(updates) => {
                let y = conv2d_train(x, &self.weight, self.padding, self.stride)?;
                let (n, _, h, w) = y.dims4()?;
                let (out, mean, var) = batch_norm_train(&y, &self.gamma, &self.beta, BN_EPS as f32, relu)?;
                let count = (n * h * w) as f32;
                let unbiased: Vec<f32> = var.iter().map(|v| v * (count / (count - 1.0).max(1.0))).collect();
                let c = mean.len();
                updates.borrow_mut().push((
                    self.bn_name.clone(),
                    Tensor::from_vec(mean, c, x.device())?,
                    Tensor::from_vec(unbiased, c, x.device())?,
                ));
                Ok(out)
            }
        }
    }
}

/// ResNet basic block: conv3x3(stride)-BN-ReLU-conv3x3-BN, plus shortcut, then ReLU.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
    relu: bool,
}

impl BasicBlock {
    pub fn new(vb: VarBuilder, cin: usize, cout: usize, stride: usize, relu: bool) -> Result<Self> {
        let conv1 = ConvBn::new(vb.clone(), "conv1", "bn1", cin, cout, 3, stride)?;
        let conv2 = ConvBn::new(vb.clone(), "conv2", "bn2", cout, cout, 3, 1)?;
        let downsample = if stride != 1 || cin != cout {
            Some(ConvBn::new(vb.pp("downsample"), "conv", "bn", cin, cout, 1, stride)?)
        } else {
            None
        };
        Ok(Self { conv1, conv2, downsample, relu })
    }

    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let y = self.conv1.forward_relu(x, mode, true)?;
        let y = self.conv2.forward_mode(&y, mode)?;
        let short = match &self.downsample {
            Some(d) => d.forward_mode(x, mode)?,
            None => x.clone(),
        };
        let y = (y + short)?;
        if self.relu {
            y.relu()
        } else {
            Ok(y)
        }
    }
}

#[derive(Debug, Clone)]
enum Layer {
    Conv { conv: ConvBn, relu: bool },
    Residual(Vec<BasicBlock>),
}

/// A CNN built from a spec's stage list; `forward` returns every stage's output (the FPN's
/// taps), the last one being the features.
#[derive(Debug, Clone)]
pub struct Cnn {
    layers: Vec<Layer>,
}

impl Cnn {
    pub fn new(vb: VarBuilder, spec: &CnnSpec, cin: usize) -> Result<Self> {
        let vb = vb.pp("stages");
        let n = spec.stages.len();
        let mut c = cin;
        let mut layers = Vec::with_capacity(n);
        for (s, stage) in spec.stages.iter().enumerate() {
            let last = s + 1 == n;
            let vs = vb.pp(s);
            layers.push(match *stage {
                Stage::Conv { channels, kernel, stride } => Layer::Conv {
                    conv: ConvBn::new(vs, "conv", "bn", c, channels, kernel, stride)?,
                    relu: !last || spec.last_relu,
                },
                Stage::Residual { channels, blocks, stride } => {
                    let vbl = vs.pp("blocks");
                    let mut v = Vec::with_capacity(blocks);
                    for b in 0..blocks {
                        let (bin, bstride) = if b == 0 { (c, stride) } else { (channels, 1) };
                        let relu = !(last && b + 1 == blocks) || spec.last_relu;
                        v.push(BasicBlock::new(vbl.pp(b), bin, channels, bstride, relu)?);
                    }
                    Layer::Residual(v)
                }
            });
            c = stage.channels();
        }
        Ok(Self { layers })
    }

    /// Every stage's output, in order.
    pub fn forward_taps(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        self.forward_taps_mode(x, Mode::Eval)
    }

    pub fn forward_taps_mode(&self, x: &Tensor, mode: Mode) -> Result<Vec<Tensor>> {
        let mut taps = Vec::with_capacity(self.layers.len());
        let mut x = x.clone();
        for layer in &self.layers {
            x = match layer {
                Layer::Conv { conv, relu } => {
                    conv.forward_relu(&x, mode, *relu)?
                }
                Layer::Residual(blocks) => {
                    let mut y = x;
                    for b in blocks {
                        y = b.forward(&y, mode)?;
                    }
                    y
                }
            };
            taps.push(x.clone());
        }
        Ok(taps)
    }

    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let mut taps = self.forward_taps_mode(x, mode)?;
        Ok(taps.pop().expect("validated spec has stages"))
    }
}

/// FPN over every tap: 1×1 lateral convs (with bias), a top-down pass that upsamples
/// (nearest or bilinear, ×2 per halving) and adds, then upsampling to full resolution if
/// the finest tap is coarser than the image.
#[derive(Debug, Clone)]
pub struct Fpn {
    laterals: Vec<candle_nn::Conv2d>,
    upsample: Upsample,
}

/// `x [n, c, h', w']` upsampled to `[n, c, h, w]`.
pub fn upsample(x: &Tensor, h: usize, w: usize, mode: Upsample) -> Result<Tensor> {
    match mode {
        Upsample::Nearest => x.upsample_nearest2d(h, w),
        // Two gathers and a blend per axis, width first: differentiable, which candle's
        // upsample_bilinear2d is not (its backward bails), and the same taps.
        Upsample::Bilinear => {
            let (_, _, hs, ws) = x.dims4()?;
            let x = blend_axis(x, 3, ws, w)?;
            blend_axis(&x, 2, hs, h)
        }
    }
}

/// Bilinear resampling of axis `dim` from `n_in` to `n_out` (half-pixel centres).
fn blend_axis(x: &Tensor, dim: usize, n_in: usize, n_out: usize) -> Result<Tensor> {
    let s = n_out / n_in;
    let (mut i0, mut i1, mut w1) = (Vec::with_capacity(n_out), Vec::with_capacity(n_out), Vec::with_capacity(n_out));
    for o in 0..n_out {
        let (a, b, l) = crate::engine::ops::bilinear_taps(o, s, n_in);
        i0.push(a as u32);
        i1.push(b as u32);
        w1.push(l);
    }
    let (x, dev) = (&x.contiguous()?, x.device());
    let mut shape = [1usize; 4];
    shape[dim] = n_out;
    let w0: Vec<f32> = w1.iter().map(|l| 1.0 - l).collect();
    let (w0, w1) = (Tensor::from_vec(w0, &shape, dev)?, Tensor::from_vec(w1, &shape, dev)?);
    let a = x.index_select(&Tensor::from_vec(i0, n_out, dev)?, dim)?.broadcast_mul(&w0)?;
    let b = x.index_select(&Tensor::from_vec(i1, n_out, dev)?, dim)?.broadcast_mul(&w1)?;
    a + b
}

impl Fpn {
    pub fn new(vb: VarBuilder, spec: &CnnSpec, channels: usize, upsample: Upsample) -> Result<Self> {
        let vb = vb.pp("lateral");
        let laterals = spec
            .stages
            .iter()
            .enumerate()
            .map(|(i, st)| {
                let v = vb.pp(i);
                let w = v.get((channels, st.channels(), 1, 1), "weight")?;
                let b = v.get(channels, "bias")?;
                Ok(candle_nn::Conv2d::new(w, Some(b), Default::default()))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { laterals, upsample })
    }

    /// `taps` from [`Cnn::forward_taps`]; returns `[1, channels, height, width]`.
    pub fn forward(&self, taps: &[Tensor], height: usize, width: usize) -> Result<Tensor> {
        let mut p: Option<Tensor> = None;
        for (tap, lat) in taps.iter().zip(&self.laterals).rev() {
            let l = lat.forward(tap)?;
            p = Some(match p {
                None => l,
                Some(p) => {
                    let (_, _, h, w) = l.dims4()?;
                    let p = if p.dims4()?.2 != h { upsample(&p, h, w, self.upsample)? } else { p };
                    (p + l)?
                }
            });
        }
        let p = p.expect("validated spec has stages");
        if p.dims4()?.2 != height {
            upsample(&p, height, width, self.upsample)
        } else {
            Ok(p)
        }
    }
}
