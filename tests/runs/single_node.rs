//! `gallop train` end to end: a short single-node run learns, writes its run folder, and
//! `--resume` continues the iteration count.
use crate::common;
use crate::common::{gallop, metrics, tiny_config};

#[test]
fn short_run_learns_then_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // 160 iterations: at 120 the last-20 mean reward ranged 0.0013-0.0049 over runs (the
    // actors and the learner race, so no two runs are alike); at 160, 0.004-0.006.
    let iters = 160;
    let out = gallop()
        .args(["train", "--config"])
        .arg(tiny_config())
        .arg("--run-dir")
        .arg(&run)
        .args(["--iterations", &iters.to_string()])
        .output()
        .unwrap();
    assert!(out.status.success(), "train failed: {}", String::from_utf8_lossy(&out.stderr));
    let m = metrics(&run);
    assert_eq!(m.len(), iters, "one metrics line per iteration");
    for key in [
        "tracking_lin_vel",
        "tracking_ang_vel",
        "lin_vel_z",
        "collision",
        "action_rate",
        "smoothness",
    ] {
        assert!(m[0]["reward"].get(key).is_some(), "reward term {key} logged");
    }
    for key in [
        "surrogate",
        "value",
        "entropy",
        "kl",
        "learning_rate",
        "learning_rate_max",
        "grad_norm",
        "off_policy",
    ] {
        assert!(m[0]["loss"].get(key).is_some(), "loss term {key} logged");
    }
    // Turns (`run.take_turns`, on by default): the actors paused for the learner's updates,
    // and every iteration says how long (µs per transition) next to the rest of the time.
    for key in ["paused", "blocked", "rollout", "rollout_cpu", "physics", "inference"] {
        assert!(
            m.iter().all(|l| l["diag"]
                .get(format!("time_us.{key}"))
                .is_some_and(|v| v.as_f64().unwrap() >= 0.0)),
            "time_us.{key} logged"
        );
    }
    let paused: f64 = m.iter().map(|l| l["diag"]["time_us.paused"].as_f64().unwrap()).sum();
    assert!(paused > 0.0, "the actors never paused for the learner");
    // Learning: the robots stop sitting on their shanks and start tracking. The mean step
    // reward of the last 20 iterations is clearly above that of the first ones (iterations
    // 2-11: the very first batch starts from freshly spawned, still standing robots).
    let r = |i: usize| m[i]["mean_reward"].as_f64().unwrap();
    let early = (1..11).map(r).sum::<f64>() / 10.0;
    let late = (iters - 20..iters).map(r).sum::<f64>() / 20.0;
    assert!(late > early + 1.5e-3, "mean reward {early:.5} -> {late:.5}");
    // Run folder layout.
    assert!(run.join("snapshots/latest.onnx").exists());
    assert!(run.join("checkpoints/latest.bin").exists());
    assert!(run.join("config.toml").exists());
    let snaps = std::fs::read_dir(run.join("snapshots"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "onnx"))
        .count();
    assert!(snaps >= 2);

    // Evaluation of the trained snapshot with its mean actions: a tracking fraction in (0, 1],
    // every robot-step counted, and the same numbers for the same seed.
    let eval = || {
        let out = gallop()
            .args(["eval", "--policy"])
            .arg(run.join("snapshots/latest.onnx"))
            .arg("--config")
            .arg(tiny_config())
            .args(["--envs", "3", "--seconds", "2"])
            .output()
            .unwrap();
        assert!(out.status.success(), "eval failed: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let (e1, e2) = (eval(), eval());
    assert_eq!(e1, e2, "eval is deterministic for a seed");
    assert!(e1.contains(" 300 robot-steps"), "3 robots x 100 policy steps: {e1}");
    let frac: f64 = e1
        .split("velocity tracking: ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|x| x.parse().ok())
        .unwrap_or_else(|| panic!("no tracking line: {e1}"));
    assert!(frac > 0.0 && frac <= 1.0, "{e1}");

    // Resume: the iteration count continues from the checkpoint.
    let out = gallop()
        .args(["train", "--resume"])
        .arg(&run)
        .args(["--iterations", &(iters + 2).to_string()])
        .output()
        .unwrap();
    assert!(out.status.success(), "resume failed: {}", String::from_utf8_lossy(&out.stderr));
    let m2 = metrics(&run);
    assert_eq!(m2.len(), iters + 2);
    assert_eq!(m2[iters]["iteration"], (iters + 1) as u64);
    assert_eq!(m2[iters + 1]["iteration"], (iters + 2) as u64);
    assert!(
        m2[iters]["total_steps"].as_u64().unwrap() > m2[iters - 1]["total_steps"].as_u64().unwrap()
    );

    // Episodes: actor 0 recorded a whole one of the first policy it ran (and, when it got
    // that far in time, one past version 100: actor.record_every = 100), and a recording
    // cut short by a stop left nothing behind.
    let mut episodes: Vec<std::path::PathBuf> =
        std::fs::read_dir(run.join("episodes")).unwrap().map(|e| e.unwrap().path()).collect();
    episodes.sort();
    assert!(
        episodes.iter().all(|p| p.extension().is_some_and(|x| x == "mcap")),
        "only finished episodes: {episodes:?}"
    );
    let names: Vec<String> =
        episodes.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert!(names.first().is_some_and(|n| n.starts_with("v00000")), "{names:?}");
    let first = &episodes[0];
    let logs = common::mcap_logs(first);
    assert_eq!(logs.len(), 1, "one episode, one end: {logs:?}");
    assert!(logs[0].starts_with("episode ended"), "{logs:?}");
    let samples = common::mcap_messages(first).iter().filter(|m| m.0 == "/joint_states").count();
    assert!(samples > 10, "{samples} joint samples in the episode");
}

#[test]
fn config_errors_name_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[learner]\nlearning_rat = 0.1\n").unwrap();
    let out = gallop()
        .args(["train", "--config"])
        .arg(&bad)
        .arg("--run-dir")
        .arg(dir.path().join("r"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml") && err.contains("learning_rat"), "{err}");
}
