//! ascore: A-SCoRe visual localization, served over HTTP.
//!
//! Dependencies point one way: [`geometry`] (cameras, poses, PnP-RANSAC) knows only nalgebra; [`model`] knows
//! tract and the ONNX contract; [`scene`] stores and registers models; [`localize`] is the one pipeline every
//! entry point calls; [`service`] is the transport-free layer (state, authorization, validated inputs, localize
//! with admission and metrics, scene operations) that [`api`], the only code that knows axum, and [`cli`] call.
//! [`compute`] bounds CPU work, [`metrics`] and [`config`] hold names and settings, [`status`] the status page's
//! recent answers, [`Error`] the stable error codes. [`cli`] and [`bench`] are entry points.

pub mod api;
pub mod bench;
pub mod cli;
pub mod compute;
pub mod config;
pub mod decode;
mod error;
pub mod eval;
pub mod geometry;
pub mod grpc;
pub mod jobs;
pub mod localize;
pub mod metrics;
pub mod model;
pub mod scene;
pub mod service;
pub mod status;

pub use error::Error;
