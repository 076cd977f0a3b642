//! `gallop eval`: a snapshot's velocity tracking on the training task, acting with its
//! means (or sampling, as the actors do, with `--stochastic`).
//!
//! Training logs measure the exploring policy: with an action std of ~0.5 the noise alone
//! costs tracking and feeds the smoothness penalties. This runs the same env (the config's
//! `[sim]` and `[env]`, commands, resets, terminations), the same observation builder and
//! the same ONNX runtime as an actor, and prints every reward term per step and the tracking
//! terms as fractions of their maximum.
use anyhow::{Context, Result};
use gallop_actor::record::{EnvRecorder, kinematics};
use gallop_deploy::policy::Policy;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::evaluator::{Evaluator, Scene};
use crate::config::GallopConfig;

/// What an evaluation measured: per reward term and diagnostic, the mean per robot-step;
/// terminations by cause.
#[derive(Debug, Default)]
pub struct EvalResult {
    /// Reward terms, weighted and × dt, mean per step.
    pub reward: BTreeMap<String, f64>,
    /// Diagnostics (`lin_vel_error`, ...), mean per step.
    pub diag: BTreeMap<String, f64>,
    /// Episode ends by cause.
    pub terminations: BTreeMap<String, u32>,
    /// Robot-steps run.
    pub steps: u64,
    /// The linear-velocity tracking term as a fraction of its maximum.
    pub tracking_lin_vel: f64,
    /// The yaw-rate tracking term as a fraction of its maximum.
    pub tracking_ang_vel: f64,
}

/// How a snapshot is evaluated: on how many robots, for how long, how it acts.
#[derive(Debug, Clone)]
pub struct EvalSpec {
    /// Robots.
    pub envs: usize,
    /// Simulated seconds.
    pub seconds: f32,
    /// Sample actions from the policy's Gaussian (as the actors do) instead of its means.
    pub stochastic: bool,
    /// Seed of resets and commands.
    pub seed: u64,
    /// Record robot 0's run into this MCAP file.
    pub record: Option<PathBuf>,
}

impl EvalSpec {
    /// Mean actions, no recording: the evaluation every score (promotion, fidelity) uses.
    pub fn mean_actions(envs: usize, seconds: f32, seed: u64) -> Self {
        Self { envs, seconds, stochastic: false, seed, record: None }
    }
}

/// Runs `policy` (ONNX bytes) on `cfg`'s task as `spec` says; `progress` hears the
/// simulated seconds done and the tracking so far.
pub fn evaluate(
    cfg: &GallopConfig,
    onnx: &[u8],
    spec: &EvalSpec,
    mut progress: impl FnMut(f32, f64),
) -> Result<EvalResult> {
    let EvalSpec { envs, seconds, stochastic, seed, ref record } = *spec;
    let mut env_cfg = cfg.env.clone();
    env_cfg.num_envs = envs;
    let model = gallop_sim::robot::load_model(&cfg.sim.urdf)?;
    let scene = Scene { model: &model, sim: &cfg.sim, env: &env_cfg, seed };
    let mut ev = Evaluator::new(scene, Policy::load(onnx, envs)?, stochastic, |_| {});
    if let Some(path) = record {
        let meta = gallop_record::metadata([
            ("source", "eval".into()),
            ("seed", seed.to_string()),
            ("stochastic", stochastic.to_string()),
            ("config", cfg.to_toml()),
        ]);
        ev.rollout.record =
            Some(EnvRecorder::continuous(path, kinematics(&model), ev.env(), 0, meta)?);
    }
    let policy_dt = ev.env().control_dt();
    let total = (seconds / policy_dt).ceil() as usize;
    let mut out = EvalResult::default();
    let mut done = 0;
    // A term's mean per step as a fraction of its maximum (weight x policy dt).
    let w = &cfg.env.rewards;
    let frac = |per_step: f64, weight: f32| per_step / (weight as f64 * policy_dt as f64);
    while done < total {
        let steps = 50.min(total - done);
        let chunk = ev.step(steps)?;
        let ep = chunk.episodes.unwrap_or_default();
        for (k, v) in ep.reward_terms {
            *out.reward.entry(k).or_default() += v;
        }
        // The chunks' `time_us.*` say where the loop's time went: not a property of the
        // policy, and not the same twice, so not part of the evaluation.
        for (k, v) in ep.sums.into_iter().filter(|(k, _)| !k.starts_with("time_us.")) {
            *out.diag.entry(k).or_default() += v;
        }
        for (k, v) in ep.terminations {
            *out.terminations.entry(k).or_default() += v;
        }
        out.steps += ep.steps;
        done += steps;
        let sum = out.reward.get("tracking_lin_vel").copied().unwrap_or(0.0);
        progress(done as f32 * policy_dt, frac(sum / out.steps.max(1) as f64, w.tracking_lin_vel));
    }
    if let Some(mut rec) = ev.rollout.record.take() {
        rec.finish()?;
    }
    if let Some(e) = ev.rollout.recorded.drain(..).find_map(Result::err) {
        return Err(e.into());
    }
    let n = out.steps.max(1) as f64;
    out.reward.values_mut().for_each(|v| *v /= n);
    out.diag.values_mut().for_each(|v| *v /= n);
    let term = |t: &str| out.reward.get(t).copied().unwrap_or(0.0);
    out.tracking_lin_vel = frac(term("tracking_lin_vel"), w.tracking_lin_vel);
    out.tracking_ang_vel = frac(term("tracking_ang_vel"), w.tracking_ang_vel);
    Ok(out)
}

/// `gallop eval`: loads the config and snapshot, evaluates, prints.
pub fn run(cfg: &GallopConfig, policy: &Path, spec: &EvalSpec) -> Result<()> {
    let EvalSpec { envs, seconds, stochastic, ref record, .. } = *spec;
    let onnx = std::fs::read(policy).with_context(|| format!("read {}", policy.display()))?;
    let mut bar =
        crate::progress::Progress::new("gallop eval", "simulated s", seconds.ceil() as u64, 0);
    let r = evaluate(cfg, &onnx, spec, |t, track| {
        bar.update(t as u64, format!("| tracking {track:.2} of max"))
    })?;
    bar.finish();
    println!(
        "gallop eval: {} on {} robots x {seconds} s ({}), {} robot-steps",
        policy.display(),
        envs,
        if stochastic { "sampling actions" } else { "mean actions" },
        r.steps
    );
    println!(
        "velocity tracking: {:.3} of its maximum; yaw-rate tracking: {:.3}",
        r.tracking_lin_vel, r.tracking_ang_vel
    );
    for (k, v) in &r.diag {
        println!("  {k:<20} {v:>10.4}");
    }
    println!("reward terms (per step, weighted x dt):");
    for (k, v) in &r.reward {
        println!("  {k:<20} {v:>10.5}");
    }
    println!("episode ends: {:?}", r.terminations);
    if let Some(path) = record {
        println!("recorded robot 0: {} (open it in Foxglove)", path.display());
    }
    Ok(())
}

/// `gallop import-policy` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ImportArgs {
    /// The ONNX to import.
    pub onnx: PathBuf,
    /// The snapshot to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Config with the robot contract the policy was trained with (default pose, action
    /// scales, PD gains, rates).
    #[command(flatten)]
    pub config: crate::config::ConfigArgs,
    /// The action std the snapshot declares (the ONNX has none; only sampled
    /// evaluation uses it).
    #[arg(long, default_value_t = 0.1)]
    pub std: f32,
}

/// `gallop import-policy`: a policy exported elsewhere (one observation input of its last k
/// proprioceptive frames in Gallop's frame layout, one action output; e.g. the official
/// Lite3 policy of DeepRoboticsLab/Lite3_rl_deploy) written as a Gallop snapshot, with the
/// robot contract of `config` (default pose, action scales, PD gains, rates: those it was
/// trained with) in its manifest and `std` as its declared action std. `gallop eval` and
/// `gallop bench fidelity --policy` then run it; the rollout feeds it its newest k frames.
pub fn import(args: &ImportArgs) -> Result<()> {
    let ImportArgs { ref onnx, ref out, std, .. } = *args;
    let cfg = args.config.load()?;
    anyhow::ensure!(
        cfg.learner.network != gallop_learner::config::Network::Psnet,
        "import-policy takes a proprioceptive policy: the config's learner.network is psnet"
    );
    anyhow::ensure!(std > 0.0 && std.is_finite(), "--std {std}: must be positive");
    let foreign = std::fs::read(onnx).with_context(|| format!("read {}", onnx.display()))?;
    let manifest = crate::wiring::robot_manifest(&cfg)?;
    let bytes = gallop_learner::export::adopt_onnx(&foreign, manifest, std.ln())
        .map_err(|e| anyhow::anyhow!("{}: {e}", onnx.display()))?;
    let policy = Policy::load(&bytes, 1)
        .with_context(|| format!("{}: the imported snapshot does not load", onnx.display()))?;
    policy
        .run(&vec![0.0; policy.obs_dim()], &[])
        .with_context(|| format!("{}: the imported snapshot does not run", onnx.display()))?;
    gallop_proto::durable::write_atomic(out, &bytes)
        .with_context(|| format!("write {}", out.display()))?;
    println!(
        "{}: {} frame(s) of history, input {}, output {}",
        out.display(),
        policy.manifest.history_len,
        policy.manifest.input_name,
        policy.manifest.output_name
    );
    Ok(())
}
