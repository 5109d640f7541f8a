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

fn data_dir() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data")
}

#[test]
fn cli_match_writes_json_csv_and_a_figure() {
    let spec = sam_spec::Spec::from_toml_str(&include_str!("../../model-spec/specs/sam-tiny.toml").replace("longer_side = 320", "longer_side = 256")).unwrap();
    let dir = std::env::temp_dir().join(format!("sam-cli-match-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let wpath = dir.join("w.safetensors");
    sam_runtime::weights::init(&spec, 3).save("sam-tiny", &wpath).unwrap();
    let spath = dir.join("spec.toml");
    std::fs::write(&spath, include_str!("../../model-spec/specs/sam-tiny.toml").replace("longer_side = 320", "longer_side = 256")).unwrap();
    let (a, b) = (data_dir().join("homography/graf/1.png"), data_dir().join("homography/graf/2.png"));
    let run = |extra: &[&str]| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_sam"));
        c.arg("match").arg(&a).arg(&b).arg("--weights").arg(&wpath).arg("--spec").arg(&spath).args(extra);
        c.output().unwrap()
    };
    let json = dir.join("m.json");
    let out = run(&["--out", json.to_str().unwrap(), "--mnn", "--viz", dir.join("m.png").to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let list = v.as_array().unwrap();
    assert_eq!(list.len(), 32 * 25);
    for key in ["source", "target", "coarse", "score", "mutual"] {
        assert!(list[0].get(key).is_some(), "JSON lacks {key}");
    }
    assert!(image::open(dir.join("m.png")).is_ok());
    let csv = dir.join("m.CSV"); // the extension in any case
    let q = dir.join("q.txt");
    std::fs::write(&q, "x,y\n10,20\n100.5,200\n").unwrap();
    let out = run(&["--queries", q.to_str().unwrap(), "--out", csv.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().next(), Some("x_source,y_source,x_target,y_target,score"));
    assert_eq!(text.lines().count(), 3);
    // --shuffle-seed: the same queries in the same order, batched otherwise (queries attend
    // to each other, so some scores move); without it, seed 0.
    let read = |extra: &[&str], name: &str| {
        let p = dir.join(name);
        let out = run(&[&["--out", p.to_str().unwrap()], extra].concat());
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(&p).unwrap()).unwrap()
    };
    let (s0, s7, plain) = (read(&["--shuffle-seed", "0"], "s0.json"), read(&["--shuffle-seed", "7"], "s7.json"), read(&[], "plain.json"));
    assert_eq!(s0, plain);
    let (l0, l7) = (s0.as_array().unwrap(), s7.as_array().unwrap());
    assert!(l0.len() == l7.len() && l0.iter().zip(l7).all(|(a, b)| a["source"] == b["source"]));
    assert!(l0.iter().zip(l7).any(|(a, b)| a["score"] != b["score"]), "the seed changed no batch");
    // Errors: one line, non-zero exit, naming the problem.
    std::fs::write(&q, "x,y\n10,20\n5000,5\n").unwrap();
    let out = run(&["--queries", q.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.trim().lines().count() == 1 && err.contains("outside"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_sam")).args(["match", "/no/such.png", a.to_str().unwrap(), "--weights"]).arg(&wpath).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("/no/such.png"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cli_maps_draws_the_diagnostic_figure() {
    let spec = sam_spec::Spec::from_toml_str(&include_str!("../../model-spec/specs/sam-tiny.toml").replace("longer_side = 320", "longer_side = 192")).unwrap();
    let dir = std::env::temp_dir().join(format!("sam-cli-maps-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let wpath = dir.join("w.safetensors");
    sam_runtime::weights::init(&spec, 4).save("sam-tiny", &wpath).unwrap();
    let spath = dir.join("spec.toml");
    std::fs::write(&spath, include_str!("../../model-spec/specs/sam-tiny.toml").replace("longer_side = 320", "longer_side = 192")).unwrap();
    let (a, b) = (data_dir().join("homography/boat/1.png"), data_dir().join("homography/boat/2.png"));
    let png = dir.join("maps.png");
    let run = |q: &str| {
        Command::new(env!("CARGO_BIN_EXE_sam"))
            .arg("maps").arg(&a).arg(&b).args(["--query", q, "--out"]).arg(&png).arg("--weights").arg(&wpath).arg("--spec").arg(&spath)
            .output().unwrap()
    };
    let out = run("400,300");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let img = image::open(&png).unwrap();
    assert!(img.width() > 1000 && img.height() > 400);
    let out = run("4000,300");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("outside"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cli_match_runs_each_built_variant_and_refuses_others() {
    let d = data_dir().join("homography/boat");
    let (s, t) = (d.join("1.png"), d.join("2.png"));
    let (s, t) = (s.to_str().unwrap(), t.to_str().unwrap());
    let mut outs = Vec::new();
    for v in sam_runtime::variants() {
        let (ok, stdout, stderr) = sam(&["match", s, t, "--grid", "32", "--variant", v]);
        assert!(ok, "{v}: {stderr}");
        let list: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        outs.push((v, list.as_array().unwrap().len()));
    }
    // With bf16 products too (the CPU's bf16 GEMM or its oracle), and the summary says so.
    let out = std::env::temp_dir().join(format!("sam-cli-bf16-{}.json", std::process::id()));
    for v in sam_runtime::variants() {
        let (ok, stdout, stderr) = sam(&["match", s, t, "--grid", "32", "--variant", v, "--bf16-products", "--out", out.to_str().unwrap()]);
        assert!(ok && stdout.contains("bf16 products gemm_bf16_f32acc__"), "{v}: {stdout} {stderr}");
        let list: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        outs.push((v, list.as_array().unwrap().len()));
    }
    std::fs::remove_file(&out).ok();
    // Every variant matches every query.
    assert!(outs.windows(2).all(|w| w[0].1 == w[1].1), "{outs:?}");
    let (ok, _, stderr) = sam(&["match", s, t, "--variant", "f8"]);
    assert!(!ok && stderr.trim_end().lines().count() == 1 && stderr.contains("f8"), "{stderr}");
}

#[test]
fn cli_spec_without_weights_applies_to_the_compiled_in_model() {
    let d = data_dir().join("homography/boat");
    let (s, t) = (d.join("1.png"), d.join("2.png"));
    let (s, t) = (s.to_str().unwrap(), t.to_str().unwrap());
    let dir = std::env::temp_dir().join(format!("sam-cli-spec-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = include_str!("../../model-spec/specs/sam-tiny.toml").replace("longer_side = 320", "longer_side = 256");
    let spath = dir.join("spec.toml");
    std::fs::write(&spath, &text).unwrap();
    let count = |extra: &[&str]| {
        let (ok, stdout, stderr) = sam(&[&["match", s, t, "--grid", "16"], extra].concat());
        assert!(ok, "{stderr}");
        serde_json::from_str::<serde_json::Value>(&stdout).unwrap().as_array().unwrap().len()
    };
    // The grid is laid on the network-resolution source, so its size follows the spec's rule.
    let img = image::open(s).unwrap();
    let grid = |spec: &sam_spec::Spec| {
        let z = spec.input_size(img.width() as usize, img.height() as usize).unwrap();
        z.width.div_ceil(16) * z.height.div_ceil(16)
    };
    let (shipped, small) = (sam_spec::Spec::shipped("sam-tiny").unwrap(), sam_spec::Spec::from_toml_str(&text).unwrap());
    assert_eq!(count(&[]), grid(&shipped));
    assert_eq!(count(&["--spec", spath.to_str().unwrap()]), grid(&small));
    assert_ne!(grid(&small), grid(&shipped));
    // A spec the compiled-in weights do not fit: one line, non-zero.
    let (ok, _, stderr) = sam(&["match", s, t, "--spec", "sam"]);
    assert!(!ok && stderr.trim_end().lines().count() == 1 && stderr.contains("compiled-in"), "{stderr}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cli_checks_every_output_path_before_the_work() {
    let g = data_dir().join("homography/graf/1.png");
    let g = g.to_str().unwrap();
    // The source does not exist either: the output's error comes first, so it was checked
    // before anything was read or matched.
    let cases: [(&[&str], &str); 7] = [
        (&["match", "/no/such.png", g, "--out", "/no/dir/m.json"], "folder /no/dir does not exist"),
        (&["match", "/no/such.png", g, "--out", "/tmp/m.txt"], "written as .json or .csv"),
        (&["match", "/no/such.png", g, "--viz", "/tmp/m.bmpx"], "not an image format"),
        (&["match", "/no/such.png", g, "--out", "/tmp"], "is a folder"),
        (&["maps", "/no/such.png", g, "--query", "1,1", "--out", "/no/dir/m.png"], "folder /no/dir does not exist"),
        (&["eval", "homography", "/no/such/root", "--json", "/no/dir/r.json"], "folder /no/dir does not exist"),
        (&["bench", "--spec", "/no/such.toml", "--json", "/no/dir/b.json"], "folder /no/dir does not exist"),
    ];
    for (args, want) in cases {
        let (ok, _, stderr) = sam(args);
        assert!(!ok && stderr.trim_end().lines().count() == 1 && stderr.contains(want), "{args:?}: {stderr}");
    }
}

#[test]
fn cli_rejects_a_tolerance_that_is_not_a_positive_number() {
    let g = data_dir().join("homography/graf/1.png");
    let g = g.to_str().unwrap();
    for bad in ["--retry-px=0", "--retry-px=-1", "--retry-px=nan", "--retry-px=inf"] {
        let (ok, _, stderr) = sam(&["match", g, g, "--mnn", "--retry", "2", bad]);
        assert!(!ok && stderr.trim_end().lines().count() == 1 && stderr.contains("--retry-px must be a positive number"), "{bad}: {stderr}");
    }
}

#[test]
fn cli_eval_runs_each_built_variant_and_refuses_others() {
    let root = data_dir().join("homography");
    let root = root.to_str().unwrap();
    let fast = ["--stride", "32", "--no-prewarp", "--retry", "0"];
    let json = std::env::temp_dir().join(format!("sam-cli-eval-{}.json", std::process::id()));
    for v in sam_runtime::variants() {
        let mut args = vec!["eval", "homography", root, "--variant", v, "--json", json.to_str().unwrap()];
        args.extend(fast);
        let (ok, stdout, stderr) = sam(&args);
        assert!(ok && stdout.contains("MA_text"), "{v}: {stdout} {stderr}");
        let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        // graf and boat, each pair's grid matched.
        let pp = r["per_pair"].as_array().unwrap();
        assert!(pp.len() == 2 && pp.iter().all(|p| p["queries"].as_u64().unwrap() > 0 && p["ma"]["5"].as_f64().is_some()), "{v}: {r}");
    }
    std::fs::remove_file(&json).ok();
    let (ok, _, stderr) = sam(&["eval", "homography", root, "--variant", "f8"]);
    assert!(!ok && stderr.trim_end().lines().count() == 1 && stderr.contains("f8"), "{stderr}");
}
