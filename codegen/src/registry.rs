//! Emitter: the file `runtime/build.rs` writes: every compiled spec's module and the
//! registry the engine looks its static sizes up in.

use sam_spec::{Spec, StaticSizes};

use crate::{module, module_name, render, template, DType};

pub fn emit(specs: &[Spec], dtype: DType) -> String {
    let mut modules = String::new();
    let mut entries = String::new();
    for spec in specs {
        modules.push('\n');
        modules.push_str(&module::emit(spec, dtype));
        let s = StaticSizes::of(spec);
        entries.push_str(&format!(
            "    crate::engine::Compiled {{\n        name: {m}::NAME,\n        dtype: \"{dt}\",\n        sizes: sam_spec::StaticSizes {{ d_model: {}, heads: {}, head_dim: {}, mlp_hidden: {}, latents: {}, queries: {} }},\n        kernels: {m}::kernels,\n    }},\n",
            s.d_model, s.heads, s.head_dim, s.mlp_hidden, s.latents, s.queries,
            m = module_name(spec, dtype),
            dt = dtype.as_str(),
        ));
    }
    render(template("registry.rs.tmpl"), &[("modules", modules), ("entries", entries.trim_end().to_string())])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden;

    #[test]
    fn golden_registry_for_a_small_spec() {
        let spec = Spec::from_toml_str(include_str!("../tests/golden/small.toml")).unwrap();
        golden("registry_small_f32.rs", &emit(&[spec], DType::F32));
    }
}
