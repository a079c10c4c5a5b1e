//! `ascore.v1.Scenes`: `List`, `Get`, `Put` (a client stream of chunks, checked against the declared SHA-256,
//! then registered as HTTP's PUT), `Delete`.

use sha2::{Digest, Sha256};
use tonic::{Request, Response, Status, Streaming};

use super::convert::{details, summary};
use super::proto::{self, scenes_server};
use super::{bearer, status::counted};
use crate::Error;
use crate::service::Service;

/// The service's handlers.
#[derive(Debug, Clone)]
pub struct Scenes {
    service: Service,
}

impl Scenes {
    pub fn new(service: Service) -> Self {
        Self { service }
    }
}

/// Reads the upload's chunks after its first, up to `max_model_bytes` (`body_too_large` beyond, before the rest
/// is read), within `upload_timeout_ms`; checks the declared SHA-256.
async fn receive(
    service: &Service,
    first: proto::PutSceneChunk,
    chunks: &mut Streaming<proto::PutSceneChunk>,
) -> Result<Vec<u8>, Error> {
    let limit_bytes = service.config.max_model_bytes;
    let declared = first.sha256.to_ascii_lowercase();
    let mut file = first.data;
    if file.len() > limit_bytes {
        return Err(Error::BodyTooLarge { limit_bytes });
    }
    let timeout = service.config.transport.upload_timeout;
    tokio::time::timeout(timeout, async {
        while let Some(chunk) =
            chunks.message().await.map_err(|e| Error::InvalidRequest(e.message().to_owned()))?
        {
            if file.len() + chunk.data.len() > limit_bytes {
                return Err(Error::BodyTooLarge { limit_bytes });
            }
            file.extend_from_slice(&chunk.data);
        }
        Ok(())
    })
    .await
    .map_err(|_| Error::BodyTimeout { timeout_ms: timeout.as_millis() as u64 })??;
    let received: String = Sha256::digest(&file).iter().map(|b| format!("{b:02x}")).collect();
    if received != declared {
        return Err(Error::InvalidRequest(format!(
            "the file's SHA-256 is {received}, the first message declared {declared:?}"
        )));
    }
    Ok(file)
}

#[tonic::async_trait]
impl scenes_server::Scenes for Scenes {
    async fn list(
        &self,
        request: Request<proto::ListScenesRequest>,
    ) -> Result<Response<proto::SceneList>, Status> {
        let scenes =
            self.service.scenes(bearer(request.metadata())).map_err(|e| counted(&self.service.metrics, e))?;
        Ok(Response::new(proto::SceneList { scenes: scenes.iter().map(summary).collect() }))
    }

    async fn get(
        &self,
        request: Request<proto::GetSceneRequest>,
    ) -> Result<Response<proto::SceneDetails>, Status> {
        let scene = self
            .service
            .scene(bearer(request.metadata()), &request.get_ref().scene)
            .map_err(|e| counted(&self.service.metrics, e))?;
        Ok(Response::new(details(&scene)))
    }

    /// The token and the id are checked on the first message, before any further chunk is read.
    async fn put(
        &self,
        request: Request<Streaming<proto::PutSceneChunk>>,
    ) -> Result<Response<proto::PutSceneResponse>, Status> {
        let token = bearer(request.metadata()).map(str::to_owned);
        let mut chunks = request.into_inner();
        let first = chunks.message().await?.ok_or_else(|| {
            counted(&self.service.metrics, Error::InvalidRequest("an empty upload: no first message".into()))
        })?;
        let id = self
            .service
            .authorize_upload(token.as_deref(), &first.scene)
            .map_err(|e| counted(&self.service.metrics, e))?;
        let place = self.service.upload_place().map_err(|e| counted(&self.service.metrics, e))?;
        let file = receive(&self.service, first, &mut chunks)
            .await
            .map_err(|e| counted(&self.service.metrics, e))?;
        let (scene, replaced) =
            self.service.register(place, id, file).await.map_err(|e| counted(&self.service.metrics, e))?;
        Ok(Response::new(proto::PutSceneResponse { replaced, scene: Some(details(&scene)) }))
    }

    async fn delete(
        &self,
        request: Request<proto::DeleteSceneRequest>,
    ) -> Result<Response<proto::DeleteSceneResponse>, Status> {
        self.service
            .remove(bearer(request.metadata()), &request.get_ref().scene)
            .map_err(|e| counted(&self.service.metrics, e))?;
        Ok(Response::new(proto::DeleteSceneResponse {}))
    }
}
