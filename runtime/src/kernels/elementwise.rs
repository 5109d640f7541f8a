//! Elementwise and row kernels. Each is written once as plain Rust with no fused
//! multiply-adds, then compiled per ISA with `target_feature` so that LLVM vectorises it;
//! every ISA path therefore gives the same bits as the scalar oracle.
#![allow(non_snake_case)]

/// `exp(x)` for f32: range reduction by ln 2 and a degree-6 polynomial (Cephes `expf`),
/// relative error under 2e-7 on [-87, 88]; written without branches so that it vectorises.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = x.clamp(-87.336_55, 88.376_26);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    let bits = ((n as i32 + 127) as u32) << 23;
    y * f32::from_bits(bits)
}

#[inline(always)]
fn exp_sub_sum(x: &mut [f32], max: f32) -> f32 {
    // Eight partial sums: a fixed order, the same on every ISA.
    let mut s = [0f32; 8];
    let mut chunks = x.chunks_exact_mut(8);
    for c in &mut chunks {
        for (v, acc) in c.iter_mut().zip(s.iter_mut()) {
            *v = exp_f32(*v - max);
            *acc += *v;
        }
    }
    for (v, acc) in chunks.into_remainder().iter_mut().zip(s.iter_mut()) {
        *v = exp_f32(*v - max);
        *acc += *v;
    }
    ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7]))
}

#[inline(always)]
pub fn gelu_f32(x: f32) -> f32 {
    // 0.5 x (1 + tanh(u)) = x · (1 - 1 / (exp(2u) + 1)), u = sqrt(2/π) (x + 0.044715 x³)
    const C: f32 = 0.797_884_6;
    let u = C * (x + 0.044_715 * x * x * x);
    x * (1.0 - 1.0 / (exp_f32(2.0 * u) + 1.0))
}

#[inline(always)]
fn gelu(x: &mut [f32]) {
    for v in x {
        *v = gelu_f32(*v);
    }
}

#[inline(always)]
fn sum8(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut s = [0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (v, acc) in c.iter().zip(s.iter_mut()) {
            *acc += f(*v);
        }
    }
    for (v, acc) in chunks.remainder().iter().zip(s.iter_mut()) {
        *acc += f(*v);
    }
    ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7]))
}

#[inline(always)]
fn layer_norm(x: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
    let n = x.len() as f32;
    let mean = sum8(x, |v| v) / n;
    let var = sum8(x, |v| (v - mean) * (v - mean)) / n;
    let inv = 1.0 / (var + eps).sqrt();
    for ((v, &g), &bb) in x.iter_mut().zip(w).zip(b) {
        *v = (*v - mean) * inv * g + bb;
    }
}

macro_rules! per_isa {
    ($generic:ident: fn($($arg:ident: $ty:ty),*) $(-> $ret:ty)?; $scalar:ident, $avx2:ident, $avx512:ident) => {
        pub(crate) fn $scalar($($arg: $ty),*) $(-> $ret)? { $generic($($arg),*) }

        #[cfg(target_arch = "x86_64")]
        pub(crate) fn $avx2($($arg: $ty),*) $(-> $ret)? {
            #[target_feature(enable = "avx2,fma")]
            unsafe fn inner($($arg: $ty),*) $(-> $ret)? { $generic($($arg),*) }
            // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
            unsafe { inner($($arg),*) }
        }

        #[cfg(target_arch = "x86_64")]
        pub(crate) fn $avx512($($arg: $ty),*) $(-> $ret)? {
            #[target_feature(enable = "avx512f")]
            unsafe fn inner($($arg: $ty),*) $(-> $ret)? { $generic($($arg),*) }
            // SAFETY: only reachable through `Isa::kernels`, which checks the CPU.
            unsafe { inner($($arg),*) }
        }
    };
}

per_isa!(exp_sub_sum: fn(x: &mut [f32], max: f32) -> f32; exp_sub_sum_f32__scalar, exp_sub_sum_f32__avx2, exp_sub_sum_f32__avx512);
per_isa!(gelu: fn(x: &mut [f32]); gelu_f32__scalar, gelu_f32__avx2, gelu_f32__avx512);
per_isa!(layer_norm: fn(x: &mut [f32], w: &[f32], b: &[f32], eps: f32); layer_norm_f32__scalar, layer_norm_f32__avx2, layer_norm_f32__avx512);
