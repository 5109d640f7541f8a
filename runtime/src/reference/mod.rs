//! The candle reference graph of a spec: the oracle for the generated engine and the model
//! that training differentiates. Built from a `VarBuilder` whose names are the weight
//! schema's (`vb.pp("latent").pp("self").pp(3)`). Five ops are ours, each tested against
//! candle's own: the attention's softmax (`softmax`), the (split) LayerNorm (`layer_norm`), the
//! linear layers' bias (`linear`) and, in training mode, the CNNs'
//! convolutions (`train_conv`) and BatchNorm with its ReLU (`train_bn`), each with a
//! hand-written backward pass where candle's were most of a training step.

mod attention;
mod cnn;
mod layer_norm;
mod linear;
mod model;
pub(crate) mod softmax;
mod structured;
mod train_bn;
mod train_conv;

pub use attention::AttentionBlock;
pub use cnn::{upsample, BasicBlock, BnUpdates, Cnn, ConvBn, Fpn, Mode};
pub use model::{
    cell_centre, Coefficients, Encoded, LatentStack, Outputs, PositionalEncoding, Refiner, Sam, StackOutput,
};
pub use structured::{Mlp, Norm, StructuredLinear};

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;

use crate::weights::Weights;

/// The f32 data a custom op's `cpu_fwd` receives, which must be contiguous (`op` names the
/// op in the error).
pub(crate) fn cpu_f32<'a>(s: &'a candle_core::CpuStorage, l: &candle_core::Layout, op: &str) -> Result<&'a [f32]> {
    let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("{op}: non-contiguous input") };
    Ok(&s.as_slice::<f32>()?[a..b])
}

/// Test helper: the largest difference between two tensors, at most `tol` times the
/// larger of 1 and `want`'s largest magnitude.
#[cfg(test)]
pub(crate) fn assert_close(got: &Tensor, want: &Tensor, tol: f32, what: &str) {
    let a = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let scale = b.iter().fold(1f32, |s, v| s.max(v.abs()));
    let err = a.iter().zip(&b).fold(0f32, |e, (p, q)| e.max((p - q).abs()));
    assert!(err <= tol * scale, "{what} off by {err} (scale {scale})");
}

/// Runs `f` compiled for AVX2 where the CPU has it (std's cached feature test), else as
/// built: the training ops' row loops vectorise 8 wide instead of 4. The same operations
/// either way (Rust never contracts to FMA), so the same bits. Mark the closure
/// `#[inline(always)]`: LLVM otherwise keeps a large one out of line, built without AVX2.
#[inline(always)]
pub(crate) fn vectorised<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        unsafe fn avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        // SAFETY: the CPU has AVX2.
        return unsafe { avx2(f) };
    }
    f()
}

/// `Σ f(a_i, b_i, c_i)` with f32 partial sums over 8 lanes, added into an f64 every 1,024
/// terms: it vectorises (a sequential f64 sum is latency-bound) and keeps about f64's
/// accuracy over BatchNorm's planes of 10^5 terms. Call inside [`vectorised`].
#[inline(always)]
pub(crate) fn lane_sum(a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32) -> f64 {
    const BLOCK: usize = 1024;
    let n = a.len().min(b.len()).min(c.len());
    let mut total = 0f64;
    for s in (0..n).step_by(BLOCK) {
        let e = (s + BLOCK).min(n);
        let (a, b, c) = (&a[s..e], &b[s..e], &c[s..e]);
        let mut lanes = [0f32; 8];
        let full = a.len() / 8 * 8;
        for ((ca, cb), cc) in a[..full].chunks_exact(8).zip(b[..full].chunks_exact(8)).zip(c[..full].chunks_exact(8)) {
            for l in 0..8 {
                lanes[l] += f(ca[l], cb[l], cc[l]);
            }
        }
        for i in full..a.len() {
            total += f(a[i], b[i], c[i]) as f64;
        }
        for v in lanes {
            total += v as f64;
        }
    }
    total
}

/// Run `f` on a tensor's f32 data without copying it (the custom ops' backward passes).
pub(crate) fn with_data<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    let candle_core::Storage::Cpu(s) = &*st else { candle_core::bail!("CPU tensors only") };
    f(cpu_f32(s, l, "with_data")?)
}

/// Checked weights as candle tensors.
pub fn tensors(weights: &Weights, device: &Device) -> Result<HashMap<String, Tensor>> {
    weights
        .tensors
        .iter()
        .map(|(n, (shape, data))| Ok((n.clone(), Tensor::from_slice(data, shape.as_slice(), device)?)))
        .collect()
}

/// A `VarBuilder` over checked weights.
pub fn var_builder(weights: &Weights, device: &Device) -> Result<VarBuilder<'static>> {
    Ok(VarBuilder::from_tensors(tensors(weights, device)?, DType::F32, device))
}

/// Candle tensors back into a `Weights` (for saving trained weights).
pub fn to_weights(tensors: &HashMap<String, Tensor>) -> Result<Weights> {
    let mut out = std::collections::BTreeMap::new();
    for (n, t) in tensors {
        let t = t.to_dtype(DType::F32)?;
        out.insert(n.clone(), (t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?));
    }
    Ok(Weights { tensors: out })
}
