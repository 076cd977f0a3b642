//! The exported ONNX, run by tract (the deploy runtime), equals the learner's forward.
mod common;
use gallop_deploy::policy::Policy;
use gallop_learner::export::{export_onnx, reference_forward};
use gallop_learner::ppo::{Ppo, default_device};
use gallop_proto::obs_spec::POLICY_OBS_DIM;

fn lite3_manifest() -> gallop_proto::pb::Manifest {
    gallop_learner::export::test_manifest(vec![0])
}

#[test]
fn tract_matches_learner_forward() {
    let mut ppo = Ppo::new(common::small_config(), default_device());
    // Train a little so weights, log-std and the normaliser are not at their initial values.
    let batch = common::synthetic_batch(8, 6, 1);
    ppo.update(&batch).unwrap();
    ppo.update(&common::synthetic_batch(8, 6, 2)).unwrap();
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
    assert!(matches!(
        Policy::load_verified(&onnx, "deadbeef", 1),
        Err(gallop_deploy::policy::PolicyError::Digest { .. })
    ));
}

/// A policy exported elsewhere (batch fixed at 1, one input, one output, no manifest) made a
/// snapshot: it runs at any batch with Gallop's inputs, computes what it computed before,
/// and its manifest says one frame of history under the model's own tensor names.
#[test]
fn a_foreign_policy_is_adopted_unchanged() {
    use gallop_learner::export::{adopt_onnx, foreign_linear_onnx};
    use gallop_proto::obs_spec::FRAME_DIM;
    let w: Vec<f32> = (0..FRAME_DIM * 12).map(|i| ((i * 37 % 101) as f32 - 50.0) / 100.0).collect();
    let b: Vec<f32> = (0..12).map(|j| j as f32 * 0.1).collect();
    let snap =
        adopt_onnx(&foreign_linear_onnx(FRAME_DIM, &w, &b), lite3_manifest(), 0.1f32.ln()).unwrap();
    let rows = 3;
    let policy = Policy::load(&snap, rows).expect("tract loads the adopted policy at batch 3");
    assert_eq!((policy.obs_dim(), policy.state_dim()), (FRAME_DIM, 0));
    assert_eq!(policy.manifest.history_len, 1);
    assert_eq!(
        (policy.manifest.input_name.as_str(), policy.manifest.output_name.as_str()),
        ("obs", "actions")
    );
    let obs: Vec<f32> = (0..rows * FRAME_DIM).map(|i| (i as f32 * 0.37).sin()).collect();
    let out = policy.run(&obs, &[]).unwrap();
    for r in 0..rows {
        for j in 0..12 {
            let want =
                b[j] + (0..FRAME_DIM).map(|k| obs[r * FRAME_DIM + k] * w[k * 12 + j]).sum::<f32>();
            assert!(
                (out.actions[r * 12 + j] - want).abs() < 1e-4,
                "row {r} joint {j}: {} vs {want}",
                out.actions[r * 12 + j]
            );
        }
    }
    assert!(out.log_std.iter().all(|&l| (l - 0.1f32.ln()).abs() < 1e-6));

    // What it cannot adopt, it says, naming the tensor and its shape.
    let e = adopt_onnx(&foreign_linear_onnx(44, &vec![0.0; 44 * 12], &b), lite3_manifest(), 0.0)
        .unwrap_err();
    assert!(e.contains("input obs") && e.contains("44"), "{e}");
    assert!(
        adopt_onnx(b"not onnx", lite3_manifest(), 0.0).unwrap_err().contains("not an ONNX model")
    );
    // A Gallop snapshot already has a state input: two inputs.
    let own = export_onnx(
        &Ppo::new(common::small_config(), default_device()).model,
        None,
        &lite3_manifest(),
    );
    assert!(adopt_onnx(&own, lite3_manifest(), 0.0).unwrap_err().contains("expected one input"));
}

/// An actor that reads the newest frames only (`history_frames`): its update trains on the
/// newest frames of each stored history, its snapshot takes `[B, k x 45]` and says
/// `history_len = k`, and tract runs it like the learner does on those frames.
#[test]
fn a_short_history_actor_exports_the_frames_it_reads() {
    use gallop_proto::obs_spec::FRAME_DIM;
    let cfg = gallop_learner::config::LearnerConfig { history_frames: 3, ..common::small_config() };
    let mut ppo = Ppo::new(cfg, default_device());
    assert_eq!(ppo.obs_dim(), 3 * FRAME_DIM);
    let batch = common::synthetic_batch(8, 6, 1);
    let stats = ppo.update(&batch).unwrap();
    assert!(stats.kl.is_finite() && stats.kl > 0.0, "the update moved the policy: {stats:?}");
    assert_eq!(ppo.obs_norm.mean.len(), 3 * FRAME_DIM, "the normaliser sees what the actor reads");
    let onnx = export_onnx(&ppo.model, Some(&ppo.obs_norm), &lite3_manifest());
    let rows = 4;
    let policy = Policy::load(&onnx, rows).expect("tract loads the export");
    assert_eq!((policy.obs_dim(), policy.manifest.history_len), (3 * FRAME_DIM, 3));
    gallop_deploy::fetch::check_manifest(&policy.manifest)
        .expect("the deploy agent takes a 3-frame policy");
    let full = common::synthetic_batch(1, rows, 9).obs;
    let mut newest = Vec::new();
    gallop_proto::obs_spec::extend_newest_frames(&mut newest, &full, 3 * FRAME_DIM);
    let out = policy.run(&newest, &[]).unwrap();
    let want = reference_forward(&ppo.model, Some(&ppo.obs_norm), &newest);
    let max = out.actions.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(max <= 1e-4, "max abs diff {max}");
    // Whole histories are not what it takes.
    assert!(policy.run(&full, &[]).is_err());
}

/// A teacher (`scan_dim` > 0): its actor reads the history and the terrain scan, its critic
/// s_t and the scan; the snapshot takes the scan as a second input `scan [B, scan_dim]`, and
/// tract runs it like the learner does on the joined rows. The deploy agent refuses it.
#[test]
fn a_teacher_exports_its_scan_input() {
    let scan_dim = 7;
    let cfg = gallop_learner::config::LearnerConfig { scan_dim, ..common::small_config() };
    let mut ppo = Ppo::new(cfg, default_device());
    assert_eq!((ppo.actor_dim(), ppo.critic_dim()), (POLICY_OBS_DIM + 7, 48 + 7));
    let with_scan = |mut b: gallop_learner::storage::Batch, salt: usize| {
        b.scan_dim = scan_dim;
        b.scan = (0..b.len() * scan_dim).map(|i| ((i + salt) as f32 * 0.13).sin()).collect();
        b.last_scan = vec![0.5; b.n * scan_dim];
        b
    };
    // Chunks without a scan are refused, naming the sizes.
    let e = ppo.update(&common::synthetic_batch(8, 6, 1)).unwrap_err();
    assert!(e.contains("0-value terrain scan") && e.contains("scan_dim is 7"), "{e}");
    let stats = ppo.update(&with_scan(common::synthetic_batch(8, 6, 1), 0)).unwrap();
    assert!(stats.kl.is_finite() && stats.kl > 0.0, "{stats:?}");
    assert_eq!(ppo.obs_norm.mean.len(), POLICY_OBS_DIM + 7);
    let m = gallop_proto::pb::Manifest { scan_dim: scan_dim as u32, ..lite3_manifest() };
    let onnx = export_onnx(&ppo.model, Some(&ppo.obs_norm), &m);
    let rows = 3;
    let policy = Policy::load(&onnx, rows).expect("tract loads the teacher");
    assert_eq!((policy.obs_dim(), policy.scan_len()), (POLICY_OBS_DIM, 7));
    let b = with_scan(common::synthetic_batch(1, rows, 9), 3);
    let out = policy
        .run_inputs(&gallop_deploy::policy::Inputs {
            obs: &b.obs,
            depth: &[],
            scan: &b.scan,
            state: &[],
        })
        .unwrap();
    let joined = gallop_learner::ppo::with_scan(&b.obs, POLICY_OBS_DIM, &b.scan, scan_dim);
    let want = reference_forward(&ppo.model, Some(&ppo.obs_norm), &joined);
    let max = out.actions.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(max <= 1e-4, "max abs diff {max}");
    // Without its scan it does not run; the deploy agent does not take it.
    assert!(policy.run(&b.obs, &[]).unwrap_err().to_string().contains("scan"));
    let e = gallop_deploy::fetch::check_manifest(&policy.manifest).unwrap_err();
    assert!(e.contains("scan_dim"), "{e}");
}
