//! `gallop`: the command line. Each subcommand's flags are a struct of the module that runs
//! it (flattened here), and each arm below is one call; `--config` is the same layered flag
//! everywhere (`config::ConfigArgs`). One ctrl-c/SIGTERM future is passed down as the
//! shutdown trigger (or a flag, for the commands whose loops run on plain threads).
//!
//! The pieces live in the `gallop` library (`src/lib.rs`), so the tests can call them; this
//! file is only the CLI.
use anyhow::Result;
use clap::{Parser, Subcommand};
use gallop::bench::{fidelity, inference, learner, sim};
use gallop::eval::{command::EvalArgs, promote::PromoteArgs, tracker::ImportArgs};
use gallop::ops::clients::{AdminArgs, HealthArgs};
use gallop::{cluster, ops, progress, robot, train};
use std::path::PathBuf;
use std::sync::Arc;

/// burn allocates and frees large tensors every step; glibc's malloc hands those to the
/// kernel (mmap/munmap) each time, mimalloc keeps them (DESIGN §6: much of a training
/// step's CPU time was that kernel path).
#[global_allocator]
static ALLOC: mimalloc::MiMalloc = mimalloc::MiMalloc;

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
    Train(train::RunArgs),
    /// Run the broker (trajectory ingest, policy registry, fetch API).
    Broker(cluster::BrokerArgs),
    /// Run the learner against a broker.
    Learner {
        /// Broker URL, e.g. http://127.0.0.1:50051.
        #[arg(long)]
        broker: String,
        #[command(flatten)]
        run: train::RunArgs,
    },
    /// Run one actor against a broker.
    Actor(cluster::ActorArgs),
    /// The learner devices this build has (`learner.device`), one per line with whether it
    /// opens here: `cpu`, and `vulkan` in a `--features gpu` build.
    Devices {
        /// Only list them (no adapter is opened).
        #[arg(long)]
        no_open: bool,
    },
    /// grpc.health.v1 check of a server: exits 0 only when it is SERVING.
    Health(HealthArgs),
    /// The broker's registry: every version and its tags, one JSON object per line.
    Policies {
        #[command(flatten)]
        admin: AdminArgs,
        /// Fetch every version and check its sha256 (exits 1 if any fails).
        #[arg(long)]
        verify: bool,
    },
    /// The broker's counters as JSON.
    Stats(AdminArgs),
    /// Point a registry tag at a version (not `latest`, which follows publishing, nor
    /// `promoted`, which moves only through `gallop promote` and the learner's gate).
    Tag {
        #[command(flatten)]
        admin: AdminArgs,
        /// The tag.
        #[arg(long)]
        tag: String,
        /// The version it names.
        #[arg(long)]
        version: u64,
    },
    /// Promote a version (the tag deploy agents follow) after evaluating it against the
    /// promoted one on the config's task: it must reach `[promotion] min_score` and beat the
    /// incumbent by `margin`. `--force --reason` skips the evaluation (a rollback).
    Promote(PromoteArgs),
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
    /// A cluster's credentials before its services start (compose's `secrets` service): a
    /// folder the operator gave is checked; the cluster's own volume gets fresh random ones on
    /// its first start, and the log says where the admin token is.
    ClusterSecrets {
        /// The folder the services read (/secrets in the containers).
        #[arg(long)]
        dir: PathBuf,
        /// The host folder the operator gave (GALLOP_SECRETS); empty: the cluster's own.
        #[arg(long, default_value = "")]
        given: String,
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
    /// A snapshot's velocity tracking on the config's task (mean actions by default), or
    /// with --table MOVE's Table I for one or more snapshots.
    Eval(EvalArgs),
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
    ImportPolicy(ImportArgs),
    /// Benchmarks, each side by side with its peer in one run.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// Write one robot's sensors on one terrain tile as PNG (depth.png, cube_*.png, top.png).
    RenderSensors(robot::RenderArgs),
    /// Drive a Lite3 (or `gallop sim-robot`) with a policy snapshot over the MotionSDK.
    Deploy(robot::DeployArgs),
    /// One simulated Lite3 speaking the robot side of the MotionSDK UDP protocol.
    SimRobot(robot::SimRobotArgs),
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Lite3 env-steps/s per core, flat and box-stairs, next to MuJoCo.
    Sim(sim::SimArgs),
    /// Gallop's physics next to MuJoCo's on the same URDF: scripted trajectories (stand, drop,
    /// push, slide, trot), the speed of each fidelity option, and with --policy a snapshot
    /// walking in both.
    Fidelity(fidelity::FidelityArgs),
    /// Deploy-path latency at batch 1 (tract next to onnxruntime) and the agent loop's.
    Inference(inference::InferenceArgs),
    /// PS-Net training steps/s on the full preset (or the flat preset's MLP), next to PyTorch.
    Learner(learner::LearnerArgs),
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

/// Prints each path on its own line (what `certs`, `keygen` and `plot-run` wrote).
fn print_paths(paths: &[PathBuf]) -> Result<()> {
    for p in paths {
        println!("{}", p.display());
    }
    Ok(())
}

/// `gallop devices`: each device of this build, and whether it opens here.
fn devices(no_open: bool) {
    for &name in gallop_learner::device::DEVICES {
        match (no_open, gallop_learner::device::open(name)) {
            (true, _) => println!("{name}"),
            (false, Ok(_)) => println!("{name}\tok"),
            (false, Err(e)) => println!("{name}\t{e}"),
        }
    }
}

fn main() -> Result<()> {
    check_cpu()?;
    let cli = Cli::parse();
    // The processes that train keep freed memory committed instead of returning it to the
    // OS after 10 ms: burn frees and reallocates large tensors every step, and re-faulting
    // those pages (the kernel zeroing them) was a large share of a PS-Net training step.
    // The others (broker, actors, deploy) return it at once: a broker under many streams
    // holds less for the same queue (`tests/cluster/load.rs`), at the same ingest rate.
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
        Cmd::Train(run) => {
            rt.block_on(train::single_node::train(run.resolve()?, shutdown_signal()))
        }
        Cmd::Broker(args) => rt.block_on(cluster::broker(&args, shutdown_signal())),
        Cmd::Learner { broker, run } => {
            rt.block_on(train::learner::learner(&broker, run.resolve()?, shutdown_signal()))
        }
        Cmd::Actor(args) => rt.block_on(cluster::actor(&args, shutdown_signal())),
        Cmd::Devices { no_open } => {
            devices(no_open);
            Ok(())
        }
        Cmd::Health(args) => rt.block_on(args.run()),
        Cmd::Policies { admin, verify } => {
            rt.block_on(ops::clients::policies(&admin.dial()?, verify))
        }
        Cmd::Stats(admin) => rt.block_on(ops::clients::stats(&admin.dial()?)),
        Cmd::Tag { admin, tag, version } => {
            rt.block_on(ops::clients::tag(&admin.dial()?, &tag, version))
        }
        Cmd::Promote(args) => rt.block_on(gallop::eval::promote::command(&args)),
        Cmd::Certs { out, san } => print_paths(&ops::certs::write(&out, &san)?),
        Cmd::ClusterSecrets { dir, given } => ops::certs::cluster_secrets_command(&dir, &given),
        Cmd::Keygen { out, name } => print_paths(&ops::certs::keygen(&out, &name)?),
        Cmd::Eval(args) => gallop::eval::command::run(&args),
        Cmd::ImportPolicy(args) => gallop::eval::tracker::import(&args),
        Cmd::PlotRun { out, run } => {
            let out = out.unwrap_or_else(|| run.join("curves.png"));
            gallop::eval::curves::plot_run(&run, &out)?;
            print_paths(&[out])
        }
        Cmd::Bench { what: BenchCmd::Sim(args) } => sim::sim(&args),
        Cmd::Bench { what: BenchCmd::Fidelity(args) } => fidelity::fidelity(&args),
        Cmd::Bench { what: BenchCmd::Inference(args) } => inference::inference(&args),
        Cmd::Bench { what: BenchCmd::Learner(args) } => learner::learner(&args),
        Cmd::RenderSensors(args) => robot::render_sensors(&args),
        Cmd::Deploy(args) => robot::deploy(&args, stop_flag(&rt)),
        Cmd::SimRobot(args) => robot::sim_robot(&args, stop_flag(&rt)),
    }
}
