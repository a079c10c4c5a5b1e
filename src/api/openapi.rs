//! The OpenAPI 3.1 document, generated from the handlers' annotations (utoipa). `ascore openapi` prints it;
//! `openapi/openapi.json` is the committed copy and a test fails when the two differ.

use utoipa::openapi::security::{Http, HttpAuthScheme, SecurityScheme};
use utoipa::{Modify, OpenApi};

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme("bearer", SecurityScheme::Http(Http::new(HttpAuthScheme::Bearer)));
    }
}

/// The API description.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "ascore",
        description = "A-SCoRe visual localization: send a photo and its intrinsics, get the camera's pose in a \
                       scene. Errors are RFC 9457 problem+json with a stable `code`.",
        license(name = "MIT OR Apache-2.0")
    ),
    paths(
        super::localize::localize,
        super::scenes::list,
        super::scenes::show,
        super::scenes::register,
        super::scenes::remove,
        super::jobs::submit,
        super::jobs::list,
        super::jobs::show,
        super::jobs::cancel,
        super::jobs::events,
        super::health::healthz,
        super::health::readyz,
        super::health::metrics,
        super::page::status,
    ),
    modifiers(&BearerAuth),
    tags(
        (name = "localize", description = "Pose queries"),
        (name = "scenes", description = "Scene management (PUT and DELETE need the admin token)"),
        (name = "jobs", description = "Capture uploads mapped into scenes as jobs (admin token)"),
        (name = "health", description = "Liveness, readiness, metrics and the status page's data"),
    )
)]
pub struct ApiDoc;

/// The document as pretty-printed JSON with a trailing newline (the committed file's form). The version is
/// left out of `info` so that the committed file changes only when the API does.
pub fn spec_json() -> String {
    let mut doc = ApiDoc::openapi();
    doc.info.version = "v1".into();
    let mut text = doc.to_pretty_json().unwrap_or_else(|e| unreachable!("the document serialises: {e}"));
    text.push('\n');
    text
}
