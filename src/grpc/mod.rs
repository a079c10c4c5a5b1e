//! The gRPC transport, and the only code that knows tonic: `ascore.v1.Localizer`, `ascore.v1.Scenes` and
//! `ascore.v1.Jobs` (proto/ascore/v1/ascore.proto, compiled by build.rs), the standard health service
//! (`grpc.health.v1`: the overall service and one entry per scene, NOT_SERVING while draining), server
//! reflection, gzip, and the mapping of [`crate::Error`] to gRPC status codes ([`status`]).
//!
//! Handlers are extract -> [`Service`] -> map, as in `api`: the same checks, metrics, bounds and tokens.
//! gRPC listens on its own port (`grpc_listen`, off when unset): HTTP/1.1 clients and gRPC's HTTP/2 each get a
//! connection loop built for them, and one port per protocol is what load balancers and Kubernetes probes expect.

mod convert;
mod jobs;
mod localizer;
mod scenes;
pub mod status;

use std::collections::BTreeSet;
use std::time::Duration;

use tokio_stream::StreamExt;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::metadata::MetadataMap;

use crate::Error;
use crate::service::Service;

/// The generated messages and services of `ascore.v1`.
#[allow(clippy::all, clippy::pedantic, missing_docs, unused_qualifications)]
pub mod proto {
    tonic::include_proto!("ascore.v1");

    /// The file descriptor set of ascore.proto, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/ascore_descriptor.bin"));
}

/// The name a scene's health entry has: `ascore.v1.Scene/<id>`.
pub fn scene_health_name(id: &str) -> String {
    format!("ascore.v1.Scene/{id}")
}

/// How often the health entries follow the registered scenes and the drain.
const HEALTH_REFRESH: Duration = Duration::from_millis(250);

/// The token of an `authorization: Bearer <token>` metadata entry.
fn bearer(metadata: &MetadataMap) -> Option<&str> {
    crate::service::bearer_token(metadata.get("authorization")?.to_str().ok()?)
}

/// Keeps the health entries in step with the registry: SERVING for the overall service and each scene, the
/// overall service NOT_SERVING once draining, entries of deleted scenes cleared.
async fn follow_health(service: Service, mut reporter: tonic_health::server::HealthReporter) {
    use tonic_health::ServingStatus;
    let mut reported = BTreeSet::new();
    loop {
        let overall = if service.is_draining() { ServingStatus::NotServing } else { ServingStatus::Serving };
        reporter.set_service_status("", overall).await;
        let scenes: BTreeSet<String> = service
            .registry
            .list()
            .unwrap_or_default()
            .iter()
            .map(|s| scene_health_name(s.id.as_str()))
            .collect();
        for gone in reported.difference(&scenes) {
            reporter.clear_service_status(gone).await;
        }
        for name in &scenes {
            reporter.set_service_status(name, overall).await;
        }
        reported = scenes;
        tokio::time::sleep(HEALTH_REFRESH).await;
    }
}

/// Serves gRPC on `listener` until `shutdown` resolves; then health turns NOT_SERVING, new calls are refused
/// and calls in flight get `drain_timeout_ms` before the remaining connections are closed.
pub async fn serve(
    service: Service,
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), Error> {
    let address = listener.local_addr().map_err(|e| Error::Internal(e.to_string()))?;
    let (reporter, health) = tonic_health::server::health_reporter();
    let follower = tokio::spawn(follow_health(service.clone(), reporter));
    // Reflection in both versions: grpcurl and tonic ask for v1, grpcio's reflection client for v1alpha.
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_error = |e| Error::Internal(format!("gRPC reflection: {e}"));
    let reflection_v1 = reflection().build_v1().map_err(reflection_error)?;
    let reflection_v1alpha = reflection().build_v1alpha().map_err(reflection_error)?;
    let config = service.config.clone();
    // A localize message holds one image; a scene upload arrives in chunks, each under the same bound.
    let message_limit = config.max_image_bytes + 64 * 1024;
    let localizer = proto::localizer_server::LocalizerServer::new(localizer::Localizer::new(service.clone()))
        .max_decoding_message_size(message_limit)
        .accept_compressed(tonic::codec::CompressionEncoding::Gzip)
        .send_compressed(tonic::codec::CompressionEncoding::Gzip);
    let scenes = proto::scenes_server::ScenesServer::new(scenes::Scenes::new(service.clone()))
        .max_decoding_message_size(message_limit)
        .accept_compressed(tonic::codec::CompressionEncoding::Gzip)
        .send_compressed(tonic::codec::CompressionEncoding::Gzip);
    let jobs = proto::jobs_server::JobsServer::new(jobs::Jobs::new(service.clone()))
        .max_decoding_message_size(message_limit)
        .accept_compressed(tonic::codec::CompressionEncoding::Gzip)
        .send_compressed(tonic::codec::CompressionEncoding::Gzip);
    tracing::info!(%address, "serving gRPC");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    // No Nagle: an answer is one small write after the headers, and with Nagle's algorithm against the client's
    // delayed ACK it waited 40 ms (measured: 92 ms end to end against 49 ms in the pipeline).
    let incoming = TcpListenerStream::new(listener).map(|stream| {
        stream.inspect(|s| {
            let _ = s.set_nodelay(true);
        })
    });
    // No server-wide deadline: a LocalizeStream lives as long as the phone streams, and each photo in it, as each
    // unary query, gets `request_timeout_ms` inside `Service::localize`; an upload gets `upload_timeout_ms`. Calls in
    // flight on one connection are bounded as HTTP's requests per client (`max_requests_per_client`).
    let streams_per_connection = config.transport.max_requests_per_client.map(|n| n as u32);
    let server = tonic::transport::Server::builder()
        .max_concurrent_streams(streams_per_connection)
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(localizer)
        .add_service(scenes)
        .add_service(jobs)
        .serve_with_incoming_shutdown(incoming, async move {
            let _ = stopped.await;
        });
    let drain = config.transport.drain_timeout;
    let draining = service.clone();
    let signal = async move {
        shutdown.await;
        draining.begin_draining();
        tracing::info!(drain_timeout_ms = drain.as_millis() as u64, "gRPC: draining calls in flight");
        let _ = stop.send(());
        tokio::time::sleep(drain).await;
    };
    tokio::pin!(server);
    let served = tokio::select! {
        served = &mut server => served.map_err(|e| Error::Internal(format!("gRPC server: {e}"))),
        () = signal => {
            // The drain's deadline passed with calls still open: stop waiting for them.
            Ok(())
        }
    };
    follower.abort();
    tracing::info!("gRPC stopped");
    served
}
