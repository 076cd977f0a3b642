//! PIE's reward terms (MOVE reuses them), one function per term.
//!
//! Each term is computed unweighted here; [`RewardWeights`] holds the weights (PIE Table I
//! as transcribed in `shared/reference/rl/FACTS.md` §1b, plus legged_gym's feet air time,
//! off by default as PIE has none) and the env multiplies by weight
//! and dt, logs every term, then sums (clipped at 0 when `only_positive`, legged_gym's rule).
use serde::{Deserialize, Serialize};

/// What the terms read at one policy step of one robot (body-frame quantities).
#[derive(Debug, Clone, Copy)]
pub struct RewardInputs<'a> {
    /// Command (v_x, v_y, yaw rate).
    pub command: [f32; 3],
    /// Base linear velocity in the body frame.
    pub lin_vel_b: [f32; 3],
    /// Base angular velocity in the body frame.
    pub ang_vel_b: [f32; 3],
    /// Gravity in the body frame.
    pub gravity_b: [f32; 3],
    /// Joint accelerations over the last policy step.
    pub joint_acc: &'a [f32; 12],
    /// Joint velocities.
    pub joint_vel: &'a [f32; 12],
    /// Joint torques.
    pub torques: &'a [f32; 12],
    /// Actions a_t, a_{t-1}, a_{t-2}.
    pub actions: [&'a [f32; 12]; 3],
    /// Number of non-foot bodies touching the ground.
    pub collisions: u32,
    /// Σ over the feet that touched down this step of (air time - threshold) (legged_gym's
    /// `feet_air_time` before the command gate; the env tracks the air times).
    pub feet_air_time: f32,
    /// [`FeetClock::trot`] of this step: how much the feet move as a trot (1: diagonal pairs
    /// lift and land together, alternating; near 0 standing or out of phase).
    pub feet_gait: f32,
    /// Height of the base above the ground under its feet (terrain; [`height_over_ground`]),
    /// else above the ground at its episode's start point.
    pub base_height: f32,
    /// Σ over the feet of (h - target)^2 x tanh(2 |v_xy|): h the foot's height over the
    /// surface under it, v its horizontal speed (0 when the term is off: the env skips it).
    pub feet_clearance: f32,
    /// Feet pushing into a wall: those with a contact (one terrain collider's force) more
    /// than [`STUMBLE_RATIO`] times as horizontal as vertical, a toe caught on a riser
    /// ([`stumbles`]).
    pub feet_stumble: f32,
}

/// How far below a foot the surface under it still counts as that foot's ground (m).
/// Deeper, the foot is over a gap (whose floor is the pit's, `terrain.pit_depth` down) or off
/// a ledge, and the terms measured from the ground under the feet leave it out: feet clearance
/// does not ask a foot over a gap to come down to the pit, and base height is measured from
/// the feet that have ground in reach (with none, the base is not charged).
pub const GROUND_REACH: f32 = 0.5;

/// A contact is a stumble when its force's horizontal part exceeds this many times its
/// vertical part (legged_gym's `_reward_stumble` ratio).
pub const STUMBLE_RATIO: f32 = 5.0;

/// `[env.rewards]`: the weight of each term (0 disables it).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RewardWeights {
    /// exp(-4 |cmd_xy - v_xy|^2). Default 1.5.
    pub tracking_lin_vel: f32,
    /// exp(-4 (cmd_yaw - ω_z)^2). Default 0.5.
    pub tracking_ang_vel: f32,
    /// v_z^2. Default -1.
    pub lin_vel_z: f32,
    /// |ω_xy|^2. Default -0.05.
    pub ang_vel_xy: f32,
    /// |g_xy|^2. Default -1.
    pub orientation: f32,
    /// |q̈|^2. Default -2.5e-7.
    pub joint_acc: f32,
    /// Σ |τ| |q̇|. Default -2e-5.
    pub joint_power: f32,
    /// Count of non-foot contacts. Default -10.
    pub collision: f32,
    /// |a_t - a_{t-1}|^2. Default -0.01.
    pub action_rate: f32,
    /// |a_t - 2 a_{t-1} + a_{t-2}|^2. Default -0.01.
    pub smoothness: f32,
    /// Σ_touchdowns (t_air - `feet_air_time_threshold`) while the horizontal command is above
    /// 0.1 m/s (legged_gym's `feet_air_time`: steps longer than the threshold pay, shuffling
    /// costs). Not a PIE term. Default 0.
    pub feet_air_time: f32,
    /// The swing time `feet_air_time` pays from, in seconds. legged_gym's 0.5 s suits
    /// ANYmal; the Lite3's trot (DEEP Robotics' gait reward cycles in 0.425 s) swings each
    /// foot for about 0.2 s. Default 0.5.
    pub feet_air_time_threshold: f32,
    /// (h - `base_height_target`)^2 for the base's height h (legged_gym's `base_height`; the
    /// Lite3's legged_gym config weighs it -1 at 0.32 m). At kp 30 a policy drifts into a
    /// crouch that is hard to walk out of. Not a PIE term. Default 0.
    pub base_height: f32,
    /// The height `base_height` asks for, in metres. Default 0.32.
    pub base_height_target: f32,
    /// [`FeetClock::trot`] while the horizontal command is above 0.1 m/s: the diagonal pairs
    /// (FL + HR, FR + HL) in phase and the two pairs in antiphase. The Lite3's official
    /// IsaacLab trainer weighs its `feet_gait` 0.5 (against 4.0 for tracking) on the same
    /// pairs. Not a PIE term. Default 0.
    pub feet_gait: f32,
    /// The gait term's tolerance: each factor is exp(-Σ err^2 / this), err in seconds.
    /// Default 0.1.
    pub feet_gait_std: f32,
    /// A timing error counts up to this many seconds. Default 0.2.
    pub feet_gait_max_err: f32,
    /// Σ_feet (h - `feet_clearance_target`)^2 tanh(2 |v_xy|), h the foot's height over the
    /// terrain under it and v its horizontal speed: a moving foot is asked to swing that
    /// high (Isaac Lab's foot-clearance term, as a penalty; the cure for feet that clip a
    /// 0.05 m riser). Not a PIE term. Default 0.
    pub feet_clearance: f32,
    /// The swing height `feet_clearance` asks for (m). Default 0.08.
    pub feet_clearance_target: f32,
    /// Count of feet pushing into a vertical face ([`RewardInputs::feet_stumble`];
    /// legged_gym's `stumble`, Extreme Parkour weighs it -1): the robot that shuffles a
    /// foot against a riser instead of lifting it over pays. Not a PIE term. Default 0.
    pub feet_stumble: f32,
}

impl Default for RewardWeights {
    fn default() -> Self {
        Self {
            tracking_lin_vel: 1.5,
            tracking_ang_vel: 0.5,
            lin_vel_z: -1.0,
            ang_vel_xy: -0.05,
            orientation: -1.0,
            joint_acc: -2.5e-7,
            joint_power: -2e-5,
            collision: -10.0,
            action_rate: -0.01,
            smoothness: -0.01,
            feet_air_time: 0.0,
            feet_air_time_threshold: 0.5,
            base_height: 0.0,
            base_height_target: 0.32,
            feet_gait: 0.0,
            feet_gait_std: 0.1,
            feet_gait_max_err: 0.2,
            feet_clearance: 0.0,
            feet_clearance_target: 0.08,
            feet_stumble: 0.0,
        }
    }
}

/// `[env.skills.jump_rewards]`: weights that replace `[env.rewards]`'s on the jump tiles
/// (platform, gap, mixed), for the terms a jump breaks: its four-foot take-off is no trot,
/// its climb moves the base up and pitches it. A term not given keeps `[env.rewards]`'s
/// weight. Default: none replaced.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct JumpRewards {
    /// Replaces `lin_vel_z`.
    pub lin_vel_z: Option<f32>,
    /// Replaces `ang_vel_xy`.
    pub ang_vel_xy: Option<f32>,
    /// Replaces `orientation`.
    pub orientation: Option<f32>,
    /// Replaces `feet_gait`.
    pub feet_gait: Option<f32>,
    /// Replaces `feet_air_time`.
    pub feet_air_time: Option<f32>,
    /// Replaces `base_height`.
    pub base_height: Option<f32>,
    /// Replaces `feet_clearance`.
    pub feet_clearance: Option<f32>,
    /// Replaces `feet_stumble`.
    pub feet_stumble: Option<f32>,
}

impl JumpRewards {
    /// `base` with the given weights replaced.
    pub fn apply(&self, base: &RewardWeights) -> RewardWeights {
        let mut w = base.clone();
        let pick = |o: Option<f32>, v: &mut f32| {
            if let Some(x) = o {
                *v = x;
            }
        };
        pick(self.lin_vel_z, &mut w.lin_vel_z);
        pick(self.ang_vel_xy, &mut w.ang_vel_xy);
        pick(self.orientation, &mut w.orientation);
        pick(self.feet_gait, &mut w.feet_gait);
        pick(self.feet_air_time, &mut w.feet_air_time);
        pick(self.base_height, &mut w.base_height);
        pick(self.feet_clearance, &mut w.feet_clearance);
        pick(self.feet_stumble, &mut w.feet_stumble);
        w
    }
}

/// Term names, in the order [`terms`] returns them.
pub const TERM_NAMES: [&str; 15] = [
    "tracking_lin_vel",
    "tracking_ang_vel",
    "lin_vel_z",
    "ang_vel_xy",
    "orientation",
    "joint_acc",
    "joint_power",
    "collision",
    "action_rate",
    "smoothness",
    "feet_air_time",
    "base_height",
    "feet_gait",
    "feet_clearance",
    "feet_stumble",
];

/// The tracking error's sharpness: exp(-err^2 / σ) with σ = 0.25.
pub const TRACKING_SIGMA: f32 = 0.25;

fn sq(x: f32) -> f32 {
    x * x
}

/// Linear velocity tracking in the horizontal plane.
pub fn tracking_lin_vel(i: &RewardInputs) -> f32 {
    (-(sq(i.command[0] - i.lin_vel_b[0]) + sq(i.command[1] - i.lin_vel_b[1])) / TRACKING_SIGMA)
        .exp()
}
/// Yaw rate tracking.
pub fn tracking_ang_vel(i: &RewardInputs) -> f32 {
    (-sq(i.command[2] - i.ang_vel_b[2]) / TRACKING_SIGMA).exp()
}
/// Vertical base velocity.
pub fn lin_vel_z(i: &RewardInputs) -> f32 {
    sq(i.lin_vel_b[2])
}
/// Roll and pitch rates.
pub fn ang_vel_xy(i: &RewardInputs) -> f32 {
    sq(i.ang_vel_b[0]) + sq(i.ang_vel_b[1])
}
/// Non-flat base orientation.
pub fn orientation(i: &RewardInputs) -> f32 {
    sq(i.gravity_b[0]) + sq(i.gravity_b[1])
}
/// Joint accelerations.
pub fn joint_acc(i: &RewardInputs) -> f32 {
    i.joint_acc.iter().map(|a| a * a).sum()
}
/// Mechanical power.
pub fn joint_power(i: &RewardInputs) -> f32 {
    i.torques.iter().zip(i.joint_vel).map(|(t, v)| (t * v).abs()).sum()
}
/// Non-foot contacts.
pub fn collision(i: &RewardInputs) -> f32 {
    i.collisions as f32
}
/// First difference of the actions.
pub fn action_rate(i: &RewardInputs) -> f32 {
    i.actions[0].iter().zip(i.actions[1]).map(|(a, b)| sq(a - b)).sum()
}
/// Second difference of the actions.
pub fn smoothness(i: &RewardInputs) -> f32 {
    (0..12).map(|k| sq(i.actions[0][k] - 2.0 * i.actions[1][k] + i.actions[2][k])).sum()
}

/// Each foot's time in the air and on the ground, advanced once per policy step.
/// legged_gym's rule: a foot touches when in contact now or at the last step (contacts flicker
/// on hard ground).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeetClock {
    /// Seconds since the foot last touched (0 while it touches).
    pub air: [f32; 4],
    /// Seconds since the foot touched down (0 while it is in the air).
    pub stance: [f32; 4],
    last_contact: [bool; 4],
}

/// The trot's diagonal pairs (FL + HR, FR + HL) in the Lite3's leg order FL, FR, HL, HR.
pub const TROT_PAIRS: [[usize; 2]; 2] = [[0, 3], [1, 2]];

impl FeetClock {
    /// All four feet on the ground (a reset: a second of stance, so a robot that stands on
    /// after it does not score as a trot's touchdown).
    pub fn standing() -> Self {
        Self { air: [0.0; 4], stance: [1.0; 4], last_contact: [true; 4] }
    }

    /// Advances by one policy step of `dt` given this step's foot contacts; returns Σ over
    /// touchdowns of (air time - `threshold`), the input of [`feet_air_time`].
    pub fn step(&mut self, contact: [bool; 4], dt: f32, threshold: f32) -> f32 {
        let mut sum = 0.0;
        for k in 0..4 {
            let touch = contact[k] || self.last_contact[k];
            if touch && self.air[k] > 0.0 {
                sum += self.air[k] + dt - threshold;
            }
            self.air[k] = if touch { 0.0 } else { self.air[k] + dt };
            self.stance[k] = if touch { self.stance[k] + dt } else { 0.0 };
            self.last_contact[k] = contact[k];
        }
        sum
    }

    /// How much the feet move as a trot, in (0, 1]: the product of exp(-e / `std`) over
    /// the two diagonal pairs in sync (e: the squared differences of their air times and of
    /// their stance times) and the four cross-pair couples out of phase (e: the squared
    /// differences between one foot's air time and the other's stance time), each squared
    /// error capped at `max_err`^2. A robot standing still scores exp(-8 max_err^2 / std).
    pub fn trot(&self, std: f32, max_err: f32) -> f32 {
        let cap = max_err * max_err;
        let e = |x: f32, y: f32| sq(x - y).min(cap);
        let (a, s) = (&self.air, &self.stance);
        let sync = |[i, j]: [usize; 2]| e(a[i], a[j]) + e(s[i], s[j]);
        let anti = |i: usize, j: usize| e(a[i], s[j]) + e(s[i], a[j]);
        let [p, q] = TROT_PAIRS;
        let err = sync(p)
            + sync(q)
            + anti(p[0], q[0])
            + anti(p[0], q[1])
            + anti(p[1], q[0])
            + anti(p[1], q[1]);
        (-err / std).exp()
    }
}

/// Touchdowns after more than `feet_air_time_threshold` in the air, gated on a moving command.
pub fn feet_air_time(i: &RewardInputs) -> f32 {
    if moving(i) { i.feet_air_time } else { 0.0 }
}

/// The horizontal command asks for more than 0.1 m/s (the gate of the gait terms).
fn moving(i: &RewardInputs) -> bool {
    i.command[0].hypot(i.command[1]) > 0.1
}

/// The trot score, gated on a moving command like [`feet_air_time`].
pub fn feet_gait(i: &RewardInputs) -> f32 {
    if moving(i) { i.feet_gait } else { 0.0 }
}

/// [`RewardInputs::feet_clearance`] from each foot's height over the surface under it and
/// its horizontal velocity; a foot higher than [`GROUND_REACH`] over it is not counted.
pub fn feet_clearance(heights: [f32; 4], vel_xy: [[f32; 2]; 4], target: f32) -> f32 {
    (0..4)
        .filter(|&k| heights[k] <= GROUND_REACH)
        .map(|k| sq(heights[k] - target) * (2.0 * vel_xy[k][0].hypot(vel_xy[k][1])).tanh())
        .sum()
}

/// The base's height `base_z` over the mean ground of the feet at heights `feet_z` whose
/// ground (`ground`, the surface under each) is within [`GROUND_REACH`]; `None` when no foot
/// has ground in reach (all over a gap).
pub fn height_over_ground(base_z: f32, feet_z: [f32; 4], ground: [f32; 4]) -> Option<f32> {
    let (sum, n) = (0..4)
        .filter(|&k| feet_z[k] - ground[k] <= GROUND_REACH)
        .fold((0.0, 0), |(s, n), k| (s + ground[k], n + 1));
    (n > 0).then(|| base_z - sum / n as f32)
}

/// Whether a foot's contact force `f` (N, world frame) pushes into a wall rather than onto a
/// floor: more than [`STUMBLE_RATIO`] times as horizontal as vertical, and above 1 N. Per
/// terrain collider, not summed over the foot (legged_gym sums): a foot loaded on the floor
/// while its toe presses into the riser in front of it stumbles too.
pub fn stumbles(f: [f32; 3]) -> bool {
    let side = f[0].hypot(f[1]);
    side > 1.0 && side > STUMBLE_RATIO * f[2].abs()
}

/// Squared distance of the base from its target height.
pub fn base_height(i: &RewardInputs, target: f32) -> f32 {
    sq(i.base_height - target)
}

/// Every term, already multiplied by its weight and `dt`, in [`TERM_NAMES`] order.
pub fn terms(i: &RewardInputs, w: &RewardWeights, dt: f32) -> [f32; TERM_NAMES.len()] {
    [
        w.tracking_lin_vel * tracking_lin_vel(i),
        w.tracking_ang_vel * tracking_ang_vel(i),
        w.lin_vel_z * lin_vel_z(i),
        w.ang_vel_xy * ang_vel_xy(i),
        w.orientation * orientation(i),
        w.joint_acc * joint_acc(i),
        w.joint_power * joint_power(i),
        w.collision * collision(i),
        w.action_rate * action_rate(i),
        w.smoothness * smoothness(i),
        w.feet_air_time * feet_air_time(i),
        w.base_height * base_height(i, w.base_height_target),
        w.feet_gait * feet_gait(i),
        w.feet_clearance * i.feet_clearance,
        w.feet_stumble * i.feet_stumble,
    ]
    .map(|t| t * dt)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_moving_foot_is_asked_to_swing_at_the_target_height() {
        let still = [[0.0; 2]; 4];
        let fast = [[1.0, 0.0]; 4];
        // Standing still costs nothing, wherever the feet are.
        assert_eq!(feet_clearance([0.0; 4], still, 0.08), 0.0);
        // Moving feet at the target height cost nothing; shuffling on the ground does.
        assert!(feet_clearance([0.08; 4], fast, 0.08).abs() < 1e-9);
        let shuffle = feet_clearance([0.0; 4], fast, 0.08);
        assert!((shuffle - 4.0 * 0.0064 * 2.0f32.tanh()).abs() < 1e-6, "{shuffle}");
        // A foot over a riser's edge is low over that surface: it costs like a shuffle.
        assert!(feet_clearance([0.01, 0.08, 0.08, 0.08], fast, 0.08) > 0.0);
        // A foot over a gap is far above the pit's floor: it is left out, not sent down.
        assert!(feet_clearance([1.2, 0.08, 0.08, 0.08], fast, 0.08).abs() < 1e-9);
    }

    #[test]
    fn base_height_counts_only_the_feet_with_ground_in_reach() {
        let on_floor = height_over_ground(0.32, [0.02; 4], [0.0; 4]);
        assert!((on_floor.unwrap() - 0.32).abs() < 1e-6);
        // Front feet on a 0.3 m platform, hind feet on the floor: measured from their mean.
        let climbing = height_over_ground(0.45, [0.32, 0.32, 0.02, 0.02], [0.3, 0.3, 0.0, 0.0]);
        assert!((climbing.unwrap() - 0.30).abs() < 1e-6);
        // Front feet over a gap (the pit's floor 1.2 m down): the hind feet's ground counts.
        let front_over = height_over_ground(0.32, [0.05, 0.05, 0.02, 0.02], [-1.2, -1.2, 0.0, 0.0]);
        assert!((front_over.unwrap() - 0.32).abs() < 1e-6);
        // In the air over the gap: no ground in reach, no height to charge.
        assert_eq!(height_over_ground(0.4, [0.1; 4], [-1.2; 4]), None);
    }

    #[test]
    fn a_foot_pushing_into_a_wall_stumbles_and_one_standing_does_not() {
        assert!(!stumbles([0.0, 0.0, 40.0]), "standing");
        assert!(!stumbles([3.0, 2.0, 40.0]), "leaning");
        assert!(!stumbles([0.5, 0.0, 0.0]), "grazing");
        assert!(stumbles([25.0, 0.0, 2.0]) && stumbles([-3.0, 25.0, -1.0]), "into a riser");
    }

    #[test]
    fn jump_rewards_replace_only_the_weights_they_give() {
        let base = RewardWeights { feet_gait: 0.5, orientation: -1.0, ..Default::default() };
        let jump = JumpRewards { feet_gait: Some(0.0), ..Default::default() };
        let w = jump.apply(&base);
        assert_eq!(w.feet_gait, 0.0);
        assert_eq!(RewardWeights { feet_gait: 0.5, ..w }, base);
        assert_eq!(JumpRewards::default().apply(&base), base);
    }

    /// A robot standing level at the target height, every joint still, no command.
    fn at_rest(z: &[f32; 12]) -> RewardInputs<'_> {
        RewardInputs {
            command: [0.0; 3],
            lin_vel_b: [0.0; 3],
            ang_vel_b: [0.0; 3],
            gravity_b: [0.0, 0.0, -1.0],
            joint_acc: z,
            joint_vel: z,
            torques: z,
            actions: [z, z, z],
            collisions: 0,
            feet_air_time: 0.0,
            feet_gait: 0.0,
            base_height: 0.32,
            feet_clearance: 0.0,
            feet_stumble: 0.0,
        }
    }

    #[test]
    fn perfect_tracking_earns_the_maximum() {
        let z = [0.0; 12];
        let i = RewardInputs {
            command: [1.0, 0.0, 0.5],
            lin_vel_b: [1.0, 0.0, 0.0],
            ang_vel_b: [0.0, 0.0, 0.5],
            base_height: 0.2,
            ..at_rest(&z)
        };
        let t = terms(&i, &RewardWeights::default(), 0.02);
        assert!((t[0] - 1.5 * 0.02).abs() < 1e-6);
        assert!((t[1] - 0.5 * 0.02).abs() < 1e-6);
        assert!(t[2..].iter().all(|&x| x == 0.0));
        let slow = RewardInputs { lin_vel_b: [0.5, 0.0, 0.0], ..i };
        // Feet air time is gated on a moving command.
        assert_eq!(feet_air_time(&RewardInputs { feet_air_time: 0.3, ..i }), 0.3);
        assert_eq!(
            feet_air_time(&RewardInputs { feet_air_time: 0.3, command: [0.05, 0.0, 0.5], ..i }),
            0.0
        );
        assert!((tracking_lin_vel(&slow) - (-1.0f32).exp()).abs() < 1e-6);
        // A crouch 0.12 m under the target costs weight x 0.0144 x dt; at the target, nothing.
        let w = RewardWeights { base_height: -5.0, ..Default::default() };
        assert!((terms(&i, &w, 0.02)[11] - -5.0 * 0.0144 * 0.02).abs() < 1e-7);
        assert_eq!(terms(&RewardInputs { base_height: 0.32, ..i }, &w, 0.02)[11], 0.0);
    }

    #[test]
    fn air_time_pays_at_touchdown() {
        let mut c = FeetClock::standing();
        // Foot 0 lifts: one step still counts as contact (the filter), then 35 steps in the air.
        assert_eq!(c.step([false, true, true, true], 0.02, 0.5), 0.0);
        assert_eq!(c.air[0], 0.0);
        for _ in 0..35 {
            assert_eq!(c.step([false, true, true, true], 0.02, 0.5), 0.0);
        }
        assert!((c.air[0] - 0.7).abs() < 1e-5);
        assert_eq!(c.stance[0], 0.0);
        // Touchdown: 0.7 + 0.02 - 0.5 paid once, then the clock is back at zero.
        let r = c.step([true; 4], 0.02, 0.5);
        assert!((r - 0.22).abs() < 1e-5, "{r}");
        assert_eq!(c.air, [0.0; 4]);
        assert_eq!(c.step([true; 4], 0.02, 0.5), 0.0);
        assert!((c.stance[0] - 0.04).abs() < 1e-6);
        // A 0.2 s swing costs at legged_gym's threshold and pays at 0.15 s.
        let swing = |threshold| {
            let mut c = FeetClock::standing();
            (0..11).for_each(|_| _ = c.step([false, true, true, true], 0.02, threshold));
            c.step([true; 4], 0.02, threshold)
        };
        assert!(
            (swing(0.5) - -0.28).abs() < 1e-5 && (swing(0.15) - 0.07).abs() < 1e-5,
            "{} {}",
            swing(0.5),
            swing(0.15)
        );
    }

    /// Runs a gait of 0.2 s half-cycles for 2 s: `pattern(half)` gives the contacts.
    fn gait_score(pattern: impl Fn(usize) -> [bool; 4]) -> f32 {
        let mut c = FeetClock::standing();
        let mut scores = Vec::new();
        for step in 0..100 {
            c.step(pattern(step / 10), 0.02, 0.25);
            scores.push(c.trot(0.1, 0.2));
        }
        scores[50..].iter().sum::<f32>() / 50.0
    }

    #[test]
    fn a_trot_scores_high_and_standing_pacing_or_bounding_low() {
        let trot = gait_score(|h| {
            if h % 2 == 0 { [false, true, true, false] } else { [true, false, false, true] }
        });
        let pace = gait_score(|h| {
            if h % 2 == 0 { [false, true, false, true] } else { [true, false, true, false] }
        });
        let bound = gait_score(|h| {
            if h % 2 == 0 { [false, false, true, true] } else { [true, true, false, false] }
        });
        let stand = gait_score(|_| [true; 4]);
        // At 0.2 s half-cycles and the default tolerance: trot 0.91, pace and bound 0.39.
        assert!(trot > 0.85, "trot {trot}");
        assert!(
            pace < 0.45 && bound < 0.45 && trot > 2.0 * pace.max(bound),
            "pace {pace} bound {bound}"
        );
        // Standing: exp(-8 x 0.2^2 / 0.1).
        assert!((stand - (-3.2f32).exp()).abs() < 1e-5, "stand {stand}");
        assert!(trot > 10.0 * stand);
        // Gated on a moving command, weighted and scaled by dt like every term.
        let z = [0.0; 12];
        let i = RewardInputs { command: [0.5, 0.0, 0.0], feet_gait: 0.8, ..at_rest(&z) };
        let w = RewardWeights { feet_gait: 0.5, ..Default::default() };
        assert!((terms(&i, &w, 0.02)[12] - 0.5 * 0.8 * 0.02).abs() < 1e-7);
        assert_eq!(terms(&RewardInputs { command: [0.05, 0.0, 0.5], ..i }, &w, 0.02)[12], 0.0);
    }
}
