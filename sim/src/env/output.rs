//! What [`VecEnv::step`](super::VecEnv::step) returns and what the env logs between reads,
//! as plain data.
use std::collections::BTreeMap;

/// Why an episode ended.
pub const TERMINATIONS: [&str; 3] = ["bad_orientation", "base_contact", "time_out"];

/// What [`VecEnv::step`] returns (flattened row-major arrays).
#[derive(Debug, Clone, Default)]
pub struct StepOut {
    /// `[N, POLICY_OBS_DIM]`.
    pub obs: Vec<f32>,
    /// `[N, PRIVILEGED_OBS_DIM]`.
    pub privileged: Vec<f32>,
    /// `[N]`.
    pub rewards: Vec<f32>,
    /// `[N]` episode ended (any cause).
    pub dones: Vec<u8>,
    /// `[N]` episode ended by time-out.
    pub timeouts: Vec<u8>,
    /// Sensors on: `[N]` the id of the depth frame each robot's policy sees now (unique per
    /// env, repeated while the frame repeats; the frame itself is [`VecEnv::depth_frame`], so
    /// a consumer copies each frame once into its pool).
    pub depth_ids: Vec<u64>,
    /// Sensors on: `[N]` the id of each robot's cube map ([`VecEnv::cube_frame`]).
    pub cube_ids: Vec<u64>,
    /// Sensors on: `[N, 4 g^2]` the privileged foot depth.
    pub foot: Vec<f32>,
    /// Scan on: `[N, env.scan.len()]` the privileged terrain scan (`crate::scan`).
    pub scan: Vec<f32>,
}

/// Running sums since the last [`VecEnv::take_log`].
#[derive(Debug, Clone, Default)]
pub struct EnvLog {
    /// Per reward term: sum over robot-steps.
    pub reward_terms: BTreeMap<String, f64>,
    /// Per termination cause: count.
    pub terminations: BTreeMap<String, u32>,
    /// Finished episodes.
    pub episodes: u32,
    /// Sum of finished-episode returns.
    pub return_sum: f64,
    /// Sum of finished-episode lengths (policy steps).
    pub length_sum: f64,
    /// Diagnostics summed over robot-steps (e.g. `lin_vel_error`).
    pub sums: BTreeMap<String, f64>,
    /// Robot-steps counted.
    pub steps: u64,
    /// Per terrain type: sum of the robots' levels over robot-steps.
    pub level_sums: BTreeMap<String, f64>,
    /// Per terrain type: robot-steps in `level_sums`.
    pub level_steps: BTreeMap<String, u64>,
    /// Curriculum moves: `promoted`, `demoted`, and per type `<type>.promoted`, ...
    pub curriculum: BTreeMap<String, u32>,
    /// Per terrain type: robot-steps at each level (index = level).
    pub level_counts: BTreeMap<String, Vec<u64>>,
}

/// Adds `v` to `map[key]`, allocating the key only the first time it is seen: the env's
/// per-step sums are keyed by a few fixed names, so after the first step none allocates.
pub(super) fn add<V: std::ops::AddAssign + Default>(
    map: &mut BTreeMap<String, V>,
    key: &str,
    v: V,
) {
    match map.get_mut(key) {
        Some(x) => *x += v,
        None => {
            let mut x = V::default();
            x += v;
            map.insert(key.to_string(), x);
        }
    }
}
