//! `gallop eval`: a snapshot's velocity tracking on the training task, acting with its
//! means (or sampling, as the actors do, with `--stochastic`).
//!
//! Training logs measure the exploring policy: with an action std of ~0.5 the noise alone
//! costs tracking and feeds the smoothness penalties. This runs the same env (the config's
//! `[sim]` and `[env]`, commands, resets, terminations), the same observation builder and
//! the same ONNX runtime as an actor, and prints every reward term per step and the tracking
//! terms as fractions of their maximum.
use anyhow::{Context, Result};
use gallop_actor::env::VecEnv;
use gallop_actor::record::{EnvRecorder, kinematics};
use gallop_actor::rollout::Rollout;
use gallop_deploy::policy::Policy;
use std::collections::BTreeMap;
use std::path::Path;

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

/// Runs `policy` (ONNX bytes) on `cfg`'s task with `envs` robots for `seconds` of sim time;
/// with `record`, robot 0's run goes into that MCAP file.
pub fn evaluate(
    cfg: &GallopConfig,
    onnx: &[u8],
    envs: usize,
    seconds: f32,
    stochastic: bool,
    seed: u64,
    record: Option<&Path>,
    mut progress: impl FnMut(f32, f64),
) -> Result<EvalResult> {
    let mut env_cfg = cfg.env.clone();
    env_cfg.num_envs = envs;
    let model = gallop_actor::stream::load_model(&cfg.sim)?;
    let env = VecEnv::new(&model, &cfg.sim, &env_cfg, seed);
    let policy = Policy::load(onnx, envs)?;
    let mut rollout = Rollout::new(env, "eval".into(), seed);
    rollout.deterministic = !stochastic;
    if let Some(path) = record {
        let meta = gallop_record::metadata([
            ("source", "eval".into()),
            ("seed", seed.to_string()),
            ("stochastic", stochastic.to_string()),
            ("config", cfg.to_toml()),
        ]);
        rollout.record =
            Some(EnvRecorder::continuous(path, kinematics(&model), &rollout.env, 0, meta)?);
    }
    let policy_dt = rollout.env.control_dt();
    let total = (seconds / policy_dt).ceil() as usize;
    let mut out = EvalResult::default();
    let mut done = 0;
    // A term's mean per step as a fraction of its maximum (weight x policy dt).
    let w = &cfg.env.rewards;
    let frac = |per_step: f64, weight: f32| per_step / (weight as f64 * policy_dt as f64);
    while done < total {
        let steps = 50.min(total - done);
        let chunk = rollout.collect(&policy, 0, steps)?;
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
    if let Some(mut rec) = rollout.record.take() {
        rec.finish()?;
    }
    if let Some(e) = rollout.recorded.drain(..).find_map(Result::err) {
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
pub fn run(
    config: Option<&Path>,
    policy: &Path,
    envs: usize,
    seconds: f32,
    stochastic: bool,
    seed: u64,
    record: Option<&Path>,
) -> Result<()> {
    let cfg = GallopConfig::load(config)?;
    let onnx = std::fs::read(policy).with_context(|| format!("read {}", policy.display()))?;
    let mut bar =
        crate::progress::Progress::new("gallop eval", "simulated s", seconds.ceil() as u64, 0);
    let r = evaluate(&cfg, &onnx, envs, seconds, stochastic, seed, record, |t, track| {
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

/// `gallop eval --table` options (besides the policies, config and seed).
#[derive(Debug, Default)]
pub struct TableOptions {
    /// Robots per row.
    pub robots: usize,
    /// Reference column file.
    pub paper: Option<std::path::PathBuf>,
    /// JSON output.
    pub json: Option<std::path::PathBuf>,
    /// CSV output.
    pub csv: Option<std::path::PathBuf>,
    /// PNG bar chart.
    pub plot: Option<std::path::PathBuf>,
    /// `K/N`.
    pub shard: Option<String>,
    /// Only these skills' rows (overrides `table.skills` when not empty).
    pub skills: Vec<String>,
    /// The shard file.
    pub out: Option<std::path::PathBuf>,
    /// Shard files to merge.
    pub merge: Vec<std::path::PathBuf>,
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || anyhow::anyhow!("--shard {s:?}: expected K/N, e.g. 0/4");
    let (k, n) = s.split_once('/').ok_or_else(bad)?;
    Ok((k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?))
}

/// `gallop eval --table`: runs (or merges) the table, prints it, writes the files asked for.
pub fn table(
    config: Option<&Path>,
    policies: &[std::path::PathBuf],
    seed: u64,
    opt: &TableOptions,
) -> Result<()> {
    use crate::table;
    let mut cfg = GallopConfig::load(config)?;
    if !opt.skills.is_empty() {
        cfg.table.skills = opt.skills.clone();
        cfg.table.validate().map_err(|e| anyhow::anyhow!("--skill: {e}"))?;
    }
    let started = std::time::Instant::now();
    let run = if !opt.merge.is_empty() {
        anyhow::ensure!(
            policies.is_empty() && opt.shard.is_none(),
            "--merge combines shard files: give no --policy or --shard with it"
        );
        let shards = opt
            .merge
            .iter()
            .map(|p| -> Result<table::TableRun> {
                let text =
                    std::fs::read_to_string(p).with_context(|| format!("read {}", p.display()))?;
                serde_json::from_str(&text)
                    .with_context(|| format!("{}: not a table shard file", p.display()))
            })
            .collect::<Result<Vec<_>>>()?;
        table::merge(shards)?
    } else {
        anyhow::ensure!(!policies.is_empty(), "--table needs at least one --policy");
        let shard = opt.shard.as_deref().map(parse_shard).transpose()?;
        anyhow::ensure!(
            shard.is_none() || opt.out.is_some(),
            "--shard writes a shard file: give --out FILE"
        );
        let loaded = table::load_policies(policies)?;
        let units = table::plan(&cfg.table, loaded.len(), opt.robots, shard).len();
        let bar = std::sync::Mutex::new(crate::progress::Progress::new(
            "gallop eval --table",
            "units",
            units as u64,
            0,
        ));
        let run = table::run(&cfg, &loaded, opt.robots, seed, shard, |done, total| {
            bar.lock()
                .expect("bar")
                .update(done as u64, format!("| {done}/{total} (policy, row, level) units"));
        })?;
        bar.into_inner().expect("bar").finish();
        if let Some(out) = &opt.out {
            gallop_proto::durable::write_atomic(out, serde_json::to_string(&run)?.as_bytes())
                .with_context(|| format!("write {}", out.display()))?;
            if shard.is_some() {
                eprintln!(
                    "gallop eval --table: shard {} written to {} in {:.0} s",
                    opt.shard.as_deref().unwrap_or_default(),
                    out.display(),
                    started.elapsed().as_secs_f64()
                );
                return Ok(());
            }
        }
        run
    };
    let reference =
        opt.paper.as_deref().map(|p| table::load_reference(p, &run.table)).transpose()?;
    let rep = table::report(&run, reference.as_ref());
    print!("{}", table::render(&rep));
    println!("({:.0} s)", started.elapsed().as_secs_f64());
    if let Some(p) = &opt.json {
        gallop_proto::durable::write_atomic(p, serde_json::to_string_pretty(&rep)?.as_bytes())
            .with_context(|| format!("write {}", p.display()))?;
    }
    if let Some(p) = &opt.csv {
        gallop_proto::durable::write_atomic(p, table::csv(&rep).as_bytes())
            .with_context(|| format!("write {}", p.display()))?;
    }
    if let Some(p) = &opt.plot {
        crate::chart::bar_chart(p, &rep).with_context(|| format!("write {}", p.display()))?;
    }
    Ok(())
}

/// `gallop import-policy`: a policy exported elsewhere (one observation input of its last k
/// proprioceptive frames in Gallop's frame layout, one action output; e.g. the official
/// Lite3 policy of DeepRoboticsLab/Lite3_rl_deploy) written as a Gallop snapshot, with the
/// robot contract of `config` (default pose, action scales, PD gains, rates: those it was
/// trained with) in its manifest and `std` as its declared action std. `gallop eval` and
/// `gallop bench fidelity --policy` then run it; the rollout feeds it its newest k frames.
pub fn import(config: Option<&Path>, onnx: &Path, out: &Path, std: f32) -> Result<()> {
    let cfg = GallopConfig::load(config)?;
    anyhow::ensure!(
        cfg.learner.network != "psnet",
        "import-policy takes a proprioceptive policy: the config's learner.network is psnet"
    );
    anyhow::ensure!(std > 0.0 && std.is_finite(), "--std {std}: must be positive");
    let foreign = std::fs::read(onnx).with_context(|| format!("read {}", onnx.display()))?;
    let manifest = crate::single_node::robot_manifest(&cfg)?;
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
