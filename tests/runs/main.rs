//! End-to-end runs of the binary: single-node training, the terrain loop, sensor chunks,
//! Table I, the ablation presets, MCAP recording and policy import.
//! One test binary per theme: each file below was its own binary before (old name -> the
//! module of the same name here).
#[path = "../common/mod.rs"]
mod common;

mod single_node;
mod terrain_loop;
mod sensor_chunks;
mod table;
mod ablations;
mod record;
mod import;
