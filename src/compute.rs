//! The only gateway from the async executor to CPU work: a bounded set of blocking workers.
//!
//! `workers` jobs run at once on tokio's blocking threads; up to `queue_depth` more wait for a worker. A job
//! beyond that is refused at once with [`Error::Overloaded`] (HTTP 503 with Retry-After), so overload never
//! grows memory. A job's permit lives as long as the work, even when the request that started it gave up (a
//! timed-out query still occupies its worker until the pipeline returns).

use std::sync::Arc;

use prometheus::IntGauge;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::Error;
use crate::metrics::Metrics;

/// Bounded blocking pool.
#[derive(Debug, Clone)]
pub struct ComputePool {
    workers: Arc<Semaphore>,
    admission: Arc<Semaphore>,
    retry_after_s: u64,
    metrics: Metrics,
}

impl ComputePool {
    /// `workers` concurrent jobs, `queue_depth` waiting ones; refusals advise `retry_after_s`.
    pub fn new(workers: usize, queue_depth: usize, retry_after_s: u64, metrics: Metrics) -> Self {
        Self {
            workers: Arc::new(Semaphore::new(workers)),
            admission: Arc::new(Semaphore::new(workers + queue_depth)),
            retry_after_s,
            metrics,
        }
    }

    /// Takes a place (a worker or a queue slot), or refuses at once when all are taken. The HTTP handlers admit
    /// after the request body has arrived, so that a slow client holds no place.
    pub fn admit(&self) -> Result<Admission, Error> {
        let place = self
            .admission
            .clone()
            .try_acquire_owned()
            .map_err(|_| Error::Overloaded { retry_after_s: self.retry_after_s })?;
        Ok(Admission { place, workers: self.workers.clone(), metrics: self.metrics.clone() })
    }

    /// Whether every place (workers and queue) is taken: an [`admit`](Self::admit) now would be refused.
    pub fn is_full(&self) -> bool {
        self.admission.available_permits() == 0
    }

    /// Admits and runs `job` (see [`Admission::run`]).
    pub async fn run<T: Send + 'static>(&self, job: impl FnOnce() -> T + Send + 'static) -> Result<T, Error> {
        self.admit()?.run(job).await
    }
}

/// A place in the pool, held from admission until the job ends.
#[derive(Debug)]
pub struct Admission {
    place: OwnedSemaphorePermit,
    workers: Arc<Semaphore>,
    metrics: Metrics,
}

impl Admission {
    /// Waits for a worker and runs `job` on a blocking thread.
    pub async fn run<T: Send + 'static>(self, job: impl FnOnce() -> T + Send + 'static) -> Result<T, Error> {
        let queued = GaugeGuard::inc(&self.metrics.queue_depth);
        let worker = self.workers.clone().acquire_owned().await;
        drop(queued);
        let worker = worker.map_err(|_| Error::Internal("compute pool closed".into()))?;
        let place = self.place;
        tokio::task::spawn_blocking(move || {
            let _held = (place, worker);
            job()
        })
        .await
        .map_err(|e| Error::Internal(format!("a worker failed: {e}")))
    }
}

/// Increments a gauge and decrements it when dropped, also when the waiting future is cancelled.
pub struct GaugeGuard(IntGauge);

impl GaugeGuard {
    /// Increments `gauge`.
    pub fn inc(gauge: &IntGauge) -> Self {
        gauge.inc();
        Self(gauge.clone())
    }
}

impl Drop for GaugeGuard {
    fn drop(&mut self) {
        self.0.dec();
    }
}
