//! Gallop's simulator: N Lite3 robots on MOVE's curriculum terrain, as plain data stepped by
//! the caller. It knows nothing of gRPC, policies or processes: the actor, eval, the Table I
//! harness, the benches and the sim-robot all step it.
//!
//! - [`robot`]: the URDF description as plain data.
//! - [`sim`]: the rapier world (N robots, PD joint torques, terrain boxes).
//! - [`reward`]: PIE's reward terms, one function each.
//! - [`terrain`]: the curriculum tile grid, built from boxes.
//! - [`scan`]: the teacher's privileged terrain scan (heights, clearance, foot grids).
//! - [`sensors`]: ray-cast depth camera (noise, latency, variants), cube map, foot depth.
//! - [`env`]: the vectorised task (commands, rewards, terminations, resets, observations,
//!   curriculum, domain randomisation); observations come from `gallop_proto::obs`.
//! - [`render`]: `gallop render-sensors` (the sensors of one robot on one tile, as PNG).
#![warn(missing_docs)]

pub mod env;
pub mod render;
pub mod reward;
pub mod robot;
pub mod scan;
pub mod sensors;
pub mod sim;
pub mod terrain;
