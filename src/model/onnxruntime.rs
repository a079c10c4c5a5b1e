//! The optional ONNX Runtime backend (cargo feature `ort`): the `ort` crate loading `libonnxruntime` at run
//! time (`load-dynamic`), so the build needs no native library and the default build does not have this at all.
//! The library comes from [`BackendOptions::ort_library`] or `ORT_DYLIB_PATH`; the one inside the PyPI
//! `onnxruntime` wheel (`onnxruntime/capi/libonnxruntime.so.*`) works.
//!
//! `ort` runs a session through `&mut`, so a scene holds [`BackendOptions::sessions`] sessions and a query takes
//! a free one, waiting only when all are busy.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::TensorRef;
use prost::Message;
use tract_onnx::pb::ModelProto;

use super::backend::{BackendOptions, Device, GraphSpec, InferenceBackend, check_output_shape, short};
use crate::Error;

/// The process's ONNX Runtime environment: one library and one environment per process (an `ort` rule), made by
/// the first scene that needs it; the error is kept so that every later scene reports the same cause.
static ENVIRONMENT: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();

fn environment(options: &BackendOptions) -> Result<&'static ort::environment::Environment, Error> {
    let made = ENVIRONMENT.get_or_init(|| {
        let library = match &options.ort_library {
            Some(path) => path.clone(),
            None => std::env::var_os("ORT_DYLIB_PATH").map(std::path::PathBuf::from).ok_or_else(|| {
                "no ONNX Runtime library: set inference.ort_library or ORT_DYLIB_PATH to libonnxruntime.so".to_string()
            })?,
        };
        ort::init_from(&library)
            .map_err(|e| format!("cannot load ONNX Runtime from {}: {}", library.display(), short(e)))?
            .with_name("ascore")
            .build()
            .map_err(|e| format!("ONNX Runtime environment: {}", short(e)))
    });
    made.as_ref().map_err(|message| Error::Config(message.clone()))
}

/// ONNX Runtime with a small pool of sessions on one graph.
pub struct OrtBackend {
    sessions: Vec<Mutex<Session>>,
    next: AtomicUsize,
    spec: GraphSpec,
}

impl OrtBackend {
    /// Builds `options.sessions` sessions for `proto` (cut to `spec`), all graph optimizations on.
    pub fn new(proto: &ModelProto, spec: &GraphSpec, options: &BackendOptions) -> Result<Self, Error> {
        let env = environment(options)?;
        let bytes = proto.encode_to_vec();
        let invalid = |e: ort::Error| Error::InvalidModel(format!("ONNX Runtime: {}", short(e)));
        let mut sessions = Vec::with_capacity(options.sessions.max(1));
        for _ in 0..options.sessions.max(1) {
            let mut builder = Session::builder(env)
                .map_err(invalid)?
                .with_optimization_level(GraphOptimizationLevel::All)
                .map_err(|e| invalid(e.into()))?
                .with_intra_threads(options.threads)
                .map_err(|e| invalid(e.into()))?
                .with_inter_threads(1)
                .map_err(|e| invalid(e.into()))?;
            if options.device == Device::Cuda {
                builder = builder
                    .with_execution_providers([ort::ep::CUDA::default().build().error_on_failure()])
                    .map_err(|e| Error::Config(format!("CUDA execution provider: {}", short(e))))?;
            }
            sessions.push(Mutex::new(builder.commit_from_memory(&bytes).map_err(invalid)?));
        }
        Ok(Self { sessions, next: AtomicUsize::new(0), spec: spec.clone() })
    }

    fn session(&self) -> Result<std::sync::MutexGuard<'_, Session>, Error> {
        let poisoned = |_| Error::Internal("ONNX Runtime session lock poisoned".into());
        for session in &self.sessions {
            if let Ok(guard) = session.try_lock() {
                return Ok(guard);
            }
        }
        let index = self.next.fetch_add(1, Ordering::Relaxed) % self.sessions.len();
        self.sessions[index].lock().map_err(poisoned)
    }
}

impl InferenceBackend for OrtBackend {
    fn name(&self) -> &'static str {
        "ort"
    }

    fn run(&self, input: &[f32]) -> Result<Vec<Vec<f32>>, Error> {
        let failed = |e: ort::Error| Error::Inference(format!("ONNX Runtime: {}", short(e)));
        let tensor = TensorRef::from_array_view((self.spec.input.1.as_slice(), input)).map_err(failed)?;
        let mut session = self.session()?;
        let outputs = session.run(ort::inputs![self.spec.input.0.as_str() => tensor]).map_err(failed)?;
        self.spec
            .outputs
            .iter()
            .map(|(name, shape)| {
                let value = outputs
                    .get(name)
                    .ok_or_else(|| Error::Inference(format!("ONNX Runtime gave no output {name:?}")))?;
                let (actual, data) = value.try_extract_tensor::<f32>().map_err(failed)?;
                let actual: Vec<usize> = actual.iter().map(|&d| d.max(0) as usize).collect();
                check_output_shape(name, &actual, shape)?;
                Ok(data.to_vec())
            })
            .collect()
    }
}
