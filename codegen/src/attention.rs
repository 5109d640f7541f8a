//! Emitter: the attention kernel of a spec, per ISA, head width fixed at compile time.

use sam_spec::StaticSizes;

use crate::{render, template, DType};

/// Largest depth the GEMM's microkernel takes in one K block (`kernels::gemm::KC`).
pub const MAX_FIXED_DEPTH: usize = 256;

pub fn name(sizes: &StaticSizes, dtype: DType, isa: &str) -> String {
    format!("attn_online_{}_d{}__{isa}", dtype.as_str(), sizes.head_dim)
}

pub fn emit(sizes: &StaticSizes, dtype: DType, isa: &str, cfg: &str) -> String {
    // The depth-specialised microkernel only when one K block covers the head.
    let (micro, micro_h) = if sizes.head_dim <= MAX_FIXED_DEPTH {
        (format!("micro::{isa}::kernel_k::<HEAD_DIM>"), format!("micro::{isa}::kernel_hk::<HEAD_DIM>"))
    } else {
        (format!("micro::{isa}::kernel"), format!("micro::{isa}::kernel_h"))
    };
    render(
        template("attention.rs.tmpl"),
        &[
            ("heads", sizes.heads.to_string()),
            ("head_dim", sizes.head_dim.to_string()),
            ("isa", isa.to_string()),
            ("dtype", dtype.as_str().to_string()),
            ("cfg", cfg.to_string()),
            ("micro", micro),
            ("micro_h", micro_h),
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden;

    #[test]
    fn golden_attention_avx512() {
        let sizes = StaticSizes { d_model: 64, heads: 2, head_dim: 32, mlp_hidden: 128, latents: 8, queries: 16 };
        let got = emit(&sizes, DType::F32, "avx512", "#[cfg(target_arch = \"x86_64\")]\n    ");
        golden("attention_avx512.rs", &got);
    }

    #[test]
    fn golden_attention_f16_avx2() {
        let sizes = StaticSizes { d_model: 64, heads: 2, head_dim: 32, mlp_hidden: 128, latents: 8, queries: 16 };
        let got = emit(&sizes, DType::F16, "avx2", "#[cfg(target_arch = \"x86_64\")]\n    ");
        golden("attention_f16_avx2.rs", &got);
    }

    #[test]
    fn wide_heads_fall_back_to_the_dynamic_depth() {
        let sizes = StaticSizes { d_model: 1024, heads: 2, head_dim: 512, mlp_hidden: 128, latents: 8, queries: 16 };
        let got = emit(&sizes, DType::F32, "scalar", "");
        assert!(got.contains("kernel: micro::scalar::kernel,") && got.contains("kernel_h: micro::scalar::kernel_h,"), "{got}");
    }
}
