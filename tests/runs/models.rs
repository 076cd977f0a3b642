//! The committed models (`models/*.toml`, written by `models/add.sh`): every card's onnx has
//! the card's sha256, loads as a Gallop snapshot, and its manifest agrees with the config it
//! was trained with (history length, terrain scan, recurrent state), which loads.
use gallop::config::GallopConfig;
use gallop_deploy::policy::Policy;
use std::path::Path;

#[derive(serde::Deserialize)]
#[allow(dead_code)]
struct Card {
    onnx: String,
    sha256: String,
    config: String,
    command: String,
    iteration: u64,
    samples: u64,
    wall_s: u64,
    commit: String,
    date: String,
}

#[test]
fn every_committed_model_matches_its_card() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let mut cards = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if !name.ends_with(".toml") || name.ends_with(".config.toml") {
            continue;
        }
        cards += 1;
        let card: Card = toml::from_str(&std::fs::read_to_string(&path).unwrap())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let onnx = std::fs::read(dir.join(&card.onnx)).unwrap();
        let policy = Policy::load_verified(&onnx, &card.sha256, 1)
            .unwrap_or_else(|e| panic!("{name}: {} against its card: {e}", card.onnx));
        let cfg = GallopConfig::load(Some(&dir.join(&card.config)))
            .unwrap_or_else(|e| panic!("{name}: {}: {e:#}", card.config));
        let m = &policy.manifest;
        assert_eq!(m.scan_dim as usize, cfg.learner.scan_dim, "{name}: scan");
        assert_eq!(m.scan_dim as usize, cfg.env.scan.len(), "{name}: the env's scan");
        if cfg.learner.network == gallop_learner::config::Network::Mlp {
            assert_eq!(m.history_len as usize, cfg.learner.history_frames, "{name}: history");
        }
        assert!(card.samples > 0 && card.iteration > 0 && !card.command.is_empty(), "{name}");
    }
    assert!(cards > 0, "no model cards in {}", dir.display());
}
