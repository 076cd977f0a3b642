//! Every ablation preset trains through the single-node loop (at test sizes: each preset is
//! extended by a small override, so what runs is the preset's own network and loss choice).
use crate::common::{gallop, metrics};
use std::path::Path;

const SMALL: &str = r#"
[run]
iterations = 1
[env]
num_envs = 4
episode_length_s = 2.0
[env.terrain]
num_levels = 3
[env.sensors.depth]
resolution = [24, 32]
[actor]
num_actors = 1
chunk_steps = 10
[learner]
chunks_per_update = 2
num_learning_epochs = 1
num_mini_batches = 2
actor_hidden = [32]
critic_hidden = [32]
[learner.psnet]
depth = [24, 32]
token = 32
heads = 2
layers = 1
ff = 64
conv_channels = 8
gru = 32
actor_hidden = [32]
critic_hidden = [32]
decoder_hidden = [16]
"#;

#[test]
fn every_ablation_preset_trains_through_the_single_node_loop() {
    let dir = tempfile::tempdir().unwrap();
    let presets = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/ablations");
    for name in ["ours", "wo_cl", "wo_recon", "wo_ca", "baseline"] {
        let cfg = dir.path().join(format!("{name}.toml"));
        std::fs::write(
            &cfg,
            format!(
                "extends = {:?}\n{SMALL}",
                presets.join(format!("{name}.toml")).display().to_string()
            ),
        )
        .unwrap();
        let run = dir.path().join(name);
        let out = gallop()
            .args(["train", "--config"])
            .arg(&cfg)
            .arg("--run-dir")
            .arg(&run)
            .output()
            .unwrap();
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
        let m = metrics(&run);
        assert_eq!(m.len(), 1, "{name}");
        let ps = &m[0]["psnet"];
        match name {
            "baseline" => assert!(ps.is_null(), "the baseline is plain PPO"),
            "wo_cl" => assert_eq!(ps["aux"]["contrast"].as_f64(), Some(0.0)),
            "wo_recon" => assert_eq!(ps["trunk_grad_norm"]["obs"].as_f64(), Some(0.0)),
            _ => assert!(ps["trunk_grad_norm"]["contrast"].as_f64().unwrap() > 0.0, "{name}: {ps}"),
        }
    }
}
