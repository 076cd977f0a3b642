//! The GPU learner's path on the CPU: on a device other than flex every fused op takes
//! burn's own ops (`fused::reference_ops` forces that here), so a whole PPO update there must
//! come out as the fused one does, from a checkpoint of the same learner.
mod common;
use gallop_learner::agent::Agent;
use gallop_learner::checkpoint;
use gallop_learner::config::{LearnerConfig, LearnerDevice};
use gallop_learner::device;
use gallop_learner::fused::reference_ops;
use gallop_learner::optim::read_params;
use gallop_learner::ppo::{Ppo, default_device};

/// Total |a - b| over every weight, against the total distance `a` moved from `start`.
fn drift(start: &[Vec<f32>], a: &[Vec<f32>], b: &[Vec<f32>]) -> (f32, f32) {
    let flat = |v: &[Vec<f32>]| v.iter().flatten().copied().collect::<Vec<_>>();
    let (s, a, b) = (flat(start), flat(a), flat(b));
    let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum();
    let moved = a.iter().zip(&s).map(|(x, y)| (x - y).abs()).sum();
    (diff, moved)
}

#[test]
fn an_update_on_burns_own_ops_equals_the_fused_update() {
    let mut warm = Ppo::new(common::small_config(), default_device());
    warm.update(&common::synthetic_batch(8, 4, 1)).unwrap();
    let bytes = checkpoint::to_bytes(&Agent::Mlp(warm), serde_json::Value::Null);
    let load = || match checkpoint::from_bytes(&bytes, device::open(LearnerDevice::Cpu).unwrap())
        .unwrap()
        .0
    {
        Agent::Mlp(p) => p,
        Agent::PsNet(_) => unreachable!(),
    };
    let (mut fused, mut plain) = (load(), load());
    let start = read_params(&fused.model).values;
    let batch = common::synthetic_batch(8, 4, 2);
    let a = fused.update(&batch).unwrap();
    let b = reference_ops(|| plain.update(&batch)).unwrap();
    let close = |x: f32, y: f32| (x - y).abs() <= 1e-3 * (1e-3 + x.abs());
    for (name, x, y) in [
        ("surrogate", a.surrogate, b.surrogate),
        ("value", a.value, b.value),
        ("entropy", a.entropy, b.entropy),
        ("kl", a.kl, b.kl),
        ("grad_norm", a.grad_norm, b.grad_norm),
    ] {
        assert!(close(x, y), "{name}: fused {x} vs burn's ops {y}");
    }
    assert_eq!(a.learning_rate, b.learning_rate, "the adaptive rule took the same steps");
    assert_ne!(
        read_params(&fused.model).values,
        read_params(&plain.model).values,
        "reference_ops ran the fused ops"
    );
    let (diff, moved) =
        drift(&start, &read_params(&fused.model).values, &read_params(&plain.model).values);
    assert!(moved > 0.0 && diff < 1e-2 * moved, "weights: {diff} apart after moving {moved}");
}

#[test]
fn the_device_key_is_checked_and_a_missing_device_named() {
    // An unknown name is a config error naming the allowed ones (serde's, with the key's
    // path added by the binary's loader).
    let e = serde_json::from_str::<LearnerDevice>("\"tpu\"").unwrap_err().to_string();
    assert!(e.contains("tpu") && e.contains("cpu") && e.contains("vulkan"), "{e}");
    // A GPU config is valid everywhere (eval, actors and resumes read it); opening the
    // device is what needs the gpu build.
    let gpu = LearnerConfig { device: LearnerDevice::Vulkan, ..common::small_config() };
    gpu.validate().unwrap();
    if !cfg!(feature = "gpu") {
        let e = device::open(LearnerDevice::Vulkan).unwrap_err();
        assert!(e.contains("--features gpu"), "{e}");
    }
}
