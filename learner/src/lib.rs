//! The learner: PPO on an actor-critic in burn, ONNX export, checkpoints, metrics.
//!
//! rsl_rl's split by role:
//! - [`config`]: `[learner]`, every hyperparameter with its default.
//! - [`device`]: `learner.device`, the burn device the update runs on (CPU, or Vulkan with
//!   `--features gpu`).
//! - [`model`]: the networks (MLP actor-critic now; the PS-Net slots in behind the same
//!   `forward` surface) and the empirical observation normaliser.
//! - [`storage`]: trajectory chunks -> batch, GAE, minibatch generator.
//! - [`ppo`]: the update, reading top to bottom; [`ppo::LossStats`] names every term.
//! - [`ppo_psnet`]: recurrent PPO on PS-Net with the reconstruction and contrastive losses.
//! - [`fused`]: ELU, sigmoid and tanh as one-pass autodiff ops on flex, over the
//!   vectorised [`kernels`].
//! - [`optim`]: Adam with a global grad-norm clip over host-side state (checkpointable).
//! - [`export`]: our own ONNX writer for the deployable path.
//! - [`psnet`]: MOVE's PS-Net; [`aux_loss`] its auxiliary losses; [`export_psnet`] its
//!   deployable path (standard-input encoder + policy) as ONNX.
//! - [`agent`]: the learner `learner.network` picks (MLP or PS-Net), one enum.
//! - [`checkpoint`]: everything needed to resume exactly.
//! - [`runner`]: pull batches from the broker, update, publish, checkpoint, log.
//! - [`tensorboard`]: the run's TensorBoard event files, from the same log lines.
#![warn(missing_docs)]

pub mod agent;
pub mod aux_loss;
pub mod checkpoint;
pub mod config;
pub mod device;
pub mod export;
pub mod export_psnet;
pub mod fused;
pub mod kernels;
pub mod model;
pub mod optim;
pub mod ppo;
pub mod ppo_psnet;
pub mod psnet;
pub mod rng;
pub mod runner;
pub mod storage;
pub mod tensorboard;
