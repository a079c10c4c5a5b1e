//! Localize: a query is checked before its body is read ([`Service::prepare_localize`]), then run on the bounded
//! compute pool within `request_timeout_ms` ([`Service::localize`]); answers and errors are counted in the metrics
//! and the status page's record, whatever the transport.

use std::time::SystemTime;

use super::{Scope, Service};
use crate::Error;
use crate::geometry::Camera;
use crate::localize::{Localization, LocalizeOptions, localize as run_pipeline};
use crate::scene::SceneId;

/// The transport a query came by: the `transport` label of its metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// `POST /v1/scenes/{scene}/localize`.
    Http,
    /// `ascore.v1.Localizer`.
    Grpc,
}

impl Transport {
    /// The label value.
    pub fn label(self) -> &'static str {
        match self {
            Transport::Http => "http",
            Transport::Grpc => "grpc",
        }
    }
}

/// A query that passed the checks made before its body is read: its (registered) scene, the answer's options and
/// the transport it came by. The scene's model is taken when the query runs, so that a scene on the store only
/// loads on a worker (`SceneRegistry::model`).
#[derive(Debug, Clone)]
pub struct LocalizeTarget {
    id: SceneId,
    options: LocalizeOptions,
    transport: Transport,
}

impl LocalizeTarget {
    /// The scene queried.
    pub fn id(&self) -> &SceneId {
        &self.id
    }
}

impl Service {
    /// The checks made before a query's body is read, in this order: the query token, the scene id, the scene,
    /// then the answer's `options` (so that an unknown scene is `scene_not_found` whatever its options).
    pub fn prepare_localize(
        &self,
        transport: Transport,
        token: Option<&str>,
        scene: &str,
        options: impl FnOnce() -> Result<LocalizeOptions, Error>,
    ) -> Result<LocalizeTarget, Error> {
        self.authorize(Scope::Query, token)?;
        let id = SceneId::parse(scene)?;
        self.registry.require(&id)?;
        Ok(LocalizeTarget { id, options: options()?, transport })
    }

    /// Counts a query of `target`'s scene that ended in `error` (the `error` outcome, and the status page's
    /// count) and gives the error back.
    pub fn localize_failed(&self, target: &LocalizeTarget, error: Error) -> Error {
        let labels = [target.id.as_str(), "error", target.transport.label()];
        self.metrics.localize_total.with_label_values(&labels).inc();
        self.recent.record_error(target.id.as_str());
        error
    }

    /// `overloaded` (counted) when every worker and queue place is taken: answered before the body is read when
    /// it can be seen then, so that no client uploads for nothing.
    pub fn check_capacity(&self, target: &LocalizeTarget) -> Result<(), Error> {
        if self.compute.is_full() {
            return Err(self.localize_failed(target, self.overloaded()));
        }
        Ok(())
    }

    /// The overload error with this server's `Retry-After`.
    pub fn overloaded(&self) -> Error {
        Error::Overloaded { retry_after_s: self.config.retry_after_s }
    }

    /// Localizes `image` (JPEG or PNG bytes) taken with `camera` (validated by [`super::input::camera`]): takes a
    /// compute place (or `overloaded`), loads the scene if it is on the store only, runs the pipeline within
    /// `request_timeout_ms` (or `timeout`, which also bounds the load), and records the answer. A valid query that
    /// finds no pose is an answer, not an error.
    pub async fn localize(
        &self,
        target: LocalizeTarget,
        image: Vec<u8>,
        camera: Camera,
    ) -> Result<Localization, Error> {
        let admission = self.compute.admit().map_err(|e| self.localize_failed(&target, e))?;
        let config = self.config.clone();
        let (registry, metrics) = (self.registry.clone(), self.metrics.clone());
        let job = {
            let target = target.clone();
            admission.run(move || {
                let LocalizeTarget { id, options, .. } = target;
                let (scene, load) = registry.model(&id)?;
                if let Some(load) = load {
                    metrics.observe_scene_load(id.as_str(), load.duration.as_secs_f64(), load.evicted.len());
                    metrics.set_scene_counts(registry.len(), registry.loaded());
                    tracing::info!(scene = %id, load_ms = load.duration.as_millis() as u64, evicted = ?load.evicted, "scene loaded for a query");
                }
                run_pipeline(id.as_str(), &scene.model, &image, &camera, &options, &config.pipeline)
            })
        };
        let timeout = self.config.request_timeout;
        let answer = tokio::time::timeout(timeout, job)
            .await
            .map_err(|_| Error::Timeout { timeout_ms: timeout.as_millis() as u64 })
            .and_then(|joined| joined)
            .and_then(|result| result)
            .map_err(|e| self.localize_failed(&target, e))?;
        self.metrics.observe_localization(&answer, target.transport.label());
        self.recent.record(&answer, SystemTime::now());
        Ok(answer)
    }
}
