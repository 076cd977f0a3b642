//! The observation builder: robot state -> o_t -> the 10-frame policy input.
//!
//! Training (the actor) and deployment (the agent) call exactly this code. A frame is
//! `[ω_b·s_ω, g_b, cmd·s_c, (q - q0)·s_q, q̇·s_q̇, a_{t-1}]` (see [`crate::obs_spec`]);
//! the policy input is the last `HISTORY_LEN` frames, oldest first.
use crate::obs_spec::{FRAME_DIM, HISTORY_LEN, NUM_JOINTS, ObsScales, POLICY_OBS_DIM};

/// What the observation needs from the robot (simulated or real), in SI units.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Proprio {
    /// Body angular velocity in the body frame (rad/s).
    pub ang_vel_b: [f32; 3],
    /// Unit gravity direction in the body frame ((0, 0, -1) when level).
    pub gravity_b: [f32; 3],
    /// Joint angles in the official joint order (rad).
    pub q: [f32; NUM_JOINTS],
    /// Joint velocities (rad/s).
    pub dq: [f32; NUM_JOINTS],
}

/// Builds o_t frames and keeps one robot's history.
#[derive(Debug, Clone)]
pub struct ObsBuilder {
    default_q: [f32; NUM_JOINTS],
    scales: ObsScales,
    /// Flattened `HISTORY_LEN x FRAME_DIM`, oldest first.
    history: Vec<f32>,
}

impl ObsBuilder {
    /// A builder for a robot whose default joint pose is `default_q`.
    pub fn new(default_q: [f32; NUM_JOINTS], scales: ObsScales) -> Self {
        Self { default_q, scales, history: vec![0.0; POLICY_OBS_DIM] }
    }

    /// One frame o_t from the state, the command (v_x, v_y, yaw rate) and the previous action.
    pub fn frame(
        &self,
        s: &Proprio,
        command: [f32; 3],
        last_action: &[f32; NUM_JOINTS],
    ) -> [f32; FRAME_DIM] {
        let mut o = [0.0f32; FRAME_DIM];
        for i in 0..3 {
            o[i] = s.ang_vel_b[i] * self.scales.ang_vel;
            o[3 + i] = s.gravity_b[i];
            o[6 + i] = command[i] * self.scales.command;
        }
        for j in 0..NUM_JOINTS {
            o[9 + j] = (s.q[j] - self.default_q[j]) * self.scales.joint_pos;
            o[21 + j] = s.dq[j] * self.scales.joint_vel;
            o[33 + j] = last_action[j];
        }
        o
    }

    /// Appends a frame, dropping the oldest.
    pub fn push(&mut self, frame: &[f32; FRAME_DIM]) {
        self.history.copy_within(FRAME_DIM.., 0);
        self.history[POLICY_OBS_DIM - FRAME_DIM..].copy_from_slice(frame);
    }

    /// Starts a new episode: every history slot holds `frame`.
    pub fn reset(&mut self, frame: &[f32; FRAME_DIM]) {
        for k in 0..HISTORY_LEN {
            self.history[k * FRAME_DIM..(k + 1) * FRAME_DIM].copy_from_slice(frame);
        }
    }

    /// The policy input (`POLICY_OBS_DIM` values, oldest frame first).
    pub fn policy_input(&self) -> &[f32] {
        &self.history
    }

    /// The newest frame.
    pub fn latest(&self) -> &[f32] {
        &self.history[POLICY_OBS_DIM - FRAME_DIM..]
    }

    /// The newest `frames` frames (oldest first): the input of a policy whose manifest says
    /// `history_len = frames` (at most the whole history).
    pub fn newest(&self, frames: usize) -> &[f32] {
        &self.history[POLICY_OBS_DIM - frames.min(HISTORY_LEN) * FRAME_DIM..]
    }
}

/// Unit gravity in the body frame from a body-to-world quaternion (x, y, z, w).
pub fn gravity_in_body(q: [f32; 4]) -> [f32; 3] {
    // Rotate (0, 0, -1) by the inverse rotation: g_b = R^T g_w.
    let [x, y, z, w] = q;
    // Third row of R (R^T's third column), negated.
    [-(2.0 * (x * z - w * y)), -(2.0 * (y * z + w * x)), -(1.0 - 2.0 * (x * x + y * y))]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::obs_spec::DEFAULT_SCALES;

    #[test]
    fn frame_layout_and_history_order() {
        let q0 = [0.0, -0.65, 1.3, 0.0, -0.65, 1.3, 0.0, -0.65, 1.3, 0.0, -0.65, 1.3];
        let mut b = ObsBuilder::new(q0, DEFAULT_SCALES);
        let mut s = Proprio { gravity_b: [0.0, 0.0, -1.0], q: q0, ..Default::default() };
        s.ang_vel_b = [4.0, 0.0, 0.0];
        s.q[1] += 0.1;
        s.dq[2] = 20.0;
        let f = b.frame(&s, [1.0, 0.0, 0.5], &[0.5; 12]);
        assert_eq!(f[0], 1.0);
        assert_eq!(f[5], -1.0);
        assert_eq!(f[8], 0.5);
        assert!((f[10] - 0.1).abs() < 1e-6);
        assert_eq!(f[23], 1.0);
        assert_eq!(f[44], 0.5);
        b.reset(&f);
        assert_eq!(&b.policy_input()[0..FRAME_DIM], &f[..]);
        let mut g = f;
        g[0] = 9.0;
        b.push(&g);
        assert_eq!(b.latest()[0], 9.0);
        assert_eq!(b.policy_input()[(HISTORY_LEN - 2) * FRAME_DIM], 1.0);
        // A shorter-history policy's input: the newest frames, oldest first.
        assert_eq!(b.newest(1), b.latest());
        assert_eq!(
            (b.newest(2).len(), b.newest(2)[0], b.newest(2)[FRAME_DIM]),
            (2 * FRAME_DIM, 1.0, 9.0)
        );
        assert_eq!(b.newest(HISTORY_LEN), b.policy_input());
    }

    #[test]
    fn gravity_level_and_rolled() {
        let g = gravity_in_body([0.0, 0.0, 0.0, 1.0]);
        assert!((g[2] + 1.0).abs() < 1e-6);
        // Roll +90 deg about x: the body y axis points up, so gravity is along body -y.
        let h = std::f32::consts::FRAC_PI_4;
        let g = gravity_in_body([h.sin(), 0.0, 0.0, h.cos()]);
        assert!((g[1] + 1.0).abs() < 1e-5, "{g:?}");
    }
}
