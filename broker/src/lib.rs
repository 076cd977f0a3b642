//! The broker: the one place trajectories and policies meet.
//!
//! Layers, bottom up (mini-redis style):
//! - [`ingest`]: validation of every chunk, with typed errors naming the field.
//! - [`queue`]: byte-bounded chunk queue (backpressure) with the policy-lag cap.
//! - [`registry`]: content-addressed policy snapshots on disk (write, fsync, rename), tags.
//! - [`auth`]: the bearer-token table (roles per method, constant-time compare).
//! - [`grpc`]: tonic adapters and the edge layer every call passes; the only code that
//!   builds a `tonic::Status`.
//! - [`server`]: `run(listener, cfg, shutdown)` with health and reflection.
#![warn(missing_docs)]

pub mod auth;
pub mod grpc;
pub mod ingest;
pub mod queue;
pub mod registry;
pub mod server;

use serde::{Deserialize, Serialize};

/// `[broker]`: queue and registry settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BrokerConfig {
    /// Address to listen on (separate-process mode). Default "127.0.0.1:50051".
    pub listen: String,
    /// Queue bound in bytes of chunk payload; ingest waits when full (keeps actors close to
    /// the learner's policy). Default 64 MiB.
    pub queue_bytes: u64,
    /// Chunks older than latest - max_policy_lag versions are dropped at pull. Default 4.
    pub max_policy_lag: u64,
    /// Largest accepted T x N per chunk. Default 65536.
    pub max_transitions: u64,
    /// Largest message the broker decodes on the `Trajectories` service (an Ingest chunk or a
    /// Publish snapshot), checked against its length prefix before any of it is buffered; a
    /// larger chunk ends its Ingest stream with RESOURCE_EXHAUSTED. Default 64 MiB (a MOVE
    /// chunk of 24 steps x 32 robots is ~4 MB).
    pub max_message_bytes: u64,
    /// HTTP/2 flow-control window per stream (the connection's is twice this): what one
    /// client can have in flight that the broker has not read yet. The broker's memory is
    /// about `queue_bytes` + clients x (this + one chunk). Default 128 KiB: 640 MB/s per actor
    /// at a LAN's 0.2 ms round trip, 2.6 MB/s at 50 ms (a MOVE actor core makes ~5.5 MB/s:
    /// raise it for actors across a WAN).
    pub stream_window_bytes: u64,
    /// Registry folder; empty means `<run-dir>/registry` (single node) or `registry`.
    pub registry_dir: String,
    /// Snapshot versions the registry keeps besides the tagged ones (`latest`, `promoted`,
    /// ...); older ones and their blobs are deleted. 0 keeps every version. Default 32 (the
    /// learner publishes every update: a default flat run makes 4,500 versions of 1.6 MB).
    pub keep_versions: usize,
}

impl Default for BrokerConfig {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:50051".into(),
            queue_bytes: 64 << 20,
            max_policy_lag: 4,
            max_transitions: 65536,
            max_message_bytes: 64 << 20,
            stream_window_bytes: 128 << 10,
            registry_dir: String::new(),
            keep_versions: 32,
        }
    }
}
