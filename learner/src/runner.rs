//! The learner loop: pull a batch from the broker, update, export, publish, checkpoint, log.
//!
//! Run folder (the caller picks it): `snapshots/policy_<iter>.onnx` (every checkpoint) and
//! `snapshots/latest.onnx`, `checkpoints/ckpt_<iter>.bin` and `checkpoints/latest.bin`,
//! `metrics.jsonl` (one JSON object per iteration: every reward term, loss and timing).
use crate::agent::Agent;
use crate::checkpoint;
use crate::config::LearnerConfig;
use crate::ppo::LossStats;
use crate::storage::{Batch, StorageError};
use gallop_proto::MAX_MESSAGE_BYTES;
use gallop_proto::pb::trajectories_client::TrajectoriesClient;
use gallop_proto::pb::{Manifest, PolicySnapshot, PullRequest, StatsRequest, TrajectoryChunk};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Why the learner stopped.
#[derive(Debug, thiserror::Error)]
pub enum RunnerError {
    /// Broker call failed.
    #[error("broker: {0}")]
    Broker(String),
    /// Checkpoint failure.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
    /// Batch assembly failure.
    #[error(transparent)]
    Storage(#[from] StorageError),
    /// Run-folder I/O.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Bad configuration.
    #[error("config: {0}")]
    Config(String),
}

/// What one iteration logs (one line of `metrics.jsonl`).
#[derive(Debug, Clone, Serialize)]
pub struct IterationLog {
    /// Updates done (1-based after the first).
    pub iteration: u64,
    /// Transitions trained on so far.
    pub total_steps: u64,
    /// Transitions in this batch.
    pub batch_steps: u64,
    /// Transitions per second of wall time this iteration (collection + learning).
    pub steps_per_s: f64,
    /// Seconds waiting for the batch.
    pub collect_s: f64,
    /// Seconds in the update.
    pub learn_s: f64,
    /// Mean reward per step.
    pub mean_reward: f64,
    /// Mean return of the episodes that finished in the batch (None if none did).
    pub mean_episode_return: Option<f64>,
    /// Mean length of those episodes in policy steps.
    pub mean_episode_length: Option<f64>,
    /// Finished episodes.
    pub episodes: u32,
    /// Per reward term: mean per step (weighted, × dt).
    pub reward: BTreeMap<String, f64>,
    /// Per termination cause: count.
    pub terminations: BTreeMap<String, u32>,
    /// Diagnostics: mean per step.
    pub diag: BTreeMap<String, f64>,
    /// Per terrain type: mean curriculum level over the batch's robot-steps.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub terrain_level: BTreeMap<String, f64>,
    /// Curriculum moves at episode ends (`promoted`, `demoted`, per type `<type>.promoted`).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub curriculum: BTreeMap<String, u32>,
    /// Loss terms and PPO diagnostics.
    pub loss: LossStats,
    /// PS-Net: auxiliary loss terms (`aux.*`), the gradient norm each term puts on the
    /// shared trunk (`trunk_grad_norm.*`) and the collapse metric.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub psnet: Option<PsNetLog>,
    /// Oldest behaviour-policy version in the batch vs the version trained.
    pub policy_lag: u64,
    /// Broker counters.
    pub broker: BTreeMap<String, u64>,
}

impl IterationLog {
    /// Where the batch's time went, in microseconds per transition: the actors' physics,
    /// sensing, inference and whole rollout (thread time, from the chunks' `time_us.*`
    /// diagnostics), the learner's wait for the batch and its update, and the wall time.
    pub fn time_per_sample(&self) -> Vec<(String, f64)> {
        let per = |s: f64| s * 1e6 / self.batch_steps.max(1) as f64;
        let actors = self
            .diag
            .iter()
            .filter_map(|(k, v)| Some((k.strip_prefix("time_us.")?.to_string(), *v)));
        actors
            .chain([
                ("wait".into(), per(self.collect_s)),
                ("update".into(), per(self.learn_s)),
                ("wall".into(), per(self.collect_s + self.learn_s)),
            ])
            .collect()
    }
}

/// PS-Net's part of an iteration log.
#[derive(Debug, Clone, Serialize)]
pub struct PsNetLog {
    /// Auxiliary loss terms: kl, obs, vel, front, contrast.
    pub aux: BTreeMap<String, f32>,
    /// Gradient norm on the standard-input encoder per term (ppo and the auxiliary ones).
    pub trunk_grad_norm: BTreeMap<String, f32>,
    /// Mean per-channel std of the l2-normalised z_hat_c (healthy ~ 1/sqrt(dim)).
    pub collapse: f32,
}

/// What the learner needs to run.
#[derive(Debug, Clone)]
pub struct RunnerSettings {
    /// Hyperparameters.
    pub learner: LearnerConfig,
    /// The robot contract for the snapshots.
    pub manifest: Manifest,
    /// Run folder.
    pub run_dir: PathBuf,
    /// Stop after this many total iterations.
    pub iterations: u64,
    /// Resume from this checkpoint file.
    pub resume: Option<PathBuf>,
    /// The run's config as TOML, shown as text in TensorBoard (empty: none).
    pub config_toml: String,
    /// Signs every published snapshot (`[security.signing] key`); None: unsigned.
    pub signer: Option<Arc<gallop_proto::signing::SigningKey>>,
    /// Set while the update runs and publishes (single-node `run.take_turns`: the actors in
    /// this process pause on it). None: nothing to tell.
    pub busy: Option<Arc<AtomicBool>>,
    /// The left-right mirror of the actors' terrain scan rows (`env.scan`; None: no scan,
    /// or one without a mirror), for the mirror loss.
    pub scan_mirror: Option<gallop_proto::mirror::Mirror>,
}

/// The learner's turn on the cores: the flag is set while this lives, cleared when it drops
/// (also when the update fails), so the actors never stay paused.
struct Turn<'a>(&'a AtomicBool);

impl<'a> Turn<'a> {
    fn take(flag: &'a AtomicBool) -> Self {
        flag.store(true, Ordering::Release);
        Self(flag)
    }
}

impl Drop for Turn<'_> {
    fn drop(&mut self) {
        self.0.store(false, Ordering::Release);
    }
}

/// Opens `run_dir`'s layout, deleting the temp files of writes a crash cut short (the
/// files they were to become are the previous complete ones, or absent).
pub fn prepare_run_dir(run_dir: &Path) -> Result<(), RunnerError> {
    for d in ["snapshots", "checkpoints"] {
        let p = run_dir.join(d);
        std::fs::create_dir_all(&p)
            .map_err(|source| RunnerError::Io { path: p.clone(), source })?;
        let swept = gallop_proto::durable::sweep_temps(&p);
        if swept > 0 {
            tracing::info!("learner: removed {swept} unfinished temp files in {}", p.display());
        }
    }
    Ok(())
}

fn write_snapshot(
    run_dir: &Path,
    iteration: u64,
    onnx: &[u8],
    keep: bool,
) -> Result<(), RunnerError> {
    let io = |path: PathBuf| move |source| RunnerError::Io { path, source };
    let latest = run_dir.join("snapshots/latest.onnx");
    gallop_proto::durable::write_atomic(&latest, onnx).map_err(io(latest.clone()))?;
    if keep {
        let p = run_dir.join(format!("snapshots/policy_{iteration:06}.onnx"));
        gallop_proto::durable::write_atomic(&p, onnx).map_err(io(p.clone()))?;
    }
    Ok(())
}

/// What the runner keeps besides the agent, in the checkpoint: samples so far, and where the
/// robots were on the curriculum (per terrain type, robot-steps per level of the last
/// batch), which every snapshot hands to the actors so a resumed run goes on at those levels.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunnerState {
    /// Environment samples trained on.
    pub total_steps: u64,
    /// Per terrain type, robot-steps per level.
    #[serde(default)]
    pub curriculum: BTreeMap<String, Vec<u64>>,
}

fn save_checkpoint(run_dir: &Path, agent: &Agent, state: &RunnerState) -> Result<(), RunnerError> {
    let runner = serde_json::to_value(state).expect("the runner state serialises");
    let bytes = checkpoint::to_bytes(agent, runner);
    // `latest.bin` first: a crash between the two writes then resumes from the newer state,
    // and no numbered checkpoint is ever newer than the one a restart resumes from (so a
    // resumed run never forks from a state it overwrites later).
    for name in ["latest.bin".to_string(), format!("ckpt_{:06}.bin", agent.iteration())] {
        let p = run_dir.join("checkpoints").join(name);
        gallop_proto::durable::write_atomic(&p, &bytes)
            .map_err(|source| RunnerError::Io { path: p, source })?;
    }
    Ok(())
}

/// Runs the learner against `broker` (a URL, or a [`gallop_proto::client::Broker`] with
/// token and TLS) until `iterations` or `stop`.
/// Blocking: call it from a dedicated thread; it drives gRPC through `rt`.
pub fn run(
    broker: impl Into<gallop_proto::client::Broker>,
    settings: RunnerSettings,
    rt: tokio::runtime::Handle,
    stop: Arc<AtomicBool>,
    mut progress: impl FnMut(&IterationLog),
) -> Result<Agent, RunnerError> {
    settings.learner.validate().map_err(RunnerError::Config)?;
    prepare_run_dir(&settings.run_dir)?;
    let device = crate::device::open(settings.learner.device).map_err(RunnerError::Config)?;
    tracing::info!("learner: device {}", settings.learner.device);
    let (mut ppo, mut state) = match &settings.resume {
        Some(path) => {
            let (ppo, runner) = checkpoint::load(path, device)?;
            // Checkpoints before the curriculum was kept hold only total_steps.
            let state: RunnerState = serde_json::from_value(runner).unwrap_or_default();
            tracing::info!(
                "learner: resumed {} at iteration {} (lr {:.2e}, {} terrain types' levels)",
                path.display(),
                ppo.iteration(),
                ppo.lr(),
                state.curriculum.len()
            );
            (ppo, state)
        }
        None => (Agent::new(settings.learner.clone(), device), RunnerState::default()),
    };
    // The mirror loss's map (the learner's own config decides: a resumed run's, its
    // checkpoint's).
    if let Agent::Mlp(p) = &mut ppo
        && p.cfg.symmetry_coef > 0.0
    {
        p.mirror = Some(
            crate::ppo::actor_mirror(&p.cfg, settings.scan_mirror.as_ref())
                .map_err(RunnerError::Config)?,
        );
    }
    // The lazy channel spawns its connection task on `rt`.
    let channel = {
        let _in_rt = rt.enter();
        broker.into().channel().map_err(|e| RunnerError::Broker(e.to_string()))?
    };
    let client = TrajectoriesClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let publish =
        |ppo: &Agent, state: &RunnerState| -> Result<Option<(u64, Vec<u8>)>, RunnerError> {
            let onnx = ppo.export(&settings.manifest);
            write_snapshot(
                &settings.run_dir,
                ppo.iteration(),
                &onnx,
                keep_snapshot(ppo, settings.iterations),
            )?;
            let mut snap = PolicySnapshot {
                version: 0,
                sha256: gallop_proto::snapshot::sha256_hex(&onnx),
                onnx: onnx.clone(),
                manifest: Some(settings.manifest.clone()),
                iteration: ppo.iteration(),
                curriculum: gallop_proto::curriculum::to_wire(&state.curriculum),
                ..Default::default()
            };
            if let Some(key) = &settings.signer {
                key.sign(&mut snap);
            }
            // A retried publish whose first try did land returns that version (the registry
            // treats the same bytes at the same iteration as one snapshot).
            let info = rt.block_on(retrying("publish", &stop, || {
                let (mut c, snap) = (client.clone(), snap.clone());
                async move { c.publish(snap).await }
            }))?;
            Ok(info.map(|i| (i.into_inner().version, onnx)))
        };
    let Some((mut version, _)) = publish(&ppo, &state)? else {
        return finish(&settings.run_dir, ppo, &state);
    };
    let metrics_path = settings.run_dir.join("metrics.jsonl");
    // Every iteration once in the run folder: a resumed run redoes those past its checkpoint,
    // a fresh one in a used folder starts the file again.
    trim_metrics(&metrics_path, ppo.iteration())?;
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(|source| RunnerError::Io { path: metrics_path.clone(), source })?;
    let tb_dir = settings.run_dir.join("tb");
    let tb_io = |source| RunnerError::Io { path: tb_dir.clone(), source };
    let mut tb = crate::tensorboard::EventWriter::create(
        &tb_dir,
        settings.resume.as_ref().map(|_| ppo.iteration()),
    )
    .map_err(tb_io)?;
    if !settings.config_toml.is_empty() {
        tb.text("config", ppo.iteration(), &format!("```toml\n{}\n```", settings.config_toml))
            .map_err(tb_io)?;
    }
    while ppo.iteration() < settings.iterations && !stop.load(Ordering::Relaxed) {
        let t0 = Instant::now();
        let Some(chunks) = rt.block_on(pull(&client, ppo.cfg().chunks_per_update, &stop))? else {
            break;
        };
        let batch = Batch::from_chunks(&chunks)?;
        let t1 = Instant::now();
        let turn = settings.busy.as_deref().map(Turn::take);
        let (loss, psnet) = ppo.update(&batch).map_err(RunnerError::Config)?;
        let learn_s = t1.elapsed().as_secs_f64();
        state.total_steps += batch.len() as u64;
        if !batch.stats.level_counts.is_empty() {
            state.curriculum = batch.stats.level_counts.clone();
        }
        // Stopped while publishing: the iteration is still logged and checkpointed (by
        // `finish`), and the resumed learner publishes these weights first.
        let published = publish(&ppo, &state)?.map(|(v, _)| v);
        drop(turn);
        let st = &batch.stats;
        let per_step = |x: f64| x / (st.steps.max(1) as f64);
        let stats = rt
            .block_on(retrying("stats", &stop, || {
                let mut c = client.clone();
                async move { c.stats(StatsRequest {}).await }
            }))?
            .map(|r| r.into_inner())
            .unwrap_or_default();
        let log = IterationLog {
            iteration: ppo.iteration(),
            total_steps: state.total_steps,
            batch_steps: batch.len() as u64,
            steps_per_s: batch.len() as f64 / t0.elapsed().as_secs_f64(),
            collect_s: (t1 - t0).as_secs_f64(),
            learn_s,
            mean_reward: batch.rewards.iter().map(|&r| r as f64).sum::<f64>() / batch.len() as f64,
            mean_episode_return: (st.episodes > 0).then(|| st.return_sum / st.episodes as f64),
            mean_episode_length: (st.episodes > 0).then(|| st.length_sum / st.episodes as f64),
            episodes: st.episodes,
            reward: st.reward_terms.iter().map(|(k, v)| (k.clone(), per_step(*v))).collect(),
            terminations: st.terminations.clone(),
            diag: st.sums.iter().map(|(k, v)| (k.clone(), per_step(*v))).collect(),
            terrain_level: st
                .levels
                .iter()
                .map(|(k, (sum, n))| (k.clone(), sum / (*n).max(1) as f64))
                .collect(),
            curriculum: st.curriculum.clone(),
            loss,
            psnet: psnet.map(|p| PsNetLog {
                aux: p.aux,
                trunk_grad_norm: p.trunk_grad_norm,
                collapse: p.collapse,
            }),
            policy_lag: version.saturating_sub(st.versions.0),
            broker: BTreeMap::from([
                ("chunks_accepted".into(), stats.chunks_accepted),
                ("chunks_rejected".into(), stats.chunks_rejected),
                ("chunks_stale".into(), stats.chunks_stale),
                ("queue_bytes".into(), stats.queue_bytes),
                ("ingest_streams".into(), stats.ingest_streams),
            ]),
        };
        let line = serde_json::to_string(&log).expect("log serialises");
        writeln!(metrics, "{line}")
            .and_then(|_| metrics.flush())
            .map_err(|source| RunnerError::Io { path: metrics_path.clone(), source })?;
        tb.scalars(log.iteration, &serde_json::to_value(&log).expect("log serialises"))
            .map_err(tb_io)?;
        if keep_snapshot(&ppo, settings.iterations) {
            save_checkpoint(&settings.run_dir, &ppo, &state)?;
        }
        progress(&log);
        match published {
            Some(v) => version = v,
            None => break,
        }
    }
    finish(&settings.run_dir, ppo, &state)
}

/// The last checkpoint of a run that ends (iterations done, or stopped).
fn finish(run_dir: &Path, ppo: Agent, state: &RunnerState) -> Result<Agent, RunnerError> {
    save_checkpoint(run_dir, &ppo, state)?;
    Ok(ppo)
}

/// Whether this iteration keeps a numbered snapshot and checkpoint.
fn keep_snapshot(ppo: &Agent, iterations: u64) -> bool {
    ppo.iteration().is_multiple_of(ppo.cfg().checkpoint_every) || ppo.iteration() >= iterations
}

/// Calls the broker until the call succeeds, a non-retryable error comes back, or `stop` is
/// set (then `None`). Retryable failures (the broker restarting, a cut network) are logged
/// and retried with backoff on the same self-reconnecting channel, so the learner rides
/// out a broker outage instead of crashing.
async fn retrying<T, F, Fut>(
    what: &str,
    stop: &AtomicBool,
    mut call: F,
) -> Result<Option<T>, RunnerError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, tonic::Status>>,
{
    let mut attempt = 0;
    loop {
        if stop.load(Ordering::Relaxed) {
            return Ok(None);
        }
        match call().await {
            Ok(v) => {
                if attempt > 0 {
                    tracing::warn!(
                        "learner: broker {what} succeeded again after {attempt} retries"
                    );
                }
                return Ok(Some(v));
            }
            Err(e) if gallop_proto::code::retryable(e.code()) => {
                tracing::warn!(
                    "learner: broker {what} failed ({}: {}); retrying",
                    e.code(),
                    e.message()
                );
                tokio::time::sleep(gallop_proto::client::backoff(attempt)).await;
                attempt += 1;
            }
            Err(e) => {
                return Err(RunnerError::Broker(format!("{what}: {}: {}", e.code(), e.message())));
            }
        }
    }
}

/// Pulls `count` chunks, across broker outages: chunks received before a stream broke are
/// kept and only the rest is asked for again. `None` when `stop` is set first.
async fn pull(
    client: &TrajectoriesClient<gallop_proto::client::Channel>,
    count: usize,
    stop: &AtomicBool,
) -> Result<Option<Vec<TrajectoryChunk>>, RunnerError> {
    let mut out = Vec::with_capacity(count);
    let stopped = async {
        while !stop.load(Ordering::Relaxed) {
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
    };
    let filled = async {
        let mut attempt = 0;
        while out.len() < count {
            let want = (count - out.len()) as u32;
            let mut c = client.clone();
            let got = async {
                let mut s =
                    c.pull(PullRequest { count: want, min_policy_version: 0 }).await?.into_inner();
                while let Some(chunk) = s.message().await? {
                    out.push(chunk);
                }
                Ok::<_, tonic::Status>(())
            }
            .await;
            match got {
                Ok(()) => attempt = 0,
                Err(e) if gallop_proto::code::retryable(e.code()) => {
                    tracing::warn!(
                        "learner: broker pull failed ({}: {}) with {} of {count} chunks; retrying",
                        e.code(),
                        e.message(),
                        out.len()
                    );
                    tokio::time::sleep(gallop_proto::client::backoff(attempt)).await;
                    attempt += 1;
                }
                Err(e) => {
                    return Err(RunnerError::Broker(format!(
                        "pull: {}: {}",
                        e.code(),
                        e.message()
                    )));
                }
            }
        }
        Ok(())
    };
    tokio::select! {
        r = filled => r.map(|()| Some(out)),
        _ = stopped => Ok(None),
    }
}

/// Drops the lines of `metrics.jsonl` past `iteration`, the one training starts from (a
/// resumed checkpoint's, or 0), and a torn last line, so every iteration appears once.
fn trim_metrics(path: &Path, iteration: u64) -> Result<(), RunnerError> {
    let io = |source| RunnerError::Io { path: path.to_path_buf(), source };
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io(e)),
    };
    let kept: String = text
        .split_inclusive('\n')
        .filter(|l| l.ends_with('\n'))
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["iteration"].as_u64())
                .is_some_and(|i| i <= iteration)
        })
        .collect();
    if kept.len() != text.len() {
        tracing::info!(
            "learner: metrics.jsonl trimmed to iteration {iteration} (the resumed checkpoint)"
        );
        gallop_proto::durable::write_atomic(path, kept.as_bytes()).map_err(io)?;
    }
    Ok(())
}
