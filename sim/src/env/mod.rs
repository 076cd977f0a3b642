//! The vectorised Lite3 environment, on rsl_rl's contract.
//!
//! [`VecEnv::step`] takes `[N, 12]` raw actions and returns `[N, POLICY_OBS_DIM]`
//! observations, `[N, PRIVILEGED_OBS_DIM]` privileged observations, `[N]` rewards, dones
//! and time-outs; finished robots are reset inside the step, so the returned observation of
//! a done robot is the first one of its next episode. Observations come from
//! `gallop_proto::obs`, the builder the robot uses. Logged per step: every reward term,
//! terminations by cause, finished-episode returns and lengths, curriculum levels.
//!
//! With `[env.terrain]` on, each robot lives on a tile of the curriculum grid (its column
//! fixed, its row its level), gets its skill's command (jumps forward; stairs and crawl
//! forward, lateral or backward, turned so the command points across the obstacle; walking
//! omnidirectional), and moves a level up or down at each episode end (legged_gym's rule,
//! judged by whether it crossed the obstacle). `[env.domain_rand]` draws PIE's dynamics
//! randomisation per episode; `[env.sensors]` renders the front depth camera (10 Hz, with
//! latency and noise), the cube map and the foot depth into [`StepOut`].
use crate::reward::{self, RewardWeights, TERM_NAMES};
use crate::robot::RobotModel;
use crate::scan::{self as terrain_scan, ScanIndex, ScanPose};
use crate::sensors::{self, CameraRig, RayScene, SensorConfig, TerrainRays};
use crate::sim::{SimConfig, World};
use crate::terrain::{Feature, Terrain, TerrainKind};
use gallop_proto::obs::{ObsBuilder, Proprio, gravity_in_body};
use gallop_proto::obs_spec::{DEFAULT_SCALES, NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rapier3d::math::{Rotation, Vector};
use std::time::Instant;

mod config;
use config::direction;
pub use config::{DIRECTIONS, DomainRandConfig, EnvConfig, SkillConfig};
mod output;
mod step;
pub use output::{EnvLog, StepOut, TERMINATIONS};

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
    /// Scan on: the robot's current terrain scan (`env.scan.len()` values).
    scan: Vec<f32>,
    /// Per foot: time in the air and on the ground (the air-time and gait terms).
    feet: reward::FeetClock,
    /// The feet's positions after the last step (their velocities for `feet_clearance`).
    feet_prev: [Vector; 4],
    /// The episode is on a jump tile (platform, gap, mixed): `jump_weights` apply.
    jump_tile: bool,
    /// The last step's reward terms ([`TERM_NAMES`] order) and, if it ended the episode,
    /// the cause (recordings read them).
    terms: [f32; TERM_NAMES.len()],
    ended: Option<&'static str>,
}

/// The configured ray backend over the terrain (borrowing only the fields it reads, so the
/// caller may still write its other fields).
fn scene<'a>(rays: &'a Option<TerrainRays>, cfg: &SensorConfig, world: &'a World) -> RayScene<'a> {
    match (rays, cfg.backend) {
        (Some(t), crate::sensors::RayBackend::TerrainBvh) => RayScene::Terrain(t),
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
    /// The terrain's boxes by place (terrain or scan on).
    scan_index: Option<ScanIndex>,
    /// The reward weights on jump tiles (`[env.rewards]` with `[env.skills.jump_rewards]`).
    jump_weights: RewardWeights,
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
                feet_prev: [Vector::ZERO; 4],
                terms: [0.0; TERM_NAMES.len()],
                jump_tile: false,
                ended: None,
                push_timer: 0,
                sensors: cfg.sensors.enabled.then(|| SensorSlot {
                    camera: CameraRig::nominal(&cfg.sensors.depth),
                    cube: vec![0.0; 5 * cfg.sensors.cube.resolution.pow(2)],
                    cube_id: 0,
                    foot: vec![0.0; cfg.sensors.foot.len()],
                }),
                scan: vec![0.0; cfg.scan.len()],
            })
            .collect();
        let refresh_steps =
            ((1.0 / cfg.sensors.depth.refresh_hz) / control_dt).round().max(1.0) as u32;
        let rays = cfg.sensors.enabled.then(|| match &terrain {
            Some(t) => TerrainRays::from_terrain(t),
            None => TerrainRays::new([], 0.0),
        });
        // The terrain's boxes by place: the scan reads them, and on a terrain grid the base
        // height is measured from the surface under the feet.
        let scan_index = match &terrain {
            Some(t) => Some(ScanIndex::from_terrain(t)),
            None => cfg.scan.enabled.then(ScanIndex::flat),
        };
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
            scan_index,
            jump_weights: cfg.skills.jump_rewards.apply(&cfg.rewards),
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
        self.scan(r);
    }

    /// Puts robot `r` on level `level` of its column (tests and evaluation); applies at its
    /// next reset.
    pub fn set_level(&mut self, r: usize, level: usize) {
        self.slots[r].level = level;
    }

    /// Puts every robot on a level drawn from where a run's robots were (per terrain type,
    /// robot-steps per level: the learner's last batch, handed on with each snapshot), and
    /// starts it there, its time-out spread as at the start. Types the counts do not name
    /// keep their levels. A resumed run or a restarted actor goes on with its curriculum.
    pub fn start_levels(&mut self, counts: &std::collections::BTreeMap<String, Vec<u64>>) {
        let Some(t) = &self.terrain else { return };
        let kinds: Vec<TerrainKind> = (0..t.columns()).map(|c| t.cfg.types[c]).collect();
        let levels = t.cfg.num_levels;
        for r in 0..self.num_envs() {
            let Some(c) = counts.get(kinds[self.slots[r].column].as_str()) else { continue };
            let c = &c[..c.len().min(levels)];
            let total: u64 = c.iter().sum();
            if total == 0 {
                continue;
            }
            let mut pick = self.rng.random_range(0..total);
            let level = c
                .iter()
                .position(|&k| {
                    let here = pick < k;
                    pick = pick.saturating_sub(k);
                    here
                })
                .unwrap_or(0);
            self.slots[r].level = level;
            self.reset(r);
            self.slots[r].step = self.rng.random_range(0..self.max_steps.max(1));
        }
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
        let sk = self.cfg.skills.clone();
        let u = |rng: &mut StdRng, r: [f32; 2]| {
            if r[1] > r[0] { rng.random_range(r[0]..r[1]) } else { r[0] }
        };
        let dy = self.rng.random_range(-1.0..=1.0) * (tc.tile_width / 2.0 - 0.5).max(0.0);
        let dx = match tile.kind {
            TerrainKind::Flat | TerrainKind::Rough => 0.0,
            _ => u(&mut self.rng, [-sk.approach_jitter, sk.approach_jitter]),
        };
        let pos = Vector::new(x + dx, y + dy, z + self.cfg.init_height);
        match tile.kind {
            TerrainKind::Flat | TerrainKind::Rough => {
                let cmd = self.sample_command();
                (pos, free_yaw, cmd, None)
            }
            TerrainKind::Platform | TerrainKind::Gap | TerrainKind::Mixed => {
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
                let spawn_x = s.start.x - tile.origin[0];
                let halfway = spawn_x + 0.5 * (tile.goal_x - spawn_x);
                (promote, !promote && (fell || local_x < halfway))
            }
        };
        let kind = tile.kind;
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
        s.jump_tile = self.terrain.as_ref().is_some_and(|t| {
            matches!(
                t.tile(s.level, s.column).kind,
                TerrainKind::Platform | TerrainKind::Gap | TerrainKind::Mixed
            )
        });
        let f = s.obs.frame(&p, s.command, &s.actions[0]);
        self.slots[r].feet_prev = self.world.feet_positions(r);
        let s = &mut self.slots[r];
        s.obs.reset(&f);
        if let Some(ss) = &mut self.slots[r].sensors {
            ss.camera = CameraRig::sample(&c.sensors.depth, c.domain_rand.enabled, &mut self.rng);
            self.sense(r, true);
        }
        self.scan(r);
    }

    /// Reads robot `r`'s privileged terrain scan (scan on), timed with the sensors.
    fn scan(&mut self, r: usize) {
        let Some(index) = self.scan_index.as_ref().filter(|_| self.cfg.scan.enabled) else {
            return;
        };
        let t0 = Instant::now();
        let base = self.world.base_pose(r);
        let fwd = base.rotation * Vector::X;
        let lin_vel_b = if self.cfg.scan.base_velocity {
            self.world.base_lin_vel_body(r).into()
        } else {
            [0.0; 3]
        };
        let pose = ScanPose {
            base: base.translation.into(),
            yaw: fwd.y.atan2(fwd.x),
            feet: self.world.feet_positions(r).map(Into::into),
            lin_vel_b,
        };
        terrain_scan::scan(index, &pose, &self.cfg.scan, &mut self.rng, &mut self.slots[r].scan);
        self.times.sensing_s += t0.elapsed().as_secs_f64();
    }

    /// Robot `r`'s feet and the height of the surface under each (the ground plane's 0
    /// without a terrain grid), read once per step for the terms that need them: the base
    /// height on a terrain grid and `feet_clearance`. None when neither does.
    fn feet_and_ground(&self, r: usize) -> Option<([Vector; 4], [f32; 4])> {
        if self.terrain.is_none() && self.weights(r).feet_clearance == 0.0 {
            return None;
        }
        let feet = self.world.feet_positions(r);
        let ground = feet.map(|f| match &self.scan_index {
            Some(index) => index.surface(f.x, f.y, f.z).top,
            None => 0.0,
        });
        Some((feet, ground))
    }

    /// Robot `r`'s base height: above the mean surface under its feet on a terrain grid
    /// (legged_gym's measure, so standing on a platform is standing tall; feet over a gap
    /// left out, `None` when all are: [`reward::height_over_ground`]), else above the
    /// ground plane.
    fn base_height(
        &self,
        r: usize,
        base_z: f32,
        feet: Option<&([Vector; 4], [f32; 4])>,
    ) -> Option<f32> {
        match (&self.terrain, feet) {
            (Some(_), Some((feet, ground))) => {
                reward::height_over_ground(base_z, feet.map(|f| f.z), *ground)
            }
            _ => Some(base_z - self.slots[r].start.z + self.cfg.init_height),
        }
    }

    /// [`reward::RewardInputs::feet_clearance`] of robot `r` after a step (0 with the term
    /// off), and the feet's positions kept for the next.
    fn feet_clearance(&mut self, r: usize, feet: Option<&([Vector; 4], [f32; 4])>) -> f32 {
        let w = pick_weights(&self.cfg.rewards, &self.jump_weights, self.slots[r].jump_tile);
        let Some((feet, ground)) = feet.filter(|_| w.feet_clearance != 0.0) else {
            return 0.0;
        };
        let prev = std::mem::replace(&mut self.slots[r].feet_prev, *feet);
        let dt = self.control_dt;
        let heights: [f32; 4] = std::array::from_fn(|k| feet[k].z - ground[k]);
        let vel: [[f32; 2]; 4] =
            std::array::from_fn(|k| [(feet[k].x - prev[k].x) / dt, (feet[k].y - prev[k].y) / dt]);
        reward::feet_clearance(heights, vel, w.feet_clearance_target)
    }

    /// The reward weights of robot `r`'s episode: `[env.rewards]`, or on a jump tile those
    /// with `[env.skills.jump_rewards]` in place.
    fn weights(&self, r: usize) -> &RewardWeights {
        pick_weights(&self.cfg.rewards, &self.jump_weights, self.slots[r].jump_tile)
    }

    /// [`reward::RewardInputs::feet_stumble`] of robot `r` after a step (0 with the term off).
    fn feet_stumble(&self, r: usize) -> f32 {
        if self.weights(r).feet_stumble == 0.0 {
            return 0.0;
        }
        let feet = &self.world.robots[r].feet;
        let stumbles = |&f| self.world.contact_forces(f).any(|v| reward::stumbles(v.into()));
        feet.iter().filter(|f| stumbles(f)).count() as f32
    }

    /// Robot `r`'s current terrain scan (`env.scan.len()` values; empty with the scan off).
    pub fn terrain_scan(&self, r: usize) -> &[f32] {
        &self.slots[r].scan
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
        let refresh = reset || (step + r as u32).is_multiple_of(self.refresh_steps);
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
        out.scan.extend_from_slice(&s.scan);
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
mod tests;

/// The weights of an episode: `base` (`[env.rewards]`), or `jump` on a jump tile. A free
/// function over the two fields, so callers that go on to borrow a slot mutably can use it.
pub(super) fn pick_weights<'a>(
    base: &'a RewardWeights,
    jump: &'a RewardWeights,
    on_jump_tile: bool,
) -> &'a RewardWeights {
    if on_jump_tile { jump } else { base }
}
