//! Robust homography estimation (kornia-3d's RANSAC and Hartley-normalised DLT) and the
//! HPatches corner error.

use kornia_3d::pose::homography_dlt;
use kornia_3d::ransac::estimators::HomographyEstimator;
use kornia_3d::ransac::{run_with_rng, ConsensusKind, Match2d2d, RansacConfig, ThresholdConsensus, UniformSampler};
use kornia_algebra::{Mat3F64, Vec2F64};
use rand::SeedableRng;

/// Row-major 3×3, `x' ~ H x`.
pub type Homography = [f64; 9];

pub fn apply(h: &Homography, p: [f64; 2]) -> Option<[f64; 2]> {
    let w = h[6] * p[0] + h[7] * p[1] + h[8];
    if w.abs() < 1e-12 || !w.is_finite() {
        return None;
    }
    Some([(h[0] * p[0] + h[1] * p[1] + h[2]) / w, (h[3] * p[0] + h[4] * p[1] + h[5]) / w])
}

fn to_rows(m: &Mat3F64) -> Homography {
    // kornia's matrices are column-major.
    let c = m.to_cols_array();
    [c[0], c[3], c[6], c[1], c[4], c[7], c[2], c[5], c[8]]
}

/// RANSAC settings: OpenCV `findHomography(RANSAC)` defaults with the LoFTR threshold.
#[derive(Debug, Clone, Copy)]
pub struct RansacOptions {
    /// Reprojection threshold, pixels.
    pub threshold: f64,
    pub confidence: f64,
    pub max_iters: u32,
    pub seed: u64,
    /// Levenberg–Marquardt iterations on the inliers' reprojection error after the DLT
    /// refit, as OpenCV's `findHomography` runs (10); 0 keeps the DLT's algebraic fit.
    pub lm_iters: u32,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions { threshold: 3.0, confidence: 0.995, max_iters: 2000, seed: 0, lm_iters: 10 }
    }
}

/// A homography from matches (source → target) by RANSAC, refitted by DLT on the inliers
/// and then, as OpenCV does, by [`RansacOptions::lm_iters`] Levenberg–Marquardt steps
/// on their reprojection error (the DLT's algebraic error weighs points by their depth
/// under a strong perspective).
/// Returns the homography and the inlier mask, or `None` with fewer than 4 matches or no
/// consensus.
pub fn find_homography(src: &[[f64; 2]], dst: &[[f64; 2]], o: &RansacOptions) -> Option<(Homography, Vec<bool>)> {
    if src.len() < 4 || src.len() != dst.len() {
        return None;
    }
    let samples: Vec<Match2d2d> =
        src.iter().zip(dst).map(|(a, b)| Match2d2d::new(Vec2F64::new(a[0], a[1]), Vec2F64::new(b[0], b[1]))).collect();
    let cfg = RansacConfig {
        max_iters: o.max_iters,
        confidence: o.confidence,
        // The estimator's residual is the squared reprojection error.
        inlier_threshold: o.threshold * o.threshold,
        lo_every: 0,
        parallel: false,
        consensus: ConsensusKind::Threshold,
        sprt: None,
    };
    let consensus = ThresholdConsensus { threshold: cfg.inlier_threshold };
    let mut sampler = UniformSampler::new(rand::rngs::StdRng::seed_from_u64(o.seed));
    let mut rng = rand::rngs::StdRng::seed_from_u64(o.seed ^ 1);
    let res = run_with_rng(&HomographyEstimator, &consensus, &mut sampler, &samples, &cfg, &mut rng);
    let model = res.model?;
    let (x1, x2): (Vec<Vec2F64>, Vec<Vec2F64>) =
        samples.iter().zip(&res.inliers).filter(|(_, &i)| i).map(|(s, _)| (s.x1, s.x2)).unzip();
    let h = if x1.len() >= 4 { homography_dlt(&x1, &x2).map(|m| to_rows(&m)).unwrap_or(to_rows(&model)) } else { to_rows(&model) };
    let h = if x1.len() > 4 && o.lm_iters > 0 {
        let (s, t): (Vec<[f64; 2]>, Vec<[f64; 2]>) = x1.iter().zip(&x2).map(|(a, b)| ([a.x, a.y], [b.x, b.y])).unzip();
        refine_homography(&h, &s, &t, o.lm_iters)
    } else {
        h
    };
    let inliers = src.iter().zip(dst).map(|(a, b)| apply(&h, *a).is_some_and(|p| dist(p, *b) < o.threshold)).collect();
    Some((h, inliers))
}

/// Residuals `h(src) - dst` (x, y per match) and, with `jac`, their Jacobian in the
/// first eight entries of `h` (`h[8]` = 1).
fn transfer(h: &[f64; 8], src: &[[f64; 2]], dst: &[[f64; 2]], r: &mut Vec<f64>, mut jac: Option<&mut Vec<[f64; 8]>>) {
    r.clear();
    if let Some(j) = jac.as_deref_mut() {
        j.clear();
    }
    for (m, d) in src.iter().zip(dst) {
        let w = h[6] * m[0] + h[7] * m[1] + 1.0;
        let w = if w.abs() > f64::EPSILON { 1.0 / w } else { 0.0 };
        let (x, y) = ((h[0] * m[0] + h[1] * m[1] + h[2]) * w, (h[3] * m[0] + h[4] * m[1] + h[5]) * w);
        r.extend([x - d[0], y - d[1]]);
        if let Some(j) = jac.as_deref_mut() {
            let (a, b) = (m[0] * w, m[1] * w);
            j.push([a, b, w, 0.0, 0.0, 0.0, -a * x, -b * x]);
            j.push([0.0, 0.0, 0.0, a, b, w, -a * y, -b * y]);
        }
    }
}

/// `JᵀJ` and `Jᵀr`.
fn normal_equations(jac: &[[f64; 8]], r: &[f64]) -> ([[f64; 8]; 8], [f64; 8]) {
    let (mut a, mut v) = ([[0.0; 8]; 8], [0.0; 8]);
    for (row, &e) in jac.iter().zip(r) {
        for i in 0..8 {
            v[i] += row[i] * e;
            for k in i..8 {
                a[i][k] += row[i] * row[k];
            }
        }
    }
    for i in 0..8 {
        for k in 0..i {
            a[i][k] = a[k][i];
        }
    }
    (a, v)
}

/// `a x = b` by Gaussian elimination with partial pivoting; `None` where `a` is singular.
fn solve8(mut a: [[f64; 8]; 8], mut b: [f64; 8]) -> Option<[f64; 8]> {
    let scale = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    for c in 0..8 {
        let p = (c..8).max_by(|&i, &k| a[i][c].abs().total_cmp(&a[k][c].abs()))?;
        if !(a[p][c].abs() > scale * 1e-300) || !a[p][c].is_finite() {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        for i in c + 1..8 {
            let f = a[i][c] / a[c][c];
            for k in c..8 {
                a[i][k] -= f * a[c][k];
            }
            b[i] -= f * b[c];
        }
    }
    let mut x = [0.0; 8];
    for c in (0..8).rev() {
        let s: f64 = (c + 1..8).map(|k| a[c][k] * x[k]).sum();
        x[c] = (b[c] - s) / a[c][c];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// `h` refined by Levenberg–Marquardt on the matches' squared reprojection error, with the
/// step control of OpenCV's `LMSolver` (after M. Balda's LMSolve: the damping scaled by
/// the first `JᵀJ`'s diagonal, halved when the gain ratio is above 3/4, raised when below
/// 1/4, a step kept only where it lowers the error), for at most `iters` iterations.
pub fn refine_homography(h: &Homography, src: &[[f64; 2]], dst: &[[f64; 2]], iters: u32) -> Homography {
    if h[8].abs() < 1e-12 || !h.iter().all(|v| v.is_finite()) {
        return *h;
    }
    let mut x = [0.0; 8];
    for (x, v) in x.iter_mut().zip(h) {
        *x = v / h[8];
    }
    let (mut r, mut rd, mut jac) = (Vec::new(), Vec::new(), Vec::new());
    transfer(&x, src, dst, &mut r, Some(&mut jac));
    let mut cost = r.iter().map(|e| e * e).sum::<f64>();
    let (mut a, mut v) = normal_equations(&jac, &r);
    let diag: [f64; 8] = std::array::from_fn(|i| a[i][i]);
    let (mut lambda, mut lc) = (1.0f64, 0.75f64);
    for _ in 0..iters {
        let mut ap = a;
        for i in 0..8 {
            ap[i][i] += lambda * diag[i];
        }
        let Some(d) = solve8(ap, v) else { break };
        let xd: [f64; 8] = std::array::from_fn(|i| x[i] - d[i]);
        transfer(&xd, src, dst, &mut rd, None);
        let cost_d = rd.iter().map(|e| e * e).sum::<f64>();
        // Predicted decrease d·(2v - A d).
        let ds: f64 = (0..8).map(|i| d[i] * (2.0 * v[i] - (0..8).map(|k| a[i][k] * d[k]).sum::<f64>())).sum();
        let gain = (cost - cost_d) / if ds.abs() > f64::EPSILON { ds } else { 1.0 };
        if gain > 0.75 {
            lambda *= 0.5;
            if lambda < lc {
                lambda = 0.0;
            }
        } else if gain < 0.25 {
            let t: f64 = d.iter().zip(&v).map(|(a, b)| a * b).sum();
            let mut nu = ((cost_d - cost) / if t.abs() > f64::EPSILON { t } else { 1.0 } + 2.0).clamp(2.0, 10.0);
            if lambda == 0.0 {
                // Restart the damping at the scale of (JᵀJ)⁻¹'s largest diagonal entry.
                let mut maxval = f64::EPSILON;
                for i in 0..8 {
                    let mut e = [0.0; 8];
                    e[i] = 1.0;
                    if let Some(col) = solve8(a, e) {
                        maxval = maxval.max(col[i].abs());
                    }
                }
                lambda = 1.0 / maxval;
                lc = lambda;
                nu *= 0.5;
            }
            lambda *= nu;
        }
        if cost_d < cost {
            cost = cost_d;
            x = xd;
            transfer(&x, src, dst, &mut r, Some(&mut jac));
            (a, v) = normal_equations(&jac, &r);
        }
        let small = |s: &[f64]| s.iter().fold(0.0f64, |m, e| m.max(e.abs())) < f32::EPSILON as f64;
        if small(&d) || small(&r) {
            break;
        }
    }
    [x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], 1.0]
}

pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Mean distance of the four image corners of a `w × h` image mapped by the estimate and
/// by the ground truth (infinite when the estimate is missing or degenerate).
pub fn corner_error(est: Option<&Homography>, gt: &Homography, w: usize, h: usize) -> f64 {
    corner_error_fn(est, &|p| apply(gt, p), w, h)
}

/// [`corner_error`] with the ground truth as a point map.
pub fn corner_error_fn(est: Option<&Homography>, gt: &dyn Fn([f64; 2]) -> Option<[f64; 2]>, w: usize, h: usize) -> f64 {
    let Some(est) = est else { return f64::INFINITY };
    let corners = [[0.0, 0.0], [0.0, h as f64 - 1.0], [w as f64 - 1.0, 0.0], [w as f64 - 1.0, h as f64 - 1.0]];
    let mut s = 0.0;
    for c in corners {
        match (apply(est, c), gt(c)) {
            (Some(a), Some(b)) => s += dist(a, b),
            _ => return f64::INFINITY,
        }
    }
    s / 4.0
}

/// A relative pose `X1 = R·X0 + t` (row-major R).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub r: [f64; 9],
    pub t: [f64; 3],
}

fn mat_vec(m: &[f64; 9], v: [f64; 3]) -> [f64; 3] {
    [m[0] * v[0] + m[1] * v[1] + m[2] * v[2], m[3] * v[0] + m[4] * v[1] + m[5] * v[2], m[6] * v[0] + m[7] * v[1] + m[8] * v[2]]
}

/// `K⁻¹ [x, y, 1]` for an upper-triangular pinhole `K` (row-major).
pub fn normalise(k: &[f64; 9], p: [f64; 2]) -> [f64; 2] {
    let y = (p[1] - k[5]) / k[4];
    [(p[0] - k[2] - k[1] * y) / k[0], y]
}

/// Depths `(λ0, λ1)` with `λ1·x1 ≈ R·λ0·x0 + t` (least squares), normalised points.
fn depths(p: &Pose, x0: [f64; 2], x1: [f64; 2]) -> (f64, f64) {
    let a = mat_vec(&p.r, [x0[0], x0[1], 1.0]);
    let b = [-x1[0], -x1[1], -1.0];
    // Solve [a b] [λ0 λ1]ᵀ = -t.
    let (aa, ab, bb) = (a.iter().map(|v| v * v).sum::<f64>(), a.iter().zip(&b).map(|(x, y)| x * y).sum::<f64>(), b.iter().map(|v| v * v).sum::<f64>());
    let (at, bt) = (-a.iter().zip(&p.t).map(|(x, y)| x * y).sum::<f64>(), -b.iter().zip(&p.t).map(|(x, y)| x * y).sum::<f64>());
    let det = aa * bb - ab * ab;
    if det.abs() < 1e-15 {
        return (0.0, 0.0);
    }
    ((at * bb - ab * bt) / det, (aa * bt - ab * at) / det)
}

/// LoFTR's pose estimation: the essential matrix by RANSAC (kornia-3d's 5-point solver,
/// Sampson distance, `threshold` pixels), then the decomposition with the most inliers in
/// front of both cameras. `None` under 5 matches or without a model.
pub fn estimate_pose(x0: &[[f64; 2]], x1: &[[f64; 2]], k0: &[f64; 9], k1: &[f64; 9], threshold: f64, seed: u64) -> Option<(Pose, usize)> {
    use kornia_3d::pose::{decompose_essential, essential_from_fundamental, ransac_essential_5pt, ransac_fundamental, RansacParams};
    if x0.len() < 5 || x0.len() != x1.len() {
        return None;
    }
    let km = |k: &[f64; 9]| Mat3F64::from_cols_array(&[k[0], k[3], k[6], k[1], k[4], k[7], k[2], k[5], k[8]]);
    let p0: Vec<Vec2F64> = x0.iter().map(|p| Vec2F64::new(p[0], p[1])).collect();
    let p1: Vec<Vec2F64> = x1.iter().map(|p| Vec2F64::new(p[0], p[1])).collect();
    let params = RansacParams { max_iterations: 1000, threshold, min_inliers: 5, random_seed: Some(seed), refit: false };
    let (m0, m1) = (km(k0), km(k1));
    // kornia's 5-point RANSAC fails on some exact configurations (pure translation without
    // rotation, seen in tests); the 8-point fundamental matrix then gives the essential one.
    let (e, inliers) = match ransac_essential_5pt(&p0, &p1, &m0, &m1, &params) {
        Ok(r) => (r.model, r.inliers),
        Err(_) => {
            let r = ransac_fundamental(&p0, &p1, &params).ok()?;
            (essential_from_fundamental(&r.model, &m0, &m1), r.inliers)
        }
    };
    let res = (e, inliers);
    let cands = decompose_essential(&res.0)?;
    let n0: Vec<[f64; 2]> = x0.iter().map(|&p| normalise(k0, p)).collect();
    let n1: Vec<[f64; 2]> = x1.iter().map(|&p| normalise(k1, p)).collect();
    let mut best: Option<(Pose, usize)> = None;
    for (r, t) in cands {
        let pose = Pose { r: to_rows(&r), t: [t.x, t.y, t.z] };
        let good = (0..n0.len()).filter(|&i| res.1[i]).filter(|&i| {
            let (l0, l1) = depths(&pose, n0[i], n1[i]);
            l0 > 0.0 && l1 > 0.0
        }).count();
        if best.as_ref().is_none_or(|b| good > b.1) {
            best = Some((pose, good));
        }
    }
    best
}

/// Angle between two directions, degrees.
fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dot: f64 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
    let na = a.iter().map(|v| v * v).sum::<f64>().sqrt();
    let nb = b.iter().map(|v| v * v).sum::<f64>().sqrt();
    (dot / (na * nb).max(1e-15)).clamp(-1.0, 1.0).acos().to_degrees()
}

/// LoFTR's `relative_pose_error`: rotation angle of `R_gtᵀ R`, translation direction
/// angle folded to [0, 90], in degrees; the pose error is their maximum.
pub fn pose_error(gt: &Pose, est: &Pose) -> (f64, f64) {
    let t = angle(gt.t, est.t);
    let t = t.min(180.0 - t);
    // trace(R_gtᵀ R_est)
    let tr: f64 = (0..3).map(|i| (0..3).map(|k| gt.r[k * 3 + i] * est.r[k * 3 + i]).sum::<f64>()).sum();
    let r = ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    (r, t)
}

/// `a · b` of row-major 3×3 matrices.
pub fn mul(a: &Homography, b: &Homography) -> Homography {
    let mut o = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            o[r * 3 + c] = (0..3).map(|k| a[r * 3 + k] * b[k * 3 + c]).sum();
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::SplitMix;

    const H: Homography = [0.9, 0.05, 12.0, -0.04, 1.1, -7.0, 1e-4, -2e-4, 1.0];

    fn points(n: usize, rng: &mut SplitMix) -> Vec<[f64; 2]> {
        (0..n).map(|_| [rng.uniform() * 640.0, rng.uniform() * 480.0]).collect()
    }

    #[test]
    fn exact_matches_recover_the_homography() {
        let mut rng = SplitMix::new(1);
        let src = points(50, &mut rng);
        let dst: Vec<[f64; 2]> = src.iter().map(|&p| apply(&H, p).unwrap()).collect();
        let (h, inl) = find_homography(&src, &dst, &RansacOptions::default()).unwrap();
        assert!(inl.iter().all(|&i| i));
        assert!(corner_error(Some(&h), &H, 640, 480) < 1e-6);
    }

    #[test]
    fn noise_and_outliers() {
        let mut rng = SplitMix::new(2);
        let src = points(300, &mut rng);
        let mut dst: Vec<[f64; 2]> = src.iter().map(|&p| apply(&H, p).unwrap()).map(|p| [p[0] + rng.normal() * 0.5, p[1] + rng.normal() * 0.5]).collect();
        // 40 % outliers.
        for d in dst.iter_mut().take(120) {
            *d = [rng.uniform() * 640.0, rng.uniform() * 480.0];
        }
        let (h, inl) = find_homography(&src, &dst, &RansacOptions::default()).unwrap();
        let err = corner_error(Some(&h), &H, 640, 480);
        assert!(err < 1.0, "corner error {err}");
        let kept_outliers = inl[..120].iter().filter(|&&i| i).count();
        assert!(kept_outliers < 10, "{kept_outliers} outliers kept");
        assert!(inl[120..].iter().filter(|&&i| i).count() > 170);
    }

    #[test]
    fn essential_pose_on_synthetic_geometry() {
        let mut rng = SplitMix::new(5);
        let k = [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0];
        let (a, b) = (0.1f64, -0.05f64);
        let r = [a.cos(), 0.0, a.sin(), 0.0, 1.0, 0.0, -a.sin(), 0.0, a.cos()];
        let rx = [1.0, 0.0, 0.0, 0.0, b.cos(), -b.sin(), 0.0, b.sin(), b.cos()];
        let gt = Pose { r: mul(&rx, &r), t: [0.8, 0.1, 0.2] };
        let (mut x0, mut x1) = (Vec::new(), Vec::new());
        for i in 0..200 {
            let p = [rng.uniform() * 4.0 - 2.0, rng.uniform() * 3.0 - 1.5, 4.0 + rng.uniform() * 6.0];
            let q = mat_vec(&gt.r, p);
            let q = [q[0] + gt.t[0], q[1] + gt.t[1], q[2] + gt.t[2]];
            let proj = |v: [f64; 3]| [k[0] * v[0] / v[2] + k[2], k[4] * v[1] / v[2] + k[5]];
            let (mut u, v) = (proj(p), proj(q));
            if i < 40 {
                u = [rng.uniform() * 640.0, rng.uniform() * 480.0]; // outliers
            } else {
                u = [u[0] + rng.normal() * 0.2, u[1] + rng.normal() * 0.2];
            }
            x0.push(u);
            x1.push(v);
        }
        let (est, _) = estimate_pose(&x0, &x1, &k, &k, 0.5, 0).unwrap();
        let (er, et) = pose_error(&gt, &est);
        assert!(er < 0.5 && et < 2.0, "rotation error {er}, translation error {et}");
        assert!(estimate_pose(&x0[..4], &x1[..4], &k, &k, 0.5, 0).is_none());
        assert_eq!(pose_error(&gt, &gt), (0.0, 0.0));
    }

    /// evd-adam's ground truth (`../shared/data/homography`), a strong perspective.
    const STEEP: Homography = [-0.475719, 0.28239, -808.118, -0.0337691, -2.62434, -12.0121, 0.000234167, 8.96558e-05, -2.96958];

    fn cost(h: &Homography, src: &[[f64; 2]], dst: &[[f64; 2]]) -> f64 {
        src.iter().zip(dst).map(|(&s, &d)| apply(h, s).map_or(f64::INFINITY, |p| dist(p, d).powi(2))).sum()
    }

    fn steep_matches(n: usize, noise: f64, rng: &mut SplitMix) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
        let src: Vec<[f64; 2]> = (0..n).map(|_| [rng.uniform() * 600.0, rng.uniform() * 450.0]).collect();
        let dst = src.iter().map(|&p| apply(&STEEP, p).unwrap()).map(|p| [p[0] + rng.normal() * noise, p[1] + rng.normal() * noise]).collect();
        (src, dst)
    }

    /// The refinement ends where no parameter's central difference of the reprojection
    /// error lowers it: its directional slopes a thousandth of the DLT fit's or less.
    #[test]
    fn refinement_reaches_a_minimum_of_the_reprojection_error() {
        let mut rng = SplitMix::new(7);
        let (src, dst) = steep_matches(400, 1.0, &mut rng);
        let dlt = find_homography(&src, &dst, &RansacOptions { lm_iters: 0, threshold: 1e9, ..Default::default() }).unwrap().0;
        let dlt: Homography = std::array::from_fn(|i| dlt[i] / dlt[8]);
        let h = refine_homography(&dlt, &src, &dst, 10);
        let slope = |h: &Homography| -> f64 {
            (0..8)
                .map(|i| {
                    let step = 1e-6 * h[i].abs().max(1e-9);
                    let (mut a, mut b) = (*h, *h);
                    a[i] += step;
                    b[i] -= step;
                    ((cost(&a, &src, &dst) - cost(&b, &src, &dst)) / 2.0).abs()
                })
                .sum()
        };
        let (c0, c1) = (cost(&dlt, &src, &dst), cost(&h, &src, &dst));
        assert!(c1 < c0, "reprojection error {c1} after, {c0} before");
        let (s0, s1) = (slope(&dlt), slope(&h));
        eprintln!("reprojection error {c0:.3} -> {c1:.3}, slopes {s0:.3e} -> {s1:.3e}");
        assert!(s1 <= 1e-3 * s0, "slope {s1} after, {s0} before");
    }

    /// OpenCV's `findHomography` (4.5.5, `scripts/opencv-homography-fixture.py`) refits its
    /// RANSAC inliers by a DLT and 10 Levenberg-Marquardt steps; the same refit of the same
    /// inliers here lands on its homography (1e-7 px at the corners), which the DLT alone
    /// misses by 6e-3 px.
    #[test]
    fn the_refit_of_opencvs_inliers_is_opencvs_homography() {
        let text = include_str!("../testdata/opencv-find-homography.csv");
        let mut lines = text.lines().filter(|l| !l.starts_with('#'));
        let row = |l: &str| l.split(',').filter_map(|v| v.parse::<f64>().ok()).collect::<Vec<f64>>();
        let cv: Homography = row(lines.next().unwrap()).try_into().unwrap();
        let (src, dst): (Vec<[f64; 2]>, Vec<[f64; 2]>) =
            lines.map(row).filter(|r| r[4] == 1.0).map(|r| ([r[0], r[1]], [r[2], r[3]])).unzip();
        assert_eq!(src.len(), 278);
        let all = RansacOptions { threshold: 1e9, lm_iters: 0, ..Default::default() };
        let (dlt, inl) = find_homography(&src, &dst, &all).unwrap();
        assert!(inl.iter().all(|&i| i));
        let (lm, _) = find_homography(&src, &dst, &RansacOptions { lm_iters: 10, ..all }).unwrap();
        let (e_dlt, e_lm) = (corner_error(Some(&dlt), &cv, 600, 450), corner_error(Some(&lm), &cv, 600, 450));
        eprintln!("corners from OpenCV's: DLT {e_dlt:.2e} px, DLT + LM {e_lm:.2e} px");
        assert!(e_lm < 1e-5 && e_dlt > 1e-3, "DLT {e_dlt} px, DLT + LM {e_lm} px");
    }

    #[test]
    fn too_few_matches_fail_cleanly() {
        assert!(find_homography(&[[0.0, 0.0]; 3], &[[1.0, 1.0]; 3], &RansacOptions::default()).is_none());
        assert_eq!(corner_error(None, &H, 10, 10), f64::INFINITY);
    }
}
