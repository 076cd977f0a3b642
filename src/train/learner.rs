//! The learner as a process (`gallop learner`), and the learner half of single-node
//! training: the runner on a blocking thread with its progress bar, metrics and automatic
//! promotion gate beside it.
use super::metrics::Metrics;
use super::run::Run;
use crate::config::GallopConfig;
use crate::progress::Progress;
use crate::wiring::{robot_manifest, signer, tracking_fraction, trust};
use anyhow::{Context, Result};
use gallop_learner::runner::{IterationLog, RunnerSettings};
use gallop_proto::client::Broker;
use gallop_proto::security::Role;
use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

fn describe(cfg: &GallopConfig, l: &IterationLog) -> String {
    format!(
        "| {:.0} samples/s | tracking {:.2} of max | reward {:.4} | ep len {}",
        l.steps_per_s,
        tracking_fraction(cfg, &l.reward),
        l.mean_reward,
        l.mean_episode_length.map(|x| format!("{x:.0}")).unwrap_or_else(|| "-".into()),
    )
}

/// The learner half of a run: what it dials, when it stops, and what it feeds.
pub struct LearnerTask {
    /// The broker, dialled with the learner's role.
    pub broker: Broker,
    /// The config, run folder and checkpoint.
    pub run: Run,
    /// Set to stop after the current update (the runner checkpoints first).
    pub stop: Arc<AtomicBool>,
    /// The Prometheus families the runner's iteration log feeds, if served.
    pub metrics: Option<Arc<Metrics>>,
    /// Single node's turn-taking flag (`run.take_turns`): up while the learner updates.
    pub busy: Option<Arc<AtomicBool>>,
}

/// Starts the learner on a blocking thread (with the automatic promotion gate beside it
/// when `[promotion] every` > 0); the handle ends when the runner does.
pub fn spawn_learner(task: LearnerTask) -> Result<tokio::task::JoinHandle<Result<()>>> {
    let LearnerTask { broker, run, stop, metrics, busy } = task;
    let Run { cfg, dir: run_dir, checkpoint: resume, .. } = run;
    let gate = start_promotion(&broker, &cfg, &run_dir)?;
    std::fs::create_dir_all(&run_dir).with_context(|| format!("create {}", run_dir.display()))?;
    gallop_proto::durable::write_atomic(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())
        .context("write config.toml")?;
    let settings = RunnerSettings {
        learner: cfg.learner.clone(),
        manifest: robot_manifest(&cfg)?,
        run_dir: run_dir.clone(),
        iterations: cfg.run.iterations,
        resume,
        config_toml: cfg.to_toml(),
        signer: signer(&cfg)?,
        busy,
        scan_mirror: cfg.env.scan.enabled.then(|| cfg.env.scan.mirror()).flatten(),
    };
    let handle = tokio::runtime::Handle::current();
    Ok(tokio::task::spawn_blocking(move || {
        let mut pb: Option<Progress> = None;
        let total = settings.iterations;
        let ppo = gallop_learner::runner::run(broker, settings, handle, stop, |log| {
            let bar = pb.get_or_insert_with(|| {
                Progress::new("gallop train", "iterations", total, log.iteration.saturating_sub(1))
            });
            bar.update(log.iteration, describe(&cfg, log));
            if let Some(m) = metrics.as_ref().and_then(|m| m.learner.as_ref()) {
                m.observe(log, tracking_fraction(&cfg, &log.reward));
            }
            if let Some(g) = &gate {
                g.send_replace(log.iteration);
            }
        })?;
        if let Some(bar) = pb {
            bar.finish();
        }
        eprintln!("gallop: {} iterations done; run folder {}", ppo.iteration(), run_dir.display());
        Ok(())
    }))
}

/// The learner's automatic promotion (`[promotion] every` > 0) as a task beside it, logging
/// to `RUN/promotions.jsonl`: the learner sends its iteration after each publish, and the
/// gate stops when that sender drops (the learner ended).
fn start_promotion(
    broker: &Broker,
    cfg: &GallopConfig,
    run_dir: &std::path::Path,
) -> Result<Option<tokio::sync::watch::Sender<u64>>> {
    if cfg.promotion.every == 0 {
        return Ok(None);
    }
    let (tx, rx) = tokio::sync::watch::channel(0);
    tokio::spawn(crate::eval::promote::follow(
        broker.clone(),
        cfg.clone(),
        trust(cfg)?,
        run_dir.join("promotions.jsonl"),
        rx,
    ));
    Ok(Some(tx))
}

/// The learner as its own process, against the broker at `url`.
pub async fn learner(url: &str, run: Run, shutdown: impl Future<Output = ()>) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let metrics = super::metrics::start(run.metrics_listen.as_deref(), || {
        Metrics::new(true, None, Vec::new())
    })
    .await?;
    let broker = run.cfg.security.broker(url, Role::Learner)?;
    let task = LearnerTask { broker, run, stop: stop.clone(), metrics, busy: None };
    let handle = spawn_learner(task)?;
    tokio::pin!(handle);
    tokio::select! {
        r = &mut handle => r?,
        _ = shutdown => {
            stop.store(true, Ordering::Relaxed);
            handle.await?
        }
    }
}
