//! The robot side of Gallop.
//!
//! - [`policy`]: runs a policy snapshot (ONNX) with tract, recurrent state in and out.
//! - [`protocol`]: the Lite3 MotionSDK UDP frames (check, parse, encode).
//! - [`agent`]: the control loop: stand-up, policy, release; safety latches to damping.
//! - [`intake`]: the one intake of robot states (drops non-finite, replayed, reordered ones).
//! - [`depth`]: depth sources for vision policies (sim-robot stream, recording).
//! - [`fetch`]: follow a tag on the broker, verify digests and manifests, load snapshots.
//! - [`peer`]: a UDP peer by address or host name (re-resolved, for containers).
//! - [`launch`]: the agent's wiring (snapshot source, depth source, recorder) around
//!   [`agent::run`], which `gallop deploy` fills from its flags.
#![warn(missing_docs)]

pub mod agent;
pub mod depth;
pub mod fetch;
pub mod intake;
pub mod launch;
pub mod peer;
pub mod policy;
pub mod protocol;
