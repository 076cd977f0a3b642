//! The actor: simulates Lite3 robots and streams trajectories to the broker.
//!
//! - [`robot`]: the URDF description as plain data.
//! - [`sim`]: the rapier world (N robots, PD joint torques, terrain boxes).
//! - [`reward`]: PIE's reward terms, one function each.
//! - [`terrain`]: the curriculum tile grid, built from boxes.
//! - [`sensors`]: ray-cast depth camera (noise, latency, variants), cube map, foot depth.
//! - [`env`]: the vectorised task (commands, rewards, terminations, resets, observations,
//!   curriculum, domain randomisation).
//! - [`record`]: MCAP episodes (Foxglove) of one robot of an env, and the robot's frame tree.
//! - [`render`]: `gallop render-sensors` (the sensors of one robot on one tile, as PNG).
//! - [`rollout`]: runs a policy snapshot over the env and cuts T x N chunks.
//! - [`sim_robot`]: `gallop sim-robot`, one simulated Lite3 behind the MotionSDK UDP protocol.
//! - [`stream`]: the actor process: watch policies, roll out, stream chunks to the broker.
#![warn(missing_docs)]

pub mod env;
pub mod record;
pub mod render;
pub mod reward;
pub mod robot;
pub mod rollout;
pub mod sensors;
pub mod sim;
pub mod sim_robot;
pub mod stream;
pub mod terrain;
