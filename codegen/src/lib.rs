//! `sam-codegen`: compiles a validated SAM spec into Rust source specialised to its static
//! sizes: constants, kernels whose loops have compile-time trip counts (named by op,
//! dtype, width and ISA: `attn_online_f32_d32__avx512`), and a kernel table per ISA that
//! the engine selects once when it is built. The engine loops over layers; nothing here
//! emits a monolithic forward.
//!
//! One emitter per node kind (`attention`, `conv`, `linear`, `module`, `registry`), each rendering a template
//! from `templates/` and each with a golden test.
//!
//! The LayerNorm and GELU stay the engine's elementwise kernels (`runtime/src/kernels/
//! elementwise.rs`), fused into the attention block's tail per block of rows: a LayerNorm with
//! its width fixed at compile time (D/2 = 64 for sam-tiny) measured slower than the dynamic
//! one, 42-43 against 30-32 ns per row in three alternating rounds (AVX2, AMD EPYC Zen 3,
//! session 13; the emitter was not kept).
//!
//! ```text
//! cargo run -p sam-codegen -- --spec model-spec/specs/sam.toml --dtype f32 --out /tmp/gen
//! ```

pub mod attention;
pub mod conv;
pub mod linear;
pub mod module;
pub mod registry;

use sam_spec::Spec;

/// Element type of a generated variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F32 = 0,
    F16 = 1,
}

impl DType {
    pub fn parse(s: &str) -> Result<DType, String> {
        match s {
            "f32" => Ok(DType::F32),
            "f16" => Ok(DType::F16),
            other => Err(format!("unknown dtype `{other}` (this generator emits: f32, f16)")),
        }
    }
    pub fn as_str(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
        }
    }
    /// The runtime's storage type.
    pub fn rust_type(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
        }
    }
}

/// The ISAs kernels are emitted for, with the `cfg` that guards them.
pub const ISAS: [(&str, &str); 3] = [
    ("scalar", ""),
    ("avx2", "#[cfg(target_arch = \"x86_64\")]\n    "),
    ("avx512", "#[cfg(target_arch = \"x86_64\")]\n    "),
];

/// The templates, by file name (build scripts print `rerun-if-changed` for each).
pub const TEMPLATES: [(&str, &str); 5] = [
    ("module.rs.tmpl", include_str!("../templates/module.rs.tmpl")),
    ("attention.rs.tmpl", include_str!("../templates/attention.rs.tmpl")),
    ("linear.rs.tmpl", include_str!("../templates/linear.rs.tmpl")),
    ("conv.rs.tmpl", include_str!("../templates/conv.rs.tmpl")),
    ("registry.rs.tmpl", include_str!("../templates/registry.rs.tmpl")),
];

pub fn template(name: &str) -> &'static str {
    TEMPLATES.iter().find(|(n, _)| *n == name).map(|(_, t)| *t).expect("known template")
}

/// The depth a GEMM of depth `k` is compiled for: `k` itself within one K block, the K block
/// for a multiple of it (whole blocks), otherwise none (the dynamic depth).
pub fn fixed_depth(k: usize) -> Option<usize> {
    if k <= attention::MAX_FIXED_DEPTH {
        Some(k)
    } else if k.is_multiple_of(attention::MAX_FIXED_DEPTH) {
        Some(attention::MAX_FIXED_DEPTH)
    } else {
        None
    }
}

/// Substitute `{{key}}` placeholders; every placeholder must be given.
pub fn render(template: &str, vars: &[(&str, String)]) -> String {
    let mut out = template.to_string();
    for (k, v) in vars {
        out = out.replace(&format!("{{{{{k}}}}}"), v);
    }
    assert!(!out.contains("{{"), "unfilled placeholder in template:\n{out}");
    out
}

/// The Rust module name of a spec variant: `sam-tiny`, f32 → `sam_tiny_f32`.
pub fn module_name(spec: &Spec, dtype: DType) -> String {
    format!("{}_{}", spec.name.replace('-', "_"), dtype.as_str())
}

/// The whole generated file for these specs and variants.
pub fn generate(specs: &[Spec], dtypes: &[DType]) -> String {
    registry::emit(specs, dtypes)
}

/// Compare generated text with a reviewed golden file in `codegen/tests/golden/`;
/// `SAM_UPDATE_GOLDEN=1` rewrites it instead (review the diff before committing).
#[cfg(test)]
pub(crate) fn golden(name: &str, got: &str) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(name);
    if std::env::var_os("SAM_UPDATE_GOLDEN").is_some() {
        std::fs::write(&path, got).unwrap();
        return;
    }
    let want = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(got == want, "generated code differs from {}; rerun with SAM_UPDATE_GOLDEN=1 and review the diff\n{got}", path.display());
}
