//! End-to-end runs of the binary: single-node training, the terrain loop, sensor chunks,
//! Table I, the ablation presets, MCAP recording and policy import.
//! One test binary per theme: each file below was its own binary before (old name -> the
//! module of the same name here).
#[path = "../common/mod.rs"]
mod common;

mod ablations;
mod import;
mod models;
mod record;
mod sensor_chunks;
mod single_node;
mod table;
mod terrain_loop;
