//! Emitter: the GEMM of a spec's convolutions (backbone, refinement CNN and FPN), per ISA,
//! with the depths of their 1×1 and Winograd GEMMs (`cin`) fixed at compile time.
//!
//! Not the direct convolutions' depths (a kernel row `k·cin` read in place, a gathered window
//! `k·k·cin`): fixing those made them slower (criterion, alternating builds: sam's 7×7 stem
//! 25.0 → 29.6-32.6 ms, its 3×3 stride-2 64 → 64 25.7-26.5 → 28.2-28.3 ms; the unrolled
//! partial tiles); the Winograd GEMMs run level with the dynamic depth (sam-tiny 32 → 32 at
//! 120×160: 0.92-1.01 ms either way, sam 128 → 128: within the noise), as the full tile's
//! K loop is the same assembly for any depth.

use sam_spec::Spec;

use crate::{fixed_depth, render, template};

/// The input widths of the spec's convolutions, smallest first, without repeats.
pub fn depths(spec: &Spec) -> Vec<usize> {
    let mut d = Vec::new();
    for t in spec.schema() {
        // Convolution weights are the schema's 4-D tensors: [cout, cin, k, k].
        if let [_, cin, _, _] = t.shape[..] {
            d.push(cin);
        }
    }
    d.sort_unstable();
    d.dedup();
    d
}

pub fn name(isa: &str) -> String {
    format!("conv_gemm__{isa}")
}

pub fn emit(spec: &Spec, isa: &str, cfg: &str) -> String {
    let depths = depths(spec);
    let mut arms = String::new();
    for &k in &depths {
        let Some(fixed) = fixed_depth(k) else { continue };
        arms.push_str(&format!(
            "            {k} => Gemm {{\n                kernel: micro::{isa}::kernel_k::<{fixed}>,\n                kernel_h: micro::{isa}::kernel_hk::<{fixed}>,\n                kernel_g: micro::{isa}::kernel_gk::<{fixed}>,\n                kernel_gh: micro::{isa}::kernel_ghk::<{fixed}>,\n                ..g\n            }},\n"
        ));
    }
    let list = depths.iter().map(|k| k.to_string()).collect::<Vec<_>>().join(", ");
    render(template("conv.rs.tmpl"), &[("depths", list), ("isa", isa.to_string()), ("cfg", cfg.to_string()), ("arms", arms.trim_end().to_string())])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden;

    #[test]
    fn golden_conv_avx512() {
        let spec = Spec::from_toml_str(include_str!("../tests/golden/small.toml")).unwrap();
        golden("conv_avx512.rs", &emit(&spec, "avx512", "#[cfg(target_arch = \"x86_64\")]\n    "));
    }

    #[test]
    fn sam_tiny_depths_are_its_convolutions_input_widths() {
        // sam-tiny: a grey stem (1 channel), blocks on 16, 32 and 64 channels, an FPN on
        // their outputs.
        let spec = Spec::shipped("sam-tiny").unwrap();
        let d = depths(&spec);
        for k in [1, 16, 32, 64] {
            assert!(d.contains(&k), "depth {k} missing from {d:?}");
        }
        assert!(!d.contains(&(3 * 16)) && !d.contains(&(9 * 16)), "{d:?}");
        let got = emit(&spec, "scalar", "");
        assert!(got.contains("64 => Gemm {\n                kernel: micro::scalar::kernel_k::<64>"), "{got}");
    }
}
