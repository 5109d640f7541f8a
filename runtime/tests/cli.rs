//! The `sam` binary: `spec check` succeeds on shipped specs and fails with one line naming
//! the field on a broken one.

use std::process::Command;

fn sam(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_sam")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

#[test]
fn spec_check_prints_a_summary() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../model-spec/specs/sam.toml");
    let (ok, stdout, _) = sam(&["spec", "check", path]);
    assert!(ok);
    let params = sam_spec::Spec::shipped("sam").unwrap().parameter_count();
    assert!(stdout.lines().any(|l| l == format!("parameters: {params}")), "{stdout}");
    assert!(stdout.contains("D = 256"), "{stdout}");
    let (ok, stdout, _) = sam(&["spec", "check", "sam-tiny"]);
    assert!(ok && stdout.contains("parameters: "));
}

#[test]
fn spec_check_rejects_a_broken_spec_in_one_line() {
    let dir = std::env::temp_dir().join(format!("sam-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    let text = include_str!("../../model-spec/specs/sam.toml").replace("heads = 8 ", "heads = 7 ");
    std::fs::write(&bad, text).unwrap();
    let (ok, _, stderr) = sam(&["spec", "check", bad.to_str().unwrap()]);
    assert!(!ok);
    assert_eq!(stderr.trim_end().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("latent.heads"), "{stderr}");
    let (ok, _, stderr) = sam(&["spec", "check", "/nonexistent/spec.toml"]);
    assert!(!ok && stderr.contains("/nonexistent/spec.toml"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}
