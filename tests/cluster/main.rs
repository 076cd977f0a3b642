//! Cluster tests: the broker, learner and actors as real processes over gRPC (restarts,
//! crashes, security, load).
//! One test binary per theme: each file below was its own binary before (old name -> the
//! module of the same name here).
#[path = "../common/mod.rs"]
mod common;

mod crash;
mod load;
mod processes;
mod security;
