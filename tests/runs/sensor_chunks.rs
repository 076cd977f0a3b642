//! Sensor frames from the actor's rollout through broker validation into a learner batch:
//! each unique frame travels once, every transition points at the frame its policy saw.
use gallop_actor::rollout::Rollout;
use gallop_deploy::policy::Policy;
use gallop_learner::config::{LearnerConfig, SurroundAttention};
use gallop_learner::export::{export_onnx, test_manifest};
use gallop_learner::ppo::{Ppo, default_device};
use gallop_learner::storage::Batch;
use gallop_sim::env::{EnvConfig, VecEnv};
use gallop_sim::robot::RobotModel;
use gallop_sim::sim::SimConfig;

fn policy(n: usize) -> Policy {
    let ppo = Ppo::new(
        LearnerConfig { actor_hidden: vec![16], critic_hidden: vec![16], ..Default::default() },
        default_device(),
    );
    let m = test_manifest(vec![0]);
    Policy::load(&export_onnx(&ppo.model, None, &m), n).unwrap()
}

/// `n` robots on a 3-level curriculum grid with every sensor on.
fn sensing_rollout(n: usize, seed: u64, id: &str, rollout_seed: u64) -> Rollout {
    let mut cfg = EnvConfig { num_envs: n, ..Default::default() };
    cfg.terrain.enabled = true;
    cfg.terrain.num_levels = 3;
    cfg.sensors.enabled = true;
    let env = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, seed);
    Rollout::new(env, id.into(), rollout_seed)
}

#[test]
fn frames_are_pooled_validated_and_gathered() {
    let n = 3;
    let mut ro = sensing_rollout(n, 2, "sensor-test", 1);
    let p = policy(n);
    let t = 20;
    let chunks: Vec<_> = (0..2).map(|_| ro.collect(&p, 1, t).unwrap()).collect();
    for c in &chunks {
        gallop_broker::ingest::validate(c, 1 << 20, Some(0)).unwrap();
        // 10 Hz frames under a 50 Hz policy: about (t / 5 + 1) frames per robot, not t + 1.
        let f = c.depth_frames.as_ref().unwrap().shape[0] as usize;
        assert!(
            f >= n * (t / 5) && f <= n * (t / 5 + 2),
            "{f} depth frames for {n} robots x {} steps",
            t + 1
        );
    }
    let b = Batch::from_chunks(&chunks).unwrap();
    let s = b.sensors.as_ref().expect("sensor batch");
    assert_eq!((b.t, b.n), (t, 2 * n));
    assert_eq!(s.depth_hw, [24, 32]);
    // Row t (after the last step) of the second chunk is what the env shows now.
    for e in 0..n {
        let (_, now) = ro.env.depth_frame(e).unwrap();
        assert_eq!(s.depth(t * b.n + n + e), now, "env {e}: the bootstrap frame");
        let (_, cube) = ro.env.cube_frame(e).unwrap();
        assert_eq!(s.cube(t * b.n + n + e), cube);
    }
    // Consecutive steps mostly share a frame; the indices into the merged pool stay in range.
    let same = (0..t).filter(|&k| s.depth_index[k * b.n] == s.depth_index[(k + 1) * b.n]).count();
    assert!(same >= t / 2, "frames repeat between refreshes: {same} of {t}");
    assert!(s.depth_index.iter().all(|&k| (k as usize) < s.num_depth_frames()));
    assert!(s.foot.iter().all(|x| x.is_finite()) && s.foot.len() == (t + 1) * b.n * 36);
    // Each chunk says where its time went; the parts are thread time within the rollout's.
    for c in &chunks {
        let sums = &c.episodes.as_ref().unwrap().sums;
        let part = |k: &str| sums.get(&format!("time_us.{k}")).copied().unwrap_or(-1.0);
        let (physics, sensing, inference, rollout) =
            (part("physics"), part("sensing"), part("inference"), part("rollout"));
        assert!(physics > 0.0 && sensing > 0.0 && inference > 0.0, "{sums:?}");
        assert!(physics + sensing + inference <= rollout, "{sums:?}");
        // The thread's CPU time is within its wall time (and the clock is there on Linux).
        let cpu = part("rollout_cpu");
        assert!(cpu > 0.0 && cpu <= rollout * 1.01 + 100.0, "{sums:?}");
    }
}

#[test]
fn psnet_learner_updates_on_rollout_chunks() {
    use gallop_learner::ppo_psnet::PsNetPpo;
    use gallop_learner::psnet::{LossWeights, PsNetConfig};
    let n = 4;
    let mut ro = sensing_rollout(n, 4, "psnet-test", 2);
    let p = policy(n);
    let chunks: Vec<_> = (0..2).map(|_| ro.collect(&p, 1, 20).unwrap()).collect();
    let batch = Batch::from_chunks(&chunks).unwrap();
    let lcfg = LearnerConfig { num_learning_epochs: 2, num_mini_batches: 2, ..Default::default() };
    let mut learner =
        PsNetPpo::new(lcfg, PsNetConfig::small(), LossWeights::default(), default_device());
    for _ in 0..2 {
        let st = learner.update(&batch).unwrap();
        assert!(
            st.ppo.total.is_finite() && st.ppo.kl.is_finite() && st.ppo.grad_norm > 0.0,
            "{st:?}"
        );
        for k in ["kl", "obs", "vel", "front", "contrast"] {
            assert!(st.aux[k].is_finite(), "{k}: {st:?}");
        }
        // Every term but the KL (zero at a fresh init) reaches the shared trunk.
        for k in ["ppo", "obs", "vel", "front", "contrast"] {
            assert!(
                st.trunk_grad_norm[k] > 0.0,
                "{k} puts no gradient on the trunk: {:?}",
                st.trunk_grad_norm
            );
        }
        assert!(st.collapse > 0.0 && st.collapse < 1.0, "{}", st.collapse);
    }
    // The ablations run through the same code: without the contrastive term it is absent.
    let mut wo_cl = PsNetPpo::new(
        LearnerConfig { num_learning_epochs: 1, num_mini_batches: 2, ..Default::default() },
        PsNetConfig {
            surround_attention: SurroundAttention::SelfAttention,
            ..PsNetConfig::small()
        },
        LossWeights { contrast: 0.0, ..Default::default() },
        default_device(),
    );
    let st = wo_cl.update(&batch).unwrap();
    assert_eq!(st.aux["contrast"], 0.0);
    // Without sensors the PS-Net learner refuses the batch by name.
    let mut plain = batch.clone();
    plain.sensors = None;
    assert!(learner.update(&plain).unwrap_err().contains("env.sensors.enabled"));
}

/// Single-node turns (`run.take_turns`): while the learner's flag is up the rollout does not
/// step, and the chunk says how long it paused.
#[test]
fn a_paused_rollout_waits_for_the_learner_and_counts_it() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    let busy = Arc::new(AtomicBool::new(true));
    let flag = busy.clone();
    let (ready_tx, ready) = std::sync::mpsc::channel();
    let worker = std::thread::spawn(move || {
        let mut ro = Rollout::new(
            VecEnv::new(
                &RobotModel::lite3(),
                &SimConfig::default(),
                &EnvConfig { num_envs: 2, ..Default::default() },
                1,
            ),
            "turns".into(),
            1,
        );
        ro.pause = Some(flag);
        let p = policy(2);
        ready_tx.send(()).unwrap();
        let chunk = ro.collect(&p, 1, 4).unwrap();
        (chunk, ro.paused_s)
    });
    ready.recv().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(300));
    assert!(!worker.is_finished(), "the rollout stepped during the learner's turn");
    busy.store(false, Ordering::Release);
    let (chunk, paused_s) = worker.join().unwrap();
    assert_eq!(chunk.num_steps, 4);
    let sums = &chunk.episodes.as_ref().unwrap().sums;
    let paused = sums["time_us.paused"];
    assert!(paused_s >= 0.2 && (paused - paused_s * 1e6).abs() < 1.0, "{paused_s} {sums:?}");
    assert!(paused <= sums["time_us.rollout"], "{sums:?}");
}
