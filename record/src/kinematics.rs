//! The robot's frame tree as plain data (built by the caller from its URDF) and the
//! transforms of one joint configuration.
//!
//! Quaternions are `[x, y, z, w]`, body to parent, as Foxglove and rapier write them.

/// A shape posed in its link's frame (URDF cylinders run along local z).
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// Full sizes.
    Box([f32; 3]),
    /// Radius and full length.
    Cylinder {
        /// Radius.
        radius: f32,
        /// Full length along z.
        length: f32,
    },
    /// Radius.
    Sphere(f32),
}

/// One visual primitive of a link.
#[derive(Debug, Clone, PartialEq)]
pub struct Visual {
    /// Link (frame) name.
    pub link: String,
    /// Position in the link frame.
    pub pos: [f32; 3],
    /// Orientation in the link frame.
    pub rot: [f32; 4],
    /// The shape.
    pub shape: Shape,
}

/// One joint: `child`'s frame is `origin * rotation(axis, q)` in `parent`'s.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// Joint name.
    pub name: String,
    /// Parent link name.
    pub parent: String,
    /// Child link name.
    pub child: String,
    /// Origin in the parent frame.
    pub origin: [f32; 3],
    /// Origin rotation.
    pub origin_rot: [f32; 4],
    /// Revolute axis in the joint frame and the index of its angle in the joint vectors
    /// (the official order); None for a fixed joint.
    pub axis: Option<([f32; 3], usize)>,
}

/// The frame tree and the robot's looks.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Kinematics {
    /// The root link (the base); the world pose given per frame is its pose.
    pub root: String,
    /// Every joint, parents before children.
    pub joints: Vec<Joint>,
    /// What to draw for each link.
    pub visuals: Vec<Visual>,
}

impl Kinematics {
    /// The actuated joints' names in the official order (the joint vectors' order).
    pub fn actuated_names(&self) -> Vec<String> {
        let mut named: Vec<(usize, &str)> =
            self.joints.iter().filter_map(|j| j.axis.map(|(_, k)| (k, j.name.as_str()))).collect();
        named.sort_unstable();
        named.into_iter().map(|(_, n)| n.to_string()).collect()
    }

    /// `(parent, child, translation, rotation)` of every joint at angles `q`.
    pub fn joint_transforms<'a>(
        &'a self,
        q: &'a [f32],
    ) -> impl Iterator<Item = (&'a str, &'a str, [f32; 3], [f32; 4])> + 'a {
        self.joints.iter().map(move |j| {
            let rot = match j.axis {
                Some((axis, k)) => {
                    mul(j.origin_rot, axis_angle(axis, q.get(k).copied().unwrap_or(0.0)))
                }
                None => j.origin_rot,
            };
            (j.parent.as_str(), j.child.as_str(), j.origin, rot)
        })
    }

    /// World pose of every link for root pose (`pos`, `rot`) and angles `q` (tests, and
    /// checks that the frame tree agrees with a simulator's bodies).
    pub fn link_poses(
        &self,
        pos: [f32; 3],
        rot: [f32; 4],
        q: &[f32],
    ) -> Vec<(String, [f32; 3], [f32; 4])> {
        let mut out = vec![(self.root.clone(), pos, rot)];
        for (parent, child, t, r) in self.joint_transforms(q) {
            let Some((_, pp, pr)) = out.iter().find(|(n, _, _)| n == parent).cloned() else {
                continue;
            };
            let tw = rotate(pr, t);
            out.push((
                child.to_string(),
                [pp[0] + tw[0], pp[1] + tw[1], pp[2] + tw[2]],
                mul(pr, r),
            ));
        }
        out
    }
}

/// Hamilton product `a * b`.
pub fn mul(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// Rotation by `angle` about the unit `axis`.
pub fn axis_angle(axis: [f32; 3], angle: f32) -> [f32; 4] {
    let (s, c) = (angle / 2.0).sin_cos();
    [axis[0] * s, axis[1] * s, axis[2] * s, c]
}

/// `v` rotated by `q`.
pub fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let p = mul(mul(q, [v[0], v[1], v[2], 0.0]), [-q[0], -q[1], -q[2], q[3]]);
    [p[0], p[1], p[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn rotations_compose_like_rotation_matrices() {
        let z90 = axis_angle([0.0, 0.0, 1.0], std::f32::consts::FRAC_PI_2);
        assert!(close(rotate(z90, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]));
        let x90 = axis_angle([1.0, 0.0, 0.0], std::f32::consts::FRAC_PI_2);
        // First about x, then about z: y -> z -> z.
        assert!(close(rotate(mul(z90, x90), [0.0, 1.0, 0.0]), [0.0, 0.0, 1.0]));
    }

    #[test]
    fn a_chain_moves_its_child_by_the_joint_angle() {
        let kin = Kinematics {
            root: "base".into(),
            joints: vec![
                Joint {
                    name: "hip".into(),
                    parent: "base".into(),
                    child: "thigh".into(),
                    origin: [0.2, 0.0, 0.0],
                    origin_rot: [0.0, 0.0, 0.0, 1.0],
                    axis: Some(([0.0, 1.0, 0.0], 0)),
                },
                Joint {
                    name: "knee".into(),
                    parent: "thigh".into(),
                    child: "shank".into(),
                    origin: [0.0, 0.0, -0.3],
                    origin_rot: [0.0, 0.0, 0.0, 1.0],
                    axis: Some(([0.0, 1.0, 0.0], 1)),
                },
            ],
            visuals: vec![],
        };
        assert_eq!(kin.actuated_names(), ["hip", "knee"]);
        // Hip pitched +90 deg about y: the thigh's -z points along -x.
        let poses =
            kin.link_poses([0.0; 3], [0.0, 0.0, 0.0, 1.0], &[std::f32::consts::FRAC_PI_2, 0.0]);
        assert!(close(poses[2].1, [0.2 - 0.3, 0.0, 0.0]), "{poses:?}");
    }
}
