//! The broker server: both services plus grpc.health.v1 and reflection, behind the edge
//! layer (tokens per role) and, when `[security.tls]` has a certificate, TLS.
use crate::BrokerConfig;
use crate::auth::Gate;
use crate::grpc::{EdgeLayer, PolicyFetchService, Shared, TrajectoriesService, until_closed};
use crate::registry::{Registry, RegistryError};
use gallop_proto::MAX_MESSAGE_BYTES;
use gallop_proto::pb::policy_fetch_server::PolicyFetchServer;
use gallop_proto::pb::trajectories_server::TrajectoriesServer;
use gallop_proto::security::{SecurityConfig, SecurityError};
use std::future::Future;
use std::path::Path;
use std::sync::Arc;
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;

/// How long a graceful shutdown waits for clients to close their connections.
pub const DRAIN: std::time::Duration = std::time::Duration::from_secs(5);

/// Why the server stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The registry did not open.
    #[error(transparent)]
    Registry(#[from] RegistryError),
    /// Transport failure.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    /// Reflection setup failed.
    #[error("reflection: {0}")]
    Reflection(String),
    /// A `[security]` setting or file is wrong.
    #[error(transparent)]
    Security(#[from] SecurityError),
}

/// Serves the broker on `listener` until `shutdown` resolves; returns the shared state
/// through `on_ready` first (single-node mode and tests read counters from it).
pub async fn run(
    listener: TcpListener,
    cfg: BrokerConfig,
    security: &SecurityConfig,
    registry_dir: &Path,
    on_ready: impl FnOnce(Arc<Shared>),
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServerError> {
    let tls = security.server_tls()?;
    let gate = Gate::new(security.tokens.load_all()?);
    let addr = listener.local_addr().map(|a| a.to_string()).unwrap_or_default();
    if !gate.enabled() && !listener.local_addr().is_ok_and(|a| a.ip().is_loopback()) {
        tracing::warn!(
            "broker: {addr} is not loopback and [security.tokens] is empty: anyone who reaches it may push chunks, publish and retag"
        );
    }
    let registry = Registry::open(registry_dir)?.keep_versions(cfg.keep_versions);
    let shared = Shared::gated(cfg, registry, gate);
    on_ready(shared.clone());
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<TrajectoriesServer<TrajectoriesService>>().await;
    health_reporter.set_serving::<PolicyFetchServer<PolicyFetchService>>().await;
    // Both reflection versions: grpcurl and tonic clients speak v1; Python's
    // grpcio-reflection, Postman and older grpcurl only v1alpha.
    let described = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(gallop_proto::pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection = described().build_v1().map_err(|e| ServerError::Reflection(e.to_string()))?;
    let reflection_v1alpha =
        described().build_v1alpha().map_err(|e| ServerError::Reflection(e.to_string()))?;
    let traj = TrajectoriesServer::new(TrajectoriesService(shared.clone()))
        .max_decoding_message_size(
            shared.cfg.max_message_bytes.min(MAX_MESSAGE_BYTES as u64) as usize
        )
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    // Its requests are a version, a tag or nothing: 64 KiB is plenty.
    let fetch = PolicyFetchServer::new(PolicyFetchService(shared.clone()))
        .max_decoding_message_size(64 << 10)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    tracing::info!(
        "broker: serving gallop.v1.Trajectories, gallop.v1.PolicyFetch, grpc.health.v1{} on {addr} ({}, {})",
        if security.reflection { ", reflection" } else { "" },
        if tls.is_some() { "TLS" } else { "plaintext" },
        if shared.gate.enabled() { "tokens required" } else { "no tokens" },
    );
    // On shutdown, end the long-lived streams first so the graceful drain can finish; a
    // client that keeps a connection open anyway gets DRAIN, then the server stops.
    let closing = shared.clone();
    let shutdown = async move {
        shutdown.await;
        closing.closing.send_replace(true);
    };
    let mut closed = shared.closing.subscribe();
    let drain_deadline = async move {
        until_closed(&mut closed).await;
        tokio::time::sleep(DRAIN).await;
    };
    // Keep-alive pings find clients that vanished without closing (a killed container, a
    // cut network), so their streams end instead of holding the queue's consumers.
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder.tls_config(tls)?;
    }
    // HTTP/2 flow-control windows bound what each client can have in flight unread (hyper's
    // server default lets a stream buffer 2 MB: 64 actors held 190 MB besides the queue).
    let window = shared.cfg.stream_window_bytes.clamp(65_535, i32::MAX as u64) as u32;
    let serve = builder
        .http2_keepalive_interval(Some(gallop_proto::client::KEEPALIVE))
        .http2_keepalive_timeout(Some(gallop_proto::client::KEEPALIVE_TIMEOUT))
        .initial_stream_window_size(Some(window))
        .initial_connection_window_size(Some(window.saturating_mul(2)))
        .layer(EdgeLayer(shared.clone()))
        .add_service(health)
        .add_optional_service(security.reflection.then_some(reflection))
        .add_optional_service(security.reflection.then_some(reflection_v1alpha))
        .add_service(traj)
        .add_service(fetch)
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown);
    tokio::select! {
        r = serve => r?,
        _ = drain_deadline => tracing::warn!("broker: connections still open {DRAIN:?} after shutdown began; stopping"),
    }
    Ok(())
}
