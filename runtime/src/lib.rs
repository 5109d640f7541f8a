//! `sam-runtime`: the SAM image matcher (Structured Attention-based image Matcher, from
//! "Are Semi-Dense Detector-Free Methods Good at Matching Local Features?").
//!
//! ```text
//! cargo run --release -p sam-runtime --bin sam -- spec check model-spec/specs/sam.toml
//! ```
//!
//! # Design pillars
//! - **One source of truth.** A TOML spec (`sam-spec`) defines the graph; its weight schema
//!   names every tensor. Weights files, the candle reference graph and the generated
//!   kernels all read it.
//! - **Structure is enforced, not hoped for.** Structured layers store and compute only the
//!   blocks their masks keep, so the positional half of a token never reads visual features.
//! - **Bad input is an error, never a panic.** Specs, weights (every problem at once),
//!   images and queries are checked with typed errors.
//! - **The reference is the oracle.** The candle graph (`reference`, feature `reference`)
//!   is the independent computation the engine is tested against.
//! - **Memory is planned, once.** Weights are packed at load; every activation and scratch
//!   buffer is a cache-line aligned [`kernels::Buf`] sized for the largest input seen, so
//!   steady-state inference allocates nothing and no vector load straddles two lines.

// Kernels take many scalar sizes by design.
#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

#[cfg(feature = "reference")]
pub mod bench;
pub mod engine;
#[cfg(feature = "eval")]
pub mod eval;
#[cfg(feature = "geometry")]
pub mod geometry;
pub mod kernels;
pub mod pipeline;
#[cfg(feature = "reference")]
pub mod reference;
#[cfg(feature = "train")]
pub mod train;
pub mod viz;
pub mod weights;

pub use sam_spec as spec;

/// The engine variants this build was compiled with (cargo features `f32`, `f16`): their
/// specialised kernels are generated; f32 always runs (generic kernels at worst).
pub fn variants() -> Vec<&'static str> {
    let mut v = vec!["f32"];
    if cfg!(feature = "f16") {
        v.push("f16");
    }
    v
}
