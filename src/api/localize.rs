//! `POST /v1/scenes/{scene}/localize`: multipart/form-data (`image`, `fx`, `fy`, `cx`, `cy`, optional `k1`,
//! `k2`, `p1`, `p2`, `k3`) or JSON with a base64 image; options `axes` and `return` in the query string.

use axum::Json;
use axum::extract::{FromRequest, Multipart, Path, Query, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use base64::Engine;
use serde::Deserialize;

use super::problem::Problem;
use super::{AppState, bearer, check_declared_length, drain};
use crate::Error;
use crate::geometry::{BrownConrady, Camera};
use crate::localize::Localization;
use crate::service::{Transport, input};

/// Query-string options.
#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct LocalizeQuery {
    /// Camera axes of the returned poses: `opencv` (default; x right, y down, z forward) or `opengl` / `arkit`
    /// (x right, y up, z backward).
    pub axes: Option<String>,
    /// Comma-separated pose directions to return: `world_from_camera`, `camera_from_world` (default both).
    #[serde(rename = "return")]
    #[param(rename = "return")]
    pub directions: Option<String>,
}

/// The multipart form (documentation of the fields; parsed by hand to map every error).
#[derive(Debug, utoipa::ToSchema)]
#[allow(dead_code)] // The schema describes the wire format; the handler reads the fields one by one.
pub struct LocalizeForm {
    /// The photo, JPEG or PNG; EXIF orientation is applied before use.
    #[schema(value_type = String, format = Binary)]
    image: Vec<u8>,
    /// Focal length in x, pixels of the uploaded image (after EXIF orientation).
    fx: f64,
    /// Focal length in y, pixels.
    fy: f64,
    /// Principal point x, pixels.
    cx: f64,
    /// Principal point y, pixels.
    cy: f64,
    /// Brown-Conrady radial coefficient k1 (OpenCV meaning); default 0.
    k1: Option<f64>,
    /// Radial k2; default 0.
    k2: Option<f64>,
    /// Tangential p1; default 0.
    p1: Option<f64>,
    /// Tangential p2; default 0.
    p2: Option<f64>,
    /// Radial k3; default 0.
    k3: Option<f64>,
}

/// The JSON body: the same fields, the image as base64.
#[derive(Debug, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LocalizeJson {
    /// The photo (JPEG or PNG), base64 (standard alphabet, padding optional).
    pub image_base64: String,
    /// Focal length in x, pixels of the uploaded image.
    pub fx: f64,
    /// Focal length in y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Optional Brown-Conrady coefficients.
    #[serde(default)]
    pub distortion: Option<DistortionJson>,
}

/// Brown-Conrady coefficients (OpenCV order and meaning); missing ones are 0.
#[derive(Debug, Default, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields, default)]
pub struct DistortionJson {
    /// Radial r^2.
    pub k1: f64,
    /// Radial r^4.
    pub k2: f64,
    /// Tangential 1.
    pub p1: f64,
    /// Tangential 2.
    pub p2: f64,
    /// Radial r^6.
    pub k3: f64,
}

/// A parsed query: image bytes and validated intrinsics.
struct ParsedQuery {
    image: Vec<u8>,
    camera: Camera,
}

fn multipart_error(error: axum::extract::multipart::MultipartError, limit_bytes: usize) -> Error {
    if error.status() == StatusCode::PAYLOAD_TOO_LARGE {
        Error::BodyTooLarge { limit_bytes }
    } else {
        Error::InvalidRequest(format!("malformed multipart body: {}", error.body_text()))
    }
}

async fn read_multipart(mut form: Multipart, limit_bytes: usize) -> Result<ParsedQuery, Error> {
    let mut image = None;
    let mut numbers: [Option<f64>; 9] = [None; 9];
    const NUMBER_FIELDS: [&str; 9] = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"];
    while let Some(field) = form.next_field().await.map_err(|e| multipart_error(e, limit_bytes))? {
        let name = field.name().unwrap_or_default().to_owned();
        let bytes = field.bytes().await.map_err(|e| multipart_error(e, limit_bytes))?;
        if name == "image" {
            if image.replace(bytes.to_vec()).is_some() {
                return Err(Error::InvalidRequest("field \"image\" given twice".into()));
            }
            continue;
        }
        let Some(slot) = NUMBER_FIELDS.iter().position(|f| *f == name) else {
            return Err(Error::InvalidRequest(format!(
                "unknown field {name:?}; expected image, fx, fy, cx, cy and optionally k1, k2, p1, p2, k3"
            )));
        };
        let text =
            std::str::from_utf8(&bytes).map_err(|_| Error::InvalidRequest(format!("{name} is not UTF-8")))?;
        let value: f64 = text
            .trim()
            .parse()
            .map_err(|_| Error::InvalidRequest(format!("{name}={text:?} is not a number")))?;
        if numbers[slot].replace(value).is_some() {
            return Err(Error::InvalidRequest(format!("field {name:?} given twice")));
        }
    }
    let image = image.ok_or_else(|| Error::InvalidRequest("missing field \"image\"".into()))?;
    let required = |slot: usize| {
        numbers[slot].ok_or_else(|| Error::InvalidRequest(format!("missing field {:?}", NUMBER_FIELDS[slot])))
    };
    let (fx, fy, cx, cy) = (required(0)?, required(1)?, required(2)?, required(3)?);
    let d = |slot: usize| numbers[slot].unwrap_or(0.0);
    let distortion = BrownConrady { k1: d(4), k2: d(5), p1: d(6), p2: d(7), k3: d(8) };
    Ok(ParsedQuery { image, camera: input::camera(fx, fy, cx, cy, distortion)? })
}

fn read_json(bytes: &[u8]) -> Result<ParsedQuery, Error> {
    let body: LocalizeJson = serde_json::from_slice(bytes)
        .map_err(|e| Error::InvalidRequest(format!("invalid JSON body: {e}")))?;
    let image = base64::engine::general_purpose::STANDARD_NO_PAD
        .decode(body.image_base64.trim_end_matches('='))
        .map_err(|e| Error::InvalidRequest(format!("image_base64 is not base64: {e}")))?;
    let d = body.distortion.unwrap_or_default();
    let distortion = BrownConrady { k1: d.k1, k2: d.k2, p1: d.p1, p2: d.p2, k3: d.k3 };
    Ok(ParsedQuery { image, camera: input::camera(body.fx, body.fy, body.cx, body.cy, distortion)? })
}

async fn read_query(state: &AppState, headers: &HeaderMap, request: Request) -> Result<ParsedQuery, Error> {
    let limit_bytes = state.service.config.max_image_bytes;
    let content_type = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or_default();
    if content_type.starts_with("multipart/form-data") {
        let form = Multipart::from_request(request, state)
            .await
            .map_err(|e| Error::InvalidRequest(format!("malformed multipart body: {}", e.body_text())))?;
        read_multipart(form, limit_bytes).await
    } else if content_type.starts_with("application/json") {
        let bytes = axum::body::Bytes::from_request(request, state).await.map_err(|e| {
            if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                Error::BodyTooLarge { limit_bytes }
            } else {
                Error::InvalidRequest(format!("cannot read body: {}", e.body_text()))
            }
        })?;
        read_json(&bytes)
    } else {
        Err(Error::InvalidRequest(format!(
            "content type {content_type:?}: send multipart/form-data or application/json"
        )))
    }
}

/// Localizes one photo in a scene.
#[utoipa::path(
    post,
    path = "/v1/scenes/{scene}/localize",
    tag = "localize",
    params(("scene" = String, Path, description = "Scene id"), LocalizeQuery),
    request_body(
        description = "The photo and its intrinsics",
        content(
            (LocalizeForm = "multipart/form-data"),
            (LocalizeJson = "application/json"),
        ),
    ),
    responses(
        (status = 200, description = "Answered; `localized` says whether a pose was found", body = Localization),
        (status = 400, description = "Invalid request, image or intrinsics", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
        (status = 401, description = "Missing or wrong query token", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
        (status = 404, description = "Unknown scene", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
        (status = 408, description = "The body did not arrive within body_timeout_ms", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
        (status = 413, description = "Body over the limit", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
        (status = 422, description = "Image over the pixel limit", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
        (status = 429, description = "Too many requests in flight from this client address; see Retry-After", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
        (status = 503, description = "Overloaded or timed out (see Retry-After), or the scenes store could not be read (store_unavailable)", body = super::problem::ProblemDetails, content_type = "application/problem+json"),
    ),
    security((), ("bearer" = [])),
)]
pub async fn localize(
    State(state): State<AppState>,
    Path(scene): Path<String>,
    query: Result<Query<LocalizeQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
    request: Request,
) -> Result<Json<Localization>, Problem> {
    let service = &state.service;
    let image_limit = service.config.max_image_bytes;
    // Refusals before the body is read (token, scene, options, overload) drain it first; see `drain`.
    let target = service.prepare_localize(Transport::Http, bearer(&headers), &scene, || {
        let Query(query) = query.map_err(|e| Error::InvalidRequest(e.body_text()))?;
        input::options(query.axes.as_deref(), query.directions.as_deref())
    });
    let target = match target {
        Ok(target) => target,
        Err(error) => {
            drain(request, image_limit).await;
            return Err(Problem(error));
        }
    };
    check_declared_length(&headers, image_limit).map_err(|e| service.localize_failed(&target, e))?;
    // Overload is answered before the body is read when it can be seen then (no upload for nothing); the place
    // itself is taken after the body has arrived (in `Service::localize`), so a slow client never holds a worker
    // or a queue slot.
    if let Err(error) = service.check_capacity(&target) {
        drain(request, image_limit).await;
        return Err(Problem(error));
    }
    // Bodies being received hold one of `max_body_reads` places (bounding the bytes buffered) for at most
    // `body_timeout`.
    let Ok(body_place) = state.body_reads.clone().try_acquire_owned() else {
        drain(request, image_limit).await;
        return Err(Problem(service.localize_failed(&target, service.overloaded())));
    };
    let body_timeout = service.config.transport.body_timeout;
    let parsed = tokio::time::timeout(body_timeout, read_query(&state, &headers, request))
        .await
        .map_err(|_| Error::BodyTimeout { timeout_ms: body_timeout.as_millis() as u64 })
        .and_then(|parsed| parsed)
        .map_err(|e| service.localize_failed(&target, e))?;
    drop(body_place);
    Ok(Json(service.localize(target, parsed.image, parsed.camera).await?))
}
