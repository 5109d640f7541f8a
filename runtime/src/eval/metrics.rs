//! Metrics of the paper's study: matching accuracy over queries (MA), the same over
//! textured queries (MA_text), and the AUC of an error distribution (LoFTR / SuperGlue).

/// The matching-accuracy thresholds, pixels.
pub const MA_ETAS: [f64; 6] = [1.0, 2.0, 3.0, 5.0, 10.0, 20.0];

/// MA(η) of one pair: the share of queries with ground truth (`Some(error)`) whose error
/// is at most η. `None` when no query has ground truth.
pub fn ma(errors: &[Option<f64>], eta: f64) -> Option<f64> {
    let with_gt: Vec<f64> = errors.iter().flatten().copied().collect();
    if with_gt.is_empty() {
        return None;
    }
    Some(with_gt.iter().filter(|&&e| e <= eta).count() as f64 / with_gt.len() as f64)
}

/// LoFTR's `error_auc`: errors sorted after a leading 0, recall k/N, the curve cut at
/// each threshold (errors equal to it excluded), trapezoid-integrated and divided by the
/// threshold. Infinite or NaN errors (failures) sort last.
pub fn auc(errors: &[f64], threshold: f64) -> f64 {
    let n = errors.len();
    if n == 0 {
        return 0.0;
    }
    let mut e: Vec<f64> = errors.iter().map(|&x| if x.is_nan() { f64::INFINITY } else { x }).collect();
    e.sort_by(|a, b| a.total_cmp(b));
    let mut xs = vec![0.0];
    xs.extend(e);
    let rec: Vec<f64> = (0..=n).map(|k| k as f64 / n as f64).collect();
    let last = xs.partition_point(|&x| x < threshold);
    let mut x: Vec<f64> = xs[..last].to_vec();
    let mut y: Vec<f64> = rec[..last].to_vec();
    x.push(threshold);
    y.push(rec[last - 1]);
    let mut area = 0.0;
    for i in 1..x.len() {
        area += (x[i] - x[i - 1]) * (y[i] + y[i - 1]) / 2.0;
    }
    area / threshold
}

/// The Middlebury textureless test (StereoMatcher `ComputeTextureless`) on a grey image
/// (0..255, row-major): per pixel the larger squared horizontal difference to its left and
/// right neighbours, box-filtered `width × width`; textured where that is at least
/// `threshold²`.
pub fn textured_mask(grey: &[u8], w: usize, h: usize, width: usize, threshold: f64) -> Vec<bool> {
    let mut d = vec![0f64; w * h];
    for y in 0..h {
        for x in 0..w {
            let p = grey[y * w + x] as f64;
            let left = if x > 0 { (p - grey[y * w + x - 1] as f64).powi(2) } else { 0.0 };
            let right = if x + 1 < w { (grey[y * w + x + 1] as f64 - p).powi(2) } else { 0.0 };
            d[y * w + x] = left.max(right);
        }
    }
    let r = (width / 2) as isize;
    let mut out = vec![false; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let (mut s, mut n) = (0.0, 0);
            for dy in -r..=r {
                for dx in -r..=r {
                    let (xx, yy) = (x + dx, y + dy);
                    if xx >= 0 && yy >= 0 && (xx as usize) < w && (yy as usize) < h {
                        s += d[yy as usize * w + xx as usize];
                        n += 1;
                    }
                }
            }
            out[y as usize * w + x as usize] = s / n as f64 >= threshold * threshold;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ma_by_hand() {
        let e = [Some(0.5), Some(1.5), None, Some(4.0), Some(30.0)];
        assert_eq!(ma(&e, 1.0), Some(0.25));
        assert_eq!(ma(&e, 5.0), Some(0.75));
        assert_eq!(ma(&e, 20.0), Some(0.75));
        assert_eq!(ma(&[None], 5.0), None);
    }

    #[test]
    fn auc_by_hand() {
        // Errors 1 and 3, threshold 2: x = (0, 1, 2), y = (0, 0.5, 0.5):
        // area = 1·0.25 + 1·0.5 = 0.75, / 2 = 0.375.
        assert!((auc(&[1.0, 3.0], 2.0) - 0.375).abs() < 1e-12);
        // All perfect: area 1 over the whole range.
        assert!((auc(&[0.0, 0.0, 0.0], 5.0) - 1.0).abs() < 1e-12);
        // Failures count: one perfect, one infinite, threshold 1: x = (0, 0, 1),
        // y = (0, 0.5, 0.5): area 0.5.
        assert!((auc(&[0.0, f64::INFINITY], 1.0) - 0.5).abs() < 1e-12);
        // An error equal to the threshold is excluded.
        assert!((auc(&[2.0], 2.0) - 0.0).abs() < 1e-12);
        assert!(auc(&[f64::NAN], 3.0).abs() < 1e-12);
    }

    #[test]
    fn textured_mask_by_hand() {
        // A vertical step edge of 10 grey levels: squared difference 100 beside it.
        let (w, h) = (8, 5);
        let img: Vec<u8> = (0..w * h).map(|i| if i % w < 4 { 100 } else { 110 }).collect();
        let m = textured_mask(&img, w, h, 3, 4.0);
        // Columns 3 and 4 carry 100; the 3-wide box spreads it to columns 2..5 with
        // means >= 100/3 > 16: textured. Columns 0 and 7 see nothing: textureless.
        for y in 0..h {
            assert!(!m[y * w] && !m[y * w + 7]);
            assert!(m[y * w + 3] && m[y * w + 4] && m[y * w + 2] && m[y * w + 5]);
        }
        // Flat image: nothing textured.
        assert!(textured_mask(&[50; 16], 4, 4, 3, 4.0).iter().all(|&t| !t));
    }
}
