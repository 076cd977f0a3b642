//! The deploy agent's wiring: where its first snapshot comes from (a file, or the first
//! verified one of a broker tag, with the channel of the later ones), its depth source, its
//! recorder, then [`agent::run`]. The CLI (`gallop deploy`) maps its flags onto [`Launch`].
use crate::agent::{self, AgentConfig, RunReport};
use crate::depth::DepthSource;
use crate::policy::{Policy, PolicyError};
use gallop_proto::client::Broker;
use gallop_proto::signing::Trust;
use gallop_record::kinematics::Kinematics;
use gallop_record::{Camera, RecordError, Recorder};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::sync::mpsc::Receiver;
use std::time::Duration;

/// Where the agent's snapshots come from.
#[allow(clippy::large_enum_variant)] // One per agent.
pub enum Source {
    /// One snapshot file, refused unless its sha256 is `sha256` when that is given.
    File {
        /// The ONNX file.
        path: PathBuf,
        /// Its expected sha256 (hex).
        sha256: Option<String>,
    },
    /// A tag on a broker: every version it names, verified against `trust`.
    Broker {
        /// The broker, dialled with the deploy role.
        broker: Broker,
        /// The tag to follow.
        tag: String,
        /// The snapshot keys accepted.
        trust: Trust,
    },
}

/// Where a vision policy's depth frames come from.
pub enum Depth {
    /// None (a proprioceptive policy).
    None,
    /// `gallop sim-robot --depth-to` frames arriving on this UDP address.
    Udp(String),
    /// A recorded file (`[F, H, W]` f32 LE) replayed at 10 Hz.
    File(PathBuf),
}

/// Everything the agent is started with.
pub struct Launch {
    /// Its snapshots.
    pub source: Source,
    /// The control loop's settings (robot and state addresses, command, state age).
    pub agent: AgentConfig,
    /// Its depth frames.
    pub depth: Depth,
    /// Record what it saw and sent as MCAP here, with the robot's frame tree.
    pub record: Option<(PathBuf, Kinematics)>,
}

/// Why the agent could not start or run.
#[derive(Debug, thiserror::Error)]
pub enum LaunchError {
    /// The snapshot file could not be read.
    #[error("{path}: cannot read: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The snapshot did not load or verify.
    #[error("{what}: {source}")]
    Policy {
        /// Which snapshot.
        what: String,
        /// Why.
        source: PolicyError,
    },
    /// The snapshot's manifest does not fit the robot, or the flags do not fit the snapshot.
    #[error("{0}")]
    Invalid(String),
    /// The tag's watch ended before any verified snapshot arrived.
    #[error("policy watch ended before any snapshot")]
    NoSnapshot,
    /// A socket (depth, state, commands) could not be opened or used.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// The recording could not be written.
    #[error(transparent)]
    Record(#[from] RecordError),
}

/// The first snapshot, and where the later ones arrive (following a tag).
struct Start {
    policy: Policy,
    updates: Option<Receiver<(u64, Policy)>>,
}

/// The snapshot to start with and, following a tag, the channel of the later ones.
fn first_policy(source: Source, stop: &Arc<AtomicBool>) -> Result<Start, LaunchError> {
    match source {
        Source::File { path, sha256 } => {
            let what = path.display().to_string();
            let bytes = std::fs::read(&path)
                .map_err(|source| LaunchError::Read { path: what.clone(), source })?;
            let p = match &sha256 {
                Some(d) => Policy::load_verified(&bytes, d, 1),
                None => Policy::load(&bytes, 1),
            }
            .map_err(|source| LaunchError::Policy { what: what.clone(), source })?;
            crate::fetch::check_manifest(&p.manifest)
                .map_err(|e| LaunchError::Invalid(format!("{what}: {e}")))?;
            Ok(Start { policy: p, updates: None })
        }
        Source::Broker { broker, tag, trust } => {
            if trust.enabled() {
                eprintln!("deploy: accepting snapshots signed by {:?} only", trust.ids());
            }
            let (tx, rx) = std::sync::mpsc::channel();
            let stop = stop.clone();
            let retry = Duration::from_secs(2);
            std::thread::spawn(move || crate::fetch::watch(broker, tag, trust, tx, stop, retry));
            eprintln!("deploy: waiting for the first verified snapshot...");
            let (v, p) = rx.recv().map_err(|_| LaunchError::NoSnapshot)?;
            eprintln!("deploy: running snapshot v{v}");
            Ok(Start { policy: p, updates: Some(rx) })
        }
    }
}

/// The depth source `depth` names, which a vision policy must have.
fn depth_source(depth: Depth, p: &Policy) -> Result<Option<DepthSource>, LaunchError> {
    let source = match depth {
        Depth::Udp(addr) => Some(DepthSource::udp(&addr)?),
        Depth::File(f) => {
            let s = &p.manifest.depth_shape;
            if s.len() != 2 {
                return Err(LaunchError::Invalid(
                    "--depth-file: the snapshot takes no depth input".into(),
                ));
            }
            let (h, w) = (s[0] as usize, s[1] as usize);
            Some(DepthSource::file(&f, h, w, 10.0).map_err(LaunchError::Invalid)?)
        }
        Depth::None => None,
    };
    if p.depth_len() > 0 && source.is_none() {
        return Err(LaunchError::Invalid(
            "this snapshot is a vision policy: give --depth-listen or --depth-file".into(),
        ));
    }
    Ok(source)
}

/// The recorder, with the camera the snapshot's manifest names.
fn recorder(
    record: Option<(PathBuf, Kinematics)>,
    robot: &str,
    p: &Policy,
) -> Result<Option<Recorder>, LaunchError> {
    let Some((path, kin)) = record else { return Ok(None) };
    let meta = gallop_record::metadata([("source", "deploy".into()), ("robot", robot.into())]);
    // Vision policies: the camera the manifest names ([hfov, vfov, x, y, z, pitch, ...]).
    let (d, c) = (&p.manifest.depth_shape, &p.manifest.camera);
    let camera = (d.len() == 2 && c.len() >= 6)
        .then(|| Camera::from_fov(d[0], d[1], c[0], c[1], [c[2], c[3], c[4]], c[5]));
    Ok(Some(Recorder::create(&path, kin, camera, meta)?))
}

/// Starts the agent as `launch` says and runs it until `stop`.
pub fn run(launch: Launch, stop: Arc<AtomicBool>) -> Result<RunReport, LaunchError> {
    let Launch { source, agent: cfg, depth, record } = launch;
    let Start { policy: p, updates } = first_policy(source, &stop)?;
    let ms = cfg.max_state_age_ms;
    if !(ms.is_finite() && ms > 0.0) {
        return Err(LaunchError::Invalid("--max-state-age-ms must be positive".into()));
    }
    let depth = depth_source(depth, &p)?;
    let record = recorder(record, &cfg.robot, &p)?;
    Ok(agent::run(cfg, p, updates, depth, record, stop)?)
}
