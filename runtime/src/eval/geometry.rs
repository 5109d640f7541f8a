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
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions { threshold: 3.0, confidence: 0.995, max_iters: 2000, seed: 0 }
    }
}

/// A homography from matches (source → target) by RANSAC, refitted by DLT on the inliers.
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
    let inliers = src.iter().zip(dst).map(|(a, b)| apply(&h, *a).is_some_and(|p| dist(p, *b) < o.threshold)).collect();
    Some((h, inliers))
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
    fn too_few_matches_fail_cleanly() {
        assert!(find_homography(&[[0.0, 0.0]; 3], &[[1.0, 1.0]; 3], &RansacOptions::default()).is_none());
        assert_eq!(corner_error(None, &H, 10, 10), f64::INFINITY);
    }
}
