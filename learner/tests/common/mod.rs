//! Shared helpers for learner tests: a small config and a synthetic batch.
#![allow(dead_code)]
use gallop_learner::config::LearnerConfig;
use gallop_learner::storage::Batch;
use gallop_proto::obs_spec::{NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};

pub fn small_config() -> LearnerConfig {
    LearnerConfig {
        actor_hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        num_learning_epochs: 2,
        num_mini_batches: 2,
        seed: 5,
        ..Default::default()
    }
}

/// A deterministic batch of T x n transitions with pseudo-random contents.
pub fn synthetic_batch(t: usize, n: usize, salt: u32) -> Batch {
    let mut s = 0x1234_5678u32 ^ salt;
    let mut r = move || {
        s ^= s << 13;
        s ^= s >> 17;
        s ^= s << 5;
        (s as f32 / u32::MAX as f32) * 2.0 - 1.0
    };
    let len = t * n;
    let mut b = Batch {
        t,
        n,
        obs: (0..len * POLICY_OBS_DIM).map(|_| r()).collect(),
        privileged: (0..len * PRIVILEGED_OBS_DIM).map(|_| r()).collect(),
        actions: (0..len * NUM_JOINTS).map(|_| r()).collect(),
        log_probs: vec![0.0; len],
        rewards: (0..len).map(|_| r()).collect(),
        dones: (0..len).map(|i| (i % 7 == 3) as u8 as f32).collect(),
        timeouts: vec![0.0; len],
        last_privileged: (0..n * PRIVILEGED_OBS_DIM).map(|_| r()).collect(),
        stats: Default::default(),
        last_obs: (0..n * POLICY_OBS_DIM).map(|_| r()).collect(),
        state0: Vec::new(),
        state_dim: 0,
        sensors: None,
        scan_dim: 0,
        scan: Vec::new(),
        last_scan: Vec::new(),
    };
    // Behaviour log-probs of a unit Gaussian at zero mean (close to a fresh policy).
    for i in 0..len {
        b.log_probs[i] = (0..NUM_JOINTS)
            .map(|j| -0.5 * b.actions[i * NUM_JOINTS + j].powi(2) - 0.918_938_5)
            .sum();
    }
    b
}
