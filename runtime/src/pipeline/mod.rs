//! The matching pipeline: images in, network inputs out (and, in later stages, matches).

mod preprocess;

pub use preprocess::{load_image, prepare, ImageError, Prepared};
