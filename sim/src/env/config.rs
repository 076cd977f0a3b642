//! `[env]`: the task's settings (commands, episode, rewards, skills, domain randomisation,
//! terrain and sensors), every field with its default.
use crate::reward::{JumpRewards, RewardWeights};
use crate::scan::ScanConfig;
use crate::sensors::SensorConfig;
use crate::terrain::TerrainConfig;
use gallop_proto::obs_spec::NUM_JOINTS;
use serde::{Deserialize, Serialize};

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
    /// Terminate when |g_x| or |g_y| in the body frame exceeds this. Default 0.7 (~44 deg;
    /// a climber rears up further: Extreme Parkour ends past ~1.5 rad, 0.997).
    pub max_tilt_gravity: f32,
    /// End the episode when the base touches the terrain; false leaves it to the
    /// `collision` penalty (Extreme Parkour's rule, so a robot may bump a platform's edge
    /// and climb on). Default true.
    pub base_contact_ends: bool,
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
    /// The privileged terrain scan of teacher policies (off: none).
    pub scan: ScanConfig,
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
    /// The approach to an obstacle is `terrain.spawn_x` ± this (m), drawn per episode, so a
    /// policy cannot time a jump open-loop from a fixed run-up. The table keeps the fixed
    /// approach. Default 0.
    pub approach_jitter: f32,
    /// Reward weights that replace `[env.rewards]`'s on the jump tiles (none by default).
    pub jump_rewards: JumpRewards,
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
            approach_jitter: 0.0,
            jump_rewards: JumpRewards::default(),
            heading_gain: 0.5,
        }
    }
}

/// Command directions in the body frame.
pub const DIRECTIONS: [&str; 4] = ["forward", "backward", "left", "right"];

pub(super) fn direction(name: &str) -> [f32; 2] {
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
            base_contact_ends: true,
            only_positive_rewards: true,
            rewards: RewardWeights::default(),
            terrain: TerrainConfig::default(),
            skills: SkillConfig::default(),
            domain_rand: DomainRandConfig::default(),
            sensors: SensorConfig::default(),
            scan: ScanConfig::default(),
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
        self.scan.validate()?;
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
        let (j, t) = (self.skills.approach_jitter, &self.terrain);
        if !(j >= 0.0) {
            return Err(format!("env.skills.approach_jitter must be >= 0, got {j}"));
        }
        // The robot (~0.3 m from its base to either end) starts on the tile and off the obstacle.
        if t.enabled && (t.spawn_x - j < 0.3 || t.spawn_x + j > t.obstacle_start - 0.4) {
            return Err(format!(
                "env.skills.approach_jitter {j}: the spawn range [{}, {}] must stay within \
                 [0.3, terrain.obstacle_start - 0.4 = {}] m",
                t.spawn_x - j,
                t.spawn_x + j,
                t.obstacle_start - 0.4
            ));
        }
        Ok(())
    }
}
