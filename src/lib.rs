//! The `gallop` binary's pieces, as a library: the CLI (`src/main.rs`) wires them, and the
//! fuzz targets (`fuzz/`) and tests call them directly. See ARCHITECTURE.md's code map.
pub mod bench;
pub mod bench_fidelity;
pub mod bench_inference;
pub mod bench_learner;
pub mod certs;
pub mod chart;
pub mod config;
pub mod curves;
pub mod eval;
pub mod fuzz;
pub mod metrics;
pub mod ops;
pub mod progress;
pub mod promote;
pub mod single_node;
pub mod table;
