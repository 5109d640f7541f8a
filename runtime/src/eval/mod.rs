//! The evaluator: the paper's measurements for our matcher or for any other (external
//! predictions), on the same queries. Protocol constants follow LoFTR's (see
//! `shared/docs/eval-protocol.md`); our choices are marked.
//!
//! Homography (HPatches layout): images at the evaluation resolution (shorter side 480,
//! sides floored to multiples of 8, LoFTR), queries on the stride-8 grid `(8c, 8r)` of the
//! source, ground truth `H' = S₂⁻¹ H S₁`, a query has ground truth when `H'·q` lands in
//! the target. MA(η) per pair, averaged over pairs; MA_text over queries on textured
//! pixels (Middlebury test, width 3, threshold 4, on the grey source at the evaluation
//! resolution). Homography from the mutual matches (all matches for external
//! predictions) by RANSAC at 3 px, refitted on the inliers by DLT and 10 Levenberg-Marquardt
//! steps (OpenCV's `findHomography`); mean corner error; AUC@3/5/10.

pub mod datasets;
pub use crate::geometry;
pub mod metrics;

use std::collections::BTreeMap;
use std::path::Path;

use image::DynamicImage;

use crate::pipeline::{load_image, MatchError, PointMatcher};
use datasets::DatasetError;
use geometry::{find_homography, Homography, RansacOptions};
use metrics::{auc, ma, textured_mask, MA_ETAS};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Match(#[from] MatchError),
    #[error(transparent)]
    Image(#[from] crate::pipeline::ImageError),
}

/// Evaluation settings.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub stride: usize,
    /// Shorter side of the evaluation resolution.
    pub short_side: usize,
    pub textureless_width: usize,
    pub textureless_threshold: f64,
    pub ransac: RansacOptions,
    /// RANSAC runs per pair, seeds `ransac.seed`, `ransac.seed + 1`, ...: with a few pairs
    /// the AUCs swing with the seed more than between close matchers (a corner error of
    /// 0.45-1.37 px on graf over five seeds, the same matches), so the AUCs are the mean
    /// over the runs. The matches are computed once.
    pub ransac_runs: u64,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions { stride: 8, short_side: 480, textureless_width: 3, textureless_threshold: 4.0, ransac: RansacOptions::default(), ransac_runs: 1 }
    }
}

/// Who predicts the correspondences.
pub enum Predictor<'a> {
    /// A matcher of either variant (`Matcher<f32>`, `Matcher<f16>`).
    Ours(&'a mut dyn PointMatcher),
    /// `<pair>.csv` files in a folder (see [`datasets::read_predictions`]).
    External(&'a Path),
}

#[derive(Debug, Clone, PartialEq)]
pub struct PairResult {
    pub name: String,
    pub queries: usize,
    pub with_truth: usize,
    pub textured: usize,
    pub ma: BTreeMap<String, f64>,
    pub ma_text: BTreeMap<String, f64>,
    /// The pair's geometric error: mean corner error at the evaluation resolution
    /// (homography, px) or max(rotation, translation) error (pose, degrees); infinite on
    /// failure, NaN where the study has none.
    pub error: f64,
    /// [`error`](Self::error) under each RANSAC run of [`EvalOptions::ransac_runs`] (the
    /// first is `error`).
    pub errors: Vec<f64>,
    pub matches_used: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub pairs: usize,
    pub ma: BTreeMap<String, f64>,
    pub ma_text: BTreeMap<String, f64>,
    /// The mean over the RANSAC runs of each run's AUC.
    pub auc: BTreeMap<String, f64>,
    /// Each RANSAC run's AUCs.
    pub auc_runs: Vec<BTreeMap<String, f64>>,
    pub per_pair: Vec<PairResult>,
}

fn key(v: f64) -> String {
    format!("{v}")
}

/// Evaluation size of an image: shorter side to `short`, sides floored to multiples of 8.
fn eval_size(w: u32, h: u32, short: usize) -> (usize, usize) {
    let s = short as f64 / w.min(h) as f64;
    let f = |v: u32| (((v as f64 * s).round_ties_even() as usize) / 8 * 8).max(8);
    (f(w), f(h))
}

fn mean_over_pairs(per: &[PairResult], get: impl Fn(&PairResult) -> Option<f64>) -> f64 {
    let v: Vec<f64> = per.iter().filter_map(get).collect();
    if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 }
}

pub const HOMOGRAPHY_AUC: [f64; 3] = [3.0, 5.0, 10.0];

/// The homography study on an HPatches-layout folder.
pub fn homography(root: &Path, mut predictor: Predictor, o: &EvalOptions, mut progress: impl FnMut(usize, usize)) -> Result<Report, EvalError> {
    let pairs = datasets::hpatches(root)?;
    let mut per = Vec::with_capacity(pairs.len());
    for (i, p) in pairs.iter().enumerate() {
        progress(i, pairs.len());
        let src = load_image(&p.source)?;
        let tgt = load_image(&p.target)?;
        per.push(homography_pair(&p.name, &src, &tgt, &p.h, &mut predictor, o)?);
    }
    progress(pairs.len(), pairs.len());
    Ok(summarise(per, &HOMOGRAPHY_AUC))
}

/// Ground truth of a source point (original pixels) in the target (original pixels).
type Truth<'a> = &'a dyn Fn([f64; 2]) -> Option<[f64; 2]>;

/// Points in pixels.
type Points = Vec<[f64; 2]>;

/// Queries: the stride grid of the evaluation-resolution source, or given points.
enum Queries<'a> {
    Grid,
    Points(&'a [[f64; 2]]),
}

fn homography_pair(name: &str, src: &DynamicImage, tgt: &DynamicImage, h: &Homography, predictor: &mut Predictor, o: &EvalOptions) -> Result<PairResult, EvalError> {
    let truth = |p: [f64; 2]| geometry::apply(h, p);
    Ok(evaluate_pair(name, src, tgt, &truth, Queries::Grid, true, predictor, o)?.0)
}

/// One pair: predictions for the queries, errors at the evaluation resolution against the
/// ground truth (inside the target only), MA, MA_text and, with `homography`, the corner
/// error of the estimated homography.
#[allow(clippy::too_many_arguments)]
fn evaluate_pair(name: &str, src: &DynamicImage, tgt: &DynamicImage, truth: Truth, queries: Queries, homography: bool, predictor: &mut Predictor, o: &EvalOptions) -> Result<(PairResult, Points, Points), EvalError> {
    let (w1, h1) = eval_size(src.width(), src.height(), o.short_side);
    let (w2, h2) = eval_size(tgt.width(), tgt.height(), o.short_side);
    let s1 = (src.width() as f64 / w1 as f64, src.height() as f64 / h1 as f64);
    let s2 = (tgt.width() as f64 / w2 as f64, tgt.height() as f64 / h2 as f64);
    let to_eval1 = |p: [f64; 2]| [p[0] / s1.0, p[1] / s1.1];
    let to_eval2 = |p: [f64; 2]| [p[0] / s2.0, p[1] / s2.1];
    // Queries (original source pixels), predictions (original target pixels), and which
    // matches the homography uses.
    let (qs, preds, keep): (Vec<[f64; 2]>, Vec<[f64; 2]>, Vec<bool>) = match predictor {
        Predictor::Ours(m) => {
            let q: Vec<[f32; 2]> = match queries {
                Queries::Grid => {
                    let mut q = Vec::new();
                    for r in (0..h1).step_by(o.stride) {
                        for c in (0..w1).step_by(o.stride) {
                            q.push([(c as f64 * s1.0) as f32, (r as f64 * s1.1) as f32]);
                        }
                    }
                    q
                }
                Queries::Points(p) => p.iter().map(|p| [p[0] as f32, p[1] as f32]).collect(),
            };
            let res = m.match_points(src, tgt, &q)?;
            let f = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
            (
                res.matches.iter().map(|x| f(x.source)).collect(),
                res.matches.iter().map(|x| f(x.target)).collect(),
                res.matches.iter().map(|x| x.mutual != Some(false)).collect(),
            )
        }
        Predictor::External(dir) => {
            let rows = datasets::read_predictions(&dir.join(format!("{name}.csv")))?;
            (rows.iter().map(|r| r.0).collect(), rows.iter().map(|r| r.1).collect(), vec![true; rows.len()])
        }
    };
    let grey = src.resize_exact(w1 as u32, h1 as u32, image::imageops::FilterType::Triangle).to_luma8();
    let mask = textured_mask(grey.as_raw(), w1, h1, o.textureless_width, o.textureless_threshold);
    let mut errors = Vec::with_capacity(qs.len());
    let mut errors_text = Vec::new();
    let (mut src_pts, mut dst_pts) = (Vec::new(), Vec::new());
    let (mut src_orig, mut dst_orig) = (Vec::new(), Vec::new());
    for ((q, p), &k) in qs.iter().zip(&preds).zip(&keep) {
        let (qe, pe) = (to_eval1(*q), to_eval2(*p));
        let gt = truth(*q).map(to_eval2).filter(|g| g[0] >= 0.0 && g[1] >= 0.0 && g[0] <= w2 as f64 - 1.0 && g[1] <= h2 as f64 - 1.0);
        let e = gt.map(|g| geometry::dist(g, pe));
        errors.push(e);
        let (qx, qy) = ((qe[0].round().max(0.0) as usize).min(w1 - 1), (qe[1].round().max(0.0) as usize).min(h1 - 1));
        if mask[qy * w1 + qx] {
            errors_text.push(e);
        }
        if k {
            src_pts.push(qe);
            dst_pts.push(pe);
            src_orig.push(*q);
            dst_orig.push(*p);
        }
    }
    let corners: Vec<f64> = if homography {
        // Ground truth at the evaluation resolution: H' = S2⁻¹ H S1, through `truth`.
        let hs = |p: [f64; 2]| truth([p[0] * s1.0, p[1] * s1.1]).map(to_eval2);
        seeds(o)
            .map(|seed| {
                let est = find_homography(&src_pts, &dst_pts, &RansacOptions { seed, ..o.ransac }).map(|(h, _)| h);
                geometry::corner_error_fn(est.as_ref(), &hs, w1, h1)
            })
            .collect()
    } else {
        vec![f64::NAN]
    };
    let mut r = PairResult {
        name: name.to_string(),
        queries: qs.len(),
        with_truth: errors.iter().flatten().count(),
        textured: errors_text.iter().flatten().count(),
        ma: BTreeMap::new(),
        ma_text: BTreeMap::new(),
        error: corners[0],
        errors: corners,
        matches_used: src_pts.len(),
    };
    for eta in MA_ETAS {
        if let Some(v) = ma(&errors, eta) {
            r.ma.insert(key(eta), v);
        }
        if let Some(v) = ma(&errors_text, eta) {
            r.ma_text.insert(key(eta), v);
        }
    }
    Ok((r, src_orig, dst_orig))
}

/// The seeds of [`EvalOptions::ransac_runs`] (at least one run).
fn seeds(o: &EvalOptions) -> impl Iterator<Item = u64> {
    let first = o.ransac.seed;
    (0..o.ransac_runs.max(1)).map(move |i| first.wrapping_add(i))
}

fn summarise(per: Vec<PairResult>, auc_thresholds: &[f64]) -> Report {
    let mut r = Report { pairs: per.len(), ma: BTreeMap::new(), ma_text: BTreeMap::new(), auc: BTreeMap::new(), auc_runs: vec![], per_pair: vec![] };
    for eta in MA_ETAS {
        r.ma.insert(key(eta), mean_over_pairs(&per, |x| x.ma.get(&key(eta)).copied()));
        r.ma_text.insert(key(eta), mean_over_pairs(&per, |x| x.ma_text.get(&key(eta)).copied()));
    }
    // Every pair has one error per run (at least one).
    let runs = per.iter().map(|x| x.errors.len()).min().unwrap_or(1);
    for run in 0..runs {
        let errs: Vec<f64> = per.iter().map(|x| x.errors[run]).collect();
        r.auc_runs.push(auc_thresholds.iter().map(|&t| (key(t), auc(&errs, t))).collect());
    }
    for &t in auc_thresholds {
        r.auc.insert(key(t), r.auc_runs.iter().map(|a| a[&key(t)]).sum::<f64>() / runs as f64);
    }
    r.per_pair = per;
    r
}

/// Middlebury stereo: ground truth `(x − d, y)`; MA and MA_text on the stride grid.
pub fn stereo(root: &Path, mut predictor: Predictor, o: &EvalOptions, mut progress: impl FnMut(usize, usize)) -> Result<Report, EvalError> {
    let pairs = datasets::middlebury(root)?;
    let mut per = Vec::new();
    for (i, p) in pairs.iter().enumerate() {
        progress(i, pairs.len());
        let (src, tgt) = (load_image(&p.left)?, load_image(&p.right)?);
        let d = &p.disparity;
        // The disparity map may be at another resolution than the images (scaled with it).
        let (fx, fy) = (d.width as f64 / src.width() as f64, d.height as f64 / src.height() as f64);
        let truth = |q: [f64; 2]| {
            let (x, y) = ((q[0] * fx).round() as usize, (q[1] * fy).round() as usize);
            d.at(x.min(d.width - 1), y.min(d.height - 1)).map(|v| [q[0] - v as f64 / fx, q[1]])
        };
        per.push(evaluate_pair(&p.name, &src, &tgt, &truth, Queries::Grid, false, &mut predictor, o)?.0);
    }
    progress(pairs.len(), pairs.len());
    Ok(summarise(per, &[]))
}

/// WxBS: the hand-labelled source points are the queries, their partners the ground truth.
pub fn sparse(root: &Path, mut predictor: Predictor, o: &EvalOptions, mut progress: impl FnMut(usize, usize)) -> Result<Report, EvalError> {
    let pairs = datasets::wxbs(root)?;
    let mut per = Vec::new();
    for (i, p) in pairs.iter().enumerate() {
        progress(i, pairs.len());
        let (src, tgt) = (load_image(&p.source)?, load_image(&p.target)?);
        let corrs = &p.corrs;
        // Ground truth of a point: the labelled partner of the labelled point within 0.5 px.
        let truth = |q: [f64; 2]| corrs.iter().find(|c| geometry::dist(c.0, q) <= 0.5).map(|c| c.1);
        let pts: Vec<[f64; 2]> = corrs.iter().map(|c| c.0).collect();
        let inside: Vec<[f64; 2]> = pts.into_iter().filter(|q| q[0] >= 0.0 && q[1] >= 0.0 && q[0] < src.width() as f64 && q[1] < src.height() as f64).collect();
        per.push(evaluate_pair(&p.name, &src, &tgt, &truth, Queries::Points(&inside), false, &mut predictor, o)?.0);
    }
    progress(pairs.len(), pairs.len());
    Ok(summarise(per, &[]))
}

pub const POSE_AUC: [f64; 3] = [5.0, 10.0, 20.0];

/// Relative pose (SuperGlue pairs file, LoFTR protocol): MA against the depth warp with
/// LoFTR's 0.2 relative depth check (when both depth maps exist), the essential matrix by
/// RANSAC at 0.5 px on the mutual matches, the pose error max(R, t), AUC@5/10/20°.
pub fn pose(root: &Path, mut predictor: Predictor, o: &EvalOptions, mut progress: impl FnMut(usize, usize)) -> Result<Report, EvalError> {
    let pairs = datasets::superglue_pairs(root)?;
    let mut per = Vec::new();
    for (i, p) in pairs.iter().enumerate() {
        progress(i, pairs.len());
        let (src, tgt) = (load_image(&p.source)?, load_image(&p.target)?);
        let depths = match (&p.depth0, &p.depth1) {
            (Some(a), Some(b)) => Some((datasets::read_depth(a)?, datasets::read_depth(b)?)),
            _ => None,
        };
        let gt = geometry::Pose { r: p.r, t: p.t };
        let truth = |q: [f64; 2]| -> Option<[f64; 2]> {
            let (d0, d1) = depths.as_ref()?;
            let z0 = d0.at((q[0].round() as usize).min(d0.width - 1), (q[1].round() as usize).min(d0.height - 1))? as f64;
            let n = geometry::normalise(&p.k0, q);
            let x = [n[0] * z0, n[1] * z0, z0];
            let r = &p.r;
            let x1 = [
                r[0] * x[0] + r[1] * x[1] + r[2] * x[2] + p.t[0],
                r[3] * x[0] + r[4] * x[1] + r[5] * x[2] + p.t[1],
                r[6] * x[0] + r[7] * x[1] + r[8] * x[2] + p.t[2],
            ];
            if x1[2] <= 0.0 {
                return None;
            }
            let k = &p.k1;
            let u = [k[0] * x1[0] / x1[2] + k[1] * x1[1] / x1[2] + k[2], k[4] * x1[1] / x1[2] + k[5]];
            if u[0] < 0.0 || u[1] < 0.0 || u[0] > d1.width as f64 - 1.0 || u[1] > d1.height as f64 - 1.0 {
                return None;
            }
            let z1 = d1.at(u[0].round() as usize, u[1].round() as usize)? as f64;
            ((z1 - x1[2]).abs() / z1 < 0.2).then_some(u)
        };
        let (mut r, x0, x1) = evaluate_pair(&p.name, &src, &tgt, &truth, Queries::Grid, false, &mut predictor, o)?;
        r.errors = seeds(o)
            .map(|seed| match geometry::estimate_pose(&x0, &x1, &p.k0, &p.k1, 0.5, seed) {
                Some((est, _)) => {
                    let (er, et) = geometry::pose_error(&gt, &est);
                    er.max(et)
                }
                None => f64::INFINITY,
            })
            .collect();
        r.error = r.errors[0];
        per.push(r);
    }
    progress(pairs.len(), pairs.len());
    Ok(summarise(per, &POSE_AUC))
}

impl Report {
    /// A table like the paper's.
    pub fn table(&self, title: &str) -> String {
        let mut s = format!("{title}: {} pairs\n", self.pairs);
        let etas: Vec<String> = MA_ETAS.iter().map(|&e| key(e)).collect();
        s.push_str(&format!("{:<10}{}\n", "eta (px)", etas.iter().map(|e| format!("{e:>8}")).collect::<String>()));
        s.push_str(&format!("{:<10}{}\n", "MA", etas.iter().map(|e| format!("{:>8.3}", self.ma[e])).collect::<String>()));
        s.push_str(&format!("{:<10}{}\n", "MA_text", etas.iter().map(|e| format!("{:>8.3}", self.ma_text[e])).collect::<String>()));
        let aucs: Vec<String> = self.auc.keys().cloned().collect();
        let mut aucs_sorted = aucs.clone();
        aucs_sorted.sort_by(|a, b| a.parse::<f64>().unwrap_or(0.0).total_cmp(&b.parse::<f64>().unwrap_or(0.0)));
        if self.auc.is_empty() {
            return s;
        }
        s.push_str(&format!(
            "AUC       {}{}\n",
            aucs_sorted.iter().map(|t| format!("@{t}: {:.3}  ", self.auc[t])).collect::<String>(),
            if self.auc_runs.len() > 1 { format!("(mean of {} RANSAC runs)", self.auc_runs.len()) } else { String::new() }
        ));
        if self.auc_runs.len() > 1 {
            for t in &aucs_sorted {
                let v: Vec<String> = self.auc_runs.iter().map(|a| format!("{:.3}", a[t])).collect();
                s.push_str(&format!("  AUC@{t} by run: {}\n", v.join(" ")));
            }
        }
        s
    }

    pub fn to_json(&self) -> serde_json::Value {
        // Infinite corner errors (failures) become null.
        let num = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
        serde_json::json!({
            "pairs": self.pairs,
            "ma": self.ma,
            "ma_text": self.ma_text,
            "auc": self.auc,
            "auc_runs": self.auc_runs,
            "per_pair": self.per_pair.iter().map(|p| serde_json::json!({
                "name": p.name,
                "queries": p.queries,
                "with_truth": p.with_truth,
                "textured": p.textured,
                "ma": p.ma,
                "ma_text": p.ma_text,
                "error": num(p.error),
                "errors": p.errors.iter().map(|&e| num(e)).collect::<Vec<_>>(),
                "matches_used": p.matches_used,
            })).collect::<Vec<_>>(),
        })
    }
}
