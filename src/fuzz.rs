//! Fuzz harnesses: one function per hostile input Gallop takes, each panicking only when a
//! property that must hold is broken. The cargo-fuzz targets in `fuzz/` call them with
//! libFuzzer's inputs; this module's tests replay each target's checked-in corpus
//! (`fuzz/corpus/<target>/`, crashes found kept there as regression inputs) through the same
//! functions, so a plain `cargo test` covers them. Built for the tests and under the `fuzz`
//! feature (which `fuzz/` turns on): the shipped binary has no harnesses.
//!
//! - [`chunk`]: a trajectory chunk (protobuf bytes, or one built from `arbitrary` choices near
//!   the valid shapes) through the broker's validation: whatever it accepts, the learner's
//!   batch assembly takes, with every value finite.
//! - [`snapshot`]: snapshot bytes through the intake (`deploy::fetch::verify`: digest,
//!   signature, then tract's ONNX load and the manifest in its metadata): errors, never a panic,
//!   and nothing unsigned gets to tract.
//! - [`udp`]: a stream of corrupt, truncated, replayed and reordered 0x0906 frames through the
//!   deploy agent's intake and controller: every command stays inside the safety rules.
//! - [`config`]: TOML text through the config loader: an error naming the problem, or a
//!   config that round-trips.
//! - [`registry`]: an `index.json` through `Registry::open`: an error, or a registry whose
//!   listing, lookups and next publish hold together.
use arbitrary::Unstructured;
use gallop_deploy::agent::{AgentConfig, Controller, Phase, StateIntake, safety_fault};
use gallop_deploy::policy::Policy;
use gallop_deploy::protocol::{self, Message, RobotState};
use gallop_proto::obs_spec::{NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use gallop_proto::pb::{PolicySnapshot, Tensor, TrajectoryChunk};
use std::sync::OnceLock;

/// A harness: panics only when a property its input must not break is broken.
pub type Harness = fn(&[u8]);

/// The targets, by name (`fuzz/fuzz_targets/<name>.rs`, `fuzz/corpus/<name>/`).
pub const TARGETS: [(&str, Harness); 5] = [
    ("chunk", chunk),
    ("snapshot", snapshot),
    ("udp", udp),
    ("config", config),
    ("registry", registry),
];

// --- chunk ---------------------------------------------------------------------------------

/// A tensor of `shape` (or, when `u` says so, a wrong dtype, shape or length) with values
/// from a palette that includes NaN, infinities and negatives.
fn tensor(u: &mut Unstructured, shape: &[usize], dtype: i32) -> arbitrary::Result<Option<Tensor>> {
    if u.ratio(1, 40)? {
        return Ok(None);
    }
    let mut shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    if u.ratio(1, 20)? && !shape.is_empty() {
        let k = u.choose_index(shape.len())?;
        shape[k] = *u.choose(&[0, 1, 2, 3, 1 << 20, 1 << 33, u64::MAX])?;
    }
    let dtype = if u.ratio(1, 30)? { u.int_in_range(0..=4)? } else { dtype };
    let elem = if dtype == gallop_proto::pb::DType::DtypeU8 as i32 { 1 } else { 4 };
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(usize::try_from(d).ok()?))
        .unwrap_or(0)
        .min(1 << 16);
    // Mostly clean tensors (so validation is passed and the learner reached), some with
    // NaN, infinities, huge or out-of-range values.
    let clean = !u.ratio(1, 8)?;
    let mut data = Vec::with_capacity(n * elem);
    for _ in 0..n {
        if elem == 1 {
            data.push(if clean { *u.choose(&[0u8, 0, 1])? } else { u.arbitrary()? });
        } else if dtype == gallop_proto::pb::DType::DtypeI32 as i32 {
            let v: i32 = if clean { 0 } else { *u.choose(&[1, 2, -1, i32::MAX, i32::MIN])? };
            data.extend_from_slice(&v.to_le_bytes());
        } else {
            let v = if clean {
                *u.choose(&[0.0f32, 0.5, 1.0, 2.0])?
            } else {
                *u.choose(&[
                    f32::NAN,
                    f32::INFINITY,
                    -f32::INFINITY,
                    3.0e38,
                    -1.0,
                    -0.0,
                    f32::MIN_POSITIVE,
                ])?
            };
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    if u.ratio(1, 20)? {
        data.truncate(u.choose_index(data.len().max(1))?);
    }
    Ok(Some(Tensor { dtype, shape, data: data.into() }))
}

/// A chunk near the valid shapes for T x N with optional sensor fields.
fn arbitrary_chunk(u: &mut Unstructured) -> arbitrary::Result<TrajectoryChunk> {
    use gallop_proto::pb::DType::*;
    let (t, n) = (u.int_in_range(0..=3)? as usize, u.int_in_range(0..=2)? as usize);
    let (f, i, b) = (DtypeF32 as i32, DtypeI32 as i32, DtypeU8 as i32);
    let state_dim = u.int_in_range(0..=2)? as usize;
    let mut c = TrajectoryChunk {
        actor_id: if u.ratio(1, 20)? { String::new() } else { "fuzz".into() },
        chunk_seq: u.arbitrary()?,
        policy_version: u.int_in_range(0..=3)?,
        num_steps: if u.ratio(1, 20)? { u.arbitrary()? } else { t as u32 },
        num_envs: if u.ratio(1, 20)? { u.arbitrary()? } else { n as u32 },
        observations: tensor(u, &[t, n, POLICY_OBS_DIM], f)?,
        privileged_observations: tensor(u, &[t, n, PRIVILEGED_OBS_DIM], f)?,
        actions: tensor(u, &[t, n, NUM_JOINTS], f)?,
        log_probs: tensor(u, &[t, n], f)?,
        rewards: tensor(u, &[t, n], f)?,
        dones: tensor(u, &[t, n], b)?,
        timeouts: tensor(u, &[t, n], b)?,
        recurrent_state: tensor(u, &[n, state_dim], f)?,
        last_observations: tensor(u, &[n, POLICY_OBS_DIM], f)?,
        last_privileged_observations: tensor(u, &[n, PRIVILEGED_OBS_DIM], f)?,
        ..Default::default()
    };
    if u.ratio(1, 3)? {
        let (fr, g, s, k) =
            (u.int_in_range(0..=2)? as usize, u.int_in_range(0..=2)? as usize, 2, 4);
        c.depth_frames = tensor(u, &[fr, 2, 3], f)?;
        c.depth_index = tensor(u, &[t + 1, n], i)?;
        c.cube_frames = tensor(u, &[g, 5, s, s], f)?;
        c.cube_index = tensor(u, &[t + 1, n], i)?;
        c.foot_depth = tensor(u, &[t + 1, n, k], f)?;
    }
    Ok(c)
}

/// Chunk decode and broker validation (see the module docs).
pub fn chunk(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else { return };
    let c = if mode & 1 == 0 {
        match <TrajectoryChunk as prost::Message>::decode(rest) {
            Ok(c) => c,
            Err(_) => return,
        }
    } else {
        match arbitrary_chunk(&mut Unstructured::new(rest)) {
            Ok(c) => c,
            Err(_) => return,
        }
    };
    for state_dim in [None, Some(0), Some(1)] {
        if gallop_broker::ingest::validate(&c, 4096, state_dim).is_err() {
            continue;
        }
        let _ = gallop_broker::ingest::chunk_bytes(&c);
        // What the broker accepts, the learner takes, and it is all finite.
        let b = gallop_learner::storage::Batch::from_chunks(std::slice::from_ref(&c))
            .unwrap_or_else(|e| panic!("validated chunk refused by the learner: {e}"));
        assert_eq!(b.len(), (c.num_steps * c.num_envs) as usize);
        assert!(
            b.rewards.iter().chain(&b.obs).chain(&b.actions).all(|x| x.is_finite()),
            "non-finite value in a validated batch"
        );
    }
}

// --- snapshot -------------------------------------------------------------------------------

/// A small valid snapshot (a standing MLP policy with a full manifest), built once.
pub fn standing_onnx() -> &'static [u8] {
    static ONNX: OnceLock<Vec<u8>> = OnceLock::new();
    ONNX.get_or_init(|| {
        use burn::module::Param;
        use gallop_learner::config::LearnerConfig;
        use gallop_learner::export::{export_onnx, test_manifest};
        use gallop_learner::ppo::{Ppo, default_device};
        let mut ppo = Ppo::new(
            LearnerConfig { actor_hidden: vec![16], critic_hidden: vec![16], ..Default::default() },
            default_device(),
        );
        let last = ppo.model.actor.layers.last_mut().unwrap();
        last.weight = Param::from_tensor(last.weight.val().zeros_like());
        last.bias = last.bias.take().map(|b| Param::from_tensor(b.val().zeros_like()));
        let mut m = test_manifest(vec![0]);
        m.joint_lower = m.default_joint_pos.iter().map(|q| q - 1.0).collect();
        m.joint_upper = m.default_joint_pos.iter().map(|q| q + 1.0).collect();
        export_onnx(&ppo.model, None, &m)
    })
}

fn trust() -> &'static (gallop_proto::signing::SigningKey, gallop_proto::signing::Trust) {
    static KEY: OnceLock<(gallop_proto::signing::SigningKey, gallop_proto::signing::Trust)> =
        OnceLock::new();
    KEY.get_or_init(|| {
        let key = gallop_proto::signing::SigningKey::from_hex(&"7".repeat(64), "fuzz")
            .expect("a valid seed");
        let trust = gallop_proto::signing::Trust::from_public_hex(&[key.public_hex().as_str()])
            .expect("its public key");
        (key, trust)
    })
}

/// Snapshot load and manifest parse at the intake (see the module docs). The first byte
/// picks how the bytes arrive: signed by the trusted key (so tract parses them), unsigned,
/// or with a digest that does not match.
pub fn snapshot(data: &[u8]) {
    // libFuzzer's panic hook aborts on any panic, even one caught; the intake catches
    // tract's (see `Policy::load`), so the default hook is put back (quiet for tract's). A
    // panic that escapes still fails the run: libfuzzer-sys catches it and aborts.
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        drop(std::panic::take_hook());
        let report = std::panic::take_hook();
        // tract's panics are expected here (caught by the intake): not printed.
        std::panic::set_hook(Box::new(move |info| {
            if !info.location().is_some_and(|l| l.file().contains("/tract-")) {
                report(info);
            }
        }));
    });
    let Some((&mode, onnx)) = data.split_first() else { return };
    let (key, trust) = trust();
    let mut s = PolicySnapshot {
        version: 1,
        sha256: gallop_proto::snapshot::sha256_hex(onnx),
        onnx: onnx.to_vec(),
        iteration: 1,
        ..Default::default()
    };
    match mode % 3 {
        0 => key.sign(&mut s),
        1 => {}
        _ => {
            key.sign(&mut s);
            s.sha256 = "0".repeat(64);
        }
    }
    let verdict = gallop_deploy::fetch::load_snapshot(&s, trust);
    if mode % 3 != 0 {
        assert!(verdict.is_err(), "an unsigned or mis-digested snapshot passed the intake");
    }
    if let Ok(p) = verdict {
        // A snapshot the agent accepts runs: one step on a zero observation.
        let out = p.run_with_depth(
            &vec![0.0; POLICY_OBS_DIM],
            &vec![0.0; p.depth_len()],
            &vec![0.0; p.state_dim()],
        );
        if let Ok(out) = out {
            assert_eq!(out.actions.len(), NUM_JOINTS);
        }
    }
}

// --- udp -------------------------------------------------------------------------------------

fn standing_policy() -> &'static Policy {
    static P: OnceLock<Policy> = OnceLock::new();
    P.get_or_init(|| Policy::load(standing_onnx(), 1).expect("the standing policy loads"))
}

/// A plausible standing state, then the fields `u` picks set to hostile values.
fn hostile_state(u: &mut Unstructured, tick: u32) -> arbitrary::Result<RobotState> {
    let m = &standing_policy().manifest;
    let mut s = RobotState {
        tick,
        q: std::array::from_fn(|j| m.default_joint_pos[j]),
        ..Default::default()
    };
    let palette = [f32::NAN, f32::INFINITY, -f32::INFINITY, 89.0, -89.0, 31.0, 46.0, 1e30, 0.0];
    for _ in 0..u.int_in_range(0..=3)? {
        let v = palette[u.choose_index(palette.len())?];
        match u.int_in_range(0..=4)? {
            0 => s.rpy_deg[u.choose_index(3)?] = v,
            1 => s.omega[u.choose_index(3)?] = v,
            2 => s.q[u.choose_index(NUM_JOINTS)?] = v,
            3 => s.dq[u.choose_index(NUM_JOINTS)?] = v,
            _ => s.tau[u.choose_index(NUM_JOINTS)?] = v,
        }
    }
    Ok(s)
}

/// The deploy agent under a hostile state stream (see the module docs). Each step advances
/// the clock by 0-20 ms, maybe delivers a datagram (a fresh state, a hostile one, a replay
/// of an earlier one, a reordered older tick, truncated or corrupted bytes), then ticks the
/// controller. The rules checked on every command it sends:
/// - every joint command is finite, inside the manifest's joint limits, with gains no larger
///   than the stand-up or policy gains;
/// - while standing up or running the policy, the newest state the rules accept (finite, a
///   newer tick) is younger than `max_state_age_ms` and within the roll and pitch limits:
///   otherwise the command is damping (zero stiffness);
/// - damping is a latch: once entered, only release follows.
pub fn udp(data: &[u8]) {
    let mut u = Unstructured::new(data);
    let cfg = AgentConfig { standup_s: 0.05, settle_s: 0.02, ..Default::default() };
    let mut c = Controller::new(cfg.clone(), standing_policy().clone());
    let m = standing_policy().manifest.clone();
    let max_kp = m.kp.iter().copied().fold(cfg.standup_kp, f32::max);
    let max_kd = m.kd.iter().copied().fold(cfg.standup_kd.max(cfg.damping_kd), f32::max);
    let mut intake = StateIntake::default();
    let mut latest: Option<(RobotState, f64)> = None;
    // The rule as written here, independently of the intake: the newest tick and when a
    // state with a newer one last arrived.
    let mut newest_tick: Option<u32> = None;
    let mut sent: Vec<Vec<u8>> = Vec::new();
    let (mut t, mut tick, mut damped) = (0.0f64, 1000u32, false);
    for _ in 0..200 {
        if u.is_empty() {
            break;
        }
        let Ok(step) = u.int_in_range(0..=20u8) else { break };
        t += step as f64 * 1e-3;
        tick = tick.wrapping_add(step as u32);
        let bytes = match u.int_in_range(0..=7u8).unwrap_or(0) {
            0 | 1 => Some(protocol::encode(&Message::State(Box::new(
                hostile_state(&mut u, tick).unwrap_or_default(),
            )))),
            2 => Some(protocol::encode(&Message::State(Box::new(RobotState {
                tick,
                ..hostile_state(&mut Unstructured::new(&[]), tick).unwrap_or_default()
            })))),
            3 if !sent.is_empty() => u.choose(&sent).ok().cloned(),
            4 => {
                let back = u.int_in_range(1..=500u32).unwrap_or(1);
                Some(protocol::encode(&Message::State(Box::new(
                    hostile_state(&mut Unstructured::new(&[]), tick.wrapping_sub(back))
                        .unwrap_or_default(),
                ))))
            }
            5 => {
                let mut b = protocol::encode(&Message::State(Box::new(
                    hostile_state(&mut u, tick).unwrap_or_default(),
                )));
                let cut = u.choose_index(b.len()).unwrap_or(0);
                if u.ratio(1, 2).unwrap_or(true) {
                    b.truncate(cut);
                } else {
                    b[cut] ^= u.arbitrary::<u8>().unwrap_or(0xFF) | 1;
                }
                Some(b)
            }
            6 => {
                let len = u.int_in_range(0..=400usize).unwrap_or(0);
                u.bytes(len).ok().map(<[u8]>::to_vec)
            }
            _ => None,
        };
        if let Some(b) = bytes {
            if let Ok(Message::State(s)) = protocol::parse(&b) {
                let finite = s
                    .rpy_deg
                    .iter()
                    .chain(&s.omega)
                    .chain(&s.q)
                    .chain(&s.dq)
                    .all(|x| x.is_finite());
                let newer = newest_tick.is_none_or(|n| (s.tick.wrapping_sub(n) as i32) > 0);
                let accepted = intake.accept(&s).is_ok();
                assert_eq!(
                    accepted,
                    finite && newer,
                    "intake verdict for tick {} after {newest_tick:?}",
                    s.tick
                );
                if accepted {
                    newest_tick = Some(s.tick);
                    latest = Some((*s, t));
                }
            }
            sent.push(b);
        }
        let before = c.phase.clone();
        let seen = latest.as_ref().map(|(s, at)| (s, ((t - at) * 1000.0) as f32));
        let out = c.tick(t, seen);
        if damped {
            assert!(
                matches!(c.phase, Phase::Damping(_) | Phase::Release { .. } | Phase::Done),
                "left the damping latch: {:?}",
                c.phase
            );
        }
        damped |= matches!(c.phase, Phase::Damping(_));
        let active = matches!(before, Phase::StandUp { .. } | Phase::Policy)
            || matches!(c.phase, Phase::StandUp { .. } | Phase::Policy);
        let unsafe_now = match seen {
            None => true,
            Some((s, age)) => safety_fault(s, age, &cfg).is_some(),
        };
        for msg in &out {
            let Message::JointCommand(cmds) = msg else { continue };
            for (j, k) in cmds.iter().enumerate() {
                assert!(
                    k.position.is_finite()
                        && k.velocity.is_finite()
                        && k.torque.is_finite()
                        && k.kp.is_finite()
                        && k.kd.is_finite(),
                    "non-finite command {k:?}"
                );
                assert!(
                    k.kp >= 0.0 && k.kp <= max_kp && k.kd >= 0.0 && k.kd <= max_kd,
                    "gains {k:?}"
                );
                if k.kp > 0.0 {
                    assert!(
                        k.position >= m.joint_lower[j] && k.position <= m.joint_upper[j],
                        "joint {j} target {} outside its limits",
                        k.position
                    );
                    assert!(
                        !(active && unsafe_now),
                        "stiff command in {:?} with an unsafe state ({:?})",
                        c.phase,
                        seen.map(|(s, a)| (s.rpy_deg, a))
                    );
                }
            }
        }
    }
}

// --- config ----------------------------------------------------------------------------------

/// Config TOML (see the module docs).
pub fn config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(cfg) = crate::config::GallopConfig::parse(text, "fuzz.toml") else { return };
    let again = crate::config::GallopConfig::parse(&cfg.to_toml(), "round trip")
        .unwrap_or_else(|e| panic!("a loaded config does not load again from its own TOML: {e:#}"));
    assert!(again == cfg, "the config changed in a round trip");
}

// --- registry --------------------------------------------------------------------------------

/// A registry index (see the module docs), opened in a folder of this process's.
pub fn registry(data: &[u8]) {
    use gallop_broker::registry::Registry;
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    // In memory where the machine has it: every publish fsyncs.
    let dir = DIR
        .get_or_init(|| {
            tempfile::tempdir_in("/dev/shm")
                .or_else(|_| tempfile::tempdir())
                .expect("a temp folder")
        })
        .path();
    let _ = std::fs::remove_dir_all(dir.join("blobs"));
    std::fs::write(dir.join("index.json"), data).expect("write the index");
    let Ok(mut r) = Registry::open(dir) else { return };
    let listed = r.list();
    for p in &listed {
        // Blobs are gone (swept at open): a listed version reads as an i/o error, not a panic.
        assert!(r.get(p.version).is_err());
        assert!(r.info(p.version).is_some());
    }
    for tag in ["latest", "promoted", ""] {
        let _ = r.resolve(tag);
    }
    let before = r.latest_version();
    let snap = PolicySnapshot { onnx: b"fuzz".to_vec(), iteration: u64::MAX, ..Default::default() };
    match r.publish(&snap) {
        Ok(info) => {
            assert!(
                info.version > before || before == u64::MAX,
                "publish went back from {before} to {}",
                info.version
            );
            assert_eq!(r.get(info.version).map(|s| s.onnx).ok(), Some(b"fuzz".to_vec()));
        }
        Err(e) => assert!(
            before == u64::MAX || matches!(e, gallop_broker::registry::RegistryError::Io { .. }),
            "publish into an opened registry failed: {e}"
        ),
    }
}

/// The harnesses on trivial inputs, and every target's checked-in corpus.
#[cfg(test)]
mod tests {
    #[test]
    fn the_harnesses_take_empty_and_trivial_inputs() {
        for (name, f) in super::TARGETS {
            for input in
                [&b""[..], b"\0", b"\x01\xff\xff\xff\xff", b"[run]\niterations = 1\n", b"{}"]
            {
                eprintln!("{name}: {input:?}");
                f(input);
            }
        }
    }

    // Every target's checked-in corpus (`fuzz/corpus/<target>/`: seeds, what libFuzzer kept,
    // and every crash it found, as a regression input) through its harness.
    use std::path::{Path, PathBuf};

    fn corpus(target: &str) -> Vec<PathBuf> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus").join(target);
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .map(|e| e.unwrap().path())
            .collect();
        files.sort();
        files
    }

    #[test]
    fn every_corpus_input_passes_its_harness() {
        for (target, harness) in super::TARGETS {
            let files = corpus(target);
            assert!(files.len() >= 2, "{target}: a corpus of {} files", files.len());
            for f in &files {
                let data = std::fs::read(f).unwrap();
                let caught = std::panic::catch_unwind(|| harness(&data));
                assert!(caught.is_ok(), "{target}: {} breaks its harness", f.display());
            }
            eprintln!("{target}: {} inputs", files.len());
        }
    }

    /// Writes the seed inputs (run once by hand: `cargo test --release -p gallop --lib
    /// fuzz::tests::write_seeds -- --ignored`); libFuzzer grows the corpus from them.
    #[test]
    #[ignore]
    fn write_seeds() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus");
        let put = |target: &str, name: &str, bytes: &[u8]| {
            std::fs::create_dir_all(root.join(target)).unwrap();
            std::fs::write(root.join(target).join(name), bytes).unwrap();
        };
        let c = gallop_broker::ingest::zero_chunk(2, 1);
        put("chunk", "valid-protobuf", &[&[0u8][..], &prost::Message::encode_to_vec(&c)].concat());
        put("chunk", "structured", &(0..64u8).map(|i| i.wrapping_mul(37) | 1).collect::<Vec<_>>());
        put("snapshot", "signed-standing", &[&[0u8][..], super::standing_onnx()].concat());
        put("snapshot", "unsigned-standing", &[&[1u8][..], super::standing_onnx()].concat());
        put("udp", "ramp", &(0..255u8).collect::<Vec<_>>());
        put("udp", "steady", &[3u8, 2].repeat(120));
        for f in
            ["configs/test/tiny.toml", "configs/train/flat.toml", "configs/cluster/secure.toml"]
        {
            let text = std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join(f)).unwrap();
            put("config", &f.replace('/', "_"), &text);
        }
        let dir = tempfile::tempdir().unwrap();
        let mut r = gallop_broker::registry::Registry::open(dir.path()).unwrap();
        for k in 0..3u8 {
            r.publish(&gallop_proto::pb::PolicySnapshot {
                onnx: vec![k],
                iteration: k as u64,
                ..Default::default()
            })
            .unwrap();
        }
        r.set_tag("stable", 2).unwrap();
        r.promote(gallop_proto::pb::Promotion {
            version: 1,
            metric: "seed".into(),
            score: 0.5,
            by: "admin".into(),
            ..Default::default()
        })
        .unwrap();
        put("registry", "three-versions", &std::fs::read(dir.path().join("index.json")).unwrap());
        put("registry", "empty", b"{\"versions\":[],\"tags\":{}}");
    }
}
