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

/// SIMD GEMM vs an f64 reference, relative to `1 + |c|`, per sqrt(k). Worst observed: 7.8e-7 (AVX2/AVX-512), 5.7e-7 (scalar).
pub const GEMM_REL_PER_SQRT_K: f64 = 4e-5;

/// exp_f32 vs libm, relative, on a 200,001-point sweep of [-87, 88]. Worst observed: 8.0e-8.
pub const EXP_REL: f64 = 5e-7;

/// GELU (tanh form) vs f64, absolute over 1 + |y|, same sweep / 8. Worst observed: 3.1e-7.
pub const GELU_ABS: f64 = 2e-6;

/// f16 engine vs f32 engine (sam-tiny, random weights, 192-pixel crops): map values; an
/// argmax or refined match may differ only where the f32 scores' top two are closer.
/// Worst observed: 3.2e-3 (AVX2/AVX-512), 2.9e-3 (scalar); 253/256 argmax agree.
pub const F16_MAP_ABS: f32 = 1e-2;
