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

/// The privileged teacher through the loop: chunks carry the terrain scan, the learner reads
/// it, the snapshot takes it (manifest `scan_dim`), and `eval` and the Table I harness run
/// the teacher with the scan computed for it.
#[test]
fn a_teacher_trains_on_the_terrain_scan_and_is_evaluated() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let cfg =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/test/teacher_tiny.toml");
    let out = gallop()
        .args(["train", "--config"])
        .arg(&cfg)
        .arg("--run-dir")
        .arg(&run)
        .args(["--iterations", "3"])
        .output()
        .unwrap();
    assert!(out.status.success(), "train failed: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(metrics(&run).len(), 3);
    let snap = run.join("snapshots/latest.onnx");
    let policy = gallop_deploy::policy::Policy::load(&std::fs::read(&snap).unwrap(), 1).unwrap();
    assert_eq!(policy.scan_len(), 410);
    let eval = gallop()
        .args(["eval", "--envs", "2", "--seconds", "1", "--policy"])
        .arg(&snap)
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(eval.status.success(), "eval failed: {}", String::from_utf8_lossy(&eval.stderr));
    // Table I's stairs rows: the harness computes the scan for it, and the column says what
    // it reads.
    let short = dir.path().join("short.toml");
    std::fs::write(
        &short,
        format!("extends = \"{}\"\n[table]\nlevels = 2\ntime_limit_s = 1.0\n", cfg.display()),
    )
    .unwrap();
    let table = gallop()
        .args(["eval", "--table", "--robots", "2", "--skill", "Stairs Traversal", "--config"])
        .arg(&short)
        .arg("--policy")
        .arg(&snap)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&table.stdout);
    assert!(table.status.success(), "table: {}", String::from_utf8_lossy(&table.stderr));
    assert!(text.contains("(privileged terrain)") && text.contains("Stairs"), "{text}");
    // On a config without the scan, eval says what is missing.
    let flat = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/test/tiny.toml");
    let bad = gallop()
        .args(["eval", "--envs", "2", "--seconds", "1", "--policy"])
        .arg(&snap)
        .arg("--config")
        .arg(&flat)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("env.scan"), "{err}");
}

/// Curriculum levels survive a resume: the checkpoint keeps where the robots were (per
/// terrain type, robot-steps per level), the resumed learner's snapshots carry it, and the
/// actors start their robots there. The resumed config starts every robot at level 0, so
/// without the levels carried over the first iteration would log level ~0 everywhere.
#[test]
fn curriculum_levels_survive_a_resume() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let train = |extra: &[&str], cfg: &std::path::Path| {
        let out = gallop()
            .args(["train", "--config"])
            .arg(cfg)
            .arg("--run-dir")
            .arg(&run)
            .args(extra)
            .output()
            .unwrap();
        assert!(out.status.success(), "train failed: {}", String::from_utf8_lossy(&out.stderr));
    };
    // terrain_tiny starts robots at levels 0..=3 of 4.
    train(&["--iterations", "2"], &root.join("configs/test/terrain_tiny.toml"));
    let (_, runner) = gallop_learner::checkpoint::load(
        &run.join("checkpoints/latest.bin"),
        gallop_learner::ppo::default_device(),
    )
    .unwrap();
    let kept = &runner["curriculum"];
    let mean_level = |counts: &serde_json::Value| {
        let c: Vec<f64> = counts.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        c.iter().enumerate().map(|(l, n)| l as f64 * n).sum::<f64>() / c.iter().sum::<f64>()
    };
    let types = kept.as_object().expect("the checkpoint keeps the curriculum");
    assert_eq!(types.len(), 8, "{kept}");
    let before: f64 = types.values().map(mean_level).sum::<f64>() / 8.0;
    assert!(before > 0.8, "robots spread over levels 0..=3: mean {before}");
    let easy = dir.path().join("easy.toml");
    std::fs::write(
        &easy,
        format!(
            "extends = \"{}\"\n[env.terrain]\nstart_level_max = 0\n",
            root.join("configs/test/terrain_tiny.toml").display()
        ),
    )
    .unwrap();
    let resume = run.display().to_string();
    train(&["--iterations", "3", "--resume", &resume], &easy);
    let m = metrics(&run);
    let first = &m[2]["terrain_level"];
    let after: f64 =
        first.as_object().unwrap().values().map(|v| v.as_f64().unwrap()).sum::<f64>() / 8.0;
    assert!(
        (after - before).abs() < 0.6,
        "the resumed robots start where they were: {after} against {before}"
    );
}
