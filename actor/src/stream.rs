//! The actor process: watch the policy, roll out, stream chunks to the broker.
//!
//! Stateless by design: a new actor id per start, nothing on disk. The rollout runs on its
//! own thread (simulation is CPU-bound); finished chunks go through a one-slot channel that
//! the gRPC ingest stream pulls from, and the rollout reserves that slot before it collects,
//! so it never simulates far ahead of what the broker takes in. On shutdown the chunk in
//! progress is dropped, never sent half-full.
use crate::rollout::Rollout;
use gallop_deploy::policy::Policy;
use gallop_proto::MAX_MESSAGE_BYTES;
use gallop_proto::client::Broker;
use gallop_proto::pb::policy_fetch_client::PolicyFetchClient;
use gallop_proto::pb::trajectories_client::TrajectoriesClient;
use gallop_proto::pb::{PolicySnapshot, TrajectoryChunk, WatchRequest};
use gallop_sim::env::{EnvConfig, VecEnv};
use gallop_sim::robot::RobotError;
use gallop_sim::sim::SimConfig;
use serde::{Deserialize, Serialize};
use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// `[actor]`: rollout and streaming settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Policy steps per chunk (T). Default 24.
    pub chunk_steps: usize,
    /// Actor processes (threads in single-node mode). Default 2.
    pub num_actors: usize,
    /// Delay before reconnecting to the broker (ms). Default 500.
    pub reconnect_ms: u64,
    /// Policy tag to follow. Default "latest".
    pub tag: String,
    /// Scheduling niceness of the rollout thread (Linux; 0 leaves it alone). Default 10: on
    /// a machine the learner shares, the update gets the cores first and the rollout the
    /// rest. The actors outrun a CPU learner, so every chunk beyond one update's worth ages
    /// in the pipeline and is dropped as stale; at equal priority those chunks took the
    /// update's CPU (flat preset on 2 cores: 0.68 s per update, 0.45 s with niceness 10
    /// and the one-slot channel; `gallop bench learner --network mlp` times it alone at 0.26 s).
    pub nice: i32,
    /// Record one episode (robot 0, as MCAP) whenever the policy version passes a multiple
    /// of this, into the actor's record folder (`episodes/` of the run in single-node mode,
    /// `gallop actor --record-dir` otherwise); 0: never. Default 100.
    pub record_every: u64,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            chunk_steps: 24,
            num_actors: 2,
            reconnect_ms: 500,
            tag: "latest".into(),
            nice: 10,
            record_every: 100,
        }
    }
}

/// Everything an actor needs.
#[derive(Debug, Clone)]
pub struct ActorSettings {
    /// Physics.
    pub sim: SimConfig,
    /// Task.
    pub env: EnvConfig,
    /// Streaming.
    pub actor: ActorConfig,
    /// Seed of this actor's env and sampling.
    pub seed: u64,
    /// Where episodes go (`actor.record_every`); None: no recording.
    pub record_dir: Option<std::path::PathBuf>,
    /// The snapshot keys this actor trusts (`[security.signing] trusted`; empty: any).
    pub trust: gallop_proto::signing::Trust,
    /// Single-node mode's turns (`run.take_turns`): set while the learner updates; the
    /// rollout waits before its next step (see [`Rollout::pause`]). None: never waits.
    pub pause: Option<Arc<AtomicBool>>,
}

/// Counters of a running actor, for the metrics endpoint (read with relaxed loads).
#[derive(Debug, Default)]
pub struct ActorStats {
    /// Robot-steps simulated (T x N per chunk).
    pub env_steps: AtomicU64,
    /// Chunks handed to the ingest stream.
    pub chunks_sent: AtomicU64,
    /// Microseconds spent running the policy.
    pub inference_us: AtomicU64,
    /// Microseconds spent stepping the physics.
    pub physics_us: AtomicU64,
    /// Microseconds spent rendering the sensors.
    pub sensing_us: AtomicU64,
    /// Microseconds the rollout waited, for room in the stream (backpressure from the
    /// broker's queue) or for a first policy, instead of simulating.
    pub blocked_us: AtomicU64,
    /// Microseconds the rollout paused for the learner's turn (`run.take_turns`).
    pub paused_us: AtomicU64,
    /// Broker connections opened again after a failure.
    pub reconnects: AtomicU64,
}

/// Why an actor stopped.
#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    /// The robot description did not load.
    #[error(transparent)]
    Robot(#[from] RobotError),
    /// The rollout thread failed.
    #[error("rollout: {0}")]
    Rollout(String),
}

/// A fresh id per process start.
pub fn new_actor_id(seed: u64) -> String {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    format!("actor-{:x}-{:x}-{}", t.as_nanos() as u64, std::process::id(), seed)
}

async fn watch_policies(
    broker: Broker,
    tag: String,
    reconnect: Duration,
    tx: watch::Sender<Option<Arc<PolicySnapshot>>>,
) {
    loop {
        if let Ok(channel) = broker.channel() {
            let mut client =
                PolicyFetchClient::new(channel).max_decoding_message_size(MAX_MESSAGE_BYTES);
            let after = tx.borrow().as_ref().map(|s| s.version).unwrap_or(0);
            if let Ok(resp) =
                client.watch(WatchRequest { tag: tag.clone(), after_version: after }).await
            {
                let mut stream = resp.into_inner();
                while let Ok(Some(snap)) = stream.message().await {
                    if tx.send(Some(Arc::new(snap))).is_err() {
                        return;
                    }
                }
            }
        }
        if tx.is_closed() {
            return;
        }
        tokio::time::sleep(reconnect).await;
    }
}

/// Sets the calling thread's niceness to `nice` (Linux threads have their own; elsewhere,
/// or for 0, nothing happens). A failure is logged and otherwise ignored.
pub fn lower_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    if nice != 0 {
        // SAFETY: plain syscalls on the calling thread; no memory is shared with them.
        let rc =
            unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, nice) };
        if rc != 0 {
            tracing::debug!(
                "actor: setpriority({nice}) failed: {}",
                std::io::Error::last_os_error()
            );
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
}

/// Streams the rollout's chunks to the broker, reconnecting when a call ends. The gRPC
/// stream pulls straight from the rollout's channel (no relay buffer): a chunk leaves the
/// channel only when tonic can take it, so the rollout, which waits for a free slot before
/// it collects, runs at most one chunk ahead of what the broker has accepted.
async fn ingest(
    broker: Broker,
    reconnect: Duration,
    rx: mpsc::Receiver<TrajectoryChunk>,
    stats: Arc<ActorStats>,
) {
    let rx = Arc::new(tokio::sync::Mutex::new(rx));
    let mut first = true;
    loop {
        {
            let rx = rx.lock().await;
            if rx.is_closed() && rx.is_empty() {
                return;
            }
        }
        let mut client = match broker.connect().await {
            Ok(ch) => {
                if !std::mem::take(&mut first) {
                    stats.reconnects.fetch_add(1, Ordering::Relaxed);
                }
                TrajectoriesClient::new(ch).max_encoding_message_size(MAX_MESSAGE_BYTES)
            }
            Err(e) => {
                tracing::debug!("actor: broker unreachable: {e}");
                tokio::time::sleep(reconnect).await;
                continue;
            }
        };
        // Each call streams until the rollout ends or the broker ends the call; the channel
        // outlives the call, so a reconnect picks up with the next chunk.
        // The request stream ends when the call does: after the broker answers (an error, or
        // its shutdown), the half-open stream would otherwise hold the old connection open
        // (and the broker's graceful drain waiting) until the next chunk.
        let (call_done, ended) = tokio::sync::oneshot::channel::<()>();
        let chunks = futures::StreamExt::take_until(
            futures::stream::unfold(rx.clone(), |rx| async move {
                let chunk = rx.lock().await.recv().await;
                chunk.map(|c| (c, rx))
            }),
            ended,
        );
        let reply = client.ingest(chunks).await;
        let _ = call_done.send(());
        match reply {
            Ok(_) => return,
            Err(status) => {
                tracing::warn!("actor: ingest ended: {} {}", status.code(), status.message());
                tokio::time::sleep(reconnect).await;
            }
        }
    }
}

/// Runs one actor against `broker` (a URL, or a [`Broker`] with token and TLS) until
/// `shutdown` resolves.
pub async fn run(
    broker: impl Into<Broker>,
    settings: ActorSettings,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ActorError> {
    run_counted(broker, settings, Arc::default(), shutdown).await
}

/// [`run`], counting into `stats` (the metrics endpoint reads them).
pub async fn run_counted(
    broker: impl Into<Broker>,
    settings: ActorSettings,
    stats: Arc<ActorStats>,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ActorError> {
    let broker = broker.into();
    let model = gallop_sim::robot::load_model(&settings.sim.urdf)?;
    let reconnect = Duration::from_millis(settings.actor.reconnect_ms);
    let (policy_tx, mut policy_rx) = watch::channel::<Option<Arc<PolicySnapshot>>>(None);
    let watcher = tokio::spawn(watch_policies(
        broker.clone(),
        settings.actor.tag.clone(),
        reconnect,
        policy_tx,
    ));
    // One slot: the rollout reserves it before collecting (see `ingest`).
    let (chunk_tx, chunk_rx) = mpsc::channel::<TrajectoryChunk>(1);
    let runtime = tokio::runtime::Handle::current();
    let sender = tokio::spawn(ingest(broker, reconnect, chunk_rx, stats.clone()));
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let id = new_actor_id(settings.seed);
    tracing::info!(
        "{id}: started ({} envs, T = {})",
        settings.env.num_envs,
        settings.actor.chunk_steps
    );
    // The rollout's own thread (not tokio's blocking pool: its niceness must not outlive it).
    let (done_tx, worker) = tokio::sync::oneshot::channel::<Result<(), ActorError>>();
    let body = move || -> Result<(), ActorError> {
        lower_priority(settings.actor.nice);
        let env = VecEnv::new(&model, &settings.sim, &settings.env, settings.seed);
        let mut rollout = Rollout::new(env, id, settings.seed ^ 0x9e37_79b9);
        rollout.pause = settings.pause.clone();
        let mut loaded: Option<(u64, Policy)> = None;
        let kin = crate::record::kinematics(&model);
        let mut recorded_upto: Option<u64> = None;
        // Time waited since the last chunk went out: it goes with the next one.
        let mut blocked_s = 0.0;
        while !stop2.load(Ordering::Relaxed) {
            // Wait for room before simulating: a chunk collected while the stream is
            // backed up would reach the broker a policy version late (and be dropped as stale).
            let waiting = std::time::Instant::now();
            let Ok(permit) = runtime.block_on(chunk_tx.reserve()) else { break };
            let snap = policy_rx.borrow_and_update().clone();
            let Some(snap) = snap else {
                std::thread::sleep(Duration::from_millis(20));
                blocked_s += waiting.elapsed().as_secs_f64();
                continue;
            };
            blocked_s += waiting.elapsed().as_secs_f64();
            if loaded.as_ref().map(|(v, _)| *v) != Some(snap.version) {
                match gallop_deploy::fetch::verify(&snap, &settings.trust, rollout.env.num_envs()) {
                    Ok(p) => {
                        // The first snapshot of this process: go on where the run's robots
                        // were, not at the easy levels.
                        if loaded.is_none() && !snap.curriculum.is_empty() {
                            rollout.start_levels(&snap.curriculum);
                        }
                        loaded = Some((snap.version, p));
                    }
                    Err(e) => {
                        tracing::warn!("actor: snapshot {} refused: {e}", snap.version);
                        std::thread::sleep(Duration::from_millis(200));
                        continue;
                    }
                }
            }
            let (version, policy) = loaded.as_ref().expect("loaded above");
            if let Some(dir) = &settings.record_dir
                && settings.actor.record_every > 0
                && rollout.record.is_none()
                && recorded_upto.is_none_or(|v| {
                    *version / settings.actor.record_every > v / settings.actor.record_every
                })
            {
                recorded_upto = Some(*version);
                let path = dir.join(format!("v{version:06}-{}.mcap", rollout.actor_id()));
                let meta = gallop_record::metadata([
                    ("source", "actor".into()),
                    ("actor_id", rollout.actor_id().into()),
                    ("policy_version", version.to_string()),
                    ("seed", settings.seed.to_string()),
                ]);
                rollout.record =
                    Some(crate::record::EnvRecorder::next_episode(&path, kin.clone(), 0, meta));
            }
            let (policy_s, times, paused_s) =
                (rollout.policy_s, rollout.env.times, rollout.paused_s);
            let mut chunk = rollout
                .collect(policy, *version, settings.actor.chunk_steps)
                .map_err(|e| ActorError::Rollout(e.to_string()))?;
            if stop2.load(Ordering::Relaxed) {
                break;
            }
            if let Some(ep) = chunk.episodes.as_mut() {
                ep.sums.insert("time_us.blocked".into(), blocked_s * 1e6);
            }
            stats.env_steps.fetch_add(
                u64::from(chunk.num_steps) * u64::from(chunk.num_envs),
                Ordering::Relaxed,
            );
            let us = |s: f64| (s * 1e6) as u64;
            stats.inference_us.fetch_add(us(rollout.policy_s - policy_s), Ordering::Relaxed);
            stats
                .physics_us
                .fetch_add(us(rollout.env.times.physics_s - times.physics_s), Ordering::Relaxed);
            stats
                .sensing_us
                .fetch_add(us(rollout.env.times.sensing_s - times.sensing_s), Ordering::Relaxed);
            stats.paused_us.fetch_add(us(rollout.paused_s - paused_s), Ordering::Relaxed);
            stats.blocked_us.fetch_add(us(std::mem::take(&mut blocked_s)), Ordering::Relaxed);
            stats.chunks_sent.fetch_add(1, Ordering::Relaxed);
            permit.send(chunk);
            for r in rollout.recorded.drain(..) {
                match r {
                    Ok(path) => tracing::info!("actor: recorded an episode: {}", path.display()),
                    Err(e) => tracing::warn!("actor: recording stopped: {e}"),
                }
            }
        }
        // An episode cut short by the stop is not one: no partial file stays behind.
        if let Some(mut rec) = rollout.record.take() {
            rec.discard();
        }
        Ok(())
    };
    std::thread::Builder::new()
        .name("rollout".into())
        .spawn(move || {
            let _ = done_tx.send(body());
        })
        .map_err(|e| ActorError::Rollout(format!("spawn the rollout thread: {e}")))?;
    tokio::pin!(shutdown);
    let mut worker = worker;
    let result = tokio::select! {
        r = &mut worker => r,
        _ = &mut shutdown => {
            // Drop the chunk in progress: stop the worker and the stream; nothing half-built is sent.
            stop.store(true, Ordering::Relaxed);
            sender.abort();
            (&mut worker).await
        }
    };
    watcher.abort();
    sender.abort();
    result.map_err(|e| ActorError::Rollout(e.to_string()))?
}
