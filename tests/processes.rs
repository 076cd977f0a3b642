//! Broker, learner and two actors as separate OS processes: training goes on when one actor
//! is killed mid-stream.
mod common;
use common::{gallop, metrics, tiny_config};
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
    let actor = |seed: &str| Kill(gallop().args(["actor", "--broker", &url, "--seed", seed, "--config"]).arg(tiny_config()).stderr(Stdio::null()).spawn().unwrap());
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
