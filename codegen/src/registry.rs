//! Emitter: the file `runtime/build.rs` writes: every compiled spec's module and the
//! registry the engine looks its static sizes up in.

use sam_spec::{Spec, StaticSizes};

use crate::{module, module_name, render, template, DType};

/// The generated file: a module per spec and variant, and one registry per variant
/// (empty for a variant not generated).
pub fn emit(specs: &[Spec], dtypes: &[DType]) -> String {
    let mut modules = String::new();
    let mut entries = [String::new(), String::new()];
    for &dtype in dtypes {
        for spec in specs {
            modules.push('\n');
            modules.push_str(&module::emit(spec, dtype));
            let s = StaticSizes::of(spec);
            entries[dtype as usize].push_str(&format!(
                "    crate::engine::Compiled {{\n        name: {m}::NAME,\n        sizes: sam_spec::StaticSizes {{ d_model: {}, heads: {}, head_dim: {}, mlp_hidden: {}, latents: {}, queries: {} }},\n        kernels: {m}::kernels,\n    }},\n",
                s.d_model, s.heads, s.head_dim, s.mlp_hidden, s.latents, s.queries,
                m = module_name(spec, dtype),
            ));
        }
    }
    let [f32s, f16s] = entries;
    render(
        template("registry.rs.tmpl"),
        &[("modules", modules), ("entries_f32", f32s.trim_end().to_string()), ("entries_f16", f16s.trim_end().to_string())],
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden;

    #[test]
    fn golden_registry_for_a_small_spec() {
        let spec = Spec::from_toml_str(include_str!("../tests/golden/small.toml")).unwrap();
        golden("registry_small.rs", &emit(&[spec], &[DType::F32, DType::F16]));
    }
}
