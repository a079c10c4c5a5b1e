//! A job's record: its id, state, parameters, progress and outcome, as kept in `<jobs>/<id>/job.json` and as the
//! API shows it. The state machine: `queued -> running -> validating -> done`, with `failed` reachable from every
//! non-final state and `cancelled` from `queued` and `running`; a server restart puts an interrupted `running` or
//! `validating` job back to `queued` (a new attempt) or ends it `failed` with the reason.

use std::fmt;

use serde::{Deserialize, Serialize};

use super::archive::ExtractStats;
use crate::Error;

/// A job id: `job-` then 13 decimal digits of Unix milliseconds, `-` and 8 hex digits (so ids sort by creation
/// and are safe as folder names).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct JobId(String);

impl JobId {
    /// A new id for a job created at `unix_ms` with the random `salt`.
    pub fn new(unix_ms: u64, salt: u32) -> Self {
        Self(format!("job-{unix_ms:013}-{salt:08x}"))
    }

    /// Checks an id given by a client; anything else is `job_not_found` (no such job can exist).
    pub fn parse(text: &str) -> Result<Self, Error> {
        let parts: Vec<&str> = text.split('-').collect();
        let valid = matches!(parts.as_slice(), ["job", ms, salt]
            if ms.len() == 13 && ms.bytes().all(|b| b.is_ascii_digit())
                && salt.len() == 8 && salt.bytes().all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase()));
        if valid { Ok(Self(text.to_owned())) } else { Err(Error::JobNotFound(text.to_owned())) }
    }

    /// The id as text.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for JobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// Where a job is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Accepted, waiting for a place (`jobs_concurrency`).
    Queued,
    /// The mapping runs.
    Running,
    /// The mapping ended; its scene file's held-out accuracy is checked and the file registered.
    Validating,
    /// Registered: the scene serves.
    Done,
    /// Ended without a scene (`error` says why); the scene that served before still does.
    Failed,
    /// Stopped by `DELETE /v1/jobs/{job}`; the scene that served before still does.
    Cancelled,
}

impl JobState {
    /// The state's name as the API spells it.
    pub fn label(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Validating => "validating",
            Self::Done => "done",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    /// Whether the job has ended.
    pub fn is_final(self) -> bool {
        matches!(self, Self::Done | Self::Failed | Self::Cancelled)
    }
}

/// How a job maps its capture (the trainer's `map --method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum MappingMethod {
    /// Frozen-feature lookup (issue 22): no training, a minute for hundreds of frames. The default.
    Lookup,
    /// A-SCoRe's head trained on the frozen encoder for `minutes` (issue 12).
    Regression,
}

impl MappingMethod {
    /// The trainer's name for it.
    pub fn label(self) -> &'static str {
        match self {
            Self::Lookup => "lookup",
            Self::Regression => "regression",
        }
    }
}

/// What a job was asked to do (the query of `POST /v1/scenes/{scene}/captures`, with the server's defaults).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JobParams {
    /// The mapping method.
    pub method: MappingMethod,
    /// Regression only: the training budget in minutes (default: the trainer's, 15).
    pub minutes: Option<f64>,
    /// Share of held-out frames within 10 cm / 5 deg the scene needs to be registered, percent.
    pub min_accuracy_pct: f64,
    /// Mapping frames this near a held-out frame (in frame numbers) are left out, so that the held-out
    /// frames measure places the scene did not see (the trainer's `--holdout-gap`, default 20).
    pub holdout_gap: u32,
}

/// What the trainer's check found in a capture, with what the extraction wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CaptureSummary {
    /// The layout the trainer read (`flat`, `7scenes`, `dsacstar`, `colmap`, `transforms`).
    pub layout: String,
    /// Frames in the capture.
    pub frames: usize,
    /// Frames the scene is mapped from.
    pub mapping_frames: usize,
    /// Frames held out to measure the scene.
    pub heldout_frames: usize,
    /// Bytes of the archive as uploaded.
    pub archive_bytes: u64,
    /// What the archive expanded to.
    pub extracted: ExtractStats,
}

/// The last progress line of a running mapping (the trainer's `--progress-jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Progress {
    /// `encode` (frames through the encoder) or `train` (regression's training).
    pub stage: String,
    /// Done so far: frames, or seconds or steps of training.
    pub done: f64,
    /// Of this many.
    pub total: f64,
    /// Training step, while training.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub iteration: Option<u64>,
    /// Training loss in metres, while training.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_m: Option<f64>,
    /// Seconds of training left, with a time budget.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eta_s: Option<f64>,
}

/// Why a job failed: a stable code and the message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JobError {
    /// `mapping_failed` (the trainer stopped with an error), `time_budget` (`jobs_time_budget_s`),
    /// `below_min_accuracy`, `interrupted` (the server stopped during the last allowed attempt), or the code of
    /// the registration's error (`invalid_model`, ...).
    pub code: String,
    /// What happened.
    pub message: String,
}

/// One job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JobRecord {
    /// Job id.
    pub id: JobId,
    /// The scene it maps and registers.
    pub scene: String,
    /// Where it is.
    pub state: JobState,
    /// What it was asked.
    pub params: JobParams,
    /// The capture it maps.
    pub capture: CaptureSummary,
    /// Runs started so far (a restart of the server during a run starts another, up to `jobs_max_attempts`).
    pub attempt: u32,
    /// When it was accepted, RFC 3339 UTC.
    pub created_at: String,
    /// When its last run started.
    pub started_at: Option<String>,
    /// When it ended.
    pub finished_at: Option<String>,
    /// The last progress line of the running mapping.
    pub progress: Option<Progress>,
    /// The held-out accuracy recorded in the scene file's contract (`accuracy`), once the mapping ended.
    #[schema(value_type = Option<Object>)]
    pub accuracy: Option<serde_json::Value>,
    /// SHA-256 of the scene file registered (state `done`).
    pub sha256: Option<String>,
    /// Why it failed (state `failed`).
    pub error: Option<JobError>,
    /// Notes on the way (a restart, a cancel), oldest first.
    #[serde(default)]
    pub events: Vec<String>,
}

impl utoipa::PartialSchema for JobId {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .description(Some("Job id: `job-<13-digit Unix ms>-<8 hex digits>`"))
            .into()
    }
}

impl utoipa::ToSchema for JobId {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip_and_nothing_else_parses() {
        let id = JobId::new(1_765_000_000_123, 0xdead_beef);
        assert_eq!(id.as_str(), "job-1765000000123-deadbeef");
        assert_eq!(JobId::parse(id.as_str()).expect("a made id parses"), id);
        for bad in ["job-1-2", "../job", "job-1765000000123-DEADBEEF", "job-1765000000123-deadbeef-x", ""] {
            assert_eq!(JobId::parse(bad).expect_err("refused").code(), "job_not_found", "{bad}");
        }
    }

    #[test]
    fn final_states() {
        let ended: Vec<_> = [
            JobState::Queued,
            JobState::Running,
            JobState::Validating,
            JobState::Done,
            JobState::Failed,
            JobState::Cancelled,
        ]
        .into_iter()
        .filter(|s| s.is_final())
        .map(JobState::label)
        .collect();
        assert_eq!(ended, ["done", "failed", "cancelled"]);
    }
}
