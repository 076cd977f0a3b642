//! `gallop import-policy`: a policy exported by another trainer (one frame of observation,
//! batch 1, no manifest) becomes a snapshot that `gallop eval` runs on the robots.
use crate::common::{gallop, tiny_config};

#[test]
fn a_foreign_policy_imports_and_evaluates() {
    use gallop_proto::obs_spec::FRAME_DIM;
    let dir = tempfile::tempdir().unwrap();
    let foreign = dir.path().join("policy.onnx");
    // Zero weights: it stands in the default pose, as a policy of the official layout would
    // when it has learned nothing.
    std::fs::write(
        &foreign,
        gallop_learner::export::foreign_linear_onnx(
            FRAME_DIM,
            &vec![0.0; FRAME_DIM * 12],
            &[0.0; 12],
        ),
    )
    .unwrap();
    let snap = dir.path().join("snap.onnx");
    let out = gallop()
        .args(["import-policy"])
        .arg(&foreign)
        .arg("--out")
        .arg(&snap)
        .arg("--config")
        .arg(tiny_config())
        .output()
        .unwrap();
    assert!(out.status.success(), "import failed: {}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("1 frame(s) of history"));
    let out = gallop()
        .args(["eval", "--policy"])
        .arg(&snap)
        .arg("--config")
        .arg(tiny_config())
        .args(["--envs", "2", "--seconds", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "eval failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains(" 100 robot-steps") && text.contains("velocity tracking: "), "{text}");

    // Not an ONNX: the error names the file, and nothing is written.
    let bad = dir.path().join("bad.onnx");
    std::fs::write(&bad, b"not a model").unwrap();
    let none = dir.path().join("none.onnx");
    let out = gallop().args(["import-policy"]).arg(&bad).arg("--out").arg(&none).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.onnx") && err.contains("not an ONNX model"), "{err}");
    assert!(!none.exists());
}
