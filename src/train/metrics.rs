//! The Prometheus endpoint (`--metrics-listen ADDR`, `GET /metrics`, OpenMetrics text): thin
//! adapters from what each process already has to prometheus-client metric families. The
//! learner's come from the runner's iteration log, the broker's from its counters
//! ([`gallop_broker::grpc::Shared`], read at every scrape), the actor's from its rollout
//! counters. One registry per process (single-node mode serves all three on one port).
use anyhow::{Context, Result};
use gallop_learner::runner::IterationLog;
use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

type FGauge = Gauge<f64, AtomicU64>;
type Labels = Vec<(String, String)>;

fn label(k: &str, v: &str) -> Labels {
    vec![(k.to_string(), v.to_string())]
}

/// Advances a counter to an absolute total read elsewhere (a counter only goes up).
fn advance(c: &Counter, total: u64) {
    let now = c.get();
    if total > now {
        c.inc_by(total - now);
    }
}

/// The learner's families, set from each iteration's log.
pub struct LearnerMetrics {
    iteration: Gauge,
    samples: Counter,
    steps_per_s: FGauge,
    collect_s: FGauge,
    update_s: Histogram,
    tracking: FGauge,
    policy_lag: Gauge,
    reward: Family<Labels, FGauge>,
    loss: Family<Labels, FGauge>,
    psnet: Family<Labels, FGauge>,
    terrain_level: Family<Labels, FGauge>,
    time_per_sample: Family<Labels, FGauge>,
}

impl LearnerMetrics {
    fn register(r: &mut Registry) -> Self {
        let m = Self {
            iteration: Gauge::default(),
            samples: Counter::default(),
            steps_per_s: FGauge::default(),
            collect_s: FGauge::default(),
            update_s: Histogram::new(exponential_buckets(0.01, 2.0, 14)),
            tracking: FGauge::default(),
            policy_lag: Gauge::default(),
            reward: Family::default(),
            loss: Family::default(),
            psnet: Family::default(),
            terrain_level: Family::default(),
            time_per_sample: Family::default(),
        };
        let r = r.sub_registry_with_prefix("gallop_learner");
        r.register("iteration", "PPO updates done", m.iteration.clone());
        r.register("samples", "Transitions trained on", m.samples.clone());
        r.register(
            "steps_per_second",
            "Transitions per second of the last iteration (collection + update)",
            m.steps_per_s.clone(),
        );
        r.register(
            "collect_seconds",
            "Seconds the last iteration waited for its batch",
            m.collect_s.clone(),
        );
        r.register("update_seconds", "Seconds per PPO update", m.update_s.clone());
        r.register(
            "tracking_fraction",
            "Velocity tracking of the exploring policy as a fraction of its maximum",
            m.tracking.clone(),
        );
        r.register(
            "policy_lag",
            "Versions between the oldest behaviour policy in the batch and the one trained",
            m.policy_lag.clone(),
        );
        r.register(
            "reward",
            "Reward term, weighted and x dt, mean per step (label term)",
            m.reward.clone(),
        );
        r.register("loss", "PPO loss terms and diagnostics (label term)", m.loss.clone());
        r.register(
            "psnet",
            "PS-Net auxiliary losses, trunk gradient norms and the collapse metric (label term)",
            m.psnet.clone(),
        );
        r.register(
            "terrain_level",
            "Mean curriculum level per terrain type (label terrain)",
            m.terrain_level.clone(),
        );
        r.register(
            "time_per_sample_us",
            "Microseconds per transition of the last batch: the actors' physics, sensing, inference and whole rollout, the learner's wait for the batch and its update (label part)",
            m.time_per_sample.clone(),
        );
        m
    }

    /// One iteration's values.
    pub fn observe(&self, l: &IterationLog, tracking: f64) {
        self.iteration.set(l.iteration as i64);
        advance(&self.samples, l.total_steps);
        self.steps_per_s.set(l.steps_per_s);
        self.collect_s.set(l.collect_s);
        self.update_s.observe(l.learn_s);
        self.tracking.set(tracking);
        self.policy_lag.set(l.policy_lag as i64);
        for (k, v) in &l.reward {
            self.reward.get_or_create(&label("term", k)).set(*v);
        }
        let loss = serde_json::to_value(&l.loss).unwrap_or_default();
        for (k, v) in gallop_learner::tensorboard::flatten(&loss) {
            self.loss.get_or_create(&label("term", &k)).set(v);
        }
        if let Some(p) = &l.psnet {
            for (k, v) in
                gallop_learner::tensorboard::flatten(&serde_json::to_value(p).unwrap_or_default())
            {
                self.psnet.get_or_create(&label("term", &k)).set(v);
            }
        }
        for (k, v) in &l.terrain_level {
            self.terrain_level.get_or_create(&label("terrain", k)).set(*v);
        }
        for (part, us) in l.time_per_sample() {
            self.time_per_sample.get_or_create(&label("part", &part)).set(us);
        }
    }
}

/// The broker's families, read from its shared counters at every scrape.
struct BrokerMetrics {
    shared: Arc<gallop_broker::grpc::Shared>,
    accepted: Counter,
    rejected: Family<Labels, Counter>,
    denied: Family<Labels, Counter>,
    stale: Counter,
    queue_bytes: Gauge,
    queue_chunks: Gauge,
    connected: Gauge,
    ingest_bytes: Counter,
    published: Counter,
    latest_version: Gauge,
}

impl BrokerMetrics {
    fn register(r: &mut Registry, shared: Arc<gallop_broker::grpc::Shared>) -> Self {
        let m = Self {
            shared,
            accepted: Counter::default(),
            rejected: Family::default(),
            denied: Family::default(),
            stale: Counter::default(),
            queue_bytes: Gauge::default(),
            queue_chunks: Gauge::default(),
            connected: Gauge::default(),
            ingest_bytes: Counter::default(),
            published: Counter::default(),
            latest_version: Gauge::default(),
        };
        let r = r.sub_registry_with_prefix("gallop_broker");
        r.register("chunks_accepted", "Chunks validated and queued", m.accepted.clone());
        r.register(
            "chunks_rejected",
            "Chunks rejected by validation (label reason: field:kind)",
            m.rejected.clone(),
        );
        r.register("calls_denied", "Calls refused at the edge (label reason: unauthenticated, permission_denied:role:method)", m.denied.clone());
        r.register("chunks_stale", "Chunks dropped at pull for policy lag", m.stale.clone());
        r.register("queue_bytes", "Chunk payload bytes queued", m.queue_bytes.clone());
        r.register("queue_chunks", "Chunks queued", m.queue_chunks.clone());
        r.register(
            "connected_actors",
            "Ingest streams open (one per connected actor)",
            m.connected.clone(),
        );
        r.register(
            "ingest_bytes",
            "Payload bytes of accepted chunks (rate() is the ingest rate)",
            m.ingest_bytes.clone(),
        );
        r.register(
            "snapshots_published",
            "Policy snapshots published since start",
            m.published.clone(),
        );
        r.register(
            "latest_version",
            "Newest snapshot version in the registry",
            m.latest_version.clone(),
        );
        m
    }

    fn refresh(&self) {
        let s = self.shared.stats();
        advance(&self.accepted, s.chunks_accepted);
        for (reason, n) in &s.rejected_by_reason {
            advance(&self.rejected.get_or_create(&label("reason", reason)), *n);
        }
        for (reason, n) in &s.denied_by_reason {
            advance(&self.denied.get_or_create(&label("reason", reason)), *n);
        }
        advance(&self.stale, s.chunks_stale);
        self.queue_bytes.set(s.queue_bytes as i64);
        self.queue_chunks.set(s.queue_chunks as i64);
        self.connected.set(s.ingest_streams as i64);
        advance(&self.ingest_bytes, self.shared.ingest_bytes.load(Ordering::Relaxed));
        advance(&self.published, self.shared.published.load(Ordering::Relaxed));
        self.latest_version.set(s.latest_version as i64);
    }
}

/// The actors' families (summed over the actors of this process), from their counters.
struct ActorMetrics {
    stats: Vec<Arc<gallop_actor::stream::ActorStats>>,
    env_steps: Counter,
    env_steps_per_s: FGauge,
    chunks_sent: Counter,
    inference_s: Counter<f64, AtomicU64>,
    physics_s: Counter<f64, AtomicU64>,
    sensing_s: Counter<f64, AtomicU64>,
    blocked_s: Counter<f64, AtomicU64>,
    paused_s: Counter<f64, AtomicU64>,
    reconnects: Counter,
    last: Mutex<(std::time::Instant, u64)>,
}

impl ActorMetrics {
    fn register(r: &mut Registry, stats: Vec<Arc<gallop_actor::stream::ActorStats>>) -> Self {
        let m = Self {
            stats,
            env_steps: Counter::default(),
            env_steps_per_s: FGauge::default(),
            chunks_sent: Counter::default(),
            inference_s: Counter::default(),
            physics_s: Counter::default(),
            sensing_s: Counter::default(),
            blocked_s: Counter::default(),
            paused_s: Counter::default(),
            reconnects: Counter::default(),
            last: Mutex::new((std::time::Instant::now(), 0)),
        };
        let r = r.sub_registry_with_prefix("gallop_actor");
        r.register("env_steps", "Robot-steps simulated", m.env_steps.clone());
        r.register(
            "env_steps_per_second",
            "Robot-steps per second since the previous scrape",
            m.env_steps_per_s.clone(),
        );
        r.register("chunks_sent", "Chunks handed to the ingest stream", m.chunks_sent.clone());
        r.register("inference_seconds", "Seconds spent running the policy", m.inference_s.clone());
        r.register("physics_seconds", "Seconds spent stepping the physics", m.physics_s.clone());
        r.register("sensing_seconds", "Seconds spent rendering the sensors", m.sensing_s.clone());
        r.register(
            "blocked_seconds",
            "Seconds the rollout waited for room in the stream or for a first policy",
            m.blocked_s.clone(),
        );
        r.register(
            "paused_seconds",
            "Seconds the rollout paused for the learner's update (run.take_turns)",
            m.paused_s.clone(),
        );
        r.register(
            "reconnects",
            "Broker connections opened again after a failure",
            m.reconnects.clone(),
        );
        m
    }

    fn refresh(&self) {
        let sum = |f: fn(&gallop_actor::stream::ActorStats) -> u64| {
            self.stats.iter().map(|s| f(s)).sum::<u64>()
        };
        let steps = sum(|s| s.env_steps.load(Ordering::Relaxed));
        advance(&self.env_steps, steps);
        advance(&self.chunks_sent, sum(|s| s.chunks_sent.load(Ordering::Relaxed)));
        advance(&self.reconnects, sum(|s| s.reconnects.load(Ordering::Relaxed)));
        for (c, us) in [
            (&self.inference_s, sum(|s| s.inference_us.load(Ordering::Relaxed))),
            (&self.physics_s, sum(|s| s.physics_us.load(Ordering::Relaxed))),
            (&self.sensing_s, sum(|s| s.sensing_us.load(Ordering::Relaxed))),
            (&self.blocked_s, sum(|s| s.blocked_us.load(Ordering::Relaxed))),
            (&self.paused_s, sum(|s| s.paused_us.load(Ordering::Relaxed))),
        ] {
            let (total, have) = (us as f64 * 1e-6, c.get());
            if total > have {
                c.inc_by(total - have);
            }
        }
        let mut last = self.last.lock().expect("metrics lock");
        let dt = last.0.elapsed().as_secs_f64();
        if dt > 0.5 {
            self.env_steps_per_s.set(steps.saturating_sub(last.1) as f64 / dt);
            *last = (std::time::Instant::now(), steps);
        }
    }
}

/// One process's metrics.
pub struct Metrics {
    registry: Registry,
    /// Set when this process runs a learner.
    pub learner: Option<LearnerMetrics>,
    broker: Option<BrokerMetrics>,
    actors: Option<ActorMetrics>,
}

impl Metrics {
    /// Families for the parts this process runs.
    pub fn new(
        learner: bool,
        broker: Option<Arc<gallop_broker::grpc::Shared>>,
        actors: Vec<Arc<gallop_actor::stream::ActorStats>>,
    ) -> Self {
        let mut registry = Registry::default();
        let learner = learner.then(|| LearnerMetrics::register(&mut registry));
        let broker = broker.map(|b| BrokerMetrics::register(&mut registry, b));
        let actors = (!actors.is_empty()).then(|| ActorMetrics::register(&mut registry, actors));
        Self { registry, learner, broker, actors }
    }

    /// The exposition text, counters read now.
    pub fn render(&self) -> String {
        if let Some(b) = &self.broker {
            b.refresh();
        }
        if let Some(a) = &self.actors {
            a.refresh();
        }
        let mut out = String::new();
        encode(&mut out, &self.registry).expect("writing to a String");
        out
    }
}

/// With `listen` given, builds the metrics and serves them there; None without.
pub async fn start(
    listen: Option<&str>,
    make: impl FnOnce() -> Metrics,
) -> Result<Option<Arc<Metrics>>> {
    let Some(addr) = listen else { return Ok(None) };
    let metrics = Arc::new(make());
    serve(addr, metrics.clone()).await?;
    Ok(Some(metrics))
}

/// Serves `GET /metrics` on `addr` until the process ends; returns the bound address.
async fn serve(addr: &str, metrics: Arc<Metrics>) -> Result<std::net::SocketAddr> {
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("--metrics-listen {addr}: cannot bind"))?;
    let bound = listener.local_addr()?;
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let m = metrics.clone();
            async move {
                (
                    [(
                        axum::http::header::CONTENT_TYPE,
                        "application/openmetrics-text; version=1.0.0; charset=utf-8",
                    )],
                    m.render(),
                )
            }
        }),
    );
    tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, app).await {
            tracing::error!("metrics endpoint: {e}");
        }
    });
    eprintln!("gallop: metrics on http://{bound}/metrics");
    Ok(bound)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gallop_proto::security::Role;

    #[test]
    fn calls_refused_at_the_edge_are_counted_by_reason() {
        let dir = tempfile::tempdir().unwrap();
        let registry = gallop_broker::registry::Registry::open(dir.path()).unwrap();
        let gate = gallop_broker::auth::Gate::new([(Role::Actor, "a".to_string())]);
        let shared = gallop_broker::grpc::Shared::gated(Default::default(), registry, gate);
        let m = Metrics::new(false, Some(shared.clone()), Vec::new());
        assert!(shared.admit("/gallop.v1.Trajectories/Publish", None).is_err());
        assert!(shared.admit("/gallop.v1.Trajectories/Publish", Some(b"Bearer a")).is_err());
        assert!(shared.admit("/gallop.v1.Trajectories/Ingest", Some(b"Bearer a")).is_ok());
        let text = m.render();
        assert!(
            text.contains("gallop_broker_calls_denied_total{reason=\"unauthenticated\"} 1"),
            "{text}"
        );
        assert!(
            text.contains(
                "gallop_broker_calls_denied_total{reason=\"permission_denied:actor:Publish\"} 1"
            ),
            "{text}"
        );
    }
}
