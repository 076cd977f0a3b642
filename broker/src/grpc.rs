//! tonic adapters for the `Trajectories` and `PolicyFetch` services.
//!
//! This is the only code that builds a `tonic::Status`: [`BrokerError::status`] maps each
//! domain error exhaustively (validation -> InvalidArgument with the field, unknown version
//! or tag -> NotFound, shutting down -> Unavailable, I/O -> Internal, logged here; at the
//! edge, no or an unknown token -> Unauthenticated, a role not allowed -> PermissionDenied).
//!
//! [`EdgeLayer`] is the broker's one interceptor: every call passes [`crate::auth::Gate`]
//! before it reaches a service, and each refusal is counted by reason.
use crate::BrokerConfig;
use crate::auth::{Denied, Gate};
use crate::ingest::{self, ValidationError};
use crate::queue::Queue;
use crate::registry::{Registry, RegistryError};
use gallop_proto::code::Code;
use gallop_proto::pb::policy_fetch_server::PolicyFetch;
use gallop_proto::pb::trajectories_server::Trajectories;
use gallop_proto::pb::{
    BrokerStats, GetPolicyRequest, IngestReply, ListReply, ListRequest, PolicyInfo, PolicySnapshot,
    PromoteRequest, Promotion, PullRequest, SetTagRequest, StatsRequest, TrajectoryChunk,
    WatchRequest, get_policy_request,
};
use gallop_proto::security::Role;
use std::collections::BTreeMap;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::{mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

/// Every error the broker reports to a client.
#[derive(Debug, thiserror::Error)]
pub enum BrokerError {
    /// A chunk failed validation.
    #[error(transparent)]
    Invalid(#[from] ValidationError),
    /// Registry failure.
    #[error(transparent)]
    Registry(#[from] RegistryError),
    /// The request itself is malformed.
    #[error("bad request: {0}")]
    BadRequest(String),
    /// Shutting down.
    #[error("broker is shutting down")]
    ShuttingDown,
    /// Refused at the edge (token, role).
    #[error(transparent)]
    Denied(#[from] Denied),
}

impl BrokerError {
    /// The status sent to the client.
    pub fn status(&self) -> Status {
        match self {
            BrokerError::Invalid(e) => Code::InvalidArgument.status(e.to_string()),
            BrokerError::BadRequest(m) => Code::InvalidArgument.status(m.clone()),
            BrokerError::Registry(RegistryError::NotFound(m)) => Code::NotFound.status(m.clone()),
            BrokerError::Registry(RegistryError::Invalid(m)) => {
                Code::InvalidArgument.status(m.clone())
            }
            BrokerError::Registry(e @ RegistryError::Refused(_)) => {
                Code::FailedPrecondition.status(e.to_string())
            }
            BrokerError::Registry(e @ RegistryError::Io { .. }) => {
                tracing::error!("broker: {e}");
                Code::Internal.status("registry i/o failure")
            }
            BrokerError::ShuttingDown => Code::Unavailable.status("broker is shutting down"),
            BrokerError::Denied(d @ Denied::Unauthenticated(_)) => {
                Code::Unauthenticated.status(d.to_string())
            }
            BrokerError::Denied(d @ Denied::PermissionDenied { .. }) => {
                Code::PermissionDenied.status(d.to_string())
            }
        }
    }
}

/// State shared by both services.
pub struct Shared {
    /// The chunk queue.
    pub queue: Queue,
    /// The registry.
    pub registry: Mutex<Registry>,
    /// Bumped on every registry change, so watchers wake.
    pub registry_changed: watch::Sender<u64>,
    /// Settings.
    pub cfg: BrokerConfig,
    /// Chunks accepted.
    pub accepted: AtomicU64,
    /// Chunks rejected, by reason.
    pub rejected: Mutex<BTreeMap<String, u64>>,
    /// Recurrent state size of the latest policy (from its manifest).
    pub state_dim: Mutex<Option<usize>>,
    /// Ingest streams open now (one per connected actor).
    pub ingest_streams: AtomicU64,
    /// Payload bytes of the accepted chunks (`ingest::chunk_bytes`), for ingest rates.
    pub ingest_bytes: AtomicU64,
    /// Snapshots published since the broker started.
    pub published: AtomicU64,
    /// Set when the server shuts down, so long-lived streams (Watch, Pull) end and the
    /// graceful shutdown can complete.
    pub closing: watch::Sender<bool>,
    /// Who may call what.
    pub gate: Gate,
    /// Calls refused at the edge, by [`Denied::reason`].
    pub denied: Mutex<BTreeMap<String, u64>>,
}

impl Shared {
    /// Shared state over an opened registry, open to every caller.
    pub fn new(cfg: BrokerConfig, registry: Registry) -> Arc<Self> {
        Self::gated(cfg, registry, Gate::default())
    }

    /// Shared state whose calls pass `gate`.
    pub fn gated(cfg: BrokerConfig, registry: Registry, gate: Gate) -> Arc<Self> {
        let latest = registry.latest_version();
        let state_dim = registry
            .get(latest)
            .ok()
            .and_then(|s| s.manifest)
            .map(|m| m.recurrent_state_shape.iter().product::<u32>() as usize);
        Arc::new(Self {
            queue: Queue::new(cfg.queue_bytes, cfg.max_policy_lag),
            registry: Mutex::new(registry),
            registry_changed: watch::channel(latest).0,
            cfg,
            accepted: AtomicU64::new(0),
            rejected: Mutex::new(BTreeMap::new()),
            state_dim: Mutex::new(state_dim),
            ingest_streams: AtomicU64::new(0),
            ingest_bytes: AtomicU64::new(0),
            published: AtomicU64::new(0),
            closing: watch::channel(false).0,
            gate,
            denied: Mutex::new(BTreeMap::new()),
        })
    }

    /// The edge check of one call: the caller's role (None on an open broker); a refusal
    /// is counted and logged.
    pub fn admit(&self, path: &str, authorization: Option<&[u8]>) -> Result<Option<Role>, Denied> {
        self.gate.check(path, authorization).inspect_err(|d| {
            *self.denied.lock().unwrap().entry(d.reason()).or_default() += 1;
            tracing::warn!("broker: refused {path}: {d}");
        })
    }

    fn latest(&self) -> u64 {
        self.registry.lock().unwrap().latest_version()
    }

    /// Validates and enqueues one chunk; a rejection is counted by reason.
    pub async fn accept(&self, chunk: TrajectoryChunk) -> Result<(), BrokerError> {
        let state_dim = *self.state_dim.lock().unwrap();
        if let Err(e) = ingest::validate(&chunk, self.cfg.max_transitions, state_dim) {
            *self
                .rejected
                .lock()
                .unwrap()
                .entry(format!("{}:{}", e.field, e.kind()))
                .or_default() += 1;
            tracing::warn!("broker: rejected chunk {} of {}: {e}", chunk.chunk_seq, chunk.actor_id);
            return Err(e.into());
        }
        let size = ingest::chunk_bytes(&chunk);
        self.queue.push(chunk, size).await;
        self.accepted.fetch_add(1, Ordering::Relaxed);
        self.ingest_bytes.fetch_add(size, Ordering::Relaxed);
        Ok(())
    }

    /// The status an Ingest stream ends with when reading its next chunk failed: a chunk
    /// over `max_message_bytes` (tonic refuses it from its length prefix, OUT_OF_RANGE) is
    /// counted as rejected and answered RESOURCE_EXHAUSTED; anything else (a broken stream)
    /// passes through.
    fn stream_error(&self, s: Status) -> Status {
        if s.code() != tonic::Code::OutOfRange {
            return s;
        }
        *self.rejected.lock().unwrap().entry("message:oversized".into()).or_default() += 1;
        tracing::warn!("broker: rejected an oversized chunk: {}", s.message());
        Code::ResourceExhausted.status(format!(
            "chunk too large (broker.max_message_bytes = {}): {}",
            self.cfg.max_message_bytes,
            s.message()
        ))
    }

    /// Counts an open ingest stream until the guard drops.
    fn open_stream(self: &Arc<Self>) -> StreamGuard {
        self.ingest_streams.fetch_add(1, Ordering::Relaxed);
        StreamGuard(self.clone())
    }

    /// Counters.
    pub fn stats(&self) -> BrokerStats {
        let rejected = self.rejected.lock().unwrap().clone();
        BrokerStats {
            chunks_accepted: self.accepted.load(Ordering::Relaxed),
            chunks_rejected: rejected.values().sum(),
            chunks_stale: self.queue.stale.load(Ordering::Relaxed),
            queue_bytes: self.queue.bytes(),
            queue_chunks: self.queue.len() as u64,
            latest_version: self.latest(),
            rejected_by_reason: rejected.into_iter().collect(),
            ingest_streams: self.ingest_streams.load(Ordering::Relaxed),
            denied_by_reason: self.denied.lock().unwrap().clone().into_iter().collect(),
        }
    }
}

/// Decrements [`Shared::ingest_streams`] when an ingest call ends, however it ends.
struct StreamGuard(Arc<Shared>);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.ingest_streams.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The broker's edge: wraps every service, so each call is admitted by [`Shared::admit`]
/// (token and role) before any service code runs.
#[derive(Clone)]
pub struct EdgeLayer(pub Arc<Shared>);

impl<S> tower_layer::Layer<S> for EdgeLayer {
    type Service = Edge<S>;
    fn layer(&self, inner: S) -> Edge<S> {
        Edge { inner, shared: self.0.clone() }
    }
}

/// [`EdgeLayer`]'s service.
#[derive(Clone)]
pub struct Edge<S> {
    inner: S,
    shared: Arc<Shared>,
}

type EdgeFuture<R, E> = Pin<Box<dyn std::future::Future<Output = Result<R, E>> + Send>>;

impl<S, B, RB> tonic::codegen::Service<tonic::codegen::http::Request<B>> for Edge<S>
where
    S: tonic::codegen::Service<
            tonic::codegen::http::Request<B>,
            Response = tonic::codegen::http::Response<RB>,
        >,
    S::Future: Send + 'static,
    RB: Default + Send + 'static,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = EdgeFuture<S::Response, S::Error>;

    fn poll_ready(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: tonic::codegen::http::Request<B>) -> Self::Future {
        let auth =
            req.headers().get(tonic::codegen::http::header::AUTHORIZATION).map(|v| v.as_bytes());
        match self.shared.admit(req.uri().path(), auth) {
            Ok(role) => {
                // Services that record who did something (Promote) read it from here.
                req.extensions_mut().insert(Caller(role));
                Box::pin(self.inner.call(req))
            }
            Err(d) => {
                let response = BrokerError::Denied(d).status().into_http();
                Box::pin(async move { Ok(response) })
            }
        }
    }
}

/// The role of the caller's token, put on each admitted request by [`Edge`] (None: an
/// open broker).
#[derive(Debug, Clone, Copy)]
pub struct Caller(pub Option<Role>);

impl Caller {
    /// Who the registry records: the role's name, or "open".
    fn of<T>(req: &Request<T>) -> &'static str {
        req.extensions().get::<Caller>().and_then(|c| c.0).map_or("open", Role::name)
    }
}

/// The `Trajectories` service.
#[derive(Clone)]
pub struct TrajectoriesService(pub Arc<Shared>);
/// The `PolicyFetch` service.
#[derive(Clone)]
pub struct PolicyFetchService(pub Arc<Shared>);

/// Resolves once the server starts shutting down.
pub(crate) async fn until_closed(rx: &mut watch::Receiver<bool>) {
    loop {
        let closed = *rx.borrow_and_update();
        if closed || rx.changed().await.is_err() {
            return;
        }
    }
}

type Stream<T> = Pin<Box<dyn tokio_stream::Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl Trajectories for TrajectoriesService {
    async fn ingest(
        &self,
        req: Request<Streaming<TrajectoryChunk>>,
    ) -> Result<Response<IngestReply>, Status> {
        let mut stream = req.into_inner();
        let mut closing = self.0.closing.subscribe();
        let _open = self.0.open_stream();
        let mut accepted = 0;
        // A broken stream (actor killed mid-message) ends here; its partial chunk never
        // decodes. On shutdown the stream ends with UNAVAILABLE so the drain can finish (the
        // actor reconnects to the next broker).
        loop {
            let next = tokio::select! {
                m = stream.message() => m.map_err(|s| self.0.stream_error(s))?,
                _ = until_closed(&mut closing) => return Err(BrokerError::ShuttingDown.status()),
            };
            let Some(chunk) = next else { break };
            self.0.accept(chunk).await.map_err(|e| e.status())?;
            accepted += 1;
        }
        Ok(Response::new(IngestReply { accepted }))
    }

    type PullStream = Stream<TrajectoryChunk>;

    async fn pull(&self, req: Request<PullRequest>) -> Result<Response<Self::PullStream>, Status> {
        let PullRequest { count, min_policy_version } = req.into_inner();
        let shared = self.0.clone();
        let mut closing = shared.closing.subscribe();
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            for _ in 0..count {
                let s = shared.clone();
                let chunk = tokio::select! {
                    c = shared.queue.pop(move || s.latest(), min_policy_version) => c,
                    _ = until_closed(&mut closing) => {
                        let _ = tx.send(Err(BrokerError::ShuttingDown.status())).await;
                        return;
                    }
                    _ = tx.closed() => return,
                };
                if tx.send(Ok(chunk)).await.is_err() {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn publish(&self, req: Request<PolicySnapshot>) -> Result<Response<PolicyInfo>, Status> {
        let snap = req.into_inner();
        let info = self
            .0
            .registry
            .lock()
            .unwrap()
            .publish(&snap)
            .map_err(|e| BrokerError::from(e).status())?;
        if let Some(m) = &snap.manifest {
            *self.0.state_dim.lock().unwrap() =
                Some(m.recurrent_state_shape.iter().product::<u32>() as usize);
        }
        self.0.registry_changed.send_replace(info.version);
        self.0.published.fetch_add(1, Ordering::Relaxed);
        tracing::debug!("broker: published version {}", info.version);
        Ok(Response::new(info))
    }

    async fn stats(&self, _: Request<StatsRequest>) -> Result<Response<BrokerStats>, Status> {
        Ok(Response::new(self.0.stats()))
    }
}

#[tonic::async_trait]
impl PolicyFetch for PolicyFetchService {
    async fn get(
        &self,
        req: Request<GetPolicyRequest>,
    ) -> Result<Response<PolicySnapshot>, Status> {
        let reg = self.0.registry.lock().unwrap();
        let version = match req.into_inner().selector {
            Some(get_policy_request::Selector::Version(v)) => v,
            Some(get_policy_request::Selector::Tag(t)) => reg.resolve(&t).ok_or_else(|| {
                BrokerError::Registry(RegistryError::NotFound(format!("tag {t}"))).status()
            })?,
            None => {
                return Err(
                    BrokerError::BadRequest("selector: give a version or a tag".into()).status()
                );
            }
        };
        reg.get(version).map(Response::new).map_err(|e| BrokerError::from(e).status())
    }

    type WatchStream = Stream<PolicySnapshot>;

    async fn watch(
        &self,
        req: Request<WatchRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let WatchRequest { tag, after_version } = req.into_inner();
        let shared = self.0.clone();
        let mut changed = shared.registry_changed.subscribe();
        let mut closing = shared.closing.subscribe();
        let (tx, rx) = mpsc::channel(2);
        tokio::spawn(async move {
            let mut sent = after_version;
            loop {
                let snap = {
                    let reg = shared.registry.lock().unwrap();
                    reg.resolve(&tag).filter(|&v| v > sent).map(|v| reg.get(v))
                };
                match snap {
                    Some(Ok(s)) => {
                        sent = s.version;
                        if tx.send(Ok(s)).await.is_err() {
                            return;
                        }
                    }
                    Some(Err(e)) => {
                        let _ = tx.send(Err(BrokerError::from(e).status())).await;
                        return;
                    }
                    None => {}
                }
                tokio::select! {
                    r = changed.changed() => if r.is_err() { return },
                    _ = tx.closed() => return,
                    _ = until_closed(&mut closing) => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn list(&self, _: Request<ListRequest>) -> Result<Response<ListReply>, Status> {
        let reg = self.0.registry.lock().unwrap();
        Ok(Response::new(ListReply { policies: reg.list(), promotions: reg.promotions().to_vec() }))
    }

    async fn set_tag(&self, req: Request<SetTagRequest>) -> Result<Response<PolicyInfo>, Status> {
        let SetTagRequest { tag, version } = req.into_inner();
        let info = self
            .0
            .registry
            .lock()
            .unwrap()
            .set_tag(&tag, version)
            .map_err(|e| BrokerError::from(e).status())?;
        // Wake watchers: a tag now points elsewhere (the version counter itself is unchanged).
        self.0.registry_changed.send_modify(|_| ());
        Ok(Response::new(info))
    }

    async fn promote(&self, req: Request<PromoteRequest>) -> Result<Response<PolicyInfo>, Status> {
        let by = Caller::of(&req).to_string();
        let PromoteRequest { version, incumbent, metric, score, incumbent_score, reason, force } =
            req.into_inner();
        let at_unix_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as u64);
        let record = Promotion {
            version,
            previous: incumbent,
            by,
            metric,
            score,
            previous_score: incumbent_score,
            reason,
            forced: force,
            at_unix_ms,
        };
        let info = self
            .0
            .registry
            .lock()
            .unwrap()
            .promote(record)
            .map_err(|e| BrokerError::from(e).status())?;
        tracing::info!("broker: promoted version {version} ({:?})", info.promotion);
        self.0.registry_changed.send_modify(|_| ());
        Ok(Response::new(info))
    }
}
