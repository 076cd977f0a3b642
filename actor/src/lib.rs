//! The actor: runs policy snapshots on the simulator (`gallop_sim`) and streams trajectories
//! to the broker.
//!
//! - [`rollout`]: runs a policy snapshot over the env and cuts T x N chunks.
//! - [`stream`]: the actor process: watch policies, roll out, stream chunks to the broker.
//! - [`record`]: MCAP episodes (Foxglove) of one robot of an env, and the robot's frame tree.
//! - [`sim_robot`]: `gallop sim-robot`, one simulated Lite3 behind the MotionSDK UDP protocol.
#![warn(missing_docs)]

pub mod record;
pub mod rollout;
pub mod sim_robot;
pub mod stream;
