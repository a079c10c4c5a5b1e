//! Scene management: `GET /v1/scenes`, `GET|PUT|DELETE /v1/scenes/{scene}`. Uploads are one ONNX file as the
//! raw body; the registry checks, builds and warms the model before it is persisted and swapped in.

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{FromRequest, Path, Request, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::IntoResponse;
use serde::Serialize;

use super::problem::{Problem, ProblemDetails};
use super::{AppState, bearer, check_declared_length, drain};
use crate::Error;
use crate::model::EncoderNotice;
use crate::scene::SceneEntry;

/// A registered scene.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct SceneSummary {
    /// Scene id.
    pub id: String,
    /// `dense` or `sparse`.
    pub mode: String,
    /// Network input width in pixels; photos are resized to it.
    pub input_width: usize,
    /// Network input height in pixels.
    pub input_height: usize,
    /// Parameters of the network, from its contract.
    pub parameters: Option<u64>,
    /// Size of the ONNX file in bytes.
    pub size_bytes: u64,
    /// SHA-256 of the ONNX file, lowercase hex.
    pub sha256: String,
    /// When its model was loaded, RFC 3339 UTC; null while it is on the store only.
    pub loaded_at: Option<String>,
    /// Runtime serving it (`tract` or `ort`).
    pub backend: String,
    /// `loaded` (in memory) or `on_store` (not loaded yet, or evicted by the memory budget `max_loaded_scenes` /
    /// `max_loaded_bytes`; its next query loads it).
    pub state: String,
    /// The pretrained encoder whose third-party weights the file embeds, with their licence (the full text is
    /// in the contract's `architecture.encoder.licence_text`); null for a scene trained from scratch.
    pub embedded_encoder: Option<EncoderNotice>,
}

/// A registered scene with its contract.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct SceneDetails {
    /// The summary.
    #[serde(flatten)]
    pub summary: SceneSummary,
    /// The contract embedded in the ONNX file, verbatim.
    #[schema(value_type = Object)]
    pub contract: serde_json::Value,
}

/// The registered scenes.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct SceneList {
    /// By id.
    pub scenes: Vec<SceneSummary>,
}

fn summary(scene: &SceneEntry) -> SceneSummary {
    let contract = &scene.contract;
    SceneSummary {
        id: scene.id.to_string(),
        mode: contract.mode.clone(),
        input_width: contract.input.width,
        input_height: contract.input.height,
        parameters: contract.parameters,
        size_bytes: scene.info.size_bytes,
        sha256: scene.info.sha256.clone(),
        loaded_at: scene.loaded_at_rfc3339(),
        backend: scene.backend.to_owned(),
        state: scene.state.label().to_owned(),
        embedded_encoder: contract.encoder.clone(),
    }
}

fn details(scene: &SceneEntry) -> SceneDetails {
    SceneDetails { summary: summary(scene), contract: scene.contract.raw.clone() }
}

/// Lists the registered scenes.
#[utoipa::path(get, path = "/v1/scenes", tag = "scenes", responses(
    (status = 200, description = "Registered scenes", body = SceneList),
    (status = 401, description = "Missing or wrong query token", body = ProblemDetails, content_type = "application/problem+json"),
), security((), ("bearer" = [])))]
pub async fn list(State(state): State<AppState>, headers: HeaderMap) -> Result<Json<SceneList>, Problem> {
    let scenes = state.service.scenes(bearer(&headers))?.iter().map(summary).collect();
    Ok(Json(SceneList { scenes }))
}

/// One scene with its contract.
#[utoipa::path(get, path = "/v1/scenes/{scene}", tag = "scenes", params(("scene" = String, Path, description = "Scene id")), responses(
    (status = 200, description = "The scene", body = SceneDetails),
    (status = 400, description = "Invalid scene id", body = ProblemDetails, content_type = "application/problem+json"),
    (status = 404, description = "Unknown scene", body = ProblemDetails, content_type = "application/problem+json"),
), security((), ("bearer" = [])))]
pub async fn show(
    State(state): State<AppState>,
    Path(scene): Path<String>,
    headers: HeaderMap,
) -> Result<Json<SceneDetails>, Problem> {
    let scene = state.service.scene(bearer(&headers), &scene)?;
    Ok(Json(details(&scene)))
}

/// Registers or replaces a scene from one ONNX file with its embedded contract (raw body).
#[utoipa::path(put, path = "/v1/scenes/{scene}", tag = "scenes",
    params(("scene" = String, Path, description = "Scene id: 1-64 of [a-z0-9_-], starting with a letter or digit")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "The ONNX file"),
    responses(
        (status = 201, description = "Registered", body = SceneDetails),
        (status = 200, description = "Replaced; queries that started before finish on the old model", body = SceneDetails),
        (status = 400, description = "Invalid scene id", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong admin token", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 403, description = "Management disabled (no admin token configured)", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 408, description = "The body did not arrive within upload_timeout_ms", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Not ONNX, no or bad contract, or the graph fails to build or run", body = ProblemDetails, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded, or another upload in progress (max_concurrent_uploads)", body = ProblemDetails, content_type = "application/problem+json"),
    ),
    security(("bearer" = [])),
)]
pub async fn register(
    State(state): State<AppState>,
    Path(scene): Path<String>,
    headers: HeaderMap,
    request: Request,
) -> Result<impl IntoResponse, Problem> {
    let service = &state.service;
    let limit_bytes = service.config.max_model_bytes;
    // The token and the id are checked before a byte of the (possibly large) body is read; the refused body is
    // drained up to the query limit only, so clients uploading big models should send `Expect: 100-continue`
    // (curl does above 1 MB) to skip the upload altogether.
    let id = match service.authorize_upload(bearer(&headers), &scene) {
        Ok(id) => id,
        Err(error) => {
            drain(request, service.config.max_image_bytes).await;
            return Err(Problem(error));
        }
    };
    check_declared_length(&headers, limit_bytes)?;
    // Refused for want of an upload place, the body is drained like every refusal before it is read (see
    // `drain`), so that the client reads the 503 rather than a reset connection.
    let place = match service.upload_place() {
        Ok(place) => place,
        Err(error) => {
            drain(request, service.config.max_image_bytes).await;
            return Err(Problem(error));
        }
    };
    let timeout = service.config.transport.upload_timeout;
    let bytes = tokio::time::timeout(timeout, Bytes::from_request(request, &state))
        .await
        .map_err(|_| Error::BodyTimeout { timeout_ms: timeout.as_millis() as u64 })?
        .map_err(|e: BytesRejection| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                Error::BodyTooLarge { limit_bytes }
            } else {
                Error::InvalidRequest(format!("cannot read body: {}", e.body_text()))
            }
        })?;
    let (scene, replaced) = service.register(place, id, bytes).await?;
    let status = if replaced { StatusCode::OK } else { StatusCode::CREATED };
    Ok((status, Json(details(&scene))))
}

/// Deletes a scene (its file too).
#[utoipa::path(delete, path = "/v1/scenes/{scene}", tag = "scenes", params(("scene" = String, Path, description = "Scene id")), responses(
    (status = 204, description = "Deleted"),
    (status = 401, description = "Missing or wrong admin token", body = ProblemDetails, content_type = "application/problem+json"),
    (status = 403, description = "Management disabled", body = ProblemDetails, content_type = "application/problem+json"),
    (status = 404, description = "Unknown scene", body = ProblemDetails, content_type = "application/problem+json"),
), security(("bearer" = [])))]
pub async fn remove(
    State(state): State<AppState>,
    Path(scene): Path<String>,
    headers: HeaderMap,
) -> Result<StatusCode, Problem> {
    state.service.remove(bearer(&headers), &scene)?;
    Ok(StatusCode::NO_CONTENT)
}
