//! Figures: matches drawn between the source and the target side by side, coloured by
//! score or by pixel error, with a legend.

mod font;

use image::{imageops::FilterType, DynamicImage, Rgb, RgbImage};

use crate::pipeline::Matches;

/// What a match line's colour shows.
pub enum Colour<'a> {
    /// The map score, from the lowest to the highest in the set.
    Score,
    /// Pixel error against ground truth (one per match; NaN = unknown), 0 to `max` px.
    Error { errors: &'a [f32], max: f32 },
}

/// Blue → cyan → green → yellow → red.
fn ramp(t: f32) -> Rgb<u8> {
    let t = t.clamp(0.0, 1.0);
    let stops = [(0.0, [40, 60, 220]), (0.25, [0, 190, 230]), (0.5, [30, 200, 60]), (0.75, [240, 210, 0]), (1.0, [230, 30, 30])];
    for w in stops.windows(2) {
        let ((a, ca), (b, cb)) = (w[0], w[1]);
        if t <= b {
            let f = (t - a) / (b - a);
            return Rgb(std::array::from_fn(|k| (ca[k] as f32 + (cb[k] as f32 - ca[k] as f32) * f) as u8));
        }
    }
    Rgb([230, 30, 30])
}

fn blend(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>, a: f32) {
    if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 {
        return;
    }
    let p = img.get_pixel_mut(x as u32, y as u32);
    for k in 0..3 {
        p.0[k] = (p.0[k] as f32 * (1.0 - a) + c.0[k] as f32 * a) as u8;
    }
}

fn line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), c: Rgb<u8>, alpha: f32) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as i64).max(1);
    for i in 0..=n {
        let t = i as f32 / n as f32;
        blend(img, (a.0 + (b.0 - a.0) * t).round() as i64, (a.1 + (b.1 - a.1) * t).round() as i64, c, alpha);
    }
}

/// Source and target side by side (each at most `height` px high), a line per match, and a
/// legend strip.
pub fn draw_matches(src: &DynamicImage, tgt: &DynamicImage, m: &Matches, colour: Colour, height: u32) -> RgbImage {
    let fit = |img: &DynamicImage| {
        let s = (height as f32 / img.height() as f32).min(1.0);
        let (w, h) = (((img.width() as f32 * s).round() as u32).max(1), ((img.height() as f32 * s).round() as u32).max(1));
        (img.resize_exact(w, h, FilterType::Triangle).to_rgb8(), s)
    };
    let ((a, sa), (b, sb)) = (fit(src), fit(tgt));
    let gap = 10;
    let legend = 34;
    let (w, h) = (a.width() + gap + b.width(), a.height().max(b.height()) + legend);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    image::imageops::overlay(&mut img, &a, 0, 0);
    image::imageops::overlay(&mut img, &b, (a.width() + gap) as i64, 0);
    let (lo, hi) = match &colour {
        Colour::Score => m.matches.iter().fold((f32::MAX, f32::MIN), |(l, h), x| (l.min(x.score), h.max(x.score))),
        Colour::Error { max, .. } => (0.0, *max),
    };
    // Fainter lines when there are many, so that a few thousand stay readable.
    let alpha = (60.0 / (m.matches.len() as f32).sqrt()).clamp(0.15, 0.9);
    let ox = (a.width() + gap) as f32;
    for (i, mt) in m.matches.iter().enumerate() {
        let v = match &colour {
            Colour::Score => mt.score,
            Colour::Error { errors, .. } => errors.get(i).copied().unwrap_or(f32::NAN),
        };
        let c = if v.is_nan() { Rgb([128, 128, 128]) } else { ramp((v - lo) / (hi - lo).max(1e-9)) };
        let p = (mt.source[0] * sa, mt.source[1] * sa);
        let q = (ox + mt.target[0] * sb, mt.target[1] * sb);
        line(&mut img, p, q, c, alpha);
        for d in -1..=1 {
            blend(&mut img, p.0 as i64 + d, p.1 as i64, c, 0.9);
            blend(&mut img, q.0 as i64 + d, q.1 as i64, c, 0.9);
        }
    }
    // Legend: a colour bar with its range and what it shows.
    let y0 = h - legend + 8;
    let bar_w = 200.min(w.saturating_sub(20));
    for x in 0..bar_w {
        for y in 0..10 {
            img.put_pixel(10 + x, y0 + y, ramp(x as f32 / bar_w as f32));
        }
    }
    let label = match colour {
        Colour::Score => format!("score {lo:.2} - {hi:.2}, {} matches", m.matches.len()),
        Colour::Error { max, .. } => format!("error px 0 - {max:.0}, {} matches", m.matches.len()),
    };
    font::text(&mut img, 20 + bar_w, y0, &label, Rgb([0, 0, 0]));
    img
}

/// One heat map on the token grid (`gw × gh`, row-major), drawn over a grey image.
pub struct Heat<'a> {
    pub title: &'a str,
    pub values: &'a [f32],
    pub gw: usize,
    pub gh: usize,
}

fn panel(img: &DynamicImage, w: u32, h: u32, heat: Option<&Heat>) -> RgbImage {
    let grey = img.resize_exact(w, h, FilterType::Triangle).to_luma8();
    let mut out = RgbImage::from_fn(w, h, |x, y| {
        let g = grey.get_pixel(x, y).0[0];
        Rgb([g, g, g])
    });
    if let Some(hm) = heat {
        let (lo, hi) = hm.values.iter().fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        let mut best = (0, f32::MIN);
        for (i, &v) in hm.values.iter().enumerate() {
            if v > best.1 {
                best = (i, v);
            }
        }
        for y in 0..h {
            for x in 0..w {
                let (gx, gy) = ((x as usize * hm.gw) / w as usize, (y as usize * hm.gh) / h as usize);
                let v = (hm.values[gy * hm.gw + gx] - lo) / (hi - lo).max(1e-9);
                blend(&mut out, x as i64, y as i64, ramp(v), 0.6);
            }
        }
        // The maximum: a white cross.
        let (bx, by) = (((best.0 % hm.gw) as f32 + 0.5) * w as f32 / hm.gw as f32, ((best.0 / hm.gw) as f32 + 0.5) * h as f32 / hm.gh as f32);
        cross(&mut out, bx, by, Rgb([255, 255, 255]));
        font::text(&mut out, 4, 4, hm.title, Rgb([255, 255, 255]));
    }
    out
}

fn cross(img: &mut RgbImage, x: f32, y: f32, c: Rgb<u8>) {
    for d in -6..=6 {
        for t in -1..=1 {
            blend(img, x as i64 + d, y as i64 + t, c, 1.0);
            blend(img, x as i64 + t, y as i64 + d, c, 1.0);
        }
    }
}

/// The paper's diagnostic figure: the source with the query, the target, and heat maps
/// on the target (two per row).
pub fn draw_maps(src: &DynamicImage, tgt: &DynamicImage, query: [f32; 2], maps: &[Heat], width: u32) -> RgbImage {
    let h = (width as f32 * tgt.height() as f32 / tgt.width() as f32) as u32;
    let cols = 3u32;
    let rows = (2 + maps.len() as u32).div_ceil(cols);
    let gap = 6;
    let mut out = RgbImage::from_pixel(cols * (width + gap), rows * (h + gap), Rgb([255, 255, 255]));
    let mut s = panel(src, width, h, None);
    cross(&mut s, query[0] * width as f32 / src.width() as f32, query[1] * h as f32 / src.height() as f32, Rgb([230, 30, 30]));
    font::text(&mut s, 4, 4, "source", Rgb([255, 255, 255]));
    let mut t = panel(tgt, width, h, None);
    font::text(&mut t, 4, 4, "target", Rgb([255, 255, 255]));
    let mut panels = vec![s, t];
    panels.extend(maps.iter().map(|m| panel(tgt, width, h, Some(m))));
    for (i, p) in panels.iter().enumerate() {
        let (c, r) = (i as u32 % cols, i as u32 / cols);
        image::imageops::overlay(&mut out, p, (c * (width + gap)) as i64, (r * (h + gap)) as i64);
    }
    out
}
