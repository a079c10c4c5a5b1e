//! Capture jobs (issue 17): a capture archive uploaded over HTTP becomes a scene. This module owns the archive's
//! checked extraction ([`archive`]), the job record and its states ([`record`]), the jobs table with its queue,
//! files and restart recovery ([`queue`]), and the worker seam with the local trainer process ([`runner`]). The
//! service (`service::jobs`) runs the queue and registers a job's scene through the same path as an upload.

pub mod archive;
pub mod queue;
pub mod record;
pub mod runner;

pub use archive::{CaptureLimits, ExtractStats};
pub use queue::{Jobs, StartedJob};
pub use record::{CaptureSummary, JobError, JobId, JobParams, JobRecord, JobState, MappingMethod, Progress};
pub use runner::{JobRunner, LocalTrainer, RunFailure, RunSpec};
