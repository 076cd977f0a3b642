//! `[learner]`: PPO and network hyperparameters (rsl_rl / legged_gym defaults).
use serde::{Deserialize, Serialize};

/// `learner.schedule`: how the learning rate moves between updates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// rsl_rl's KL-driven rate: /1.5 above twice `desired_kl`, x1.5 below half of it.
    Adaptive,
    /// `learning_rate` throughout.
    Fixed,
}

/// `learner.proximal_policy`: what PPO's ratio and clip are taken against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProximalPolicy {
    /// Decoupled PPO: the policy before this update, each row weighted by
    /// π_prox / π_behaviour.
    PreUpdate,
    /// The actors' log-probs (rsl_rl's choice; the same when actors run the newest policy).
    Behaviour,
}

/// `learner.network`: which actor-critic the learner trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Network {
    /// The MLP actor-critic on proprioception (plain PPO; the `baseline` ablation).
    Mlp,
    /// MOVE's PS-Net (needs the actors' sensors).
    Psnet,
}

/// `learner.device`: where the update runs. Every build reads both names (a GPU config
/// still loads for `eval`, the actors, a resume elsewhere); only a `--features gpu` build
/// opens `vulkan` (`crate::device::open`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LearnerDevice {
    /// burn flex with the fused ops.
    Cpu,
    /// burn wgpu on the best Vulkan adapter.
    Vulkan,
}

impl LearnerDevice {
    /// Every device, in the order the docs list them.
    pub const ALL: [LearnerDevice; 2] = [LearnerDevice::Cpu, LearnerDevice::Vulkan];

    /// The config's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            LearnerDevice::Cpu => "cpu",
            LearnerDevice::Vulkan => "vulkan",
        }
    }
}

impl std::fmt::Display for LearnerDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for LearnerDevice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|d| d.as_str() == s)
            .ok_or_else(|| format!("{s:?} is not a learner device (cpu or vulkan)"))
    }
}

/// `learner.psnet.surround_attention`: how the surroundings encoder attends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SurroundAttention {
    /// Cross-attention from the standard input to the surroundings (MOVE).
    Cross,
    /// Self-attention over the surroundings (the `wo_ca` ablation).
    #[serde(rename = "self")]
    SelfAttention,
}

/// Learner settings. Every field has the default shown in its doc.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Hidden sizes of the actor MLP. Default [512, 256, 128].
    pub actor_hidden: Vec<usize>,
    /// Hidden sizes of the critic MLP. Default [512, 256, 128].
    pub critic_hidden: Vec<usize>,
    /// Initial action standard deviation. Default 1.0.
    pub init_std: f32,
    /// Initial learning rate (Adam). Default 1e-3.
    pub learning_rate: f64,
    /// "adaptive" (KL-driven) or "fixed". Default "adaptive".
    pub schedule: Schedule,
    /// Target KL for the adaptive schedule. Default 0.01.
    pub desired_kl: f64,
    /// Learning-rate bounds of the adaptive schedule. Default [1e-5, 1e-2].
    pub lr_bounds: [f64; 2],
    /// Discount. Default 0.99.
    pub gamma: f32,
    /// GAE lambda. Default 0.95.
    pub lam: f32,
    /// PPO clip ε (also the value clip). Default 0.2.
    pub clip_param: f32,
    /// What PPO's ratio and clip are taken against: "pre_update" (decoupled PPO: the
    /// policy before this update, each row weighted by π_prox / π_behaviour) or "behaviour"
    /// (the actors' log-probs, rsl_rl's choice; the same when actors run the newest policy).
    /// Default "pre_update".
    pub proximal_policy: ProximalPolicy,
    /// Cap on the π_prox / π_behaviour weight of "pre_update". Default 2.0.
    pub behaviour_weight_max: f32,
    /// Value loss coefficient. Default 1.0.
    pub value_loss_coef: f32,
    /// Clipped value loss. Default true.
    pub use_clipped_value_loss: bool,
    /// Entropy coefficient. Default 0.01.
    pub entropy_coef: f32,
    /// Epochs per update. Default 5.
    pub num_learning_epochs: usize,
    /// Minibatches per epoch. Default 4.
    pub num_mini_batches: usize,
    /// Global gradient-norm clip. Default 1.0.
    pub max_grad_norm: f32,
    /// Empirical observation normalisation (folded into the exported graph). Default true.
    pub normalize_observations: bool,
    /// Chunks per update (each T x N transitions). Default 8.
    pub chunks_per_update: usize,
    /// Checkpoint every this many iterations (and at the end). Default 50.
    pub checkpoint_every: u64,
    /// Seed for initialisation and minibatch shuffling. Default 1.
    pub seed: u64,
    /// The network: "mlp" (the MLP actor-critic on proprioception; plain PPO, the
    /// `baseline` ablation) or "psnet" (MOVE; needs the actors' sensors). Default "mlp".
    pub network: Network,
    /// Where the update runs: "cpu" (burn flex with the fused ops) or, in a build with
    /// `--features gpu`, "vulkan" (burn wgpu on the best Vulkan adapter). A resumed run
    /// takes the device its own config names. Default "cpu".
    pub device: LearnerDevice,
    /// Frames of the observation history the MLP actor reads, the newest ones (1 to the
    /// actors' 10). Fewer inputs learn faster on flat ground; the snapshot's manifest says
    /// how many (its `history_len`), and actors and the deploy agent feed it that many.
    /// PS-Net reads the whole history. Default 10.
    pub history_frames: usize,
    /// Values per robot of the privileged terrain scan (`[env.scan]`, which must make as
    /// many) that the MLP actor and critic read beside the history: a teacher. The snapshot
    /// takes them as its `scan` input. 0: none. Default 0.
    pub scan_dim: usize,
    /// Weight of the mirror loss (the Lite3 is left-right symmetric: π(mirror(s)) is asked
    /// to be mirror(π(s)), rsl_rl's `mirror_loss_coeff`); 0 turns it off. It costs one more
    /// actor pass over `symmetry_fraction` of each minibatch, and counts no extra samples.
    /// MLP only. Default 0.
    pub symmetry_coef: f32,
    /// Fraction of each minibatch the mirror loss is taken on. Default 0.25.
    pub symmetry_fraction: f32,
    /// `[learner.psnet]`: PS-Net sizes (network = "psnet").
    pub psnet: PsNetConfig,
    /// `[learner.losses]`: weights of the reconstruction and contrastive terms.
    pub losses: LossWeights,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            actor_hidden: vec![512, 256, 128],
            critic_hidden: vec![512, 256, 128],
            init_std: 1.0,
            learning_rate: 1e-3,
            schedule: Schedule::Adaptive,
            desired_kl: 0.01,
            lr_bounds: [1e-5, 1e-2],
            gamma: 0.99,
            lam: 0.95,
            clip_param: 0.2,
            proximal_policy: ProximalPolicy::PreUpdate,
            behaviour_weight_max: 2.0,
            value_loss_coef: 1.0,
            use_clipped_value_loss: true,
            entropy_coef: 0.01,
            num_learning_epochs: 5,
            num_mini_batches: 4,
            max_grad_norm: 1.0,
            normalize_observations: true,
            chunks_per_update: 8,
            checkpoint_every: 50,
            seed: 1,
            network: Network::Mlp,
            device: LearnerDevice::Cpu,
            history_frames: gallop_proto::obs_spec::HISTORY_LEN,
            scan_dim: 0,
            symmetry_coef: 0.0,
            symmetry_fraction: 0.25,
            psnet: PsNetConfig::default(),
            losses: LossWeights::default(),
        }
    }
}

impl LearnerConfig {
    /// Checks values a typo could make nonsensical; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.network == Network::Psnet {
            self.psnet.validate()?;
            if self.symmetry_coef > 0.0 {
                return Err("learner.symmetry_coef: the mirror loss is the MLP learner's".into());
            }
            if self.scan_dim > 0 {
                return Err("learner.scan_dim: the terrain scan is an MLP teacher's input; PS-Net reads the cube map".into());
            }
        }
        if !(self.symmetry_coef >= 0.0
            && self.symmetry_fraction > 0.0
            && self.symmetry_fraction <= 1.0)
        {
            return Err("learner.symmetry_coef must be >= 0 and symmetry_fraction in (0, 1]".into());
        }
        let frames = gallop_proto::obs_spec::HISTORY_LEN;
        if self.history_frames == 0 || self.history_frames > frames {
            return Err(format!(
                "learner.history_frames: {} is not between 1 and the actors' {frames} frames",
                self.history_frames
            ));
        }
        if self.network == Network::Psnet && self.history_frames != frames {
            return Err(format!(
                "learner.history_frames: PS-Net reads the whole history ({frames} frames), not {}",
                self.history_frames
            ));
        }
        if self.num_mini_batches == 0
            || self.num_learning_epochs == 0
            || self.chunks_per_update == 0
        {
            return Err("learner.num_mini_batches, num_learning_epochs and chunks_per_update must be positive".into());
        }
        if self.actor_hidden.is_empty() || self.critic_hidden.is_empty() {
            return Err("learner.actor_hidden / critic_hidden: need at least one layer".into());
        }
        Ok(())
    }
}

/// `[learner.psnet]`: network sizes. Defaults are the full preset (~2M parameters).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PsNetConfig {
    /// Front depth image [H, W] (divisible by 8). Default [48, 64].
    pub depth: [usize; 2],
    /// Cube face resolution (divisible by 8). Default 24.
    pub cube: usize,
    /// Foot depth values. Default 36.
    pub foot: usize,
    /// Token width. Default 128.
    pub token: usize,
    /// Attention heads. Default 4.
    pub heads: usize,
    /// Transformer layers in the standard-input encoder. Default 2.
    pub layers: usize,
    /// Feed-forward width in the transformer layers. Default 256.
    pub ff: usize,
    /// Channels after the first depth patch convolution. Default 32.
    pub conv_channels: usize,
    /// GRU hidden size. Default 256.
    pub gru: usize,
    /// z_hat (VAE latent) size. Default 16.
    pub z: usize,
    /// z_hat_f (front-face latent) size. Default 32.
    pub z_f: usize,
    /// z_hat_c / z_c (contrastive latent) size. Default 16.
    pub z_c: usize,
    /// Policy MLP hidden sizes. Default [512, 256, 128].
    pub actor_hidden: Vec<usize>,
    /// Value MLP hidden sizes. Default [512, 256, 128].
    pub critic_hidden: Vec<usize>,
    /// Decoder and predictor hidden sizes. Default [128].
    pub decoder_hidden: Vec<usize>,
    /// Surroundings encoder: "cross" attention (MOVE) or "self" attention (the `wo_ca`
    /// ablation). Default "cross".
    pub surround_attention: SurroundAttention,
    /// Initial action standard deviation. Default 1.0.
    pub init_std: f32,
}

impl Default for PsNetConfig {
    fn default() -> Self {
        Self {
            depth: [48, 64],
            cube: 24,
            foot: 36,
            token: 128,
            heads: 4,
            layers: 2,
            ff: 256,
            conv_channels: 32,
            gru: 256,
            z: 16,
            z_f: 32,
            z_c: 16,
            actor_hidden: vec![512, 256, 128],
            critic_hidden: vec![512, 256, 128],
            decoder_hidden: vec![128],
            surround_attention: SurroundAttention::Cross,
            init_std: 1.0,
        }
    }
}

impl PsNetConfig {
    /// The test preset: 24x32 depth, narrow layers.
    pub fn small() -> Self {
        Self {
            depth: [24, 32],
            token: 32,
            heads: 2,
            layers: 1,
            ff: 64,
            conv_channels: 8,
            gru: 32,
            actor_hidden: vec![64],
            critic_hidden: vec![64],
            decoder_hidden: vec![32],
            ..Self::default()
        }
    }

    /// Checks sizes; errors name the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.depth.iter().any(|d| d % 8 != 0 || *d == 0)
            || !self.cube.is_multiple_of(8)
            || self.cube == 0
        {
            return Err(
                "learner.psnet.depth and learner.psnet.cube must be positive multiples of 8".into(),
            );
        }
        if self.layers == 0 {
            return Err("learner.psnet.layers must be at least 1".into());
        }
        if !self.token.is_multiple_of(self.heads) {
            return Err(format!(
                "learner.psnet.token {} must be divisible by learner.psnet.heads {}",
                self.token, self.heads
            ));
        }
        Ok(())
    }
}

/// `[learner.losses]`: a weight per term (0 disables it; the ablations are presets of these).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LossWeights {
    /// KL. Default 1.
    pub kl: f64,
    /// MSE(o_{t+1}). Default 1.
    pub obs: f64,
    /// MSE(v). Default 1.
    pub vel: f64,
    /// MSE(front face). Default 1.
    pub front: f64,
    /// Contrastive. Default 1.
    pub contrast: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { kl: 1.0, obs: 1.0, vel: 1.0, front: 1.0, contrast: 1.0 }
    }
}
