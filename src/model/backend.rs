//! The inference backends behind one interface: [`InferenceBackend`] runs one graph with one `f32` input and
//! returns its outputs; [`BackendOptions`] chooses the runtime per server (tract by default; ONNX Runtime with
//! the `ort` cargo feature) and how many threads one inference uses.
//!
//! Every backend runs a plan built once per scene at the contract's fixed shapes: symbolic shapes run 2-3x
//! slower in tract 0.23 (stack-notes.md) and ONNX Runtime plans memory once for fixed shapes.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use tract_onnx::pb::ModelProto;

use crate::Error;

/// Longest runtime error message kept (runtime error chains can be long).
const MAX_MESSAGE_CHARS: usize = 600;

/// Shortens a runtime's error message to [`MAX_MESSAGE_CHARS`].
pub(crate) fn short(error: impl std::fmt::Display) -> String {
    let message = error.to_string();
    if message.chars().count() <= MAX_MESSAGE_CHARS {
        return message;
    }
    message.chars().take(MAX_MESSAGE_CHARS).chain("...".chars()).collect()
}

/// Which runtime runs the scene models.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// tract-onnx, pure Rust, in the default build.
    #[default]
    Tract,
    /// ONNX Runtime loaded from a shared library at run time (cargo feature `ort`).
    Ort,
}

impl BackendKind {
    /// Parses `tract` or `ort`.
    pub fn parse(text: &str) -> Result<Self, Error> {
        match text {
            "tract" => Ok(Self::Tract),
            "ort" => Ok(Self::Ort),
            other => Err(Error::Config(format!("inference backend {other:?}: use tract or ort"))),
        }
    }

    /// `tract` or `ort`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Tract => "tract",
            Self::Ort => "ort",
        }
    }
}

/// Where ONNX Runtime runs the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    /// The CPU.
    #[default]
    Cpu,
    /// CUDA through ONNX Runtime's CUDA execution provider (needs the GPU build of the library); registration
    /// fails with a clear error where the provider cannot start.
    Cuda,
}

/// How scene models are run. Defaults: tract, one thread per inference, one ONNX Runtime session per scene.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BackendOptions {
    /// The runtime.
    pub kind: BackendKind,
    /// Threads one inference uses (tract: its matrix-product executor, process-wide; ONNX Runtime: intra-op
    /// threads per session). The server runs `workers` queries at once, so `workers x threads` should not
    /// exceed the cores.
    pub threads: usize,
    /// ONNX Runtime sessions per scene, so that that many queries of one scene run at once (tract plans are
    /// shared and need no copies). The server uses its worker count.
    pub sessions: usize,
    /// Path of `libonnxruntime.so`; `None` reads `ORT_DYLIB_PATH`.
    pub ort_library: Option<PathBuf>,
    /// ONNX Runtime's device.
    pub device: Device,
}

impl Default for BackendOptions {
    fn default() -> Self {
        Self { kind: BackendKind::Tract, threads: 1, sessions: 1, ort_library: None, device: Device::Cpu }
    }
}

/// One graph to run: its input and the outputs read back, by name, with fixed shapes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GraphSpec {
    /// Input tensor name and shape.
    pub input: (String, Vec<usize>),
    /// Output tensor names and shapes, in the order [`InferenceBackend::run`] returns them.
    pub outputs: Vec<(String, Vec<usize>)>,
}

impl GraphSpec {
    /// Number of `f32` values of the input.
    pub fn input_len(&self) -> usize {
        self.input.1.iter().product()
    }
}

/// Runs one graph on a preprocessed input.
pub trait InferenceBackend: Send + Sync {
    /// Short name for logs and metrics (`tract`, `ort`).
    fn name(&self) -> &'static str;
    /// `input` has the spec's input shape, row-major; returns every output of the spec, row-major, in order.
    fn run(&self, input: &[f32]) -> Result<Vec<Vec<f32>>, Error>;
}

/// Builds the backend `options` choose for `proto` (already cut to `spec`'s input and outputs).
pub fn build_backend(
    proto: &ModelProto,
    spec: &GraphSpec,
    options: &BackendOptions,
) -> Result<Box<dyn InferenceBackend>, Error> {
    match options.kind {
        BackendKind::Tract => Ok(Box::new(super::tract::TractBackend::new(proto, spec)?)),
        #[cfg(feature = "ort")]
        BackendKind::Ort => Ok(Box::new(super::onnxruntime::OrtBackend::new(proto, spec, options)?)),
        #[cfg(not(feature = "ort"))]
        BackendKind::Ort => {
            Err(Error::Config("this build has no ONNX Runtime backend; rebuild with `--features ort`".into()))
        }
    }
}

/// Sets the threads of tract's matrix products, process-wide (1 = single-threaded). ONNX Runtime takes its
/// thread count per session from [`BackendOptions::threads`] instead.
pub fn set_inference_threads(threads: usize) {
    use tract_linalg::multithread::{Executor, set_default_executor};
    set_default_executor(if threads > 1 { Executor::multithread(threads) } else { Executor::SingleThread });
}

/// Checks that `output` has `shape` (the backends' shared output check).
pub(crate) fn check_output_shape(name: &str, actual: &[usize], expected: &[usize]) -> Result<(), Error> {
    if actual == expected {
        Ok(())
    } else {
        Err(Error::Inference(format!("output {name:?} has shape {actual:?}, the contract says {expected:?}")))
    }
}
