//! The robot model: Gallop's Lite3 description parsed from URDF into plain data.
//!
//! The simulation builds rapier bodies from a [`RobotModel`]; fixed joints (the feet) are
//! merged into their parent link, so the simulated tree has 13 bodies and 12 revolute joints.
use rapier3d::math::{Rotation as Quat, Vector as Vec3};

/// The embedded default description (`configs/robots/lite3.urdf`).
pub const LITE3_URDF: &str = include_str!("../../configs/robots/lite3.urdf");

/// Why a URDF could not be turned into a model.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// Not well-formed XML.
    #[error("urdf: {0}")]
    Xml(#[from] roxmltree::Error),
    /// A required element or attribute is absent or malformed.
    #[error("urdf: {what}")]
    Invalid {
        /// What is wrong, naming the element.
        what: String,
    },
}

/// A collision primitive attached to a link, posed in the link frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Geom {
    /// Position in the link frame.
    pub xyz: Vec3,
    /// Orientation in the link frame.
    pub rot: Quat,
    /// The shape.
    pub shape: Shape,
}

/// URDF collision shapes (cylinders along their local z, as URDF defines them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Full box sizes.
    Box(Vec3),
    /// Radius and full length along z.
    Cylinder {
        /// Radius.
        radius: f32,
        /// Full length.
        length: f32,
    },
    /// Radius.
    Sphere(f32),
}

/// One URDF link.
#[derive(Debug, Clone)]
pub struct Link {
    /// Link name.
    pub name: String,
    /// Mass in kg.
    pub mass: f32,
    /// Centre of mass in the link frame.
    pub com: Vec3,
    /// Diagonal inertia about the COM (kg m^2).
    pub inertia: Vec3,
    /// Collision primitives.
    pub geoms: Vec<Geom>,
}

/// One URDF joint.
#[derive(Debug, Clone)]
pub struct Joint {
    /// Joint name.
    pub name: String,
    /// Index of the parent link.
    pub parent: usize,
    /// Index of the child link.
    pub child: usize,
    /// Joint origin in the parent link frame (all rpy are zero in the Lite3).
    pub origin: Vec3,
    /// Rotation of the joint origin.
    pub origin_rot: Quat,
    /// Rotation axis in the joint frame (None for fixed joints).
    pub axis: Option<Vec3>,
    /// Position limits (rad).
    pub lower: f32,
    /// Upper position limit (rad).
    pub upper: f32,
    /// Torque limit (N m).
    pub effort: f32,
    /// Velocity limit (rad/s).
    pub velocity: f32,
}

/// A parsed robot description.
#[derive(Debug, Clone)]
pub struct RobotModel {
    /// Every link, root first.
    pub links: Vec<Link>,
    /// Every joint, in file order.
    pub joints: Vec<Joint>,
}

fn vec3(s: Option<&str>, what: &str) -> Result<Vec3, RobotError> {
    let Some(s) = s else { return Ok(Vec3::ZERO) };
    let v: Vec<f32> = s
        .split_whitespace()
        .map(|x| x.parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|e| RobotError::Invalid { what: format!("{what}: `{s}`: {e}") })?;
    if v.len() != 3 {
        return Err(RobotError::Invalid { what: format!("{what}: `{s}` needs 3 numbers") });
    }
    Ok(Vec3::new(v[0], v[1], v[2]))
}

fn num(n: roxmltree::Node, attr: &str, what: &str) -> Result<f32, RobotError> {
    n.attribute(attr)
        .ok_or_else(|| RobotError::Invalid { what: format!("{what}: missing `{attr}`") })?
        .parse()
        .map_err(|e| RobotError::Invalid { what: format!("{what}: `{attr}`: {e}") })
}

/// URDF rpy (fixed-axis roll, pitch, yaw) to a quaternion.
pub fn rpy_quat(rpy: Vec3) -> Quat {
    Quat::from_rotation_z(rpy.z) * Quat::from_rotation_y(rpy.y) * Quat::from_rotation_x(rpy.x)
}

fn origin(n: Option<roxmltree::Node>, what: &str) -> Result<(Vec3, Quat), RobotError> {
    match n {
        None => Ok((Vec3::ZERO, Quat::IDENTITY)),
        Some(o) => Ok((vec3(o.attribute("xyz"), what)?, rpy_quat(vec3(o.attribute("rpy"), what)?))),
    }
}

fn child<'a>(n: roxmltree::Node<'a, 'a>, tag: &str) -> Option<roxmltree::Node<'a, 'a>> {
    n.children().find(|c| c.has_tag_name(tag))
}

impl RobotModel {
    /// Parses a URDF document.
    pub fn from_urdf(text: &str) -> Result<Self, RobotError> {
        let doc = roxmltree::Document::parse(text)?;
        let robot = doc.root_element();
        let mut links = Vec::new();
        for l in robot.children().filter(|c| c.has_tag_name("link")) {
            let name = l.attribute("name").unwrap_or_default().to_string();
            let what = format!("link {name}");
            let (mut mass, mut com, mut inertia) = (0.0, Vec3::ZERO, Vec3::ZERO);
            if let Some(i) = child(l, "inertial") {
                com = origin(child(i, "origin"), &what)?.0;
                mass = num(
                    child(i, "mass")
                        .ok_or_else(|| RobotError::Invalid { what: format!("{what}: no mass") })?,
                    "value",
                    &what,
                )?;
                let t = child(i, "inertia")
                    .ok_or_else(|| RobotError::Invalid { what: format!("{what}: no inertia") })?;
                inertia =
                    Vec3::new(num(t, "ixx", &what)?, num(t, "iyy", &what)?, num(t, "izz", &what)?);
            }
            let mut geoms = Vec::new();
            for c in l.children().filter(|c| c.has_tag_name("collision")) {
                let (xyz, rot) = origin(child(c, "origin"), &what)?;
                let g = child(c, "geometry").and_then(|g| g.children().find(|e| e.is_element()));
                let shape = match g {
                    Some(g) if g.has_tag_name("box") => {
                        Shape::Box(vec3(g.attribute("size"), &what)?)
                    }
                    Some(g) if g.has_tag_name("cylinder") => Shape::Cylinder {
                        radius: num(g, "radius", &what)?,
                        length: num(g, "length", &what)?,
                    },
                    Some(g) if g.has_tag_name("sphere") => Shape::Sphere(num(g, "radius", &what)?),
                    _ => {
                        return Err(RobotError::Invalid {
                            what: format!("{what}: unsupported collision geometry"),
                        });
                    }
                };
                geoms.push(Geom { xyz, rot, shape });
            }
            links.push(Link { name, mass, com, inertia, geoms });
        }
        let index = |name: &str| links.iter().position(|l| l.name == name);
        let mut joints = Vec::new();
        for j in robot.children().filter(|c| c.has_tag_name("joint")) {
            let name = j.attribute("name").unwrap_or_default().to_string();
            let what = format!("joint {name}");
            let link_of = |tag: &str| -> Result<usize, RobotError> {
                let n = child(j, tag).and_then(|p| p.attribute("link")).unwrap_or_default();
                index(n).ok_or_else(|| RobotError::Invalid {
                    what: format!("{what}: unknown {tag} link `{n}`"),
                })
            };
            let (o, orot) = origin(child(j, "origin"), &what)?;
            let ty = j.attribute("type").unwrap_or_default();
            let (axis, lower, upper, effort, velocity) = if ty == "fixed" {
                (None, 0.0, 0.0, 0.0, 0.0)
            } else {
                let a = vec3(child(j, "axis").and_then(|a| a.attribute("xyz")), &what)?;
                let lim = child(j, "limit")
                    .ok_or_else(|| RobotError::Invalid { what: format!("{what}: no limit") })?;
                (
                    Some(a.normalize()),
                    num(lim, "lower", &what)?,
                    num(lim, "upper", &what)?,
                    num(lim, "effort", &what)?,
                    num(lim, "velocity", &what)?,
                )
            };
            joints.push(Joint {
                name,
                parent: link_of("parent")?,
                child: link_of("child")?,
                origin: o,
                origin_rot: orot,
                axis,
                lower,
                upper,
                effort,
                velocity,
            });
        }
        Ok(Self { links, joints })
    }

    /// The embedded Lite3.
    pub fn lite3() -> Self {
        Self::from_urdf(LITE3_URDF).expect("embedded lite3.urdf parses")
    }

    /// The movable joints, in file order (the official order for the Lite3).
    pub fn actuated(&self) -> Vec<&Joint> {
        self.joints.iter().filter(|j| j.axis.is_some()).collect()
    }

    /// Total mass in kg.
    pub fn total_mass(&self) -> f32 {
        self.links.iter().map(|l| l.mass).sum()
    }
}

/// The robot `sim.urdf` names: that URDF file, or the embedded Lite3 when it is empty.
pub fn load_model(urdf: &str) -> Result<RobotModel, RobotError> {
    if urdf.is_empty() {
        Ok(RobotModel::lite3())
    } else {
        let text = std::fs::read_to_string(urdf)
            .map_err(|e| RobotError::Invalid { what: format!("{urdf}: {e}") })?;
        RobotModel::from_urdf(&text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lite3_shape() {
        let m = RobotModel::lite3();
        assert_eq!(m.links.len(), 17);
        let names: Vec<_> = m.actuated().iter().map(|j| j.name.clone()).collect();
        assert_eq!(names.len(), 12);
        assert_eq!(names[0], "FL_HipX_joint");
        assert_eq!(names[11], "HR_Knee_joint");
        assert!((m.total_mass() - 11.9376).abs() < 1e-3);
    }

    #[test]
    fn bad_urdf_names_the_element() {
        let e = RobotModel::from_urdf(
            "<robot><link name=\"A\"><inertial><mass value=\"x\"/></inertial></link></robot>",
        )
        .unwrap_err();
        assert!(e.to_string().contains("link A"), "{e}");
    }
}
