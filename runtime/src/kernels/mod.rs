//! Compute kernels. Each op has a portable scalar path (the oracle) and AVX2+FMA and
//! AVX-512 paths; the instruction set is chosen once, when an engine is built, as a table
//! of function pointers ([`Kernels`]), never in the hot path. Names say op, dtype and ISA.

pub mod bf16;
pub mod buf;
pub mod elem;
pub mod elementwise;
pub mod gemm;
pub mod micro;
pub mod peak;
pub mod winograd;

pub use buf::Buf;
pub use elem::{f16, Elem};
pub use gemm::{pack_b, pack_b_transposed, packed_len, Gemm, Panels};

/// An instruction set the kernels are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    Scalar,
    Avx2,
    Avx512,
}

impl Isa {
    /// The best instruction set this CPU runs.
    pub fn detect() -> Isa {
        *Isa::available().last().unwrap_or(&Isa::Scalar)
    }

    /// Every instruction set this CPU runs, scalar first.
    pub fn available() -> Vec<Isa> {
        let mut v = vec![Isa::Scalar];
        #[cfg(target_arch = "x86_64")]
        {
            // F16C: the half variant's conversions (every AVX2 CPU has it).
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") && is_x86_feature_detected!("f16c") {
                v.push(Isa::Avx2);
            }
            if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") && is_x86_feature_detected!("avx512vl") {
                v.push(Isa::Avx512);
            }
        }
        v
    }

    pub fn suffix(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }

    /// The kernel table of this ISA; `None` when the CPU lacks it.
    pub fn kernels(self) -> Option<Kernels> {
        if !Isa::available().contains(&self) {
            return None;
        }
        use elementwise as e;
        Some(match self {
            Isa::Scalar => Kernels {
                isa: self,
                gemm: Gemm { isa: self, mr: micro::scalar::MR, nr: micro::scalar::NR, kernel: micro::scalar::kernel, kernel_h: micro::scalar::kernel_h, kernel_g: micro::scalar::kernel_g, kernel_gh: micro::scalar::kernel_gh, h2f: elem::h2f__scalar },
                linear_gemm: gemm::any_depth,
                bf16: bf16::Bf16Gemm::scalar(),
                bf16_attention: false,
                conv_gemm: gemm::any_depth,
                f2h: elem::f2h__scalar,
                exp_sub_sum: e::exp_sub_sum_f32__scalar,
                row_max: e::row_max_f32__scalar,
                gelu: e::gelu_f32__scalar,
                layer_norm: e::layer_norm_f32__scalar,
                window_dots: e::window_dots_f32__scalar,
                bilinear_add: e::bilinear_add_f32__scalar,
                inv_norms: e::inv_norms_f32__scalar,
                wino_input: winograd::wino_input__scalar::<f32>,
                wino_output: winograd::wino_output__scalar::<f32>,
                wino_input_h: winograd::wino_input__scalar::<f16>,
                wino_output_h: winograd::wino_output__scalar::<f16>,
            },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => Kernels {
                isa: self,
                gemm: Gemm { isa: self, mr: micro::avx2::MR, nr: micro::avx2::NR, kernel: micro::avx2::kernel, kernel_h: micro::avx2::kernel_h, kernel_g: micro::avx2::kernel_g, kernel_gh: micro::avx2::kernel_gh, h2f: elem::h2f__avx2 },
                linear_gemm: gemm::any_depth,
                bf16: bf16::Bf16Gemm::scalar(),
                bf16_attention: false,
                conv_gemm: gemm::any_depth,
                f2h: elem::f2h__avx2,
                exp_sub_sum: e::exp_sub_sum_f32__avx2,
                row_max: e::row_max_f32__avx2,
                gelu: e::gelu_f32__avx2,
                layer_norm: e::layer_norm_f32__avx2,
                window_dots: e::window_dots_f32__avx2,
                bilinear_add: e::bilinear_add_f32__avx2,
                inv_norms: e::inv_norms_f32__avx2,
                wino_input: winograd::wino_input__avx2::<f32>,
                wino_output: winograd::wino_output__avx2::<f32>,
                wino_input_h: winograd::wino_input__avx2::<f16>,
                wino_output_h: winograd::wino_output__avx2::<f16>,
            },
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => Kernels {
                isa: self,
                gemm: Gemm { isa: self, mr: micro::avx512::MR, nr: micro::avx512::NR, kernel: micro::avx512::kernel, kernel_h: micro::avx512::kernel_h, kernel_g: micro::avx512::kernel_g, kernel_gh: micro::avx512::kernel_gh, h2f: elem::h2f__avx512 },
                linear_gemm: gemm::any_depth,
                bf16: bf16::Bf16Gemm::detect(),
                bf16_attention: false,
                conv_gemm: gemm::any_depth,
                f2h: elem::f2h__avx512,
                exp_sub_sum: e::exp_sub_sum_f32__avx512,
                row_max: e::row_max_f32__avx512,
                gelu: e::gelu_f32__avx512,
                layer_norm: e::layer_norm_f32__avx512,
                window_dots: e::window_dots_f32__avx512,
                bilinear_add: e::bilinear_add_f32__avx512,
                inv_norms: e::inv_norms_f32__avx512,
                wino_input: winograd::wino_input__avx512::<f32>,
                wino_output: winograd::wino_output__avx512::<f32>,
                wino_input_h: winograd::wino_input__avx512::<f16>,
                wino_output_h: winograd::wino_output__avx512::<f16>,
            },
            #[cfg(not(target_arch = "x86_64"))]
            _ => return None,
        })
    }
}

/// The function table of one ISA.
#[derive(Debug, Clone, Copy)]
pub struct Kernels {
    pub isa: Isa,
    pub gemm: Gemm,
    /// The GEMM a linear layer of depth `k` runs: `gemm` itself, or (set by an engine
    /// from its spec's generated kernels) a tile with that depth fixed at compile time.
    pub linear_gemm: fn(usize, Gemm) -> Gemm,
    /// The linear layers' GEMM with bf16 products (`EngineOptions::bf16_products`): on
    /// AVX-512 CPUs with BF16 its own kernel, elsewhere the scalar oracle.
    pub bf16: bf16::Bf16Gemm,
    /// Attention's two products (Q·Kᵀ, P·V) in bf16 too: set by an engine with
    /// `EngineOptions::bf16_products` where `bf16` is the CPU's own and the tile 32 wide.
    pub bf16_attention: bool,
    /// The same for a convolution's GEMM depth (a kernel row, a window or `cin`).
    pub conv_gemm: fn(usize, Gemm) -> Gemm,
    /// `x[i] = exp(x[i] - max)`, returns the sum.
    pub exp_sub_sum: fn(&mut [f32], f32) -> f32,
    /// Largest element.
    pub row_max: fn(&[f32]) -> f32,
    /// GELU (tanh approximation) in place.
    pub gelu: fn(&mut [f32]),
    /// LayerNorm of one vector in place: `(x - mean) / sqrt(var + eps) * w + b`.
    pub layer_norm: fn(&mut [f32], &[f32], &[f32], f32),
    /// The refinement window's correlation, one row: `out[p] = <d, px[p·F..(p+1)·F]>`.
    pub window_dots: fn(&[f32], &[f32], &mut [f32]),
    /// The FPN's bilinear upsample + add on a chunk of one output row (f32).
    pub bilinear_add: elementwise::BilinearAddFn,
    /// Each pixel's inverse feature norm (the max-norm window argmax), `window_dots`' bits.
    pub inv_norms: fn(&[f32], &mut [f32]),
    /// f32 → half slice conversion (round to nearest even), the half variant's stores; its
    /// loads widen with `gemm.h2f`.
    pub f2h: elem::F2H,
    /// Winograd F(4×4, 3×3) input and output transforms of a block of tiles.
    pub wino_input: winograd::InputFn<f32>,
    pub wino_output: winograd::OutputFn<f32>,
    pub wino_input_h: winograd::InputFn<f16>,
    pub wino_output_h: winograd::OutputFn<f16>,
}
