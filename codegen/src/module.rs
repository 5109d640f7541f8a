//! Emitter: one spec variant's module: constants, the program it runs, its kernels per
//! ISA and the kernel table.

use sam_spec::{Spec, StaticSizes};

use crate::{attention, conv, linear, module_name, render, template, DType, ISAS};

/// The program comment: the steps the engine runs per batch, with their sizes.
fn program(spec: &Spec) -> String {
    let l = &spec.latent;
    let mut steps = Vec::new();
    if l.input_cross_attention {
        steps.push(format!("input cross-attention: {} latents + {} queries read the target tokens", l.latents, l.queries));
    }
    if l.self_layers > 0 {
        steps.push(format!("{} self-attention layers over the {} latent vectors", l.self_layers, l.latents + l.queries));
    }
    if l.output_cross_attention {
        steps.push("output cross-attention: the target tokens read the latents (no MLP, no residual)".to_string());
    }
    steps.push(format!("correlation fused with the row argmax: {} queries x target tokens", l.queries));
    if spec.refinement.enabled {
        let r = &spec.refinement;
        steps.push(format!("refinement: {0}x{0} window on {1}-channel FPN features", r.window, r.fpn_channels));
    }
    steps.iter().enumerate().map(|(i, s)| format!("///   {}. {s}\n", i + 1)).collect()
}

pub fn emit(spec: &Spec, dtype: DType) -> String {
    let sizes = StaticSizes::of(spec);
    let mut kernels = String::new();
    let mut arms = String::new();
    for (isa, cfg) in ISAS {
        kernels.push_str(&attention::emit(&sizes, dtype, isa, cfg));
        kernels.push_str(&linear::emit(&sizes, isa, cfg));
        kernels.push_str(&conv::emit(spec, isa, cfg));
        let variant = match isa {
            "scalar" => "Scalar",
            "avx2" => "Avx2",
            _ => "Avx512",
        };
        let arm_cfg = if cfg.is_empty() { String::new() } else { "#[cfg(target_arch = \"x86_64\")]\n            ".to_string() };
        let e = dtype.rust_type();
        arms.push_str(&format!(
            "            {arm_cfg}Isa::{variant} => SpecKernels {{\n                attention_name: \"{name}\",\n                attn_in: {name}::<f32, {e}, f32>,\n                attn_self: {name}::<f32, f32, f32>,\n                attn_out: {name}::<{e}, f32, {e}>,\n                linear_gemm: {lin},\n                conv_gemm: {conv},\n            }},\n",
            name = attention::name(&sizes, dtype, isa),
            lin = linear::name(isa),
            conv = conv::name(isa)
        ));
    }
    render(
        template("module.rs.tmpl"),
        &[
            ("name", spec.name.clone()),
            ("dtype", dtype.as_str().to_string()),
            ("elem", dtype.rust_type().to_string()),
            ("module", module_name(spec, dtype)),
            ("d_model", sizes.d_model.to_string()),
            ("half", (sizes.d_model / 2).to_string()),
            ("heads", sizes.heads.to_string()),
            ("head_dim", sizes.head_dim.to_string()),
            ("mlp_hidden", sizes.mlp_hidden.to_string()),
            ("latents", sizes.latents.to_string()),
            ("queries", sizes.queries.to_string()),
            ("program", program(spec)),
            ("kernels", kernels),
            ("arms", arms.trim_end().to_string()),
        ],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden;

    #[test]
    fn golden_module_for_a_small_spec() {
        let spec = Spec::from_toml_str(include_str!("../tests/golden/small.toml")).unwrap();
        golden("small_f32.rs", &emit(&spec, DType::F32));
    }

    #[test]
    fn golden_module_f16() {
        let spec = Spec::from_toml_str(include_str!("../tests/golden/small.toml")).unwrap();
        golden("small_f16.rs", &emit(&spec, DType::F16));
    }
}
