//! `gallop`: the command line. Parses flags, loads the config, wires each crate's `run`,
//! and passes one ctrl-c future down as the shutdown trigger.
//!
//! - `gallop train`: single-node mode — broker, learner and actors in one process, talking
//!   real gRPC over loopback.
//! - `gallop broker` / `gallop learner` / `gallop actor`: the same pieces as processes.
//! - `gallop deploy`: the deploy agent driving a Lite3 (or the sim-robot) with a snapshot.
//! - `gallop sim-robot`: a simulated Lite3 behind the MotionSDK UDP protocol.
//! - `gallop render-sensors`: one robot's depth image, cube map and the tile's top view as PNG.
//! - `gallop eval`: a snapshot's velocity tracking with its mean actions.
//! - `gallop bench ...`: benchmarks next to their peers.
//! - `gallop health` / `policies` / `stats` / `tag` / `promote`: operator clients (health
//!   checks in containers).
//!
//! The pieces live in the `gallop` library (`src/lib.rs`), so the fuzz targets (`fuzz/`) and
//! the tests can call them; this file is only the CLI.
use gallop::{
    bench, bench_fidelity, bench_inference, bench_learner, certs, config, curves, eval, metrics,
    ops, progress, promote, single_node,
};

use anyhow::{Context, Result};

/// burn allocates and frees large tensors every step; glibc's malloc hands those to the
/// kernel (mmap/munmap) each time, mimalloc keeps them (DESIGN §6 measured ~45% of CPU time
/// in that kernel path).
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;
use clap::{Args, Parser, Subcommand};
use config::GallopConfig;
use gallop_proto::security::Role;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Parser)]
#[command(
    name = "gallop",
    version,
    about = "Distributed actor-learner training of the MOVE policy for the DEEP Robotics Lite3"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train in single-node mode (broker + learner + actors in one process).
    Train(RunArgs),
    /// Run the broker (trajectory ingest, policy registry, fetch API).
    Broker {
        /// Config file(s); each later one merges over the ones before it, key by key (e.g. a
        /// preset, then a `[security]` file).
        #[arg(long)]
        config: Vec<PathBuf>,
        /// Listen address (overrides broker.listen).
        #[arg(long)]
        listen: Option<String>,
        /// Registry folder (overrides broker.registry_dir; default "registry").
        #[arg(long)]
        registry: Option<PathBuf>,
        /// Serve Prometheus metrics (GET /metrics) on this address.
        #[arg(long)]
        metrics_listen: Option<String>,
    },
    /// The learner devices this build has (`learner.device`), one per line with whether it
    /// opens here: `cpu`, and `vulkan` in a `--features gpu` build.
    Devices {
        /// Only list them (no adapter is opened).
        #[arg(long)]
        no_open: bool,
    },
    /// grpc.health.v1 check of a server: exits 0 only when it is SERVING.
    Health {
        /// Server URL, e.g. http://127.0.0.1:50051.
        url: String,
        /// Service to check ("" is the whole server), e.g. gallop.v1.Trajectories.
        #[arg(long, default_value = "")]
        service: String,
        /// Seconds before giving up.
        #[arg(long, default_value_t = 3.0)]
        timeout_s: f64,
        /// Config file(s); each later one merges over the ones before it, key by key (e.g. a
        /// preset, then a `[security]` file).
        #[arg(long)]
        config: Vec<PathBuf>,
    },
    /// The broker's registry: every version and its tags, one JSON object per line.
    Policies {
        /// Broker URL.
        #[arg(long)]
        broker: String,
        /// Fetch every version and check its sha256 (exits 1 if any fails).
        #[arg(long)]
        verify: bool,
        /// Config file(s); each later one merges over the ones before it, key by key (e.g. a
        /// preset, then a `[security]` file).
        #[arg(long)]
        config: Vec<PathBuf>,
    },
    /// The broker's counters as JSON.
    Stats {
        /// Broker URL.
        #[arg(long)]
        broker: String,
        /// Config file(s); each later one merges over the ones before it, key by key (e.g. a
        /// preset, then a `[security]` file).
        #[arg(long)]
        config: Vec<PathBuf>,
    },
    /// Point a registry tag at a version (not `latest`, which follows publishing, nor
    /// `promoted`, which moves only through `gallop promote` and the learner's gate).
    Tag {
        /// Broker URL.
        #[arg(long)]
        broker: String,
        /// The tag.
        #[arg(long)]
        tag: String,
        /// The version it names.
        #[arg(long)]
        version: u64,
        /// Config file(s); each later one merges over the ones before it, key by key (e.g. a
        /// preset, then a `[security]` file).
        #[arg(long)]
        config: Vec<PathBuf>,
    },
    /// Promote a version (the tag deploy agents follow) after evaluating it against the
    /// promoted one on the config's task: it must reach `[promotion] min_score` and beat the
    /// incumbent by `margin`. `--force --reason` skips the evaluation (a rollback).
    Promote {
        /// Broker URL.
        #[arg(long)]
        broker: String,
        /// The candidate version.
        #[arg(long)]
        version: u64,
        /// Kept with the promotion record (required with --force).
        #[arg(long, default_value = "")]
        reason: String,
        /// Promote without an evaluation (an operator's rollback); recorded as forced.
        #[arg(long)]
        force: bool,
        /// Config file(s) with the task and `[promotion]` (and `[security]`); each later one
        /// merges over the ones before it.
        #[arg(long)]
        config: Vec<PathBuf>,
    },
    /// Test credentials for a secure cluster: a CA, the broker's certificate (for the names
    /// given, plus localhost and 127.0.0.1), a client certificate for mutual TLS, and one
    /// random bearer token per role.
    Certs {
        /// Output folder (ca.pem, broker.pem, broker.key, client.pem, client.key,
        /// tokens/<role>.token).
        #[arg(long)]
        out: PathBuf,
        /// Host names the broker's certificate is valid for (besides localhost, 127.0.0.1).
        #[arg(long, default_values_t = ["broker".to_string()])]
        san: Vec<String>,
    },
    /// An ed25519 key pair for signing snapshots: OUT/NAME.key (the learner's secret) and
    /// OUT/NAME.pub (what actors and deploy agents trust).
    Keygen {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// File name stem.
        #[arg(long, default_value = "signing")]
        name: String,
    },
    /// Run the learner against a broker.
    Learner {
        /// Broker URL, e.g. http://127.0.0.1:50051.
        #[arg(long)]
        broker: String,
        #[command(flatten)]
        run: RunArgs,
    },
    /// A snapshot's velocity tracking on the config's task (mean actions by default), or
    /// with --table MOVE's Table I for one or more snapshots.
    Eval {
        /// The snapshot (ONNX), e.g. runs/<run>/snapshots/policy_001500.onnx; with --table,
        /// one column per --policy.
        #[arg(long)]
        policy: Vec<PathBuf>,
        /// Config with the task (default: the embedded flat-ground one).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Robots.
        #[arg(long, default_value_t = 32)]
        envs: usize,
        /// Simulated seconds.
        #[arg(long, default_value_t = 60.0)]
        seconds: f32,
        /// Sample actions from the policy's Gaussian, as the actors do.
        #[arg(long)]
        stochastic: bool,
        /// Seed for resets and commands.
        #[arg(long, default_value_t = 12345)]
        seed: u64,
        /// Record robot 0 (pose, joints, sensors, rewards, terrain) as MCAP for Foxglove.
        #[arg(long)]
        record: Option<PathBuf>,
        #[command(flatten)]
        table: TableArgs,
    },
    /// A run's curriculum levels and tracked success over its iterations, as a PNG.
    PlotRun {
        /// The run folder (its metrics.jsonl and config.toml).
        run: PathBuf,
        /// The PNG (default: RUN/curves.png).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// A policy exported elsewhere (an ONNX with one input of its last k proprioceptive
    /// frames in Gallop's layout and one action output, e.g. the official Lite3 policy) as a
    /// Gallop snapshot with the config's robot contract, for `eval` and `bench fidelity`.
    ImportPolicy {
        /// The ONNX to import.
        onnx: PathBuf,
        /// The snapshot to write.
        #[arg(long)]
        out: PathBuf,
        /// Config with the robot contract the policy was trained with (default pose, action
        /// scales, PD gains, rates; default: the embedded flat-ground one).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The action std the snapshot declares (the ONNX has none; only sampled
        /// evaluation uses it).
        #[arg(long, default_value_t = 0.1)]
        std: f32,
    },
    /// Benchmarks, each side by side with its peer in one run.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// Write one robot's sensors on one terrain tile as PNG (depth.png, cube_*.png, top.png).
    RenderSensors {
        /// Terrain type: flat, rough, stairs_up, stairs_down, platform, gap, overhang, mixed.
        #[arg(long)]
        terrain: String,
        /// Difficulty (0 easiest, 1 the hardest preset level).
        #[arg(long, default_value_t = 0.5)]
        difficulty: f32,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Config file for the sensor and terrain settings (default: the embedded one).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Drive a Lite3 (or `gallop sim-robot`) with a policy snapshot over the MotionSDK.
    Deploy {
        /// A snapshot file (ONNX) to run (instead of --broker).
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Follow a tag on this broker (policy-fetch API), e.g. http://10.0.0.2:50051.
        #[arg(long)]
        broker: Option<String>,
        /// The tag to follow.
        #[arg(long, default_value = "promoted")]
        tag: String,
        /// Expected sha256 of the snapshot (refused if it differs).
        #[arg(long)]
        sha256: Option<String>,
        /// The robot's command address.
        #[arg(long, default_value = "192.168.1.120:43893")]
        robot: String,
        /// Where the robot sends its state.
        #[arg(long, default_value = "0.0.0.0:43897")]
        state_listen: String,
        /// Velocity command v_x, v_y, yaw rate.
        #[arg(long, value_delimiter = ',', default_value = "0,0,0")]
        command: Vec<f32>,
        /// Also take velocity commands as UDP datagrams (3 x f32 LE) on this address.
        #[arg(long)]
        command_listen: Option<String>,
        /// Vision policies: depth frames from `gallop sim-robot --depth-to` on this address.
        #[arg(long)]
        depth_listen: Option<String>,
        /// Vision policies: a recorded depth file ([F, H, W] f32 LE) replayed at 10 Hz.
        #[arg(long)]
        depth_file: Option<PathBuf>,
        /// Robot state older than this latches damping (ms). 50 is the rule for the real
        /// robot; a simulated robot sharing its cores with training may need more.
        #[arg(long, default_value_t = 50.0)]
        max_state_age_ms: f32,
        /// Record what the agent saw and sent (joints, IMU attitude, depth, phases) as MCAP.
        #[arg(long)]
        record: Option<PathBuf>,
        /// Config file(s); each later one merges over the ones before it, key by key (e.g. a
        /// preset, then a `[security]` file).
        #[arg(long)]
        config: Vec<PathBuf>,
    },
    /// One simulated Lite3 speaking the robot side of the MotionSDK UDP protocol.
    SimRobot {
        /// Command port to listen on.
        #[arg(long, default_value = "127.0.0.1:43893")]
        listen: String,
        /// Where the 0x0906 state packets go.
        #[arg(long, default_value = "127.0.0.1:43897")]
        state_to: String,
        /// State packets per second.
        #[arg(long, default_value_t = 1000.0)]
        rate: f32,
        /// Put the robot on a terrain tile of this type (default: flat ground).
        #[arg(long)]
        terrain: Option<String>,
        /// Difficulty of that tile.
        #[arg(long, default_value_t = 0.5)]
        difficulty: f32,
        /// Stream the front depth camera's frames to this address.
        #[arg(long)]
        depth_to: Option<String>,
        /// Depth frame size H,W.
        #[arg(long, value_delimiter = ',', default_value = "48,64")]
        depth_resolution: Vec<usize>,
        /// Record the simulated robot (true pose, joints, commands, depth, modes) as MCAP.
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Run one actor against a broker.
    Actor {
        /// Broker URL.
        #[arg(long)]
        broker: String,
        /// Config file(s); each later one merges over the ones before it, key by key (e.g. a
        /// preset, then a `[security]` file).
        #[arg(long)]
        config: Vec<PathBuf>,
        /// Seed of this actor (default: a fresh one per start, so replicas differ).
        #[arg(long)]
        seed: Option<u64>,
        /// Serve Prometheus metrics (GET /metrics) on this address.
        #[arg(long)]
        metrics_listen: Option<String>,
        /// Record an episode every `actor.record_every` policy versions into this folder.
        #[arg(long)]
        record_dir: Option<PathBuf>,
    },
}

/// `gallop eval --table` flags.
#[derive(Args)]
struct TableArgs {
    /// MOVE's Table I: success rate per skill and command for each --policy.
    #[arg(long)]
    table: bool,
    /// Table: robots per row, spread evenly over `table.levels` difficulty levels.
    #[arg(long, default_value_t = 1000)]
    robots: usize,
    /// Table: a TOML file of reference success rates (`[[row]] skill, direction, success`)
    /// shown as its own column.
    #[arg(long)]
    paper: Option<PathBuf>,
    /// Table: also write it as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Table: also write it as CSV here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Table: a bar chart of the success rates (PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Table: run only shard K of N (K/N) and write the shard file to --out.
    #[arg(long)]
    shard: Option<String>,
    /// Table: where --shard writes its shard file.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Table: combine these shard files (instead of running).
    #[arg(long, num_args = 1..)]
    merge: Vec<PathBuf>,
    /// Table: run only this skill's rows (the paper's name, e.g. "Crawl"; repeat for
    /// several). Overrides `table.skills`.
    #[arg(long)]
    skill: Vec<String>,
}

impl From<TableArgs> for eval::TableOptions {
    fn from(t: TableArgs) -> Self {
        Self {
            robots: t.robots,
            paper: t.paper,
            json: t.json,
            csv: t.csv,
            plot: t.plot,
            shard: t.shard,
            out: t.out,
            merge: t.merge,
            skills: t.skill,
        }
    }
}

/// The flags of a training run (single node or learner process).
#[derive(Args)]
struct RunArgs {
    /// Config file (TOML); the embedded configs/train/flat.toml when absent. Given more
    /// than once, each later file merges over the ones before it, key by key (e.g. a
    /// preset, then a `[security]` file).
    #[arg(long)]
    config: Vec<PathBuf>,
    /// Run folder (snapshots/, checkpoints/, metrics.jsonl). Default runs/<timestamp>.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Total learner iterations (overrides run.iterations).
    #[arg(long)]
    iterations: Option<u64>,
    /// Resume the run in this folder (its checkpoints/latest.bin and config.toml).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Resume from --run-dir when it holds a checkpoint, else start there (a restarted
    /// container picks up its run from its volume).
    #[arg(long, requires = "run_dir", conflicts_with = "resume")]
    auto_resume: bool,
    /// Serve Prometheus metrics (GET /metrics) on this address, e.g. 0.0.0.0:9100.
    #[arg(long)]
    metrics_listen: Option<String>,
}

impl RunArgs {
    fn resolve(&mut self) -> Result<(GallopConfig, PathBuf, Option<PathBuf>)> {
        if self.auto_resume
            && let Some(dir) = &self.run_dir
            && dir.join("checkpoints/latest.bin").exists()
        {
            eprintln!("gallop: resuming the run in {}", dir.display());
            self.resume = Some(dir.clone());
        }
        single_node::resolve(
            &self.config,
            self.run_dir.clone(),
            self.iterations,
            self.resume.clone(),
        )
    }
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Lite3 env-steps/s per core, flat and box-stairs, next to MuJoCo.
    Sim {
        /// Robots per world.
        #[arg(long, default_value_t = 16)]
        robots: usize,
        /// Policy steps per measurement.
        #[arg(long, default_value_t = 500)]
        steps: usize,
        /// Measurements per side (the median is printed).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Skip the MuJoCo peer.
        #[arg(long)]
        no_peer: bool,
        /// Only the flat and box-stairs physics rows (skip the sensing section).
        #[arg(long)]
        physics_only: bool,
        /// The depth camera's resolution in the sensing section, HxW (the MOVE preset's by
        /// default; the test preset's is 24x32).
        #[arg(long, default_value = "48x64", value_parser = parse_resolution)]
        depth: [usize; 2],
        /// Config whose `[sim]` both sides of the flat and box-stairs rows use (the keys'
        /// defaults without it).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Gallop's physics next to MuJoCo's on the same URDF: scripted trajectories (stand, drop,
    /// push, slide, trot), the speed of each fidelity option, and with --policy a snapshot
    /// walking in both.
    Fidelity {
        /// Config whose [sim] and [env] (PD gains, rates, default pose, commands) both sides use.
        #[arg(long)]
        config: Option<PathBuf>,
        /// A snapshot to run on flat ground in Gallop and in MuJoCo.
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Robots for the policy runs.
        #[arg(long, default_value_t = 16)]
        envs: usize,
        /// Simulated seconds of the policy runs.
        #[arg(long, default_value_t = 20.0)]
        seconds: f32,
        /// Speed measurements per side (the median is printed).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// Skip the speed section.
        #[arg(long)]
        no_speed: bool,
        /// Also print this scenario over time (stand, drop, push, slide, trot).
        #[arg(long)]
        trace: Option<String>,
    },
    /// Deploy-path latency at batch 1 (tract next to onnxruntime) and the agent loop's.
    Inference {
        /// Calls per measurement.
        #[arg(long, default_value_t = 500)]
        iters: usize,
        /// Skip the onnxruntime peer.
        #[arg(long)]
        no_peer: bool,
        /// Also print where tract's time goes per op kind.
        #[arg(long)]
        profile: bool,
    },
    /// PS-Net training steps/s on the full preset (or the flat preset's MLP), next to PyTorch.
    Learner {
        /// "psnet" (the full MOVE preset) or "mlp" (flat.toml's actor-critic, per PPO update).
        #[arg(long, default_value = "psnet")]
        network: String,
        /// Env sequences per step.
        #[arg(long, default_value_t = 64)]
        envs: usize,
        /// Steps per sequence.
        #[arg(long, default_value_t = 24)]
        steps: usize,
        /// PS-Net: alternating rounds of 3 steps a side (the medians and the median of the
        /// rounds' ratios are printed). MLP: measurements per side.
        #[arg(long, default_value_t = 3)]
        repeats: usize,
        /// The learner device, as `learner.device`: "cpu", or "vulkan" in a `--features gpu`
        /// build (the PyTorch peer then runs on CUDA).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Skip the PyTorch peer.
        #[arg(long)]
        no_peer: bool,
    },
}

/// How an operator command dials: the config's admin token and TLS files.
/// `HxW`, e.g. `48x64`.
fn parse_resolution(s: &str) -> Result<[usize; 2], String> {
    let err = || format!("{s:?}: expected HxW, e.g. 48x64");
    let (h, w) = s.split_once('x').ok_or_else(err)?;
    match (h.parse::<usize>(), w.parse::<usize>()) {
        (Ok(h), Ok(w)) if h > 0 && w > 0 => Ok([h, w]),
        _ => Err(err()),
    }
}

fn admin(config: Vec<PathBuf>, url: &str) -> Result<gallop_proto::client::Broker> {
    Ok(GallopConfig::load_layers(&config)?.security.broker(url, Role::Admin)?)
}

fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("GALLOP_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,gallop::promote=info"));
    // Colour codes only on a terminal: container logs and files get plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    // A log that cannot be written (its pipe closed) is dropped; by default tracing reports
    // that with eprint!, which panics on the same closed stderr.
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(|| progress::LogWriter)
        .with_ansi(ansi)
        .log_internal_errors(false)
        .init();
}

/// Resolves on ctrl-c (SIGINT) or SIGTERM (`docker stop`, Kubernetes): every command's
/// graceful stop (the learner checkpoints, actors drop their chunk in progress, the broker
/// ends its streams, the deploy agent damps and gives control back).
async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(e) => {
                tracing::warn!("no SIGTERM handler ({e}); stopping on ctrl-c only");
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    let _ = tokio::signal::ctrl_c().await;
}

/// A flag set by [`shutdown_signal`], for the commands whose loops run on plain threads.
fn stop_flag(rt: &tokio::runtime::Runtime) -> Arc<std::sync::atomic::AtomicBool> {
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s2 = stop.clone();
    rt.spawn(async move {
        shutdown_signal().await;
        s2.store(true, std::sync::atomic::Ordering::Relaxed);
    });
    stop
}

/// mimalloc's option index for `purge_delay` (mimalloc.h v2: `mi_option_purge_delay`).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// `.cargo/config.toml` builds for x86-64-v3: say so instead of dying on an illegal instruction.
/// (Reads CPUID itself: `is_x86_feature_detected!` folds to `true` once the build enables AVX2.)
fn check_cpu() -> Result<()> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{__cpuid, __cpuid_count};
        let (fma, avx2) =
            (__cpuid(1).ecx & (1 << 12) != 0, __cpuid_count(7, 0).ebx & (1 << 5) != 0);
        if !(fma && avx2) {
            anyhow::bail!(
                "this gallop build needs a CPU with AVX2 and FMA (x86-64-v3, set in .cargo/config.toml); rebuild with RUSTFLAGS=\"-C target-cpu=native\" for this machine"
            );
        }
    }
    Ok(())
}

/// A seed no other actor start is likely to share (clock and process id, through
/// SplitMix64 so nearby clock values land far apart): replicas started from one compose or
/// Kubernetes spec must not simulate the same episodes.
fn fresh_seed() -> u64 {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    gallop_learner::rng::SplitMix64::new(
        (t.as_nanos() as u64) ^ ((std::process::id() as u64) << 32),
    )
    .next_u64()
        % 1_000_000
}

fn main() -> Result<()> {
    check_cpu()?;
    let cli = Cli::parse();
    // The processes that train keep freed memory committed instead of returning it to the
    // OS after 10 ms: burn frees and reallocates large tensors every step, and re-faulting
    // those pages (the kernel zeroing them) was 27% of a PS-Net training step; -1 cut the
    // step by ~18%. The others (broker, actors, deploy) return it at once: a broker under 64
    // streams held 140 MB with mimalloc's default delay, 103 MB with none, for a 16 MB queue
    // (`tests/load.rs`), at the same ingest rate.
    let purge_delay = if matches!(cli.cmd, Cmd::Train(_) | Cmd::Learner { .. } | Cmd::Bench { .. })
    {
        -1
    } else {
        0
    };
    // SAFETY: sets a process-wide allocator option before any thread is started.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, purge_delay) };
    init_tracing();
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    match cli.cmd {
        Cmd::Train(mut run) => {
            let (cfg, run_dir, resume_ckpt) = run.resolve()?;
            rt.block_on(single_node::train(
                cfg,
                run_dir,
                resume_ckpt,
                run.metrics_listen,
                shutdown_signal(),
            ))
        }
        Cmd::Broker { config, listen, registry, metrics_listen } => {
            let cfg = GallopConfig::load_layers(&config)?;
            let addr = listen.unwrap_or(cfg.broker.listen.clone());
            let registry = registry.unwrap_or_else(|| {
                PathBuf::from(if cfg.broker.registry_dir.is_empty() {
                    "registry"
                } else {
                    &cfg.broker.registry_dir
                })
            });
            rt.block_on(async move {
                let listener = tokio::net::TcpListener::bind(&addr)
                    .await
                    .with_context(|| format!("bind {addr}"))?;
                eprintln!("gallop broker listening on {}", listener.local_addr()?);
                let (ready_tx, ready) = tokio::sync::oneshot::channel();
                let server = gallop_broker::server::run(
                    listener,
                    cfg.broker,
                    &cfg.security,
                    &registry,
                    |shared| drop(ready_tx.send(shared)),
                    shutdown_signal(),
                );
                // The broker's counters exist once it runs: the endpoint starts when it is ready.
                let with_metrics = async {
                    if let Ok(shared) = ready.await {
                        metrics::start(metrics_listen.as_deref(), || {
                            metrics::Metrics::new(false, Some(shared), Vec::new())
                        })
                        .await?;
                    }
                    std::future::pending::<Result<()>>().await
                };
                tokio::select! {
                    r = server => r?,
                    r = with_metrics => r?,
                }
                Ok(())
            })
        }
        Cmd::Health { url, service, timeout_s, config } => {
            // Health is open: TLS settings only, no token.
            let mut security = GallopConfig::load_layers(&config)?.security;
            security.tokens = Default::default();
            rt.block_on(ops::health(
                &security.broker(&url, Role::Admin)?,
                &service,
                std::time::Duration::from_secs_f64(timeout_s),
            ))
        }
        Cmd::Policies { broker, verify, config } => {
            rt.block_on(ops::policies(&admin(config, &broker)?, verify))
        }
        Cmd::Stats { broker, config } => rt.block_on(ops::stats(&admin(config, &broker)?)),
        Cmd::Tag { broker, tag, version, config } => {
            rt.block_on(ops::tag(&admin(config, &broker)?, &tag, version))
        }
        Cmd::Promote { broker, version, reason, force, config } => {
            let cfg = GallopConfig::load_layers(&config)?;
            let dial = cfg.security.broker(&broker, Role::Admin)?;
            rt.block_on(async {
                if force {
                    anyhow::ensure!(
                        !reason.trim().is_empty(),
                        "--force needs --reason (it is kept with the record)"
                    );
                    let info = promote::force(&dial, version, &reason).await?;
                    println!("{}", serde_json::to_string(&info)?);
                    return Ok(());
                }
                let trust = single_node::trust(&cfg)?;
                let o = promote::gate(
                    &dial,
                    &cfg,
                    &trust,
                    gallop_proto::pb::get_policy_request::Selector::Version(version),
                    &reason,
                    &mut Default::default(),
                )
                .await?;
                println!("{}", serde_json::to_string(&o)?);
                anyhow::ensure!(o.promoted, "version {version} not promoted: {}", o.reason);
                Ok(())
            })
        }
        Cmd::Devices { no_open } => {
            for name in gallop_learner::device::DEVICES {
                if no_open {
                    println!("{name}");
                    continue;
                }
                match gallop_learner::device::open(name) {
                    Ok(_) => println!("{name}\tok"),
                    Err(e) => println!("{name}\t{e}"),
                }
            }
            Ok(())
        }
        Cmd::Certs { out, san } => {
            for f in certs::write(&out, &san)? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Cmd::Keygen { out, name } => {
            for f in certs::keygen(&out, &name)? {
                println!("{}", f.display());
            }
            Ok(())
        }
        Cmd::Learner { broker, mut run } => {
            let (cfg, run_dir, resume_ckpt) = run.resolve()?;
            rt.block_on(single_node::learner(
                broker,
                cfg,
                run_dir,
                resume_ckpt,
                run.metrics_listen,
                shutdown_signal(),
            ))
        }
        Cmd::Bench {
            what: BenchCmd::Sim { robots, steps, repeats, no_peer, physics_only, depth, config },
        } => bench::sim(
            config.as_deref(),
            robots,
            steps,
            repeats,
            !no_peer,
            (!physics_only).then_some(depth),
        ),
        Cmd::Bench {
            what: BenchCmd::Learner { network, envs, steps, repeats, device, no_peer },
        } => bench_learner::learner(&network, &device, envs, steps, repeats, !no_peer),
        Cmd::Bench {
            what: BenchCmd::Fidelity { config, policy, envs, seconds, repeats, no_speed, trace },
        } => bench_fidelity::fidelity(
            config.as_deref(),
            policy.as_deref(),
            envs,
            seconds,
            repeats,
            !no_speed,
            trace.as_deref(),
        ),
        Cmd::Bench { what: BenchCmd::Inference { iters, no_peer, profile } } => {
            bench_inference::inference(iters, !no_peer, profile)
        }
        Cmd::Eval { policy, config, envs, seconds, stochastic, seed, record, table: t } => {
            if t.table || !t.merge.is_empty() {
                return eval::table(config.as_deref(), &policy, seed, &t.into());
            }
            anyhow::ensure!(policy.len() == 1, "give one --policy (several only with --table)");
            eval::run(
                config.as_deref(),
                &policy[0],
                envs,
                seconds,
                stochastic,
                seed,
                record.as_deref(),
            )
        }
        Cmd::ImportPolicy { onnx, out, config, std } => {
            eval::import(config.as_deref(), &onnx, &out, std)
        }
        Cmd::PlotRun { run, out } => {
            let out = out.unwrap_or_else(|| run.join("curves.png"));
            curves::plot_run(&run, &out)?;
            println!("{}", out.display());
            Ok(())
        }
        Cmd::RenderSensors { terrain, difficulty, out, config } => {
            let cfg = GallopConfig::load(config.as_deref())?;
            let files = gallop_actor::render::render_sensors(
                &cfg.env, &cfg.sim, &terrain, difficulty, &out,
            )
            .map_err(anyhow::Error::msg)?;
            for f in files {
                println!("{}", f.display());
            }
            Ok(())
        }
        Cmd::Deploy {
            policy,
            broker,
            tag,
            sha256,
            robot,
            state_listen,
            command,
            command_listen,
            depth_listen,
            depth_file,
            max_state_age_ms,
            record,
            config,
        } => {
            anyhow::ensure!(command.len() == 3, "--command takes v_x,v_y,yaw_rate");
            let stop = stop_flag(&rt);
            let (p, updates) = match (policy, broker) {
                (Some(file), None) => {
                    let bytes = std::fs::read(&file)
                        .with_context(|| format!("{}: cannot read", file.display()))?;
                    let p = match sha256 {
                        Some(d) => gallop_deploy::policy::Policy::load_verified(&bytes, &d, 1),
                        None => gallop_deploy::policy::Policy::load(&bytes, 1),
                    }
                    .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
                    gallop_deploy::fetch::check_manifest(&p.manifest)
                        .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
                    (p, None)
                }
                (None, Some(url)) => {
                    let cfg = GallopConfig::load_layers(&config)?;
                    let broker = cfg.security.broker(&url, Role::Deploy)?;
                    let trust = single_node::trust(&cfg)?;
                    if trust.enabled() {
                        eprintln!("deploy: accepting snapshots signed by {:?} only", trust.ids());
                    }
                    let (tx, rx) = std::sync::mpsc::channel();
                    let s3 = stop.clone();
                    std::thread::spawn(move || {
                        gallop_deploy::fetch::watch(
                            broker,
                            tag,
                            trust,
                            tx,
                            s3,
                            std::time::Duration::from_secs(2),
                        )
                    });
                    eprintln!("deploy: waiting for the first verified snapshot...");
                    let (v, p) = rx.recv().context("policy watch ended before any snapshot")?;
                    eprintln!("deploy: running snapshot v{v}");
                    (p, Some(rx))
                }
                _ => anyhow::bail!("give exactly one of --policy FILE or --broker URL"),
            };
            anyhow::ensure!(
                max_state_age_ms.is_finite() && max_state_age_ms > 0.0,
                "--max-state-age-ms must be positive"
            );
            let cfg = gallop_deploy::agent::AgentConfig {
                robot,
                state_listen,
                command: [command[0], command[1], command[2]],
                command_listen,
                max_state_age_ms,
                ..Default::default()
            };
            let depth = match (depth_listen, depth_file) {
                (Some(a), None) => Some(gallop_deploy::depth::DepthSource::udp(&a)?),
                (None, Some(f)) => {
                    let s = &p.manifest.depth_shape;
                    anyhow::ensure!(
                        s.len() == 2,
                        "--depth-file: the snapshot takes no depth input"
                    );
                    Some(
                        gallop_deploy::depth::DepthSource::file(
                            &f,
                            s[0] as usize,
                            s[1] as usize,
                            10.0,
                        )
                        .map_err(anyhow::Error::msg)?,
                    )
                }
                (None, None) => None,
                _ => anyhow::bail!("give at most one of --depth-listen and --depth-file"),
            };
            anyhow::ensure!(
                p.depth_len() == 0 || depth.is_some(),
                "this snapshot is a vision policy: give --depth-listen or --depth-file"
            );
            let record = match record {
                Some(path) => {
                    let kin =
                        gallop_actor::record::kinematics(&gallop_actor::robot::RobotModel::lite3());
                    let meta = gallop_record::metadata([
                        ("source", "deploy".into()),
                        ("robot", cfg.robot.clone()),
                    ]);
                    // Vision policies: the camera the manifest names ([hfov, vfov, x, y, z, pitch, ...]).
                    let (d, c) = (&p.manifest.depth_shape, &p.manifest.camera);
                    let camera = (d.len() == 2 && c.len() >= 6).then(|| {
                        gallop_record::Camera::from_fov(
                            d[0],
                            d[1],
                            c[0],
                            c[1],
                            [c[2], c[3], c[4]],
                            c[5],
                        )
                    });
                    Some(gallop_record::Recorder::create(&path, kin, camera, meta)?)
                }
                None => None,
            };
            let report = gallop_deploy::agent::run(cfg, p, updates, depth, record, stop)?;
            if let Some(path) = &report.recorded {
                eprintln!("deploy: recorded {}", path.display());
            }
            for t in &report.transitions {
                eprintln!("deploy: t={:.3}s -> {:?}", t.t, t.to);
            }
            Ok(())
        }
        Cmd::SimRobot {
            listen,
            state_to,
            rate,
            terrain,
            difficulty,
            depth_to,
            depth_resolution,
            record,
        } => {
            anyhow::ensure!(depth_resolution.len() == 2, "--depth-resolution takes H,W");
            let depth = gallop_actor::sensors::DepthConfig {
                resolution: [depth_resolution[0], depth_resolution[1]],
                ..Default::default()
            };
            let cfg = gallop_actor::sim_robot::SimRobotConfig {
                listen,
                state_to,
                rate_hz: rate,
                terrain: terrain.map(|t| (t, difficulty)),
                depth_to,
                depth,
                record,
                ..Default::default()
            };
            let stop = stop_flag(&rt);
            eprintln!(
                "gallop sim-robot: commands on {}, state to {} at {} Hz",
                cfg.listen, cfg.state_to, cfg.rate_hz
            );
            gallop_actor::sim_robot::run(&cfg, stop, gallop_actor::sim_robot::new_status())?;
            Ok(())
        }
        Cmd::Actor { broker, config, seed, metrics_listen, record_dir } => {
            let cfg = GallopConfig::load_layers(&config)?;
            let seed = seed.unwrap_or_else(fresh_seed);
            let mut settings = single_node::actor_settings(&cfg, seed);
            settings.record_dir = record_dir;
            settings.trust = single_node::trust(&cfg)?;
            let broker = cfg.security.broker(&broker, Role::Actor)?;
            rt.block_on(async {
                let stats = Arc::new(gallop_actor::stream::ActorStats::default());
                metrics::start(metrics_listen.as_deref(), || {
                    metrics::Metrics::new(false, None, vec![stats.clone()])
                })
                .await?;
                gallop_actor::stream::run_counted(broker, settings, stats, shutdown_signal())
                    .await?;
                anyhow::Ok(())
            })?;
            Ok(())
        }
    }
}
