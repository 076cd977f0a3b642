//! `[learner]`: PPO and network hyperparameters (rsl_rl / legged_gym defaults).
use serde::{Deserialize, Serialize};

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
    pub schedule: String,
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
    pub proximal_policy: String,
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
    pub network: String,
    /// `[learner.psnet]`: PS-Net sizes (network = "psnet").
    pub psnet: crate::psnet::PsNetConfig,
    /// `[learner.losses]`: weights of the reconstruction and contrastive terms.
    pub losses: crate::psnet::LossWeights,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            actor_hidden: vec![512, 256, 128],
            critic_hidden: vec![512, 256, 128],
            init_std: 1.0,
            learning_rate: 1e-3,
            schedule: "adaptive".into(),
            desired_kl: 0.01,
            lr_bounds: [1e-5, 1e-2],
            gamma: 0.99,
            lam: 0.95,
            clip_param: 0.2,
            proximal_policy: "pre_update".into(),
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
            network: "mlp".into(),
            psnet: crate::psnet::PsNetConfig::default(),
            losses: crate::psnet::LossWeights::default(),
        }
    }
}

impl LearnerConfig {
    /// Checks values a typo could make nonsensical; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.network != "mlp" && self.network != "psnet" {
            return Err(format!("learner.network: {:?} is not \"mlp\" or \"psnet\"", self.network));
        }
        if self.network == "psnet" {
            self.psnet.validate()?;
        }
        if self.proximal_policy != "pre_update" && self.proximal_policy != "behaviour" {
            return Err(format!("learner.proximal_policy: `{}` is neither \"pre_update\" nor \"behaviour\"", self.proximal_policy));
        }
        if self.schedule != "adaptive" && self.schedule != "fixed" {
            return Err(format!("learner.schedule: `{}` is neither \"adaptive\" nor \"fixed\"", self.schedule));
        }
        if self.num_mini_batches == 0 || self.num_learning_epochs == 0 || self.chunks_per_update == 0 {
            return Err("learner.num_mini_batches, num_learning_epochs and chunks_per_update must be positive".into());
        }
        if self.actor_hidden.is_empty() || self.critic_hidden.is_empty() {
            return Err("learner.actor_hidden / critic_hidden: need at least one layer".into());
        }
        Ok(())
    }
}
