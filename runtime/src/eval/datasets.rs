//! Dataset loaders, each failing clearly (naming the file) on malformed input.

use std::path::{Path, PathBuf};

use super::geometry::Homography;

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {message}")]
    Malformed { path: String, message: String },
    #[error("{path}: no pairs found (expected <seq>/1.<ext>, <seq>/k.<ext> and <seq>/H_1_k)")]
    Empty { path: String },
}

fn malformed(path: &Path, message: impl Into<String>) -> DatasetError {
    DatasetError::Malformed { path: path.display().to_string(), message: message.into() }
}

/// One homography pair: image 1 → image k with `H_1_k` (original pixels).
#[derive(Debug, Clone)]
pub struct HomographyPair {
    pub name: String,
    pub source: PathBuf,
    pub target: PathBuf,
    pub h: Homography,
}

/// A 3×3 matrix of 9 numbers separated by white space.
pub fn read_homography(path: &Path) -> Result<Homography, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| malformed(path, e.to_string()))?;
    let v: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse::<f64>().map_err(|_| malformed(path, format!("`{t}` is not a number"))))
        .collect::<Result<_, _>>()?;
    if v.len() != 9 {
        return Err(malformed(path, format!("a homography needs 9 numbers, found {}", v.len())));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(malformed(path, "non-finite entry"));
    }
    Ok(std::array::from_fn(|i| v[i]))
}

fn find_image(dir: &Path, stem: &str) -> Option<PathBuf> {
    ["png", "jpg", "jpeg", "ppm", "pgm"].iter().map(|e| dir.join(format!("{stem}.{e}"))).find(|p| p.exists())
}

/// HPatches layout: `ROOT/<seq>/1.<ext>`, `k.<ext>` and `H_1_k` for k = 2..6; sequences
/// sorted by name. A sequence folder without an image 1 or with a malformed `H_1_k` is an
/// error; a missing `k` simply has no pair.
pub fn hpatches(root: &Path) -> Result<Vec<HomographyPair>, DatasetError> {
    let mut seqs: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| malformed(root, e.to_string()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    seqs.sort();
    let mut pairs = Vec::new();
    for seq in seqs {
        let name = seq.file_name().unwrap_or_default().to_string_lossy().to_string();
        for k in 2..=6 {
            let hp = seq.join(format!("H_1_{k}"));
            if !hp.exists() {
                continue;
            }
            let source = find_image(&seq, "1").ok_or_else(|| malformed(&seq, "no image 1.<ext>"))?;
            let target = find_image(&seq, &k.to_string()).ok_or_else(|| malformed(&seq, format!("H_1_{k} but no image {k}.<ext>")))?;
            let pair_name = if k == 2 && !seq.join("H_1_3").exists() { name.clone() } else { format!("{name}-{k}") };
            pairs.push(HomographyPair { name: pair_name, source, target, h: read_homography(&hp)? });
        }
    }
    if pairs.is_empty() {
        return Err(DatasetError::Empty { path: root.display().to_string() });
    }
    Ok(pairs)
}

/// External predictions `<pair>.csv`: header `x_source,y_source,x_target,y_target`,
/// original pixels; the source points are the queries.
/// A (source, target) point pair, pixels.
pub type PointPair = ([f64; 2], [f64; 2]);

pub fn read_predictions(path: &Path) -> Result<Vec<PointPair>, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| malformed(path, e.to_string()))?;
    let mut lines = text.lines();
    let header = lines.next().unwrap_or_default().trim().replace(' ', "");
    if !header.starts_with("x_source,y_source,x_target,y_target") {
        return Err(malformed(path, format!("header must be `x_source,y_source,x_target,y_target`, got `{header}`")));
    }
    let mut out = Vec::new();
    for (i, l) in lines.enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        let v: Vec<f64> = l.split(',').take(4).map(|t| t.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| malformed(path, format!("line {}: `{l}`", i + 2)))?;
        if v.len() != 4 {
            return Err(malformed(path, format!("line {}: 4 numbers expected", i + 2)));
        }
        out.push(([v[0], v[1]], [v[2], v[3]]));
    }
    Ok(out)
}

/// Middlebury stereo: `ROOT/<scene>/im0.<ext>`, `im1.<ext>`, `disp0.pfm`.
#[derive(Debug, Clone)]
pub struct StereoPair {
    pub name: String,
    pub left: PathBuf,
    pub right: PathBuf,
    pub disparity: Disparity,
}

/// A disparity map, row-major top-down; `None` where unknown (`inf` in the file).
#[derive(Debug, Clone)]
pub struct Disparity {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Disparity {
    pub fn at(&self, x: usize, y: usize) -> Option<f32> {
        let d = *self.data.get(y * self.width + x)?;
        d.is_finite().then_some(d)
    }
}

/// A greyscale PFM (`Pf`): header, `W H`, scale (negative: little-endian), float rows
/// stored bottom-up.
pub fn read_pfm(path: &Path) -> Result<Disparity, DatasetError> {
    let bytes = std::fs::read(path).map_err(|e| malformed(path, e.to_string()))?;
    let mut fields = Vec::new();
    let mut pos = 0;
    while fields.len() < 4 && pos < bytes.len() {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        fields.push(String::from_utf8_lossy(&bytes[start..pos]).to_string());
    }
    pos += 1; // the single white-space byte before the data
    if fields.len() < 4 || fields[0] != "Pf" {
        return Err(malformed(path, "not a greyscale PFM (header `Pf`)"));
    }
    let (w, h): (usize, usize) = match (fields[1].parse(), fields[2].parse()) {
        (Ok(w), Ok(h)) if w > 0 && h > 0 => (w, h),
        _ => return Err(malformed(path, format!("bad size `{} {}`", fields[1], fields[2]))),
    };
    let scale: f64 = fields[3].parse().map_err(|_| malformed(path, format!("bad scale `{}`", fields[3])))?;
    let need = w * h * 4;
    if bytes.len() < pos + need {
        return Err(malformed(path, format!("{} bytes of data, {need} needed for {w}x{h}", bytes.len().saturating_sub(pos))));
    }
    let raw = &bytes[pos..pos + need];
    let mut data = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let i = ((h - 1 - y) * w + x) * 4;
            let b = [raw[i], raw[i + 1], raw[i + 2], raw[i + 3]];
            data[y * w + x] = if scale < 0.0 { f32::from_le_bytes(b) } else { f32::from_be_bytes(b) };
        }
    }
    Ok(Disparity { width: w, height: h, data })
}

fn scenes(root: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root)
        .map_err(|e| malformed(root, e.to_string()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    v.sort();
    Ok(v)
}

fn name_of(p: &Path) -> String {
    p.file_name().unwrap_or_default().to_string_lossy().to_string()
}

pub fn middlebury(root: &Path) -> Result<Vec<StereoPair>, DatasetError> {
    let mut out = Vec::new();
    for s in scenes(root)? {
        let left = find_image(&s, "im0").ok_or_else(|| malformed(&s, "no im0.<ext>"))?;
        let right = find_image(&s, "im1").ok_or_else(|| malformed(&s, "no im1.<ext>"))?;
        let disparity = read_pfm(&s.join("disp0.pfm"))?;
        out.push(StereoPair { name: name_of(&s), left, right, disparity });
    }
    if out.is_empty() {
        return Err(DatasetError::Empty { path: root.display().to_string() });
    }
    Ok(out)
}

/// WxBS: `ROOT/<scene>/01.<ext>`, `02.<ext>`, `corrs.txt` (rows `x1 y1 x2 y2`).
#[derive(Debug, Clone)]
pub struct SparsePair {
    pub name: String,
    pub source: PathBuf,
    pub target: PathBuf,
    pub corrs: Vec<PointPair>,
}

pub fn wxbs(root: &Path) -> Result<Vec<SparsePair>, DatasetError> {
    let mut out = Vec::new();
    for s in scenes(root)? {
        let source = find_image(&s, "01").ok_or_else(|| malformed(&s, "no 01.<ext>"))?;
        let target = find_image(&s, "02").ok_or_else(|| malformed(&s, "no 02.<ext>"))?;
        let cp = s.join("corrs.txt");
        let text = std::fs::read_to_string(&cp).map_err(|e| malformed(&cp, e.to_string()))?;
        let mut corrs = Vec::new();
        for (i, l) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let v: Vec<f64> = l.split_whitespace().map(|t| t.parse::<f64>()).collect::<Result<_, _>>().map_err(|_| malformed(&cp, format!("line {}: `{l}`", i + 1)))?;
            if v.len() != 4 {
                return Err(malformed(&cp, format!("line {}: 4 numbers expected, found {}", i + 1, v.len())));
            }
            corrs.push(([v[0], v[1]], [v[2], v[3]]));
        }
        if corrs.is_empty() {
            return Err(malformed(&cp, "no correspondences"));
        }
        out.push(SparsePair { name: name_of(&s), source, target, corrs });
    }
    if out.is_empty() {
        return Err(DatasetError::Empty { path: root.display().to_string() });
    }
    Ok(out)
}

/// One SuperGlue-format pose pair (`pairs.txt`, 38 tokens): intrinsics at the original
/// resolution, `X1 = R·X0 + t`, optional depth maps.
#[derive(Debug, Clone)]
pub struct PosePair {
    pub name: String,
    pub source: PathBuf,
    pub target: PathBuf,
    pub k0: [f64; 9],
    pub k1: [f64; 9],
    pub r: [f64; 9],
    pub t: [f64; 3],
    pub depth0: Option<PathBuf>,
    pub depth1: Option<PathBuf>,
}

/// `ROOT/pairs.txt` with images in `ROOT/images/` and optional `ROOT/depth/<stem>.npz`.
pub fn superglue_pairs(root: &Path) -> Result<Vec<PosePair>, DatasetError> {
    let list = root.join("pairs.txt");
    let text = std::fs::read_to_string(&list).map_err(|e| malformed(&list, e.to_string()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let tok: Vec<&str> = line.split_whitespace().collect();
        if tok.is_empty() {
            continue;
        }
        if tok.len() != 38 {
            return Err(malformed(&list, format!("line {}: 38 tokens expected, found {}", i + 1, tok.len())));
        }
        let nums: Vec<f64> = tok[2..].iter().map(|t| t.parse::<f64>()).collect::<Result<_, _>>().map_err(|_| malformed(&list, format!("line {}: a number is malformed", i + 1)))?;
        if nums[0] != 0.0 || nums[1] != 0.0 {
            return Err(malformed(&list, format!("line {}: rotated pairs (EXIF rotation tokens) are not supported", i + 1)));
        }
        let k0 = std::array::from_fn(|j| nums[2 + j]);
        let k1 = std::array::from_fn(|j| nums[11 + j]);
        let m = &nums[20..36];
        let r = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
        let t = [m[3], m[7], m[11]];
        let img = |n: &str| {
            let p = root.join("images").join(n);
            if p.exists() { Ok(p) } else { Err(malformed(&list, format!("line {}: image {} not found", i + 1, p.display()))) }
        };
        let depth = |n: &str| {
            let stem = Path::new(n).file_stem().unwrap_or_default().to_string_lossy().to_string();
            let p = root.join("depth").join(format!("{stem}.npz"));
            p.exists().then_some(p)
        };
        out.push(PosePair {
            name: format!("{}-{}", Path::new(tok[0]).file_stem().unwrap_or_default().to_string_lossy(), Path::new(tok[1]).file_stem().unwrap_or_default().to_string_lossy()),
            source: img(tok[0])?,
            target: img(tok[1])?,
            k0,
            k1,
            r,
            t,
            depth0: depth(tok[0]),
            depth1: depth(tok[1]),
        });
    }
    if out.is_empty() {
        return Err(DatasetError::Empty { path: list.display().to_string() });
    }
    Ok(out)
}

/// A depth map from a numpy `.npz` with key `depth` (float32 H×W, 0 = unknown).
pub fn read_depth(path: &Path) -> Result<Disparity, DatasetError> {
    let arrays = candle_core::Tensor::read_npz(path).map_err(|e| malformed(path, e.to_string()))?;
    let (_, t) = arrays.into_iter().find(|(n, _)| n == "depth" || n == "depth.npy").ok_or_else(|| malformed(path, "no array `depth`"))?;
    let (h, w) = t.dims2().map_err(|_| malformed(path, format!("depth is {:?}, expected H x W", t.dims())))?;
    let data: Vec<f32> = t
        .to_dtype(candle_core::DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1())
        .map_err(|e| malformed(path, e.to_string()))?;
    // Zero is unknown: store it as infinite, like the stereo maps.
    Ok(Disparity { width: w, height: h, data: data.into_iter().map(|v| if v > 0.0 { v } else { f32::INFINITY }).collect() })
}
