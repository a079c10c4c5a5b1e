//! Scene operations: list, show, register or replace, delete, the sync with a folder other servers share, and the
//! status page's data, with their metrics and logs. Registration builds and warms the model on the compute pool,
//! off any lock (`SceneRegistry`).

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

    /// A place for one registration, waited for (a capture job's scene queues behind uploads being built).
    pub async fn upload_place_wait(&self) -> UploadPlace {
        let permit =
            self.uploads.clone().acquire_owned().await.unwrap_or_else(|_| unreachable!("never closed"));
        UploadPlace { _permit: permit }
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

    /// Compares the scenes folder with the registry every `interval` and applies what another server sharing
    /// the folder changed ([`SceneRegistry::sync`](crate::scene::SceneRegistry::sync)); runs until the process
    /// ends. A folder that cannot be read is logged and tried again at the next tick, with the registered scenes
    /// still served.
    pub async fn poll_store(self, interval: std::time::Duration) {
        let mut ticker = tokio::time::interval(interval);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        ticker.tick().await; // the first tick is at once, and the store was just read by `open`
        loop {
            ticker.tick().await;
            if self.is_draining() {
                return;
            }
            let registry = self.registry.clone();
            match tokio::task::spawn_blocking(move || registry.sync()).await {
                Ok(Ok(report)) => self.record_sync(report),
                Ok(Err(error)) => {
                    self.metrics.scene_operations_total.with_label_values(&["sync", "error"]).inc();
                    tracing::warn!(code = error.code(), %error, "scenes folder not read; serving what is registered");
                }
                Err(error) => tracing::error!(%error, "scene sync panicked"),
            }
        }
    }

    /// The metrics, status records and logs of one sync's changes.
    fn record_sync(&self, report: crate::scene::SyncReport) {
        if report.is_empty() {
            return;
        }
        let count = |operation: &str, outcome: &str| {
            self.metrics.scene_operations_total.with_label_values(&[operation, outcome]).inc();
        };
        for id in &report.added {
            count("sync_register", "ok");
            tracing::info!(scene = %id, "scene registered by another server");
        }
        for id in &report.replaced {
            count("sync_replace", "ok");
            // Positions in the old map mean nothing in the new one.
            self.recent.forget(id.as_str());
            tracing::info!(scene = %id, "scene replaced by another server");
        }
        for id in &report.removed {
            count("sync_delete", "ok");
            self.metrics.forget_scene(id.as_str());
            self.recent.forget(id.as_str());
            tracing::info!(scene = %id, "scene deleted by another server");
        }
        for (id, error) in &report.rejected {
            count("sync_register", "error");
            tracing::error!(scene = %id, code = error.code(), %error, "scene file in the folder does not load; not served");
        }
        self.metrics.set_scene_counts(self.registry.len(), self.registry.loaded());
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
