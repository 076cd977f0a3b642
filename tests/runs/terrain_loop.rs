//! The curriculum terrain, domain randomisation and every sensor through the single-node loop
//! (its own test binary, so it does not share the CPU with the learning test).
use crate::common::{gallop, metrics};

#[test]
fn terrain_curriculum_runs_through_the_loop() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let cfg =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/test/terrain_tiny.toml");
    let out = gallop()
        .args(["train", "--config"])
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&run)
        .args(["--iterations", "6"])
        .output()
        .unwrap();
    assert!(out.status.success(), "train failed: {}", String::from_utf8_lossy(&out.stderr));
    let m = metrics(&run);
    assert_eq!(m.len(), 6);
    // Every terrain type has robots on it, and its mean level is logged.
    let last = &m[5];
    for t in ["flat", "rough", "stairs_up", "stairs_down", "platform", "gap", "overhang", "mixed"] {
        let level = last["terrain_level"][t]
            .as_f64()
            .unwrap_or_else(|| panic!("terrain_level.{t} missing: {last}"));
        assert!((0.0..4.0).contains(&level), "{t}: {level}");
    }
    // 2 s episodes: robots finished episodes and the curriculum moved some of them.
    let moves: u64 = m
        .iter()
        .map(|l| {
            l["curriculum"]["promoted"].as_u64().unwrap_or(0)
                + l["curriculum"]["demoted"].as_u64().unwrap_or(0)
        })
        .sum();
    assert!(moves > 0, "no curriculum move in 6 iterations");
}
