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
    std::fs::create_dir_all(&preds).unwrap();
    for p in datasets::hpatches(&root).unwrap() {
        let img = load_image(&p.source).unwrap();
        let mut csv = String::from("x_source,y_source,x_target,y_target\n");
        for y in (0..img.height()).step_by(13) {
            for x in (0..img.width()).step_by(11) {
                let t = geometry::apply(&p.h, [x as f64, y as f64]).unwrap();
                csv.push_str(&format!("{x},{y},{},{}\n", t[0], t[1]));
            }
        }
        std::fs::write(preds.join(format!("{}.csv", p.name)), csv).unwrap();
    }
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
