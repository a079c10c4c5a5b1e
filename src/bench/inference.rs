//! `ascore bench inference`: one scene model's inference time on a chosen backend, alone and under concurrency,
//! as the server runs it (the plans built once, then `runs` timed runs after `warmup` untimed ones). A run is
//! [`SceneModel::correspondences`]: the network for a dense scene; for a sparse one the image graph, keypoint
//! selection, bilinear sampling and the head.
//!
//! The input is a real frame through the server's preprocessing when `--image` is given, else a fixed
//! pseudo-random image (xorshift32 from 0x9E3779B9): inference time does not depend on the pixel values. Prints
//! one JSON object, [`InferenceBenchReport`], and with `--profile` (dense scenes on tract) the time per tract
//! operator kind and the slowest nodes.

use std::path::PathBuf;
use std::time::Instant;

use serde::Serialize;

use crate::Error;
use crate::eval::nearest_rank;
use crate::model::{BackendKind, BackendOptions, SceneModel, TractBackend, dense_graph, read_onnx};

/// What to run.
#[derive(Debug, Clone)]
pub struct InferenceBenchConfig {
    /// The scene model.
    pub model: PathBuf,
    /// Backend, threads per inference and ONNX Runtime library.
    pub backend: BackendOptions,
    /// Timed runs per client.
    pub runs: usize,
    /// Untimed runs first, per client.
    pub warmup: usize,
    /// Clients running at once, each in its own thread on the same backend (the server's workers).
    pub concurrency: usize,
    /// A photo to preprocess as the input.
    pub image: Option<PathBuf>,
    /// Also print tract's per-operator profile (runs of its own).
    pub profile: bool,
}

/// The result.
#[derive(Debug, Clone, Serialize)]
pub struct InferenceBenchReport {
    /// The model file.
    pub model: PathBuf,
    /// Input height x width.
    pub input_hw: [usize; 2],
    /// `tract` or `ort`.
    pub backend: &'static str,
    /// Threads per inference.
    pub threads: usize,
    /// Concurrent clients.
    pub concurrency: usize,
    /// Timed runs in all.
    pub runs: usize,
    /// Median time of one inference, ms.
    pub median_ms: f64,
    /// 95th percentile, ms.
    pub p95_ms: f64,
    /// Mean, ms.
    pub mean_ms: f64,
    /// Inferences per second over the timed window, all clients together.
    pub throughput_per_s: f64,
    /// Process CPU time (user + system, every thread) per timed inference, ms, from `/proc/self/stat` (Linux;
    /// 10 ms ticks over the whole window). On a shared machine this moves less than wall time.
    pub cpu_ms_per_run: Option<f64>,
    /// Time to parse the file, build the plans (or sessions) and run the warm-up inference, ms.
    pub build_ms: f64,
    /// tract's time per operator kind, when asked.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub profile: Option<crate::model::Profile>,
}

/// User + system CPU time of this process in ms (`/proc/self/stat` fields 14 and 15, at the kernel's usual
/// 100 ticks per second), or `None` where that file does not exist.
fn process_cpu_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name (field 2) may contain spaces; fields after it start after the last ')'.
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks * 10.0)
}

/// A fixed pseudo-random input in [-1, 1] (xorshift, seed 0).
fn synthetic_input(len: usize) -> Vec<f32> {
    let mut state: u32 = 0x9E37_79B9;
    (0..len)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state >> 8) as f32 / (1u32 << 23) as f32 - 1.0
        })
        .collect()
}

/// Runs the benchmark.
pub fn run(config: &InferenceBenchConfig) -> Result<InferenceBenchReport, Error> {
    if config.runs == 0 || config.concurrency == 0 {
        return Err(Error::InvalidRequest("--runs and --concurrency must be positive".into()));
    }
    let bytes = std::fs::read(&config.model).map_err(|e| Error::io(&config.model, e))?;
    if config.backend.kind == BackendKind::Tract {
        crate::model::set_inference_threads(config.backend.threads);
    }
    let start = Instant::now();
    if config.profile && config.backend.kind != BackendKind::Tract {
        return Err(Error::InvalidRequest("--profile is for the tract backend".into()));
    }
    let mut options = config.backend.clone();
    options.sessions = config.concurrency;
    // The scene model as the server builds it: one plan (dense) or two (sparse: image graph and head).
    let model = SceneModel::from_onnx_bytes(&bytes, &options)?;
    let build_ms = start.elapsed().as_secs_f64() * 1e3;
    let contract = &model.contract;
    if config.profile && contract.sparse.is_some() {
        return Err(Error::InvalidRequest("--profile is for dense scenes".into()));
    }
    let input = match &config.image {
        Some(path) => {
            let image_bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
            let image = crate::decode::decode_image(&image_bytes, &crate::decode::DecodeLimits::UNBOUNDED)?;
            // Intrinsics do not change the network's input; any valid camera will do.
            let (w, h) = (f64::from(image.width()), f64::from(image.height()));
            let camera = crate::geometry::Camera::pinhole(w, w, w / 2.0, h / 2.0)?;
            crate::model::preprocess(&image, &camera, contract)?.image_b1hw
        }
        None => synthetic_input(contract.input.height * contract.input.width * contract.input.channels),
    };
    let barrier = std::sync::Barrier::new(config.concurrency + 1);
    let cpu_before = std::cell::Cell::new(None);
    let (times_ms, window_s) = std::thread::scope(|scope| {
        let clients: Vec<_> = (0..config.concurrency)
            .map(|_| {
                scope.spawn(|| -> Result<(Vec<f64>, Instant, Instant), Error> {
                    let warm: Result<(), Error> =
                        (0..config.warmup).try_for_each(|_| model.correspondences(&input).map(drop));
                    // Every client reaches the barrier, even after a failed warm-up, so no thread waits forever.
                    barrier.wait();
                    warm?;
                    let first = Instant::now();
                    let mut times = Vec::with_capacity(config.runs);
                    for _ in 0..config.runs {
                        let t = Instant::now();
                        model.correspondences(&input)?;
                        times.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    Ok((times, first, Instant::now()))
                })
            })
            .collect();
        // The main thread passes the barrier with the clients, so the CPU clock starts when timing does.
        barrier.wait();
        cpu_before.set(process_cpu_ms());
        let mut all = Vec::new();
        let (mut begin, mut end): (Option<Instant>, Option<Instant>) = (None, None);
        for client in clients {
            let (times, first, last) =
                client.join().map_err(|_| Error::Internal("a benchmark client panicked".into()))??;
            all.extend(times);
            begin = Some(begin.map_or(first, |b| b.min(first)));
            end = Some(end.map_or(last, |e| e.max(last)));
        }
        let window = match (begin, end) {
            (Some(b), Some(e)) => e.duration_since(b).as_secs_f64(),
            _ => 0.0,
        };
        Ok::<_, Error>((all, window))
    })?;
    let cpu_ms_per_run = match (cpu_before.get(), process_cpu_ms()) {
        (Some(before), Some(after)) => Some((after - before) / times_ms.len() as f64),
        _ => None,
    };
    let mut sorted = times_ms.clone();
    sorted.sort_by(f64::total_cmp);
    let profile = if config.profile {
        let (proto, _) = read_onnx(&bytes)?;
        let tract = TractBackend::new(&proto, &dense_graph(contract))?;
        Some(tract.profile(&input, config.runs)?)
    } else {
        None
    };
    Ok(InferenceBenchReport {
        model: config.model.clone(),
        input_hw: [contract.input.height, contract.input.width],
        backend: config.backend.kind.as_str(),
        threads: config.backend.threads,
        concurrency: config.concurrency,
        runs: sorted.len(),
        median_ms: nearest_rank(&sorted, 0.5),
        p95_ms: nearest_rank(&sorted, 0.95),
        mean_ms: sorted.iter().sum::<f64>() / sorted.len() as f64,
        throughput_per_s: if window_s > 0.0 { sorted.len() as f64 / window_s } else { 0.0 },
        cpu_ms_per_run,
        build_ms,
        profile,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::float_cmp)] // nearest rank returns one of the samples, so equality is exact
    fn nearest_rank_percentiles() {
        let sorted: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(nearest_rank(&sorted, 0.5), 10.0);
        assert_eq!(nearest_rank(&sorted, 0.95), 19.0);
        assert_eq!(nearest_rank(&[3.0], 0.95), 3.0);
    }

    #[test]
    fn synthetic_input_is_fixed_and_in_range() {
        let a = synthetic_input(1000);
        assert_eq!(a, synthetic_input(1000));
        assert!(a.iter().all(|v| (-1.0..1.0).contains(v)));
        let mean = a.iter().sum::<f32>() / 1000.0;
        assert!(mean.abs() < 0.1, "{mean}");
    }
}
