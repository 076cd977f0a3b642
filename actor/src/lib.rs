//! The actor: simulates Lite3 robots and streams trajectories to the broker.
//!
//! - [`robot`]: the URDF description as plain data.
//! - [`sim`]: the rapier world (N robots, force-based joint motors).
//! - [`reward`]: PIE's reward terms, one function each.
//! - [`env`]: the vectorised task (commands, rewards, terminations, resets, observations).
//! - [`rollout`]: runs a policy snapshot over the env and cuts T x N chunks.
//! - [`stream`]: the actor process: watch policies, roll out, stream chunks to the broker.
#![warn(missing_docs)]

pub mod env;
pub mod reward;
pub mod robot;
pub mod rollout;
pub mod sim;
pub mod stream;
