//! Wiring: single-node training and the learner process.
use crate::config::GallopConfig;
use crate::metrics::Metrics;
use crate::progress::Progress;
use anyhow::{Context, Result};
use gallop_actor::robot::RobotModel;
use gallop_actor::stream::ActorSettings;
use gallop_actor::stream::ActorStats;
use gallop_learner::export::{ManifestInputs, manifest};
use gallop_learner::runner::{IterationLog, RunnerSettings};
use gallop_proto::client::Broker;
use gallop_proto::pb::Manifest;
use gallop_proto::security::Role;
use gallop_proto::signing::{SigningKey, Trust};
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// Config, run folder and checkpoint from the CLI flags. `--resume DIR` reuses DIR's saved
/// config (unless `--config` overrides it) and its `checkpoints/latest.bin`.
pub fn resolve(
    config: &[PathBuf],
    run_dir: Option<PathBuf>,
    iterations: Option<u64>,
    resume: Option<PathBuf>,
) -> Result<(GallopConfig, PathBuf, Option<PathBuf>)> {
    let mut cfg = match &resume {
        Some(dir) if config.is_empty() && dir.join("config.toml").exists() => {
            GallopConfig::load(Some(&dir.join("config.toml")))?
        }
        _ => GallopConfig::load_layers(config)?,
    };
    if let Some(n) = iterations {
        cfg.run.iterations = n;
    }
    let ckpt = match &resume {
        Some(dir) => {
            let p = dir.join("checkpoints/latest.bin");
            anyhow::ensure!(
                p.exists(),
                "--resume {}: no checkpoints/latest.bin there",
                dir.display()
            );
            Some(p)
        }
        None => None,
    };
    let run_dir = run_dir.or(resume).unwrap_or_else(|| {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_secs();
        PathBuf::from(format!("runs/{t}"))
    });
    Ok((cfg, run_dir, ckpt))
}

/// The snapshot manifest for this config's robot (and, for PS-Net, its camera).
pub fn robot_manifest(cfg: &GallopConfig) -> Result<Manifest> {
    let model: RobotModel = gallop_actor::stream::load_model(&cfg.sim)?;
    let joints = model.actuated();
    let psnet = cfg.learner.network == "psnet";
    let state = if psnet { vec![cfg.learner.psnet.gru as u32] } else { vec![0] };
    let mut m = manifest(
        &ManifestInputs {
            joint_names: joints.iter().map(|j| j.name.clone()).collect(),
            default_joint_pos: &cfg.env.default_q(),
            action_scale: &cfg.env.scales(),
            kp: &[cfg.sim.kp; 12],
            kd: &[cfg.sim.kd; 12],
            torque_limits: &joints.iter().map(|j| j.effort).collect::<Vec<_>>(),
            sim_dt: cfg.sim.dt,
            decimation: cfg.sim.decimation,
            action_clip: cfg.env.action_clip,
        },
        state,
    );
    m.joint_lower = joints.iter().map(|j| j.lower).collect();
    m.joint_upper = joints.iter().map(|j| j.upper).collect();
    if psnet {
        let d = &cfg.env.sensors.depth;
        m.depth_input_name = gallop_learner::export_psnet::DEPTH.into();
        m.depth_shape = d.resolution.iter().map(|&x| x as u32).collect();
        m.camera = vec![
            d.hfov_deg,
            d.vfov_deg,
            d.pos[0],
            d.pos[1],
            d.pos[2],
            d.pitch_deg,
            d.far,
            d.refresh_hz,
        ];
    }
    Ok(m)
}

/// Settings of actor number `k`.
pub fn actor_settings(cfg: &GallopConfig, k: u64) -> ActorSettings {
    ActorSettings {
        sim: cfg.sim.clone(),
        env: cfg.env.clone(),
        actor: cfg.actor.clone(),
        seed: cfg.run.seed + 1000 * k,
        record_dir: None,
        trust: Trust::default(),
        pause: None,
    }
}

/// The snapshot keys the config trusts (`[security.signing] trusted`).
pub fn trust(cfg: &GallopConfig) -> Result<Trust> {
    Ok(Trust::load(&cfg.security.signing.trusted)?)
}

/// The learner's signing key (`[security.signing] key`), if the config names one.
pub fn signer(cfg: &GallopConfig) -> Result<Option<Arc<SigningKey>>> {
    let Some(secret) = &cfg.security.signing.key else { return Ok(None) };
    let text = secret.lines("signing.key")?.join("");
    let origin =
        if secret.file.is_empty() { format!("${}", secret.env) } else { secret.file.clone() };
    Ok(Some(Arc::new(SigningKey::from_hex(&text, &origin)?)))
}

/// The training log's velocity tracking as a fraction of its maximum (weight x control dt
/// per step): the number the README quotes ("walks at 0.8").
pub fn tracking_fraction(
    cfg: &GallopConfig,
    reward: &std::collections::BTreeMap<String, f64>,
) -> f64 {
    let max =
        cfg.env.rewards.tracking_lin_vel as f64 * (cfg.sim.dt * cfg.sim.decimation as f32) as f64;
    reward.get("tracking_lin_vel").copied().unwrap_or(0.0) / max.max(1e-12)
}

fn describe(cfg: &GallopConfig, l: &IterationLog) -> String {
    format!(
        "| {:.0} samples/s | tracking {:.2} of max | reward {:.4} | ep len {}",
        l.steps_per_s,
        tracking_fraction(cfg, &l.reward),
        l.mean_reward,
        l.mean_episode_length.map(|x| format!("{x:.0}")).unwrap_or_else(|| "-".into()),
    )
}

fn run_learner_blocking(
    broker: Broker,
    cfg: GallopConfig,
    run_dir: PathBuf,
    resume: Option<PathBuf>,
    stop: Arc<AtomicBool>,
    metrics: Option<Arc<Metrics>>,
    busy: Option<Arc<AtomicBool>>,
) -> Result<tokio::task::JoinHandle<Result<()>>> {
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
    tokio::spawn(crate::promote::follow(
        broker.clone(),
        cfg.clone(),
        trust(cfg)?,
        run_dir.join("promotions.jsonl"),
        rx,
    ));
    Ok(Some(tx))
}

/// Single-node training: broker, learner and actors in this process over loopback gRPC;
/// with `metrics_listen`, one metrics endpoint for all three. `[security]` applies as in a
/// cluster (tokens per role, TLS when the broker has a certificate, signed snapshots).
pub async fn train(
    cfg: GallopConfig,
    run_dir: PathBuf,
    resume: Option<PathBuf>,
    metrics_listen: Option<String>,
    shutdown: impl Future<Output = ()>,
) -> Result<()> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let scheme = if cfg.security.tls.cert.is_empty() { "http" } else { "https" };
    // TLS verifies the broker's name: its certificate names localhost (`gallop certs`).
    let host = if scheme == "https" { "localhost".to_string() } else { "127.0.0.1".to_string() };
    let url = format!("{scheme}://{host}:{}", listener.local_addr()?.port());
    let security = cfg.security.clone();
    let trust = trust(&cfg)?;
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
        let mut settings = actor_settings(&cfg, k as u64);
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
    let metrics = match metrics_listen {
        Some(addr) => {
            let shared = ready.await.context("the broker did not start")?;
            crate::metrics::start(Some(&addr), || Metrics::new(true, Some(shared), actor_stats))
                .await?
        }
        None => None,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let dial = cfg.security.broker(&url, Role::Learner)?;
    let learner = run_learner_blocking(dial, cfg, run_dir, resume, stop.clone(), metrics, turns)?;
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

/// The learner as its own process.
pub async fn learner(
    url: String,
    cfg: GallopConfig,
    run_dir: PathBuf,
    resume: Option<PathBuf>,
    metrics_listen: Option<String>,
    shutdown: impl Future<Output = ()>,
) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    let metrics =
        crate::metrics::start(metrics_listen.as_deref(), || Metrics::new(true, None, Vec::new()))
            .await?;
    let broker = cfg.security.broker(&url, Role::Learner)?;
    let handle = run_learner_blocking(broker, cfg, run_dir, resume, stop.clone(), metrics, None)?;
    tokio::pin!(handle);
    tokio::select! {
        r = &mut handle => r?,
        _ = shutdown => {
            stop.store(true, Ordering::Relaxed);
            handle.await?
        }
    }
}
