//! A checkpoint restores everything: the resumed learner's next update equals the original's.
mod common;
use gallop_learner::agent::Agent;
use gallop_learner::checkpoint;
use gallop_learner::optim::read_params;
use gallop_learner::ppo::{Ppo, default_device};

#[test]
fn resume_gives_the_same_next_update() {
    let mut a = Ppo::new(common::small_config(), default_device());
    for k in 0..3 {
        a.update(&common::synthetic_batch(8, 4, k)).unwrap();
    }
    let a = Agent::Mlp(a);
    let bytes = checkpoint::to_bytes(&a, serde_json::json!({"total_steps": 96}));
    let Agent::Mlp(mut a) = a else { unreachable!() };
    let (b, runner) = checkpoint::from_bytes(&bytes, default_device()).unwrap();
    let Agent::Mlp(mut b) = b else { panic!("an MLP checkpoint restores an MLP learner") };
    assert_eq!(runner["total_steps"], 96);
    assert_eq!(b.iteration, 3);
    assert_eq!(b.lr, a.lr, "the adaptive learning rate is restored");
    assert_eq!(read_params(&b.model), read_params(&a.model));
    let next = common::synthetic_batch(8, 4, 99);
    let sa = a.update(&next).unwrap();
    let sb = b.update(&next).unwrap();
    assert_eq!(b.iteration, 4);
    // burn's CPU kernels may reorder float reductions between runs, so "the same" means
    // equal up to float rounding (a wrong restore shows up as differences of order 1e-2).
    let close = |x: f32, y: f32| (x - y).abs() <= 1e-5 * (1.0 + x.abs());
    for (name, x, y) in [
        ("surrogate", sa.surrogate, sb.surrogate),
        ("value", sa.value, sb.value),
        ("entropy", sa.entropy, sb.entropy),
        ("kl", sa.kl, sb.kl),
        ("grad_norm", sa.grad_norm, sb.grad_norm),
    ] {
        assert!(close(x, y), "{name}: {x} vs {y}");
    }
    assert_eq!(a.lr, b.lr, "same learning-rate schedule");
    assert_eq!(a.adam.step, b.adam.step);
    let (pa, pb) = (read_params(&a.model), read_params(&b.model));
    let max = pa
        .values
        .iter()
        .flatten()
        .zip(pb.values.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(max < 1e-5, "weights differ by {max} after the next update");
}

#[test]
fn corrupt_checkpoints_are_named_errors() {
    let a = Agent::Mlp(Ppo::new(common::small_config(), default_device()));
    let bytes = checkpoint::to_bytes(&a, serde_json::Value::Null);
    assert!(
        checkpoint::from_bytes(&bytes[..bytes.len() - 10], default_device())
            .unwrap_err()
            .contains("truncated")
    );
    assert!(
        checkpoint::from_bytes(b"not a checkpoint at all", default_device())
            .unwrap_err()
            .contains("magic")
    );
}

#[test]
fn ppo_improves_a_fixed_batch_objective() {
    // On a fixed batch, repeated updates reduce the value loss (the critic fits returns).
    let mut p = Ppo::new(common::small_config(), default_device());
    let batch = common::synthetic_batch(16, 8, 4);
    let first = p.update(&batch).unwrap();
    let mut last = first.clone();
    for _ in 0..20 {
        last = p.update(&batch).unwrap();
    }
    assert!(last.value < first.value, "value loss {} -> {}", first.value, last.value);
    assert!(first.surrogate.is_finite() && last.kl.is_finite());
}

/// The mirror loss: with it on, updates keep π(mirror(s)) near mirror(π(s)) (logged as
/// `symmetry`); without it the same updates do not, and the loss reads 0. A teacher's scan
/// with no mirror is an error naming the key.
#[test]
fn the_mirror_loss_makes_the_policy_symmetric() {
    use gallop_learner::config::LearnerConfig;
    use gallop_learner::export::reference_forward;
    use gallop_learner::ppo::actor_mirror;
    use gallop_proto::mirror::Mirror;
    let cfg =
        LearnerConfig { symmetry_coef: 1.0, symmetry_fraction: 0.5, ..common::small_config() };
    let batch = common::synthetic_batch(16, 8, 4);
    let mut sym = Ppo::new(cfg.clone(), default_device());
    assert!(sym.update(&batch).unwrap_err().contains("no mirror"));
    sym.mirror = Some(actor_mirror(&cfg, None).unwrap());
    let mut plain = Ppo::new(common::small_config(), default_device());
    for _ in 0..30 {
        assert!(sym.update(&batch).unwrap().symmetry > 0.0);
        assert_eq!(plain.update(&batch).unwrap().symmetry, 0.0);
    }
    // How far each policy is from symmetric on held-out observations.
    let probe = common::synthetic_batch(1, 64, 77).obs;
    let (m, a) = (Mirror::history(10), Mirror::joints());
    let asymmetry = |p: &Ppo| {
        let mu = reference_forward(&p.model, Some(&p.obs_norm), &probe);
        let mu_m = reference_forward(&p.model, Some(&p.obs_norm), &m.apply(&probe));
        let want = a.apply(&mu);
        mu_m.iter().zip(&want).map(|(x, y)| (x - y).powi(2)).sum::<f32>() / want.len() as f32
    };
    let (s, u) = (asymmetry(&sym), asymmetry(&plain));
    assert!(s < 0.5 * u, "asymmetry with the mirror loss {s}, without {u}");
    let teacher = LearnerConfig { scan_dim: 10, ..cfg };
    assert!(actor_mirror(&teacher, None).unwrap_err().contains("env.scan.y"));
}
