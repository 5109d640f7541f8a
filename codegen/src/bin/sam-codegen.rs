//! Dump the generated source of a spec: `sam-codegen --spec FILE --dtype f32|f16 --out DIR`.

use std::process::ExitCode;

fn run() -> Result<String, String> {
    let mut args = std::env::args().skip(1);
    let (mut spec, mut dtype, mut out) = (None, "f32".to_string(), None);
    while let Some(a) = args.next() {
        let mut val = || args.next().ok_or_else(|| format!("{a} needs a value"));
        match a.as_str() {
            "--spec" => spec = Some(val()?),
            "--dtype" => dtype = val()?,
            "--out" => out = Some(val()?),
            _ => return Err(format!("unknown argument `{a}` (usage: sam-codegen --spec FILE [--dtype f32|f16] --out DIR)")),
        }
    }
    let spec_path = spec.ok_or("--spec FILE is required")?;
    let out = out.ok_or("--out DIR is required")?;
    let spec = sam_spec::Spec::load(&spec_path).map_err(|e| format!("{spec_path}: {e}"))?;
    let dtype = sam_codegen::DType::parse(&dtype)?;
    std::fs::create_dir_all(&out).map_err(|e| format!("{out}: {e}"))?;
    let path = std::path::Path::new(&out).join(format!("{}.rs", sam_codegen::module_name(&spec, dtype)));
    std::fs::write(&path, sam_codegen::generate(&[spec], &[dtype])).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(path.display().to_string())
}

fn main() -> ExitCode {
    match run() {
        Ok(p) => {
            println!("wrote {p}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
