//! `ascore.v1.Jobs` (issue 17): `SubmitCapture` (a client stream of archive chunks, the first naming the scene
//! and the parameters, then checked and queued as HTTP's `POST /v1/scenes/{scene}/captures`), `List`, `Get`,
//! `Watch` (a server stream of the job at each change, ending after a final state) and `Cancel`.

use std::pin::Pin;

use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use super::proto::{self, jobs_server};
use super::{bearer, status::counted};
use crate::Error;
use crate::jobs::JobRecord;
use crate::service::{CaptureFile, CaptureRequest, Service};

/// The service's handlers.
#[derive(Debug, Clone)]
pub struct Jobs {
    service: Service,
}

impl Jobs {
    pub fn new(service: Service) -> Self {
        Self { service }
    }

    fn refuse(&self, error: Error) -> Status {
        counted(&self.service.metrics, error)
    }
}

/// A job record as `ascore.v1.Job`: the fields clients branch on, and the whole record as HTTP's JSON.
fn job(record: &JobRecord) -> proto::Job {
    proto::Job {
        id: record.id.to_string(),
        scene: record.scene.clone(),
        state: record.state.label().to_owned(),
        attempt: record.attempt,
        progress: record.progress.as_ref().map(|p| proto::JobProgress {
            stage: p.stage.clone(),
            done: p.done,
            total: p.total,
            iteration: p.iteration,
            loss_m: p.loss_m,
            eta_s: p.eta_s,
        }),
        sha256: record.sha256.clone().unwrap_or_default(),
        error: record
            .error
            .as_ref()
            .map(|e| proto::JobError { code: e.code.clone(), message: e.message.clone() }),
        record_json: serde_json::to_string(record).unwrap_or_default(),
    }
}

/// Writes the chunks after the first into `capture`, within `upload_timeout_ms`.
async fn receive(
    service: &Service,
    capture: &mut CaptureFile,
    chunks: &mut Streaming<proto::CaptureChunk>,
) -> Result<(), Error> {
    let timeout = service.config.transport.upload_timeout;
    tokio::time::timeout(timeout, async {
        while let Some(chunk) =
            chunks.message().await.map_err(|e| Error::InvalidRequest(e.message().to_owned()))?
        {
            capture.write(&chunk.data).await?;
        }
        Ok(())
    })
    .await
    .map_err(|_| Error::BodyTimeout { timeout_ms: timeout.as_millis() as u64 })?
}

type JobStream = Pin<Box<dyn Stream<Item = Result<proto::Job, Status>> + Send>>;

#[tonic::async_trait]
impl jobs_server::Jobs for Jobs {
    /// The token, the scene id and the parameters are checked on the first message, before any further chunk is
    /// read; the capture then waits for an upload place as HTTP's does (`Service::capture_file`).
    async fn submit_capture(
        &self,
        request: Request<Streaming<proto::CaptureChunk>>,
    ) -> Result<Response<proto::Job>, Status> {
        let token = bearer(request.metadata()).map(str::to_owned);
        let mut chunks = request.into_inner();
        let first = chunks
            .message()
            .await?
            .ok_or_else(|| self.refuse(Error::InvalidRequest("an empty upload: no first message".into())))?;
        let asked = CaptureRequest {
            method: first.method.clone(),
            minutes: first.minutes,
            min_accuracy_pct: first.min_accuracy_pct,
            holdout_gap: first.holdout_gap,
        };
        let (scene, params) = self
            .service
            .authorize_capture(token.as_deref(), &first.scene, asked)
            .map_err(|e| self.refuse(e))?;
        let mut capture = self.service.capture_file().await.map_err(|e| self.refuse(e))?;
        capture.write(&first.data).await.map_err(|e| self.refuse(e))?;
        receive(&self.service, &mut capture, &mut chunks).await.map_err(|e| self.refuse(e))?;
        let record = self.service.submit_capture(scene, params, capture).await.map_err(|e| self.refuse(e))?;
        Ok(Response::new(job(&record)))
    }

    async fn list(
        &self,
        request: Request<proto::ListJobsRequest>,
    ) -> Result<Response<proto::JobList>, Status> {
        let jobs = self.service.jobs(bearer(request.metadata())).map_err(|e| self.refuse(e))?;
        Ok(Response::new(proto::JobList { jobs: jobs.iter().map(job).collect() }))
    }

    async fn get(&self, request: Request<proto::JobRequest>) -> Result<Response<proto::Job>, Status> {
        let record = self
            .service
            .job(bearer(request.metadata()), &request.get_ref().job)
            .map_err(|e| self.refuse(e))?;
        Ok(Response::new(job(&record)))
    }

    type WatchStream = JobStream;

    async fn watch(
        &self,
        request: Request<proto::JobRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let records = self
            .service
            .follow_job(bearer(request.metadata()), &request.get_ref().job)
            .map_err(|e| self.refuse(e))?;
        let stream =
            tokio_stream::StreamExt::map(tokio_stream::wrappers::ReceiverStream::new(records), |r| {
                Ok(job(&r))
            });
        Ok(Response::new(Box::pin(stream)))
    }

    async fn cancel(&self, request: Request<proto::JobRequest>) -> Result<Response<proto::Job>, Status> {
        let record = self
            .service
            .cancel_job(bearer(request.metadata()), &request.get_ref().job)
            .await
            .map_err(|e| self.refuse(e))?;
        Ok(Response::new(job(&record)))
    }
}
