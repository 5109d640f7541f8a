//! The evaluator: loaders on the bundled pairs, malformed files, and perfect external
//! predictions scoring MA = 1 at every η and AUC = 1.

mod common;

use std::path::Path;

use sam_runtime::eval::{self, datasets, geometry, EvalOptions, Predictor};
use sam_runtime::pipeline::load_image;

fn copy_pairs(dst: &Path) {
    for seq in ["graf", "boat"] {
        let from = common::data_dir().join("homography").join(seq);
        std::fs::create_dir_all(dst.join(seq)).unwrap();
        for f in ["1.png", "2.png", "H_1_2"] {
            std::fs::copy(from.join(f), dst.join(seq).join(f)).unwrap();
        }
    }
}

#[test]
fn hpatches_loader_reads_the_bundled_pairs() {
    let pairs = datasets::hpatches(&common::data_dir().join("homography")).unwrap();
    let names: Vec<&str> = pairs.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["boat", "graf"]);
    assert!((pairs[1].h[8] - 1.0).abs() < 0.5);
}

#[test]
fn malformed_files_are_named() {
    let dir = std::env::temp_dir().join(format!("sam-eval-bad-{}", std::process::id()));
    copy_pairs(&dir);
    std::fs::write(dir.join("graf/H_1_2"), "1 0 0\n0 1 0\n0 0").unwrap();
    let e = datasets::hpatches(&dir).unwrap_err().to_string();
    assert!(e.contains("graf/H_1_2") && e.contains("9 numbers"), "{e}");
    std::fs::write(dir.join("graf/H_1_2"), "1 0 0 0 1 0 0 0 x").unwrap();
    assert!(datasets::hpatches(&dir).unwrap_err().to_string().contains("`x`"));
    std::fs::remove_file(dir.join("graf/H_1_2")).unwrap();
    std::fs::remove_file(dir.join("boat/2.png")).unwrap();
    let e = datasets::hpatches(&dir).unwrap_err().to_string();
    assert!(e.contains("boat") && e.contains("no image 2"), "{e}");
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert!(datasets::hpatches(&empty).unwrap_err().to_string().contains("no pairs"));
    let bad = dir.join("bad.csv");
    std::fs::write(&bad, "a,b,c,d\n1,2,3,4\n").unwrap();
    assert!(datasets::read_predictions(&bad).unwrap_err().to_string().contains("header"));
    std::fs::write(&bad, "x_source,y_source,x_target,y_target\n1,2,3\n").unwrap();
    assert!(datasets::read_predictions(&bad).unwrap_err().to_string().contains("line 2"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn perfect_external_predictions_score_one() {
    let dir = std::env::temp_dir().join(format!("sam-eval-perfect-{}", std::process::id()));
    let root = dir.join("pairs");
    copy_pairs(&root);
    let preds = dir.join("preds");
    write_predictions(&root, &preds, (11, 13), |_, t| t);
    let r = eval::homography(&root, Predictor::External(&preds), &EvalOptions::default(), |_, _| {}).unwrap();
    assert_eq!(r.pairs, 2);
    for (eta, v) in &r.ma {
        assert!((v - 1.0).abs() < 1e-12, "MA@{eta} = {v}");
        assert!((r.ma_text[eta] - 1.0).abs() < 1e-12, "MA_text@{eta}");
    }
    for (t, v) in &r.auc {
        assert!(*v > 0.999, "AUC@{t} = {v}");
    }
    for p in &r.per_pair {
        assert!(p.textured > 0 && p.textured < p.with_truth, "{}: {} textured of {}", p.name, p.textured, p.with_truth);
    }
    let j = r.to_json();
    assert_eq!(j["pairs"], 2);
    assert!(j["ma"]["5"].as_f64().unwrap() > 0.999 && j["auc"]["10"].as_f64().is_some());
    // Predictions off by 4 px: MA@3 = 0, MA@5 = 1.
    for p in datasets::hpatches(&root).unwrap() {
        let path = preds.join(format!("{}.csv", p.name));
        let rows = datasets::read_predictions(&path).unwrap();
        let mut csv = String::from("x_source,y_source,x_target,y_target\n");
        let (_, h2) = (load_image(&p.source).unwrap(), load_image(&p.target).unwrap());
        // 4 px at the evaluation resolution is 4·(original/eval) original pixels.
        let s = h2.width().min(h2.height()) as f64 / 480.0;
        for (a, b) in rows {
            csv.push_str(&format!("{},{},{},{}\n", a[0], a[1], b[0] + 4.0 * s, b[1]));
        }
        std::fs::write(&path, csv).unwrap();
    }
    let r = eval::homography(&root, Predictor::External(&preds), &EvalOptions::default(), |_, _| {}).unwrap();
    assert!(r.ma["3"] < 0.05 && r.ma["5"] > 0.95, "{:?}", r.ma);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn middlebury_loader_and_perfect_stereo_predictions() {
    let root = common::data_dir().join("stereo");
    let pairs = datasets::middlebury(&root).unwrap();
    assert_eq!(pairs.len(), 1);
    let d = &pairs[0].disparity;
    assert_eq!((d.width, d.height), (741, 500));
    let known = d.data.iter().filter(|v| v.is_finite()).count();
    assert!(known > d.data.len() / 2 && known < d.data.len(), "{known} known disparities");
    // Perfect predictions from the disparity itself score MA = 1.
    let dir = std::env::temp_dir().join(format!("sam-eval-stereo-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut csv = String::from("x_source,y_source,x_target,y_target\n");
    for y in (0..500).step_by(9) {
        for x in (0..741).step_by(7) {
            if let Some(v) = d.at(x, y) {
                csv.push_str(&format!("{x},{y},{},{y}\n", x as f64 - v as f64));
            }
        }
    }
    std::fs::write(dir.join("motorcycle.csv"), csv).unwrap();
    let r = eval::stereo(&root, Predictor::External(&dir), &EvalOptions::default(), |_, _| {}).unwrap();
    assert!(r.ma.values().all(|&v| (v - 1.0).abs() < 1e-12), "{:?}", r.ma);
    assert!(r.auc.is_empty());
    // Malformed PFM files are named.
    let bad = dir.join("bad.pfm");
    std::fs::write(&bad, b"PF\n2 2\n-1.0\n").unwrap();
    assert!(datasets::read_pfm(&bad).unwrap_err().to_string().contains("bad.pfm"));
    std::fs::write(&bad, b"Pf\n4 4\n-1.0\n\0\0\0\0").unwrap();
    assert!(datasets::read_pfm(&bad).unwrap_err().to_string().contains("needed"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn wxbs_loader_and_perfect_sparse_predictions() {
    // A WxBS-layout scene made from the graf pair and its homography.
    let dir = std::env::temp_dir().join(format!("sam-eval-sparse-{}", std::process::id()));
    let scene = dir.join("data/graf");
    std::fs::create_dir_all(&scene).unwrap();
    let g = common::data_dir().join("homography/graf");
    std::fs::copy(g.join("1.png"), scene.join("01.png")).unwrap();
    std::fs::copy(g.join("2.png"), scene.join("02.png")).unwrap();
    let h = datasets::read_homography(&g.join("H_1_2")).unwrap();
    let mut corrs = String::new();
    let mut preds = String::from("x_source,y_source,x_target,y_target\n");
    for i in 0..40 {
        let p = [50.0 + 17.3 * i as f64, 80.0 + 11.1 * i as f64];
        let t = geometry::apply(&h, p).unwrap();
        corrs.push_str(&format!("{} {} {} {}\n", p[0], p[1], t[0], t[1]));
        preds.push_str(&format!("{},{},{},{}\n", p[0], p[1], t[0], t[1]));
    }
    std::fs::write(scene.join("corrs.txt"), &corrs).unwrap();
    let pdir = dir.join("preds");
    std::fs::create_dir_all(&pdir).unwrap();
    std::fs::write(pdir.join("graf.csv"), preds).unwrap();
    let root = dir.join("data");
    assert_eq!(datasets::wxbs(&root).unwrap()[0].corrs.len(), 40);
    let r = eval::sparse(&root, Predictor::External(&pdir), &EvalOptions::default(), |_, _| {}).unwrap();
    assert!(r.ma.values().all(|&v| (v - 1.0).abs() < 1e-12), "{:?}", r.ma);
    std::fs::write(scene.join("corrs.txt"), "1 2 3\n").unwrap();
    assert!(datasets::wxbs(&root).unwrap_err().to_string().contains("corrs.txt"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn pose_loader_and_perfect_pose_predictions() {
    use candle_core::{Device, Tensor};
    let dir = std::env::temp_dir().join(format!("sam-eval-pose-{}", std::process::id()));
    let root = dir.join("set");
    std::fs::create_dir_all(root.join("images")).unwrap();
    std::fs::create_dir_all(root.join("depth")).unwrap();
    let (w, h) = (256usize, 192usize);
    for (n, f) in [("a", "homography/graf/1.png"), ("b", "homography/graf/2.png")] {
        let img = load_image(common::data_dir().join(f)).unwrap().resize_exact(w as u32, h as u32, image::imageops::FilterType::Triangle);
        img.save(root.join("images").join(format!("{n}.png"))).unwrap();
    }
    // A wavy (non-planar) scene in view 0; view 1 moved 0.3 along x keeps each point's
    // depth (4.2..5.8), so a constant 5.0 passes the 0.2 relative check everywhere.
    let d0: Vec<f32> = (0..w * h).map(|i| 5.0 + 0.5 * ((i % w) as f32 / 20.0).sin() + 0.3 * ((i / w) as f32 / 15.0).cos()).collect();
    let d1 = vec![5.0f32; w * h];
    for (n, d) in [("a", d0.clone()), ("b", d1)] {
        let t = Tensor::from_vec(d, (h, w), &Device::Cpu).unwrap();
        Tensor::write_npz(&[("depth", &t)], root.join("depth").join(format!("{n}.npz"))).unwrap();
    }
    let (f, cx, cy) = (200.0, 128.0, 96.0);
    let k = format!("{f} 0 {cx} 0 {f} {cy} 0 0 1");
    std::fs::write(root.join("pairs.txt"), format!("a.png b.png 0 0 {k} {k} 1 0 0 0.3 0 1 0 0 0 0 1 0 0 0 0 1\n")).unwrap();
    let pairs = datasets::superglue_pairs(&root).unwrap();
    assert_eq!(pairs[0].t, [0.3, 0.0, 0.0]);
    // Perfect predictions: back-project with the depth, move, project.
    let mut csv = String::from("x_source,y_source,x_target,y_target\n");
    for v in (0..h).step_by(6) {
        for u in (0..w).step_by(6) {
            let z = d0[v * w + u] as f64;
            let (x, y) = ((u as f64 - cx) / f * z, (v as f64 - cy) / f * z);
            let (u1, v1) = (f * (x + 0.3) / z + cx, f * y / z + cy);
            csv.push_str(&format!("{u},{v},{u1},{v1}\n"));
        }
    }
    let preds = dir.join("preds");
    std::fs::create_dir_all(&preds).unwrap();
    std::fs::write(preds.join(format!("{}.csv", pairs[0].name)), csv).unwrap();
    let r = eval::pose(&root, Predictor::External(&preds), &EvalOptions::default(), |_, _| {}).unwrap();
    assert!(r.per_pair[0].with_truth > 100);
    assert!(r.ma.values().all(|&v| (v - 1.0).abs() < 1e-9), "{:?}", r.ma);
    assert!(r.per_pair[0].error < 0.5, "pose error {}", r.per_pair[0].error);
    assert!(r.auc["5"] > 0.9, "{:?}", r.auc);
    // Malformed pairs files are named with their line.
    std::fs::write(root.join("pairs.txt"), "a.png b.png 0 0 1 2 3\n").unwrap();
    let e = datasets::superglue_pairs(&root).unwrap_err().to_string();
    assert!(e.contains("pairs.txt") && e.contains("38 tokens"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn ransac_runs_are_each_seed_run_alone_and_the_aucs_their_mean() {
    let dir = std::env::temp_dir().join(format!("sam-eval-runs-{}", std::process::id()));
    let root = dir.join("pairs");
    copy_pairs(&root);
    let preds = dir.join("preds");
    // Matches with a few pixels of deterministic noise and a third of them wrong, so that
    // the RANSAC seed moves the fitted homography.
    write_predictions(&root, &preds, (19, 17), |i, t| {
        let n = [((i * 37) % 7) as f64 - 3.0, ((i * 53) % 5) as f64 - 2.0];
        if i % 3 == 0 { [t[0] + 40.0 + n[1] * 9.0, t[1] - 25.0 + n[0] * 7.0] } else { [t[0] + n[0], t[1] + n[1]] }
    });
    let with = |seed, runs| {
        let mut o = EvalOptions { ransac_runs: runs, ..Default::default() };
        o.ransac.seed = seed;
        eval::homography(&root, Predictor::External(&preds), &o, |_, _| {}).unwrap()
    };
    let all = with(5, 3);
    assert_eq!(all.auc_runs.len(), 3);
    for run in 0..3 {
        let one = with(5 + run as u64, 1);
        assert_eq!(one.auc_runs.len(), 1);
        assert_eq!(all.auc_runs[run], one.auc, "run {run}");
        for (a, b) in all.per_pair.iter().zip(&one.per_pair) {
            assert_eq!(a.errors.len(), 3);
            assert_eq!(a.errors[run].to_bits(), b.error.to_bits(), "{} run {run}", a.name);
            assert_eq!(a.ma, b.ma);
        }
    }
    for (t, v) in &all.auc {
        let mean = all.auc_runs.iter().map(|a| a[t]).sum::<f64>() / 3.0;
        assert!((v - mean).abs() < 1e-15, "AUC@{t} {v} against {mean}");
    }
    assert_eq!(all.per_pair[0].error.to_bits(), all.per_pair[0].errors[0].to_bits());
    let j = all.to_json();
    assert_eq!(j["auc_runs"].as_array().unwrap().len(), 3);
    assert_eq!(j["per_pair"][0]["errors"].as_array().unwrap().len(), 3);
    eprintln!("corner errors by run: {:?}", all.per_pair.iter().map(|p| p.errors.clone()).collect::<Vec<_>>());
    std::fs::remove_dir_all(&dir).ok();
}

/// One `<pair>.csv` per pair of `root` in `preds`: the source grid at `step` (x, y) and
/// each point's true correspondent moved by `moved(index, truth)` (index from 1).
fn write_predictions(root: &std::path::Path, preds: &std::path::Path, step: (u32, u32), moved: impl Fn(u64, [f64; 2]) -> [f64; 2]) {
    std::fs::create_dir_all(preds).unwrap();
    for p in datasets::hpatches(root).unwrap() {
        let img = load_image(&p.source).unwrap();
        let mut csv = String::from("x_source,y_source,x_target,y_target\n");
        let mut i = 0u64;
        for y in (0..img.height()).step_by(step.1 as usize) {
            for x in (0..img.width()).step_by(step.0 as usize) {
                i += 1;
                let t = moved(i, geometry::apply(&p.h, [x as f64, y as f64]).unwrap());
                csv.push_str(&format!("{x},{y},{},{}\n", t[0], t[1]));
            }
        }
        std::fs::write(preds.join(format!("{}.csv", p.name)), csv).unwrap();
    }
}
