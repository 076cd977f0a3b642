//! Broker, learner and two actors as separate OS processes: training goes on when one actor
//! is killed mid-stream.
use crate::common::{gallop, metrics, tiny_config};
use std::io::{BufRead, BufReader};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

struct Kill(Child);
impl Drop for Kill {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn killing_an_actor_does_not_stop_training() {
    let dir = tempfile::tempdir().unwrap();
    let mut broker = Kill(
        gallop()
            .args(["broker", "--listen", "127.0.0.1:0", "--registry"])
            .arg(dir.path().join("registry"))
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut line = String::new();
    BufReader::new(broker.0.stderr.take().unwrap()).read_line(&mut line).unwrap();
    let addr = line.trim().rsplit(' ').next().unwrap().to_string();
    let url = format!("http://{addr}");
    let run = dir.path().join("run");
    let iters = 30;
    let mut learner = Kill(
        gallop()
            .args(["learner", "--broker", &url, "--config"])
            .arg(tiny_config())
            .arg("--run-dir")
            .arg(&run)
            .args(["--iterations", &iters.to_string()])
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let actor = |seed: &str| {
        Kill(
            gallop()
                .args(["actor", "--broker", &url, "--seed", seed, "--config"])
                .arg(tiny_config())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        )
    };
    let mut a1 = actor("1");
    let _a2 = actor("2");
    // Kill actor 1 once training is under way (it is streaming chunks then).
    let t0 = Instant::now();
    while metrics(&run).len() < 2 {
        assert!(t0.elapsed() < Duration::from_secs(240), "no training progress");
        std::thread::sleep(Duration::from_millis(200));
    }
    a1.0.kill().unwrap();
    a1.0.wait().unwrap();
    let killed_at = metrics(&run).len();
    let status = loop {
        if let Some(s) = learner.0.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(480), "learner did not finish");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(status.success());
    let m = metrics(&run);
    assert_eq!(m.len(), iters);
    assert!(killed_at < iters, "some iterations ran after the kill");
    // Nothing invalid reached the learner: the broker rejected no chunk (partial chunks never decode).
    assert_eq!(m.last().unwrap()["broker"]["chunks_rejected"], 0);
}

fn spawn_broker(registry: &std::path::Path, listen: &str) -> (Kill, String) {
    let mut broker = Kill(
        gallop()
            .args(["broker", "--listen", listen, "--registry"])
            .arg(registry)
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut line = String::new();
    let mut err = BufReader::new(broker.0.stderr.take().unwrap());
    err.read_line(&mut line).unwrap();
    // Keep reading: the broker's later log lines must not meet a closed pipe.
    std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
    (broker, line.trim().rsplit(' ').next().unwrap().to_string())
}

/// A broker process with its registry and run folder in a temp dir, and the learner and
/// actor commands against it (tiny config).
struct Local {
    dir: tempfile::TempDir,
    registry: std::path::PathBuf,
    run: std::path::PathBuf,
    addr: String,
    url: String,
}

impl Local {
    fn start() -> (Self, Kill) {
        let dir = tempfile::tempdir().unwrap();
        let registry = dir.path().join("registry");
        let (broker, addr) = spawn_broker(&registry, "127.0.0.1:0");
        let run = dir.path().join("run");
        (Self { url: format!("http://{addr}"), dir, registry, run, addr }, broker)
    }

    /// A learner for 100,000 iterations (never done in a test) with `extra` flags.
    fn learner(&self, extra: &[&str], stderr: Stdio) -> Kill {
        let mut c = gallop();
        c.args(["learner", "--broker", &self.url, "--config"])
            .arg(tiny_config())
            .arg("--run-dir")
            .arg(&self.run)
            .args(["--iterations", "100000"])
            .args(extra);
        Kill(c.env("GALLOP_LOG", "info").stderr(stderr).spawn().unwrap())
    }

    fn actor(&self) -> Kill {
        Kill(
            gallop()
                .args(["actor", "--broker", &self.url, "--config"])
                .arg(tiny_config())
                .stderr(Stdio::null())
                .spawn()
                .unwrap(),
        )
    }
}

fn last_iteration(run: &std::path::Path) -> u64 {
    metrics(run).last().map(|m| m["iteration"].as_u64().unwrap()).unwrap_or(0)
}

fn wait_exit(c: &mut Child, what: &str, secs: u64) -> std::process::ExitStatus {
    let mut status = None;
    wait_until(what, secs, || {
        status = c.try_wait().unwrap();
        status.is_some()
    });
    status.unwrap()
}

fn wait_until(what: &str, secs: u64, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(t0.elapsed() < Duration::from_secs(secs), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The cluster's faults without containers: the broker is SIGKILLed and started again on
/// the same port and registry, then the learner is SIGKILLed and started again with
/// `--auto-resume`. The learner rides out the broker outage (no crash), resumes from its
/// checkpoint, and `metrics.jsonl` holds every iteration exactly once. `gallop health`,
/// `policies --verify` and `stats` work against the restarted broker.
#[test]
fn broker_and_learner_restarts_keep_every_iteration_once() {
    let (local, broker) = Local::start();
    let (registry, run, addr, url) = (&local.registry, &local.run, &local.addr, &local.url);
    let learner = |log: &std::path::Path| {
        local.learner(&["--auto-resume"], std::fs::File::create(log).unwrap().into())
    };
    let mut l1 = learner(&local.dir.path().join("learner1.log"));
    let _actor = local.actor();
    wait_until("3 iterations", 240, || last_iteration(run) >= 3);
    let ok = |args: &[&str]| gallop().args(args).output().unwrap();
    assert!(ok(&["health", url]).status.success());

    // The broker dies and comes back on the same address and registry.
    drop(broker);
    std::thread::sleep(Duration::from_millis(1500));
    let down = last_iteration(run);
    assert!(
        !ok(&["health", url, "--timeout-s", "1"]).status.success(),
        "health passed with the broker down"
    );
    let (_broker, addr2) = spawn_broker(registry, addr);
    assert_eq!(&addr2, addr);
    wait_until("training after the broker restart", 120, || last_iteration(run) >= down + 3);
    assert!(l1.0.try_wait().unwrap().is_none(), "the learner exited during the broker outage");
    let policies = ok(&["policies", "--broker", url, "--verify"]);
    assert!(policies.status.success(), "{}", String::from_utf8_lossy(&policies.stderr));
    let listed = String::from_utf8_lossy(&policies.stdout)
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .collect::<Vec<_>>();
    assert!(!listed.is_empty() && listed.iter().all(|p| p["verified"] == true));
    let stats: serde_json::Value =
        serde_json::from_slice(&ok(&["stats", "--broker", url]).stdout).unwrap();
    assert!(stats["chunks_accepted"].as_u64().unwrap() > 0);

    // The learner is SIGKILLed (past its checkpoint at 20 iterations) and started again.
    wait_until("a checkpoint", 240, || last_iteration(run) >= 22);
    l1.0.kill().unwrap();
    l1.0.wait().unwrap();
    let killed_at = last_iteration(run);
    let log2 = local.dir.path().join("learner2.log");
    let _l2 = learner(&log2);
    wait_until("the resumed learner to pass its old iteration", 240, || {
        last_iteration(run) > killed_at
    });
    let log = std::fs::read_to_string(&log2).unwrap();
    assert!(log.contains("resuming the run in") && log.contains("at iteration 20"), "{log}");
    let its: Vec<u64> = metrics(run).iter().map(|m| m["iteration"].as_u64().unwrap()).collect();
    assert_eq!(its, (1..=its.len() as u64).collect::<Vec<_>>(), "every iteration once, in order");
}

/// SIGTERM (docker stop, Kubernetes) stops the learner gracefully: exit code 0, and its last
/// checkpoint is the last iteration in `metrics.jsonl`. The broker exits 0 too, with an
/// actor's ingest stream still open.
#[test]
fn sigterm_stops_learner_and_broker_gracefully() {
    let (local, mut broker) = Local::start();
    let run = &local.run;
    let mut learner = local.learner(&[], Stdio::null());
    let _actor = local.actor();
    wait_until("3 iterations", 240, || last_iteration(run) >= 3);
    let term = |c: &Child| {
        assert!(
            std::process::Command::new("kill")
                .args(["-TERM", &c.id().to_string()])
                .status()
                .unwrap()
                .success()
        )
    };
    term(&learner.0);
    let status = wait_exit(&mut learner.0, "the learner to stop on SIGTERM", 60);
    assert!(status.success(), "learner exit: {status:?}");
    let ckpt = std::fs::read(run.join("checkpoints/latest.bin")).unwrap();
    let n = u64::from_le_bytes(ckpt[8..16].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&ckpt[16..16 + n]).unwrap();
    assert_eq!(
        header["iteration"].as_u64().unwrap(),
        last_iteration(run),
        "checkpoint at the last logged iteration"
    );
    term(&broker.0);
    let status = wait_exit(&mut broker.0, "the broker to stop on SIGTERM", 20);
    assert!(status.success(), "broker exit: {status:?}");
}

/// The broker SIGKILLed again and again while the learner publishes a snapshot every
/// iteration (~10 a second with the tiny config): after each restart the registry opens,
/// every listed version's blob verifies, `latest` is there, and no temp file of a cut-short
/// write is left; the learner rides out every outage.
#[test]
fn broker_sigkilled_mid_publish_keeps_its_registry_consistent() {
    let (local, broker) = Local::start();
    let (registry, run, addr, url) = (&local.registry, &local.run, &local.addr, &local.url);
    let mut learner = local.learner(&[], Stdio::null());
    let _actor = local.actor();
    wait_until("3 iterations", 240, || last_iteration(run) >= 3);
    let mut broker = Some(broker);
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let kills = 8;
    for k in 0..kills {
        // A pseudo-random moment in the publish stream: 50-550 ms after the broker is up.
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        std::thread::sleep(Duration::from_millis(50 + rng % 500));
        drop(broker.take());
        let leftovers: Vec<String> = std::fs::read_dir(registry)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
        let (b, a) = spawn_broker(registry, addr);
        assert_eq!(&a, addr);
        // The new broker's own writes in flight (`.NAME.tmp-PID` with its pid) are not
        // leftovers: the learner publishes again as soon as it reconnects.
        let live = format!(".tmp-{}", b.0.id());
        broker = Some(b);
        let out = gallop().args(["policies", "--broker", url, "--verify"]).output().unwrap();
        assert!(
            out.status.success(),
            "kill {k}: {} (registry held {leftovers:?})",
            String::from_utf8_lossy(&out.stderr)
        );
        let listed: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert!(
            listed.iter().any(|p| p["tags"].as_array().unwrap().iter().any(|t| t == "latest")),
            "kill {k}: no latest"
        );
        let tmp: Vec<String> = std::fs::read_dir(registry)
            .unwrap()
            .flatten()
            .chain(std::fs::read_dir(registry.join("blobs")).unwrap().flatten())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp-") && !n.ends_with(&live))
            .collect();
        assert!(tmp.is_empty(), "kill {k}: temp files left after reopening: {tmp:?}");
    }
    let before = last_iteration(run);
    wait_until("training after the last restart", 120, || last_iteration(run) > before + 2);
    assert!(
        learner.0.try_wait().unwrap().is_none(),
        "the learner exited during the broker's restarts"
    );
}
