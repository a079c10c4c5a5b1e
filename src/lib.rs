//! ascore: A-SCoRe visual localization.
//!
//! The crate is layered so that dependencies point one way: [`geometry`] (cameras, poses, PnP-RANSAC) knows only
//! nalgebra; [`error`](Error) holds the crate's one error type with stable codes; the command line ([`cli`]) and
//! the benchmark harnesses ([`bench`]) call into them.

pub mod bench;
pub mod cli;
mod error;
pub mod geometry;

pub use error::Error;
