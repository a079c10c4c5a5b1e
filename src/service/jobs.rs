//! Capture jobs as the service runs them (issue 17): accepting a capture (authorization, parameters, the checked
//! extraction and the trainer's check), the queue's loop, and one job from its run to its registration, which
//! goes through [`Service::register`], the path of `PUT /v1/scenes/{scene}` (contract, warm-up, atomic swap), and
//! only when the scene file's held-out accuracy reaches the job's minimum. Metrics: `ascore_jobs{state}`,
//! `ascore_jobs_total{outcome}`, `ascore_job_duration_seconds{outcome}`.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::mpsc;

use super::{Scope, Service};
use crate::Error;
use crate::jobs::runner::RunFailure;
use crate::jobs::{
    JobError, JobId, JobParams, JobRecord, JobState, Jobs, MappingMethod, RunSpec, StartedJob,
};
use crate::scene::SceneId;

/// The capture query as the transport read it, before validation.
#[derive(Debug, Clone, Default)]
pub struct CaptureRequest {
    /// `lookup` (default) or `regression`.
    pub method: Option<String>,
    /// Regression's training budget in minutes.
    pub minutes: Option<f64>,
    /// The job's minimum share of held-out frames within 10 cm / 5 deg, percent.
    pub min_accuracy_pct: Option<f64>,
    /// The trainer's `--holdout-gap` in frame numbers.
    pub holdout_gap: Option<u32>,
}

/// A capture archive being received: [`CaptureFile::write`] each piece, then [`Service::submit_capture`]; dropped
/// before that (a refusal, a timeout, a client gone), the file is removed. It holds one of the
/// `max_concurrent_uploads` places until the capture is accepted or refused.
#[derive(Debug)]
pub struct CaptureFile {
    _place: super::UploadPlace,
    path: PathBuf,
    file: Option<tokio::fs::File>,
    received: u64,
    limit_bytes: u64,
}

impl CaptureFile {
    /// Appends `data`; `body_too_large` past `capture_max_bytes`, before anything more is written.
    pub async fn write(&mut self, data: &[u8]) -> Result<(), Error> {
        use tokio::io::AsyncWriteExt;
        self.received += data.len() as u64;
        if self.received > self.limit_bytes {
            return Err(Error::BodyTooLarge {
                limit_bytes: usize::try_from(self.limit_bytes).unwrap_or(usize::MAX),
            });
        }
        let file = self.file.as_mut().ok_or_else(|| Error::Internal("capture file already closed".into()))?;
        file.write_all(data).await.map_err(|e| Error::io(&self.path, e))
    }

    /// The bound on the whole archive, in bytes.
    pub fn limit_bytes(&self) -> u64 {
        self.limit_bytes
    }

    /// Flushes and closes the file.
    async fn close(&mut self) -> Result<(), Error> {
        use tokio::io::AsyncWriteExt;
        if let Some(mut file) = self.file.take() {
            file.flush().await.map_err(|e| Error::io(&self.path, e))?;
        }
        Ok(())
    }
}

impl Drop for CaptureFile {
    fn drop(&mut self) {
        // Whatever happened, the archive does not stay: `Jobs::accept` extracts what it keeps.
        let _ = std::fs::remove_file(&self.path);
    }
}

/// The trainer's default `--holdout-gap`: 20 frames (two thirds of a second at 30 Hz) between what maps and
/// what measures.
const DEFAULT_HOLDOUT_GAP: u32 = 20;

impl Service {
    fn jobs_table(&self) -> Result<&Arc<Jobs>, Error> {
        self.jobs.as_ref().ok_or(Error::CapturesDisabled)
    }

    /// The admin token, the scene id and the job parameters of a capture upload, checked before its body is read.
    pub fn authorize_capture(
        &self,
        token: Option<&str>,
        scene: &str,
        request: CaptureRequest,
    ) -> Result<(SceneId, JobParams), Error> {
        self.authorize(Scope::Admin, token)?;
        self.jobs_table()?;
        let scene = SceneId::parse(scene)?;
        let method = match request.method.as_deref().unwrap_or("lookup") {
            "lookup" => MappingMethod::Lookup,
            "regression" => MappingMethod::Regression,
            other => {
                return Err(Error::InvalidRequest(format!("method {other:?}: use lookup or regression")));
            }
        };
        if let Some(minutes) = request.minutes {
            if method != MappingMethod::Regression {
                return Err(Error::InvalidRequest("minutes is the budget of method=regression".into()));
            }
            if !(minutes.is_finite() && minutes > 0.0) {
                return Err(Error::InvalidRequest(format!("minutes must be positive, got {minutes}")));
            }
            let budget_minutes = self.config.jobs.time_budget.as_secs_f64() / 60.0;
            if minutes > budget_minutes {
                return Err(Error::InvalidRequest(format!(
                    "minutes {minutes} is more than the server's job time budget of {budget_minutes} minutes"
                )));
            }
        }
        let min_accuracy_pct = request.min_accuracy_pct.unwrap_or(self.config.jobs.min_accuracy_pct);
        if !(0.0..=100.0).contains(&min_accuracy_pct) {
            return Err(Error::InvalidRequest(format!(
                "min_accuracy_pct must be in [0, 100], got {min_accuracy_pct}"
            )));
        }
        let params = JobParams {
            method,
            minutes: request.minutes,
            min_accuracy_pct,
            holdout_gap: request.holdout_gap.unwrap_or(DEFAULT_HOLDOUT_GAP),
        };
        Ok((scene, params))
    }

    /// A file in the jobs folder for a capture's archive as it arrives (HTTP's body, gRPC's chunks), bounded by
    /// `capture_max_bytes`; removed unless it is handed to [`Service::submit_capture`]. Captures share the
    /// `max_concurrent_uploads` places with scene uploads, which bounds the disk that archives being received take
    /// to that many times `capture_max_bytes`; one waits for its place (a second app uploading at the same moment
    /// is queued, not refused) for at most `upload_timeout_ms`, then `overloaded`.
    pub async fn capture_file(&self) -> Result<CaptureFile, Error> {
        let jobs = self.jobs_table()?;
        let place = tokio::time::timeout(self.config.transport.upload_timeout, self.upload_place_wait())
            .await
            .map_err(|_| Error::Overloaded { retry_after_s: self.config.retry_after_s })?;
        let path = jobs.incoming_path();
        let file = tokio::fs::File::create(&path).await.map_err(|e| Error::io(&path, e))?;
        let limit_bytes = self.config.jobs.limits.max_archive_bytes;
        Ok(CaptureFile { _place: place, path, file: Some(file), received: 0, limit_bytes })
    }

    /// Accepts the capture received in `archive` (removed whatever happens): extraction, the trainer's check,
    /// then the job is queued. A refusal (`invalid_capture`) leaves nothing in the jobs folder.
    pub async fn submit_capture(
        &self,
        scene: SceneId,
        params: JobParams,
        mut archive: CaptureFile,
    ) -> Result<JobRecord, Error> {
        archive.close().await?;
        let jobs = self.jobs_table()?.clone();
        let limits = self.config.jobs.limits;
        let accepted = tokio::task::spawn_blocking(move || {
            let accepted = jobs.accept(scene.as_str(), params, &archive.path, &limits);
            drop(archive);
            accepted
        })
        .await
        .map_err(|e| Error::Internal(format!("capture check panicked: {e}")))?;
        match &accepted {
            Ok(record) => {
                tracing::info!(job = %record.id, scene = record.scene, frames = record.capture.frames, "capture accepted");
                self.record_job_counts();
            }
            Err(error) => {
                self.metrics.jobs_total.with_label_values(&["rejected"]).inc();
                tracing::info!(code = error.code(), %error, "capture refused");
            }
        }
        accepted
    }

    /// Every job, oldest first.
    pub fn jobs(&self, token: Option<&str>) -> Result<Vec<JobRecord>, Error> {
        self.authorize(Scope::Admin, token)?;
        Ok(self.jobs_table()?.list())
    }

    /// One job.
    pub fn job(&self, token: Option<&str>, id: &str) -> Result<JobRecord, Error> {
        self.authorize(Scope::Admin, token)?;
        self.jobs_table()?.get(&JobId::parse(id)?)
    }

    /// The job's record now and at each change, ending after a final one (HTTP's events, gRPC's `Watch`): a
    /// task forwards the changes and stops when the job has ended or the receiver is dropped (a client gone).
    pub fn follow_job(&self, token: Option<&str>, id: &str) -> Result<mpsc::Receiver<JobRecord>, Error> {
        self.authorize(Scope::Admin, token)?;
        let mut updates = self.jobs_table()?.subscribe(&JobId::parse(id)?)?;
        let (sender, receiver) = mpsc::channel(16);
        tokio::spawn(async move {
            loop {
                let record = updates.borrow_and_update().clone();
                let ended = record.state.is_final();
                if sender.send(record).await.is_err() || ended {
                    return;
                }
                tokio::select! {
                    changed = updates.changed() => if changed.is_err() { return },
                    // A client gone away between two changes (a long training) frees its task at once.
                    () = sender.closed() => return,
                }
            }
        });
        Ok(receiver)
    }

    /// Cancels a job and waits (at most `CANCEL_WAIT`) until a running one has stopped; the record then.
    pub async fn cancel_job(&self, token: Option<&str>, id: &str) -> Result<JobRecord, Error> {
        self.authorize(Scope::Admin, token)?;
        let jobs = self.jobs_table()?;
        let id = JobId::parse(id)?;
        let now = jobs.cancel(&id)?;
        self.record_job_counts();
        if now.state.is_final() {
            self.metrics.jobs_total.with_label_values(&["cancelled"]).inc();
            return Ok(now);
        }
        let mut updates = jobs.subscribe(&id)?;
        // The run's process gets its SIGTERM grace (5 s) and a poll; past that the answer says "still running".
        let _ = tokio::time::timeout(CANCEL_WAIT, updates.wait_for(|record| record.state.is_final())).await;
        jobs.get(&id)
    }

    /// Runs queued jobs, `jobs_concurrency` at once, until the process ends.
    pub async fn run_jobs(self) {
        let Some(jobs) = self.jobs.clone() else { return };
        let places = Arc::new(tokio::sync::Semaphore::new(self.config.jobs.concurrency));
        self.record_job_counts();
        loop {
            let Ok(place) = places.clone().acquire_owned().await else { return };
            let job = jobs.next().await;
            self.record_job_counts();
            let service = self.clone();
            tokio::spawn(async move {
                service.run_job(job).await;
                drop(place);
            });
        }
    }

    async fn run_job(&self, job: StartedJob) {
        let jobs = self.jobs.clone().expect("run_jobs runs only with jobs");
        let started = Instant::now();
        tracing::info!(job = %job.id, scene = job.scene, method = job.params.method.label(), "job started");
        let outcome = self.map_and_register(&jobs, &job).await;
        if jobs.is_stopping() && outcome.is_err() {
            // Stopped by the shutdown: the record already says `queued` for the next start.
            return;
        }
        let (state, sha256, error) = match outcome {
            Ok(sha256) => (JobState::Done, Some(sha256), None),
            Err(None) => (JobState::Cancelled, None, None),
            Err(Some(error)) => (JobState::Failed, None, Some(error)),
        };
        let label = state.label();
        match jobs.finish(&job.id, state, sha256, error.clone()) {
            Ok(_) => {}
            Err(e) => tracing::error!(job = %job.id, %e, "job's end not recorded"),
        }
        self.metrics.jobs_total.with_label_values(&[label]).inc();
        self.metrics.job_seconds.with_label_values(&[label]).observe(started.elapsed().as_secs_f64());
        self.record_job_counts();
        match error {
            None => tracing::info!(job = %job.id, scene = job.scene, state = label, "job ended"),
            Some(e) => {
                tracing::warn!(job = %job.id, scene = job.scene, code = e.code, message = e.message, "job failed")
            }
        }
    }

    /// The run, the accuracy gate and the registration: the registered file's SHA-256, or `None` when cancelled,
    /// or why it failed.
    async fn map_and_register(&self, jobs: &Arc<Jobs>, job: &StartedJob) -> Result<String, Option<JobError>> {
        let fail = |code: &str, message: String| Some(JobError { code: code.into(), message });
        let runner = jobs.runner().clone();
        let (table, id, run_job) = (jobs.clone(), job.id.clone(), job.clone());
        let time_budget = self.config.jobs.time_budget;
        let scene_file = tokio::task::spawn_blocking(move || {
            let spec = RunSpec {
                capture: &run_job.capture,
                work: &run_job.work,
                params: &run_job.params,
                time_budget,
            };
            // At most one record change per PROGRESS_EVERY (each is a write of job.json and an event), and
            // always the line that completes a stage.
            let mut last: Option<Instant> = None;
            let mut on_progress = |progress: crate::jobs::Progress| {
                let stage_done = progress.done >= progress.total;
                if stage_done || last.is_none_or(|t| t.elapsed() >= PROGRESS_EVERY) {
                    last = Some(Instant::now());
                    let _ = table.update(&id, |record| record.progress = Some(progress));
                }
            };
            runner.run(&spec, &run_job.cancel, &mut on_progress)
        })
        .await
        .map_err(|e| fail("internal", format!("the run panicked: {e}")))?
        .map_err(|failure| match failure {
            RunFailure::Cancelled => None,
            RunFailure::TimeBudget(budget) => fail(
                "time_budget",
                format!(
                    "the mapping ran past the job time budget of {} s (jobs_time_budget_s)",
                    budget.as_secs()
                ),
            ),
            RunFailure::Failed(message) => fail("mapping_failed", message),
        })?;
        let _ = jobs.update(&job.id, |record| record.state = JobState::Validating);
        self.record_job_counts();
        let bytes = tokio::fs::read(&scene_file)
            .await
            .map_err(|e| fail("io_error", format!("{}: {e}", scene_file.display())))?;
        let accuracy = crate::model::read_onnx(&bytes)
            .map_err(|e| fail(e.code(), e.to_string()))?
            .1
            .raw
            .get("accuracy")
            .cloned()
            .unwrap_or(serde_json::Value::Null);
        let _ = jobs.update(&job.id, |record| record.accuracy = Some(accuracy.clone()));
        let reached = accuracy.get("pct_10cm_5deg").and_then(serde_json::Value::as_f64);
        let held_out =
            accuracy.get("source").and_then(serde_json::Value::as_str) == Some("held-out frames of this run");
        match reached {
            Some(pct) if held_out && pct >= job.params.min_accuracy_pct => {}
            _ => {
                return Err(fail(
                    "below_min_accuracy",
                    format!(
                        "{} of the held-out frames are within 10 cm / 5 deg, under the job's minimum of {} %; the \
                         scene is not registered",
                        reached.map_or("none".into(), |p| format!("{p:.1} %")),
                        job.params.min_accuracy_pct
                    ),
                ));
            }
        }
        if job.cancel.load(std::sync::atomic::Ordering::SeqCst) {
            return Err(None);
        }
        let scene = SceneId::parse(&job.scene).map_err(|e| fail(e.code(), e.to_string()))?;
        let place = self.upload_place_wait().await;
        let (entry, _) =
            self.register(place, scene, bytes).await.map_err(|e| fail(e.code(), e.to_string()))?;
        Ok(entry.info.sha256)
    }

    fn record_job_counts(&self) {
        if let Some(jobs) = &self.jobs {
            for (state, count) in jobs.active_counts() {
                self.metrics.jobs.with_label_values(&[state.label()]).set(count as i64);
            }
        }
    }
}

/// The most often a running job's progress changes its record.
const PROGRESS_EVERY: std::time::Duration = std::time::Duration::from_millis(500);

/// How long `DELETE /v1/jobs/{job}` waits for a running job to stop.
const CANCEL_WAIT: std::time::Duration = std::time::Duration::from_secs(10);
