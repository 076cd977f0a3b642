//! The vectorised Lite3 environment, on rsl_rl's contract.
//!
//! [`VecEnv::step`] takes `[N, 12]` raw actions and returns `[N, POLICY_OBS_DIM]`
//! observations, `[N, PRIVILEGED_OBS_DIM]` privileged observations, `[N]` rewards, dones
//! and time-outs; finished robots are reset inside the step, so the returned observation of
//! a done robot is the first one of its next episode. Observations come from
//! `gallop_deploy::obs`, the builder the robot uses. Logged per step: every reward term,
//! terminations by cause, finished-episode returns and lengths.
use crate::reward::{self, RewardInputs, RewardWeights, TERM_NAMES};
use crate::robot::RobotModel;
use crate::sim::{SimConfig, World};
use gallop_deploy::obs::{ObsBuilder, Proprio, gravity_in_body};
use gallop_proto::obs_spec::{DEFAULT_SCALES, NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use rand::{Rng, SeedableRng, rngs::StdRng};
use rapier3d::math::{Rotation, Vector};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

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
}

impl VecEnv {
    /// Builds `cfg.num_envs` robots and resets them all.
    pub fn new(model: &RobotModel, sim: &SimConfig, cfg: &EnvConfig, seed: u64) -> Self {
        let world = World::new(model, cfg.num_envs, sim);
        let default_q = cfg.default_q();
        let control_dt = sim.dt * sim.decimation as f32;
        let slot = EnvSlot {
            obs: ObsBuilder::new(default_q, DEFAULT_SCALES),
            command: [0.0; 3],
            actions: [[0.0; NUM_JOINTS]; 3],
            dq_prev: [0.0; NUM_JOINTS],
            step: 0,
            ret: 0.0,
            cmd_timer: 0,
        };
        let mut env = Self {
            world,
            cfg: cfg.clone(),
            slots: vec![slot; cfg.num_envs],
            rng: StdRng::seed_from_u64(seed),
            log: EnvLog::default(),
            default_q,
            scales: cfg.scales(),
            max_steps: (cfg.episode_length_s / control_dt).round() as u32,
            control_dt,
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
        let u = |rng: &mut StdRng, r: [f32; 2]| if r[1] > r[0] { rng.random_range(r[0]..r[1]) } else { r[0] };
        let mut cmd = [u(&mut self.rng, c.lin_vel_x), u(&mut self.rng, c.lin_vel_y), u(&mut self.rng, c.ang_vel_z)];
        if (cmd[0] * cmd[0] + cmd[1] * cmd[1]).sqrt() < c.min_lin_cmd {
            cmd[0] = 0.0;
            cmd[1] = 0.0;
        }
        cmd
    }

    fn reset(&mut self, r: usize) {
        let c = self.cfg.clone();
        let mut q = self.default_q;
        for (j, qj) in q.iter_mut().enumerate() {
            let spec = &self.world.joints[j];
            *qj = (*qj + self.rng.random_range(-1.0..=1.0) * c.reset_joint_noise).clamp(spec.lower, spec.upper);
        }
        let roll = self.rng.random_range(-1.0..=1.0) * c.reset_tilt;
        let pitch = self.rng.random_range(-1.0..=1.0) * c.reset_tilt;
        let yaw = self.rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
        let rot = Rotation::from_rotation_z(yaw) * Rotation::from_rotation_y(pitch) * Rotation::from_rotation_x(roll);
        let v = Vector::new(
            self.rng.random_range(-1.0..=1.0) * c.reset_lin_vel,
            self.rng.random_range(-1.0..=1.0) * c.reset_lin_vel,
            0.0,
        );
        let pos = self.world.robots[r].origin + Vector::new(0.0, 0.0, c.init_height);
        self.world.teleport(r, pos, rot, &q, v, Vector::ZERO);
        let command = self.sample_command();
        let p = self.proprio(r);
        let s = &mut self.slots[r];
        s.command = command;
        s.actions = [[0.0; NUM_JOINTS]; 3];
        s.step = 0;
        s.ret = 0.0;
        s.cmd_timer = 0;
        s.dq_prev = p.dq;
        let f = s.obs.frame(&p, s.command, &s.actions[0]);
        s.obs.reset(&f);
    }

    fn proprio(&self, r: usize) -> Proprio {
        let st = self.world.state(r);
        let inv = st.rot.inverse();
        let w = inv * st.angvel;
        Proprio { ang_vel_b: [w.x, w.y, w.z], gravity_b: gravity_in_body([st.rot.x, st.rot.y, st.rot.z, st.rot.w]), q: st.q, dq: st.dq }
    }

    /// Writes the current observations of every robot (used at start and after steps).
    pub fn observe(&self) -> StepOut {
        let n = self.num_envs();
        let mut out = StepOut { obs: Vec::with_capacity(n * POLICY_OBS_DIM), privileged: Vec::with_capacity(n * PRIVILEGED_OBS_DIM), ..Default::default() };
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
    }

    /// Applies `actions` (`[N, 12]`, raw policy outputs), steps the physics `decimation`
    /// times, computes rewards and terminations, and resets finished robots.
    pub fn step(&mut self, actions: &[f32]) -> StepOut {
        let n = self.num_envs();
        assert_eq!(actions.len(), n * NUM_JOINTS, "actions must be [N, 12]");
        let kp = [self.world.cfg.kp; NUM_JOINTS];
        let kd = [self.world.cfg.kd; NUM_JOINTS];
        for r in 0..n {
            let a: [f32; NUM_JOINTS] = std::array::from_fn(|j| {
                let x = actions[r * NUM_JOINTS + j];
                if x.is_finite() { x.clamp(-self.cfg.action_clip, self.cfg.action_clip) } else { 0.0 }
            });
            let s = &mut self.slots[r];
            s.actions = [a, s.actions[0], s.actions[1]];
            let target: [f32; NUM_JOINTS] = std::array::from_fn(|j| self.default_q[j] + self.scales[j] * a[j]);
            self.world.set_targets(r, &target, &kp, &kd, 1.0);
        }
        for _ in 0..self.world.cfg.decimation {
            self.world.step_physics();
        }
        let mut out = StepOut {
            obs: Vec::with_capacity(n * POLICY_OBS_DIM),
            privileged: Vec::with_capacity(n * PRIVILEGED_OBS_DIM),
            rewards: vec![0.0; n],
            dones: vec![0; n],
            timeouts: vec![0; n],
        };
        let weights = self.cfg.rewards.clone();
        for r in 0..n {
            let st = self.world.state(r);
            let inv = st.rot.inverse();
            let v = inv * st.linvel;
            let w = inv * st.angvel;
            let g = gravity_in_body([st.rot.x, st.rot.y, st.rot.z, st.rot.w]);
            let s = &self.slots[r];
            let acc: [f32; NUM_JOINTS] = std::array::from_fn(|j| (st.dq[j] - s.dq_prev[j]) / self.control_dt);
            let torques = self.world.pd_torques(r);
            let h = &self.world.robots[r];
            // Non-foot bodies (not colliders: a shank has two) touching the terrain.
            let mut touching: Vec<_> = h.limbs.iter().chain(&h.torso).filter(|&&c| self.world.touches_ground(c)).filter_map(|&c| self.world.physics.colliders[c].parent()).collect();
            touching.sort_unstable_by_key(|h| h.into_raw_parts());
            touching.dedup();
            let collisions = touching.len() as u32;
            let base_contact = h.torso.iter().any(|&c| self.world.touches_ground(c));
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
            *self.log.sums.entry("ang_vel_error".into()).or_default() += (s.command[2] - w.z).abs() as f64;
            *self.log.sums.entry("base_height".into()).or_default() += (st.pos.z - h.origin.z) as f64;
            self.log.steps += 1;

            let bad_orientation = g[2] > 0.0 || g[0].abs() > self.cfg.max_tilt_gravity || g[1].abs() > self.cfg.max_tilt_gravity;
            let slot = &mut self.slots[r];
            slot.step += 1;
            slot.cmd_timer += 1;
            slot.ret += total as f64;
            slot.dq_prev = st.dq;
            let time_out = slot.step >= self.max_steps;
            out.rewards[r] = total;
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
                out.dones[r] = 1;
                out.timeouts[r] = (cause == TERMINATIONS[2]) as u8;
                *self.log.terminations.entry(cause.to_string()).or_default() += 1;
                self.log.episodes += 1;
                self.log.return_sum += slot.ret;
                self.log.length_sum += slot.step as f64;
                self.reset(r);
            } else {
                if slot.cmd_timer as f32 * self.control_dt >= self.cfg.resample_s {
                    slot.cmd_timer = 0;
                    let c = self.sample_command();
                    self.slots[r].command = c;
                }
                let p = Proprio { ang_vel_b: [w.x, w.y, w.z], gravity_b: g, q: st.q, dq: st.dq };
                let slot = &mut self.slots[r];
                let f = slot.obs.frame(&p, slot.command, &slot.actions[0]);
                slot.obs.push(&f);
            }
            self.write_obs(r, &mut out);
        }
        out
    }

    /// Returns and clears the log since the last call.
    pub fn take_log(&mut self) -> EnvLog {
        std::mem::take(&mut self.log)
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
            let a: Vec<f32> = (0..24).map(|j| if (k / 10 + j) % 2 == 0 { 8.0 } else { -8.0 }).collect();
            let s = e.step(&a);
            ended += s.dones.iter().map(|&d| d as usize).sum::<usize>();
        }
        assert!(ended > 0, "flailing should end an episode");
        assert!(e.take_log().episodes as usize == ended);
    }
}
