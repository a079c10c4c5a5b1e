//! Capture jobs over HTTP (issue 17): `POST /v1/scenes/{scene}/captures` (the archive as the raw body, written
//! to the jobs folder as it arrives, never held in memory), `GET /v1/jobs`, `GET|DELETE /v1/jobs/{job}` and
//! `GET /v1/jobs/{job}/events` (server-sent events of the job's record at each change, until it ends). Every
//! route needs the admin token.

use std::convert::Infallible;

use axum::Json;
use axum::extract::{Path, Query, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use http_body_util::BodyExt;
use serde::{Deserialize, Serialize};

use super::problem::{Problem, ProblemDetails};
use super::{AppState, bearer, check_declared_length, drain};
use crate::Error;
use crate::jobs::JobRecord;
use crate::service::{CaptureFile, CaptureRequest};

/// The query of a capture upload.
#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct CaptureQuery {
    /// `lookup` (default: frozen-feature lookup, no training) or `regression` (A-SCoRe's head trained on the
    /// frozen encoder for `minutes`).
    pub method: Option<String>,
    /// Regression's training budget in minutes (default 15; at most `jobs_time_budget_s`).
    pub minutes: Option<f64>,
    /// Share of held-out frames within 10 cm / 5 deg the scene needs to be registered, percent (default
    /// `jobs_min_accuracy_pct`, 50).
    pub min_accuracy_pct: Option<f64>,
    /// Mapping frames this near a held-out frame, in frame numbers, are left out (default 20).
    pub holdout_gap: Option<u32>,
}

/// The jobs.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct JobList {
    /// Oldest first.
    pub jobs: Vec<JobRecord>,
}

/// Writes the body into `capture` as it arrives.
async fn receive(request: Request, capture: &mut CaptureFile) -> Result<(), Error> {
    let mut body = request.into_body();
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| Error::InvalidRequest(format!("cannot read body: {e}")))?;
        if let Some(data) = frame.data_ref() {
            capture.write(data).await?;
        }
    }
    Ok(())
}

/// Uploads a capture; the server maps it as a job.
///
/// The body is one archive (tar, gzip-compressed tar or zip, told by its first bytes) of frames with poses and
/// intrinsics in a layout the trainer reads (7-Scenes, flat `frame-*.color.*`/`depth.png`/`pose.txt`,
/// DSAC*/ACE, COLMAP text, transforms.json), RGB-D. It is checked before the answer (entries, sizes, images,
/// layout, poses, intrinsics, the split into mapping and held-out frames); nothing runs on a refused one.
#[utoipa::path(post, path = "/v1/scenes/{scene}/captures", tag = "jobs", operation_id = "submit_capture",
    params(("scene" = String, Path, description = "Scene id the job registers"), CaptureQuery),
    request_body(content = Vec<u8>, description = "The capture archive", content_type = "application/octet-stream"),
    responses(
        (status = 202, description = "Accepted and queued; `Location` is the job", body = JobRecord),
        (status = 400, description = "Invalid scene id or parameters", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong admin token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Management disabled (no admin token configured)", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 408, description = "The body did not arrive within upload_timeout_ms", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Archive over capture_max_bytes", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Refused capture (invalid_capture): an entry outside the folder, a link, too many entries or bytes, an image over the pixel limit, a truncated archive, or a layout, pose or intrinsics the trainer's check rejects", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 501, description = "No trainer configured (captures_disabled)", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 503, description = "No upload place (max_concurrent_uploads) came free within upload_timeout_ms", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])),
)]
pub async fn submit(
    State(state): State<AppState>,
    Path(scene): Path<String>,
    Query(query): Query<CaptureQuery>,
    headers: HeaderMap,
    request: Request,
) -> Result<Response, Problem> {
    let service = &state.service;
    let asked = CaptureRequest {
        method: query.method,
        minutes: query.minutes,
        min_accuracy_pct: query.min_accuracy_pct,
        holdout_gap: query.holdout_gap,
    };
    // As for a scene upload: the token, the id and the parameters before a byte of the body is read.
    let (scene, params) = match service.authorize_capture(bearer(&headers), &scene, asked) {
        Ok(checked) => checked,
        Err(error) => {
            drain(request, service.config.max_image_bytes).await;
            return Err(Problem(error));
        }
    };
    // Refused before the body is read (no upload place came free), the body is drained as every refusal's.
    let mut capture = match service.capture_file().await {
        Ok(capture) => capture,
        Err(error) => {
            drain(request, service.config.max_image_bytes).await;
            return Err(Problem(error));
        }
    };
    check_declared_length(&headers, usize::try_from(capture.limit_bytes()).unwrap_or(usize::MAX))?;
    let timeout = service.config.transport.upload_timeout;
    tokio::time::timeout(timeout, receive(request, &mut capture))
        .await
        .map_err(|_| Error::BodyTimeout { timeout_ms: timeout.as_millis() as u64 })??;
    let record = service.submit_capture(scene, params, capture).await?;
    let mut response = (StatusCode::ACCEPTED, Json(&record)).into_response();
    if let Ok(location) = HeaderValue::from_str(&format!("/v1/jobs/{}", record.id)) {
        response.headers_mut().insert(header::LOCATION, location);
    }
    Ok(response)
}

/// Lists the jobs.
#[utoipa::path(get, path = "/v1/jobs", tag = "jobs", operation_id = "list_jobs", responses(
    (status = 200, description = "Every job the server keeps, oldest first", body = JobList),
    (status = 401, description = "Missing or wrong admin token", body = ProblemDetails, content_type = "application/problem+json"),
    (status = 501, description = "No trainer configured", body = ProblemDetails, content_type = "application/problem+json"),
), security(("bearer" = [])))]
pub async fn list(State(state): State<AppState>, headers: HeaderMap) -> Result<Json<JobList>, Problem> {
    Ok(Json(JobList { jobs: state.service.jobs(bearer(&headers))? }))
}

/// One job.
#[utoipa::path(get, path = "/v1/jobs/{job}", tag = "jobs", operation_id = "show_job", params(("job" = String, Path, description = "Job id")), responses(
    (status = 200, description = "The job", body = JobRecord),
    (status = 401, description = "Missing or wrong admin token", body = ProblemDetails, content_type = "application/problem+json"),
    (status = 404, description = "No such job", body = ProblemDetails, content_type = "application/problem+json"),
), security(("bearer" = [])))]
pub async fn show(
    State(state): State<AppState>,
    Path(job): Path<String>,
    headers: HeaderMap,
) -> Result<Json<JobRecord>, Problem> {
    Ok(Json(state.service.job(bearer(&headers), &job)?))
}

/// Cancels a job.
///
/// A queued job ends at once; a running one has its mapping stopped (SIGTERM, then SIGKILL after 5 s) and the
/// answer comes when it has ended (or after 10 s, still `running`). The scene that served before still does.
#[utoipa::path(delete, path = "/v1/jobs/{job}", tag = "jobs", operation_id = "cancel_job", params(("job" = String, Path, description = "Job id")), responses(
    (status = 200, description = "The job after the cancel", body = JobRecord),
    (status = 401, description = "Missing or wrong admin token", body = ProblemDetails, content_type = "application/problem+json"),
    (status = 404, description = "No such job", body = ProblemDetails, content_type = "application/problem+json"),
    (status = 409, description = "The job has already ended (job_ended)", body = ProblemDetails, content_type = "application/problem+json"),
), security(("bearer" = [])))]
pub async fn cancel(
    State(state): State<AppState>,
    Path(job): Path<String>,
    headers: HeaderMap,
) -> Result<Json<JobRecord>, Problem> {
    Ok(Json(state.service.cancel_job(bearer(&headers), &job).await?))
}

/// Follows a job: server-sent events.
///
/// One `job` event with the record now, then one at each change (state, progress), the stream ending after the
/// event of a final state (`done`, `failed`, `cancelled`). A comment every 15 s keeps proxies from closing it.
#[utoipa::path(get, path = "/v1/jobs/{job}/events", tag = "jobs", operation_id = "job_events", params(("job" = String, Path, description = "Job id")), responses(
    (status = 200, description = "`text/event-stream` of `job` events whose data is the job record (JSON)", content_type = "text/event-stream", body = JobRecord),
    (status = 401, description = "Missing or wrong admin token", body = ProblemDetails, content_type = "application/problem+json"),
    (status = 404, description = "No such job", body = ProblemDetails, content_type = "application/problem+json"),
), security(("bearer" = [])))]
pub async fn events(
    State(state): State<AppState>,
    Path(job): Path<String>,
    headers: HeaderMap,
) -> Result<impl IntoResponse, Problem> {
    let records = state.service.follow_job(bearer(&headers), &job)?;
    let stream =
        tokio_stream::StreamExt::map(tokio_stream::wrappers::ReceiverStream::new(records), |record| {
            Ok::<_, Infallible>(Event::default().event("job").json_data(&record).unwrap_or_default())
        });
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(std::time::Duration::from_secs(15))))
}
