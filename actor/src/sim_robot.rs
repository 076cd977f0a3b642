//! `gallop sim-robot`: one simulated Lite3 that speaks the robot side of the MotionSDK UDP
//! protocol (`gallop_deploy::protocol`), so the deploy path runs without hardware.
//!
//! Commands come in on `listen` (0x0111 joint commands, 0x0114 take control, 0x0113 give it
//! back, 0x31010C05 reset); 0x0906 state goes out to `state_to` at `rate_hz`. The physics is
//! the actors' (`sim::World`, one robot, optionally on one terrain tile) stepped in real time
//! at `physics_dt`, with the drive law of the real joints, τ = kp (q* - q) + kd (q̇* - q̇) +
//! τ_ff clamped to the torque limits. Until control is taken, after it is given back, and when
//! no joint command arrived for `watchdog_s` (1 s on the robot), the joints are damped
//! (kp 0, kd `damping_kd`). Malformed datagrams are counted and ignored.
use gallop_deploy::peer::Peer;
use gallop_deploy::protocol::{self, JointCmd, Message, RobotState};
use gallop_proto::obs_spec::NUM_JOINTS;
use gallop_sim::robot::RobotModel;
use gallop_sim::sim::{SimConfig, World};
use gallop_sim::terrain::{Terrain, TerrainConfig, TerrainKind};
use rapier3d::math::{Rotation, Vector};
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Settings of the simulated robot.
#[derive(Debug, Clone)]
pub struct SimRobotConfig {
    /// Where commands arrive. Default 127.0.0.1:43893 (the robot's command port).
    pub listen: String,
    /// Where state goes. Default 127.0.0.1:43897.
    pub state_to: String,
    /// State packets per second. Default 1000.
    pub rate_hz: f32,
    /// Physics step (s). Default 0.001.
    pub physics_dt: f32,
    /// No joint command for this long drops to damping (s). Default 1.0.
    pub watchdog_s: f32,
    /// Damping gain when passive. Default 1.0 (the SDK README's damping example).
    pub damping_kd: f32,
    /// Terrain tile under the robot (a `terrain` type) and its difficulty; None: flat.
    pub terrain: Option<(TerrainKind, f32)>,
    /// Physics settings (kp/kd there are unused: the commands carry the gains).
    pub sim: SimConfig,
    /// Also stream the front depth camera's frames here (`gallop_deploy::depth` datagrams),
    /// rendered as the actors render them (refresh, latency, noise); None: no camera.
    pub depth_to: Option<String>,
    /// The camera.
    pub depth: gallop_sim::sensors::DepthConfig,
    /// Record the robot (true pose, joints, joint targets, depth frames, mode changes) as
    /// MCAP at 50 Hz into this file; None: no recording.
    pub record: Option<std::path::PathBuf>,
}

impl Default for SimRobotConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:43893".into(),
            state_to: "127.0.0.1:43897".into(),
            rate_hz: 1000.0,
            physics_dt: 0.001,
            watchdog_s: 1.0,
            damping_kd: 1.0,
            terrain: None,
            sim: SimConfig::default(),
            depth_to: None,
            depth: gallop_sim::sensors::DepthConfig::default(),
            record: None,
        }
    }
}

/// How often the robot logs its mode and pose (at `info`).
const REPORT_EVERY: std::time::Duration = std::time::Duration::from_secs(5);

/// Who drives the joints.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Not under SDK control: damped.
    Passive,
    /// Under SDK control, commands fresh.
    Sdk,
    /// Under SDK control, but the watchdog fired: damped until the next command.
    Watchdog,
    /// Driving every joint to zero (the reset command).
    Reset,
}

/// What the robot reports about itself (shared with tests and the CLI).
#[derive(Debug, Clone)]
pub struct Status {
    /// Current mode.
    pub mode: Mode,
    /// Joint commands accepted.
    pub commands: u64,
    /// Datagrams that did not decode.
    pub malformed: u64,
    /// State packets sent.
    pub states: u64,
    /// Base height above the floor (m): simulation truth, for tests.
    pub base_height: f32,
    /// Base roll and pitch (rad): simulation truth.
    pub roll_pitch: [f32; 2],
}

/// Roll, pitch, yaw (rad) of a body-to-world rotation (Z-Y-X convention).
pub fn rpy(r: &Rotation) -> [f32; 3] {
    let (x, y, z, w) = (r.x, r.y, r.z, r.w);
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    [roll, pitch, yaw]
}

/// Runs the simulated robot until `stop` (or forever); `status` is updated every tick.
pub fn run(
    cfg: &SimRobotConfig,
    stop: Arc<AtomicBool>,
    status: Arc<Mutex<Status>>,
) -> std::io::Result<()> {
    let sock = UdpSocket::bind(&cfg.listen)?;
    sock.set_nonblocking(true)?;
    let mut state_to = Peer::new(&cfg.state_to)?;
    let sim = SimConfig { dt: cfg.physics_dt, ..cfg.sim.clone() };
    let model = RobotModel::lite3();
    let mut world = World::new(&model, 1, &sim);
    let mut floor = 0.0;
    let mut spawn = Vector::new(0.0, 0.0, 0.0);
    let mut rays = gallop_sim::sensors::TerrainRays::new([], 0.0);
    let mut terrain = None;
    if let Some((kind, d)) = &cfg.terrain {
        let tc = TerrainConfig::default().one_tile(*kind, *d);
        let t = Terrain::build(&tc);
        world.add_terrain(&t);
        rays = gallop_sim::sensors::TerrainRays::from_terrain(&t);
        let tile = t.tile(1, 0);
        let [x, y, z] = tile.spawn(&tc);
        spawn = Vector::new(x, y, z);
        floor = z;
        terrain = Some(t);
    }
    world.refresh_queries();
    // Lying down at rest: legs folded, belly near the floor.
    let folded: [f32; NUM_JOINTS] = std::array::from_fn(|j| [0.0, -1.2, 2.6][j % 3]);
    world.teleport(
        0,
        spawn + Vector::new(0.0, 0.0, 0.15),
        Rotation::IDENTITY,
        &folded,
        Vector::ZERO,
        Vector::ZERO,
    );
    let limits: Vec<f32> = world.joints.iter().map(|j| j.effort).collect();
    let mut mode = Mode::Passive;
    let mut cmd = [JointCmd::default(); NUM_JOINTS];
    let mut last_cmd = Instant::now();
    let (mut commands, mut malformed, mut states) = (0u64, 0u64, 0u64);
    let steps_per_state = ((1.0 / cfg.rate_hz) / cfg.physics_dt).round().max(1.0) as u64;
    let dt = Duration::from_secs_f32(cfg.physics_dt);
    let start = Instant::now();
    let mut step = 0u64;
    let mut last_report = Instant::now();
    let mut buf = [0u8; 2048];
    let mut prev_v = Vector::ZERO;
    let mut depth_to = cfg.depth_to.as_deref().map(Peer::new).transpose()?;
    let mut camera = gallop_sim::sensors::CameraRig::nominal(&cfg.depth);
    let mut cam_rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(7);
    let frame_every = ((1.0 / cfg.depth.refresh_hz) / cfg.physics_dt).round().max(1.0) as u64;
    let (mut frame_id, mut sent_id) = (0u64, 0u64);
    let mut record = match &cfg.record {
        Some(path) => Some(start_recording(path, cfg, &model, terrain.as_ref(), spawn)?),
        None => None,
    };
    let record_every = (0.02 / cfg.physics_dt).round().max(1.0) as u64;
    let mut recorded_mode = None;
    let mut recorded_frame = 0u64;
    while !stop.load(Ordering::Relaxed) {
        // Inputs.
        loop {
            match sock.recv_from(&mut buf) {
                Ok((len, _)) => match protocol::parse(&buf[..len]) {
                    Ok(Message::TakeControl) => {
                        mode = Mode::Sdk;
                        last_cmd = Instant::now();
                    }
                    Ok(Message::GiveControl) => mode = Mode::Passive,
                    Ok(Message::Reset) => mode = Mode::Reset,
                    Ok(Message::JointCommand(c)) => {
                        cmd = *c;
                        commands += 1;
                        last_cmd = Instant::now();
                        if mode == Mode::Watchdog {
                            mode = Mode::Sdk;
                        }
                    }
                    Ok(Message::State(_)) | Err(_) => malformed += 1,
                },
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) => return Err(e),
            }
        }
        if mode == Mode::Sdk && last_cmd.elapsed().as_secs_f32() > cfg.watchdog_s {
            mode = Mode::Watchdog;
        }
        // The drive law.
        let zero = [0.0; NUM_JOINTS];
        match mode {
            Mode::Sdk => {
                let f = |g: fn(&JointCmd) -> f32| -> [f32; NUM_JOINTS] {
                    std::array::from_fn(|j| if g(&cmd[j]).is_finite() { g(&cmd[j]) } else { 0.0 })
                };
                world.set_command(
                    0,
                    &f(|c| c.position),
                    &f(|c| c.velocity),
                    &f(|c| c.torque),
                    &f(|c| c.kp),
                    &f(|c| c.kd),
                    1.0,
                );
            }
            Mode::Reset => world.set_command(
                0,
                &zero,
                &zero,
                &zero,
                &[30.0; NUM_JOINTS],
                &[1.0; NUM_JOINTS],
                1.0,
            ),
            Mode::Passive | Mode::Watchdog => {
                world.set_command(0, &zero, &zero, &zero, &zero, &[cfg.damping_kd; NUM_JOINTS], 1.0)
            }
        }
        let tau = world.pd_torques(0);
        world.step_physics();
        step += 1;
        let st = world.state(0);
        if step.is_multiple_of(steps_per_state) {
            let inv = st.rot.inverse();
            let w = inv * st.angvel;
            // Specific force in the body frame, as an accelerometer reads it.
            let acc = inv
                * ((st.linvel - prev_v) / (cfg.physics_dt * steps_per_state as f32)
                    + Vector::new(0.0, 0.0, 9.81));
            prev_v = st.linvel;
            let r = rpy(&st.rot);
            let mut contact = [0.0f64; 12];
            for (k, &c) in world.robots[0].feet.iter().enumerate() {
                let f: f32 = world
                    .physics
                    .narrow_phase
                    .contact_pairs_with(c)
                    .map(|p| p.total_impulse().length())
                    .sum::<f32>()
                    / cfg.physics_dt;
                contact[3 * k + 2] = f as f64;
            }
            let state = RobotState {
                tick: (start.elapsed().as_millis() & 0xFFFF_FFFF) as u32,
                imu_timestamp: (start.elapsed().as_millis() & 0x7FFF_FFFF) as i32,
                rpy_deg: r.map(f32::to_degrees),
                omega: [w.x, w.y, w.z],
                acc: [acc.x, acc.y, acc.z],
                q: st.q,
                dq: st.dq,
                tau: std::array::from_fn(|j| tau[j].clamp(-limits[j], limits[j])),
                temperature: [40.0; NUM_JOINTS],
                contact_force: contact,
            };
            if let Some(to) = state_to.addr() {
                let _ = sock.send_to(&protocol::encode(&Message::State(Box::new(state))), to);
            }
            states += 1;
            let mut s = status.lock().expect("status lock");
            *s = Status {
                mode,
                commands,
                malformed,
                states,
                base_height: st.pos.z - floor,
                roll_pitch: [r[0], r[1]],
            };
            if last_report.elapsed() >= REPORT_EVERY {
                last_report = Instant::now();
                tracing::info!(
                    "sim-robot: {:?}, base height {:.3} m, roll {:.1} pitch {:.1} deg, {commands} joint commands",
                    mode,
                    s.base_height,
                    r[0].to_degrees(),
                    r[1].to_degrees()
                );
            }
        }
        if let Some(to) = depth_to.as_mut().and_then(Peer::addr) {
            let now = step as f64 * cfg.physics_dt as f64;
            if step % frame_every == 1 {
                frame_id += 1;
                camera.capture(
                    &gallop_sim::sensors::RayScene::Terrain(&rays),
                    world.base_pose(0),
                    now,
                    frame_id,
                    &cfg.depth,
                    &mut cam_rng,
                );
            }
            let (id, img) = camera.deliver(now, cfg.depth.latency_s);
            if id != sent_id && id != 0 {
                let [h, w] = cfg.depth.resolution;
                let _ = sock.send_to(&gallop_deploy::depth::encode_frame(id as u32, h, w, img), to);
                sent_id = id;
            }
        }
        if let Some(rec) = record.as_mut() {
            let t = step as f64 * cfg.physics_dt as f64;
            let wrote = record_tick(
                rec,
                t,
                &world,
                mode,
                &mut recorded_mode,
                step.is_multiple_of(record_every).then_some(&cmd),
                (sent_id != recorded_frame).then(|| camera.delivered()),
                &cfg.depth,
            );
            recorded_frame = sent_id;
            if let Err(e) = wrote {
                tracing::warn!("sim-robot: recording stopped: {e}");
                record = None;
            }
        }
        // Real time: the next tick at start + step * dt.
        let due = start + dt * step as u32;
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
    }
    if let Some(rec) = record {
        match rec.finish() {
            Ok(path) => tracing::info!("sim-robot: recorded {}", path.display()),
            Err(e) => tracing::warn!("sim-robot: recording: {e}"),
        }
    }
    Ok(())
}

fn start_recording(
    path: &std::path::Path,
    cfg: &SimRobotConfig,
    model: &RobotModel,
    terrain: Option<&Terrain>,
    spawn: Vector,
) -> std::io::Result<gallop_record::Recorder> {
    let meta = gallop_record::metadata([
        ("source", "sim-robot".into()),
        ("terrain", format!("{:?}", cfg.terrain)),
    ]);
    let camera = cfg.depth_to.is_some().then(|| crate::record::camera(&cfg.depth));
    let io = |e: gallop_record::RecordError| std::io::Error::other(e.to_string());
    let mut rec =
        gallop_record::Recorder::create(path, crate::record::kinematics(model), camera, meta)
            .map_err(io)?;
    rec.terrain(0.0, crate::record::terrain_boxes(terrain, [spawn.x, spawn.y, spawn.z]))
        .map_err(io)?;
    Ok(rec)
}

/// One physics step's share of the recording: mode changes always, the robot and its joint
/// targets when `cmd` is given (50 Hz), a depth frame when one was sent.
#[allow(clippy::too_many_arguments)]
fn record_tick(
    rec: &mut gallop_record::Recorder,
    t: f64,
    world: &World,
    mode: Mode,
    recorded_mode: &mut Option<Mode>,
    cmd: Option<&[JointCmd; NUM_JOINTS]>,
    frame: Option<(u64, &[f32])>,
    depth: &gallop_sim::sensors::DepthConfig,
) -> Result<(), gallop_record::RecordError> {
    if *recorded_mode != Some(mode) {
        let level = if mode == Mode::Watchdog {
            gallop_record::Level::Warning
        } else {
            gallop_record::Level::Info
        };
        rec.log(t, level, "sim-robot", &format!("mode {mode:?}"))?;
        *recorded_mode = Some(mode);
    }
    if let Some(cmd) = cmd {
        crate::record::write_robot(rec, t, world, 0)?;
        if mode == Mode::Sdk {
            let target: Vec<f32> = cmd.iter().map(|c| c.position).collect();
            rec.action(t, &[], &target)?;
        }
    }
    if let Some((_, img)) = frame {
        let [h, w] = depth.resolution;
        rec.depth(t, img, h, w)?;
    }
    Ok(())
}

/// A fresh status.
pub fn new_status() -> Arc<Mutex<Status>> {
    Arc::new(Mutex::new(Status {
        mode: Mode::Passive,
        commands: 0,
        malformed: 0,
        states: 0,
        base_height: 0.0,
        roll_pitch: [0.0; 2],
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rpy_of_simple_rotations() {
        let r = rpy(&Rotation::from_rotation_x(0.3));
        assert!((r[0] - 0.3).abs() < 1e-5 && r[1].abs() < 1e-5);
        let r = rpy(&Rotation::from_rotation_y(-0.4));
        assert!((r[1] + 0.4).abs() < 1e-5 && r[0].abs() < 1e-5);
        let r = rpy(&(Rotation::from_rotation_z(1.0) * Rotation::from_rotation_y(0.2)));
        assert!((r[2] - 1.0).abs() < 1e-5 && (r[1] - 0.2).abs() < 1e-5);
    }
}
