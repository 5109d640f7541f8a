//! Every tolerance the equivalence tests use, in one place, with the worst error observed
//! (this machine, `cargo test --release`, all ISAs) so that a regression shows as a number.
//! Paths with the same reduction order are compared bit-exactly and have no entry here.

/// Engine vs candle reference, correspondence map values (sam-tiny, random weights).
/// Worst observed: 1.9e-5.
pub const MAP_ABS: f32 = 2e-3;

/// Engine vs candle reference, tokens after backbone + positional MLP. Worst observed: 1.9e-5.
pub const TOKEN_ABS: f32 = 1e-4;

/// A refined match may differ from the reference only where the reference's best two
/// window scores are closer than this. Worst observed gap at a disagreement: none seen.
pub const WINDOW_TIE: f32 = 1e-3;

/// SIMD GEMM vs an f64 reference, relative to `1 + |c|`, per sqrt(k). Worst observed: 7.8e-7 (AVX2/AVX-512), 5.7e-7 (scalar); grouped (convolution rows in place): 6.4e-7 (AVX2/AVX-512), 5.2e-7 (scalar).
pub const GEMM_REL_PER_SQRT_K: f64 = 4e-5;

/// Convolution + folded BatchNorm + residual vs candle, absolute over max(1, max |y|).
/// Worst observed (500 cases each): 1.4e-5 for Winograd F(4×4, 3×3) (its points ±2 and
/// 1/24 weights amplify rounding; F(2×2) measured 1.5e-6), 1.7e-6 for the direct path.
pub const CONV_REL: f32 = 1e-4;

/// The same with half storage (input, weights, residual and output rounded to half,
/// products and sums f32), against candle's f32 convolution. Worst observed (the cases
/// raised to 200): 7.7e-4 direct (1412 runs); 1.05e-2 Winograd (285 runs), whose
/// transformed weights `U` are rounded to half and amplified by F(4×4)'s points.
pub const F16_CONV_REL: f32 = 2e-3;
pub const F16_WINOGRAD_REL: f32 = 3e-2;

/// The softmax exponential (`exp_sub_sum`) vs libm, relative, on a 200,001-point sweep of
/// [-87, 88]: `EXP_REL + EXP_REL_PER_X · |x|` (the polynomial's 1.9e-7, plus the rounding of
/// `x log2 e`, 2^-24 · ln 2 · |x| log2 e = 6e-8 · |x|). Worst observed: 0.85 of the bound.
pub const EXP_REL: f64 = 4e-7;
pub const EXP_REL_PER_X: f64 = 8e-8;

/// GELU (tanh form) vs f64, absolute over 1 + |y|, same sweep / 8. Worst observed: 3.1e-7.
pub const GELU_ABS: f64 = 2e-6;

/// f16 engine vs f32 engine (sam-tiny and two ablations, random weights, real crops): map
/// values relative to the largest |value| of the f32 maps; an argmax may differ only where
/// the f32 map's top two are closer than this (same scale). Worst observed: 2.4e-3 (dense
/// masks, added PE), 1.1e-3 (sam-tiny), 8.6e-4 (no latents, output CA or refinement).
pub const F16_MAP_REL: f32 = 1e-2;

/// f16 vs f32: a refined match may differ only where the f32 window's best two scores are
/// closer than this, relative to the best (the scores the window's argmax ranks: dot
/// products, or the max-norm's). Worst observed at a difference: 3.3e-4 (the max-norm
/// ablation; 2.2e-4 with the dot).
pub const F16_WINDOW_REL: f32 = 2e-3;

/// `EngineOptions::bf16_products` vs the f32 engine, as `F16_MAP_REL` and
/// `F16_WINDOW_REL` (bf16 keeps 8 significant bits, half 11). Worst observed: map 6.4e-3
/// (sam-tiny, attention in bf16 too), window gap at a difference 2.5e-4 (the ablations);
/// the bf16 attention against the f32 kernel alone, 5.8e-3 of its largest |output|
/// (`tests/kernels.rs`). The SIMD bf16 GEMM equals its scalar oracle bit for bit, so it
/// has no entry of its own.
pub const BF16_MAP_REL: f32 = 2e-2;
pub const BF16_WINDOW_REL: f32 = 2e-3;

/// FPN upsample + add (nearest, bilinear) and the reference's bilinear form vs candle's
/// ops, absolute (operands of unit scale); nearest is exact. Worst observed (300 cases):
/// 9.5e-7 (engine bilinear), 4.8e-7 (reference bilinear).
pub const UPSAMPLE_ABS: f32 = 1e-5;

/// The same with half storage, relative to max(1, max |y|): the operands' and the result's
/// rounding to half (2^-11 each). Worst observed (300 cases): 8.1e-4.
pub const F16_UPSAMPLE_REL: f32 = 2e-3;
