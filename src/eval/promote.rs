//! The promotion gate: a snapshot becomes `promoted` (what deploy agents follow) only after
//! an evaluation on the task beats the version promoted now.
//!
//! [`gate`] is the one path, for `gallop promote --version V` (an operator, `admin` role) and
//! for the learner's automatic promotion ([`follow`], `learner` role, every
//! `[promotion] every` iterations): fetch the candidate and the incumbent, verify both at
//! the intake check (`deploy::fetch::verify`: digest and signature), evaluate both in the
//! same run ([`evaluate`]: the eval tracker's velocity tracking, or Table I's mean success),
//! [`decide`] against the thresholds in `[promotion]`, and only then call the broker's
//! Promote, which checks again that the score beats the incumbent's and that `promoted`
//! did not move meanwhile, and records who promoted what and why.
use super::table::Column;
use super::tracker::{EvalSpec, evaluate as track};
use crate::config::{GallopConfig, PromotionConfig, PromotionMethod};
use anyhow::{Context, Result, bail};
use gallop_proto::client::Broker;
use gallop_proto::pb::policy_fetch_client::PolicyFetchClient;
use gallop_proto::pb::{
    GetPolicyRequest, PolicyInfo, PolicySnapshot, PromoteRequest, get_policy_request,
};
use gallop_proto::signing::Trust;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

/// Scores of `policies` (ONNX bytes) on `cfg`'s task, one per policy, by `[promotion]`'s
/// method. Deterministic for a given seed, so a score can be cached by digest.
pub fn evaluate(cfg: &GallopConfig, policies: &[&[u8]]) -> Result<Vec<f64>> {
    let pc = &cfg.promotion;
    match pc.method {
        PromotionMethod::Table => {
            let named: Vec<Column> = policies
                .iter()
                .enumerate()
                .map(|(k, b)| Column::new(format!("p{k}"), b.to_vec()))
                .collect();
            let run = super::table::run(cfg, &named, pc.envs, pc.seed, None, |_, _| {})?;
            Ok((0..policies.len())
                .map(|p| {
                    let rows = &run.cells;
                    rows.iter().map(|r| super::report::summarise(&r[p]).success).sum::<f64>()
                        / rows.len().max(1) as f64
                })
                .collect())
        }
        PromotionMethod::Tracking => policies
            .iter()
            .map(|b| {
                let spec = EvalSpec::mean_actions(pc.envs, pc.seconds, pc.seed);
                Ok(track(cfg, b, &spec, |_, _| {})?.tracking_lin_vel)
            })
            .collect(),
    }
}

/// `gallop promote` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct PromoteArgs {
    /// The broker, and the config with the task, `[promotion]` and `[security]`.
    #[command(flatten)]
    pub admin: crate::ops::clients::AdminArgs,
    /// The candidate version.
    #[arg(long)]
    pub version: u64,
    /// Kept with the promotion record (required with --force).
    #[arg(long, default_value = "")]
    pub reason: String,
    /// Promote without an evaluation (an operator's rollback); recorded as forced.
    #[arg(long)]
    pub force: bool,
}

/// `gallop promote`: the gate on `--version` (or, with `--force`, a recorded rollback);
/// prints the outcome as JSON and fails when the version was not promoted.
pub async fn command(args: &PromoteArgs) -> Result<()> {
    let cfg = args.admin.config.load()?;
    let dial = cfg.security.broker(&args.admin.broker, gallop_proto::security::Role::Admin)?;
    let (version, reason) = (args.version, &args.reason);
    if args.force {
        anyhow::ensure!(
            !reason.trim().is_empty(),
            "--force needs --reason (it is kept with the record)"
        );
        let info = force(&dial, version, reason).await?;
        println!("{}", serde_json::to_string(&info)?);
        return Ok(());
    }
    let trust = crate::wiring::trust(&cfg)?;
    let selector = get_policy_request::Selector::Version(version);
    let o = gate(&dial, &cfg, &trust, selector, reason, &mut Default::default()).await?;
    println!("{}", serde_json::to_string(&o)?);
    anyhow::ensure!(o.promoted, "version {version} not promoted: {}", o.reason);
    Ok(())
}

/// The gate's rule: Ok if `candidate` reaches `min_score` and beats `incumbent` by more
/// than `margin`; otherwise why not.
pub fn decide(pc: &PromotionConfig, candidate: f64, incumbent: Option<f64>) -> Result<(), String> {
    if !(candidate >= pc.min_score) {
        return Err(format!("scores {candidate:.4}, below promotion.min_score {}", pc.min_score));
    }
    if let Some(inc) = incumbent
        && !(candidate > inc + pc.margin)
    {
        return Err(format!(
            "scores {candidate:.4}, not above the promoted one's {inc:.4} + promotion.margin {}",
            pc.margin
        ));
    }
    Ok(())
}

/// What [`gate`] did.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    /// The candidate.
    pub version: u64,
    /// Its learner iteration.
    pub iteration: u64,
    /// Its score.
    pub score: f64,
    /// The version promoted before, and its score in the same evaluation.
    pub incumbent: Option<(u64, f64)>,
    /// Promoted, or kept back.
    pub promoted: bool,
    /// Why not (empty when promoted).
    pub reason: String,
    /// What the scores measure.
    pub metric: String,
}

/// Scores by digest: the incumbent's score is measured once, not at every evaluation.
pub type ScoreCache = BTreeMap<String, f64>;

async fn fetch_client(
    broker: &Broker,
    timeout: Duration,
) -> Result<PolicyFetchClient<gallop_proto::client::Channel>> {
    Ok(PolicyFetchClient::new(crate::ops::clients::connect(broker, timeout).await?)
        .max_decoding_message_size(gallop_proto::MAX_MESSAGE_BYTES))
}

async fn get(
    client: &mut PolicyFetchClient<gallop_proto::client::Channel>,
    selector: get_policy_request::Selector,
) -> Result<Option<PolicySnapshot>> {
    match client.get(GetPolicyRequest { selector: Some(selector.clone()) }).await {
        Ok(r) => Ok(Some(r.into_inner())),
        Err(e) if e.code() == tonic::Code::NotFound => Ok(None),
        Err(e) => bail!("Get {selector:?}: {}: {}", e.code(), e.message()),
    }
}

/// Runs `f` on a thread of its own at the actors' lower priority, so an evaluation on the
/// learner's machine does not slow the update.
async fn off_thread<T: Send + 'static>(
    nice: i32,
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    std::thread::Builder::new().name("promotion-eval".into()).spawn(move || {
        gallop_actor::stream::lower_priority(nice);
        let _ = tx.send(f());
    })?;
    rx.await.context("the evaluation thread died")
}

/// Evaluates the snapshot `candidate` names (a version, or `latest`) against the promoted
/// one and promotes it if it wins (see the module docs). `reason` is added to the record. Err only when something failed (broker,
/// verification, evaluation); a candidate that loses is an Ok outcome with `promoted: false`.
pub async fn gate(
    broker: &Broker,
    cfg: &GallopConfig,
    trust: &Trust,
    candidate: get_policy_request::Selector,
    reason: &str,
    cache: &mut ScoreCache,
) -> Result<Outcome> {
    use get_policy_request::Selector;
    let mut client = fetch_client(broker, Duration::from_secs(30)).await?;
    let candidate = get(&mut client, candidate.clone())
        .await?
        .with_context(|| format!("{}: no snapshot for {candidate:?}", broker.url))?;
    let version = candidate.version;
    let incumbent =
        get(&mut client, Selector::Tag(gallop_broker::registry::PROMOTED.into())).await?;
    for s in std::iter::once(&candidate).chain(&incumbent) {
        gallop_deploy::fetch::verify(s, trust, 1)
            .map_err(|e| anyhow::anyhow!("refused at intake: {e}"))?;
    }
    let pc = cfg.promotion.clone();
    let metric = pc.metric();
    let mut outcome = Outcome {
        version,
        iteration: candidate.iteration,
        score: 0.0,
        incumbent: None,
        promoted: false,
        reason: String::new(),
        metric: metric.clone(),
    };
    if incumbent.as_ref().is_some_and(|i| i.version == version) {
        outcome.reason = "already promoted".into();
        return Ok(outcome);
    }
    // Evaluate what is not cached yet, both in one run.
    let key = |s: &PolicySnapshot| format!("{}|{metric}", s.sha256);
    let mut todo: Vec<&PolicySnapshot> = std::iter::once(&candidate)
        .chain(&incumbent)
        .filter(|s| !cache.contains_key(&key(s)))
        .collect();
    todo.dedup_by_key(|s| key(s));
    let bytes: Vec<Vec<u8>> = todo.iter().map(|s| s.onnx.clone()).collect();
    let (c, nice) = (cfg.clone(), cfg.actor.nice);
    let scores = off_thread(nice, move || {
        evaluate(&c, &bytes.iter().map(|b| b.as_slice()).collect::<Vec<_>>())
    })
    .await??;
    for (s, score) in todo.iter().zip(scores) {
        cache.insert(key(s), score);
    }
    outcome.score = cache[&key(&candidate)];
    outcome.incumbent = incumbent.as_ref().map(|i| (i.version, cache[&key(i)]));
    if let Err(why) = decide(&pc, outcome.score, outcome.incumbent.map(|(_, s)| s)) {
        outcome.reason = why;
        return Ok(outcome);
    }
    let note = format!(
        "passed min_score {} and margin {}{}{reason}",
        pc.min_score,
        pc.margin,
        if reason.is_empty() { "" } else { "; " }
    );
    let (inc_version, inc_score) = outcome.incumbent.unwrap_or((0, 0.0));
    let req = PromoteRequest {
        version,
        incumbent: inc_version,
        metric,
        score: outcome.score,
        incumbent_score: inc_score,
        reason: note,
        force: false,
    };
    match client.promote(req).await {
        Ok(_) => outcome.promoted = true,
        // The gate at the broker disagreed (another promotion raced this one).
        Err(e) if e.code() == tonic::Code::FailedPrecondition => {
            outcome.reason = e.message().to_string()
        }
        Err(e) => bail!("{}: Promote v{version}: {}: {}", broker.url, e.code(), e.message()),
    }
    Ok(outcome)
}

/// An operator's override: points `promoted` at `version` without an evaluation (a
/// rollback); the record says it was forced and why.
pub async fn force(broker: &Broker, version: u64, reason: &str) -> Result<PolicyInfo> {
    let mut client = fetch_client(broker, Duration::from_secs(10)).await?;
    let incumbent = get(
        &mut client,
        get_policy_request::Selector::Tag(gallop_broker::registry::PROMOTED.into()),
    )
    .await?
    .map_or(0, |s| s.version);
    let req = PromoteRequest {
        version,
        incumbent,
        reason: reason.to_string(),
        force: true,
        ..Default::default()
    };
    let info = client.promote(req).await.map_err(|e| {
        anyhow::anyhow!(
            "{}: Promote v{version} (forced): {}: {}",
            broker.url,
            e.code(),
            e.message()
        )
    })?;
    Ok(info.into_inner())
}

/// The learner's automatic promotion: each time the learner's iteration (`iterations`,
/// sent by its progress callback) passes the next multiple of `[promotion] every`, the
/// snapshot it just published (`latest`) goes through [`gate`]. Ends when the learner drops
/// the sender. Each outcome is logged and appended to `log` (`promotions.jsonl` in the run
/// folder); a failure is logged and the next due iteration tries again: the gate never
/// stops training.
pub async fn follow(
    broker: Broker,
    cfg: GallopConfig,
    trust: Trust,
    log: PathBuf,
    mut iterations: tokio::sync::watch::Receiver<u64>,
) {
    let every = cfg.promotion.every;
    let mut cache = ScoreCache::new();
    // A fresh policy is not worth an evaluation: the first comes `every` iterations in.
    let mut next_at = every;
    loop {
        let it = loop {
            let it = *iterations.borrow_and_update();
            if it >= next_at {
                break it;
            }
            if iterations.changed().await.is_err() {
                return;
            }
        };
        next_at = it + every;
        let round = async {
            let o = gate(
                &broker,
                &cfg,
                &trust,
                get_policy_request::Selector::Tag("latest".into()),
                "automatic, by the learner",
                &mut cache,
            )
            .await?;
            if o.promoted {
                tracing::info!(
                    "promotion: version {} (iteration {}) promoted, score {:.4} vs {:?}",
                    o.version,
                    o.iteration,
                    o.score,
                    o.incumbent
                );
            } else {
                tracing::info!(
                    "promotion: version {} (iteration {}) kept back: {}",
                    o.version,
                    o.iteration,
                    o.reason
                );
            }
            append_line(&log, &serde_json::to_string(&o)?)
        };
        if let Err(e) = round.await {
            tracing::warn!("promotion at iteration {it}: {e:#}; trying again at {next_at}");
        }
    }
}

fn append_line(path: &std::path::Path, line: &str) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("open {}", path.display()))?;
    writeln!(f, "{line}").with_context(|| format!("write {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_candidate_must_reach_the_floor_and_beat_the_incumbent_by_the_margin() {
        let pc = PromotionConfig { min_score: 0.5, margin: 0.02, ..Default::default() };
        assert!(decide(&pc, 0.6, None).is_ok());
        assert!(decide(&pc, 0.49, None).unwrap_err().contains("min_score"));
        assert!(decide(&pc, f64::NAN, None).is_err());
        assert!(decide(&pc, 0.7, Some(0.6)).is_ok());
        assert!(decide(&pc, 0.61, Some(0.6)).unwrap_err().contains("margin"));
        assert!(
            decide(&pc, 0.6 + 0.02, Some(0.6)).is_err(),
            "equal to incumbent + margin does not beat it"
        );
    }

    #[test]
    fn settings_are_checked_by_key() {
        assert!(PromotionConfig::default().validate().is_ok());
        let e = GallopConfig::parse("[promotion]\nmethod = \"vibes\"\n", "p.toml").unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("promotion.method") && e.contains("tracking") && e.contains("table"),
            "{e}"
        );
        assert!(
            PromotionConfig { envs: 0, ..Default::default() }
                .validate()
                .unwrap_err()
                .contains("promotion.envs")
        );
        assert!(
            PromotionConfig { margin: -1.0, ..Default::default() }
                .validate()
                .unwrap_err()
                .contains("promotion.margin")
        );
    }
}
