//! The deploy agent against the simulated Lite3 over UDP on loopback: stand-up reaches the
//! stand height, a standing policy holds it, and the safety rules latch damping in the tick
//! that sees the fault.
use burn::module::Param;
use gallop_actor::sim_robot::{self, SimRobotConfig};
use gallop_deploy::agent::{self, AgentConfig, Controller, Phase};
use gallop_deploy::policy::Policy;
use gallop_deploy::protocol::{Message, RobotState};
use gallop_learner::export::test_manifest;
use gallop_learner::ppo::default_device;
use gallop_sim::robot::RobotModel;
use gallop_sim::sim::{SimConfig, World};
use rapier3d::math::{Pose, Vector};
use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crate::common;

/// A standing policy: its last layer is zero, so every action is 0 (the default pose).
fn standing_policy() -> Policy {
    Policy::load(&standing_onnx(), 1).unwrap()
}

/// Base height of the default pose on flat ground: forward kinematics, feet on the floor.
fn stand_height() -> f32 {
    let w = World::new(&RobotModel::lite3(), 1, &SimConfig::default());
    let q: [f32; 12] = std::array::from_fn(|j| [0.0, -0.65, 1.3][j % 3]);
    let poses = w.forward_kinematics(Pose::from_translation(Vector::ZERO), &q);
    // Foot centres: each shank body's pose applied to its foot collider offset.
    let h = &w.robots[0];
    let lowest = h
        .feet
        .iter()
        .map(|&c| {
            let col = &w.physics.colliders[c];
            let body = h.bodies.iter().position(|&b| Some(b) == col.parent()).unwrap();
            (poses[body] * *col.position_wrt_parent().unwrap()).translation.z
        })
        .fold(f32::INFINITY, f32::min);
    -lowest + 0.022
}

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A sim-robot on loopback, and the agent settings that talk to it.
struct Rig {
    agent: AgentConfig,
    stop: Arc<AtomicBool>,
    status: Arc<std::sync::Mutex<sim_robot::Status>>,
    handle: std::thread::JoinHandle<std::io::Result<()>>,
}

impl Rig {
    /// Starts the robot; `depth` streams its camera frames ([H, W]) to that port.
    fn start(depth: Option<(u16, [usize; 2])>) -> Self {
        Self::start_recorded(depth, None)
    }

    /// [`Rig::start`], the robot recording into `record`.
    fn start_recorded(
        depth: Option<(u16, [usize; 2])>,
        record: Option<std::path::PathBuf>,
    ) -> Self {
        let (robot_port, agent_port) = (free_port(), free_port());
        let mut rcfg = SimRobotConfig {
            listen: format!("127.0.0.1:{robot_port}"),
            state_to: format!("127.0.0.1:{agent_port}"),
            record,
            ..Default::default()
        };
        if let Some((port, resolution)) = depth {
            rcfg.depth_to = Some(format!("127.0.0.1:{port}"));
            rcfg.depth = gallop_sim::sensors::DepthConfig { resolution, ..Default::default() };
        }
        let stop = Arc::new(AtomicBool::new(false));
        let status = sim_robot::new_status();
        let (sr, st) = (stop.clone(), status.clone());
        let handle = std::thread::spawn(move || sim_robot::run(&rcfg, sr, st));
        let agent = AgentConfig {
            robot: format!("127.0.0.1:{robot_port}"),
            state_listen: format!("127.0.0.1:{agent_port}"),
            ..Default::default()
        };
        Self { agent, stop, status, handle }
    }

    fn status(&self) -> sim_robot::Status {
        self.status.lock().unwrap().clone()
    }

    fn shutdown(self) {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().unwrap().unwrap();
    }
}

/// Runs the agent on a thread; returns its stop flag and handle.
fn spawn_agent(
    cfg: AgentConfig,
    policy: Policy,
    updates: Option<std::sync::mpsc::Receiver<(u64, Policy)>>,
    depth: Option<gallop_deploy::depth::DepthSource>,
) -> (Arc<AtomicBool>, std::thread::JoinHandle<std::io::Result<agent::RunReport>>) {
    spawn_recorded_agent(cfg, policy, updates, depth, None)
}

/// [`spawn_agent`], recording into `record`.
fn spawn_recorded_agent(
    cfg: AgentConfig,
    policy: Policy,
    updates: Option<std::sync::mpsc::Receiver<(u64, Policy)>>,
    depth: Option<gallop_deploy::depth::DepthSource>,
    record: Option<gallop_record::Recorder>,
) -> (Arc<AtomicBool>, std::thread::JoinHandle<std::io::Result<agent::RunReport>>) {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    (stop, std::thread::spawn(move || agent::run(cfg, policy, updates, depth, record, s)))
}

#[test]
fn agent_stands_the_sim_robot_up_and_a_standing_policy_holds_it() {
    // Both sides record what they did (`--record`).
    let dir = tempfile::tempdir().unwrap();
    let (robot_rec, agent_rec) = (dir.path().join("robot.mcap"), dir.path().join("agent.mcap"));
    let rig = Rig::start_recorded(None, Some(robot_rec.clone()));
    let kin = gallop_actor::record::kinematics(&RobotModel::lite3());
    let rec = gallop_record::Recorder::create(&agent_rec, kin, None, Default::default()).unwrap();
    let (stop_agent, agent) =
        spawn_recorded_agent(rig.agent.clone(), standing_policy(), None, None, Some(rec));
    // Stand-up: at the end of the settle (1.5 s spline + 0.5 s), with the stand-up gains.
    std::thread::sleep(Duration::from_millis(1900));
    let target = stand_height();
    let h = rig.status().base_height;
    assert!((h - target).abs() < 0.02, "stand height {h:.3} m vs {target:.3} m");
    std::thread::sleep(Duration::from_millis(300));
    // The standing policy holds it for 10 s: the robot never falls.
    for _ in 0..100 {
        std::thread::sleep(Duration::from_millis(100));
        let s = rig.status();
        assert!(
            s.base_height > target - 0.06 && s.roll_pitch.iter().all(|a| a.abs() < 0.2),
            "fell: {s:?}"
        );
    }
    stop_agent.store(true, Ordering::Relaxed);
    let report = agent.join().unwrap().unwrap();
    let transitions = report.transitions;
    let phases: Vec<&str> = transitions
        .iter()
        .map(|t| match t.to {
            Phase::StandUp { .. } => "standup",
            Phase::Policy => "policy",
            Phase::Release { .. } => "release",
            Phase::Done => "done",
            Phase::Damping(_) => "damping",
            Phase::Idle => "idle",
        })
        .collect();
    assert_eq!(phases, ["standup", "policy", "release", "done"], "{transitions:?}");
    // Control was given back: the robot is passive again.
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(rig.status().mode, sim_robot::Mode::Passive);
    rig.shutdown();

    // The agent's recording: each phase change as a log line, joints at 50 Hz, actions
    // while the policy ran.
    assert_eq!(report.recorded.as_deref(), Some(agent_rec.as_path()));
    let logs = common::mcap_logs(&agent_rec);
    assert_eq!(logs.len(), 4, "{logs:?}");
    assert!(
        logs[0].starts_with("StandUp")
            && logs[1] == "Policy"
            && logs[2].starts_with("Release")
            && logs[3] == "Done",
        "{logs:?}"
    );
    let msgs = common::mcap_messages(&agent_rec);
    let count = |topic: &str| msgs.iter().filter(|m| m.0 == topic).count();
    let span = transitions.last().unwrap().t;
    assert!(
        count("/joint_states") as f64 > 0.8 * 50.0 * span,
        "{} joint states over {span:.1} s",
        count("/joint_states")
    );
    assert!(count("/action") as f64 > 0.8 * 50.0 * 10.0, "actions over the 10 s policy phase");
    // The robot's recording: the true pose, standing at the stand height while the policy ran.
    let logs = common::mcap_logs(&robot_rec);
    assert_eq!(logs, ["mode Passive", "mode Sdk", "mode Passive"], "sim-robot modes");
    use prost::Message;
    let heights: Vec<f64> = common::mcap_messages(&robot_rec)
        .into_iter()
        .filter(|m| m.0 == "/tf" && m.2 > 3.0 && m.2 < 11.0)
        .map(|m| {
            foxglove::schemas::FrameTransforms::decode(&m.3[..]).unwrap().transforms[0]
                .translation
                .unwrap()
                .z
        })
        .collect();
    assert!(heights.len() > 300, "{} poses recorded in the policy phase", heights.len());
    assert!(
        heights.iter().all(|z| (z - target as f64).abs() < 0.06),
        "recorded base heights {:?} vs {target}",
        heights.iter().fold((f64::MAX, f64::MIN), |(a, b), &z| (a.min(z), b.max(z)))
    );
}

fn level_state() -> RobotState {
    RobotState { q: std::array::from_fn(|j| [0.0, -0.65, 1.3][j % 3]), ..Default::default() }
}

fn is_damping(msgs: &[Message]) -> bool {
    msgs.iter().any(
        |m| matches!(m, Message::JointCommand(c) if c.iter().all(|j| j.kp == 0.0 && j.kd > 0.0)),
    )
}

/// A controller already in the policy phase.
fn running() -> Controller {
    let mut c = Controller::new(
        AgentConfig { standup_s: 0.1, settle_s: 0.0, ..Default::default() },
        standing_policy(),
    );
    let s = level_state();
    c.tick(0.0, Some((&s, 1.0)));
    c.tick(0.2, Some((&s, 1.0)));
    c.tick(0.21, Some((&s, 1.0)));
    assert_eq!(c.phase, Phase::Policy);
    c
}

#[test]
fn safety_faults_latch_damping_in_the_same_tick() {
    // Tilt beyond 30 deg roll.
    let mut c = running();
    let mut s = level_state();
    s.rpy_deg[0] = 35.0;
    assert!(is_damping(&c.tick(0.3, Some((&s, 1.0)))), "roll 35 deg damps in this tick");
    assert!(matches!(&c.phase, Phase::Damping(r) if r.contains("roll")));
    // It stays latched even when the robot is level again.
    assert!(is_damping(&c.tick(0.31, Some((&level_state(), 1.0)))));
    // Pitch beyond 45 deg.
    let mut c = running();
    let mut s = level_state();
    s.rpy_deg[1] = -50.0;
    assert!(is_damping(&c.tick(0.3, Some((&s, 1.0)))));
    // Stale state (older than 50 ms).
    let mut c = running();
    assert!(is_damping(&c.tick(0.3, Some((&level_state(), 80.0)))));
    assert!(matches!(&c.phase, Phase::Damping(r) if r.contains("old")));
    // A non-finite action.
    let mut c = running();
    c.apply_action(0.3, &[f32::NAN; 12]);
    assert!(is_damping(&c.tick(0.31, Some((&level_state(), 1.0)))));
    // Targets are clamped to the joint limits.
    let mut c = running();
    c.tick(0.3, Some((&level_state(), 1.0)));
    c.apply_action(0.3, &[100.0; 12]);
    let msgs = c.tick(0.301, Some((&level_state(), 1.0)));
    let Some(Message::JointCommand(cmd)) = msgs.last() else { panic!("{msgs:?}") };
    assert!(cmd.iter().all(|j| j.position <= 2.792 + 1e-6), "{cmd:?}");
    assert!((cmd[0].position - 0.523).abs() < 1e-6 && (cmd[1].position - 0.314).abs() < 1e-6);
}

fn snapshot(onnx: Vec<u8>) -> gallop_proto::pb::PolicySnapshot {
    gallop_proto::pb::PolicySnapshot {
        version: 0,
        sha256: gallop_proto::snapshot::sha256_hex(&onnx),
        onnx,
        manifest: None,
        iteration: 1,
        ..Default::default()
    }
}

/// The standing policy's snapshot bytes.
fn standing_onnx() -> Vec<u8> {
    common::standing_onnx()
}

#[test]
fn snapshots_are_verified_and_checked_before_use() {
    use gallop_deploy::fetch::{check_manifest, load_snapshot};
    let good = snapshot(standing_onnx());
    load_snapshot(&good, &Default::default()).unwrap();
    let mut bad = good.clone();
    bad.sha256 = "00".repeat(32);
    let Err(e) = load_snapshot(&bad, &Default::default()) else {
        panic!("a digest mismatch must be refused")
    };
    assert!(e.contains("sha256"), "{e}");
    let mut m = test_manifest(vec![0]);
    m.joint_names.swap(0, 3);
    assert!(check_manifest(&m).unwrap_err().contains("joint_names"));
    let mut m = test_manifest(vec![0]);
    m.control_dt = 0.01;
    assert!(check_manifest(&m).unwrap_err().contains("control_dt"));
    // A policy may read fewer frames than the builder keeps (one, like the official
    // policy), not none and not more.
    let mut m = test_manifest(vec![0]);
    for (frames, ok) in [(1, true), (10, true), (0, false), (11, false)] {
        m.history_len = frames;
        assert_eq!(
            check_manifest(&m).is_ok(),
            ok,
            "history_len {frames}: {:?}",
            check_manifest(&m)
        );
    }
}

#[test]
fn new_snapshots_swap_in_only_at_a_safe_moment() {
    let mut c = running();
    c.offer(7, standing_policy());
    c.tick(0.3, Some((&level_state(), 1.0)));
    assert_eq!(c.version, 0, "no swap mid-policy");
    let mut s = level_state();
    s.rpy_deg[0] = 40.0;
    c.tick(0.31, Some((&s, 1.0)));
    c.tick(0.32, Some((&s, 1.0)));
    assert_eq!(c.version, 7, "swapped while damping");
}

#[test]
fn agent_follows_the_broker_tag_and_keeps_running_when_the_broker_is_down() {
    use gallop_proto::pb::PromoteRequest;
    use gallop_proto::pb::policy_fetch_client::PolicyFetchClient;
    use gallop_proto::pb::trajectories_client::TrajectoriesClient;
    let rt = tokio::runtime::Runtime::new().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let (down_tx, down_rx) = tokio::sync::oneshot::channel::<()>();
    let reg = dir.path().to_path_buf();
    let broker = rt.spawn(async move {
        gallop_broker::server::run(
            listener,
            gallop_broker::BrokerConfig::default(),
            &Default::default(),
            &reg,
            |_| {},
            async {
                let _ = down_rx.await;
            },
        )
        .await
    });
    std::thread::sleep(Duration::from_millis(100));
    // Publish a standing snapshot and promote it: the watcher hands it over verified.
    let v = rt.block_on(async {
        let mut t = TrajectoriesClient::connect(url.clone())
            .await
            .unwrap()
            .max_encoding_message_size(64 << 20);
        let info = t.publish(snapshot(standing_onnx())).await.unwrap().into_inner();
        let mut f = PolicyFetchClient::connect(url.clone()).await.unwrap();
        f.promote(PromoteRequest {
            version: info.version,
            metric: "test".into(),
            score: 1.0,
            ..Default::default()
        })
        .await
        .unwrap();
        info.version
    });
    let (tx, rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let (u2, s2) = (url.clone(), stop.clone());
    let watcher = std::thread::spawn(move || {
        gallop_deploy::fetch::watch(
            u2,
            "promoted".into(),
            Default::default(),
            tx,
            s2,
            Duration::from_millis(200),
        )
    });
    let (got, policy) =
        rx.recv_timeout(Duration::from_secs(10)).expect("the promoted snapshot arrives");
    assert_eq!(got, v);
    // The broker goes down; the agent runs the sim-robot on the policy it has.
    let _ = down_tx.send(());
    rt.block_on(broker).unwrap().unwrap();
    let rig = Rig::start(None);
    let (stop_agent, agent) = spawn_agent(rig.agent.clone(), policy, Some(rx), None);
    std::thread::sleep(Duration::from_millis(3000));
    let s = rig.status();
    assert!(s.base_height > 0.28, "still standing on the policy it has: {s:?}");
    stop_agent.store(true, Ordering::Relaxed);
    let report = agent.join().unwrap().unwrap();
    assert!(report.policy_steps > 40, "the policy ran: {} steps", report.policy_steps);
    stop.store(true, Ordering::Relaxed);
    watcher.join().unwrap();
    rig.shutdown();
}

#[test]
fn velocity_commands_parse_and_bad_ones_are_rejected() {
    use gallop_deploy::agent::parse_velocity_command;
    let b: Vec<u8> = [0.5f32, -0.2, 0.3].iter().flat_map(|x| x.to_le_bytes()).collect();
    assert_eq!(parse_velocity_command(&b), Some([0.5, -0.2, 0.3]));
    assert_eq!(parse_velocity_command(&b[..8]), None);
    let nan: Vec<u8> = [f32::NAN, 0.0, 0.0].iter().flat_map(|x| x.to_le_bytes()).collect();
    assert_eq!(parse_velocity_command(&nan), None);
    let fast: Vec<u8> = [9.0f32, 0.0, 0.0].iter().flat_map(|x| x.to_le_bytes()).collect();
    assert_eq!(parse_velocity_command(&fast), None);
}

/// A standing PS-Net (small preset): its policy head's last layer is zero.
fn standing_vision_policy() -> Policy {
    use gallop_learner::psnet::{PsNet, PsNetConfig};
    let cfg = PsNetConfig::small();
    let mut net = PsNet::new(&cfg, &default_device());
    let last = net.policy.layers.last_mut().unwrap();
    last.weight = Param::from_tensor(last.weight.val().zeros_like());
    last.bias = last.bias.take().map(|b| Param::from_tensor(b.val().zeros_like()));
    let mut m = test_manifest(vec![cfg.gru as u32]);
    m.depth_input_name = gallop_learner::export_psnet::DEPTH.into();
    m.depth_shape = cfg.depth.iter().map(|&d| d as u32).collect();
    Policy::load(&gallop_learner::export_psnet::export_psnet_onnx(&net, &m), 1).unwrap()
}

#[test]
fn a_vision_policy_runs_end_to_end_on_the_sim_robots_depth_stream() {
    let depth_port = free_port();
    let rig = Rig::start(Some((depth_port, [24, 32])));
    let depth = gallop_deploy::depth::DepthSource::udp(&format!("127.0.0.1:{depth_port}")).unwrap();
    let (stop_agent, agent) =
        spawn_agent(rig.agent.clone(), standing_vision_policy(), None, Some(depth));
    std::thread::sleep(Duration::from_millis(3500));
    let s = rig.status();
    stop_agent.store(true, Ordering::Relaxed);
    let report = agent.join().unwrap().unwrap();
    rig.shutdown();
    assert!(
        !report.transitions.iter().any(|t| matches!(t.to, Phase::Damping(_))),
        "{:?}",
        report.transitions
    );
    assert!(
        report.policy_steps > 50 && report.depth_frames > 25,
        "policy {} steps on {} depth frames",
        report.policy_steps,
        report.depth_frames
    );
    assert!(s.base_height > 0.28, "the vision policy keeps it standing: {s:?}");
}

#[test]
fn depth_frames_round_trip_and_bad_ones_are_refused() {
    use gallop_deploy::depth::{decode_frame, encode_frame};
    let b = encode_frame(5, 2, 3, &[0.0, 1.0, 2.0, 0.5, 0.25, 1.5]);
    assert_eq!(decode_frame(&b).unwrap(), (5, 2, 3, vec![0.0, 1.0, 2.0, 0.5, 0.25, 1.5]));
    assert!(decode_frame(&b[..b.len() - 1]).unwrap_err().contains("bytes"));
    let nan = encode_frame(1, 1, 1, &[f32::NAN]);
    assert!(decode_frame(&nan).is_err());
    assert!(decode_frame(b"nope").is_err());
}

#[test]
fn replayed_and_reordered_states_never_keep_the_robot_driven() {
    // The test is the robot: fresh states until the policy runs, then only a replay of the
    // last frame and older ticks. Those must not count as fresh: the state ages and the
    // agent damps.
    let (robot_port, agent_port) = (free_port(), free_port());
    let robot = UdpSocket::bind(format!("127.0.0.1:{robot_port}")).unwrap();
    let cfg = AgentConfig {
        robot: format!("127.0.0.1:{robot_port}"),
        state_listen: format!("127.0.0.1:{agent_port}"),
        standup_s: 0.2,
        settle_s: 0.1,
        max_state_age_ms: 200.0,
        release_s: 0.1,
        ..Default::default()
    };
    let (stop, handle) = spawn_agent(cfg, standing_policy(), None, None);
    let to = format!("127.0.0.1:{agent_port}");
    let frame = |tick: u32| {
        gallop_deploy::protocol::encode(&Message::State(Box::new(RobotState {
            tick,
            ..level_state()
        })))
    };
    let t0 = std::time::Instant::now();
    let mut tick = 1u32;
    while t0.elapsed() < Duration::from_millis(1500) {
        robot.send_to(&frame(tick), &to).unwrap();
        tick += 2;
        std::thread::sleep(Duration::from_millis(2));
    }
    let last = frame(tick - 2);
    while t0.elapsed() < Duration::from_millis(2500) {
        robot.send_to(&last, &to).unwrap();
        robot.send_to(&frame(tick - 50), &to).unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    stop.store(true, Ordering::Relaxed);
    let report = handle.join().unwrap().unwrap();
    let phases: Vec<&Phase> = report.transitions.iter().map(|t| &t.to).collect();
    let policy = phases
        .iter()
        .position(|p| matches!(p, Phase::Policy))
        .unwrap_or_else(|| panic!("never ran the policy: {phases:?}"));
    let damped = phases[policy..]
        .iter()
        .find_map(|p| if let Phase::Damping(why) = p { Some(why.clone()) } else { None });
    assert!(
        damped.as_ref().is_some_and(|w| w.contains("ms old")),
        "replays kept the robot driven: {phases:?}"
    );
    assert!(
        report.rejected_states.get("replayed").is_some_and(|&n| n > 100),
        "{:?}",
        report.rejected_states
    );
    assert!(
        report.rejected_states.get("out_of_order").is_some_and(|&n| n > 100),
        "{:?}",
        report.rejected_states
    );
}
