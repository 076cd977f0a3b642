//! The `gallop` binary's pieces, as a library: the CLI (`src/main.rs`) wires them, and the
//! tests (and, with the `fuzz` feature, the fuzz targets in `fuzz/`) call them directly.
//! See ARCHITECTURE.md's code map.
//!
//! `config` and `progress` are leaves; `wiring` builds what several commands need from a
//! config; `train`, `eval`, `ops` and `bench` are the commands by job.
pub mod bench;
pub mod cluster;
pub mod config;
pub mod eval;
#[cfg(any(test, feature = "fuzz"))]
pub mod fuzz;
pub mod ops;
pub mod progress;
pub mod robot;
pub mod train;
pub mod wiring;
