//! The Gallop wire contract shared by every process.
//!
//! - [`pb`]: protobuf messages and gRPC services generated from `proto/gallop.proto`.
//! - [`codec`]: tensors as bytes + dtype + shape, to and from `Vec<f32>` / `Vec<u8>`.
//! - [`obs_spec`]: the robot-independent observation layout (o_t fields, history length).
//! - [`obs`]: the only observation builder (robot state -> o_t -> the policy input): the
//!   simulation and the deploy agent both call it, so the robot sees what training saw.
//! - [`curriculum`]: robot-steps per curriculum level, on the wire and as a plain map.
//! - [`code`]: error codes mapped once onto `tonic::Code`.
//! - [`client`]: the broker channel every client uses (keep-alive, lazy reconnect, backoff).
//! - [`action`]: the Gaussian action density actors and learner share.
//! - [`mirror`]: the Lite3's left-right mirror of observations and actions (the symmetry loss).
//! - [`security`]: `[security]` (tokens per role, TLS files, trusted keys) and the access
//!   rule of every method.
//! - [`signing`]: ed25519 snapshot signatures (the learner signs, actors and deploy verify).
#![warn(missing_docs)]

/// Generated protobuf and gRPC code (package `gallop.v1`).
#[allow(missing_docs, clippy::all)]
pub mod pb {
    tonic::include_proto!("gallop.v1");

    /// Serialized file descriptor set, for gRPC reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/gallop_descriptor.bin"));
}

pub mod action;
pub mod client;
pub mod code;
pub mod codec;
pub mod curriculum;
pub mod durable;
pub mod mirror;
pub mod obs;
pub mod obs_spec;
pub mod security;
pub mod signing;
pub mod snapshot;

/// Largest gRPC message any Gallop service accepts or sends (tonic's default is 4 MiB).
pub const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;
