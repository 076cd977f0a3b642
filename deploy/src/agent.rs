//! The deploy agent's control loop: a state machine that drives the Lite3 over the MotionSDK
//! UDP protocol with a policy snapshot, safety first.
//!
//! [`Controller::tick`] is the whole logic as a plain function of (time, latest state): it
//! returns the datagrams to send this tick, and every phase change is logged. [`run`] does
//! the I/O around it at `command_hz`: drain state packets, tick, send.
//!
//! Phases: `Idle` -> take control -> `StandUp` (a smoothstep spline from the current joints
//! to the stand pose with the stand-up gains, then a settle) -> `Policy` (the snapshot at the
//! manifest's control rate, joint targets streamed every tick) -> `Release` (damping, then
//! control given back). `Damping` is the safety latch: roll beyond `max_roll_deg` or pitch
//! beyond `max_pitch_deg`, state older than `max_state_age_ms`, or a non-finite action
//! switch to damping (kp 0, kd `damping_kd`) in the tick that sees it. Targets are clamped to
//! the manifest's joint limits. Observations come from [`gallop_proto::obs`], the simulation's builder.
use crate::intake::non_finite;
pub use crate::intake::{StateIntake, StateRejected};
use crate::policy::Policy;
use crate::protocol::{self, JointCmd, Message, RobotState};
use gallop_proto::obs::{ObsBuilder, Proprio, gravity_in_body};
use gallop_proto::obs_spec::{DEFAULT_SCALES, NUM_JOINTS};
use gallop_record::{Level, Recorder, RobotFrame};
use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Agent settings.
#[derive(Debug, Clone)]
pub struct AgentConfig {
    /// The robot's command address. Default 192.168.1.120:43893.
    pub robot: String,
    /// Where state packets arrive. Default 0.0.0.0:43897.
    pub state_listen: String,
    /// Joint commands per second. Default 500.
    pub command_hz: f32,
    /// Stand-up spline duration (s). Default 1.5.
    pub standup_s: f32,
    /// Hold after the spline before the policy starts (s). Default 0.5.
    pub settle_s: f32,
    /// Stand-up gains (the official stand-up state: Kp 100, Kd 2.5).
    pub standup_kp: f32,
    /// Stand-up damping gain.
    pub standup_kd: f32,
    /// Damping gain of the safety and release states. Default 1.0.
    pub damping_kd: f32,
    /// Roll limit (deg). Default 30.
    pub max_roll_deg: f32,
    /// Pitch limit (deg). Default 45.
    pub max_pitch_deg: f32,
    /// State older than this is a fault (ms). Default 50.
    pub max_state_age_ms: f32,
    /// Damping before control is given back on release (s). Default 1.0.
    pub release_s: f32,
    /// Velocity command (v_x, v_y, yaw rate) at the start.
    pub command: [f32; 3],
    /// A depth frame older than this is a fault for vision policies (s). Default 0.5.
    pub max_depth_age_s: f32,
    /// Listen for velocity commands here (UDP datagrams of three little-endian f32:
    /// v_x, v_y, yaw rate); None: the command stays fixed.
    pub command_listen: Option<String>,
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            robot: protocol::DEFAULT_ROBOT_ADDR.into(),
            state_listen: format!("0.0.0.0:{}", protocol::DEFAULT_STATE_PORT),
            command_hz: 500.0,
            standup_s: 1.5,
            settle_s: 0.5,
            standup_kp: 100.0,
            standup_kd: 2.5,
            damping_kd: 1.0,
            max_roll_deg: 30.0,
            max_pitch_deg: 45.0,
            max_state_age_ms: 50.0,
            release_s: 1.0,
            command: [0.0; 3],
            command_listen: None,
            max_depth_age_s: 0.5,
        }
    }
}

/// Where the state machine is.
#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    /// Not yet in control.
    Idle,
    /// Rising to the stand pose since `t0` (s), from `from`.
    StandUp {
        /// Start time.
        t0: f64,
        /// Joint angles at the start.
        from: [f32; NUM_JOINTS],
    },
    /// Running the policy.
    Policy,
    /// Safety latch: damping, with the reason.
    Damping(String),
    /// Damping since `t0`, then giving control back.
    Release {
        /// Start time.
        t0: f64,
    },
    /// Control given back.
    Done,
}

/// A logged phase change.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// Time (s) since the start.
    pub t: f64,
    /// The new phase.
    pub to: Phase,
}

/// The agent's logic (no sockets).
pub struct Controller {
    /// Settings.
    pub cfg: AgentConfig,
    policy: Policy,
    obs: ObsBuilder,
    default_q: [f32; NUM_JOINTS],
    scale: [f32; NUM_JOINTS],
    kp: [f32; NUM_JOINTS],
    kd: [f32; NUM_JOINTS],
    lower: [f32; NUM_JOINTS],
    upper: [f32; NUM_JOINTS],
    clip: f32,
    /// Current phase.
    pub phase: Phase,
    /// Every phase change.
    pub transitions: Vec<Transition>,
    last_action: [f32; NUM_JOINTS],
    state: Vec<f32>,
    targets: [f32; NUM_JOINTS],
    next_policy_t: f64,
    /// Policy steps run.
    pub policy_steps: u64,
    /// A verified snapshot waiting for a safe moment (standing up or damping).
    pending: Option<(u64, Policy)>,
    /// Snapshot version in use (0: the one given at start).
    pub version: u64,
    /// (time, version) of every swap.
    pub swaps: Vec<(f64, u64)>,
    /// Vision policies: the newest depth frame and when it arrived (s).
    depth: Option<(Vec<f32>, f64)>,
    /// Depth frames received.
    pub depth_frames: u64,
}

fn arr(v: &[f32], fill: f32) -> [f32; NUM_JOINTS] {
    std::array::from_fn(|j| v.get(j).copied().unwrap_or(fill))
}

/// Body-to-world quaternion (x, y, z, w) from roll, pitch, yaw (rad), Z-Y-X.
pub fn quat_from_rpy(r: f32, p: f32, y: f32) -> [f32; 4] {
    let (cr, sr) = ((r / 2.0).cos(), (r / 2.0).sin());
    let (cp, sp) = ((p / 2.0).cos(), (p / 2.0).sin());
    let (cy, sy) = ((y / 2.0).cos(), (y / 2.0).sin());
    [
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ]
}

/// The proprioception the observation builder needs, from a 0x0906 state.
pub fn proprio(s: &RobotState) -> Proprio {
    let [r, p, y] = s.rpy_deg.map(f32::to_radians);
    Proprio {
        ang_vel_b: s.omega,
        gravity_b: gravity_in_body(quat_from_rpy(r, p, y)),
        q: s.q,
        dq: s.dq,
    }
}

/// The safety rule: why this state (seen `age_ms` ago) must not be driven, if it must not.
/// Comparisons are written so that NaN fails them.
pub fn safety_fault(s: &RobotState, age_ms: f32, cfg: &AgentConfig) -> Option<String> {
    if !(age_ms <= cfg.max_state_age_ms) {
        return Some(format!("state {age_ms:.0} ms old (limit {} ms)", cfg.max_state_age_ms));
    }
    if !(s.rpy_deg[0].abs() <= cfg.max_roll_deg) {
        return Some(format!("roll {:.1} deg beyond {}", s.rpy_deg[0], cfg.max_roll_deg));
    }
    if !(s.rpy_deg[1].abs() <= cfg.max_pitch_deg) {
        return Some(format!("pitch {:.1} deg beyond {}", s.rpy_deg[1], cfg.max_pitch_deg));
    }
    if let Some(field) = non_finite(s) {
        return Some(format!("non-finite {field} in the state"));
    }
    None
}

/// Smoothstep (cubic, zero velocity at both ends) of `x` clamped to [0, 1].
pub fn smoothstep(x: f32) -> f32 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

impl Controller {
    /// A controller for `policy`, whose manifest gives the robot contract.
    pub fn new(cfg: AgentConfig, policy: Policy) -> Self {
        let mut c = Self {
            obs: ObsBuilder::new([0.0; NUM_JOINTS], DEFAULT_SCALES),
            default_q: [0.0; NUM_JOINTS],
            scale: [0.0; NUM_JOINTS],
            kp: [0.0; NUM_JOINTS],
            kd: [0.0; NUM_JOINTS],
            lower: [0.0; NUM_JOINTS],
            upper: [0.0; NUM_JOINTS],
            clip: 100.0,
            phase: Phase::Idle,
            transitions: Vec::new(),
            last_action: [0.0; NUM_JOINTS],
            state: Vec::new(),
            targets: [0.0; NUM_JOINTS],
            next_policy_t: 0.0,
            policy_steps: 0,
            pending: None,
            version: 0,
            swaps: Vec::new(),
            depth: None,
            depth_frames: 0,
            policy,
            cfg,
        };
        c.adopt_contract();
        c
    }

    /// Takes the robot contract from the current policy's manifest.
    fn adopt_contract(&mut self) {
        let m = &self.policy.manifest;
        self.default_q = arr(&m.default_joint_pos, 0.0);
        self.obs = ObsBuilder::new(self.default_q, DEFAULT_SCALES);
        self.scale = arr(&m.action_scale, 0.25);
        self.kp = arr(&m.kp, 30.0);
        self.kd = arr(&m.kd, 1.0);
        self.lower = arr(&m.joint_lower, f32::NEG_INFINITY);
        self.upper = arr(&m.joint_upper, f32::INFINITY);
        self.clip = if m.action_clip > 0.0 { m.action_clip } else { 100.0 };
        self.state = vec![0.0; self.policy.state_dim()];
        self.targets = self.default_q;
    }

    /// A new depth frame at time `t` (vision policies).
    pub fn depth_frame(&mut self, t: f64, frame: Vec<f32>) {
        self.depth = Some((frame, t));
        self.depth_frames += 1;
    }

    /// Offers a verified snapshot; it replaces the running one at the next safe moment
    /// (before the policy phase, or while damping), never mid-stride.
    pub fn offer(&mut self, version: u64, policy: Policy) {
        self.pending = Some((version, policy));
    }

    fn enter(&mut self, t: f64, to: Phase) {
        tracing::info!("deploy: t={t:.3}s {:?} -> {:?}", self.phase, to);
        self.transitions.push(Transition { t, to: to.clone() });
        self.phase = to;
    }

    fn damping(&self) -> Message {
        Message::JointCommand(Box::new(
            [JointCmd {
                position: 0.0,
                velocity: 0.0,
                torque: 0.0,
                kp: 0.0,
                kd: self.cfg.damping_kd,
            }; NUM_JOINTS],
        ))
    }

    fn hold(
        &self,
        q: &[f32; NUM_JOINTS],
        kp: &[f32; NUM_JOINTS],
        kd: &[f32; NUM_JOINTS],
    ) -> Message {
        Message::JointCommand(Box::new(std::array::from_fn(|j| JointCmd {
            position: q[j].clamp(self.lower[j], self.upper[j]),
            velocity: 0.0,
            torque: 0.0,
            kp: kp[j],
            kd: kd[j],
        })))
    }

    /// Asks for the release sequence (damping, then control back).
    pub fn release(&mut self, t: f64) {
        if !matches!(self.phase, Phase::Release { .. } | Phase::Done) {
            self.enter(t, Phase::Release { t0: t });
        }
    }

    /// Turns raw policy actions into joint targets; a non-finite action latches damping.
    pub fn apply_action(&mut self, t: f64, a: &[f32]) {
        if a.len() != NUM_JOINTS || a.iter().any(|x| !x.is_finite()) {
            self.enter(t, Phase::Damping("non-finite action".into()));
            return;
        }
        let a: [f32; NUM_JOINTS] = std::array::from_fn(|j| a[j].clamp(-self.clip, self.clip));
        self.targets = std::array::from_fn(|j| {
            (self.default_q[j] + self.scale[j] * a[j]).clamp(self.lower[j], self.upper[j])
        });
        self.last_action = a;
    }

    /// One control tick at time `t` (s) with the latest state and its age; returns the
    /// datagrams to send now.
    pub fn tick(&mut self, t: f64, latest: Option<(&RobotState, f32)>) -> Vec<Message> {
        if matches!(self.phase, Phase::Done) {
            return vec![];
        }
        if matches!(self.phase, Phase::Idle | Phase::StandUp { .. } | Phase::Damping(_))
            && let Some((v, p)) = self.pending.take()
        {
            tracing::info!("deploy: t={t:.3}s swapping to snapshot v{v}");
            self.policy = p;
            self.adopt_contract();
            self.version = v;
            self.swaps.push((t, v));
        }
        // Safety first: in the tick that sees the fault.
        if !matches!(self.phase, Phase::Idle | Phase::Damping(_) | Phase::Release { .. }) {
            let mut fault = match latest {
                None => Some("no state".to_string()),
                Some((s, age)) => safety_fault(s, age, &self.cfg),
            };
            if fault.is_none() && matches!(self.phase, Phase::Policy) && self.policy.depth_len() > 0
            {
                match &self.depth {
                    None => fault = Some("no depth frame".into()),
                    Some((_, at)) if t - at > self.cfg.max_depth_age_s as f64 => {
                        fault = Some(format!("depth frame {:.2} s old", t - at))
                    }
                    _ => {}
                }
            }
            if let Some(reason) = fault {
                self.enter(t, Phase::Damping(reason));
            }
        }
        let stand_kp = [self.cfg.standup_kp; NUM_JOINTS];
        let stand_kd = [self.cfg.standup_kd; NUM_JOINTS];
        match self.phase.clone() {
            Phase::Idle => {
                let Some((s, age)) = latest else { return vec![] };
                if safety_fault(s, age, &self.cfg).is_some() {
                    return vec![];
                }
                self.enter(t, Phase::StandUp { t0: t, from: s.q });
                vec![Message::TakeControl, self.hold(&s.q, &stand_kp, &stand_kd)]
            }
            Phase::StandUp { t0, from } => {
                let x = smoothstep(((t - t0) / self.cfg.standup_s as f64) as f32);
                let q: [f32; NUM_JOINTS] =
                    std::array::from_fn(|j| from[j] + x * (self.default_q[j] - from[j]));
                if t - t0 >= (self.cfg.standup_s + self.cfg.settle_s) as f64 {
                    let s = latest.expect("checked above").0;
                    let f = self.obs.frame(&proprio(s), self.cfg.command, &[0.0; NUM_JOINTS]);
                    self.obs.reset(&f);
                    self.state.fill(0.0);
                    self.targets = self.default_q;
                    self.next_policy_t = t;
                    self.enter(t, Phase::Policy);
                }
                vec![self.hold(&q, &stand_kp, &stand_kd)]
            }
            Phase::Policy => {
                if t >= self.next_policy_t {
                    let s = latest.expect("checked above").0;
                    let f = self.obs.frame(&proprio(s), self.cfg.command, &self.last_action);
                    self.obs.push(&f);
                    let depth: &[f32] = match &self.depth {
                        Some((d, _)) if self.policy.depth_len() > 0 => d,
                        _ => &[],
                    };
                    match self.policy.run_with_depth(
                        self.obs.newest(self.policy.manifest.history_len as usize),
                        depth,
                        &self.state,
                    ) {
                        Ok(out) => {
                            self.state = out.state;
                            self.apply_action(t, &out.actions);
                        }
                        Err(e) => self.enter(t, Phase::Damping(format!("policy: {e}"))),
                    }
                    self.policy_steps += 1;
                    let dt = self.policy.manifest.control_dt.max(1e-3) as f64;
                    self.next_policy_t += dt;
                    if self.next_policy_t < t {
                        // Fell behind (a stall): resynchronise instead of bursting.
                        self.next_policy_t = t + dt;
                    }
                }
                if matches!(self.phase, Phase::Damping(_)) {
                    return vec![self.damping()];
                }
                vec![self.hold(&self.targets, &self.kp, &self.kd)]
            }
            Phase::Damping(_) => vec![self.damping()],
            Phase::Release { t0 } => {
                if t - t0 >= self.cfg.release_s as f64 {
                    self.enter(t, Phase::Done);
                    return vec![self.damping(), Message::GiveControl];
                }
                vec![self.damping()]
            }
            Phase::Done => vec![],
        }
    }
}

/// A velocity command datagram: three little-endian f32 (v_x, v_y, yaw rate), finite and
/// within ±3 (m/s, rad/s); anything else is rejected.
pub fn parse_velocity_command(b: &[u8]) -> Option<[f32; 3]> {
    if b.len() != 12 {
        return None;
    }
    let v: [f32; 3] = std::array::from_fn(|i| {
        f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]])
    });
    v.iter().all(|x| x.is_finite() && x.abs() <= 3.0).then_some(v)
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// Every phase change.
    pub transitions: Vec<Transition>,
    /// (time, version) of every snapshot swap.
    pub swaps: Vec<(f64, u64)>,
    /// Policy steps run.
    pub policy_steps: u64,
    /// Depth frames received.
    pub depth_frames: u64,
    /// The recording it finished, if it recorded.
    pub recorded: Option<std::path::PathBuf>,
    /// Robot states the intake dropped, by reason (`StateRejected::reason`).
    pub rejected_states: std::collections::BTreeMap<&'static str, u64>,
}

/// The recording's view of a run: what the robot reported and what the agent decided,
/// sampled at `RECORD_HZ`, plus every phase change and every depth frame the policy got.
struct AgentRecording {
    rec: Recorder,
    every: u32,
    transitions: usize,
    depth_frames: u64,
}

/// Joint states and actions per second in a recording.
const RECORD_HZ: f32 = 50.0;

impl AgentRecording {
    fn tick(
        &mut self,
        k: u32,
        t: f64,
        c: &Controller,
        latest: Option<&RobotState>,
    ) -> Result<(), gallop_record::RecordError> {
        for tr in &c.transitions[self.transitions..] {
            let (level, text) = match &tr.to {
                Phase::Damping(why) => (Level::Warning, format!("damping: {why}")),
                other => (Level::Info, format!("{other:?}")),
            };
            self.rec.log(tr.t, level, "deploy", &text)?;
        }
        self.transitions = c.transitions.len();
        if let Some((d, _)) = &c.depth
            && c.depth_frames != self.depth_frames
        {
            let s = &c.policy.manifest.depth_shape;
            if s.len() == 2 {
                self.rec.depth(t, d, s[0] as usize, s[1] as usize)?;
            }
            self.depth_frames = c.depth_frames;
        }
        if !k.is_multiple_of(self.every) {
            return Ok(());
        }
        if let Some(s) = latest {
            // The robot reports its attitude, not where it is: the base sits at the origin.
            let [r, p, y] = s.rpy_deg.map(f32::to_radians);
            self.rec.robot(
                t,
                &RobotFrame {
                    pos: [0.0; 3],
                    rot: quat_from_rpy(r, p, y),
                    q: &s.q,
                    dq: &s.dq,
                    tau: &s.tau,
                },
            )?;
        }
        self.rec.command(t, c.cfg.command)?;
        if matches!(c.phase, Phase::Policy) {
            self.rec.action(t, &c.last_action, &c.targets)?;
        }
        Ok(())
    }
}

/// Runs the agent against the robot until `stop`, then releases. New verified snapshots
/// arriving on `updates` (from [`crate::fetch::watch`]) are swapped in at a safe moment.
/// With `record`, the run is recorded (MCAP) and the file finished when it ends.
pub fn run(
    cfg: AgentConfig,
    policy: Policy,
    updates: Option<std::sync::mpsc::Receiver<(u64, Policy)>>,
    mut depth: Option<crate::depth::DepthSource>,
    record: Option<Recorder>,
    stop: Arc<AtomicBool>,
) -> std::io::Result<RunReport> {
    let sock = UdpSocket::bind(&cfg.state_listen)?;
    sock.set_nonblocking(true)?;
    let commands = match &cfg.command_listen {
        Some(addr) => {
            let s = UdpSocket::bind(addr)?;
            s.set_nonblocking(true)?;
            Some(s)
        }
        None => None,
    };
    let mut robot = crate::peer::Peer::new(&cfg.robot)?;
    let period = Duration::from_secs_f32(1.0 / cfg.command_hz);
    let every = (cfg.command_hz / RECORD_HZ).round().max(1.0) as u32;
    let mut record =
        record.map(|rec| AgentRecording { rec, every, transitions: 0, depth_frames: 0 });
    let mut c = Controller::new(cfg, policy);
    let start = Instant::now();
    let mut latest: Option<(RobotState, Instant)> = None;
    let mut intake = StateIntake::default();
    let (mut malformed, mut k) = (0u64, 0u32);
    let mut buf = [0u8; 2048];
    loop {
        loop {
            match sock.recv_from(&mut buf) {
                Ok((len, _)) => match protocol::parse(&buf[..len]) {
                    Ok(Message::State(s)) => {
                        if intake.accept(&s).is_ok() {
                            latest = Some((*s, Instant::now()));
                        }
                    }
                    _ => malformed += 1,
                },
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) => return Err(e),
            }
        }
        if let Some(cs) = &commands {
            while let Ok(len) = cs.recv(&mut buf) {
                match parse_velocity_command(&buf[..len]) {
                    Some(v) => c.cfg.command = v,
                    None => malformed += 1,
                }
            }
        }
        if let Some(rx) = &updates {
            while let Ok((v, p)) = rx.try_recv() {
                c.offer(v, p);
            }
        }
        let t = start.elapsed().as_secs_f64();
        if let Some(src) = depth.as_mut() {
            let shape = &c.policy.manifest.depth_shape;
            if shape.len() == 2
                && let Some(f) = src.poll(shape[0] as usize, shape[1] as usize, &mut malformed)
            {
                c.depth_frame(t, f);
            }
        }
        if stop.load(Ordering::Relaxed) {
            c.release(t);
        }
        let seen = latest.as_ref().map(|(s, at)| (s, at.elapsed().as_secs_f32() * 1000.0));
        let to = robot.addr();
        for m in c.tick(t, seen) {
            if let Some(to) = to {
                let _ = sock.send_to(&protocol::encode(&m), to);
            }
        }
        if let Some(r) = record.as_mut()
            && let Err(e) = r.tick(k, t, &c, latest.as_ref().map(|(s, _)| s))
        {
            tracing::warn!("deploy: recording stopped: {e}");
            record = None;
        }
        if matches!(c.phase, Phase::Done) {
            break;
        }
        k += 1;
        let due = start + period * k;
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
    }
    if malformed > 0 {
        tracing::warn!("deploy: ignored {malformed} malformed datagrams");
    }
    if !intake.rejected.is_empty() {
        tracing::warn!("deploy: dropped robot states: {:?}", intake.rejected);
    }
    let recorded = match record.map(|r| r.rec.finish()).transpose() {
        Ok(path) => path,
        Err(e) => {
            tracing::warn!("deploy: recording: {e}");
            None
        }
    };
    Ok(RunReport {
        transitions: c.transitions,
        swaps: c.swaps,
        policy_steps: c.policy_steps,
        depth_frames: c.depth_frames,
        recorded,
        rejected_states: intake.rejected,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_state_intake_drops_replayed_reordered_and_non_finite_states() {
        let at = |tick: u32| RobotState { tick, ..Default::default() };
        let mut intake = StateIntake::default();
        assert_eq!(intake.accept(&at(10)), Ok(()));
        assert_eq!(intake.accept(&at(10)), Err(StateRejected::Replayed));
        assert_eq!(intake.accept(&at(9)), Err(StateRejected::OutOfOrder));
        assert_eq!(intake.accept(&at(11)), Ok(()));
        let nan = RobotState { rpy_deg: [f32::NAN, 0.0, 0.0], ..at(12) };
        assert_eq!(intake.accept(&nan), Err(StateRejected::NonFinite));
        // The millisecond counter rolls over after 49.7 days: still newer.
        let mut wrap = StateIntake::default();
        assert_eq!(wrap.accept(&at(u32::MAX - 1)), Ok(()));
        assert_eq!(wrap.accept(&at(3)), Ok(()));
        assert_eq!(wrap.accept(&at(u32::MAX)), Err(StateRejected::OutOfOrder));
        assert_eq!(intake.rejected.values().sum::<u64>(), 3);
        assert_eq!(intake.rejected["replayed"], 1);
    }

    #[test]
    fn nan_never_passes_the_safety_rule() {
        let cfg = AgentConfig::default();
        let ok = RobotState::default();
        assert!(safety_fault(&ok, 1.0, &cfg).is_none());
        assert!(safety_fault(&ok, f32::NAN, &cfg).is_some(), "an unknown age is a fault");
        for s in [
            RobotState { rpy_deg: [f32::NAN, 0.0, 0.0], ..ok },
            RobotState { rpy_deg: [0.0, f32::NAN, 0.0], ..ok },
        ] {
            assert!(safety_fault(&s, 1.0, &cfg).is_some(), "{:?}", s.rpy_deg);
        }
        let mut q = ok;
        q.q[4] = f32::INFINITY;
        assert!(safety_fault(&q, 1.0, &cfg).unwrap().contains("non-finite q"));
    }
}
