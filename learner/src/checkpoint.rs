//! Checkpoints: everything needed to resume exactly.
//!
//! One file, `checkpoints/ckpt_<iteration>.bin` (and `latest.bin`): the magic `GALLOPCK`,
//! a little-endian u64 header length, a JSON header (iteration, current learning rate, RNG
//! state, Adam step and constants, normalisers, learner config, parameter shapes, runner
//! counters), then raw f32 arrays: parameters, Adam first moments, Adam second moments.
//! Written with write, fsync, rename, so a crash never leaves half a checkpoint.
use crate::agent::Agent;
use crate::config::LearnerConfig;
use crate::model::Normalizer;
use crate::optim::{Adam, HostParams};
use crate::rng::SplitMix64;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::path::Path;

const MAGIC: &[u8; 8] = b"GALLOPCK";

/// Checkpoint failures; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// I/O.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Not a Gallop checkpoint, or truncated, or from a different network.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        what: String,
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Header {
    format: u32,
    iteration: u64,
    learning_rate: f64,
    rng: SplitMix64,
    adam_step: u64,
    adam_betas: [f32; 2],
    adam_eps: f32,
    obs_norm: Normalizer,
    priv_norm: Normalizer,
    config: LearnerConfig,
    shapes: Vec<Vec<usize>>,
    m_lens: Vec<usize>,
    v_lens: Vec<usize>,
    /// Runner counters (total env steps, wall time, ...), opaque here.
    runner: serde_json::Value,
}

/// Serialises the learner state (and opaque runner counters) to bytes.
pub fn to_bytes(agent: &Agent, runner: serde_json::Value) -> Vec<u8> {
    let (p, adam, lr, rng, iteration) = agent.parts();
    let (obs_norm, priv_norm) = match agent {
        Agent::Mlp(ppo) => (ppo.obs_norm.clone(), ppo.priv_norm.clone()),
        Agent::PsNet(_) => (Normalizer::new(0), Normalizer::new(0)),
    };
    let h = Header {
        format: 1,
        iteration,
        learning_rate: lr,
        rng,
        adam_step: adam.step,
        adam_betas: [adam.beta1, adam.beta2],
        adam_eps: adam.eps,
        obs_norm,
        priv_norm,
        config: agent.cfg().clone(),
        shapes: p.shapes.clone(),
        m_lens: adam.m.iter().map(|v| v.len()).collect(),
        v_lens: adam.v.iter().map(|v| v.len()).collect(),
        runner,
    };
    let header = serde_json::to_vec(&h).expect("header serialises");
    let mut out = Vec::with_capacity(
        16 + header.len() + 4 * p.values.iter().map(|v| v.len() * 3).sum::<usize>(),
    );
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    for v in p.values.iter().chain(&adam.m).chain(&adam.v) {
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
    out
}

/// Writes a checkpoint atomically.
pub fn save(path: &Path, agent: &Agent, runner: serde_json::Value) -> Result<(), CheckpointError> {
    gallop_proto::durable::write_atomic(path, &to_bytes(agent, runner))
        .map_err(|source| CheckpointError::Io { path: path.display().to_string(), source })
}

/// Loads a checkpoint into a fresh learner on `device`; returns it with the runner counters.
pub fn load(path: &Path, device: Device) -> Result<(Agent, serde_json::Value), CheckpointError> {
    let name = path.display().to_string();
    let bytes =
        std::fs::read(path).map_err(|source| CheckpointError::Io { path: name.clone(), source })?;
    from_bytes(&bytes, device).map_err(|what| CheckpointError::Format { path: name, what })
}

/// Parses checkpoint bytes.
pub fn from_bytes(bytes: &[u8], device: Device) -> Result<(Agent, serde_json::Value), String> {
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err("not a Gallop checkpoint (bad magic)".into());
    }
    let hl = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
    let h: Header = serde_json::from_slice(bytes.get(16..16 + hl).ok_or("truncated header")?)
        .map_err(|e| format!("header: {e}"))?;
    let mut off = 16 + hl;
    let mut take = |n: usize| -> Result<Vec<f32>, String> {
        let b = bytes.get(off..off + 4 * n).ok_or("truncated tensor data")?;
        off += 4 * n;
        Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    };
    let values =
        h.shapes.iter().map(|s| take(s.iter().product())).collect::<Result<Vec<_>, _>>()?;
    let m = h.m_lens.iter().map(|&n| take(n)).collect::<Result<Vec<_>, _>>()?;
    let v = h.v_lens.iter().map(|&n| take(n)).collect::<Result<Vec<_>, _>>()?;
    let mut agent = Agent::new(h.config.clone(), device);
    let adam = Adam {
        beta1: h.adam_betas[0],
        beta2: h.adam_betas[1],
        eps: h.adam_eps,
        step: h.adam_step,
        m,
        v,
    };
    agent.restore(
        HostParams { shapes: h.shapes, values },
        adam,
        h.learning_rate,
        h.rng,
        h.iteration,
    )?;
    if let Agent::Mlp(ppo) = &mut agent {
        ppo.obs_norm = h.obs_norm;
        ppo.priv_norm = h.priv_norm;
    }
    Ok((agent, h.runner))
}
