//! The commands around one robot: `gallop deploy` (its flags onto `gallop_deploy::launch`,
//! the deploy agent driving a Lite3, or the sim-robot, with a snapshot from a file or a
//! broker tag), `gallop sim-robot` (one simulated
//! Lite3 behind the MotionSDK UDP protocol) and `gallop render-sensors` (PNGs of one robot's
//! sensors on a terrain tile).
use crate::config::ConfigArgs;
use anyhow::Result;
use gallop_deploy::agent::AgentConfig;
use gallop_deploy::launch::{Depth, Launch, Source};
use gallop_proto::security::Role;
use gallop_sim::terrain::TerrainKind;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// `gallop deploy` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct DeployArgs {
    /// A snapshot file (ONNX) to run (instead of --broker).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Follow a tag on this broker (policy-fetch API), e.g. http://10.0.0.2:50051.
    #[arg(long)]
    pub broker: Option<String>,
    /// The tag to follow.
    #[arg(long, default_value = "promoted")]
    pub tag: String,
    /// Expected sha256 of the snapshot (refused if it differs).
    #[arg(long)]
    pub sha256: Option<String>,
    /// The robot's command address.
    #[arg(long, default_value = "192.168.1.120:43893")]
    pub robot: String,
    /// Where the robot sends its state.
    #[arg(long, default_value = "0.0.0.0:43897")]
    pub state_listen: String,
    /// Velocity command v_x, v_y, yaw rate.
    #[arg(long, value_delimiter = ',', default_value = "0,0,0")]
    pub command: Vec<f32>,
    /// Also take velocity commands as UDP datagrams (3 x f32 LE) on this address.
    #[arg(long)]
    pub command_listen: Option<String>,
    /// Vision policies: depth frames from `gallop sim-robot --depth-to` on this address.
    #[arg(long)]
    pub depth_listen: Option<String>,
    /// Vision policies: a recorded depth file ([F, H, W] f32 LE) replayed at 10 Hz.
    #[arg(long)]
    pub depth_file: Option<PathBuf>,
    /// Robot state older than this latches damping (ms). 50 is the rule for the real
    /// robot; a simulated robot sharing its cores with training may need more.
    #[arg(long, default_value_t = 50.0)]
    pub max_state_age_ms: f32,
    /// Record what the agent saw and sent (joints, IMU attitude, depth, phases) as MCAP.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// The `[security]` that dials the broker and the keys snapshots must be signed with.
    #[command(flatten)]
    pub config: ConfigArgs,
}

/// Runs the deploy agent until `stop`: the flags made a [`Launch`].
pub fn deploy(args: &DeployArgs, stop: Arc<AtomicBool>) -> Result<()> {
    let command: [f32; 3] = args
        .command
        .as_slice()
        .try_into()
        .map_err(|_| anyhow::anyhow!("--command takes v_x,v_y,yaw_rate"))?;
    let source = match (&args.policy, &args.broker) {
        (Some(path), None) => Source::File { path: path.clone(), sha256: args.sha256.clone() },
        (None, Some(url)) => {
            let cfg = args.config.load()?;
            let broker = cfg.security.broker(url, Role::Deploy)?;
            Source::Broker { broker, tag: args.tag.clone(), trust: crate::wiring::trust(&cfg)? }
        }
        _ => anyhow::bail!("give exactly one of --policy FILE or --broker URL"),
    };
    let depth = match (&args.depth_listen, &args.depth_file) {
        (Some(a), None) => Depth::Udp(a.clone()),
        (None, Some(f)) => Depth::File(f.clone()),
        (None, None) => Depth::None,
        _ => anyhow::bail!("give at most one of --depth-listen and --depth-file"),
    };
    let kinematics = || gallop_actor::record::kinematics(&gallop_sim::robot::RobotModel::lite3());
    let launch = Launch {
        source,
        agent: AgentConfig {
            robot: args.robot.clone(),
            state_listen: args.state_listen.clone(),
            command,
            command_listen: args.command_listen.clone(),
            max_state_age_ms: args.max_state_age_ms,
            ..Default::default()
        },
        depth,
        record: args.record.clone().map(|p| (p, kinematics())),
    };
    let report = gallop_deploy::launch::run(launch, stop)?;
    if let Some(path) = &report.recorded {
        eprintln!("deploy: recorded {}", path.display());
    }
    for t in &report.transitions {
        eprintln!("deploy: t={:.3}s -> {:?}", t.t, t.to);
    }
    Ok(())
}

/// `gallop sim-robot` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct SimRobotArgs {
    /// Command port to listen on.
    #[arg(long, default_value = "127.0.0.1:43893")]
    pub listen: String,
    /// Where the 0x0906 state packets go.
    #[arg(long, default_value = "127.0.0.1:43897")]
    pub state_to: String,
    /// State packets per second.
    #[arg(long, default_value_t = 1000.0)]
    pub rate: f32,
    /// Put the robot on a terrain tile of this type (default: flat ground).
    #[arg(long)]
    pub terrain: Option<TerrainKind>,
    /// Difficulty of that tile.
    #[arg(long, default_value_t = 0.5)]
    pub difficulty: f32,
    /// Stream the front depth camera's frames to this address.
    #[arg(long)]
    pub depth_to: Option<String>,
    /// Depth frame size H,W.
    #[arg(long, value_delimiter = ',', default_value = "48,64")]
    pub depth_resolution: Vec<usize>,
    /// Record the simulated robot (true pose, joints, commands, depth, modes) as MCAP.
    #[arg(long)]
    pub record: Option<PathBuf>,
}

/// Runs the simulated robot until `stop`.
pub fn sim_robot(args: &SimRobotArgs, stop: Arc<AtomicBool>) -> Result<()> {
    let [h, w]: [usize; 2] = args
        .depth_resolution
        .as_slice()
        .try_into()
        .map_err(|_| anyhow::anyhow!("--depth-resolution takes H,W"))?;
    let depth = gallop_sim::sensors::DepthConfig { resolution: [h, w], ..Default::default() };
    let cfg = gallop_actor::sim_robot::SimRobotConfig {
        listen: args.listen.clone(),
        state_to: args.state_to.clone(),
        rate_hz: args.rate,
        terrain: args.terrain.map(|t| (t, args.difficulty)),
        depth_to: args.depth_to.clone(),
        depth,
        record: args.record.clone(),
        ..Default::default()
    };
    eprintln!(
        "gallop sim-robot: commands on {}, state to {} at {} Hz",
        cfg.listen, cfg.state_to, cfg.rate_hz
    );
    gallop_actor::sim_robot::run(&cfg, stop, gallop_actor::sim_robot::new_status())?;
    Ok(())
}

/// `gallop render-sensors` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct RenderArgs {
    /// Terrain type: flat, rough, stairs_up, stairs_down, platform, gap, overhang, mixed.
    #[arg(long)]
    pub terrain: TerrainKind,
    /// Difficulty (0 easiest, 1 the hardest preset level).
    #[arg(long, default_value_t = 0.5)]
    pub difficulty: f32,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// The sensor and terrain settings.
    #[command(flatten)]
    pub config: ConfigArgs,
}

/// Writes the PNGs and prints their paths.
pub fn render_sensors(args: &RenderArgs) -> Result<()> {
    let cfg = args.config.load()?;
    let files = gallop_sim::render::render_sensors(
        &cfg.env,
        &cfg.sim,
        args.terrain,
        args.difficulty,
        &args.out,
    )
    .map_err(anyhow::Error::msg)?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}
