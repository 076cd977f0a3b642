//! The observation layout every process agrees on.
//!
//! One proprioceptive frame o_t has 45 values (MOVE / PIE): body angular velocity (3),
//! gravity in the body frame (3), command v_x, v_y, yaw rate (3), joint angles relative to
//! the default pose (12), joint velocities (12), previous action (12). The policy input is
//! the last [`HISTORY_LEN`] frames, oldest first. The builder lives in `gallop-deploy::obs`;
//! this module only names the layout so the manifest and the validators can state it.
use crate::pb::ObsField;

/// Number of joints of the Lite3.
pub const NUM_JOINTS: usize = 12;
/// Size of one proprioceptive frame o_t.
pub const FRAME_DIM: usize = 45;
/// Frames of history in the policy input.
pub const HISTORY_LEN: usize = 10;
/// Size of the policy input (history flattened).
pub const POLICY_OBS_DIM: usize = FRAME_DIM * HISTORY_LEN;
/// The newest `dim` values of each [`POLICY_OBS_DIM`]-value row of `obs` (the last
/// `dim / FRAME_DIM` frames: the input of a policy that reads a shorter history), appended
/// to `out`.
pub fn extend_newest_frames(out: &mut Vec<f32>, obs: &[f32], dim: usize) {
    for row in obs.chunks_exact(POLICY_OBS_DIM) {
        out.extend_from_slice(&row[POLICY_OBS_DIM - dim..]);
    }
}

/// The ONNX input name of a teacher's privileged terrain scan (manifest `scan_dim` values).
pub const SCAN_INPUT: &str = "scan";

/// Size of the privileged observation s_t = [o_t, v_t].
pub const PRIVILEGED_OBS_DIM: usize = FRAME_DIM + 3;

/// Scales applied to the fields of o_t (the deployed values of the official Lite3 policy).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObsScales {
    /// Body angular velocity scale.
    pub ang_vel: f32,
    /// Command scale (v_x, v_y, yaw rate).
    pub command: f32,
    /// Joint position scale (applied to q - q0).
    pub joint_pos: f32,
    /// Joint velocity scale.
    pub joint_vel: f32,
}

/// The defaults: angular velocity x 0.25, joint velocity x 0.05, the rest x 1.
pub const DEFAULT_SCALES: ObsScales =
    ObsScales { ang_vel: 0.25, command: 1.0, joint_pos: 1.0, joint_vel: 0.05 };

/// The Lite3's joints in the official order (legs FL, FR, HL, HR; HipX, HipY, Knee).
pub const LITE3_JOINTS: [&str; NUM_JOINTS] = [
    "FL_HipX_joint",
    "FL_HipY_joint",
    "FL_Knee_joint",
    "FR_HipX_joint",
    "FR_HipY_joint",
    "FR_Knee_joint",
    "HL_HipX_joint",
    "HL_HipY_joint",
    "HL_Knee_joint",
    "HR_HipX_joint",
    "HR_HipY_joint",
    "HR_Knee_joint",
];

/// The fields of o_t, in order, with their scales.
pub fn frame_layout(s: &ObsScales) -> Vec<ObsField> {
    let f = |name: &str, size: u32, scale: f32| ObsField { name: name.into(), size, scale };
    vec![
        f("base_ang_vel", 3, s.ang_vel),
        f("projected_gravity", 3, 1.0),
        f("command", 3, s.command),
        f("joint_pos", NUM_JOINTS as u32, s.joint_pos),
        f("joint_vel", NUM_JOINTS as u32, s.joint_vel),
        f("last_action", NUM_JOINTS as u32, 1.0),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn layout_sums_to_frame_dim() {
        let n: u32 = frame_layout(&DEFAULT_SCALES).iter().map(|f| f.size).sum();
        assert_eq!(n as usize, FRAME_DIM);
    }
}
