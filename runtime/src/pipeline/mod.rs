//! The matching pipeline: images in, network inputs, matches out.

mod matcher;
mod preprocess;

pub use matcher::{default_model, invert, Match, MatchError, MatchOptions, Matcher, Matches, PointMatcher};
pub use preprocess::{load_image, prepare, prepare_refinement, ImageError, Prepared};
