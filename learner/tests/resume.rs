//! A checkpoint restores everything: the resumed learner's next update equals the original's.
mod common;
use gallop_learner::checkpoint;
use gallop_learner::optim::read_params;
use gallop_learner::ppo::{default_device, Ppo};

#[test]
fn resume_gives_the_same_next_update() {
    let mut a = Ppo::new(common::small_config(), default_device());
    for k in 0..3 {
        a.update(&common::synthetic_batch(8, 4, k));
    }
    let bytes = checkpoint::to_bytes(&a, serde_json::json!({"total_steps": 96}));
    let (mut b, runner) = checkpoint::from_bytes(&bytes, default_device()).unwrap();
    assert_eq!(runner["total_steps"], 96);
    assert_eq!(b.iteration, 3);
    assert_eq!(b.lr, a.lr, "the adaptive learning rate is restored");
    assert_eq!(read_params(&b.model), read_params(&a.model));
    let next = common::synthetic_batch(8, 4, 99);
    let sa = a.update(&next);
    let sb = b.update(&next);
    assert_eq!(b.iteration, 4);
    assert_eq!(sa, sb, "same losses");
    assert_eq!(a.lr, b.lr);
    assert_eq!(read_params(&a.model), read_params(&b.model), "same weights after the next update");
    assert_eq!(a.adam, b.adam);
}

#[test]
fn corrupt_checkpoints_are_named_errors() {
    let a = Ppo::new(common::small_config(), default_device());
    let bytes = checkpoint::to_bytes(&a, serde_json::Value::Null);
    assert!(checkpoint::from_bytes(&bytes[..bytes.len() - 10], default_device()).unwrap_err().contains("truncated"));
    assert!(checkpoint::from_bytes(b"not a checkpoint at all", default_device()).unwrap_err().contains("magic"));
}

#[test]
fn ppo_improves_a_fixed_batch_objective() {
    // On a fixed batch, repeated updates reduce the value loss (the critic fits returns).
    let mut p = Ppo::new(common::small_config(), default_device());
    let batch = common::synthetic_batch(16, 8, 4);
    let first = p.update(&batch);
    let mut last = first.clone();
    for _ in 0..20 {
        last = p.update(&batch);
    }
    assert!(last.value < first.value, "value loss {} -> {}", first.value, last.value);
    assert!(first.surrogate.is_finite() && last.kl.is_finite());
}
