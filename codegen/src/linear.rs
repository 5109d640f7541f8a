//! Emitter: the GEMM of a spec's linear layers (projections, structured halves, MLP), per
//! ISA, with their depths fixed at compile time.

use sam_spec::StaticSizes;

use crate::{fixed_depth, render, template};

/// The depths the spec's linear layers read: D (projections, a visual half reading both
/// halves, the MLP's first layer), D/2 (a half reading one half), the MLP width F and F/2
/// (its second layer), smallest first, without repeats.
pub fn depths(sizes: &StaticSizes) -> Vec<usize> {
    let mut d = vec![sizes.d_model, sizes.d_model / 2, sizes.mlp_hidden, sizes.mlp_hidden / 2];
    d.retain(|&k| k > 0);
    d.sort_unstable();
    d.dedup();
    d
}

pub fn name(isa: &str) -> String {
    format!("linear_gemm__{isa}")
}

pub fn emit(sizes: &StaticSizes, isa: &str, cfg: &str) -> String {
    let depths = depths(sizes);
    let mut arms = String::new();
    for &k in &depths {
        let Some(fixed) = fixed_depth(k) else { continue };
        arms.push_str(&format!(
            "            {k} => Gemm {{ kernel: micro::{isa}::kernel_k::<{fixed}>, kernel_h: micro::{isa}::kernel_hk::<{fixed}>, ..g }},\n"
        ));
    }
    let list = depths.iter().map(|k| k.to_string()).collect::<Vec<_>>().join(", ");
    render(template("linear.rs.tmpl"), &[("depths", list), ("isa", isa.to_string()), ("cfg", cfg.to_string()), ("arms", arms.trim_end().to_string())])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden;

    #[test]
    fn golden_linear_avx512() {
        let sizes = StaticSizes { d_model: 64, heads: 2, head_dim: 32, mlp_hidden: 128, latents: 8, queries: 16 };
        golden("linear_avx512.rs", &emit(&sizes, "avx512", "#[cfg(target_arch = \"x86_64\")]\n    "));
    }

    #[test]
    fn depths_past_one_k_block_run_whole_blocks_or_stay_dynamic() {
        // sam: D = 256, F = 1024: 128 and 256 fixed, 512 and 1024 in blocks of 256; past
        // one block and not a multiple of it (300, 600): the dynamic depth.
        let sam = StaticSizes { d_model: 256, heads: 8, head_dim: 32, mlp_hidden: 1024, latents: 128, queries: 1024 };
        let got = emit(&sam, "scalar", "");
        for (k, fixed) in [(128, 128), (256, 256), (512, 256), (1024, 256)] {
            assert!(got.contains(&format!("{k} => Gemm {{ kernel: micro::scalar::kernel_k::<{fixed}>")), "{got}");
        }
        let odd = StaticSizes { mlp_hidden: 600, ..sam };
        let got = emit(&odd, "scalar", "");
        assert!(!got.contains("600 =>") && !got.contains("300 =>") && got.contains("256 =>"), "{got}");
    }
}
