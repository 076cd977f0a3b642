//! What several commands build from a config alike: the snapshot manifest of its robot, an
//! actor's settings, the snapshot keys it trusts and signs with, and the tracking fraction
//! every report quotes.
use crate::config::GallopConfig;
use anyhow::Result;
use gallop_actor::stream::ActorSettings;
use gallop_learner::export::{ManifestInputs, manifest};
use gallop_proto::pb::Manifest;
use gallop_proto::signing::{SigningKey, Trust};
use gallop_sim::robot::RobotModel;
use std::sync::Arc;

/// The snapshot manifest for this config's robot (and, for PS-Net, its camera).
pub fn robot_manifest(cfg: &GallopConfig) -> Result<Manifest> {
    let model: RobotModel = gallop_sim::robot::load_model(&cfg.sim.urdf)?;
    let joints = model.actuated();
    let psnet = cfg.learner.network == gallop_learner::config::Network::Psnet;
    let state = if psnet { vec![cfg.learner.psnet.gru as u32] } else { vec![0] };
    let mut m = manifest(
        &ManifestInputs {
            joint_names: joints.iter().map(|j| j.name.clone()).collect(),
            default_joint_pos: &cfg.env.default_q(),
            action_scale: &cfg.env.scales(),
            kp: &[cfg.sim.kp; 12],
            kd: &[cfg.sim.kd; 12],
            torque_limits: &joints.iter().map(|j| j.effort).collect::<Vec<_>>(),
            sim_dt: cfg.sim.dt,
            decimation: cfg.sim.decimation,
            action_clip: cfg.env.action_clip,
        },
        state,
    );
    m.joint_lower = joints.iter().map(|j| j.lower).collect();
    m.joint_upper = joints.iter().map(|j| j.upper).collect();
    m.scan_dim = cfg.learner.scan_dim as u32;
    if psnet {
        let d = &cfg.env.sensors.depth;
        m.depth_input_name = gallop_learner::export_psnet::DEPTH.into();
        m.depth_shape = d.resolution.iter().map(|&x| x as u32).collect();
        m.camera = vec![
            d.hfov_deg,
            d.vfov_deg,
            d.pos[0],
            d.pos[1],
            d.pos[2],
            d.pitch_deg,
            d.far,
            d.refresh_hz,
        ];
    }
    Ok(m)
}

/// Settings of actor number `k`.
pub fn actor_settings(cfg: &GallopConfig, k: u64) -> ActorSettings {
    ActorSettings {
        sim: cfg.sim.clone(),
        env: cfg.env.clone(),
        actor: cfg.actor.clone(),
        seed: cfg.run.seed + 1000 * k,
        record_dir: None,
        trust: Trust::default(),
        pause: None,
    }
}

/// The snapshot keys the config trusts (`[security.signing] trusted`).
pub fn trust(cfg: &GallopConfig) -> Result<Trust> {
    Ok(Trust::load(&cfg.security.signing.trusted)?)
}

/// The learner's signing key (`[security.signing] key`), if the config names one.
pub fn signer(cfg: &GallopConfig) -> Result<Option<Arc<SigningKey>>> {
    let Some(secret) = &cfg.security.signing.key else { return Ok(None) };
    let text = secret.lines("signing.key")?.join("");
    let origin =
        if secret.file.is_empty() { format!("${}", secret.env) } else { secret.file.clone() };
    Ok(Some(Arc::new(SigningKey::from_hex(&text, &origin)?)))
}

/// The training log's velocity tracking as a fraction of its maximum (weight x control dt
/// per step): the number training reports and the docs quote ("walks at 0.8").
pub fn tracking_fraction(
    cfg: &GallopConfig,
    reward: &std::collections::BTreeMap<String, f64>,
) -> f64 {
    let max =
        cfg.env.rewards.tracking_lin_vel as f64 * (cfg.sim.dt * cfg.sim.decimation as f32) as f64;
    reward.get("tracking_lin_vel").copied().unwrap_or(0.0) / max.max(1e-12)
}
