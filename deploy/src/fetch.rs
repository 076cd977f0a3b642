//! Policy fetch for the deploy agent: follow a tag on the broker's `PolicyFetch` API, verify
//! each snapshot's sha256 and signature, check its manifest against what this agent drives,
//! and load it with tract. The broker going away never stops the robot: [`watch`] keeps what
//! it has, logs, and reconnects with backoff.
//!
//! [`verify`] is the one intake check of a snapshot from the broker, for the deploy agent and
//! for actors alike: a refused snapshot never replaces the policy they run.
use crate::policy::Policy;
use gallop_proto::client::Broker;
use gallop_proto::obs_spec::{DEFAULT_SCALES, HISTORY_LEN, LITE3_JOINTS, NUM_JOINTS, frame_layout};
use gallop_proto::pb::policy_fetch_client::PolicyFetchClient;
use gallop_proto::pb::{Manifest, PolicySnapshot, WatchRequest};
use gallop_proto::signing::Trust;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::time::Duration;

/// Why a snapshot is refused; each names what does not fit.
pub fn check_manifest(m: &Manifest) -> Result<(), String> {
    let names: Vec<&str> = m.joint_names.iter().map(|s| s.as_str()).collect();
    if names != LITE3_JOINTS {
        return Err(format!(
            "manifest joint_names {names:?} are not the Lite3's official order {LITE3_JOINTS:?}"
        ));
    }
    for (field, len) in [
        ("default_joint_pos", m.default_joint_pos.len()),
        ("action_scale", m.action_scale.len()),
        ("kp", m.kp.len()),
        ("kd", m.kd.len()),
    ] {
        if len != NUM_JOINTS {
            return Err(format!("manifest {field}: {len} values, expected {NUM_JOINTS}"));
        }
    }
    if (m.control_dt - 0.02).abs() > 1e-4 {
        return Err(format!(
            "manifest control_dt {} s: this agent runs the 50 Hz (0.02 s) loop",
            m.control_dt
        ));
    }
    if m.obs_layout != frame_layout(&DEFAULT_SCALES) {
        return Err("manifest obs_layout differs from the observation builder's frame".into());
    }
    if m.history_len == 0 || m.history_len as usize > HISTORY_LEN {
        return Err(format!(
            "manifest history_len {}: the observation builder keeps 1 to {HISTORY_LEN} frames",
            m.history_len
        ));
    }
    if m.scan_dim > 0 {
        return Err(format!(
            "manifest scan_dim {}: a teacher reads the simulator's privileged terrain scan, which no robot has (deploy its distilled student)",
            m.scan_dim
        ));
    }
    Ok(())
}

/// A snapshot from the broker, checked before anything runs it: its bytes against the
/// announced sha256, its signature against the pinned keys (`trust`; none pinned: not
/// checked), and only then parsed and loaded by tract for `batch` robots, so unsigned bytes
/// never reach the ONNX parser.
pub fn verify(s: &PolicySnapshot, trust: &Trust, batch: usize) -> Result<Policy, String> {
    Policy::check_digest(&s.onnx, &s.sha256)
        .map_err(|e| format!("snapshot v{}: {e}", s.version))?;
    trust.verify(s).map_err(|e| e.to_string())?;
    Policy::load(&s.onnx, batch).map_err(|e| format!("snapshot v{}: {e}", s.version))
}

/// [`verify`] for the deploy agent (batch 1), plus the manifest check of what it drives.
pub fn load_snapshot(s: &PolicySnapshot, trust: &Trust) -> Result<Policy, String> {
    let p = verify(s, trust, 1)?;
    check_manifest(&p.manifest).map_err(|e| format!("snapshot v{}: {e}", s.version))?;
    Ok(p)
}

/// Follows `tag` on `broker` until `stop`, sending every verified new snapshot as
/// (version, policy) to `tx`. Refused snapshots are logged and skipped; a lost broker is
/// retried every `retry` (the agent keeps running what it has). Blocking: run it on a thread.
pub fn watch(
    broker: impl Into<Broker>,
    tag: String,
    trust: Trust,
    tx: Sender<(u64, Policy)>,
    stop: Arc<AtomicBool>,
    retry: Duration,
) {
    let broker = broker.into();
    let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => return tracing::error!("deploy: no runtime for the policy watch: {e}"),
    };
    let mut after = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let res: Result<(), String> = rt.block_on(async {
            let channel = broker.connect().await?;
            let mut client = PolicyFetchClient::new(channel)
                .max_decoding_message_size(gallop_proto::MAX_MESSAGE_BYTES);
            let mut stream = client
                .watch(WatchRequest { tag: tag.clone(), after_version: after })
                .await
                .map_err(|e| format!("watch: {e}"))?
                .into_inner();
            loop {
                let next = tokio::time::timeout(Duration::from_millis(200), stream.message()).await;
                if stop.load(Ordering::Relaxed) {
                    return Ok(());
                }
                let Ok(msg) = next else { continue };
                let Some(snap) = msg.map_err(|e| format!("watch stream: {e}"))? else {
                    return Err("watch stream ended".into());
                };
                after = after.max(snap.version);
                match load_snapshot(&snap, &trust) {
                    Ok(p) => {
                        tracing::info!("deploy: snapshot v{} verified and loaded", snap.version);
                        if tx.send((snap.version, p)).is_err() {
                            return Ok(());
                        }
                    }
                    Err(e) => tracing::warn!("deploy: refused {e}"),
                }
            }
        });
        if let Err(e) = res {
            tracing::warn!(
                "deploy: broker unavailable ({e}); keeping the current policy, retrying in {retry:?}"
            );
            std::thread::sleep(retry);
        }
    }
}
