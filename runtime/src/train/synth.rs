//! Synthetic training pairs: a crop of a real photograph and a random homography of it,
//! with photometric changes; ground truth from the homography. Deterministic for a seed.
//! Photographs come from `scripts/fetch-photos.sh` (Debian wallpaper packages), never
//! from the evaluation data.

use std::path::Path;

use image::RgbImage;
use sam_spec::{Color, Spec};

pub use crate::pipeline::invert;
use crate::weights::SplitMix;

/// The photographs, downsized once (longer side at most 800).
pub struct Photos {
    pub images: Vec<RgbImage>,
}

impl Photos {
    /// Every readable jpg/jpeg/png/webp under `dir`, recursively.
    pub fn load_dir(dir: &Path) -> Result<Photos, String> {
        let mut files = Vec::new();
        collect(dir, &mut files).map_err(|e| format!("cannot read photo folder {}: {e}", dir.display()))?;
        files.sort();
        let mut images = Vec::new();
        for f in &files {
            let Ok(img) = crate::pipeline::load_image(f) else { continue };
            let (w, h) = (img.width(), img.height());
            if w.min(h) < 200 {
                continue;
            }
            let s = 800.0 / w.max(h) as f64;
            let img = if s < 1.0 {
                img.resize((w as f64 * s) as u32, (h as f64 * s) as u32, image::imageops::FilterType::Triangle)
            } else {
                img
            };
            images.push(img.to_rgb8());
        }
        if images.is_empty() {
            return Err(format!("no usable photographs (jpg, png, webp, at least 200 px) under {}", dir.display()));
        }
        Ok(Photos { images })
    }
}

fn collect(dir: &Path, out: &mut Vec<std::path::PathBuf>) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if p.is_dir() {
            collect(&p, out)?;
        } else if let Some(ext) = p.extension().and_then(|e| e.to_str()) {
            if ["jpg", "jpeg", "png", "webp"].contains(&ext.to_ascii_lowercase().as_str()) {
                out.push(p);
            }
        }
    }
    Ok(())
}

/// One training pair at the network's input size.
#[derive(Debug, Clone)]
pub struct Pair {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    /// Normalised planes `[C, H, W]`.
    pub source: Vec<f32>,
    pub target: Vec<f32>,
    /// Query pixels in the source and their ground truth in the target (pixels).
    pub queries: Vec<[usize; 2]>,
    pub truth: Vec<[f32; 2]>,
}

/// 3×3 homography, row-major, `x' ~ H x`.
pub type Homography = [f64; 9];

pub fn apply(h: &Homography, x: f64, y: f64) -> Option<(f64, f64)> {
    let w = h[6] * x + h[7] * y + h[8];
    if w.abs() < 1e-12 {
        return None;
    }
    Some(((h[0] * x + h[1] * y + h[2]) / w, (h[3] * x + h[4] * y + h[5]) / w))
}

/// The homography taking the four `from` points to the four `to` points (DLT with h33 = 1).
pub fn from_points(from: &[(f64, f64); 4], to: &[(f64, f64); 4]) -> Option<Homography> {
    let mut a = [[0f64; 9]; 8];
    for i in 0..4 {
        let ((x, y), (u, v)) = (from[i], to[i]);
        a[2 * i] = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, u];
        a[2 * i + 1] = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, v];
    }
    // Gaussian elimination with partial pivoting on the 8×8 system.
    for c in 0..8 {
        let p = (c..8).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[p][c].abs() < 1e-12 {
            return None;
        }
        a.swap(c, p);
        for r in 0..8 {
            if r != c {
                let f = a[r][c] / a[c][c];
                for k in c..9 {
                    a[r][k] -= f * a[c][k];
                }
            }
        }
    }
    let mut h = [0f64; 9];
    for i in 0..8 {
        h[i] = a[i][8] / a[i][i];
    }
    h[8] = 1.0;
    Some(h)
}

fn sample(img: &RgbImage, x: f64, y: f64) -> Option<[f32; 3]> {
    let (w, h) = (img.width() as f64, img.height() as f64);
    if x < 0.0 || y < 0.0 || x > w - 1.0 || y > h - 1.0 {
        return None;
    }
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(img.width() - 1), (y0 + 1).min(img.height() - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let p = |xx, yy| img.get_pixel(xx, yy).0;
    let (a, b, c, d) = (p(x0, y0), p(x1, y0), p(x0, y1), p(x1, y1));
    let mut out = [0f32; 3];
    for k in 0..3 {
        let top = a[k] as f32 * (1.0 - fx) + b[k] as f32 * fx;
        let bot = c[k] as f32 * (1.0 - fx) + d[k] as f32 * fx;
        out[k] = top * (1.0 - fy) + bot * fy;
    }
    Some(out)
}

/// Render `width × height` pixels through `to_photo` (network pixel → photo pixel), with
/// photometric changes, into normalised planes.
fn render(spec: &Spec, img: &RgbImage, to_photo: &Homography, width: usize, height: usize, rng: &mut SplitMix, strong: bool) -> Vec<f32> {
    let contrast = 1.0 + (rng.uniform() - 0.5) * if strong { 0.6 } else { 0.2 };
    let bright = (rng.uniform() - 0.5) * if strong { 60.0 } else { 20.0 };
    let noise = if strong { rng.uniform() * 8.0 } else { rng.uniform() * 2.0 };
    let blur = strong && rng.uniform() < 0.3;
    let mut rgb = vec![[0f32; 3]; width * height];
    for y in 0..height {
        for x in 0..width {
            let (px, py) = apply(to_photo, x as f64, y as f64).unwrap_or((-1.0, -1.0));
            let v = sample(img, px, py).unwrap_or([0.0; 3]);
            rgb[y * width + x] = v.map(|c| ((c - 128.0) * contrast as f32 + 128.0 + bright as f32).clamp(0.0, 255.0));
        }
    }
    if blur {
        let src = rgb.clone();
        for y in 1..height.saturating_sub(1) {
            for x in 1..width.saturating_sub(1) {
                let mut s = [0f32; 3];
                for dy in 0..3 {
                    for dx in 0..3 {
                        let p = src[(y + dy - 1) * width + x + dx - 1];
                        for k in 0..3 {
                            s[k] += p[k] / 9.0;
                        }
                    }
                }
                rgb[y * width + x] = s;
            }
        }
    }
    let inp = &spec.input;
    let channels = inp.color.channels();
    let mut out = vec![0f32; channels * width * height];
    for (i, p) in rgb.iter().enumerate() {
        let n = (rng.normal() * noise) as f32;
        let vals: Vec<f32> = match inp.color {
            Color::Grey => vec![0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]],
            Color::Rgb => p.to_vec(),
        };
        for (c, v) in vals.iter().enumerate() {
            let v = (v + n).clamp(0.0, 255.0) as f64;
            out[c * width * height + i] = ((v * inp.scale - inp.mean[c]) / inp.std[c]) as f32;
        }
    }
    out
}

/// The target's random warp relative to the source crop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Warp {
    /// Rotation up to ±0.4·strength rad, relative scale log-uniform over strength × [ln 0.75,
    /// ln 1.35] (uniform over [0.75, 1.35] at 1, the original draw), corner jitter
    /// ±0.15·strength of the crop (capped at ±0.25). 1 is the range the matcher was first
    /// trained on.
    pub strength: f64,
    /// The target's centre moved by up to ±shift of the crop's width and height (uniform).
    /// At 0 both crops are centred on the same photo point, so that a query's correspondent
    /// sits near its own position and the matcher can lean on the positional half alone;
    /// real pairs (homogr-BruggeTower, -Eiffel, -LePoint1) move by a third of the image.
    pub shift: f64,
    /// Probability that the target is the source crop itself, the same pixels (a pair
    /// matched with itself, which the warps above never draw: rotation, scale, jitter and
    /// the target's blur are always on).
    pub identity: f64,
    /// Probability that a query is drawn from the source's outer [`BORDER_RING`] pixels
    /// instead of anywhere: uniform queries put one in nine there, and the border is where
    /// the matcher misses most (session 16) and where a pair matched with itself loses
    /// its mutual matches (sessions 28-30).
    pub border: f64,
    /// Probability that an identity pair's source gets a local repeat: a rectangle copied
    /// beside itself ([`Repeat`]), half the pair's queries drawn from the two. Matched with
    /// itself, such an image tells a query's own pixel from its twin by position alone.
    /// (Tried in session 32 for graf's self-pair misses, which turned out to lie on a
    /// line: it kept them as they were.)
    pub repeat: f64,
    /// Probability that a pair's queries come in groups of [`CLUSTER`]: a centre drawn as
    /// any query and the rest within [`CLUSTER_REACH`] of it on each axis, as the mutual
    /// check's back pass batches each query's candidates (uniform queries never cluster).
    pub cluster: f64,
}

/// Queries a cluster: the back pass's candidates a query.
pub const CLUSTER: usize = 5;
/// How far a cluster's queries lie from its centre on each axis, network pixels: the
/// spread of one query's candidates (three token cells).
pub const CLUSTER_REACH: usize = 12;

/// Draws a pair's queries, one at a time: independent, or in clusters.
struct Queries {
    cluster: bool,
    centre: [usize; 2],
    left: usize,
}

impl Queries {
    fn next(&mut self, rng: &mut SplitMix, width: usize, height: usize, border: f64) -> [usize; 2] {
        if !self.cluster {
            return draw_query(rng, width, height, border);
        }
        if self.left == 0 {
            self.centre = draw_query(rng, width, height, border);
            self.left = CLUSTER - 1;
            return self.centre;
        }
        self.left -= 1;
        let near = |c: usize, size: usize, rng: &mut SplitMix| {
            let (lo, hi) = (c.saturating_sub(CLUSTER_REACH), (c + CLUSTER_REACH).min(size - 1));
            lo + (rng.next_u64() % (hi - lo + 1) as u64) as usize
        };
        let x = near(self.centre[0], width, rng);
        [x, near(self.centre[1], height, rng)]
    }
}

/// A rectangle of the source (`x`, `y`: its corner; `w`, `h`: its sides) and its copy at
/// `x + dx`, `y + dy`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Repeat {
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
    pub dx: isize,
    pub dy: isize,
}

impl Repeat {
    /// A rectangle 8 to 32 pixels a side and an offset 6 to 24 pixels long in any
    /// direction, both inside a `width` x `height` image (None where it cannot fit).
    fn draw(rng: &mut SplitMix, width: usize, height: usize) -> Option<Repeat> {
        let (w, h) = (8 + (rng.next_u64() % 25) as usize, 8 + (rng.next_u64() % 25) as usize);
        let (len, ang) = (6.0 + rng.uniform() * 18.0, rng.uniform() * std::f64::consts::TAU);
        let (dx, dy) = ((len * ang.cos()).round() as isize, (len * ang.sin()).round() as isize);
        // The corner's range: both rectangles inside the image.
        let span = |side: usize, d: isize, size: usize| {
            let room = size as isize - side as isize - d.abs();
            let lo = (-d).max(0) as usize;
            (room >= 0).then(|| (lo, lo + room as usize))
        };
        let ((x0, x1), (y0, y1)) = (span(w, dx, width)?, span(h, dy, height)?);
        let x = x0 + (rng.next_u64() % (x1 - x0 + 1) as u64) as usize;
        let y = y0 + (rng.next_u64() % (y1 - y0 + 1) as u64) as usize;
        Some(Repeat { x, y, w, h, dx, dy })
    }

    /// Copies the rectangle onto its twin in every channel (from a snapshot: they may overlap).
    fn apply(&self, img: &mut [f32], channels: usize, width: usize, height: usize) {
        for c in 0..channels {
            let plane = &mut img[c * width * height..(c + 1) * width * height];
            let patch: Vec<f32> = (0..self.h).flat_map(|r| plane[(self.y + r) * width + self.x..][..self.w].iter().copied()).collect();
            for r in 0..self.h {
                let (ty, tx) = ((self.y + r) as isize + self.dy, self.x as isize + self.dx);
                plane[ty as usize * width + tx as usize..][..self.w].copy_from_slice(&patch[r * self.w..][..self.w]);
            }
        }
    }

    /// A pixel of the rectangle or of its twin, either with even odds.
    fn query(&self, rng: &mut SplitMix) -> [usize; 2] {
        let (x, y) = (self.x + (rng.next_u64() % self.w as u64) as usize, self.y + (rng.next_u64() % self.h as u64) as usize);
        if rng.uniform() < 0.5 {
            [x, y]
        } else {
            [(x as isize + self.dx) as usize, (y as isize + self.dy) as usize]
        }
    }
}

/// Two token cells of the 1/4-resolution backbone, in network pixels: the border queries
/// that a pair matched with itself loses lie in the first two cells from the edge.
pub const BORDER_RING: usize = 8;

impl Default for Warp {
    fn default() -> Warp {
        Warp { strength: 1.0, shift: 0.0, identity: 0.0, border: 0.0, repeat: 0.0, cluster: 0.0 }
    }
}

/// A query pixel: anywhere, or with probability `border` within [`BORDER_RING`] of the
/// edge (by rejection; at 0 it draws what the uniform draw always did).
fn draw_query(rng: &mut SplitMix, width: usize, height: usize, border: f64) -> [usize; 2] {
    let any = |rng: &mut SplitMix| [(rng.next_u64() % width as u64) as usize, (rng.next_u64() % height as u64) as usize];
    if border <= 0.0 {
        return any(rng);
    }
    let ring = rng.uniform() < border && width > 2 * BORDER_RING && height > 2 * BORDER_RING;
    loop {
        let [x, y] = any(rng);
        if !ring || x.min(y).min(width - 1 - x).min(height - 1 - y) < BORDER_RING {
            return [x, y];
        }
    }
}

/// A random pair with at most `queries` queries (at least a quarter of them valid).
/// `Warp::default()` draws the pairs the matcher was first trained on (a shift or identity
/// of 0 draws no extra numbers, so that old runs resume on the same pairs).
pub fn make_pair(spec: &Spec, photos: &Photos, width: usize, height: usize, queries: usize, w: Warp, seed: u64) -> Pair {
    let mut rng = SplitMix::new(seed);
    let warp = w.strength;
    loop {
        let img = &photos.images[(rng.next_u64() % photos.images.len() as u64) as usize];
        let (pw, ph) = (img.width() as f64, img.height() as f64);
        // Source: an axis-aligned crop at a random scale.
        let s = (0.6 + rng.uniform() * 1.2).min(pw / width as f64).min(ph / height as f64);
        let (cw, ch) = (width as f64 * s, height as f64 * s);
        let (ox, oy) = (rng.uniform() * (pw - cw), rng.uniform() * (ph - ch));
        let src_h: Homography = [s, 0.0, ox, 0.0, s, oy, 0.0, 0.0, 1.0];
        // Target: the crop's corners moved, rotated and rescaled about its centre.
        let (cx, cy) = (ox + cw / 2.0, oy + ch / 2.0);
        let ang = (rng.uniform() - 0.5) * 0.8 * warp;
        // warp = 1 keeps the original linear draw so that old runs resume on the same pairs.
        let sc = if warp == 1.0 {
            0.75 + rng.uniform() * 0.6
        } else {
            (warp * (0.75f64.ln() + rng.uniform() * (1.35f64 / 0.75).ln())).exp()
        };
        let (tx, ty) = if w.shift > 0.0 { ((rng.uniform() - 0.5) * 2.0 * w.shift * cw, (rng.uniform() - 0.5) * 2.0 * w.shift * ch) } else { (0.0, 0.0) };
        let jitter = (0.3 * warp).min(0.5);
        let corners = [(0.0, 0.0), (width as f64, 0.0), (width as f64, height as f64), (0.0, height as f64)];
        let mut photo_pts = [(0.0, 0.0); 4];
        for (i, &(x, y)) in corners.iter().enumerate() {
            let (px, py) = (ox + x * s - cx, oy + y * s - cy);
            let (jx, jy) = ((rng.uniform() - 0.5) * jitter * cw, (rng.uniform() - 0.5) * jitter * ch);
            let (rx, ry) = (ang.cos() * px - ang.sin() * py, ang.sin() * px + ang.cos() * py);
            photo_pts[i] = (cx + tx + sc * rx + jx, cy + ty + sc * ry + jy);
        }
        let Some(tgt_h) = from_points(&corners, &photo_pts) else { continue };
        let Some(photo_to_tgt) = invert(&tgt_h) else { continue };
        let mut source = render(spec, img, &src_h, width, height, &mut rng, false);
        let mut draw = Queries { cluster: w.cluster > 0.0 && rng.uniform() < w.cluster, centre: [0, 0], left: 0 };
        if w.identity > 0.0 && rng.uniform() < w.identity {
            let channels = spec.input.color.channels();
            let rep = if w.repeat > 0.0 && rng.uniform() < w.repeat { Repeat::draw(&mut rng, width, height) } else { None };
            if let Some(r) = &rep {
                r.apply(&mut source, channels, width, height);
            }
            let qs: Vec<[usize; 2]> = (0..queries)
                .map(|_| match &rep {
                    Some(r) if rng.uniform() < 0.5 => r.query(&mut rng),
                    _ => draw.next(&mut rng, width, height, w.border),
                })
                .collect();
            let truth = qs.iter().map(|&[x, y]| [x as f32, y as f32]).collect();
            let target = source.clone();
            return Pair { width, height, channels, source, target, queries: qs, truth };
        }
        let target = render(spec, img, &tgt_h, width, height, &mut rng, true);
        let mut qs = Vec::with_capacity(queries);
        let mut truth = Vec::with_capacity(queries);
        for _ in 0..queries * 4 {
            if qs.len() == queries {
                break;
            }
            let [x, y] = draw.next(&mut rng, width, height, w.border);
            let (px, py) = apply(&src_h, x as f64, y as f64).unwrap();
            if let Some((u, v)) = apply(&photo_to_tgt, px, py) {
                if u >= 0.0 && v >= 0.0 && u <= width as f64 - 1.0 && v <= height as f64 - 1.0 {
                    qs.push([x, y]);
                    truth.push([u as f32, v as f32]);
                }
            }
        }
        if qs.len() >= queries / 4 {
            return Pair { width, height, channels: spec.input.color.channels(), source, target, queries: qs, truth };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// At border 0 a query is the draw every run before `--border` made: two numbers, x
    /// then y (so that old runs resume on the same pairs).
    #[test]
    fn border_zero_draws_as_before() {
        let (mut a, mut b) = (SplitMix::new(9), SplitMix::new(9));
        for _ in 0..100 {
            let old = [(b.next_u64() % 320) as usize, (b.next_u64() % 240) as usize];
            assert_eq!(draw_query(&mut a, 320, 240, 0.0), old);
        }
    }

    /// Every drawn repeat fits the image, both rectangles; its copy equals the original
    /// rectangle and changes nothing else; its queries lie on one of the two.
    #[test]
    fn a_repeat_copies_a_rectangle_beside_itself() {
        let mut rng = SplitMix::new(5);
        let (width, height) = (64, 40);
        let mut drawn = 0;
        for _ in 0..200 {
            let Some(r) = Repeat::draw(&mut rng, width, height) else { continue };
            drawn += 1;
            let len = ((r.dx * r.dx + r.dy * r.dy) as f64).sqrt();
            assert!((8..=32).contains(&r.w) && (8..=32).contains(&r.h) && (5.0..=25.0).contains(&len), "{r:?}");
            let (tx, ty) = (r.x as isize + r.dx, r.y as isize + r.dy);
            assert!(r.x + r.w <= width && r.y + r.h <= height && tx >= 0 && ty >= 0 && tx as usize + r.w <= width && ty as usize + r.h <= height, "{r:?}");
            let old: Vec<f32> = (0..2 * width * height).map(|_| rng.uniform() as f32).collect();
            let mut img = old.clone();
            r.apply(&mut img, 2, width, height);
            for c in 0..2 {
                for y in 0..height {
                    for x in 0..width {
                        let (sx, sy) = (x as isize - r.dx, y as isize - r.dy);
                        let in_twin = sx >= r.x as isize && sy >= r.y as isize && sx < (r.x + r.w) as isize && sy < (r.y + r.h) as isize;
                        let want = if in_twin { old[c * width * height + sy as usize * width + sx as usize] } else { old[c * width * height + y * width + x] };
                        assert_eq!(img[c * width * height + y * width + x], want, "{r:?} at ({x}, {y})");
                    }
                }
            }
            for _ in 0..20 {
                let [x, y] = r.query(&mut rng);
                let on = |x: isize, y: isize| x >= r.x as isize && y >= r.y as isize && x < (r.x + r.w) as isize && y < (r.y + r.h) as isize;
                assert!(on(x as isize, y as isize) || on(x as isize - r.dx, y as isize - r.dy), "({x}, {y}) off {r:?}");
            }
        }
        assert!(drawn > 150, "only {drawn} of 200 repeats fit a 64x40 image");
        // One that cannot fit: no rectangle of 8 beside itself in 10 pixels.
        assert!((0..50).all(|_| Repeat::draw(&mut rng, 10, 10).is_none()));
    }

    #[test]
    fn homography_from_points_maps_the_points() {
        let from = [(0.0, 0.0), (10.0, 0.0), (10.0, 8.0), (0.0, 8.0)];
        let to = [(1.0, 2.0), (12.0, 1.0), (13.0, 11.0), (0.5, 9.0)];
        let h = from_points(&from, &to).unwrap();
        for (f, t) in from.iter().zip(&to) {
            let (u, v) = apply(&h, f.0, f.1).unwrap();
            assert!((u - t.0).abs() < 1e-9 && (v - t.1).abs() < 1e-9);
        }
        let inv = invert(&h).unwrap();
        let (x, y) = apply(&inv, to[2].0, to[2].1).unwrap();
        assert!((x - 10.0).abs() < 1e-9 && (y - 8.0).abs() < 1e-9);
    }
}
