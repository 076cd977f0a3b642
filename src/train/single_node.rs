//! Single-node training (`gallop train`): broker, learner and actors in one process,
//! talking real gRPC over loopback.
use super::learner::{LearnerTask, spawn_learner};
use super::metrics::{self, Metrics};
use super::run::Run;
use crate::wiring::{actor_settings, trust};
use anyhow::{Context, Result};
use gallop_actor::stream::ActorStats;
use gallop_proto::security::Role;
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Single-node training: broker, learner and actors in this process over loopback gRPC;
/// with `run.metrics_listen`, one metrics endpoint for all three. `[security]` applies as in a
/// cluster (tokens per role, TLS when the broker has a certificate, signed snapshots).
pub async fn train(run: Run, shutdown: impl Future<Output = ()>) -> Result<()> {
    let (cfg, run_dir) = (&run.cfg, &run.dir);
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let scheme = if cfg.security.tls.cert.is_empty() { "http" } else { "https" };
    // TLS verifies the broker's name: its certificate names localhost (`gallop certs`).
    let host = if scheme == "https" { "localhost".to_string() } else { "127.0.0.1".to_string() };
    let url = format!("{scheme}://{host}:{}", listener.local_addr()?.port());
    let security = cfg.security.clone();
    let trust = trust(cfg)?;
    let (broker_stop, broker_rx) = tokio::sync::oneshot::channel::<()>();
    let registry = if cfg.broker.registry_dir.is_empty() {
        run_dir.join("registry")
    } else {
        PathBuf::from(&cfg.broker.registry_dir)
    };
    let broker_cfg = cfg.broker.clone();
    let (ready_tx, ready) = tokio::sync::oneshot::channel();
    let broker = tokio::spawn(async move {
        gallop_broker::server::run(
            listener,
            broker_cfg,
            &security,
            &registry,
            |shared| drop(ready_tx.send(shared)),
            async {
                let _ = broker_rx.await;
            },
        )
        .await
    });
    let (actor_stop, _) = tokio::sync::broadcast::channel::<()>(1);
    let mut actors = Vec::new();
    let mut actor_stats = Vec::new();
    let turns = cfg.run.take_turns.then(|| Arc::new(AtomicBool::new(false)));
    for k in 0..cfg.actor.num_actors {
        let mut settings = actor_settings(cfg, k as u64);
        // One actor records (`actor.record_every`) into the run folder.
        settings.record_dir = (k == 0).then(|| run_dir.join("episodes"));
        settings.trust = trust.clone();
        settings.pause = turns.clone();
        let mut rx = actor_stop.subscribe();
        let broker = cfg.security.broker(&url, Role::Actor)?;
        let stats = Arc::new(ActorStats::default());
        actor_stats.push(stats.clone());
        actors.push(tokio::spawn(async move {
            gallop_actor::stream::run_counted(broker, settings, stats, async move {
                let _ = rx.recv().await;
            })
            .await
        }));
    }
    let metrics = match &run.metrics_listen {
        Some(addr) => {
            let shared = ready.await.context("the broker did not start")?;
            metrics::start(Some(addr.as_str()), || Metrics::new(true, Some(shared), actor_stats))
                .await?
        }
        None => None,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let dial = cfg.security.broker(&url, Role::Learner)?;
    let task =
        LearnerTask { broker: dial, run: run.clone(), stop: stop.clone(), metrics, busy: turns };
    let learner = spawn_learner(task)?;
    tokio::pin!(learner);
    tokio::pin!(shutdown);
    let result = tokio::select! {
        r = &mut learner => r,
        _ = &mut shutdown => {
            eprintln!("gallop: stopping after the current update (checkpointing)...");
            stop.store(true, Ordering::Relaxed);
            let _ = actor_stop.send(());
            (&mut learner).await
        }
    };
    // Actors drop their chunk in progress; the broker ends its streams and drains. Both get
    // a bounded grace period so a stuck peer cannot hold the process.
    let _ = actor_stop.send(());
    for a in actors {
        let _ = tokio::time::timeout(std::time::Duration::from_secs(5), a).await;
    }
    let _ = broker_stop.send(());
    let _ = tokio::time::timeout(std::time::Duration::from_secs(5), broker).await;
    result?
}
