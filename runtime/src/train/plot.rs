//! Loss curves: the CSV rows drawn as a PNG (raw loss in grey, a moving average in blue).

use std::path::Path;

use image::{Rgb, RgbImage};

fn line(img: &mut RgbImage, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: Rgb<u8>) {
    let n = (x1 - x0).abs().max((y1 - y0).abs()).max(1);
    for i in 0..=n {
        let x = x0 + (x1 - x0) * i / n;
        let y = y0 + (y1 - y0) * i / n;
        if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

/// Draw `(step, loss)` rows; the y axis spans the smoothed curve's range.
pub fn loss_png(rows: &[(u64, f32)], path: &Path) -> Result<(), String> {
    let (w, h, m) = (900i64, 420i64, 40i64);
    let mut img = RgbImage::from_pixel(w as u32, h as u32, Rgb([255, 255, 255]));
    line(&mut img, (m, h - m), (w - m, h - m), Rgb([0, 0, 0]));
    line(&mut img, (m, m), (m, h - m), Rgb([0, 0, 0]));
    if rows.len() >= 2 {
        let k = (rows.len() / 50).max(1);
        let smooth: Vec<f32> = (0..rows.len())
            .map(|i| {
                let lo = i.saturating_sub(k);
                rows[lo..=i].iter().map(|r| r.1).sum::<f32>() / (i - lo + 1) as f32
            })
            .collect();
        let (s0, s1) = (rows[0].0 as f64, rows[rows.len() - 1].0.max(rows[0].0 + 1) as f64);
        let lo = smooth.iter().cloned().fold(f32::MAX, f32::min) as f64;
        let hi = rows.iter().map(|r| r.1).fold(f32::MIN, f32::max).min(smooth[0].max(lo as f32 + 1e-3) * 1.5) as f64;
        let px = |step: u64| m + ((step as f64 - s0) / (s1 - s0) * (w - 2 * m) as f64) as i64;
        let py = |v: f64| h - m - ((v.clamp(lo, hi) - lo) / (hi - lo).max(1e-9) * (h - 2 * m) as f64) as i64;
        for pair in rows.windows(2) {
            line(&mut img, (px(pair[0].0), py(pair[0].1 as f64)), (px(pair[1].0), py(pair[1].1 as f64)), Rgb([190, 190, 190]));
        }
        for i in 1..rows.len() {
            line(&mut img, (px(rows[i - 1].0), py(smooth[i - 1] as f64)), (px(rows[i].0), py(smooth[i] as f64)), Rgb([20, 60, 200]));
        }
    }
    img.save(path).map_err(|e| format!("{}: {e}", path.display()))
}
