//! The Lite3's left-right mirror as plain data: which value of a mirrored row comes from
//! which value of the row, and with which sign.
//!
//! Mirroring the robot in its body's x-z plane swaps the left and right legs (FL <-> FR,
//! HL <-> HR), negates the hip abduction (HipX) angles, velocities and actions, keeps HipY
//! and Knee, negates the lateral and yaw parts of vectors (angular velocity x and z, gravity
//! y, commanded v_y and yaw rate, linear velocity y). The policy-side symmetry loss (PPO's
//! mirror loss) asks π(mirror(s)) = mirror(π(s)); the map is its own inverse.
use crate::obs_spec::{FRAME_DIM, NUM_JOINTS};

/// A signed permutation: `out[i] = sign[i] * x[index[i]]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Mirror {
    /// Source of each output value.
    pub index: Vec<usize>,
    /// Sign of each output value (+1 or -1).
    pub sign: Vec<f32>,
}

/// Joint `j` of the mirrored robot comes from this joint (the other side's same joint).
fn mirrored_joint(j: usize) -> usize {
    // Legs FL, FR, HL, HR of 3 joints each: swap within the front pair and the hind pair.
    let (leg, part) = (j / 3, j % 3);
    (leg ^ 1) * 3 + part
}

impl Mirror {
    /// The identity on `n` values.
    pub fn identity(n: usize) -> Self {
        Self { index: (0..n).collect(), sign: vec![1.0; n] }
    }

    /// Values in a row.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// Whether the row is empty.
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// The 12 joint values in the official order (angles, velocities, actions).
    pub fn joints() -> Self {
        let index = (0..NUM_JOINTS).map(mirrored_joint).collect();
        let sign = (0..NUM_JOINTS).map(|j| if j % 3 == 0 { -1.0 } else { 1.0 }).collect();
        Self { index, sign }
    }

    /// A 3-vector in the body frame whose listed components flip.
    fn vector(flip: [bool; 3]) -> Self {
        Self { index: vec![0, 1, 2], sign: flip.map(|f| if f { -1.0 } else { 1.0 }).to_vec() }
    }

    /// One proprioceptive frame o_t (`obs_spec`'s layout).
    pub fn frame() -> Self {
        let parts = [
            Self::vector([true, false, true]), // angular velocity: roll and yaw rates
            Self::vector([false, true, false]), // gravity: its lateral part
            Self::vector([false, true, true]), // command: v_y and the yaw rate
            Self::joints(),                    // joint angles - default
            Self::joints(),                    // joint velocities
            Self::joints(),                    // previous action
        ];
        let m = Self::concat(&parts);
        debug_assert_eq!(m.len(), FRAME_DIM);
        m
    }

    /// The newest `frames` frames of the history, oldest first.
    pub fn history(frames: usize) -> Self {
        Self::concat(&vec![Self::frame(); frames])
    }

    /// The privileged observation s_t = [o_t, v_t].
    pub fn privileged() -> Self {
        Self::concat(&[Self::frame(), Self::vector([false, true, false])])
    }

    /// Rows made of `parts` one after another.
    pub fn concat(parts: &[Mirror]) -> Self {
        let (mut index, mut sign) = (Vec::new(), Vec::new());
        for p in parts {
            let base = index.len();
            index.extend(p.index.iter().map(|i| i + base));
            sign.extend_from_slice(&p.sign);
        }
        Self { index, sign }
    }

    /// The mirror of every `len()`-value row of `rows`.
    pub fn apply(&self, rows: &[f32]) -> Vec<f32> {
        let n = self.len();
        let mut out = Vec::with_capacity(rows.len());
        for row in rows.chunks_exact(n) {
            out.extend(self.index.iter().zip(&self.sign).map(|(&i, &s)| s * row[i]));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mirror_is_its_own_inverse() {
        for m in [Mirror::frame(), Mirror::history(3), Mirror::privileged(), Mirror::joints()] {
            let x: Vec<f32> = (0..2 * m.len()).map(|i| (i as f32 * 0.37).sin()).collect();
            assert_eq!(m.apply(&m.apply(&x)), x);
        }
    }

    #[test]
    fn a_left_turn_on_the_left_legs_mirrors_to_a_right_turn_on_the_right_legs() {
        let m = Mirror::frame();
        let mut o = [0.0f32; FRAME_DIM];
        o[2] = 0.5; // yaw rate left
        o[4] = 0.1; // gravity leaning right
        o[7] = 0.3; // command v_y left
        o[9] = 0.2; // FL HipX out
        o[10] = -0.4; // FL HipY
        o[33 + 4] = 0.7; // FR HipY action
        let r = m.apply(&o);
        assert_eq!((r[2], r[4], r[7]), (-0.5, -0.1, -0.3));
        assert_eq!((r[12], r[13]), (-0.2, -0.4), "FL's HipX and HipY are now FR's");
        assert_eq!((r[9], r[10]), (0.0, 0.0));
        assert_eq!(r[33 + 1], 0.7, "FR's action is now FL's");
        // Hind legs swap among themselves.
        assert_eq!(Mirror::joints().index[6..], [9, 10, 11, 6, 7, 8]);
    }
}
