//! kill -9 at random points: single-node training (learner and broker in one process) is
//! SIGKILLed many times while it writes a checkpoint and a snapshot every iteration and
//! publishes each into the registry. After every kill, every checkpoint and snapshot on disk
//! is complete (it loads) or absent, the latest checkpoint holds exactly the weights of the
//! snapshot published for its iteration, and the registry reopens consistent (index, blobs,
//! tags, every digest verified). Each restart resumes from the latest checkpoint and the
//! iteration log stays consecutive. (That a resumed learner's next update equals the
//! uninterrupted one from the same state is `learner/tests/resume.rs`.)
//!
//! `GALLOP_CRASH_ROUNDS` sets the number of kills (default 30).
use crate::common;

use gallop_learner::rng::SplitMix64;
use std::path::Path;
use std::time::{Duration, Instant};

fn metrics_lines(run: &Path) -> usize {
    std::fs::read_to_string(run.join("metrics.jsonl")).map(|s| s.lines().count()).unwrap_or(0)
}

/// Temp files of cut writes under `dir` (their paths).
fn temp_names(dir: &Path) -> Vec<String> {
    let mut names = Vec::new();
    for sub in ["checkpoints", "snapshots", "registry", "registry/blobs"] {
        if let Ok(d) = std::fs::read_dir(dir.join(sub)) {
            names.extend(
                d.flatten()
                    .filter(|f| f.file_name().to_string_lossy().contains(".tmp-"))
                    .map(|f| f.path().display().to_string()),
            );
        }
    }
    names
}

/// Everything on disk is complete or absent; returns the latest checkpoint's iteration.
fn check(run: &Path) -> u64 {
    use gallop_learner::checkpoint;
    let device = gallop_learner::ppo::default_device();
    let mut newest = 0;
    for f in std::fs::read_dir(run.join("checkpoints")).unwrap().flatten() {
        let name = f.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let (agent, _) =
            checkpoint::load(&f.path(), device.clone()).unwrap_or_else(|e| panic!("{name}: {e}"));
        if let Some(k) = name.strip_prefix("ckpt_").and_then(|n| n.strip_suffix(".bin")) {
            assert_eq!(
                agent.iteration(),
                k.parse::<u64>().unwrap(),
                "{name} holds another iteration"
            );
            newest = newest.max(agent.iteration());
        }
    }
    for f in std::fs::read_dir(run.join("snapshots")).unwrap().flatten() {
        let name = f.file_name().to_string_lossy().into_owned();
        if !name.starts_with('.') {
            gallop_deploy::policy::Policy::load(&std::fs::read(f.path()).unwrap(), 1)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }
    // A restart resumes from latest.bin: no numbered checkpoint is newer.
    if run.join("checkpoints/latest.bin").exists() {
        let (latest, _) =
            checkpoint::load(&run.join("checkpoints/latest.bin"), device.clone()).unwrap();
        assert!(
            latest.iteration() >= newest,
            "latest.bin is iteration {}, ckpt_{newest:06}.bin newer",
            latest.iteration()
        );
    }
    // The newest checkpoint is the learner of the snapshot it published at that iteration.
    if newest > 0 {
        let (agent, _) =
            checkpoint::load(&run.join(format!("checkpoints/ckpt_{newest:06}.bin")), device)
                .unwrap();
        let snap = std::fs::read(run.join(format!("snapshots/policy_{newest:06}.onnx"))).unwrap();
        let published = gallop_deploy::policy::Policy::load(&snap, 1).unwrap();
        let restored =
            gallop_deploy::policy::Policy::load(&agent.export(&published.manifest), 1).unwrap();
        let mut rng = SplitMix64::new(newest);
        for _ in 0..3 {
            let obs: Vec<f32> = (0..published.obs_dim())
                .map(|_| rng.next_u64() as f32 / u64::MAX as f32 - 0.5)
                .collect();
            let (a, b) = (
                published.run_with_depth(&obs, &[], &vec![0.0; published.state_dim()]).unwrap(),
                restored.run_with_depth(&obs, &[], &vec![0.0; restored.state_dim()]).unwrap(),
            );
            assert_eq!(
                a.actions, b.actions,
                "checkpoint {newest} differs from its published snapshot"
            );
        }
    }
    // The registry reopens with every listed version intact and its tags pointing at them.
    let reg = gallop_broker::registry::Registry::open(run.join("registry"))
        .unwrap_or_else(|e| panic!("registry: {e}"));
    for p in reg.list() {
        reg.get(p.version).unwrap_or_else(|e| panic!("registry v{}: {e}", p.version));
    }
    let latest = reg.resolve("latest").expect("a latest tag");
    assert!(reg.info(latest).is_some());
    newest
}

#[test]
fn kill_9_mid_checkpoint_and_publish_leaves_whole_files_and_resumes() {
    let rounds: usize =
        std::env::var("GALLOP_CRASH_ROUNDS").ok().and_then(|s| s.parse().ok()).unwrap_or(30);
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let layer = dir.path().join("crash.toml");
    // A checkpoint, a numbered snapshot and a publish every iteration; no end in sight.
    std::fs::write(
        &layer,
        "[run]\niterations = 1000000\n[learner]\ncheckpoint_every = 1\n[promotion]\nevery = 0\n",
    )
    .unwrap();
    let mut rng = SplitMix64::new(20261218);
    let (mut cut_writes, mut last) = (0, 0u64);
    for round in 0..rounds {
        let mut cmd = common::gallop();
        cmd.arg("train").arg("--config").arg(common::tiny_config()).arg("--config").arg(&layer);
        if round == 0 {
            cmd.arg("--run-dir").arg(&run);
        } else {
            cmd.arg("--resume").arg(&run);
        }
        let mut child = cmd
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // Let it get past its resume point, then kill it at a random moment.
        let (start, before) = (Instant::now(), metrics_lines(&run));
        while metrics_lines(&run) < before + 2 {
            assert!(
                start.elapsed() < Duration::from_secs(120),
                "round {round}: no progress after a restart"
            );
            assert!(child.try_wait().unwrap().is_none(), "round {round}: the run exited");
            std::thread::sleep(Duration::from_millis(20));
        }
        std::thread::sleep(Duration::from_millis(rng.next_u64() % 400));
        child.kill().unwrap();
        child.wait().unwrap();
        cut_writes += usize::from(!temp_names(&run).is_empty());
        let newest = check(&run);
        assert!(
            newest >= last,
            "round {round}: the newest checkpoint went back from {last} to {newest}"
        );
        last = newest;
    }
    // A restart removes the temp files the kills left (new ones carry its own pid).
    let left = temp_names(&run);
    let mut child = common::gallop()
        .arg("train")
        .arg("--resume")
        .arg(&run)
        .arg("--config")
        .arg(common::tiny_config())
        .arg("--config")
        .arg(&layer)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let (start, before) = (Instant::now(), metrics_lines(&run));
    while metrics_lines(&run) < before + 1 {
        assert!(start.elapsed() < Duration::from_secs(120), "no progress after the last restart");
        std::thread::sleep(Duration::from_millis(20));
    }
    let still: Vec<&String> =
        left.iter().filter(|p| std::path::Path::new(p.as_str()).exists()).collect();
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(still.is_empty(), "temp files survived a restart: {still:?}");
    check(&run);
    // The iteration log over all the runs (a line the last kill cut short aside): every
    // iteration once, consecutive.
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let iterations: Vec<u64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|m| m["iteration"].as_u64().unwrap())
        .collect();
    assert!(
        iterations.windows(2).all(|w| w[1] == w[0] + 1),
        "iterations not consecutive: {iterations:?}"
    );
    eprintln!(
        "{rounds} kill -9 rounds: {cut_writes} left a write cut short; newest checkpoint iteration {last}; {} iterations logged",
        iterations.len()
    );
}
