//! The vectorised Lite3 environment, on rsl_rl's contract.
//!
//! [`VecEnv::step`] takes `[N, 12]` raw actions and returns `[N, POLICY_OBS_DIM]`
//! observations, `[N, PRIVILEGED_OBS_DIM]` privileged observations, `[N]` rewards, dones
//! and time-outs; finished robots are reset inside the step, so the returned observation of
//! a done robot is the first one of its next episode. Observations come from
//! `gallop_deploy::obs`, the builder the robot uses. Logged per step: every reward term,
//! terminations by cause, finished-episode returns and lengths, curriculum levels.
//!
//! With `[env.terrain]` on, each robot lives on a tile of the curriculum grid (its column
//! fixed, its row its level), gets its skill's command (jumps forward; stairs and crawl
//! forward, lateral or backward, turned so the command points across the obstacle; walking
//! omnidirectional), and moves a level up or down at each episode end (legged_gym's rule,
//! judged by whether it crossed the obstacle). `[env.domain_rand]` draws PIE's dynamics
//! randomisation per episode; `[env.sensors]` renders the front depth camera (10 Hz, with
//! latency and noise), the cube map and the foot depth into [`StepOut`].
use crate::reward::{self, RewardInputs, RewardWeights, TERM_NAMES};
use crate::robot::RobotModel;
use crate::sensors::{self, CameraRig, RayScene, SensorConfig, TerrainRays};
use crate::sim::{SimConfig, World};
use crate::terrain::{Feature, Terrain, TerrainConfig};
use gallop_deploy::obs::{ObsBuilder, Proprio, gravity_in_body};
use gallop_proto::obs_spec::{DEFAULT_SCALES, NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rapier3d::math::{Rotation, Vector};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Instant;

/// `[env]`: task settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// Robots per actor. Default 16.
    pub num_envs: usize,
    /// Episode length in seconds before a time-out. Default 20.
    pub episode_length_s: f32,
    /// Default joint pose per leg (HipX, HipY, Knee). Default (0, -0.65, 1.3).
    pub default_leg_pose: [f32; 3],
    /// Action scale per leg joint. Default (0.125, 0.25, 0.25).
    pub action_scale: [f32; 3],
    /// Raw actions are clipped to ±this before scaling. Default 100.
    pub action_clip: f32,
    /// Spawn height of the base (m). Default 0.375.
    pub init_height: f32,
    /// Reset noise: joint angles ±this around the default (rad). Default 0.1.
    pub reset_joint_noise: f32,
    /// Reset noise: base roll/pitch ±this (rad). Default 0.1.
    pub reset_tilt: f32,
    /// Reset noise: base linear velocity ±this (m/s). Default 0.2.
    pub reset_lin_vel: f32,
    /// Command range v_x (m/s). Default [-1, 1].
    pub lin_vel_x: [f32; 2],
    /// Command range v_y (m/s). Default [-0.6, 0.6].
    pub lin_vel_y: [f32; 2],
    /// Command range yaw rate (rad/s). Default [-1, 1].
    pub ang_vel_z: [f32; 2],
    /// Commands are resampled after this many seconds. Default 10.
    pub resample_s: f32,
    /// Fraction of commands that are "stand still". Default 0.1.
    pub standing_fraction: f32,
    /// Horizontal commands below this speed are zeroed (legged_gym). Default 0.2.
    pub min_lin_cmd: f32,
    /// Terminate when |g_x| or |g_y| in the body frame exceeds this. Default 0.7.
    pub max_tilt_gravity: f32,
    /// Clip the summed reward at zero. Default true.
    pub only_positive_rewards: bool,
    /// Reward weights.
    pub rewards: RewardWeights,
    /// The curriculum terrain (off: flat ground).
    pub terrain: TerrainConfig,
    /// Per-skill commands on terrain tiles.
    pub skills: SkillConfig,
    /// Dynamics randomisation.
    pub domain_rand: DomainRandConfig,
    /// Exteroception (off: proprioception only).
    pub sensors: SensorConfig,
}

/// `[env.skills]`: what a robot on each kind of tile is asked to do.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SkillConfig {
    /// Forward speed for the jumps (platform, gap, mixed tiles) (m/s). Default [0.6, 1.0].
    pub jump_speed: [f32; 2],
    /// Speed for stairs and crawl (m/s). Default [0.3, 0.8].
    pub traverse_speed: [f32; 2],
    /// Command directions (body frame) for stairs and crawl; the robot is turned so the
    /// direction points across the obstacle. Default forward, backward, left, right.
    pub traverse_directions: Vec<String>,
    /// Heading hold on skill tiles: yaw-rate command = gain x heading error, clipped to
    /// `ang_vel_z` (legged_gym's heading command). Default 0.5.
    pub heading_gain: f32,
}

impl Default for SkillConfig {
    fn default() -> Self {
        Self {
            jump_speed: [0.6, 1.0],
            traverse_speed: [0.3, 0.8],
            traverse_directions: DIRECTIONS.iter().map(|s| s.to_string()).collect(),
            heading_gain: 0.5,
        }
    }
}

/// Command directions in the body frame.
pub const DIRECTIONS: [&str; 4] = ["forward", "backward", "left", "right"];

fn direction(name: &str) -> [f32; 2] {
    match name {
        "forward" => [1.0, 0.0],
        "backward" => [-1.0, 0.0],
        "left" => [0.0, 1.0],
        _ => [0.0, -1.0],
    }
}

/// `[env.domain_rand]`: PIE's randomisation table, drawn per robot at every reset.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DomainRandConfig {
    /// Randomise at all. Default false.
    pub enabled: bool,
    /// Payload added to the torso (kg). Default [-1, 2].
    pub payload_kg: [f32; 2],
    /// Torso centre-of-mass shift, ± this per axis (m). Default 0.05.
    pub com_shift: f32,
    /// Kp multiplier. Default [0.9, 1.1].
    pub kp_scale: [f32; 2],
    /// Kd multiplier. Default [0.9, 1.1].
    pub kd_scale: [f32; 2],
    /// Motor strength (torque limit) multiplier. Default [0.9, 1.1].
    pub motor_strength: [f32; 2],
    /// Friction coefficient against the terrain. Default [0.2, 1.2].
    pub friction: [f32; 2],
    /// Action delay (ms), rounded to physics steps. Default [0, 15].
    pub action_delay_ms: [f32; 2],
    /// Push interval (s); 0 disables pushes. Default 15 (legged_gym).
    pub push_interval_s: f32,
    /// Push: base velocity change up to this in x and y (m/s). Default 1.0.
    pub push_vel: f32,
}

impl Default for DomainRandConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            payload_kg: [-1.0, 2.0],
            com_shift: 0.05,
            kp_scale: [0.9, 1.1],
            kd_scale: [0.9, 1.1],
            motor_strength: [0.9, 1.1],
            friction: [0.2, 1.2],
            action_delay_ms: [0.0, 15.0],
            push_interval_s: 15.0,
            push_vel: 1.0,
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            num_envs: 16,
            episode_length_s: 20.0,
            default_leg_pose: [0.0, -0.65, 1.3],
            action_scale: [0.125, 0.25, 0.25],
            action_clip: 100.0,
            init_height: 0.375,
            reset_joint_noise: 0.1,
            reset_tilt: 0.1,
            reset_lin_vel: 0.2,
            lin_vel_x: [-1.0, 1.0],
            lin_vel_y: [-0.6, 0.6],
            ang_vel_z: [-1.0, 1.0],
            resample_s: 10.0,
            standing_fraction: 0.1,
            min_lin_cmd: 0.2,
            max_tilt_gravity: 0.7,
            only_positive_rewards: true,
            rewards: RewardWeights::default(),
            terrain: TerrainConfig::default(),
            skills: SkillConfig::default(),
            domain_rand: DomainRandConfig::default(),
            sensors: SensorConfig::default(),
        }
    }
}

impl EnvConfig {
    /// The default pose for all 12 joints.
    pub fn default_q(&self) -> [f32; NUM_JOINTS] {
        std::array::from_fn(|j| self.default_leg_pose[j % 3])
    }
    /// The action scale for all 12 joints.
    pub fn scales(&self) -> [f32; NUM_JOINTS] {
        std::array::from_fn(|j| self.action_scale[j % 3])
    }

    /// Checks the nested sections; errors name the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.num_envs == 0 {
            return Err("env.num_envs must be positive".into());
        }
        self.terrain.validate().map_err(|e| format!("env.{e}"))?;
        self.sensors.validate().map_err(|e| format!("env.{e}"))?;
        for d in &self.skills.traverse_directions {
            if !DIRECTIONS.contains(&d.as_str()) {
                return Err(format!(
                    "env.skills.traverse_directions: unknown direction {d:?} (known: {})",
                    DIRECTIONS.join(", ")
                ));
            }
        }
        if self.skills.traverse_directions.is_empty() {
            return Err("env.skills.traverse_directions must not be empty".into());
        }
        Ok(())
    }
}

/// A robot's dynamics for one episode (nominal unless randomised).
#[derive(Debug, Clone, Copy)]
struct Dynamics {
    kp: f32,
    kd: f32,
    strength: f32,
    /// Physics steps a new target waits before it applies.
    delay: u32,
}

/// One robot's sensor buffers.
#[derive(Debug, Clone)]
struct SensorSlot {
    camera: CameraRig,
    cube: Vec<f32>,
    cube_id: u64,
    foot: Vec<f32>,
}

/// Why an episode ended.
pub const TERMINATIONS: [&str; 3] = ["bad_orientation", "base_contact", "time_out"];

/// Per-robot episode bookkeeping.
#[derive(Debug, Clone)]
struct EnvSlot {
    obs: ObsBuilder,
    command: [f32; 3],
    actions: [[f32; NUM_JOINTS]; 3],
    dq_prev: [f32; NUM_JOINTS],
    step: u32,
    ret: f64,
    cmd_timer: u32,
    /// Terrain column (type) and row (level).
    column: usize,
    level: usize,
    /// Where the episode started (world).
    start: Vector,
    /// Heading to hold on skill tiles (None: free omnidirectional walking).
    heading: Option<f32>,
    dynamics: Dynamics,
    /// The PD target in force before the last action (for the action delay).
    prev_target: [f32; NUM_JOINTS],
    push_timer: u32,
    sensors: Option<SensorSlot>,
    /// Per foot: time in the air and on the ground (the air-time and gait terms).
    feet: reward::FeetClock,
    /// The last step's reward terms ([`TERM_NAMES`] order) and, if it ended the episode,
    /// the cause (recordings read them).
    terms: [f32; TERM_NAMES.len()],
    ended: Option<&'static str>,
}

/// What [`VecEnv::step`] returns (flattened row-major arrays).
#[derive(Debug, Clone, Default)]
pub struct StepOut {
    /// `[N, POLICY_OBS_DIM]`.
    pub obs: Vec<f32>,
    /// `[N, PRIVILEGED_OBS_DIM]`.
    pub privileged: Vec<f32>,
    /// `[N]`.
    pub rewards: Vec<f32>,
    /// `[N]` episode ended (any cause).
    pub dones: Vec<u8>,
    /// `[N]` episode ended by time-out.
    pub timeouts: Vec<u8>,
    /// Sensors on: `[N]` the id of the depth frame each robot's policy sees now (unique per
    /// env, repeated while the frame repeats; the frame itself is [`VecEnv::depth_frame`], so
    /// a consumer copies each frame once into its pool).
    pub depth_ids: Vec<u64>,
    /// Sensors on: `[N]` the id of each robot's cube map ([`VecEnv::cube_frame`]).
    pub cube_ids: Vec<u64>,
    /// Sensors on: `[N, 4 g^2]` the privileged foot depth.
    pub foot: Vec<f32>,
}

/// Running sums since the last [`VecEnv::take_log`].
#[derive(Debug, Clone, Default)]
pub struct EnvLog {
    /// Per reward term: sum over robot-steps.
    pub reward_terms: BTreeMap<String, f64>,
    /// Per termination cause: count.
    pub terminations: BTreeMap<String, u32>,
    /// Finished episodes.
    pub episodes: u32,
    /// Sum of finished-episode returns.
    pub return_sum: f64,
    /// Sum of finished-episode lengths (policy steps).
    pub length_sum: f64,
    /// Diagnostics summed over robot-steps (e.g. `lin_vel_error`).
    pub sums: BTreeMap<String, f64>,
    /// Robot-steps counted.
    pub steps: u64,
    /// Per terrain type: sum of the robots' levels over robot-steps.
    pub level_sums: BTreeMap<String, f64>,
    /// Per terrain type: robot-steps in `level_sums`.
    pub level_steps: BTreeMap<String, u64>,
    /// Curriculum moves: `promoted`, `demoted`, and per type `<type>.promoted`, ...
    pub curriculum: BTreeMap<String, u32>,
}

/// The configured ray backend over the terrain (borrowing only the fields it reads, so the
/// caller may still write its other fields).
fn scene<'a>(rays: &'a Option<TerrainRays>, cfg: &SensorConfig, world: &'a World) -> RayScene<'a> {
    match (rays, cfg.backend.as_str()) {
        (Some(t), "terrain_bvh") => RayScene::Terrain(t),
        _ => RayScene::pipeline(&world.physics),
    }
}

/// `a` wrapped to (-pi, pi].
fn wrap_angle(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    a - t * ((a + std::f32::consts::PI) / t).floor()
}

/// N Lite3 robots and their task.
pub struct VecEnv {
    /// The physics world.
    pub world: World,
    /// Task settings.
    pub cfg: EnvConfig,
    slots: Vec<EnvSlot>,
    rng: StdRng,
    log: EnvLog,
    default_q: [f32; NUM_JOINTS],
    scales: [f32; NUM_JOINTS],
    max_steps: u32,
    control_dt: f32,
    terrain: Option<Terrain>,
    /// The `terrain_bvh` ray backend's scene (sensors on).
    rays: Option<TerrainRays>,
    frame_seq: u64,
    refresh_steps: u32,
    /// Where this env's time went since it was built.
    pub times: EnvTimes,
}

/// Seconds an env spent stepping the physics and rendering the sensors since it was built
/// (the actors report them per chunk and to the metrics endpoint).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EnvTimes {
    /// The physics substeps (`sim.decimation` per step) with the drive law.
    pub physics_s: f64,
    /// Depth camera, cube map and foot depth, noise included.
    pub sensing_s: f64,
}

impl VecEnv {
    /// Builds `cfg.num_envs` robots (and the terrain grid if enabled) and resets them all.
    pub fn new(model: &RobotModel, sim: &SimConfig, cfg: &EnvConfig, seed: u64) -> Self {
        let mut world = World::new(model, cfg.num_envs, sim);
        let terrain = cfg.terrain.enabled.then(|| Terrain::build(&cfg.terrain));
        if let Some(t) = &terrain {
            world.add_terrain(t);
        }
        world.refresh_queries();
        let default_q = cfg.default_q();
        let control_dt = sim.dt * sim.decimation as f32;
        let mut rng = StdRng::seed_from_u64(seed);
        let columns = cfg.terrain.types.len();
        let top_start = cfg.terrain.start_level_max.min(cfg.terrain.num_levels.saturating_sub(1));
        let nominal = Dynamics { kp: sim.kp, kd: sim.kd, strength: 1.0, delay: 0 };
        let slots = (0..cfg.num_envs)
            .map(|r| EnvSlot {
                obs: ObsBuilder::new(default_q, DEFAULT_SCALES),
                command: [0.0; 3],
                actions: [[0.0; NUM_JOINTS]; 3],
                dq_prev: [0.0; NUM_JOINTS],
                step: 0,
                ret: 0.0,
                cmd_timer: 0,
                column: r % columns,
                level: if terrain.is_some() { rng.random_range(0..=top_start) } else { 0 },
                start: Vector::ZERO,
                heading: None,
                dynamics: nominal,
                prev_target: default_q,
                feet: reward::FeetClock::standing(),
                terms: [0.0; TERM_NAMES.len()],
                ended: None,
                push_timer: 0,
                sensors: cfg.sensors.enabled.then(|| SensorSlot {
                    camera: CameraRig::nominal(&cfg.sensors.depth),
                    cube: vec![0.0; 5 * cfg.sensors.cube.resolution.pow(2)],
                    cube_id: 0,
                    foot: vec![0.0; cfg.sensors.foot.len()],
                }),
            })
            .collect();
        let refresh_steps =
            ((1.0 / cfg.sensors.depth.refresh_hz) / control_dt).round().max(1.0) as u32;
        let rays = cfg.sensors.enabled.then(|| match &terrain {
            Some(t) => TerrainRays::from_terrain(t),
            None => TerrainRays::new([], 0.0),
        });
        let mut env = Self {
            world,
            cfg: cfg.clone(),
            slots,
            rng,
            log: EnvLog::default(),
            default_q,
            scales: cfg.scales(),
            max_steps: (cfg.episode_length_s / control_dt).round() as u32,
            control_dt,
            terrain,
            rays,
            frame_seq: 0,
            refresh_steps,
            times: EnvTimes::default(),
        };
        for r in 0..cfg.num_envs {
            env.reset(r);
        }
        // Random initial episode progress spreads the time-outs (rsl_rl's init_at_random_ep_len).
        for r in 0..cfg.num_envs {
            env.slots[r].step = env.rng.random_range(0..env.max_steps.max(1));
        }
        env
    }

    /// The terrain grid, if enabled.
    pub fn terrain(&self) -> Option<&Terrain> {
        self.terrain.as_ref()
    }

    /// Sensors on: robot `r`'s current depth frame (`[H, W]`, metres, 0 invalid) and its id.
    pub fn depth_frame(&self, r: usize) -> Option<(u64, &[f32])> {
        self.slots[r].sensors.as_ref().map(|s| s.camera.delivered())
    }

    /// Sensors on: robot `r`'s current cube map (`[5, S, S]`, faces as
    /// `sensors::CUBE_FACES`) and its id.
    pub fn cube_frame(&self, r: usize) -> Option<(u64, &[f32])> {
        self.slots[r].sensors.as_ref().map(|s| (s.cube_id, &s.cube[..]))
    }

    /// What the sensors cast rays against (the configured backend; the terrain BVH is only
    /// there with the sensors on).
    pub fn ray_scene(&self) -> RayScene<'_> {
        scene(&self.rays, &self.cfg.sensors, &self.world)
    }

    /// Robot `r`'s terrain (column, level).
    pub fn tile_of(&self, r: usize) -> (usize, usize) {
        (self.slots[r].column, self.slots[r].level)
    }

    /// Places robot `r` at `pos` / `rot` with joints `q`, at rest, and re-renders its sensors
    /// (rendering, evaluation and tests).
    pub fn place(&mut self, r: usize, pos: Vector, rot: Rotation, q: &[f32; NUM_JOINTS]) {
        self.world.teleport(r, pos, rot, q, Vector::ZERO, Vector::ZERO);
        if self.slots[r].sensors.is_some() {
            self.sense(r, true);
        }
    }

    /// Puts robot `r` on level `level` of its column (tests and evaluation); applies at its
    /// next reset.
    pub fn set_level(&mut self, r: usize, level: usize) {
        self.slots[r].level = level;
    }

    /// Starts a new episode for robot `r` now (evaluation: after [`VecEnv::set_level`], and
    /// at step 0 instead of the random initial progress training spreads time-outs with).
    pub fn restart(&mut self, r: usize) {
        self.reset(r);
    }

    /// Number of robots.
    pub fn num_envs(&self) -> usize {
        self.slots.len()
    }

    /// Policy period in seconds.
    pub fn control_dt(&self) -> f32 {
        self.control_dt
    }

    fn sample_command(&mut self) -> [f32; 3] {
        let c = &self.cfg;
        if self.rng.random::<f32>() < c.standing_fraction {
            return [0.0; 3];
        }
        let u = |rng: &mut StdRng, r: [f32; 2]| {
            if r[1] > r[0] { rng.random_range(r[0]..r[1]) } else { r[0] }
        };
        let mut cmd = [
            u(&mut self.rng, c.lin_vel_x),
            u(&mut self.rng, c.lin_vel_y),
            u(&mut self.rng, c.ang_vel_z),
        ];
        if (cmd[0] * cmd[0] + cmd[1] * cmd[1]).sqrt() < c.min_lin_cmd {
            cmd[0] = 0.0;
            cmd[1] = 0.0;
        }
        cmd
    }

    /// Where robot `r` starts its next episode: base position, yaw, command and heading.
    fn placement(&mut self, r: usize) -> (Vector, f32, [f32; 3], Option<f32>) {
        let free_yaw = self.rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        let Some(t) = &self.terrain else {
            let cmd = self.sample_command();
            return (
                self.world.robots[r].origin + Vector::new(0.0, 0.0, self.cfg.init_height),
                free_yaw,
                cmd,
                None,
            );
        };
        let tc = &self.cfg.terrain;
        let tile = t.tile(self.slots[r].level, self.slots[r].column);
        let [x, y, z] = tile.spawn(tc);
        let dy = self.rng.random_range(-1.0..=1.0) * (tc.tile_width / 2.0 - 0.5).max(0.0);
        let pos = Vector::new(x, y + dy, z + self.cfg.init_height);
        let sk = self.cfg.skills.clone();
        let u = |rng: &mut StdRng, r: [f32; 2]| {
            if r[1] > r[0] { rng.random_range(r[0]..r[1]) } else { r[0] }
        };
        match tile.kind.as_str() {
            "flat" | "rough" => {
                let cmd = self.sample_command();
                (pos, free_yaw, cmd, None)
            }
            "platform" | "gap" | "mixed" => {
                let v = u(&mut self.rng, sk.jump_speed);
                (pos, 0.0, [v, 0.0, 0.0], Some(0.0))
            }
            _ => {
                let d = direction(
                    &sk.traverse_directions[self.rng.random_range(0..sk.traverse_directions.len())],
                );
                let v = u(&mut self.rng, sk.traverse_speed);
                // Turn the robot so that its commanded body direction points along +x.
                let yaw = -d[1].atan2(d[0]);
                (pos, yaw, [v * d[0], v * d[1], 0.0], Some(yaw))
            }
        }
    }

    /// Draws robot `r`'s dynamics for an episode and applies the body parts of it.
    fn randomise(&mut self, r: usize) -> Dynamics {
        let dr = self.cfg.domain_rand.clone();
        let sim = &self.world.cfg;
        if !dr.enabled {
            return Dynamics { kp: sim.kp, kd: sim.kd, strength: 1.0, delay: 0 };
        }
        let u = |rng: &mut StdRng, r: [f32; 2]| {
            if r[1] > r[0] { rng.random_range(r[0]..=r[1]) } else { r[0] }
        };
        let (kp, kd) =
            (sim.kp * u(&mut self.rng, dr.kp_scale), sim.kd * u(&mut self.rng, dr.kd_scale));
        let strength = u(&mut self.rng, dr.motor_strength);
        let delay = (u(&mut self.rng, dr.action_delay_ms) / 1000.0 / sim.dt).round() as u32;
        let payload = u(&mut self.rng, dr.payload_kg);
        let c = dr.com_shift;
        let com = Vector::new(
            u(&mut self.rng, [-c, c]),
            u(&mut self.rng, [-c, c]),
            u(&mut self.rng, [-c, c]),
        );
        let friction = u(&mut self.rng, dr.friction);
        self.world.set_payload(r, payload, com);
        self.world.set_friction(r, friction);
        Dynamics { kp, kd, strength, delay: delay.min(self.world.cfg.decimation) }
    }

    /// Legged_gym's terrain curriculum, judged by the obstacle: up a level when the robot
    /// ended the episode past the tile's goal (it crossed the obstacle in the commanded
    /// direction; walking tiles: more than half a tile from the start), down on a clear
    /// failure (a fall short of the goal, or less than half the way there); past the top
    /// level to a random level.
    fn update_curriculum(&mut self, r: usize, fell: bool) {
        let Some(t) = &self.terrain else { return };
        let tc = &self.cfg.terrain;
        let s = &self.slots[r];
        let tile = t.tile(s.level, s.column);
        let pos = self.world.base_pose(r).translation;
        let (promote, demote) = match tile.feature {
            Feature::None | Feature::Rough(_) => {
                let dist = ((pos.x - s.start.x).powi(2) + (pos.y - s.start.y).powi(2)).sqrt();
                let speed = (s.command[0].powi(2) + s.command[1].powi(2)).sqrt();
                let expected = speed * s.step as f32 * self.control_dt;
                let promote = !fell && dist > tc.tile_length / 2.0;
                (promote, !promote && (fell || dist < 0.5 * expected))
            }
            _ => {
                let local_x = pos.x - tile.origin[0];
                let promote = local_x >= tile.goal_x;
                let halfway = tc.spawn_x + 0.5 * (tile.goal_x - tc.spawn_x);
                (promote, !promote && (fell || local_x < halfway))
            }
        };
        let kind = tile.kind.clone();
        let levels = tc.num_levels;
        let level = s.level;
        let next = if promote {
            if level + 1 >= levels { self.rng.random_range(0..levels) } else { level + 1 }
        } else if demote {
            level.saturating_sub(1)
        } else {
            level
        };
        self.slots[r].level = next;
        for (what, yes) in [("promoted", promote), ("demoted", demote)] {
            if yes {
                *self.log.curriculum.entry(what.into()).or_default() += 1;
                *self.log.curriculum.entry(format!("{kind}.{what}")).or_default() += 1;
            }
        }
    }

    fn reset(&mut self, r: usize) {
        let c = self.cfg.clone();
        let mut q = self.default_q;
        for (j, qj) in q.iter_mut().enumerate() {
            let spec = &self.world.joints[j];
            *qj = (*qj + self.rng.random_range(-1.0..=1.0) * c.reset_joint_noise)
                .clamp(spec.lower, spec.upper);
        }
        let (pos, yaw, command, heading) = self.placement(r);
        let roll = self.rng.random_range(-1.0..=1.0) * c.reset_tilt;
        let pitch = self.rng.random_range(-1.0..=1.0) * c.reset_tilt;
        let rot = Rotation::from_rotation_z(yaw)
            * Rotation::from_rotation_y(pitch)
            * Rotation::from_rotation_x(roll);
        let v = Vector::new(
            self.rng.random_range(-1.0..=1.0) * c.reset_lin_vel,
            self.rng.random_range(-1.0..=1.0) * c.reset_lin_vel,
            0.0,
        );
        self.world.teleport(r, pos, rot, &q, v, Vector::ZERO);
        let dynamics = self.randomise(r);
        let p = self.proprio(r);
        let s = &mut self.slots[r];
        s.command = command;
        s.heading = heading;
        s.start = pos;
        s.dynamics = dynamics;
        s.prev_target = q;
        s.push_timer = 0;
        s.actions = [[0.0; NUM_JOINTS]; 3];
        s.step = 0;
        s.ret = 0.0;
        s.cmd_timer = 0;
        s.dq_prev = p.dq;
        s.feet = reward::FeetClock::standing();
        let f = s.obs.frame(&p, s.command, &s.actions[0]);
        s.obs.reset(&f);
        if let Some(ss) = &mut self.slots[r].sensors {
            ss.camera = CameraRig::sample(&c.sensors.depth, c.domain_rand.enabled, &mut self.rng);
            self.sense(r, true);
        }
    }

    /// Renders robot `r`'s sensors: at a refresh tick (every `refresh_steps`, staggered by
    /// robot; always at a reset) a new camera frame and cube map, every step the foot depth,
    /// then delivers the camera frame that is old enough.
    fn sense(&mut self, r: usize, reset: bool) {
        if self.slots[r].sensors.is_none() {
            return;
        }
        let t0 = Instant::now();
        self.render_sensors(r, reset);
        self.times.sensing_s += t0.elapsed().as_secs_f64();
    }

    fn render_sensors(&mut self, r: usize, reset: bool) {
        let base = self.world.base_pose(r);
        let feet = self.world.feet_positions(r);
        let step = self.slots[r].step;
        let refresh = reset || (step + r as u32) % self.refresh_steps == 0;
        let now = step as f64 * self.control_dt as f64;
        let cfg = &self.cfg.sensors;
        let qp = scene(&self.rays, cfg, &self.world);
        let fwd = base.rotation * Vector::X;
        let yaw = fwd.y.atan2(fwd.x);
        let Some(ss) = self.slots[r].sensors.as_mut() else { return };
        if reset {
            ss.camera.clear();
        }
        if refresh {
            self.frame_seq += 1;
            ss.camera.capture(&qp, base, now, self.frame_seq, &cfg.depth, &mut self.rng);
            sensors::render_cube(&qp, base.translation, yaw, &cfg.cube, &mut ss.cube);
            ss.cube_id = self.frame_seq;
        }
        sensors::foot_depth(&qp, &feet, yaw, &cfg.foot, &mut ss.foot);
        ss.camera.deliver(now, cfg.depth.latency_s);
    }

    fn proprio(&self, r: usize) -> Proprio {
        let st = self.world.state(r);
        let inv = st.rot.inverse();
        let w = inv * st.angvel;
        Proprio {
            ang_vel_b: [w.x, w.y, w.z],
            gravity_b: gravity_in_body([st.rot.x, st.rot.y, st.rot.z, st.rot.w]),
            q: st.q,
            dq: st.dq,
        }
    }

    /// Writes the current observations of every robot (used at start and after steps).
    pub fn observe(&self) -> StepOut {
        let n = self.num_envs();
        let mut out = StepOut {
            obs: Vec::with_capacity(n * POLICY_OBS_DIM),
            privileged: Vec::with_capacity(n * PRIVILEGED_OBS_DIM),
            ..Default::default()
        };
        for r in 0..n {
            self.write_obs(r, &mut out);
        }
        out
    }

    fn write_obs(&self, r: usize, out: &mut StepOut) {
        let s = &self.slots[r];
        out.obs.extend_from_slice(s.obs.policy_input());
        out.privileged.extend_from_slice(s.obs.latest());
        let v = self.world.base_lin_vel_body(r);
        out.privileged.extend_from_slice(&[v.x, v.y, v.z]);
        if let Some(ss) = &s.sensors {
            out.depth_ids.push(ss.camera.delivered().0);
            out.cube_ids.push(ss.cube_id);
            out.foot.extend_from_slice(&ss.foot);
        }
    }

    /// Applies `actions` (`[N, 12]`, raw policy outputs), steps the physics `decimation`
    /// times, computes rewards and terminations, and resets finished robots.
    pub fn step(&mut self, actions: &[f32]) -> StepOut {
        let n = self.num_envs();
        assert_eq!(actions.len(), n * NUM_JOINTS, "actions must be [N, 12]");
        let mut targets = Vec::with_capacity(n);
        for r in 0..n {
            let a: [f32; NUM_JOINTS] = std::array::from_fn(|j| {
                let x = actions[r * NUM_JOINTS + j];
                if x.is_finite() {
                    x.clamp(-self.cfg.action_clip, self.cfg.action_clip)
                } else {
                    0.0
                }
            });
            let s = &mut self.slots[r];
            s.actions = [a, s.actions[0], s.actions[1]];
            let target: [f32; NUM_JOINTS] =
                std::array::from_fn(|j| self.default_q[j] + self.scales[j] * a[j]);
            targets.push(target);
        }
        let t_physics = Instant::now();
        for k in 0..self.world.cfg.decimation {
            for r in 0..n {
                let d = self.slots[r].dynamics;
                // The action delay: the previous target holds for the first `delay` substeps.
                if k == 0 || k == d.delay {
                    let t = if k < d.delay { self.slots[r].prev_target } else { targets[r] };
                    self.world.set_targets(
                        r,
                        &t,
                        &[d.kp; NUM_JOINTS],
                        &[d.kd; NUM_JOINTS],
                        d.strength,
                    );
                }
            }
            self.world.step_physics();
        }
        self.times.physics_s += t_physics.elapsed().as_secs_f64();
        for (r, t) in targets.into_iter().enumerate() {
            self.slots[r].prev_target = t;
        }
        self.push_robots();
        let mut out = StepOut {
            obs: Vec::with_capacity(n * POLICY_OBS_DIM),
            privileged: Vec::with_capacity(n * PRIVILEGED_OBS_DIM),
            rewards: vec![0.0; n],
            dones: vec![0; n],
            timeouts: vec![0; n],
            ..Default::default()
        };
        let weights = self.cfg.rewards.clone();
        for r in 0..n {
            let st = self.world.state(r);
            let inv = st.rot.inverse();
            let v = inv * st.linvel;
            let w = inv * st.angvel;
            let g = gravity_in_body([st.rot.x, st.rot.y, st.rot.z, st.rot.w]);
            let s = &self.slots[r];
            let acc: [f32; NUM_JOINTS] =
                std::array::from_fn(|j| (st.dq[j] - s.dq_prev[j]) / self.control_dt);
            let torques = self.world.pd_torques_at(r, &st.q, &st.dq);
            let h = &self.world.robots[r];
            // Non-foot bodies (not colliders: a shank has two) touching the terrain.
            let mut touching: Vec<_> = h
                .limbs
                .iter()
                .chain(&h.torso)
                .filter(|&&c| self.world.touches_ground(c))
                .filter_map(|&c| self.world.physics.colliders[c].parent())
                .collect();
            touching.sort_unstable_by_key(|h| h.into_raw_parts());
            touching.dedup();
            let collisions = touching.len() as u32;
            let base_contact = h.torso.iter().any(|&c| self.world.touches_ground(c));
            let contact: [bool; 4] = std::array::from_fn(|k| self.world.touches_ground(h.feet[k]));
            let s = &mut self.slots[r];
            let air = s.feet.step(contact, self.control_dt, weights.feet_air_time_threshold);
            let gait = if weights.feet_gait != 0.0 {
                s.feet.trot(weights.feet_gait_std, weights.feet_gait_max_err)
            } else {
                0.0
            };
            let s = &self.slots[r];
            let height = st.pos.z - s.start.z + self.cfg.init_height;
            let inputs = RewardInputs {
                command: s.command,
                lin_vel_b: [v.x, v.y, v.z],
                ang_vel_b: [w.x, w.y, w.z],
                gravity_b: g,
                joint_acc: &acc,
                joint_vel: &st.dq,
                torques: &torques,
                actions: [&s.actions[0], &s.actions[1], &s.actions[2]],
                collisions,
                feet_air_time: air,
                feet_gait: gait,
                base_height: height,
            };
            let terms = reward::terms(&inputs, &weights, self.control_dt);
            let mut total: f32 = terms.iter().sum();
            if self.cfg.only_positive_rewards {
                total = total.max(0.0);
            }
            for (name, t) in TERM_NAMES.iter().zip(terms) {
                *self.log.reward_terms.entry((*name).to_string()).or_default() += t as f64;
            }
            let err = ((s.command[0] - v.x).powi(2) + (s.command[1] - v.y).powi(2)).sqrt();
            *self.log.sums.entry("lin_vel_error".into()).or_default() += err as f64;
            *self.log.sums.entry("ang_vel_error".into()).or_default() +=
                (s.command[2] - w.z).abs() as f64;
            self.slots[r].terms = terms;
            let s = &self.slots[r];
            *self.log.sums.entry("base_height".into()).or_default() += height as f64;
            if let Some(t) = &self.terrain {
                let kind = &t.cfg.types[s.column];
                *self.log.level_sums.entry(kind.clone()).or_default() += s.level as f64;
                *self.log.level_steps.entry(kind.clone()).or_default() += 1;
            }
            self.log.steps += 1;

            let bad_orientation = g[2] > 0.0
                || g[0].abs() > self.cfg.max_tilt_gravity
                || g[1].abs() > self.cfg.max_tilt_gravity;
            let slot = &mut self.slots[r];
            slot.step += 1;
            slot.cmd_timer += 1;
            slot.ret += total as f64;
            slot.dq_prev = st.dq;
            let time_out = slot.step >= self.max_steps;
            out.rewards[r] = total;
            slot.ended = None;
            let cause = if bad_orientation {
                Some(TERMINATIONS[0])
            } else if base_contact {
                Some(TERMINATIONS[1])
            } else if time_out {
                Some(TERMINATIONS[2])
            } else {
                None
            };
            if let Some(cause) = cause {
                slot.ended = Some(cause);
                out.dones[r] = 1;
                out.timeouts[r] = (cause == TERMINATIONS[2]) as u8;
                *self.log.terminations.entry(cause.to_string()).or_default() += 1;
                self.log.episodes += 1;
                self.log.return_sum += slot.ret;
                self.log.length_sum += slot.step as f64;
                self.update_curriculum(r, cause != TERMINATIONS[2]);
                self.reset(r);
            } else {
                if slot.cmd_timer as f32 * self.control_dt >= self.cfg.resample_s {
                    slot.cmd_timer = 0;
                    // Skill tiles keep their command; free walking draws a new one.
                    if slot.heading.is_none() {
                        let c = self.sample_command();
                        self.slots[r].command = c;
                    }
                }
                if let Some(target) = self.slots[r].heading {
                    let fwd = st.rot * Vector::X;
                    let err = wrap_angle(target - fwd.y.atan2(fwd.x));
                    let [lo, hi] = self.cfg.ang_vel_z;
                    self.slots[r].command[2] =
                        (self.cfg.skills.heading_gain * err).clamp(lo.min(hi), hi.max(lo));
                }
                self.sense(r, false);
                let p = Proprio { ang_vel_b: [w.x, w.y, w.z], gravity_b: g, q: st.q, dq: st.dq };
                let slot = &mut self.slots[r];
                let f = slot.obs.frame(&p, slot.command, &slot.actions[0]);
                slot.obs.push(&f);
            }
            self.write_obs(r, &mut out);
        }
        out
    }

    /// Pushes: every `push_interval_s` a random base velocity change (domain randomisation).
    fn push_robots(&mut self) {
        let dr = &self.cfg.domain_rand;
        if !dr.enabled || dr.push_interval_s <= 0.0 {
            return;
        }
        let every = (dr.push_interval_s / self.control_dt).round().max(1.0) as u32;
        let v = dr.push_vel;
        for r in 0..self.num_envs() {
            self.slots[r].push_timer += 1;
            if self.slots[r].push_timer >= every {
                self.slots[r].push_timer = 0;
                let dv =
                    Vector::new(self.rng.random_range(-v..=v), self.rng.random_range(-v..=v), 0.0);
                self.world.push(r, dv);
            }
        }
    }

    /// Returns and clears the log since the last call.
    pub fn take_log(&mut self) -> EnvLog {
        std::mem::take(&mut self.log)
    }

    /// Robot `r`'s last step: its reward terms (weighted, x dt) by name, and the cause if the
    /// step ended its episode (recordings).
    pub fn last_step(
        &self,
        r: usize,
    ) -> (impl Iterator<Item = (&'static str, f32)> + '_, Option<&'static str>) {
        let s = &self.slots[r];
        (TERM_NAMES.iter().copied().zip(s.terms.iter().copied()), s.ended)
    }

    /// Robot `r`'s velocity command (v_x, v_y, yaw rate).
    pub fn command(&self, r: usize) -> [f32; 3] {
        self.slots[r].command
    }

    /// Robot `r`'s last action (clipped policy output) and the joint targets made from it.
    pub fn last_action(&self, r: usize) -> ([f32; NUM_JOINTS], [f32; NUM_JOINTS]) {
        (self.slots[r].actions[0], self.slots[r].prev_target)
    }

    /// Sets robot `r`'s command (tests and evaluation).
    pub fn set_command(&mut self, r: usize, command: [f32; 3]) {
        self.slots[r].command = command;
        self.slots[r].cmd_timer = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(n: usize) -> VecEnv {
        let cfg = EnvConfig { num_envs: n, ..Default::default() };
        VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 7)
    }

    #[test]
    fn shapes_and_zero_action_stands() {
        let mut e = env(3);
        let o = e.observe();
        assert_eq!(o.obs.len(), 3 * POLICY_OBS_DIM);
        assert_eq!(o.privileged.len(), 3 * PRIVILEGED_OBS_DIM);
        let mut falls = 0;
        for _ in 0..100 {
            let s = e.step(&[0.0; 36]);
            assert!(s.obs.iter().chain(&s.privileged).all(|x| x.is_finite()));
            falls += s.dones.iter().zip(&s.timeouts).filter(|(d, t)| **d == 1 && **t == 0).count();
        }
        assert_eq!(falls, 0, "holding the default pose must not fall");
        let log = e.take_log();
        assert_eq!(log.steps, 300);
        assert!(log.reward_terms.contains_key("tracking_lin_vel"));
        eprintln!("zero-action log {:?}", log.reward_terms);
    }

    #[test]
    fn wild_actions_terminate_and_reset() {
        let mut e = env(2);
        let mut ended = 0;
        for k in 0..300 {
            let a: Vec<f32> =
                (0..24).map(|j| if (k / 10 + j) % 2 == 0 { 8.0 } else { -8.0 }).collect();
            let s = e.step(&a);
            ended += s.dones.iter().map(|&d| d as usize).sum::<usize>();
        }
        assert!(ended > 0, "flailing should end an episode");
        assert!(e.take_log().episodes as usize == ended);
    }

    fn terrain_env(types: &[&str], n: usize, sensors: bool) -> VecEnv {
        let mut cfg = EnvConfig { num_envs: n, ..Default::default() };
        cfg.terrain = TerrainConfig {
            enabled: true,
            types: types.iter().map(|s| s.to_string()).collect(),
            num_levels: 5,
            start_level_max: 2,
            ..Default::default()
        };
        cfg.sensors.enabled = sensors;
        VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 11)
    }

    #[test]
    fn robot_that_crosses_is_promoted_one_that_falls_is_demoted() {
        let mut e = terrain_env(&["stairs_up"], 2, false);
        for r in 0..2 {
            e.set_level(r, 2);
            e.reset(r);
        }
        let tile = e.terrain().unwrap().tile(2, 0).clone();
        // Robot 0 has walked across the obstacle and stands past the goal when time runs out.
        let q = e.default_q;
        let top = tile
            .boxes
            .iter()
            .filter(|b| b.x_range()[0] - tile.origin[0] > tile.goal_x - 0.01)
            .map(|b| b.top())
            .fold(0.0, f32::max);
        let past =
            Vector::new(tile.origin[0] + tile.goal_x + 0.3, tile.origin[1] + 2.0, top + 0.34);
        let yaw = Rotation::from_rotation_z(e.slots[0].heading.unwrap());
        e.world.teleport(0, past, yaw, &q, Vector::ZERO, Vector::ZERO);
        e.slots[0].step = e.max_steps - 1;
        // Robot 1 falls over at the start.
        let start = e.slots[1].start;
        e.world.teleport(1, start, Rotation::from_rotation_x(3.0), &q, Vector::ZERO, Vector::ZERO);
        let out = e.step(&[0.0; 24]);
        assert_eq!((out.dones[0], out.timeouts[0]), (1, 1));
        assert_eq!((out.dones[1], out.timeouts[1]), (1, 0));
        assert_eq!(e.tile_of(0), (0, 3), "crossed: promoted");
        assert_eq!(e.tile_of(1), (0, 1), "fell: demoted");
        let log = e.take_log();
        assert_eq!(log.curriculum.get("promoted"), Some(&1));
        assert_eq!(log.curriculum.get("stairs_up.demoted"), Some(&1));
        assert!(log.level_steps["stairs_up"] == 2);
        // Past the top level: a random level.
        e.set_level(0, 4);
        e.update_curriculum(0, false);
        assert!(e.tile_of(0).1 < 5);
    }

    #[test]
    fn skill_commands_point_across_the_obstacle() {
        let mut e = terrain_env(&["stairs_up", "overhang", "gap", "flat"], 16, false);
        let mut lateral = 0;
        for _ in 0..3 {
            for r in 0..16 {
                e.reset(r);
                let s = &e.slots[r];
                let kind = &e.cfg.terrain.types[s.column];
                let st = e.world.state(r);
                let fwd = st.rot * Vector::X;
                let yaw = fwd.y.atan2(fwd.x);
                let (c, sn) = (yaw.cos(), yaw.sin());
                let world =
                    [s.command[0] * c - s.command[1] * sn, s.command[0] * sn + s.command[1] * c];
                match kind.as_str() {
                    "flat" => assert!(s.heading.is_none()),
                    _ => {
                        let speed = (world[0].powi(2) + world[1].powi(2)).sqrt();
                        assert!(
                            world[0] > 0.9 * speed && speed > 0.2,
                            "{kind}: command {:?} at yaw {yaw} goes {world:?}",
                            s.command
                        );
                        if kind == "gap" {
                            assert!(s.command[0] > 0.0 && s.command[1] == 0.0, "jumps are forward");
                        }
                        lateral += (s.command[1] != 0.0) as usize;
                    }
                }
            }
        }
        assert!(lateral > 0, "stairs and crawl get lateral commands too");
    }

    #[test]
    fn sensors_ride_along_at_ten_hertz() {
        let mut e = terrain_env(&["platform"], 2, true);
        let (h, w) = (24, 32);
        let mut ids = Vec::new();
        for _ in 0..12 {
            let out = e.step(&[0.0; 24]);
            assert_eq!(out.foot.len(), 2 * 36);
            assert!(out.foot.iter().all(|x| x.is_finite()));
            for r in 0..2 {
                let (id, depth) = e.depth_frame(r).unwrap();
                assert_eq!(id, out.depth_ids[r]);
                assert_eq!(depth.len(), h * w);
                let (cid, cube) = e.cube_frame(r).unwrap();
                assert_eq!(cid, out.cube_ids[r]);
                assert_eq!(cube.len(), 5 * 24 * 24);
                assert!(depth.iter().chain(cube).all(|x| x.is_finite()));
            }
            ids.push(out.depth_ids[0]);
        }
        let changes = ids.windows(2).filter(|p| p[0] != p[1]).count();
        assert!((1..=3).contains(&changes), "a new frame every 5 policy steps: {ids:?}");
        // Standing on the floor: the feet see the ground just below.
        let out = e.observe();
        assert!(out.foot[..36].iter().filter(|&&d| d < 0.1).count() > 18, "{:?}", &out.foot[..36]);
    }

    #[test]
    fn domain_randomisation_stays_stable() {
        let mut cfg = EnvConfig { num_envs: 4, ..Default::default() };
        cfg.domain_rand.enabled = true;
        cfg.domain_rand.push_interval_s = 0.2;
        let mut e = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 5);
        let delays: Vec<u32> = e.slots.iter().map(|s| s.dynamics.delay).collect();
        let most = (0.015 / SimConfig::default().dt).round() as u32;
        assert!(delays.iter().all(|&d| d <= most), "0-15 ms is 0-{most} physics steps: {delays:?}");
        let kps: Vec<f32> = e.slots.iter().map(|s| s.dynamics.kp).collect();
        assert!(
            kps.iter().all(|&k| (27.0..=33.0).contains(&k)) && kps.windows(2).any(|p| p[0] != p[1]),
            "{kps:?}"
        );
        for _ in 0..50 {
            let out = e.step(&[0.0; 48]);
            assert!(out.obs.iter().all(|x| x.is_finite()));
        }
    }

    #[test]
    fn ray_backends_agree_on_the_grid() {
        let e = terrain_env(&["stairs_down", "gap", "overhang", "rough", "platform"], 2, true);
        let (bvh, pipeline) = (e.ray_scene(), RayScene::pipeline(&e.world.physics));
        let mut rng = StdRng::seed_from_u64(9);
        let (mut diff, mut into_holes) = (0, 0);
        for _ in 0..20_000 {
            // Origins over the tiles (some inside pits and gaps), directions anywhere.
            let o = Vector::new(
                rng.random_range(-1.0..42.0),
                rng.random_range(-1.0..21.0),
                rng.random_range(-1.0..1.5),
            );
            let d = Vector::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let ray = rapier3d::prelude::Ray::new(o, d);
            let (a, b) = (bvh.cast(&ray, 3.0), pipeline.cast(&ray, 3.0));
            diff += ((a - b).abs() > 1e-3) as usize;
            into_holes += (a < 3.0 && o.z + d.z * a < -0.01) as usize;
        }
        assert!(into_holes > 100, "the sample reaches below the floor: {into_holes}");
        assert_eq!(diff, 0, "the terrain BVH and rapier's query pipeline disagree");

        // Bundles (what the sensors cast) give the times of the rays one by one: coherent
        // fans like a camera's, scattered rays, and straight-down rays like the feet's, some
        // of them starting inside boxes, in pits or exactly on a box face.
        let (mut worst, mut hits) = (0.0f32, 0);
        for b in 0..300 {
            let o = Vector::new(
                rng.random_range(-1.0..42.0),
                rng.random_range(-1.0..21.0),
                rng.random_range(-1.0..1.5),
            );
            let mean = Vector::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..0.5),
            );
            let n = rng.random_range(1..150);
            let mut rays = sensors::Rays::default();
            for k in 0..n {
                let jitter = if b % 3 == 0 { 1.0 } else { 0.2 };
                let d = mean
                    + Vector::new(
                        rng.random_range(-jitter..jitter),
                        rng.random_range(-jitter..jitter),
                        rng.random_range(-jitter..jitter),
                    );
                match b % 5 {
                    4 => rays.push(o + Vector::new(0.05 * k as f32, 0.0, 0.0), -Vector::Z),
                    3 => rays.push(Vector::new(o.x, o.y, 0.0), d),
                    _ => rays.push(o, d),
                }
            }
            let mut got = vec![0.0; n];
            bvh.cast_bundle(&rays, 3.0, &mut got);
            for (i, &t) in got.iter().enumerate() {
                let want = bvh.cast(&rays.get(i), 3.0);
                worst = worst.max((t - want).abs());
                hits += (want < 3.0) as usize;
            }
        }
        assert!(hits > 5_000, "the bundles hit things: {hits}");
        assert!(worst < 1e-4, "a bundle's times differ from the single rays' by {worst}");
    }
}
