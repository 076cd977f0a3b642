//! `gallop bench inference`: the deploy path at batch 1 on one core. tract (what the robot and
//! the actors run) next to onnxruntime (PyPI, one thread, `bench/ort_peer.py`) on the same
//! ONNX file, for the MLP snapshot and PS-Net's full preset; and the agent's
//! state-to-command latency (observation, policy, targets, encoded joint command) per policy
//! step, from `deploy::agent::Controller::tick`.
use anyhow::{Context, Result, bail};
use gallop_deploy::agent::{AgentConfig, Controller, Phase};
use gallop_deploy::policy::Policy;
use gallop_deploy::protocol::RobotState;
use gallop_learner::config::LearnerConfig;
use gallop_learner::export::{export_onnx, test_manifest};
use gallop_learner::export_psnet::export_psnet_onnx;
use gallop_learner::ppo::{Ppo, default_device};
use gallop_learner::psnet::{PsNet, PsNetConfig};
use gallop_learner::rng::SplitMix64;
use std::path::Path;
use std::process::Command;
use std::time::Instant;

use super::peer::{self, median};

/// A policy's inputs: observation, depth and recurrent state.
type Inputs = (Vec<f32>, Vec<f32>, Vec<f32>);

/// `onnx` loaded for batch 1, with fixed pseudo-random inputs: obs, depth (1-2 m), zero state.
fn policy_and_inputs(onnx: &[u8]) -> Result<(Policy, Inputs)> {
    let p = Policy::load(onnx, 1).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut r = SplitMix64::new(3);
    let obs = r.uniform_vec(p.obs_dim());
    let depth = r.uniform_vec(p.depth_len()).iter().map(|x| 1.0 + x).collect::<Vec<_>>();
    let state = vec![0.0; p.state_dim()];
    Ok((p, (obs, depth, state)))
}

/// Median seconds per tract call at batch 1.
fn tract_latency(onnx: &[u8], iters: usize) -> Result<f64> {
    let (p, (obs, depth, state)) = policy_and_inputs(onnx)?;
    for _ in 0..20 {
        p.run_with_depth(&obs, &depth, &state).map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t0 = Instant::now();
        std::hint::black_box(
            p.run_with_depth(&obs, &depth, &state).map_err(|e| anyhow::anyhow!("{e}"))?,
        );
        t.push(t0.elapsed().as_secs_f64());
    }
    Ok(median(t))
}

fn ort_latency(root: &Path, onnx: &[u8], iters: usize) -> Result<(f64, String)> {
    let py = peer::python(root, &["onnxruntime", "numpy"])?;
    let file = std::env::temp_dir().join(format!("gallop-bench-{}.onnx", std::process::id()));
    std::fs::write(&file, onnx)?;
    let out = Command::new(py)
        .arg(root.join("bench/ort_peer.py"))
        .arg(serde_json::json!({"onnx": file, "iters": iters}).to_string())
        .output()
        .context("run the onnxruntime peer")?;
    std::fs::remove_file(&file).ok();
    if !out.status.success() {
        bail!("onnxruntime peer failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("peer output")?;
    Ok((
        v["median_s"].as_f64().unwrap_or(f64::NAN),
        v["onnxruntime"].as_str().unwrap_or("?").to_string(),
    ))
}

/// Where tract's time goes: mean milliseconds per call by op kind, then the slowest nodes
/// (timed one op at a time, so the sum runs a little above the plain call's latency).
fn print_profile(onnx: &[u8], iters: usize) -> Result<()> {
    let (p, (obs, depth, state)) = policy_and_inputs(onnx)?;
    let nodes = p.profile(&obs, &depth, &state, iters).map_err(|e| anyhow::anyhow!("{e}"))?;
    let total: f64 = nodes.iter().map(|n| n.2).sum();
    let mut kinds = std::collections::BTreeMap::<&str, f64>::new();
    for (op, _, t) in &nodes {
        *kinds.entry(op).or_default() += t;
    }
    let mut kinds: Vec<_> = kinds.into_iter().collect();
    kinds.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("    by op kind ({:.3} ms in all):", total * 1e3);
    for (op, t) in kinds.iter().take(10) {
        println!("      {op:<30} {:>8.3} ms {:>5.1}%", t * 1e3, 100.0 * t / total);
    }
    println!("    slowest nodes:");
    for (op, name, t) in nodes.iter().take(10) {
        println!("      {:<30} {:>8.3} ms  {name}", op, t * 1e3);
    }
    Ok(())
}

/// Median seconds of the agent's policy ticks (state in -> joint command out).
fn loop_latency(onnx: &[u8], ticks: usize) -> Result<f64> {
    let p = Policy::load(onnx, 1).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut c =
        Controller::new(AgentConfig { standup_s: 0.01, settle_s: 0.0, ..Default::default() }, p);
    let s =
        RobotState { q: std::array::from_fn(|j| [0.0, -0.65, 1.3][j % 3]), ..Default::default() };
    let mut t = 0.0;
    while c.phase != Phase::Policy {
        c.tick(t, Some((&s, 1.0)));
        t += 0.002;
    }
    let mut lat = Vec::with_capacity(ticks);
    for _ in 0..ticks {
        t += 0.02; // every tick is a policy step
        let t0 = Instant::now();
        let msgs = c.tick(t, Some((&s, 1.0)));
        let bytes: usize = msgs.iter().map(|m| gallop_deploy::protocol::encode(m).len()).sum();
        std::hint::black_box(bytes);
        lat.push(t0.elapsed().as_secs_f64());
    }
    Ok(median(lat))
}

/// `gallop bench inference` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct InferenceArgs {
    /// Calls per measurement.
    #[arg(long, default_value_t = 500)]
    pub iters: usize,
    /// Skip the onnxruntime peer.
    #[arg(long)]
    pub no_peer: bool,
    /// Also print where tract's time goes per op kind.
    #[arg(long)]
    pub profile: bool,
}

/// Runs the inference benchmark.
pub fn inference(args: &InferenceArgs) -> Result<()> {
    let InferenceArgs { iters, no_peer, profile } = *args;
    let peer = !no_peer;
    let root = &peer::root();
    let mlp = {
        let ppo = Ppo::new(LearnerConfig::default(), default_device());
        export_onnx(&ppo.model, Some(&ppo.obs_norm), &test_manifest(vec![0]))
    };
    let psnet = {
        let cfg = PsNetConfig::default();
        let mut m = test_manifest(vec![cfg.gru as u32]);
        m.depth_input_name = gallop_learner::export_psnet::DEPTH.into();
        m.depth_shape = cfg.depth.iter().map(|&d| d as u32).collect();
        export_psnet_onnx(&PsNet::new(&cfg, &default_device()), &m)
    };
    println!("gallop bench inference: batch 1, one core, median of {iters} calls");
    println!("{:<36} {:>12} {:>14} {:>8}", "snapshot", "tract", "onnxruntime", "ratio");
    for (name, onnx) in
        [("MLP 512-256-128 (flat)", &mlp), ("PS-Net full preset (48x64 depth)", &psnet)]
    {
        let ours = tract_latency(onnx, iters)?;
        let (theirs, ver) =
            if peer { ort_latency(root, onnx, iters)? } else { (f64::NAN, "-".into()) };
        println!(
            "{name:<36} {:>9.3} ms {:>11.3} ms {:>7.2}x   (onnxruntime {ver}; goals <= 1 ms, <= 1.5x)",
            ours * 1e3,
            theirs * 1e3,
            ours / theirs
        );
        if profile {
            print_profile(onnx, iters)?;
        }
    }
    let l = loop_latency(&mlp, iters)?;
    println!("agent state-to-command latency per policy step (MLP): {:.3} ms median", l * 1e3);
    Ok(())
}
