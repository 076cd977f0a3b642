//! MCAP episodes: a recording of one robot decodes channel by channel, its joint series and
//! base pose are the simulation's at the same times, and its frame tree (from the URDF)
//! puts every link where the physics has its body.
//!
//! With `GALLOP_RECORD_FIXTURE=DIR` the recording and the series the test read from the
//! simulation are left in DIR (`episode.mcap`, `expected.json`) for
//! `tests/readers/mcap_check.py`, which checks them with Python's `mcap` and
//! `mcap-protobuf-support` (run by `tests/readers/run.sh`).
use foxglove::schemas::{
    CameraCalibration, FrameTransforms, JointStates, Log, RawImage, SceneUpdate,
};
use gallop_actor::record::{EnvRecorder, kinematics};
use gallop_actor::rollout::Rollout;
use gallop_deploy::policy::Policy;
use gallop_learner::config::LearnerConfig;
use gallop_learner::export::{export_onnx, test_manifest};
use gallop_learner::ppo::{Ppo, default_device};
use gallop_record::pb;
use gallop_sim::env::{EnvConfig, VecEnv};
use gallop_sim::robot::RobotModel;
use gallop_sim::sim::SimConfig;
use gallop_sim::terrain::TerrainKind;
use prost::Message;
use std::collections::{BTreeMap, BTreeSet};

use crate::common;

fn policy(n: usize) -> Policy {
    let ppo = Ppo::new(
        LearnerConfig { actor_hidden: vec![16], critic_hidden: vec![16], ..Default::default() },
        default_device(),
    );
    Policy::load(&export_onnx(&ppo.model, None, &test_manifest(vec![0])), n).unwrap()
}

/// Two robots on a small stairs/platform grid with every sensor on and 1.5 s episodes.
fn rollout() -> Rollout {
    let mut cfg = EnvConfig { num_envs: 2, episode_length_s: 1.5, ..Default::default() };
    cfg.terrain.enabled = true;
    cfg.terrain.types = vec![TerrainKind::StairsUp, TerrainKind::Platform];
    cfg.terrain.num_levels = 2;
    cfg.sensors.enabled = true;
    let env = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 5);
    Rollout::new(env, "record-test".into(), 3)
}

/// What the simulation said after each step: time, joints, base position.
#[derive(Default, serde::Serialize)]
struct Expected {
    t: Vec<f64>,
    q: Vec<Vec<f32>>,
    dq: Vec<Vec<f32>>,
    pos: Vec<[f32; 3]>,
    episode_ends: usize,
    topics: Vec<String>,
    /// The reward terms each `Reward` message carries.
    reward_terms: usize,
}

fn sample(ro: &Rollout, t: f64, e: &mut Expected) {
    let st = ro.env.world.state(0);
    e.t.push(t);
    e.q.push(st.q.to_vec());
    e.dq.push(st.dq.to_vec());
    e.pos.push([st.pos.x, st.pos.y, st.pos.z]);
}

#[test]
fn episode_decodes_and_matches_the_simulation() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::env::var_os("GALLOP_RECORD_FIXTURE")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| dir.path().to_path_buf());
    std::fs::create_dir_all(&out).unwrap();
    let path = out.join("episode.mcap");
    let mut ro = rollout();
    let p = policy(2);
    let model = RobotModel::lite3();
    let meta = BTreeMap::from([("source".to_string(), "test".to_string())]);
    ro.record = Some(EnvRecorder::continuous(&path, kinematics(&model), &ro.env, 0, meta).unwrap());
    assert!(!path.exists(), "the file appears under its name only when finished");
    let dt = ro.env.control_dt() as f64;
    let mut e = Expected::default();
    sample(&ro, 0.0, &mut e);
    // The frame tree against the physics bodies, at every step.
    let kin = kinematics(&model);
    let mut link_err = Vec::new();
    // 3.4 s at 50 Hz: the first episode starts at a random point of its 1.5 s (rsl_rl's
    // init_at_random_ep_len), so it ends within 1.5 s and the next by 3 s, whatever the seed.
    let steps = 170;
    for k in 1..=steps {
        let chunk = ro.collect(&p, 1, 1).unwrap();
        e.episode_ends +=
            gallop_proto::codec::decode_u8(chunk.dones.as_ref(), &[1, 2]).unwrap()[0] as usize;
        sample(&ro, k as f64 * dt, &mut e);
        let st = ro.env.world.state(0);
        let links = kin.link_poses(
            [st.pos.x, st.pos.y, st.pos.z],
            [st.rot.x, st.rot.y, st.rot.z, st.rot.w],
            &st.q,
        );
        let h = &ro.env.world.robots[0];
        for (b, li) in
            std::iter::once(0).chain(model.actuated().iter().map(|j| j.child)).enumerate()
        {
            let name = &model.links[li].name;
            let (_, p, _) = links.iter().find(|(n, _, _)| n == name).unwrap();
            let body = ro.env.world.physics.bodies[h.bodies[b]].translation();
            link_err.push(
                ((p[0] - body.x).powi(2) + (p[1] - body.y).powi(2) + (p[2] - body.z).powi(2))
                    .sqrt(),
            );
        }
    }
    assert!(
        ro.recorded.is_empty(),
        "a continuous recording ends only when told: {:?}",
        ro.recorded
    );
    ro.record.take().unwrap().finish().unwrap();
    assert!(path.exists() && !out.join(".episode.mcap.part").exists());
    assert!(e.episode_ends >= 2, "1.5 s episodes over 3.4 s: {} ends", e.episode_ends);
    // The impulse joints give a little under the random policy's impacts (rapier's solver,
    // 1 iteration x 2 PGS sweeps): the URDF frames from the joint angles sit on the bodies to about a
    // millimetre, a centimetre or two at the worst impacts.
    link_err.sort_by(f32::total_cmp);
    let (median, worst) = (link_err[link_err.len() / 2], link_err[link_err.len() - 1]);
    eprintln!("URDF frames vs physics bodies: median {median:.4} m, worst {worst:.4} m");
    assert!(
        median < 3e-3 && worst < 0.05,
        "URDF frames vs physics bodies: median {median} m, worst {worst} m apart"
    );

    // Decode every message with its schema's type.
    let bytes = std::fs::read(&path).unwrap();
    let mut per_topic: BTreeMap<String, usize> = BTreeMap::new();
    let (mut joints, mut bases, mut logs) = (Vec::new(), Vec::new(), Vec::new());
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let ch = &m.channel;
        let schema = ch.schema.as_ref().expect("every channel has a schema");
        assert_eq!(
            (schema.encoding.as_str(), ch.message_encoding.as_str()),
            ("protobuf", "protobuf"),
            "{}",
            ch.topic
        );
        *per_topic.entry(ch.topic.clone()).or_default() += 1;
        let t = m.log_time as f64 * 1e-9;
        let data = &m.data[..];
        match schema.name.as_str() {
            "foxglove.FrameTransforms" => {
                let tf = FrameTransforms::decode(data).unwrap();
                let base = &tf.transforms[0];
                assert_eq!(
                    (base.parent_frame_id.as_str(), base.child_frame_id.as_str()),
                    ("world", "TORSO")
                );
                let v = base.translation.unwrap();
                bases.push((t, [v.x as f32, v.y as f32, v.z as f32]));
                assert_eq!(
                    tf.transforms.len(),
                    model.joints.len() + 3,
                    "root, every joint, the camera's two"
                );
            }
            "foxglove.JointStates" => {
                let js = JointStates::decode(data).unwrap();
                assert_eq!(js.joints.len(), 12);
                assert_eq!(js.joints[0].name, "FL_HipX_joint");
                joints.push((
                    t,
                    js.joints.iter().map(|j| j.position.unwrap() as f32).collect::<Vec<_>>(),
                ));
                assert!(
                    js.joints.iter().all(|j| j.velocity.is_some() && j.effort.unwrap().is_finite())
                );
            }
            "foxglove.RawImage" => {
                let img = RawImage::decode(data).unwrap();
                assert_eq!(img.encoding, "32FC1");
                assert_eq!(img.data.len(), (img.width * img.height * 4) as usize, "{}", ch.topic);
                assert_eq!(img.step, img.width * 4);
            }
            "foxglove.SceneUpdate" => {
                let s = SceneUpdate::decode(data).unwrap();
                let cubes: usize = s.entities.iter().map(|e| e.cubes.len()).sum();
                assert!(cubes > 0, "{}: no boxes", ch.topic);
                if ch.topic == "/robot" {
                    assert!(
                        s.entities.iter().all(|e| e.frame_locked),
                        "link shapes follow their frames"
                    );
                }
            }
            "foxglove.CameraCalibration" => {
                let c = CameraCalibration::decode(data).unwrap();
                assert_eq!((c.width, c.height), (32, 24));
                assert_eq!(c.frame_id, "front_camera_optical");
            }
            "foxglove.Log" => logs.push(Log::decode(data).unwrap().message),
            "gallop.record.Command" => drop(pb::Command::decode(data).unwrap()),
            "gallop.record.Action" => {
                assert_eq!(pb::Action::decode(data).unwrap().target.len(), 12)
            }
            "gallop.record.Reward" => {
                let r = pb::Reward::decode(data).unwrap();
                let sum: f32 = r.terms.iter().map(|t| t.value).sum();
                assert_eq!(r.terms.len(), gallop_sim::reward::TERM_NAMES.len());
                assert!(
                    (sum.max(0.0) - r.total).abs() < 1e-4 || (sum - r.total).abs() < 1e-4,
                    "total {} vs terms {sum}",
                    r.total
                );
            }
            other => panic!("unexpected schema {other} on {}", ch.topic),
        }
    }
    let mut want: BTreeSet<String> = [
        "/tf",
        "/robot",
        "/terrain",
        "/joint_states",
        "/command",
        "/action",
        "/reward",
        "/camera/front/depth",
        "/camera/front/calibration",
        "/log",
    ]
    .map(String::from)
    .into();
    want.extend(gallop_sim::sensors::CUBE_FACES.map(|f| format!("/cube_map/{f}")));
    assert_eq!(per_topic.keys().cloned().collect::<BTreeSet<_>>(), want, "{per_topic:?}");
    // 10 Hz camera under a 50 Hz policy: a depth image about every fifth step (fewer after
    // each reset, while the first frame is in flight: 0.1 s latency).
    let depth = per_topic["/camera/front/depth"];
    assert!(
        (steps / 8..=steps / 5 + e.episode_ends + 2).contains(&depth),
        "{depth} depth images over {steps} steps"
    );
    assert_eq!(
        logs.iter().filter(|m| m.starts_with("episode ended")).count(),
        e.episode_ends,
        "{logs:?}"
    );

    // The series: one sample per step (after a reset, the reset state), equal to the sim.
    assert_eq!(joints.len(), e.t.len());
    for ((t, q), (te, qe)) in joints.iter().zip(e.t.iter().zip(&e.q)) {
        assert!((t - te).abs() < 1e-6, "sample at {t} s, simulated at {te} s");
        assert_eq!(q, qe, "joints at {t} s");
    }
    assert_eq!(bases.len(), e.t.len());
    for ((t, p), pe) in bases.iter().zip(&e.pos) {
        assert_eq!(p, pe, "base at {t} s");
    }
    e.topics = want.into_iter().collect();
    e.reward_terms = gallop_sim::reward::TERM_NAMES.len();
    std::fs::write(out.join("expected.json"), serde_json::to_vec(&e).unwrap()).unwrap();
}

/// `gallop eval --record` writes a file whose robot series has one sample per step.
#[test]
fn eval_records_through_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let onnx = dir.path().join("p.onnx");
    let ppo = Ppo::new(LearnerConfig::default(), default_device());
    let m = test_manifest(vec![0]);
    std::fs::write(&onnx, export_onnx(&ppo.model, None, &m)).unwrap();
    let rec = dir.path().join("eval.mcap");
    let out = common::gallop()
        .args(["eval", "--envs", "2", "--seconds", "1", "--policy"])
        .arg(&onnx)
        .arg("--config")
        .arg(common::tiny_config())
        .arg("--record")
        .arg(&rec)
        .output()
        .unwrap();
    assert!(out.status.success(), "eval failed: {}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(&rec).unwrap();
    let n = mcap::MessageStream::new(&bytes)
        .unwrap()
        .filter(|m| m.as_ref().unwrap().channel.topic == "/joint_states")
        .count();
    assert_eq!(n, 51, "1 s at 50 Hz plus the start");
}
