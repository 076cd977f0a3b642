//! Rollout: runs a policy snapshot over the env and cuts T x N trajectory chunks.
//!
//! Actions are sampled from the snapshot's Gaussian (means from the ONNX graph, its
//! log-std output) and their log-probabilities recorded as the behaviour log-probs. The
//! recurrent state at the chunk start goes into the chunk; a done robot's state is zeroed.
use crate::record::EnvRecorder;
use gallop_deploy::policy::{Inputs, Policy, PolicyError};
use gallop_proto::action::gaussian_log_prob;
use gallop_proto::codec::{f32_tensor, i32_tensor, u8_tensor};
use gallop_proto::obs_spec::{FRAME_DIM, NUM_JOINTS, POLICY_OBS_DIM, PRIVILEGED_OBS_DIM};
use gallop_proto::pb::{EpisodeStats, TrajectoryChunk};
use gallop_record::RecordError;
use gallop_sim::env::{EnvLog, StepOut, VecEnv};
use rand::{SeedableRng, rngs::StdRng};
use rand_distr::{Distribution, StandardNormal};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A chunk's pool of unique sensor frames and, per (step, env), the index into it.
#[derive(Default)]
struct FramePool {
    ids: HashMap<u64, i32>,
    frames: Vec<f32>,
    index: Vec<i32>,
}

impl FramePool {
    /// Records the frame (`id`, `data`), copying it only the first time it is seen.
    fn push(&mut self, id: u64, data: &[f32]) {
        let next = self.ids.len() as i32;
        let k = *self.ids.entry(id).or_insert_with(|| {
            self.frames.extend_from_slice(data);
            next
        });
        self.index.push(k);
    }
}

/// The sensor part of a chunk being collected.
#[derive(Default)]
struct SensorPools {
    depth: FramePool,
    cube: FramePool,
    foot: Vec<f32>,
}

impl SensorPools {
    /// Records what every robot's sensors hold now (the frames of the current observation).
    fn record(&mut self, env: &VecEnv, last: &StepOut) {
        for r in 0..env.num_envs() {
            if let (Some((d, depth)), Some((c, cube))) = (env.depth_frame(r), env.cube_frame(r)) {
                self.depth.push(d, depth);
                self.cube.push(c, cube);
            }
        }
        self.foot.extend_from_slice(&last.foot);
    }

    /// The five chunk tensors for `steps` steps (plus the bootstrap row) of `n` robots.
    fn into_chunk(self, chunk: &mut TrajectoryChunk, env: &VecEnv, steps: usize) {
        let n = env.num_envs();
        let s = &env.cfg.sensors;
        let [h, w] = s.depth.resolution;
        let c = s.cube.resolution;
        chunk.depth_frames = Some(f32_tensor(&self.depth.frames, &[self.depth.ids.len(), h, w]));
        chunk.depth_index = Some(i32_tensor(&self.depth.index, &[steps + 1, n]));
        chunk.cube_frames = Some(f32_tensor(&self.cube.frames, &[self.cube.ids.len(), 5, c, c]));
        chunk.cube_index = Some(i32_tensor(&self.cube.index, &[steps + 1, n]));
        chunk.foot_depth = Some(f32_tensor(&self.foot, &[steps + 1, n, s.foot.len()]));
    }
}

/// Rolls one env forward chunk by chunk.
pub struct Rollout {
    /// The environment.
    pub env: VecEnv,
    last: StepOut,
    state: Vec<f32>,
    rng: StdRng,
    actor_id: String,
    seq: u64,
    /// Act with the means instead of sampling (evaluation, `gallop eval`); the log-probs
    /// are still those of the Gaussian. Default false.
    pub deterministic: bool,
    /// Seconds spent in the policy (inference) since the rollout started.
    pub policy_s: f64,
    /// The last step's `[N, z_c]` surroundings latent of policies that output one (the
    /// Table I harness's collapse metric); empty otherwise.
    pub z_c: Vec<f32>,
    /// An MCAP recording of one robot, fed after every step (None: not recording).
    pub record: Option<EnvRecorder>,
    /// What recordings ended: each finished file, or why one stopped (the recorder is
    /// dropped then). The caller drains it.
    pub recorded: Vec<Result<PathBuf, RecordError>>,
    /// While set, the rollout waits before its next step (single-node mode: the learner in
    /// the same process sets it for its update, so the two take turns on the cores).
    pub pause: Option<Arc<AtomicBool>>,
    /// Seconds spent waiting on `pause` since the rollout started.
    pub paused_s: f64,
}

impl Rollout {
    /// Starts a rollout over `env`; `actor_id` is new per process start.
    pub fn new(env: VecEnv, actor_id: String, seed: u64) -> Self {
        let last = env.observe();
        Self {
            env,
            last,
            state: Vec::new(),
            rng: StdRng::seed_from_u64(seed),
            actor_id,
            seq: 0,
            deterministic: false,
            policy_s: 0.0,
            z_c: Vec::new(),
            record: None,
            recorded: Vec::new(),
            pause: None,
            paused_s: 0.0,
        }
    }

    /// The id chunks carry.
    pub fn actor_id(&self) -> &str {
        &self.actor_id
    }

    /// Puts the robots on the levels a snapshot's curriculum names
    /// ([`VecEnv::start_levels`]) and reads their new observations.
    pub fn start_levels(
        &mut self,
        curriculum: &std::collections::HashMap<String, gallop_proto::pb::LevelCounts>,
    ) {
        self.env.start_levels(&gallop_proto::curriculum::from_wire(curriculum));
        self.state.fill(0.0);
        self.last = self.env.observe();
    }

    /// Collects `steps` policy steps with `policy` (version `version`) into one chunk.
    pub fn collect(
        &mut self,
        policy: &Policy,
        version: u64,
        steps: usize,
    ) -> Result<TrajectoryChunk, PolicyError> {
        let n = self.env.num_envs();
        let sd = policy.state_dim();
        if self.state.len() != n * sd {
            self.state = vec![0.0; n * sd];
        }
        let start_state = self.state.clone();
        let (t_start, times_start, policy_start, paused_start) =
            (std::time::Instant::now(), self.env.times, self.policy_s, self.paused_s);
        let cpu_start = thread_cpu_seconds();
        let mut obs = Vec::with_capacity(steps * n * POLICY_OBS_DIM);
        let mut privileged = Vec::with_capacity(steps * n * PRIVILEGED_OBS_DIM);
        let mut actions = Vec::with_capacity(steps * n * NUM_JOINTS);
        let (mut logp, mut rewards, mut dones, mut timeouts) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut pools = self.env.cfg.sensors.enabled.then(SensorPools::default);
        let scan_dim = self.env.cfg.scan.len();
        let mut scans = Vec::with_capacity((steps + 1) * n * scan_dim);
        if policy.scan_len() > 0 && policy.scan_len() != scan_dim {
            return Err(PolicyError::Onnx(format!(
                "this policy reads a {}-value terrain scan, the env makes {scan_dim} (env.scan)",
                policy.scan_len()
            )));
        }
        let mut depth = Vec::new();
        let mut short_obs = Vec::new();
        for _ in 0..steps {
            if let Some(flag) = &self.pause {
                self.paused_s += wait_while(flag);
            }
            if let Some(p) = pools.as_mut() {
                p.record(&self.env, &self.last);
            }
            scans.extend_from_slice(&self.last.scan);
            if policy.depth_len() > 0 {
                depth.clear();
                for r in 0..n {
                    let (_, img) = self.env.depth_frame(r).ok_or_else(|| {
                        PolicyError::Onnx(
                            "this policy needs the depth camera: enable env.sensors".into(),
                        )
                    })?;
                    depth.extend_from_slice(img);
                }
            }
            let t_policy = std::time::Instant::now();
            let input = newest_frames(&self.last.obs, n, policy.obs_dim(), &mut short_obs)?;
            let out = policy.run_inputs(&Inputs {
                obs: input,
                depth: &depth,
                scan: &self.last.scan,
                state: &self.state,
            })?;
            self.policy_s += t_policy.elapsed().as_secs_f64();
            let mut a = vec![0.0f32; n * NUM_JOINTS];
            for r in 0..n {
                let m = &out.actions[r * NUM_JOINTS..(r + 1) * NUM_JOINTS];
                for j in 0..NUM_JOINTS {
                    let eps: f32 =
                        if self.deterministic { 0.0 } else { StandardNormal.sample(&mut self.rng) };
                    a[r * NUM_JOINTS + j] = m[j] + out.log_std[j].exp() * eps;
                }
                logp.push(gaussian_log_prob(
                    &a[r * NUM_JOINTS..(r + 1) * NUM_JOINTS],
                    m,
                    &out.log_std,
                ));
            }
            obs.extend_from_slice(&self.last.obs);
            privileged.extend_from_slice(&self.last.privileged);
            actions.extend_from_slice(&a);
            let next = self.env.step(&a);
            if let Some(rec) = self.record.as_mut() {
                match rec.after_step(&self.env, &next) {
                    Ok(None) => {}
                    Ok(Some(path)) => {
                        self.recorded.push(Ok(path));
                        self.record = None;
                    }
                    Err(e) => {
                        self.recorded.push(Err(e));
                        self.record = None;
                    }
                }
            }
            self.state = out.state;
            self.z_c = out.z_c;
            for r in 0..n {
                if next.dones[r] == 1 {
                    self.state[r * sd..(r + 1) * sd].fill(0.0);
                }
            }
            rewards.extend_from_slice(&next.rewards);
            dones.extend_from_slice(&next.dones);
            timeouts.extend_from_slice(&next.timeouts);
            self.last = next;
        }
        if let Some(p) = pools.as_mut() {
            p.record(&self.env, &self.last);
        }
        scans.extend_from_slice(&self.last.scan);
        let mut log = self.env.take_log();
        // Where this chunk's time went, summed like the other diagnostics (the learner logs
        // them per robot-step: microseconds per sample).
        let times = self.env.times;
        for (part, s) in [
            ("physics", times.physics_s - times_start.physics_s),
            ("sensing", times.sensing_s - times_start.sensing_s),
            ("inference", self.policy_s - policy_start),
            ("paused", self.paused_s - paused_start),
            ("rollout", t_start.elapsed().as_secs_f64()),
            // The CPU the rollout thread got over that wall time: on a shared machine the
            // gap to `rollout` is the time the scheduler gave to others (the learner).
            ("rollout_cpu", thread_cpu_seconds() - cpu_start),
        ] {
            log.sums.insert(format!("time_us.{part}"), s * 1e6);
        }
        let mut chunk = TrajectoryChunk {
            actor_id: self.actor_id.clone(),
            chunk_seq: self.seq,
            policy_version: version,
            num_steps: steps as u32,
            num_envs: n as u32,
            observations: Some(f32_tensor(&obs, &[steps, n, POLICY_OBS_DIM])),
            privileged_observations: Some(f32_tensor(&privileged, &[steps, n, PRIVILEGED_OBS_DIM])),
            actions: Some(f32_tensor(&actions, &[steps, n, NUM_JOINTS])),
            log_probs: Some(f32_tensor(&logp, &[steps, n])),
            rewards: Some(f32_tensor(&rewards, &[steps, n])),
            dones: Some(u8_tensor(&dones, &[steps, n])),
            timeouts: Some(u8_tensor(&timeouts, &[steps, n])),
            recurrent_state: Some(f32_tensor(&start_state, &[n, sd])),
            last_observations: Some(f32_tensor(&self.last.obs, &[n, POLICY_OBS_DIM])),
            last_privileged_observations: Some(f32_tensor(
                &self.last.privileged,
                &[n, PRIVILEGED_OBS_DIM],
            )),
            episodes: Some(episode_stats(log)),
            ..Default::default()
        };
        if let Some(p) = pools {
            p.into_chunk(&mut chunk, &self.env, steps);
        }
        if scan_dim > 0 {
            chunk.terrain_scan = Some(f32_tensor(&scans, &[steps + 1, n, scan_dim]));
        }
        self.seq += 1;
        Ok(chunk)
    }
}

/// The policy input of `n` robots for a policy that takes `dim` values each: the env's whole
/// history (`obs`, oldest frame first) when that is what it takes, else the newest
/// `dim / FRAME_DIM` frames of it (a policy trained elsewhere with a shorter history, e.g.
/// one frame), gathered into `buf`.
fn newest_frames<'a>(
    obs: &'a [f32],
    n: usize,
    dim: usize,
    buf: &'a mut Vec<f32>,
) -> Result<&'a [f32], PolicyError> {
    if dim == POLICY_OBS_DIM {
        return Ok(obs);
    }
    if dim == 0 || !dim.is_multiple_of(FRAME_DIM) || dim > POLICY_OBS_DIM {
        return Err(PolicyError::Onnx(format!(
            "the policy takes {dim} observation values per robot: not a whole number of {FRAME_DIM}-value frames, at most {POLICY_OBS_DIM}"
        )));
    }
    buf.clear();
    gallop_proto::obs_spec::extend_newest_frames(
        buf,
        &obs[..(n * POLICY_OBS_DIM).min(obs.len())],
        dim,
    );
    Ok(buf)
}

/// Sleeps while `flag` is set, in 1 ms naps (a pause lasts an update: tenths of a second);
/// the seconds waited.
fn wait_while(flag: &AtomicBool) -> f64 {
    if !flag.load(Ordering::Acquire) {
        return 0.0;
    }
    let t = std::time::Instant::now();
    while flag.load(Ordering::Acquire) {
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    t.elapsed().as_secs_f64()
}

/// CPU seconds the calling thread has run (0 where the platform has no per-thread clock).
pub fn thread_cpu_seconds() -> f64 {
    #[cfg(target_os = "linux")]
    {
        let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: writes only the timespec passed in.
        if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0 {
            return t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9;
        }
    }
    0.0
}

fn episode_stats(log: EnvLog) -> EpisodeStats {
    EpisodeStats {
        count: log.episodes,
        return_sum: log.return_sum,
        length_sum: log.length_sum,
        reward_terms: log.reward_terms.into_iter().collect(),
        terminations: log.terminations.into_iter().collect(),
        sums: log.sums.into_iter().collect(),
        steps: log.steps,
        level_sums: log.level_sums.into_iter().collect(),
        level_steps: log.level_steps.into_iter().collect(),
        level_counts: gallop_proto::curriculum::to_wire(&log.level_counts),
        curriculum: log.curriculum.into_iter().collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_shorter_history_gets_the_newest_frames() {
        let n = 2;
        let obs: Vec<f32> = (0..n * POLICY_OBS_DIM).map(|i| i as f32).collect();
        let mut buf = Vec::new();
        assert_eq!(newest_frames(&obs, n, POLICY_OBS_DIM, &mut buf).unwrap(), &obs[..]);
        let one = newest_frames(&obs, n, FRAME_DIM, &mut buf).unwrap().to_vec();
        assert_eq!(one.len(), n * FRAME_DIM);
        assert_eq!(&one[..FRAME_DIM], &obs[POLICY_OBS_DIM - FRAME_DIM..POLICY_OBS_DIM]);
        assert_eq!(&one[FRAME_DIM..], &obs[2 * POLICY_OBS_DIM - FRAME_DIM..]);
        let e = newest_frames(&obs, n, 44, &mut buf).unwrap_err().to_string();
        assert!(e.contains("44") && e.contains("frames"), "{e}");
    }
}
