//! The jobs table: every job's record in memory (a watch channel per job, which the events stream follows) and
//! on disk (`<jobs>/<id>/job.json`, replaced atomically at each change), the queue in acceptance order, the
//! cancel flags, and what a restart finds ([`Jobs::open`]).
//!
//! Folder layout: `<jobs>/<id>/{job.json, capture/, work/}`; an upload being received is `<jobs>/.incoming-*`.

use std::collections::{BTreeMap, VecDeque};
use std::fs;
use std::hash::{BuildHasher, RandomState};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{SystemTime, UNIX_EPOCH};

use tokio::sync::{Notify, watch};

use super::archive::{self, CaptureLimits};
use super::record::{CaptureSummary, JobError, JobId, JobParams, JobRecord, JobState};
use super::runner::JobRunner;
use crate::Error;

const RECORD_FILE: &str = "job.json";
const INCOMING_PREFIX: &str = ".incoming-";

#[derive(Debug)]
struct Slot {
    record: watch::Sender<JobRecord>,
    cancel: Arc<AtomicBool>,
}

/// The jobs of one server (see the module doc).
#[derive(Debug)]
pub struct Jobs {
    root: PathBuf,
    runner: Arc<dyn JobRunner>,
    table: Mutex<BTreeMap<JobId, Slot>>,
    queue: Mutex<VecDeque<JobId>>,
    queued: Notify,
    salt: RandomState,
    counter: AtomicU64,
    /// Set by [`Jobs::shut_down`]: no job starts or ends any more in this process.
    stopping: AtomicBool,
}

/// What the queue hands the worker that runs a job.
#[derive(Debug, Clone)]
pub struct StartedJob {
    /// The job.
    pub id: JobId,
    /// Its scene.
    pub scene: String,
    /// What it was asked.
    pub params: JobParams,
    /// The extracted capture.
    pub capture: PathBuf,
    /// Its work folder.
    pub work: PathBuf,
    /// Set by a cancel.
    pub cancel: Arc<AtomicBool>,
}

/// RFC 3339 UTC now.
pub fn now_rfc3339() -> String {
    crate::scene::rfc3339(SystemTime::now())
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic while holding the lock leaves plain data behind, still consistent enough to read and update.
    mutex.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Jobs {
    /// Opens (creating) the jobs folder `root` and reads every job in it. A job a previous server process left
    /// `running` or `validating` has its leftover run stopped, then goes back to `queued` as a new attempt, or
    /// to `failed` (`interrupted`) once it has had `max_attempts`. Uploads that were being received and job
    /// folders without a record (an upload cut off during its check) are removed.
    pub fn open(root: PathBuf, runner: Arc<dyn JobRunner>, max_attempts: u32) -> Result<Self, Error> {
        fs::create_dir_all(&root).map_err(|e| Error::io(&root, e))?;
        let jobs = Self {
            root,
            runner,
            table: Mutex::new(BTreeMap::new()),
            queue: Mutex::new(VecDeque::new()),
            queued: Notify::new(),
            salt: RandomState::new(),
            counter: AtomicU64::new(0),
            stopping: AtomicBool::new(false),
        };
        let entries = fs::read_dir(&jobs.root).map_err(|e| Error::io(&jobs.root, e))?;
        let mut found = Vec::new();
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let path = entry.path();
            if name.starts_with(INCOMING_PREFIX) {
                let _ = fs::remove_file(&path);
                continue;
            }
            let Ok(id) = JobId::parse(&name) else { continue };
            match fs::read(path.join(RECORD_FILE))
                .ok()
                .and_then(|b| serde_json::from_slice::<JobRecord>(&b).ok())
            {
                Some(record) if record.id == id => found.push(record),
                _ => {
                    tracing::warn!(job = %id, "job folder without a record (an upload cut off during its check): removed");
                    let _ = fs::remove_dir_all(&path);
                }
            }
        }
        found.sort_by(|a, b| a.id.cmp(&b.id));
        for mut record in found {
            if matches!(record.state, JobState::Running | JobState::Validating) {
                jobs.runner.stop_leftover(&jobs.work_dir(&record.id));
                if record.attempt < max_attempts {
                    record.events.push(format!(
                        "{}: the server stopped during attempt {} of {max_attempts}; queued again",
                        now_rfc3339(),
                        record.attempt
                    ));
                    record.state = JobState::Queued;
                    record.progress = None;
                } else {
                    record.state = JobState::Failed;
                    record.finished_at = Some(now_rfc3339());
                    record.error = Some(JobError {
                        code: "interrupted".into(),
                        message: format!(
                            "the server stopped during attempt {} of {max_attempts} (jobs_max_attempts)",
                            record.attempt
                        ),
                    });
                }
                jobs.persist(&record)?;
                tracing::info!(job = %record.id, state = record.state.label(), "job interrupted by a restart");
            }
            if record.state == JobState::Queued {
                lock(&jobs.queue).push_back(record.id.clone());
            }
            let (sender, _) = watch::channel(record.clone());
            lock(&jobs.table)
                .insert(record.id, Slot { record: sender, cancel: Arc::new(AtomicBool::new(false)) });
        }
        Ok(jobs)
    }

    fn job_dir(&self, id: &JobId) -> PathBuf {
        self.root.join(id.as_str())
    }

    fn work_dir(&self, id: &JobId) -> PathBuf {
        self.job_dir(id).join("work")
    }

    /// A fresh path in the jobs folder for an upload being received (removed by the next open if left).
    pub fn incoming_path(&self) -> PathBuf {
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        let salt = self.salt.hash_one((std::process::id(), n));
        self.root.join(format!("{INCOMING_PREFIX}{salt:016x}"))
    }

    fn persist(&self, record: &JobRecord) -> Result<(), Error> {
        let dir = self.job_dir(&record.id);
        let path = dir.join(RECORD_FILE);
        let partial = dir.join(format!("{RECORD_FILE}.partial"));
        let bytes = serde_json::to_vec_pretty(record).map_err(|e| Error::Internal(e.to_string()))?;
        fs::write(&partial, bytes).map_err(|e| Error::io(&partial, e))?;
        fs::rename(&partial, &path).map_err(|e| Error::io(&path, e))
    }

    /// Accepts a capture: extracts `archive` into a new job's folder under `limits`, has the runner check it,
    /// and queues the job. A refused capture leaves no job folder behind (the archive is the caller's).
    pub fn accept(
        &self,
        scene: &str,
        params: JobParams,
        archive: &Path,
        limits: &CaptureLimits,
    ) -> Result<JobRecord, Error> {
        let archive_bytes = fs::metadata(archive).map_err(|e| Error::io(archive, e))?.len();
        let unix_ms = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0);
        let salt = self.salt.hash_one((unix_ms, self.counter.fetch_add(1, Ordering::Relaxed))) as u32;
        let id = JobId::new(unix_ms, salt);
        let dir = self.job_dir(&id);
        fs::create_dir(&dir).map_err(|e| Error::io(&dir, e))?;
        let accepted = (|| {
            let capture = dir.join("capture");
            let extracted = archive::extract(archive, &capture, limits)?;
            let work = dir.join("work");
            fs::create_dir(&work).map_err(|e| Error::io(&work, e))?;
            let checked = self.runner.check(&capture, &work, &params)?;
            let record = JobRecord {
                id: id.clone(),
                scene: scene.to_owned(),
                state: JobState::Queued,
                params,
                capture: CaptureSummary {
                    layout: checked.layout,
                    frames: checked.frames,
                    mapping_frames: checked.mapping_frames,
                    heldout_frames: checked.heldout_frames,
                    archive_bytes,
                    extracted,
                },
                attempt: 0,
                created_at: now_rfc3339(),
                started_at: None,
                finished_at: None,
                progress: None,
                accuracy: None,
                sha256: None,
                error: None,
                events: Vec::new(),
            };
            self.persist(&record)?;
            Ok(record)
        })();
        match accepted {
            Ok(record) => {
                let (sender, _) = watch::channel(record.clone());
                lock(&self.table)
                    .insert(id.clone(), Slot { record: sender, cancel: Arc::new(AtomicBool::new(false)) });
                lock(&self.queue).push_back(id);
                self.queued.notify_one();
                Ok(record)
            }
            Err(error) => {
                let _ = fs::remove_dir_all(&dir);
                Err(error)
            }
        }
    }

    /// Every job, oldest first.
    pub fn list(&self) -> Vec<JobRecord> {
        lock(&self.table).values().map(|slot| slot.record.borrow().clone()).collect()
    }

    /// One job.
    pub fn get(&self, id: &JobId) -> Result<JobRecord, Error> {
        Ok(self.subscribe(id)?.borrow().clone())
    }

    /// A receiver of the job's record at each change.
    pub fn subscribe(&self, id: &JobId) -> Result<watch::Receiver<JobRecord>, Error> {
        lock(&self.table)
            .get(id)
            .map(|slot| slot.record.subscribe())
            .ok_or_else(|| Error::JobNotFound(id.to_string()))
    }

    /// Changes a job's record, keeps it on disk and tells its subscribers.
    pub fn update(&self, id: &JobId, change: impl FnOnce(&mut JobRecord)) -> Result<JobRecord, Error> {
        let table = lock(&self.table);
        let slot = table.get(id).ok_or_else(|| Error::JobNotFound(id.to_string()))?;
        let mut record = slot.record.borrow().clone();
        change(&mut record);
        self.persist(&record)?;
        slot.record.send_replace(record.clone());
        Ok(record)
    }

    /// Ends a job in a final state, with the SHA-256 of the file it registered (`done`) or why it failed.
    pub fn finish(
        &self,
        id: &JobId,
        state: JobState,
        sha256: Option<String>,
        error: Option<JobError>,
    ) -> Result<JobRecord, Error> {
        self.update(id, |record| {
            record.state = state;
            record.finished_at = Some(now_rfc3339());
            record.sha256 = sha256;
            record.error = error;
        })
    }

    /// Waits for the next queued job and marks it `running` (a new attempt).
    pub async fn next(&self) -> StartedJob {
        loop {
            let waiting = self.queued.notified();
            let next = lock(&self.queue).pop_front();
            if let Some(id) = next {
                match self.start(&id) {
                    Ok(Some(job)) => return job,
                    Ok(None) => continue, // cancelled while queued
                    Err(error) => {
                        tracing::error!(job = %id, %error, "job not started");
                        continue;
                    }
                }
            }
            waiting.await;
        }
    }

    fn start(&self, id: &JobId) -> Result<Option<StartedJob>, Error> {
        if self.is_stopping() {
            return Ok(None);
        }
        let cancel = match lock(&self.table).get(id) {
            Some(slot) if slot.record.borrow().state == JobState::Queued => slot.cancel.clone(),
            _ => return Ok(None),
        };
        let record = self.update(id, |record| {
            record.state = JobState::Running;
            record.attempt += 1;
            record.started_at = Some(now_rfc3339());
            record.progress = None;
        })?;
        let dir = self.job_dir(id);
        Ok(Some(StartedJob {
            id: id.clone(),
            scene: record.scene,
            params: record.params,
            capture: dir.join("capture"),
            work: dir.join("work"),
            cancel,
        }))
    }

    /// Cancels a job: a queued one at once, a running one by its flag (the worker stops the run and ends it
    /// `cancelled`). Returns the record as it is now.
    pub fn cancel(&self, id: &JobId) -> Result<JobRecord, Error> {
        let (state, cancel) = {
            let table = lock(&self.table);
            let slot = table.get(id).ok_or_else(|| Error::JobNotFound(id.to_string()))?;
            let state = slot.record.borrow().state;
            (state, slot.cancel.clone())
        };
        match state {
            JobState::Queued => {
                lock(&self.queue).retain(|queued| queued != id);
                self.finish(id, JobState::Cancelled, None, None)
            }
            JobState::Running | JobState::Validating => {
                cancel.store(true, Ordering::SeqCst);
                self.get(id)
            }
            ended => Err(Error::JobEnded { id: id.to_string(), state: ended.label() }),
        }
    }

    /// The server is shutting down (SIGTERM): every running job is put back to `queued` on disk with its attempt
    /// given back (a deploy is not a crash), and its run is stopped through its cancel flag (the runner's
    /// SIGTERM, then SIGKILL after 5 s; the runtime waits for that before the process exits). From now on no job
    /// starts, and the end of a stopped run is not recorded ([`Jobs::is_stopping`]).
    pub fn shut_down(&self) {
        self.stopping.store(true, Ordering::SeqCst);
        let running: Vec<(JobId, Arc<AtomicBool>)> = lock(&self.table)
            .iter()
            .filter(|(_, slot)| {
                matches!(slot.record.borrow().state, JobState::Running | JobState::Validating)
            })
            .map(|(id, slot)| (id.clone(), slot.cancel.clone()))
            .collect();
        for (id, cancel) in running {
            let requeued = self.update(&id, |record| {
                record.events.push(format!(
                    "{}: the server shut down during attempt {}; queued again for its next start",
                    now_rfc3339(),
                    record.attempt
                ));
                record.state = JobState::Queued;
                record.attempt = record.attempt.saturating_sub(1);
                record.progress = None;
            });
            cancel.store(true, Ordering::SeqCst);
            match requeued {
                Ok(_) => tracing::info!(job = %id, "job stopped by the shutdown; queued for the next start"),
                Err(error) => tracing::error!(job = %id, %error, "job stopped by the shutdown not recorded"),
            }
        }
    }

    /// Whether [`Jobs::shut_down`] was called.
    pub fn is_stopping(&self) -> bool {
        self.stopping.load(Ordering::SeqCst)
    }

    /// The runner.
    pub fn runner(&self) -> &Arc<dyn JobRunner> {
        &self.runner
    }

    /// Jobs per active state, for the `ascore_jobs` gauge.
    pub fn active_counts(&self) -> [(JobState, usize); 3] {
        let table = lock(&self.table);
        [JobState::Queued, JobState::Running, JobState::Validating]
            .map(|state| (state, table.values().filter(|slot| slot.record.borrow().state == state).count()))
    }
}
