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

/// Every message of an MCAP file: (topic, schema name, log time in s, payload).
pub fn mcap_messages(path: &Path) -> Vec<(String, String, f64, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            let schema = m.channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
            (m.channel.topic.clone(), schema, m.log_time as f64 * 1e-9, m.data.into_owned())
        })
        .collect()
}

/// The `/log` lines of an MCAP file.
pub fn mcap_logs(path: &Path) -> Vec<String> {
    use prost::Message;
    mcap_messages(path)
        .into_iter()
        .filter(|m| m.0 == "/log")
        .map(|m| foxglove::schemas::Log::decode(&m.3[..]).unwrap().message)
        .collect()
}

/// A standing policy: its last layer is zero, so every action is 0 (the default pose).
pub fn standing_onnx() -> Vec<u8> {
    use burn::module::Param;
    use gallop_learner::config::LearnerConfig;
    use gallop_learner::export::{export_onnx, test_manifest};
    use gallop_learner::ppo::{Ppo, default_device};
    let mut ppo = Ppo::new(
        LearnerConfig { actor_hidden: vec![16], critic_hidden: vec![16], ..Default::default() },
        default_device(),
    );
    let last = ppo.model.actor.layers.last_mut().unwrap();
    last.weight = Param::from_tensor(last.weight.val().zeros_like());
    last.bias = last.bias.take().map(|b| Param::from_tensor(b.val().zeros_like()));
    export_onnx(&ppo.model, None, &test_manifest(vec![0]))
}
