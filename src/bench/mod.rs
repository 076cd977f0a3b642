//! `gallop bench ...`: each benchmark prints Gallop next to its peer in one run. `sim`
//! (env-steps/s and ray casts against MuJoCo), `fidelity` (the same trajectories and policy
//! in MuJoCo), `learner` (training steps against PyTorch), `inference` (deploy latency
//! against onnxruntime); `peer` runs their Python peers.
pub mod fidelity;
pub mod inference;
pub mod learner;
pub mod peer;
pub mod sim;
