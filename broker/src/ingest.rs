//! Chunk validation: shape, dtype, finite values, sizes.
//!
//! [`validate`] is the gate every chunk passes before the queue; the learner never sees a
//! chunk that failed it. A [`ValidationError`] names the field and what is wrong.
use gallop_proto::codec::{self, CodecError};
use gallop_proto::obs_spec::{NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use gallop_proto::pb::TrajectoryChunk;

/// A chunk that failed validation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("chunk field `{field}`: {reason}")]
pub struct ValidationError {
    /// The field path, e.g. `observations`.
    pub field: &'static str,
    /// What is wrong.
    pub reason: String,
}

impl ValidationError {
    /// A short reason class for counters (`shape`, `dtype`, `non_finite`, ...).
    pub fn kind(&self) -> &'static str {
        if self.reason.starts_with("shape") {
            "shape"
        } else if self.reason.starts_with("dtype") {
            "dtype"
        } else if self.reason.contains("non-finite") {
            "non_finite"
        } else if self.reason.contains("bytes") {
            "size"
        } else {
            "other"
        }
    }
}

fn err(field: &'static str, e: impl ToString) -> ValidationError {
    ValidationError { field, reason: e.to_string() }
}

fn finite(field: &'static str, v: &[f32]) -> Result<(), ValidationError> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(err(field, format!("non-finite value {} at flat index {i}", v[i]))),
    }
}

/// Checks a chunk; `state_dim` is the recurrent state size of the current policy (if known).
pub fn validate(
    c: &TrajectoryChunk,
    max_transitions: u64,
    state_dim: Option<usize>,
) -> Result<(), ValidationError> {
    if c.actor_id.is_empty() {
        return Err(err("actor_id", "empty"));
    }
    let (t, n) = (c.num_steps as usize, c.num_envs as usize);
    if t == 0 || n == 0 {
        return Err(err("num_steps", format!("T = {t}, N = {n}: both must be positive")));
    }
    if (t * n) as u64 > max_transitions {
        return Err(err(
            "num_steps",
            format!("T x N = {} exceeds the limit {max_transitions}", t * n),
        ));
    }
    let f = |field: &'static str, tensor, shape: &[usize]| -> Result<(), ValidationError> {
        let v = codec::decode_f32(tensor, shape).map_err(|e: CodecError| err(field, e))?;
        finite(field, &v)
    };
    f("observations", c.observations.as_ref(), &[t, n, POLICY_OBS_DIM])?;
    f("privileged_observations", c.privileged_observations.as_ref(), &[t, n, PRIVILEGED_OBS_DIM])?;
    f("actions", c.actions.as_ref(), &[t, n, NUM_JOINTS])?;
    f("log_probs", c.log_probs.as_ref(), &[t, n])?;
    f("rewards", c.rewards.as_ref(), &[t, n])?;
    f("last_observations", c.last_observations.as_ref(), &[n, POLICY_OBS_DIM])?;
    f(
        "last_privileged_observations",
        c.last_privileged_observations.as_ref(),
        &[n, PRIVILEGED_OBS_DIM],
    )?;
    let shape = codec::shape_of(c.recurrent_state.as_ref());
    let sd = match state_dim {
        Some(s) => s,
        None if shape.len() == 2 => shape[1],
        None => {
            return Err(err(
                "recurrent_state",
                format!("shape {shape:?}, expected [N, state_dim]"),
            ));
        }
    };
    f("recurrent_state", c.recurrent_state.as_ref(), &[n, sd])?;
    let dones = codec::decode_u8(c.dones.as_ref(), &[t, n]).map_err(|e| err("dones", e))?;
    let timeouts =
        codec::decode_u8(c.timeouts.as_ref(), &[t, n]).map_err(|e| err("timeouts", e))?;
    if let Some(i) = dones.iter().position(|&d| d > 1) {
        return Err(err("dones", format!("value {} at flat index {i} is not 0 or 1", dones[i])));
    }
    if let Some(i) = timeouts.iter().zip(&dones).position(|(&o, &d)| o > d) {
        return Err(err("timeouts", format!("time-out without done at flat index {i}")));
    }
    if c.terrain_scan.is_some() {
        let (scan, _) = codec::decode_f32_any(c.terrain_scan.as_ref(), 3, &[Some(t + 1), Some(n)])
            .map_err(|e| err("terrain_scan", e))?;
        finite("terrain_scan", &scan)?;
    }
    validate_sensors(c, t, n)
}

/// The exteroception fields: all absent, or all present with a pool of finite, non-negative
/// depths and indices that point into it.
fn validate_sensors(c: &TrajectoryChunk, t: usize, n: usize) -> Result<(), ValidationError> {
    let fields = [
        ("depth_frames", &c.depth_frames),
        ("depth_index", &c.depth_index),
        ("cube_frames", &c.cube_frames),
        ("cube_index", &c.cube_index),
        ("foot_depth", &c.foot_depth),
    ];
    let present = fields.iter().filter(|f| f.1.is_some()).count();
    if present == 0 {
        return Ok(());
    }
    if let Some((name, _)) = fields.iter().find(|f| f.1.is_none()) {
        return Err(err(name, "missing (sensor fields come all together or not at all)"));
    }
    let depths = |field: &'static str, v: &[f32]| -> Result<(), ValidationError> {
        finite(field, v)?;
        match v.iter().position(|&x| x < 0.0) {
            None => Ok(()),
            Some(i) => Err(err(field, format!("negative depth {} at flat index {i}", v[i]))),
        }
    };
    let pool = |field: &'static str,
                tensor,
                rank: usize,
                fixed: &[Option<usize>]|
     -> Result<usize, ValidationError> {
        let (v, shape) = codec::decode_f32_any(tensor, rank, fixed).map_err(|e| err(field, e))?;
        if shape[0] == 0 {
            return Err(err(field, "shape: empty frame pool"));
        }
        depths(field, &v)?;
        Ok(shape[0])
    };
    let index = |field: &'static str, tensor, size: usize| -> Result<(), ValidationError> {
        let idx = codec::decode_i32(tensor, &[t + 1, n]).map_err(|e| err(field, e))?;
        match idx.iter().position(|&k| k < 0 || k as usize >= size) {
            None => Ok(()),
            Some(i) => Err(err(
                field,
                format!("index {} at flat index {i} outside the pool of {size}", idx[i]),
            )),
        }
    };
    let f = pool("depth_frames", c.depth_frames.as_ref(), 3, &[])?;
    index("depth_index", c.depth_index.as_ref(), f)?;
    let g = pool("cube_frames", c.cube_frames.as_ref(), 4, &[None, Some(5)])?;
    index("cube_index", c.cube_index.as_ref(), g)?;
    let (foot, _) = codec::decode_f32_any(c.foot_depth.as_ref(), 3, &[Some(t + 1), Some(n)])
        .map_err(|e| err("foot_depth", e))?;
    depths("foot_depth", &foot)
}

/// Payload size of a chunk in bytes (what the queue bound counts).
pub fn chunk_bytes(c: &TrajectoryChunk) -> u64 {
    [
        &c.observations,
        &c.privileged_observations,
        &c.actions,
        &c.log_probs,
        &c.rewards,
        &c.dones,
        &c.timeouts,
        &c.recurrent_state,
        &c.last_observations,
        &c.last_privileged_observations,
        &c.depth_frames,
        &c.depth_index,
        &c.cube_frames,
        &c.cube_index,
        &c.foot_depth,
        &c.terrain_scan,
    ]
    .iter()
    .map(|t| t.as_ref().map(|t| t.data.len() as u64).unwrap_or(0))
    .sum()
}

/// A valid chunk of `t` steps x `n` robots, all zeros, episodes ending at the last step
/// (fuzz seeds, load tests).
pub fn zero_chunk(t: usize, n: usize) -> gallop_proto::pb::TrajectoryChunk {
    use gallop_proto::codec::{f32_tensor, u8_tensor};
    let z = |len: usize| vec![0.0f32; len];
    let last: Vec<u8> = (0..t * n).map(|k| u8::from(k / n == t - 1)).collect();
    gallop_proto::pb::TrajectoryChunk {
        actor_id: "zero".into(),
        num_steps: t as u32,
        num_envs: n as u32,
        observations: Some(f32_tensor(
            &z(t * n * gallop_proto::obs_spec::POLICY_OBS_DIM),
            &[t, n, gallop_proto::obs_spec::POLICY_OBS_DIM],
        )),
        privileged_observations: Some(f32_tensor(
            &z(t * n * gallop_proto::obs_spec::PRIVILEGED_OBS_DIM),
            &[t, n, gallop_proto::obs_spec::PRIVILEGED_OBS_DIM],
        )),
        actions: Some(f32_tensor(
            &z(t * n * gallop_proto::obs_spec::NUM_JOINTS),
            &[t, n, gallop_proto::obs_spec::NUM_JOINTS],
        )),
        log_probs: Some(f32_tensor(&z(t * n), &[t, n])),
        rewards: Some(f32_tensor(&z(t * n), &[t, n])),
        dones: Some(u8_tensor(&last, &[t, n])),
        timeouts: Some(u8_tensor(&last, &[t, n])),
        recurrent_state: Some(f32_tensor(&[], &[n, 0])),
        last_observations: Some(f32_tensor(
            &z(n * gallop_proto::obs_spec::POLICY_OBS_DIM),
            &[n, gallop_proto::obs_spec::POLICY_OBS_DIM],
        )),
        last_privileged_observations: Some(f32_tensor(
            &z(n * gallop_proto::obs_spec::PRIVILEGED_OBS_DIM),
            &[n, gallop_proto::obs_spec::PRIVILEGED_OBS_DIM],
        )),
        ..Default::default()
    }
}
