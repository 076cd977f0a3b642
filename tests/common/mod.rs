//! Helpers for end-to-end tests through the real `gallop` binary.
#![allow(dead_code)]
use std::path::{Path, PathBuf};
use std::process::Command;

pub fn gallop() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gallop"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

pub fn tiny_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/test/tiny.toml")
}

/// Every line of `metrics.jsonl` as JSON.
pub fn metrics(run_dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .map(|l| serde_json::from_str(l).expect("metrics line is JSON"))
        .collect()
}
