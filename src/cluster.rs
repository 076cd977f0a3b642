//! The cluster's processes besides the learner (`train::learner`): `gallop broker` (ingest,
//! registry, policy fetch, with its metrics endpoint once it runs) and `gallop actor` (one
//! actor streaming to a broker).
use crate::config::ConfigArgs;
use crate::train::metrics::{self, Metrics};
use crate::wiring::{actor_settings, trust};
use anyhow::{Context, Result};
use gallop_actor::stream::ActorStats;
use gallop_proto::security::Role;
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;

/// `gallop broker` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct BrokerArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Listen address (overrides broker.listen).
    #[arg(long)]
    pub listen: Option<String>,
    /// Registry folder (overrides broker.registry_dir; default "registry").
    #[arg(long)]
    pub registry: Option<PathBuf>,
    /// Serve Prometheus metrics (GET /metrics) on this address.
    #[arg(long)]
    pub metrics_listen: Option<String>,
}

/// Runs the broker until `shutdown`.
pub async fn broker(args: &BrokerArgs, shutdown: impl Future<Output = ()>) -> Result<()> {
    let cfg = args.config.load()?;
    let addr = args.listen.clone().unwrap_or(cfg.broker.listen.clone());
    let registry = args.registry.clone().unwrap_or_else(|| {
        let dir = &cfg.broker.registry_dir;
        PathBuf::from(if dir.is_empty() { "registry" } else { dir })
    });
    let listener =
        tokio::net::TcpListener::bind(&addr).await.with_context(|| format!("bind {addr}"))?;
    let local = listener.local_addr()?;
    let (ready_tx, ready) = tokio::sync::oneshot::channel();
    // "listening" only once it is: after the TLS files and the registry loaded.
    let on_ready = |shared| {
        eprintln!("gallop broker listening on {local}");
        drop(ready_tx.send(shared))
    };
    let server = gallop_broker::server::run(
        listener,
        cfg.broker,
        &cfg.security,
        &registry,
        on_ready,
        shutdown,
    );
    // The broker's counters exist once it runs: the endpoint starts when it is ready.
    let with_metrics = async {
        if let Ok(shared) = ready.await {
            metrics::start(args.metrics_listen.as_deref(), || {
                Metrics::new(false, Some(shared), Vec::new())
            })
            .await?;
        }
        std::future::pending::<Result<()>>().await
    };
    tokio::select! {
        r = server => r?,
        r = with_metrics => r?,
    }
    Ok(())
}

/// `gallop actor` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ActorArgs {
    /// Broker URL.
    #[arg(long)]
    pub broker: String,
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Seed of this actor (default: a fresh one per start, so replicas differ).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Serve Prometheus metrics (GET /metrics) on this address.
    #[arg(long)]
    pub metrics_listen: Option<String>,
    /// Record an episode every `actor.record_every` policy versions into this folder.
    #[arg(long)]
    pub record_dir: Option<PathBuf>,
}

/// Runs one actor until `shutdown`.
pub async fn actor(args: &ActorArgs, shutdown: impl Future<Output = ()>) -> Result<()> {
    let cfg = args.config.load()?;
    let seed = args.seed.unwrap_or_else(fresh_seed);
    let mut settings = actor_settings(&cfg, seed);
    settings.record_dir = args.record_dir.clone();
    settings.trust = trust(&cfg)?;
    let broker = cfg.security.broker(&args.broker, Role::Actor)?;
    let stats = Arc::new(ActorStats::default());
    metrics::start(args.metrics_listen.as_deref(), || {
        Metrics::new(false, None, vec![stats.clone()])
    })
    .await?;
    gallop_actor::stream::run_counted(broker, settings, stats, shutdown).await?;
    Ok(())
}

/// A seed no other actor start is likely to share (clock and process id, through
/// SplitMix64 so nearby clock values land far apart): replicas started from one compose or
/// Kubernetes spec must not simulate the same episodes.
fn fresh_seed() -> u64 {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    gallop_learner::rng::SplitMix64::new(
        (t.as_nanos() as u64) ^ ((std::process::id() as u64) << 32),
    )
    .next_u64()
        % 1_000_000
}
