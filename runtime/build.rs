//! Runs sam-codegen over the compiled specs into `OUT_DIR/compiled.rs`: the shipped ones
//! chosen by cargo features, plus `SAM_SPEC` (paths separated by `:`).

use std::path::{Path, PathBuf};

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap()).join("..");
    let mut paths: Vec<PathBuf> = Vec::new();
    for (feature, file) in [("CARGO_FEATURE_SPEC_SAM", "sam.toml"), ("CARGO_FEATURE_SPEC_SAM_TINY", "sam-tiny.toml")] {
        if std::env::var_os(feature).is_some() {
            paths.push(root.join("model-spec/specs").join(file));
        }
    }
    println!("cargo:rerun-if-env-changed=SAM_SPEC");
    if let Ok(extra) = std::env::var("SAM_SPEC") {
        paths.extend(extra.split(':').filter(|s| !s.is_empty()).map(PathBuf::from));
    }
    for (name, _) in sam_codegen::TEMPLATES {
        println!("cargo:rerun-if-changed={}", root.join("codegen/templates").join(name).display());
    }
    let mut specs: Vec<sam_spec::Spec> = Vec::new();
    for p in &paths {
        println!("cargo:rerun-if-changed={}", p.display());
        let spec = sam_spec::Spec::load(p).unwrap_or_else(|e| panic!("SAM spec {}: {e}", p.display()));
        // One compiled module per distinct set of static sizes and name.
        if !specs.iter().any(|s| s.name == spec.name) {
            specs.push(spec);
        }
    }
    // Variants by cargo feature: f32 (default) and f16.
    let mut dtypes = Vec::new();
    if std::env::var_os("CARGO_FEATURE_F32").is_some() {
        dtypes.push(sam_codegen::DType::F32);
    }
    if std::env::var_os("CARGO_FEATURE_F16").is_some() {
        dtypes.push(sam_codegen::DType::F16);
    }
    let mut code = sam_codegen::generate(&specs, &dtypes);
    // The default model: trained weights shipped in models/ (issue 6), if present.
    let model = root.join("models/sam-tiny.safetensors");
    println!("cargo:rerun-if-changed={}", model.display());
    code.push_str(&if model.exists() {
        format!(
            "\n/// The shipped default model.\npub const DEFAULT_MODEL: Option<(&str, &[u8])> = Some((\"sam-tiny\", include_bytes!({:?})));\n",
            model.canonicalize().unwrap().display().to_string()
        )
    } else {
        "\n/// No default model in this build (models/sam-tiny.safetensors is absent).\npub const DEFAULT_MODEL: Option<(&str, &[u8])> = None;\n".to_string()
    });
    let out = Path::new(&std::env::var("OUT_DIR").unwrap()).join("compiled.rs");
    std::fs::write(&out, code).unwrap();
}
