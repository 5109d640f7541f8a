//! Preprocessing as the spec says: grey or RGB, resize to the spec's size rule, normalise.

use std::path::Path;

use image::{imageops::FilterType, DynamicImage};
use sam_spec::{Color, InputSize, SizeError, Spec};

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("cannot read image {path}: {message}")]
    Read { path: String, message: String },
    #[error("image {path}: {source}")]
    Size { path: String, source: SizeError },
}

/// The largest image side decoded, in pixels.
pub const MAX_IMAGE_SIDE: u32 = 16_384;
/// The most memory one decoded image may take.
pub const MAX_IMAGE_BYTES: u64 = 512 << 20;

/// Decode an image file; a missing, truncated, corrupt or oversized file (sides over
/// [`MAX_IMAGE_SIDE`], or more than [`MAX_IMAGE_BYTES`] decoded) is an error naming it,
/// checked before decoding: never an out-of-memory abort.
pub fn load_image(path: impl AsRef<Path>) -> Result<DynamicImage, ImageError> {
    let path = path.as_ref();
    let err = |message: String| ImageError::Read { path: path.display().to_string(), message };
    let reader = image::ImageReader::open(path).map_err(|e| err(e.to_string()))?;
    let mut reader = reader.with_guessed_format().map_err(|e| err(e.to_string()))?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_BYTES);
    reader.limits(limits);
    reader.decode().map_err(|e| err(e.to_string()))
}

/// A network input: normalised planes `[C, H, W]`, row-major, and the scale back to the
/// original image (`x_original = x_network * scale_x`, the LoFTR convention).
#[derive(Debug, Clone, PartialEq)]
pub struct Prepared {
    pub data: Vec<f32>,
    pub channels: usize,
    pub width: usize,
    pub height: usize,
    pub scale_x: f64,
    pub scale_y: f64,
}

/// Resize (bilinear, antialiased when shrinking) and normalise an image for a spec.
/// `name` only labels errors.
pub fn prepare(spec: &Spec, img: &DynamicImage, name: &str) -> Result<Prepared, ImageError> {
    let size = spec
        .input_size(img.width() as usize, img.height() as usize)
        .map_err(|source| ImageError::Size { path: name.to_string(), source })?;
    Ok(prepare_at(spec, img, size))
}

/// The refinement's own input (see `Refinement::longer_side`), if the spec gives it one.
pub fn prepare_refinement(spec: &Spec, img: &DynamicImage, name: &str) -> Result<Option<Prepared>, ImageError> {
    let size = spec
        .refinement_size(img.width() as usize, img.height() as usize)
        .map_err(|source| ImageError::Size { path: name.to_string(), source })?;
    Ok(size.map(|s| prepare_at(spec, img, s)))
}

/// [`prepare`] at a given size.
fn prepare_at(spec: &Spec, img: &DynamicImage, size: InputSize) -> Prepared {
    let (w0, h0) = (img.width() as usize, img.height() as usize);
    let (w, h) = (size.width, size.height);
    let inp = &spec.input;
    let planes: Vec<Vec<u8>> = match inp.color {
        Color::Grey => {
            let g = image::imageops::resize(&img.to_luma8(), w as u32, h as u32, FilterType::Triangle);
            vec![g.into_raw()]
        }
        Color::Rgb => {
            let rgb = image::imageops::resize(&img.to_rgb8(), w as u32, h as u32, FilterType::Triangle);
            let raw = rgb.into_raw();
            (0..3).map(|c| raw.iter().skip(c).step_by(3).copied().collect()).collect()
        }
    };
    let mut data = Vec::with_capacity(planes.len() * w * h);
    for (c, plane) in planes.iter().enumerate() {
        let (mean, std) = (inp.mean[c], inp.std[c]);
        data.extend(plane.iter().map(|&p| ((p as f64 * inp.scale - mean) / std) as f32));
    }
    Prepared {
        data,
        channels: planes.len(),
        width: w,
        height: h,
        scale_x: w0 as f64 / w as f64,
        scale_y: h0 as f64 / h as f64,
    }
}
