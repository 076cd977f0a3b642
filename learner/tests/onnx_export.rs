//! The exported ONNX, run by tract (the deploy runtime), equals the learner's forward.
mod common;
use gallop_deploy::policy::Policy;
use gallop_learner::export::{export_onnx, reference_forward};
use gallop_learner::ppo::{default_device, Ppo};
use gallop_proto::obs_spec::POLICY_OBS_DIM;

fn lite3_manifest() -> gallop_proto::pb::Manifest {
    gallop_learner::export::test_manifest(vec![0])
}

#[test]
fn tract_matches_learner_forward() {
    let mut ppo = Ppo::new(common::small_config(), default_device());
    // Train a little so weights, log-std and the normaliser are not at their initial values.
    let batch = common::synthetic_batch(8, 6, 1);
    ppo.update(&batch);
    ppo.update(&common::synthetic_batch(8, 6, 2));
    let m = lite3_manifest();
    let onnx = export_onnx(&ppo.model, Some(&ppo.obs_norm), &m);
    let rows = 5;
    let obs: Vec<f32> = common::synthetic_batch(1, rows, 9).obs;
    let policy = Policy::load(&onnx, rows).expect("tract loads the export");
    assert_eq!(policy.manifest, m, "manifest survives metadata_props");
    assert_eq!(policy.obs_dim(), POLICY_OBS_DIM);
    let out = policy.run(&obs, &[]).unwrap();
    let want = reference_forward(&ppo.model, Some(&ppo.obs_norm), &obs);
    assert_eq!(out.actions.len(), want.len());
    let max = out.actions.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(max <= 1e-4, "max abs diff {max}");
    let ls = gallop_learner::optim::host(ppo.model.log_std());
    assert_eq!(out.log_std, ls);
    assert!(out.state.is_empty(), "empty recurrent state passes through");
}

#[test]
fn digest_mismatch_is_refused() {
    let ppo = Ppo::new(common::small_config(), default_device());
    let onnx = export_onnx(&ppo.model, None, &lite3_manifest());
    let sha = gallop_deploy::policy::sha256_hex(&onnx);
    assert!(Policy::load_verified(&onnx, &sha, 1).is_ok());
    assert!(matches!(Policy::load_verified(&onnx, "deadbeef", 1), Err(gallop_deploy::policy::PolicyError::Digest { .. })));
}
