//! `ascore.v1.Localizer`: `Localize` (one photo) and `LocalizeStream` (photos over one call, answers in order).

use std::pin::Pin;

use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::proto::{self, localizer_server};
use super::{bearer, status::counted};
use crate::Error;
use crate::geometry::BrownConrady;
use crate::service::{Scope, Service, Transport, input};

/// The service's handlers.
#[derive(Debug, Clone)]
pub struct Localizer {
    service: Service,
}

impl Localizer {
    pub fn new(service: Service) -> Self {
        Self { service }
    }
}

/// One photo through the service, as HTTP's handler does it: checks before the image is used (token, scene,
/// options, capacity), the intrinsics at the edge, then the pipeline. Counted like an HTTP query.
async fn localize_one(
    service: &Service,
    token: Option<&str>,
    request: proto::LocalizeRequest,
) -> Result<crate::localize::Localization, Error> {
    let proto::LocalizeRequest { scene, image, fx, fy, cx, cy, distortion, axes, directions } = request;
    let target = service.prepare_localize(Transport::Grpc, token, &scene, || {
        let directions = directions.join(",");
        input::options(
            (!axes.is_empty()).then_some(axes.as_str()),
            (!directions.is_empty()).then_some(&directions),
        )
    })?;
    service.check_capacity(&target)?;
    let d = distortion.unwrap_or_default();
    let distortion = BrownConrady { k1: d.k1, k2: d.k2, p1: d.p1, p2: d.p2, k3: d.k3 };
    let camera =
        input::camera(fx, fy, cx, cy, distortion).map_err(|e| service.localize_failed(&target, e))?;
    service.localize(target, image, camera).await
}

type AnswerStream = Pin<Box<dyn Stream<Item = Result<proto::Localization, Status>> + Send>>;

#[tonic::async_trait]
impl localizer_server::Localizer for Localizer {
    async fn localize(
        &self,
        request: Request<proto::LocalizeRequest>,
    ) -> Result<Response<proto::Localization>, Status> {
        let token = bearer(request.metadata()).map(str::to_owned);
        let answer = localize_one(&self.service, token.as_deref(), request.into_inner())
            .await
            .map_err(|e| counted(&self.service.metrics, e))?;
        Ok(Response::new((&answer).into()))
    }

    type LocalizeStreamStream = AnswerStream;

    /// Photos are answered one at a time, in order, so a stream holds at most one worker. The next photo is read
    /// once the last answer has been handed to the transport (a channel of one): answers a client does not read
    /// wait in HTTP/2's flow-control window (64 KiB by default, some tens of answers), and beyond it the stream
    /// stops reading photos, so a slow client slows its own stream and nothing else. A photo that gets an error
    /// ends the stream with that error's status.
    async fn localize_stream(
        &self,
        request: Request<Streaming<proto::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStreamStream>, Status> {
        let token = bearer(request.metadata()).map(str::to_owned);
        self.service
            .authorize(Scope::Query, token.as_deref())
            .map_err(|e| counted(&self.service.metrics, e))?;
        let mut photos = request.into_inner();
        let service = self.service.clone();
        let (answers, received) = tokio::sync::mpsc::channel(1);
        tokio::spawn(async move {
            loop {
                let photo = match photos.message().await {
                    Ok(Some(photo)) => photo,
                    Ok(None) => break,
                    Err(error) => {
                        let _ = answers.send(Err(error)).await;
                        break;
                    }
                };
                let answer = localize_one(&service, token.as_deref(), photo).await;
                let failed = answer.is_err();
                let message =
                    answer.map(|a| proto::Localization::from(&a)).map_err(|e| counted(&service.metrics, e));
                if answers.send(message).await.is_err() || failed {
                    break; // the client went away, or the stream ends with the error just sent
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(received))))
    }
}
