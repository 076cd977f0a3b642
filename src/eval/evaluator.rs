//! A snapshot acting on an env: the one way `gallop eval`, the Table I harness and so the
//! promotion gate run a policy for a score. It is an actor's env, observation builder and
//! ONNX runtime, with no broker, acting on its means unless told to sample.
use gallop_actor::rollout::Rollout;
use gallop_deploy::policy::{Policy, PolicyError};
use gallop_proto::pb::TrajectoryChunk;
use gallop_sim::env::{EnvConfig, VecEnv};
use gallop_sim::robot::RobotModel;
use gallop_sim::sim::SimConfig;

/// Where a snapshot is scored: the robot, its physics and task, and the seed of the env's
/// resets and commands (and of the sampled actions).
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    /// The robot.
    pub model: &'a RobotModel,
    /// Its physics.
    pub sim: &'a SimConfig,
    /// The task, with `num_envs` robots.
    pub env: &'a EnvConfig,
    /// The seed.
    pub seed: u64,
}

/// The policy and the rollout that feeds it the env's observations.
pub struct Evaluator {
    /// The snapshot, loaded for the env's robots.
    pub policy: Policy,
    /// The env and its rollout (`rollout.env`; `rollout.record` records a robot).
    pub rollout: Rollout,
}

impl Evaluator {
    /// `policy` on a new env of `scene`, which `prepare` may set up before the first
    /// observation (the table puts each robot on its level); `stochastic` samples actions
    /// from the policy's Gaussian as the actors do.
    pub fn new(
        scene: Scene,
        policy: Policy,
        stochastic: bool,
        prepare: impl FnOnce(&mut VecEnv),
    ) -> Self {
        let mut env = VecEnv::new(scene.model, scene.sim, scene.env, scene.seed);
        prepare(&mut env);
        let mut rollout = Rollout::new(env, "eval".into(), scene.seed);
        rollout.deterministic = !stochastic;
        Self { policy, rollout }
    }

    /// The next `steps` policy steps of every robot, as a chunk.
    pub fn step(&mut self, steps: usize) -> Result<TrajectoryChunk, PolicyError> {
        self.rollout.collect(&self.policy, 0, steps)
    }

    /// The env.
    pub fn env(&self) -> &VecEnv {
        &self.rollout.env
    }
}
