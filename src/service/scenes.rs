//! Scene operations: list, show, register or replace, delete, and the status page's data, with their metrics
//! and logs. Registration builds and warms the model on the compute pool, off any lock (`SceneRegistry`).

use tokio::sync::OwnedSemaphorePermit;

use super::{Scope, Service};
use crate::Error;
use crate::scene::{SceneEntry, SceneId};
use crate::status::StatusReport;

/// One of the `max_concurrent_uploads` places, held from before an upload's body is read until its model is
/// built: uploads are buffered whole (up to `max_model_bytes`) and building one takes a worker.
#[derive(Debug)]
pub struct UploadPlace {
    _permit: OwnedSemaphorePermit,
}

impl Service {
    /// The registered scenes, loaded or not, in id order.
    pub fn scenes(&self, token: Option<&str>) -> Result<Vec<SceneEntry>, Error> {
        self.authorize(Scope::Query, token)?;
        self.registry.list()
    }

    /// One scene (loads nothing).
    pub fn scene(&self, token: Option<&str>, id: &str) -> Result<SceneEntry, Error> {
        self.authorize(Scope::Query, token)?;
        self.registry.entry(&SceneId::parse(id)?)
    }

    /// The admin token and the scene id of an upload, checked before its body is read.
    pub fn authorize_upload(&self, token: Option<&str>, id: &str) -> Result<SceneId, Error> {
        self.authorize(Scope::Admin, token)?;
        SceneId::parse(id)
    }

    /// A place for one upload, or `overloaded` when `max_concurrent_uploads` are being received or built.
    pub fn upload_place(&self) -> Result<UploadPlace, Error> {
        let permit = self.uploads.clone().try_acquire_owned().map_err(|_| self.overloaded())?;
        Ok(UploadPlace { _permit: permit })
    }

    /// Registers or replaces scene `id` from one ONNX file; true when it replaced one. Queries that started on
    /// the old model finish on it; the status page's record of the old one is dropped.
    pub async fn register(
        &self,
        place: UploadPlace,
        id: SceneId,
        bytes: impl AsRef<[u8]> + Send + 'static,
    ) -> Result<(SceneEntry, bool), Error> {
        let registry = self.registry.clone();
        let result = self.compute.run(move || registry.register(id, bytes.as_ref())).await.and_then(|r| r);
        drop(place);
        let counter = |operation: &str, outcome: &str| {
            self.metrics.scene_operations_total.with_label_values(&[operation, outcome]).inc();
        };
        match result {
            Ok((scene, replaced)) => {
                counter(if replaced { "replace" } else { "register" }, "ok");
                self.metrics.set_scene_counts(self.registry.len(), self.registry.loaded());
                // Positions in the old map mean nothing in the new one.
                self.recent.forget(scene.id.as_str());
                tracing::info!(scene = %scene.id, replaced, sha256 = scene.info.sha256, "scene registered");
                Ok((scene, replaced))
            }
            Err(error) => {
                counter("register", "error");
                Err(error)
            }
        }
    }

    /// Deletes a scene, its file, its metric series and its record.
    pub fn remove(&self, token: Option<&str>, id: &str) -> Result<(), Error> {
        self.authorize(Scope::Admin, token)?;
        let id = SceneId::parse(id)?;
        self.registry.remove(&id)?;
        self.metrics.forget_scene(id.as_str());
        self.recent.forget(id.as_str());
        self.metrics.set_scene_counts(self.registry.len(), self.registry.loaded());
        self.metrics.scene_operations_total.with_label_values(&["delete", "ok"]).inc();
        tracing::info!(scene = %id, "scene deleted");
        Ok(())
    }

    /// The status page's data.
    pub fn status(&self, token: Option<&str>) -> Result<StatusReport, Error> {
        self.authorize(Scope::Query, token)?;
        let scenes = self
            .registry
            .list()?
            .iter()
            .map(|scene| self.recent.scene_status(scene.id.as_str(), scene.state.label(), &scene.contract))
            .collect();
        Ok(StatusReport {
            version: env!("CARGO_PKG_VERSION").into(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            recent_capacity: self.recent.capacity(),
            scenes,
        })
    }
}
