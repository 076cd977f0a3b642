//! `gallop bench learner`: PS-Net training steps (forward, backward, global clip, Adam) per
//! second on the full preset, side by side in one run with PyTorch running the identical
//! network, loss and batch (`bench/torch_peer.py`, PyPI torch on CPU, in the bench venv).
//!
//! The batch is `envs` sequences of `steps` policy steps (the storage's layout), depth frames
//! refreshed every 5 steps (10 Hz under a 50 Hz policy). The loss is the sum of MOVE's
//! auxiliary terms plus an MSE of the action means and the value against fixed targets (the
//! PPO terms cost the same and need behaviour data). Printed: the median step time of each
//! side, their ratio, Gallop with and without the frame pool (the depth and cube CNNs once
//! per unique frame vs once per transition), and the full PPO update it implies (98,304
//! transitions x 5 epochs).
//!
//! `--device vulkan` (a `--features gpu` build) runs Gallop's side on the GPU and the peer on
//! CUDA on the same card; `--envs 1024 --steps 24` is the paper's minibatch (98,304
//! transitions in 4 minibatches), whose update time the last line prints.
//!
//! `--network mlp` times the MLP actor-critic of the flat preset instead (what bounds the
//! single-node loop's throughput on this machine): minibatch steps of the same forward, MSE
//! loss, backward, clip and Adam on both sides, reported per PPO update of `flat.toml`
//! (its `chunks_per_update` chunks of `num_envs` x `chunk_steps`, its epochs x minibatches).
use anyhow::{Context, Result, bail};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};
use gallop_learner::config::{LearnerConfig, LearnerDevice};
use gallop_learner::model::ActorCritic;
use gallop_learner::optim::Adam;
use gallop_learner::psnet::{AuxTargets, LossWeights, Privileged, PsNet, PsNetConfig};
use gallop_proto::obs_spec::{FRAME_DIM, NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use std::path::Path;
use std::process::Command;
use std::time::Instant;

use super::peer::{self, median};

/// Deterministic pseudo-random values in [-1, 1).
fn rand(seed: u64, n: usize) -> Vec<f32> {
    gallop_learner::rng::SplitMix64::new(seed).uniform_vec(n)
}

/// Median seconds of a training step and of its phases.
#[derive(Debug, Clone, Copy)]
struct Phases {
    total: f64,
    /// Forward through every net and the loss.
    forward: f64,
    /// `backward()` and gathering the gradients.
    backward: f64,
    /// Global clip and Adam.
    optim: f64,
}

impl Phases {
    fn median_of(runs: &[[f64; 3]]) -> Self {
        let col = |i: usize| median(runs.iter().map(|r| r[i]).collect());
        Self {
            total: median(runs.iter().map(|r| r.iter().sum()).collect()),
            forward: col(0),
            backward: col(1),
            optim: col(2),
        }
    }

    fn line(&self) -> String {
        let pct = |x: f64| 100.0 * x / (self.forward + self.backward + self.optim);
        format!(
            "forward {:.3} s ({:.0}%), backward {:.3} s ({:.0}%), clip + Adam {:.3} s ({:.0}%)",
            self.forward,
            pct(self.forward),
            self.backward,
            pct(self.backward),
            self.optim,
            pct(self.optim)
        )
    }
}

/// Median seconds per training step over `repeats` (after one warm-up), with the depth CNN
/// run once per unique frame (`pooled`) or once per transition.
fn gallop_step(
    d: &Device,
    cfg: &PsNetConfig,
    t: usize,
    b: usize,
    repeats: usize,
    pooled: bool,
) -> Phases {
    let mut net = PsNet::new(cfg, d);
    let mut adam = Adam::default();
    let n = t * b;
    let [h, w] = cfg.depth;
    let s = cfg.cube;
    let frames_per_env = t.div_ceil(5);
    let (frames, index): (usize, Vec<i64>) = if pooled {
        (b * frames_per_env, (0..n).map(|i| ((i / b / 5) * b + i % b) as i64).collect())
    } else {
        (n, (0..n as i64).collect())
    };
    let t2 =
        |v: Vec<f32>, r: usize, c: usize| Tensor::<2>::from_data(TensorData::new(v, [r, c]), d);
    let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), d);
    let weights = LossWeights::default();
    let mut times = Vec::new();
    for k in 0..=repeats {
        let pool = Tensor::<3>::from_data(
            TensorData::new(
                rand(1, frames * h * w).iter().map(|x| 1.0 + x).collect::<Vec<_>>(),
                [frames, h, w],
            ),
            d,
        );
        let idx = Tensor::<1, Int>::from_data(TensorData::new(index.clone(), [n]), d);
        let hist = t2(rand(2, n * POLICY_OBS_DIM), n, POLICY_OBS_DIM);
        let prv = t2(rand(3, n * PRIVILEGED_OBS_DIM), n, PRIVILEGED_OBS_DIM);
        // Cube maps refresh with the camera: the same pool layout as the depth frames.
        let cube = Tensor::<4>::from_data(
            TensorData::new(
                rand(4, frames * 5 * s * s).iter().map(|x| 1.0 + x).collect::<Vec<_>>(),
                [frames, 5, s, s],
            ),
            d,
        );
        let foot = t2(rand(5, n * cfg.foot), n, cfg.foot);
        let targets = AuxTargets {
            next_frame: t2(rand(6, n * FRAME_DIM), n, FRAME_DIM),
            next_mask: t1(vec![1.0; n]),
            velocity: t2(rand(7, n * 3), n, 3),
            front: cube.clone().narrow(1, 0, 1).reshape([frames, s * s]).select(0, idx.clone()),
        };
        let act_target = t2(rand(8, n * NUM_JOINTS), n, NUM_JOINTS);
        let ret = t1(rand(9, n));
        d.sync().ok();
        let t0 = Instant::now();
        let tokens = net.encode_depth_pool(pool, idx.clone());
        let (lat, _) =
            net.encode(hist.clone(), tokens, Tensor::zeros([b, cfg.gru], d), t1(vec![1.0; n]), t);
        let mu = net.act(hist, &lat);
        let p = Privileged { s: prv, cube_pool: cube, cube_index: idx.clone(), foot };
        let v = net.critic.forward(&p);
        let aux = net.aux_losses(&lat, &targets, &p, &weights);
        let loss = (mu - act_target).powi_scalar(2).mean()
            + (v - ret).powi_scalar(2).mean()
            + aux.total(&weights);
        // A GPU queues its work: each phase ends when the device has done it.
        d.sync().ok();
        let t1 = Instant::now();
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        d.sync().ok();
        let t2 = Instant::now();
        net = adam.step(net, grads, 1e-4, 1.0).0;
        d.sync().ok();
        if k > 0 {
            times.push([
                (t1 - t0).as_secs_f64(),
                (t2 - t1).as_secs_f64(),
                t2.elapsed().as_secs_f64(),
            ]);
        }
    }
    Phases::median_of(&times)
}

/// Median seconds per MLP actor-critic minibatch step (forward both nets, MSE of the means
/// and values against fixed targets, backward, global clip, Adam) at minibatch `b`.
fn gallop_mlp_step(d: &Device, cfg: &LearnerConfig, b: usize, repeats: usize) -> f64 {
    let mut net = ActorCritic::new(POLICY_OBS_DIM, PRIVILEGED_OBS_DIM, NUM_JOINTS, cfg, d);
    let mut adam = Adam::default();
    let t2 =
        |v: Vec<f32>, r: usize, c: usize| Tensor::<2>::from_data(TensorData::new(v, [r, c]), d);
    let mut times = Vec::new();
    for k in 0..=repeats {
        let obs = t2(rand(2 + k as u64, b * POLICY_OBS_DIM), b, POLICY_OBS_DIM);
        let prv = t2(rand(3, b * PRIVILEGED_OBS_DIM), b, PRIVILEGED_OBS_DIM);
        let act_target = t2(rand(8, b * NUM_JOINTS), b, NUM_JOINTS);
        let ret = Tensor::<1>::from_data(TensorData::new(rand(9, b), [b]), d);
        let t0 = Instant::now();
        let loss = (net.act(obs) - act_target).powi_scalar(2).mean()
            + (net.value(prv) - ret).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = adam.step(net, grads, 1e-4, 1.0).0;
        if k > 0 {
            times.push(t0.elapsed().as_secs_f64());
        }
    }
    median(times)
}

/// Median seconds of a whole `Ppo::update` (normalising, the pre-update pass, GAE, every
/// epoch's minibatch steps, the normaliser update) on a synthetic batch of `t` x `n`: what
/// the single-node loop's `learn_s` takes when nothing else runs.
fn gallop_ppo_update(d: &Device, cfg: &LearnerConfig, t: usize, n: usize, repeats: usize) -> f64 {
    let mut ppo = gallop_learner::ppo::Ppo::new(cfg.clone(), d.clone());
    let len = t * n;
    let batch = gallop_learner::storage::Batch {
        t,
        n,
        obs: rand(11, len * POLICY_OBS_DIM),
        privileged: rand(12, len * PRIVILEGED_OBS_DIM),
        actions: rand(13, len * NUM_JOINTS),
        log_probs: rand(14, len).iter().map(|x| x - 8.0).collect(),
        rewards: rand(15, len).iter().map(|x| 0.01 * x).collect(),
        dones: (0..len).map(|i| f32::from(i % 997 == 0)).collect(),
        timeouts: vec![0.0; len],
        last_privileged: rand(16, n * PRIVILEGED_OBS_DIM),
        last_obs: rand(17, n * POLICY_OBS_DIM),
        state0: Vec::new(),
        state_dim: 0,
        stats: Default::default(),
        sensors: None,
        scan_dim: 0,
        scan: Vec::new(),
        last_scan: Vec::new(),
    };
    let times: Vec<f64> = (0..=repeats)
        .map(|_| {
            let t0 = Instant::now();
            ppo.update(&batch).expect("the bench's batch fits its learner");
            t0.elapsed().as_secs_f64()
        })
        .skip(1)
        .collect();
    median(times)
}

/// Runs `bench/torch_peer.py` with `args` (plus the thread count); its median step time and
/// torch version.
fn torch_step(root: &Path, args: serde_json::Value) -> Result<(f64, String)> {
    torch_run(root, args).map(|(v, ver)| (v["step_s"].as_f64().unwrap_or(f64::NAN), ver))
}

/// Runs the peer and returns its whole JSON answer and the torch version, with the peers'
/// Python (`peer::python`: the bench venv, or `GALLOP_BENCH_PYTHON`, e.g. one with CUDA's
/// torch).
fn torch_run(root: &Path, args: serde_json::Value) -> Result<(serde_json::Value, String)> {
    let py = peer::python(root, &["torch"])?;
    torch_exec(root, &py, args)
}

fn torch_exec(
    root: &Path,
    py: &Path,
    mut args: serde_json::Value,
) -> Result<(serde_json::Value, String)> {
    args["threads"] = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).into();
    let out = Command::new(py)
        .arg(root.join("bench/torch_peer.py"))
        .arg(args.to_string())
        .output()
        .context("run the PyTorch peer")?;
    if !out.status.success() {
        bail!("PyTorch peer failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("peer output")?;
    let ver = v["torch"].as_str().unwrap_or("?").to_string();
    Ok((v, ver))
}

/// The network `gallop bench learner` times.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Network {
    /// PS-Net on the full MOVE preset.
    Psnet,
    /// The flat preset's MLP actor-critic, per PPO update.
    Mlp,
}

/// `gallop bench learner` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct LearnerArgs {
    /// What to time: psnet (the full MOVE preset) or mlp (flat.toml's actor-critic, per
    /// PPO update).
    #[arg(long, value_enum, default_value = "psnet")]
    pub network: Network,
    /// Env sequences per step.
    #[arg(long, default_value_t = 64)]
    pub envs: usize,
    /// Steps per sequence.
    #[arg(long, default_value_t = 24)]
    pub steps: usize,
    /// PS-Net: alternating rounds of 3 steps a side (the medians and the median of the
    /// rounds' ratios are printed). MLP: measurements per side.
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// The learner device, as `learner.device`: "cpu", or "vulkan" in a `--features gpu`
    /// build (the PyTorch peer then runs on CUDA).
    #[arg(long, default_value = "cpu")]
    pub device: LearnerDevice,
    /// Skip the PyTorch peer.
    #[arg(long)]
    pub no_peer: bool,
}

/// Gallop's side, as the bench prints it, and the device the PyTorch peer runs on.
struct Side {
    device: Device,
    label: String,
    peer_device: &'static str,
}

/// Runs the learner benchmark (`network` "psnet" or "mlp") on `device` (as `learner.device`)
/// and prints both sides and their ratio.
pub fn learner(args: &LearnerArgs) -> Result<()> {
    let LearnerArgs { network, envs, steps, repeats, no_peer, .. } = *args;
    let (device, peer) = (args.device, !no_peer);
    let side = Side {
        device: gallop_learner::device::open(device)
            .map_err(|e| anyhow::anyhow!("bench learner --device: {e}"))?,
        label: if device == LearnerDevice::Cpu {
            "gallop (burn flex)".into()
        } else {
            format!("gallop (burn {device})")
        },
        peer_device: if device == LearnerDevice::Cpu { "cpu" } else { "cuda" },
    };
    match network {
        Network::Psnet => psnet(&side, envs, steps, repeats, peer),
        Network::Mlp => mlp(&side, repeats, peer),
    }
}

/// The MLP actor-critic of `configs/train/flat.toml`, per PPO update of that preset.
fn mlp(side: &Side, repeats: usize, peer: bool) -> Result<()> {
    let root = &peer::root();
    let flat = crate::config::GallopConfig::load(Some(&root.join("configs/train/flat.toml")))?;
    let cfg = flat.learner;
    let batch = cfg.chunks_per_update * flat.actor.chunk_steps * flat.env.num_envs;
    let b = batch / cfg.num_mini_batches;
    let steps = cfg.num_learning_epochs * cfg.num_mini_batches;
    println!(
        "gallop bench learner --network mlp: actor {:?} / critic {:?} ELU, minibatch {b} ({batch} transitions / {} minibatches), {steps} steps per update, median of {repeats}",
        cfg.actor_hidden, cfg.critic_hidden, cfg.num_mini_batches
    );
    let g = gallop_mlp_step(&side.device, &cfg, b, repeats);
    println!(
        "{:<34} {:>9.4} s/step {:>8.3} s/update {:>10.0} samples/s",
        side.label,
        g,
        g * steps as f64,
        b as f64 / g
    );
    if peer {
        let args = serde_json::json!({"network": "mlp", "obs": POLICY_OBS_DIM, "priv": PRIVILEGED_OBS_DIM, "actor": cfg.actor_hidden, "critic": cfg.critic_hidden, "b": b, "repeats": repeats, "device": side.peer_device});
        let (torch, ver) = torch_step(root, args)?;
        println!(
            "{:<34} {:>9.4} s/step {:>8.3} s/update {:>10.0} samples/s   (torch {ver})",
            "pytorch, same nets and batch",
            torch,
            torch * steps as f64,
            b as f64 / torch
        );
        println!("ratio gallop / pytorch (samples/s): {:.2}x", torch / g);
    }
    let update = gallop_ppo_update(
        &side.device,
        &cfg,
        flat.actor.chunk_steps,
        batch / flat.actor.chunk_steps,
        repeats.min(10),
    );
    println!(
        "a whole gallop PPO update of {batch} transitions (pre-update pass, GAE, {steps} steps, normaliser), alone: {update:.3} s (the loop's learn_s against this)"
    );
    Ok(())
}

/// PS-Net's full preset.
fn psnet(side: &Side, envs: usize, steps: usize, repeats: usize, peer: bool) -> Result<()> {
    let root = &peer::root();
    let cfg = PsNetConfig::default();
    let n = envs * steps;
    let params = {
        use burn::module::Module;
        PsNet::new(&cfg, &side.device).num_params()
    };
    // This machine's speed drifts over minutes, so the two sides alternate: each round times
    // 3 Gallop steps and then 3 PyTorch steps (each after a warm-up), and the ratio is the
    // median of the rounds' ratios.
    let rounds = repeats.max(1);
    println!(
        "gallop bench learner: PS-Net full preset ({params} parameters), {envs} sequences x {steps} steps = {n} transitions per step, {rounds} alternating rounds of 3 steps a side"
    );
    let mut ours = Vec::new();
    let mut theirs: Vec<(f64, Option<Phases>)> = Vec::new();
    let mut ver = String::new();
    for _ in 0..rounds {
        ours.push(gallop_step(&side.device, &cfg, steps, envs, 3, true));
        if peer {
            let (v, version) = torch_run(
                root,
                serde_json::json!({"network": "psnet", "cfg": cfg, "t": steps, "b": envs, "repeats": 3, "device": side.peer_device}),
            )?;
            let torch = v["step_s"].as_f64().unwrap_or(f64::NAN);
            let phases = v["phases"].as_array().filter(|p| p.len() == 3).map(|p| {
                let f = |i: usize| p[i].as_f64().unwrap_or(f64::NAN);
                Phases { total: torch, forward: f(0), backward: f(1), optim: f(2) }
            });
            theirs.push((torch, phases));
            ver = version;
        }
    }
    let phases = Phases::median_of(
        &ours.iter().map(|p| [p.forward, p.backward, p.optim]).collect::<Vec<_>>(),
    );
    let pooled = median(ours.iter().map(|p| p.total).collect());
    let unpooled = gallop_step(&side.device, &cfg, steps, envs, 3, false).total;
    println!(
        "{:<34} {:>9.3} s/step {:>10.0} samples/s",
        format!("{}, frame pool", side.label),
        pooled,
        n as f64 / pooled
    );
    println!(
        "{:<34} {:>9.3} s/step {:>10.0} samples/s   pool gain {:.2}x",
        "gallop, one CNN pass per transition",
        unpooled,
        n as f64 / unpooled,
        unpooled / pooled
    );
    if peer {
        let torch = median(theirs.iter().map(|t| t.0).collect());
        let ratio = median(ours.iter().zip(&theirs).map(|(g, t)| t.0 / g.total).collect());
        println!(
            "{:<34} {:>9.3} s/step {:>10.0} samples/s   (torch {ver})",
            "pytorch, same net and batch",
            torch,
            n as f64 / torch
        );
        println!(
            "ratio gallop / pytorch (samples/s): {ratio:.2}x, median of {rounds} rounds (goal >= 1.0x)"
        );
        println!("where the time goes, gallop:  {}", phases.line());
        let tp: Vec<[f64; 3]> = theirs
            .iter()
            .filter_map(|t| t.1.as_ref().map(|p| [p.forward, p.backward, p.optim]))
            .collect();
        if !tp.is_empty() {
            println!("where the time goes, pytorch: {}", Phases::median_of(&tp).line());
        }
    } else {
        println!("where the time goes, gallop:  {}", phases.line());
    }
    let update = 98_304.0 * 5.0 / (n as f64 / pooled);
    println!(
        "a PPO update of 98,304 transitions x 5 epochs at this rate: {update:.0} s (goal <= 60 s)"
    );
    Ok(())
}
