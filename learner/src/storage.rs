//! Rollout storage: validated chunks -> one batch, returns and advantages, minibatches.
//!
//! Layout: transitions are indexed `t * n + e` (time-major, `n` envs across all chunks of
//! the batch). Time-outs are bootstrapped here, when the step is stored (rsl_rl's rule:
//! r += γ V(s_t) on a time-out), not in the update. Recurrent split-and-pad will live here
//! too, so PPO never asks whether the policy is recurrent.
use gallop_proto::codec::{decode_f32, decode_f32_any, decode_i32, decode_u8};
use gallop_proto::obs_spec::{NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use gallop_proto::pb::TrajectoryChunk;
use std::collections::BTreeMap;

/// Why chunks could not form a batch.
#[derive(Debug, thiserror::Error)]
pub enum StorageError {
    /// Chunks of one batch must share T.
    #[error("chunk {index}: T = {got}, the batch has T = {want}")]
    Steps {
        /// Chunk index in the batch.
        index: usize,
        /// Its T.
        got: usize,
        /// The batch T.
        want: usize,
    },
    /// A field did not decode (cannot happen after broker validation).
    #[error("chunk {index}: {field}: {reason}")]
    Field {
        /// Chunk index.
        index: usize,
        /// Field.
        field: &'static str,
        /// What.
        reason: String,
    },
    /// No chunk at all.
    #[error("empty batch")]
    Empty,
}

/// Episode and reward statistics merged over a batch's chunks.
#[derive(Debug, Clone, Default)]
pub struct BatchStats {
    /// Finished episodes.
    pub episodes: u32,
    /// Sum of their returns.
    pub return_sum: f64,
    /// Sum of their lengths.
    pub length_sum: f64,
    /// Per reward term: sum over robot-steps.
    pub reward_terms: BTreeMap<String, f64>,
    /// Terminations by cause.
    pub terminations: BTreeMap<String, u32>,
    /// Diagnostic sums over robot-steps.
    pub sums: BTreeMap<String, f64>,
    /// Robot-steps.
    pub steps: u64,
    /// Oldest and newest behaviour policy version.
    pub versions: (u64, u64),
    /// Per terrain type: level sums and robot-steps (mean level = sum / steps).
    pub levels: BTreeMap<String, (f64, u64)>,
    /// Curriculum moves.
    pub curriculum: BTreeMap<String, u32>,
    /// Per terrain type: robot-steps at each level (where the robots are).
    pub level_counts: BTreeMap<String, Vec<u64>>,
}

/// One PPO batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Steps per env.
    pub t: usize,
    /// Envs (all chunks).
    pub n: usize,
    /// `[T*n, POLICY_OBS_DIM]` raw policy observations.
    pub obs: Vec<f32>,
    /// `[T*n, PRIVILEGED_OBS_DIM]`.
    pub privileged: Vec<f32>,
    /// `[T*n, 12]`.
    pub actions: Vec<f32>,
    /// `[T*n]` behaviour log-probs.
    pub log_probs: Vec<f32>,
    /// `[T*n]`.
    pub rewards: Vec<f32>,
    /// `[T*n]` 1.0 where the episode ended after the step.
    pub dones: Vec<f32>,
    /// `[T*n]` 1.0 on time-outs.
    pub timeouts: Vec<f32>,
    /// `[n, PRIVILEGED_OBS_DIM]` after the last step.
    pub last_privileged: Vec<f32>,
    /// `[n, POLICY_OBS_DIM]` policy input after the last step.
    pub last_obs: Vec<f32>,
    /// `[n, state_dim]` recurrent state at the start of each env's sequence.
    pub state0: Vec<f32>,
    /// Recurrent state size of the behaviour policy.
    pub state_dim: usize,
    /// Merged statistics.
    pub stats: BatchStats,
    /// Exteroception, when the actors render sensors.
    pub sensors: Option<SensorBatch>,
    /// Values per transition of the teacher's privileged terrain scan (0: the chunks carry
    /// none).
    pub scan_dim: usize,
    /// `[T*n, scan_dim]` the terrain scan each policy input was read with.
    pub scan: Vec<f32>,
    /// `[n, scan_dim]` the terrain scan after the last step.
    pub last_scan: Vec<f32>,
}

/// A batch's sensor frames: the chunks' frame pools concatenated, and for every transition
/// the index of its frame, in the batch layout `step * n + env`, with row `t` the frame
/// after the last step. A frame repeats over the 5 policy steps of a 10 Hz camera, so an
/// encoder can run once per pooled frame and gather by index.
#[derive(Debug, Clone, Default)]
pub struct SensorBatch {
    /// Depth frame size `[H, W]`.
    pub depth_hw: [usize; 2],
    /// `[F, H, W]` unique depth frames.
    pub depth_frames: Vec<f32>,
    /// `[(t + 1) * n]` index into `depth_frames`.
    pub depth_index: Vec<u32>,
    /// Cube face resolution S.
    pub cube_res: usize,
    /// `[G, 5, S, S]` unique cube maps.
    pub cube_frames: Vec<f32>,
    /// `[(t + 1) * n]` index into `cube_frames`.
    pub cube_index: Vec<u32>,
    /// Foot depth values per transition K.
    pub foot_dim: usize,
    /// `[(t + 1) * n, K]`.
    pub foot: Vec<f32>,
}

impl SensorBatch {
    /// Unique depth frames.
    pub fn num_depth_frames(&self) -> usize {
        self.depth_frames.len() / (self.depth_hw[0] * self.depth_hw[1]).max(1)
    }

    /// The depth frame of batch row `row` (`step * n + env`, `step` up to `t`).
    pub fn depth(&self, row: usize) -> &[f32] {
        let sz = self.depth_hw[0] * self.depth_hw[1];
        let k = self.depth_index[row] as usize;
        &self.depth_frames[k * sz..(k + 1) * sz]
    }

    /// The cube map of batch row `row`.
    pub fn cube(&self, row: usize) -> &[f32] {
        let sz = 5 * self.cube_res * self.cube_res;
        let k = self.cube_index[row] as usize;
        &self.cube_frames[k * sz..(k + 1) * sz]
    }

    /// Appends chunk `c` (`cn` envs, placed at env offset `e0` of `n`) into the batch layout.
    fn add_chunk(
        &mut self,
        c: &TrajectoryChunk,
        index: usize,
        t: usize,
        n: usize,
        e0: usize,
    ) -> Result<(), StorageError> {
        let fe = |field: &'static str| {
            move |e: gallop_proto::codec::CodecError| StorageError::Field {
                index,
                field,
                reason: e.to_string(),
            }
        };
        let cn = c.num_envs as usize;
        let (depth, ds) =
            decode_f32_any(c.depth_frames.as_ref(), 3, &[]).map_err(fe("depth_frames"))?;
        let (cube, cs) = decode_f32_any(c.cube_frames.as_ref(), 4, &[None, Some(5)])
            .map_err(fe("cube_frames"))?;
        let (foot, fs) = decode_f32_any(c.foot_depth.as_ref(), 3, &[Some(t + 1), Some(cn)])
            .map_err(fe("foot_depth"))?;
        let di = decode_i32(c.depth_index.as_ref(), &[t + 1, cn]).map_err(fe("depth_index"))?;
        let ci = decode_i32(c.cube_index.as_ref(), &[t + 1, cn]).map_err(fe("cube_index"))?;
        if self.depth_index.is_empty() {
            self.depth_hw = [ds[1], ds[2]];
            self.cube_res = cs[2];
            self.foot_dim = fs[2];
            self.depth_index = vec![0; (t + 1) * n];
            self.cube_index = vec![0; (t + 1) * n];
            self.foot = vec![0.0; (t + 1) * n * fs[2]];
        } else if [ds[1], ds[2]] != self.depth_hw
            || cs[2] != self.cube_res
            || fs[2] != self.foot_dim
        {
            return Err(StorageError::Field {
                index,
                field: "depth_frames",
                reason: "sensor sizes differ between chunks".into(),
            });
        }
        let (d0, c0) = (
            self.num_depth_frames() as u32,
            (self.cube_frames.len() / (5 * self.cube_res * self.cube_res)) as u32,
        );
        self.depth_frames.extend_from_slice(&depth);
        self.cube_frames.extend_from_slice(&cube);
        let k = self.foot_dim;
        for s in 0..=t {
            for e in 0..cn {
                let (src, dst) = (s * cn + e, s * n + e0 + e);
                self.depth_index[dst] = d0 + di[src] as u32;
                self.cube_index[dst] = c0 + ci[src] as u32;
                self.foot[dst * k..(dst + 1) * k].copy_from_slice(&foot[src * k..(src + 1) * k]);
            }
        }
        Ok(())
    }
}

impl Batch {
    /// Transitions in the batch.
    pub fn len(&self) -> usize {
        self.t * self.n
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Builds a batch from chunks that share T.
    pub fn from_chunks(chunks: &[TrajectoryChunk]) -> Result<Self, StorageError> {
        let first = chunks.first().ok_or(StorageError::Empty)?;
        let t = first.num_steps as usize;
        let n: usize = chunks.iter().map(|c| c.num_envs as usize).sum();
        let mut b = Batch {
            t,
            n,
            obs: vec![0.0; t * n * POLICY_OBS_DIM],
            privileged: vec![0.0; t * n * PRIVILEGED_OBS_DIM],
            actions: vec![0.0; t * n * NUM_JOINTS],
            log_probs: vec![0.0; t * n],
            rewards: vec![0.0; t * n],
            dones: vec![0.0; t * n],
            timeouts: vec![0.0; t * n],
            last_privileged: Vec::with_capacity(n * PRIVILEGED_OBS_DIM),
            last_obs: Vec::with_capacity(n * POLICY_OBS_DIM),
            state0: Vec::new(),
            state_dim: gallop_proto::codec::shape_of(first.recurrent_state.as_ref())
                .get(1)
                .copied()
                .unwrap_or(0),
            stats: BatchStats { versions: (u64::MAX, 0), ..Default::default() },
            sensors: first.depth_frames.is_some().then(SensorBatch::default),
            scan_dim: 0,
            scan: Vec::new(),
            last_scan: Vec::new(),
        };
        if first.terrain_scan.is_some() {
            b.scan_dim = gallop_proto::codec::shape_of(first.terrain_scan.as_ref())
                .get(2)
                .copied()
                .unwrap_or(0);
            b.scan = vec![0.0; t * n * b.scan_dim];
            b.last_scan = vec![0.0; n * b.scan_dim];
        }
        let mut e0 = 0;
        for (index, c) in chunks.iter().enumerate() {
            let ct = c.num_steps as usize;
            let cn = c.num_envs as usize;
            if ct != t {
                return Err(StorageError::Steps { index, got: ct, want: t });
            }
            let fe = |field: &'static str| {
                move |e: gallop_proto::codec::CodecError| StorageError::Field {
                    index,
                    field,
                    reason: e.to_string(),
                }
            };
            let obs = decode_f32(c.observations.as_ref(), &[t, cn, POLICY_OBS_DIM])
                .map_err(fe("observations"))?;
            let prv = decode_f32(c.privileged_observations.as_ref(), &[t, cn, PRIVILEGED_OBS_DIM])
                .map_err(fe("privileged_observations"))?;
            let act =
                decode_f32(c.actions.as_ref(), &[t, cn, NUM_JOINTS]).map_err(fe("actions"))?;
            let lp = decode_f32(c.log_probs.as_ref(), &[t, cn]).map_err(fe("log_probs"))?;
            let rw = decode_f32(c.rewards.as_ref(), &[t, cn]).map_err(fe("rewards"))?;
            let dn = decode_u8(c.dones.as_ref(), &[t, cn]).map_err(fe("dones"))?;
            let to = decode_u8(c.timeouts.as_ref(), &[t, cn]).map_err(fe("timeouts"))?;
            let lpv =
                decode_f32(c.last_privileged_observations.as_ref(), &[cn, PRIVILEGED_OBS_DIM])
                    .map_err(fe("last_privileged_observations"))?;
            for s in 0..t {
                for e in 0..cn {
                    let src = s * cn + e;
                    let dst = s * n + e0 + e;
                    b.obs[dst * POLICY_OBS_DIM..(dst + 1) * POLICY_OBS_DIM]
                        .copy_from_slice(&obs[src * POLICY_OBS_DIM..(src + 1) * POLICY_OBS_DIM]);
                    b.privileged[dst * PRIVILEGED_OBS_DIM..(dst + 1) * PRIVILEGED_OBS_DIM]
                        .copy_from_slice(
                            &prv[src * PRIVILEGED_OBS_DIM..(src + 1) * PRIVILEGED_OBS_DIM],
                        );
                    b.actions[dst * NUM_JOINTS..(dst + 1) * NUM_JOINTS]
                        .copy_from_slice(&act[src * NUM_JOINTS..(src + 1) * NUM_JOINTS]);
                    b.log_probs[dst] = lp[src];
                    b.rewards[dst] = rw[src];
                    b.dones[dst] = dn[src] as f32;
                    b.timeouts[dst] = to[src] as f32;
                }
            }
            b.last_privileged.extend_from_slice(&lpv);
            b.last_obs.extend(
                decode_f32(c.last_observations.as_ref(), &[cn, POLICY_OBS_DIM])
                    .map_err(fe("last_observations"))?,
            );
            b.state0.extend(
                decode_f32(c.recurrent_state.as_ref(), &[cn, b.state_dim])
                    .map_err(fe("recurrent_state"))?,
            );
            match (&mut b.sensors, c.depth_frames.is_some()) {
                (Some(sb), true) => sb.add_chunk(c, index, t, n, e0)?,
                (None, false) => {}
                _ => {
                    return Err(StorageError::Field {
                        index,
                        field: "depth_frames",
                        reason: "some chunks carry sensors and some do not".into(),
                    });
                }
            }
            if c.terrain_scan.is_some() != (b.scan_dim > 0) {
                return Err(StorageError::Field {
                    index,
                    field: "terrain_scan",
                    reason: "some chunks carry a terrain scan and some do not".into(),
                });
            }
            if b.scan_dim > 0 {
                let d = b.scan_dim;
                let scan = decode_f32(c.terrain_scan.as_ref(), &[t + 1, cn, d])
                    .map_err(fe("terrain_scan"))?;
                for s in 0..t {
                    let (src, dst) = (s * cn * d, (s * n + e0) * d);
                    b.scan[dst..dst + cn * d].copy_from_slice(&scan[src..src + cn * d]);
                }
                b.last_scan[e0 * d..(e0 + cn) * d].copy_from_slice(&scan[t * cn * d..]);
            }
            e0 += cn;
            if let Some(ep) = &c.episodes {
                let st = &mut b.stats;
                st.episodes += ep.count;
                st.return_sum += ep.return_sum;
                st.length_sum += ep.length_sum;
                st.steps += ep.steps;
                for (k, v) in &ep.reward_terms {
                    *st.reward_terms.entry(k.clone()).or_default() += v;
                }
                for (k, v) in &ep.terminations {
                    *st.terminations.entry(k.clone()).or_default() += v;
                }
                for (k, v) in &ep.sums {
                    *st.sums.entry(k.clone()).or_default() += v;
                }
                for (k, v) in &ep.level_sums {
                    let e = st.levels.entry(k.clone()).or_default();
                    e.0 += v;
                    e.1 += ep.level_steps.get(k).copied().unwrap_or(0);
                }
                for (k, v) in &ep.curriculum {
                    *st.curriculum.entry(k.clone()).or_default() += v;
                }
                for (k, v) in &ep.level_counts {
                    let e = st.level_counts.entry(k.clone()).or_default();
                    if e.len() < v.steps.len() {
                        e.resize(v.steps.len(), 0);
                    }
                    for (a, b) in e.iter_mut().zip(&v.steps) {
                        *a += b;
                    }
                }
            }
            b.stats.versions = (
                b.stats.versions.0.min(c.policy_version),
                b.stats.versions.1.max(c.policy_version),
            );
        }
        Ok(b)
    }
}

/// Recurrent minibatches are whole env sequences (all T steps of a subset of envs), each
/// starting from the GRU state its chunk carried. Where an episode ends inside a sequence
/// the next step starts from a zero state: `keep[t * n + e]` is 0 there (after a done at
/// t - 1), else 1. With a masked GRU this replaces rsl_rl's split-at-dones-and-pad: no
/// padding, no trajectory bookkeeping in the algorithm.
pub fn episode_keep(dones: &[f32], t: usize, n: usize) -> Vec<f32> {
    (0..t * n).map(|i| if i < n { 1.0 } else { 1.0 - dones[i - n] }).collect()
}

/// The successor frame o_{t+1} of every transition (`[T * n, FRAME_DIM]`: the newest frame
/// of the next policy input, or of `last_obs` after the last step) and its mask (0 where the
/// episode ended at t: the next input belongs to a new episode).
pub fn next_frames(b: &Batch) -> (Vec<f32>, Vec<f32>) {
    use gallop_proto::obs_spec::FRAME_DIM;
    let newest = |row: &[f32]| row[POLICY_OBS_DIM - FRAME_DIM..].to_vec();
    let mut frames = Vec::with_capacity(b.len() * FRAME_DIM);
    for i in 0..b.len() {
        let next = if i + b.n < b.len() {
            &b.obs[(i + b.n) * POLICY_OBS_DIM..(i + b.n + 1) * POLICY_OBS_DIM]
        } else {
            &b.last_obs
                [(i + b.n - b.len()) * POLICY_OBS_DIM..(i + b.n - b.len() + 1) * POLICY_OBS_DIM]
        };
        frames.extend(newest(next));
    }
    (frames, b.dones.iter().map(|d| 1.0 - d).collect())
}

/// Rows of `src` (`[T * n, dim]`) for the envs `envs`, in minibatch layout `t * |envs| + j`.
pub fn gather_envs(src: &[f32], dim: usize, t: usize, n: usize, envs: &[usize]) -> Vec<f32> {
    let mut out = Vec::with_capacity(t * envs.len() * dim);
    for s in 0..t {
        for &e in envs {
            let i = s * n + e;
            out.extend_from_slice(&src[i * dim..(i + 1) * dim]);
        }
    }
    out
}

/// A minibatch's own frame pool: the unique frames its rows point at (`[F_m, size]`) and
/// each row's index into it.
pub fn local_pool(
    frames: &[f32],
    size: usize,
    index: &[u32],
    rows: impl Iterator<Item = usize>,
) -> (Vec<f32>, Vec<i64>) {
    let mut map = std::collections::HashMap::new();
    let mut pool = Vec::new();
    let idx = rows
        .map(|r| {
            let k = index[r] as usize;
            let next = map.len() as i64;
            *map.entry(k).or_insert_with(|| {
                pool.extend_from_slice(&frames[k * size..(k + 1) * size]);
                next
            })
        })
        .collect();
    (pool, idx)
}

/// Bootstraps time-outs into the rewards: r_t += γ V(s_t) where the episode timed out.
pub fn bootstrap_timeouts(rewards: &mut [f32], values: &[f32], timeouts: &[f32], gamma: f32) {
    for ((r, v), to) in rewards.iter_mut().zip(values).zip(timeouts) {
        *r += gamma * v * to;
    }
}

/// GAE's discount and its λ.
#[derive(Debug, Clone, Copy)]
pub struct Gae {
    /// Discount γ.
    pub gamma: f32,
    /// GAE λ.
    pub lam: f32,
}

/// GAE over a `[T, n]` batch with `gae`'s γ and λ. Returns `(advantages, returns)`.
pub fn compute_gae(
    gae_params: Gae,
    rewards: &[f32],
    values: &[f32],
    dones: &[f32],
    last_values: &[f32],
    t: usize,
    n: usize,
) -> (Vec<f32>, Vec<f32>) {
    let Gae { gamma, lam } = gae_params;
    let mut adv = vec![0.0f32; t * n];
    let mut ret = vec![0.0f32; t * n];
    for e in 0..n {
        let mut gae = 0.0f32;
        for s in (0..t).rev() {
            let i = s * n + e;
            let next_value = if s == t - 1 { last_values[e] } else { values[i + n] };
            let not_done = 1.0 - dones[i];
            // δ_t = r_t + γ V(s_{t+1}) (1 - d_t) - V(s_t)
            let delta = rewards[i] + not_done * gamma * next_value - values[i];
            // A_t = δ_t + γ λ (1 - d_t) A_{t+1}
            gae = delta + not_done * gamma * lam * gae;
            adv[i] = gae;
            // R_t = A_t + V(s_t)
            ret[i] = gae + values[i];
        }
    }
    (adv, ret)
}

/// Normalises advantages over the whole batch (zero mean, unit std).
pub fn normalize(adv: &mut [f32]) {
    let n = adv.len() as f64;
    let mean = adv.iter().map(|&a| a as f64).sum::<f64>() / n;
    let var = adv.iter().map(|&a| (a as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let std = var.sqrt() + 1e-8;
    adv.iter_mut().for_each(|a| *a = ((*a as f64 - mean) / std) as f32);
}

/// Index sets of the minibatches of one epoch: a permutation cut into `k` parts.
pub fn minibatches(perm: &[usize], k: usize) -> Vec<&[usize]> {
    let size = perm.len() / k;
    (0..k).map(|i| &perm[i * size..if i == k - 1 { perm.len() } else { (i + 1) * size }]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_by_hand() {
        // One env, T = 3, γ = 0.5, λ = 0.5, done after step 1.
        let r = [1.0, 2.0, 3.0];
        let v = [0.5, 1.0, 2.0];
        let d = [0.0, 1.0, 0.0];
        let (a, ret) = compute_gae(Gae { gamma: 0.5, lam: 0.5 }, &r, &v, &d, &[4.0], 3, 1);
        // t=2: δ = 3 + 0.5*4 - 2 = 3; A = 3.
        // t=1: done, δ = 2 - 1 = 1; A = 1.
        // t=0: δ = 1 + 0.5*1 - 0.5 = 1; A = 1 + 0.25*1 = 1.25.
        assert_eq!(a, vec![1.25, 1.0, 3.0]);
        assert_eq!(ret, vec![1.75, 2.0, 5.0]);
    }

    #[test]
    fn timeouts_bootstrap() {
        let mut r = vec![1.0, 1.0];
        bootstrap_timeouts(&mut r, &[10.0, 10.0], &[0.0, 1.0], 0.9);
        assert_eq!(r, vec![1.0, 10.0]);
    }

    #[test]
    fn keep_mask_zeroes_the_step_after_a_done() {
        // T = 3, n = 2; env 1 done at step 0, env 0 done at step 1.
        let dones = [0.0, 1.0, 1.0, 0.0, 0.0, 0.0];
        assert_eq!(episode_keep(&dones, 3, 2), vec![1.0, 1.0, 1.0, 0.0, 0.0, 1.0]);
        let (pool, idx) =
            local_pool(&[0.0, 0.0, 1.0, 1.0, 2.0, 2.0], 2, &[2, 2, 0, 2], [0, 1, 2, 3].into_iter());
        assert_eq!((pool, idx), (vec![2.0, 2.0, 0.0, 0.0], vec![0, 0, 1, 0]));
    }

    #[test]
    fn minibatches_cover_everything_once() {
        let perm: Vec<usize> = (0..10).collect();
        let mb = minibatches(&perm, 3);
        assert_eq!(mb.iter().map(|m| m.len()).sum::<usize>(), 10);
    }
}
