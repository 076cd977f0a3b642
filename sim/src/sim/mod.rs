//! The physics world: N Lite3 robots on flat ground in one rapier world.
//!
//! Plain data stepped by the caller (rapier's habit): a [`World`] owns every set and the
//! per-robot handles (13 bodies, 12 revolute impulse joints with limits). Joint targets go
//! in through [`World::set_targets`]; each [`World::step_physics`] applies the drive law of
//! the real Lite3, τ = kp (q* - q) - kd q̇ clamped to the URDF effort, as torques on both
//! bodies of every joint ("pd" drive; explicit, stable while kd·dt/I < 2: at kd 1 the knee
//! sits near that limit at dt 0.005 and at half of it at the default 0.0025), or through
//! rapier's force-based motors ("motor" drive). No globals.
use crate::robot::{RobotModel, Shape};
use gallop_proto::obs_spec::NUM_JOINTS;
use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

/// `sim.drive`: how joint targets become torques.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Drive {
    /// τ = kp (q* - q) - kd q̇ every physics step, clamped to the effort limit, applied to
    /// both bodies of the joint (the real robot's drive law).
    Pd,
    /// rapier's force-based joint motors (implicit).
    Motor,
}

impl Drive {
    /// The config's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Drive::Pd => "pd",
            Drive::Motor => "motor",
        }
    }
}

impl std::fmt::Display for Drive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// `[sim]`: physics settings.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Physics step in seconds, and so the PD's rate. Default 0.0025 (400 Hz). The Lite3's
    /// drive closes its loop at 20 kHz; at 200 Hz (0.005, legged_gym's and the Lite3
    /// trainer's rate) kd·dt/I of the knee is about 2, the explicit PD's stability limit, so
    /// the torques stray from a stiff reference and the flat preset needs more samples to
    /// walk (docs/sim-fidelity.md; the numbers are in docs/results/log.md).
    pub dt: f32,
    /// Physics steps per policy step. Default 8 (50 Hz policy at the default dt).
    pub decimation: u32,
    /// Joint stiffness kp (N m / rad). Default 30.
    pub kp: f32,
    /// Joint damping kd (N m s / rad). Default 1.
    pub kd: f32,
    /// Solver iterations per physics step (rapier's TGS substeps). Default 1, with 2 PGS
    /// sweeps each (`pgs_iterations`). At the default 400 Hz that is enough for the official
    /// Lite3 policy to walk without falls; at 200 Hz it is not (docs/sim-fidelity.md).
    pub solver_iterations: usize,
    /// Ground friction coefficient. Default 1.0.
    pub friction: f32,
    /// Spacing between robots on the ground plane (m). Default 3.
    pub spacing: f32,
    /// Robot description file; empty uses the embedded `configs/robots/lite3.urdf`.
    pub urdf: String,
    /// Collide URDF cylinders as capsules of the same radius and overall length (legged_gym's
    /// `replace_cylinder_with_capsule`): a capsule's contact with the ground is a segment test
    /// instead of a polygonal cylinder face, and faster (`gallop bench sim`). Default true.
    pub cylinders_as_capsules: bool,
    /// Continuous collision detection for fast bodies. Default false: MuJoCo and legged_gym's
    /// PhysX run without it, a foot at 5 m/s moves 2.5 cm per 5 ms step (about its own
    /// diameter), and it costs speed (`gallop bench sim`).
    pub ccd: bool,
    /// Joint drive: "pd" computes τ = kp (q* - q) - kd q̇ every physics step, clamped to the
    /// effort limit, and applies it to both bodies (the drive law of the real robot);
    /// "motor" uses rapier's force-based joint motors. Default "pd" (the motors' static
    /// stiffness at kp 30 let the hind legs fold under the robot's weight).
    pub drive: Drive,
    /// Contact prediction distance (m): rapier creates contact points for shapes closer than
    /// this, before they touch. Default 0.005: 5 ms (two default steps) of a foot landing at 1 m/s.
    /// legged_gym's PhysX contact offset is 0.01 and MuJoCo's default margin 0; larger
    /// distances (and rapier's default 0.02) are slower (`gallop bench sim`).
    pub prediction_distance: f32,
    /// rapier's contact recycling: keep a pair's contacts while its relative pose has
    /// barely moved. Default false: on walking robots the check costs more than it saves
    /// (`gallop bench sim`).
    pub contact_recycling: bool,
    /// rapier's PGS sweeps inside each solver iteration (`num_internal_pgs_iterations`).
    /// Default 2 (with 1 iteration). At 400 Hz, 1 iteration x 2 sweeps is faster than
    /// 2 x 1 with the same fidelity (`gallop bench fidelity`), and the flat preset walks after
    /// as many samples (docs/sim-fidelity.md, docs/results/log.md).
    pub pgs_iterations: usize,
    /// Natural frequency (Hz) of the contacts against fixed bodies (the ground and terrain):
    /// how fast the solver pushes a penetrating foot out. rapier's default 60.
    pub ground_contact_hz: f32,
    /// rapier's unbiased (relax) passes after each solver iteration
    /// (`num_internal_stabilization_iterations`): velocity sweeps without the position-error
    /// bias, which keep the correction from adding energy. Default 1 (rapier's).
    pub stabilization_iterations: usize,
    /// Warm-start the joint constraints with the previous step's impulses, as the contacts
    /// are (rapier's `warmstart_joints`). Default false (rapier's).
    pub warmstart_joints: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            dt: 0.0025,
            decimation: 8,
            kp: 30.0,
            kd: 1.0,
            solver_iterations: 1,
            friction: 1.0,
            spacing: 3.0,
            urdf: String::new(),
            cylinders_as_capsules: true,
            ccd: false,
            drive: Drive::Pd,
            prediction_distance: 0.005,
            contact_recycling: false,
            pgs_iterations: 2,
            ground_contact_hz: 60.0,
            stabilization_iterations: 1,
            warmstart_joints: false,
        }
    }
}

/// Bodies: 0 is the torso, then per leg (hip, thigh, shank) in FL, FR, HL, HR order.
pub const NUM_BODIES: usize = 1 + NUM_JOINTS;

/// Handles of one robot.
#[derive(Debug, Clone)]
pub struct RobotHandles {
    /// Torso then hip, thigh, shank per leg.
    pub bodies: [RigidBodyHandle; NUM_BODIES],
    /// Revolute joints in the official order; joint j connects `parent_of[j]` to body j + 1.
    pub joints: [ImpulseJointHandle; NUM_JOINTS],
    /// Foot sphere colliders (FL, FR, HL, HR).
    pub feet: [ColliderHandle; 4],
    /// Torso colliders.
    pub torso: Vec<ColliderHandle>,
    /// Hip, thigh and shank colliders (non-foot contacts).
    pub limbs: Vec<ColliderHandle>,
    /// Where this robot spawns on the ground plane.
    pub origin: Vector,
}

/// Per-joint data resolved from the model.
#[derive(Debug, Clone)]
pub struct JointSpec {
    /// Index of the parent body (0 torso, else 1 + joint index).
    pub parent: usize,
    /// Joint origin in the parent body frame.
    pub origin: Vector,
    /// Axis in the joint frame.
    pub axis: Vector,
    /// Position limits.
    pub lower: f32,
    /// Upper limit.
    pub upper: f32,
    /// Torque limit (N m).
    pub effort: f32,
}

/// The world with every robot.
pub struct World {
    /// rapier's bundle of sets and pipelines.
    pub physics: PhysicsWorld,
    /// One entry per robot.
    pub robots: Vec<RobotHandles>,
    /// The ground collider.
    pub ground: ColliderHandle,
    /// The fixed body that carries the ground and every terrain collider.
    pub ground_body: RigidBodyHandle,
    /// Joint data in the official order.
    pub joints: Vec<JointSpec>,
    /// Settings.
    pub cfg: SimConfig,
    /// Per robot: PD targets, kp, kd and torque scale (for the "pd" drive).
    targets: Vec<PdTargets>,
    /// The torso's nominal mass properties (payload randomisation starts from these).
    torso_mprops: MassProperties,
}

/// One robot's joint command: τ = kp (q* - q) + kd (q̇* - q̇) + τ_ff, clamped.
#[derive(Debug, Clone, Copy)]
struct PdTargets {
    q_des: [f32; NUM_JOINTS],
    dq_des: [f32; NUM_JOINTS],
    tau_ff: [f32; NUM_JOINTS],
    kp: [f32; NUM_JOINTS],
    kd: [f32; NUM_JOINTS],
    strength: f32,
}

/// Kinematic state of one robot.
#[derive(Debug, Clone, Copy, Default)]
pub struct RobotState {
    /// Base position (world).
    pub pos: Vector,
    /// Base orientation (body to world).
    pub rot: Rotation,
    /// Base linear velocity (world).
    pub linvel: Vector,
    /// Base angular velocity (world).
    pub angvel: Vector,
    /// Joint angles.
    pub q: [f32; NUM_JOINTS],
    /// Joint velocities.
    pub dq: [f32; NUM_JOINTS],
}

const GROUP_ROBOT: Group = Group::GROUP_1;
const GROUP_GROUND: Group = Group::GROUP_2;

/// A collider for a URDF shape at `pose` in its body frame (cylinders as capsules of the
/// same radius and end-to-end length with `capsules`).
fn collider_for(shape: &Shape, pose: Pose, capsules: bool) -> ColliderBuilder {
    match *shape {
        Shape::Box(s) => ColliderBuilder::cuboid(s.x / 2.0, s.y / 2.0, s.z / 2.0).position(pose),
        Shape::Cylinder { radius, length } if capsules => {
            ColliderBuilder::capsule_z((length / 2.0 - radius).max(0.0), radius).position(pose)
        }
        // rapier cylinders run along local y, URDF ones along z: turn y onto z.
        Shape::Cylinder { radius, length } => ColliderBuilder::cylinder(length / 2.0, radius)
            .position(
                pose * Pose::from_rotation(Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2)),
            ),
        Shape::Sphere(r) => ColliderBuilder::ball(r).position(pose),
    }
}

impl World {
    /// Builds `num_robots` robots on a flat ground plane.
    pub fn new(model: &RobotModel, num_robots: usize, cfg: &SimConfig) -> Self {
        let mut physics = PhysicsWorld::new();
        physics.gravity = Vector::new(0.0, 0.0, -9.81);
        physics.integration_parameters.dt = cfg.dt;
        physics.integration_parameters.num_solver_iterations = cfg.solver_iterations;
        // rapier's global CCD switch: 0 substeps turns it off for every body.
        physics.integration_parameters.max_ccd_substeps = usize::from(cfg.ccd);
        // length_unit is 1 (metres), so the normalized distance is the distance.
        physics.integration_parameters.normalized_prediction_distance = cfg.prediction_distance;
        physics.integration_parameters.contact_recycling = cfg.contact_recycling;
        physics.integration_parameters.num_internal_pgs_iterations = cfg.pgs_iterations;
        physics.integration_parameters.static_contact_softness.natural_frequency =
            cfg.ground_contact_hz;
        physics.integration_parameters.num_internal_stabilization_iterations =
            cfg.stabilization_iterations;
        physics.integration_parameters.warmstart_joints = cfg.warmstart_joints;
        let (ground_body, ground) = physics.insert(
            RigidBodyBuilder::fixed(),
            // A half-space: contacts against it are a single support point per shape.
            ColliderBuilder::new(SharedShape::halfspace(Vector::Z))
                .friction(cfg.friction)
                .collision_groups(InteractionGroups::new(
                    GROUP_GROUND,
                    GROUP_ROBOT,
                    InteractionTestMode::And,
                )),
        );
        // Resolve the 13-body tree: torso, then per actuated joint its child link (with any
        // fixed-joint children merged in).
        let actuated: Vec<usize> =
            (0..model.joints.len()).filter(|&j| model.joints[j].axis.is_some()).collect();
        assert_eq!(actuated.len(), NUM_JOINTS, "the robot must have 12 actuated joints");
        let root = 0usize;
        let body_of_link = |link: usize| -> usize {
            if link == root {
                0
            } else {
                1 + actuated
                    .iter()
                    .position(|&j| model.joints[j].child == link)
                    .expect("link is a joint child")
            }
        };
        let joints: Vec<JointSpec> = actuated
            .iter()
            .map(|&j| {
                let jt = &model.joints[j];
                JointSpec {
                    parent: body_of_link(jt.parent),
                    origin: jt.origin,
                    axis: jt.axis.unwrap(),
                    lower: jt.lower,
                    upper: jt.upper,
                    effort: jt.effort,
                }
            })
            .collect();
        let torso_mprops = Self::merged_mass(model, 0);
        let side = (num_robots as f32).sqrt().ceil() as usize;
        let mut robots = Vec::with_capacity(num_robots);
        for r in 0..num_robots {
            let origin =
                Vector::new((r % side) as f32 * cfg.spacing, (r / side) as f32 * cfg.spacing, 0.0);
            robots.push(Self::add_robot(&mut physics, model, &actuated, &joints, origin, cfg));
        }
        let drive = PdTargets {
            q_des: [0.0; NUM_JOINTS],
            dq_des: [0.0; NUM_JOINTS],
            tau_ff: [0.0; NUM_JOINTS],
            kp: [cfg.kp; NUM_JOINTS],
            kd: [cfg.kd; NUM_JOINTS],
            strength: 1.0,
        };
        Self {
            physics,
            robots,
            ground,
            ground_body,
            joints,
            cfg: cfg.clone(),
            targets: vec![drive; num_robots],
            torso_mprops,
        }
    }

    /// Mass properties of link `li` with its fixed-joint children merged in.
    fn merged_mass(model: &RobotModel, li: usize) -> MassProperties {
        let link = &model.links[li];
        let mut mprops = MassProperties::new(link.com, link.mass, link.inertia);
        for fj in model.joints.iter().filter(|j| j.axis.is_none() && j.parent == li) {
            let f = &model.links[fj.child];
            mprops += MassProperties::new(f.com, f.mass, f.inertia)
                .transform_by(&Pose::from_parts(fj.origin, fj.origin_rot));
        }
        mprops
    }

    fn add_robot(
        physics: &mut PhysicsWorld,
        model: &RobotModel,
        actuated: &[usize],
        joints: &[JointSpec],
        origin: Vector,
        cfg: &SimConfig,
    ) -> RobotHandles {
        let groups = InteractionGroups::new(GROUP_ROBOT, GROUP_GROUND, InteractionTestMode::And);
        let mut bodies = Vec::with_capacity(NUM_BODIES);
        let (mut feet, mut torso, mut limbs) = (Vec::new(), Vec::new(), Vec::new());
        let links: Vec<usize> =
            std::iter::once(0).chain(actuated.iter().map(|&j| model.joints[j].child)).collect();
        for (b, &li) in links.iter().enumerate() {
            let link = &model.links[li];
            let mprops = Self::merged_mass(model, li);
            let mut geoms: Vec<(Pose, &Shape, bool)> = link
                .geoms
                .iter()
                .map(|g| (Pose::from_parts(g.xyz, g.rot), &g.shape, false))
                .collect();
            for fj in model.joints.iter().filter(|j| j.axis.is_none() && j.parent == li) {
                let f = &model.links[fj.child];
                let at = Pose::from_parts(fj.origin, fj.origin_rot);
                for g in &f.geoms {
                    geoms.push((at * Pose::from_parts(g.xyz, g.rot), &g.shape, true));
                }
            }
            let rb = RigidBodyBuilder::dynamic()
                .translation(origin + Vector::new(0.0, 0.0, 0.4))
                .additional_mass_properties(mprops)
                .can_sleep(false);
            let h = physics.insert_body(rb);
            for (pose, shape, is_foot) in geoms {
                let c = collider_for(shape, pose, cfg.cylinders_as_capsules)
                    .density(0.0)
                    .friction(cfg.friction)
                    .collision_groups(groups);
                let ch = physics.insert_collider(c, Some(h));
                if is_foot {
                    feet.push(ch);
                } else if b == 0 {
                    torso.push(ch);
                } else {
                    limbs.push(ch);
                }
            }
            bodies.push(h);
        }
        let mut jh = Vec::with_capacity(NUM_JOINTS);
        for (j, spec) in joints.iter().enumerate() {
            let mut joint = RevoluteJointBuilder::new(spec.axis)
                .local_anchor1(spec.origin)
                .local_anchor2(Vector::ZERO)
                .limits([spec.lower, spec.upper])
                .contacts_enabled(false);
            if cfg.drive == Drive::Motor {
                joint = joint
                    .motor_model(MotorModel::ForceBased)
                    .motor_position(0.0, cfg.kp, cfg.kd)
                    .motor_max_force(spec.effort);
            }
            jh.push(physics.insert_impulse_joint(bodies[spec.parent], bodies[j + 1], joint));
        }
        RobotHandles {
            bodies: bodies.try_into().unwrap(),
            joints: jh.try_into().unwrap(),
            feet: feet.try_into().expect("four feet"),
            torso,
            limbs,
            origin,
        }
    }

    /// Sets every joint's PD target (and gains) of robot `r`.
    pub fn set_targets(
        &mut self,
        r: usize,
        q_des: &[f32; NUM_JOINTS],
        kp: &[f32; NUM_JOINTS],
        kd: &[f32; NUM_JOINTS],
        strength: f32,
    ) {
        self.set_command(r, q_des, &[0.0; NUM_JOINTS], &[0.0; NUM_JOINTS], kp, kd, strength);
    }

    /// The Lite3 drive's full law for robot `r`: τ = kp (q* - q) + kd (q̇* - q̇) + τ_ff.
    #[allow(clippy::too_many_arguments)]
    pub fn set_command(
        &mut self,
        r: usize,
        q_des: &[f32; NUM_JOINTS],
        dq_des: &[f32; NUM_JOINTS],
        tau_ff: &[f32; NUM_JOINTS],
        kp: &[f32; NUM_JOINTS],
        kd: &[f32; NUM_JOINTS],
        strength: f32,
    ) {
        self.targets[r] = PdTargets {
            q_des: *q_des,
            dq_des: *dq_des,
            tau_ff: *tau_ff,
            kp: *kp,
            kd: *kd,
            strength,
        };
        if self.cfg.drive != Drive::Motor {
            return;
        }
        for j in 0..NUM_JOINTS {
            let h = self.robots[r].joints[j];
            if let Some(joint) = self.physics.impulse_joints.get_mut(h, false) {
                joint.data.set_motor_position(JointAxis::AngX, q_des[j], kp[j], kd[j]);
                joint.data.set_motor_max_force(JointAxis::AngX, self.joints[j].effort * strength);
            }
        }
    }

    /// One physics step (with the "pd" drive: joint torques from the current state first).
    pub fn step_physics(&mut self) {
        if self.cfg.drive != Drive::Motor {
            for r in 0..self.robots.len() {
                self.apply_pd(r);
            }
        }
        self.physics.step();
    }

    /// The torques the PD drive applies to robot `r` in its current state.
    pub fn pd_torques(&self, r: usize) -> [f32; NUM_JOINTS] {
        let (q, dq) = self.joint_state(r);
        self.pd_torques_at(r, &q, &dq)
    }

    /// The torques the PD drive gives robot `r` at joint angles `q` and velocities `dq`.
    pub fn pd_torques_at(
        &self,
        r: usize,
        q: &[f32; NUM_JOINTS],
        dq: &[f32; NUM_JOINTS],
    ) -> [f32; NUM_JOINTS] {
        let d = &self.targets[r];
        std::array::from_fn(|j| {
            let lim = self.joints[j].effort * d.strength;
            (d.kp[j] * (d.q_des[j] - q[j]) + d.kd[j] * (d.dq_des[j] - dq[j]) + d.tau_ff[j])
                .clamp(-lim, lim)
        })
    }

    /// Robot `r`'s joint angles and velocities (what the drive reads every physics step).
    pub fn joint_state(&self, r: usize) -> ([f32; NUM_JOINTS], [f32; NUM_JOINTS]) {
        let rb = &self.physics.bodies;
        let h = &self.robots[r];
        let (mut q, mut dq) = ([0.0; NUM_JOINTS], [0.0; NUM_JOINTS]);
        for j in 0..NUM_JOINTS {
            let parent = &rb[h.bodies[self.joints[j].parent]];
            let child = &rb[h.bodies[j + 1]];
            let axis = self.joints[j].axis;
            q[j] = revolute_angle(parent.rotation(), child.rotation(), axis);
            dq[j] = (child.angvel() - parent.angvel()).dot(*parent.rotation() * axis);
        }
        (q, dq)
    }

    fn apply_pd(&mut self, r: usize) {
        let tau = self.pd_torques(r);
        let h = self.robots[r].bodies;
        let mut torque = [Vector::ZERO; NUM_BODIES];
        for j in 0..NUM_JOINTS {
            let parent = self.joints[j].parent;
            let t = (*self.physics.bodies[h[parent]].rotation() * self.joints[j].axis) * tau[j];
            torque[j + 1] += t;
            torque[parent] -= t;
        }
        // Untracked (vendor/README.md): marking 208 bodies modified every step made rapier
        // rebuild its joint assembly every step.
        for (b, t) in h.into_iter().zip(torque) {
            self.physics.bodies.set_user_torque_untracked(b, t);
        }
    }

    /// Reads robot `r`'s base and joint state.
    pub fn state(&self, r: usize) -> RobotState {
        let rb = &self.physics.bodies;
        let h = &self.robots[r];
        let torso = &rb[h.bodies[0]];
        let (q, dq) = self.joint_state(r);
        RobotState {
            pos: torso.translation(),
            rot: *torso.rotation(),
            linvel: torso.linvel(),
            angvel: torso.angvel(),
            q,
            dq,
        }
    }

    /// Places robot `r` with base pose (`pos`, `rot`), joint angles `q`, and base velocities.
    pub fn teleport(
        &mut self,
        r: usize,
        pos: Vector,
        rot: Rotation,
        q: &[f32; NUM_JOINTS],
        linvel: Vector,
        angvel: Vector,
    ) {
        let poses = self.forward_kinematics(Pose::from_parts(pos, rot), q);
        let h = self.robots[r].bodies;
        for (b, pose) in poses.iter().enumerate() {
            let body = &mut self.physics.bodies[h[b]];
            body.set_position(*pose, false);
            body.set_linvel(linvel, false);
            body.set_angvel(angvel, false);
            body.reset_forces(false);
            body.reset_torques(false);
        }
    }

    /// World pose of each of the 13 bodies for base pose `base` and joint angles `q`.
    pub fn forward_kinematics(&self, base: Pose, q: &[f32; NUM_JOINTS]) -> [Pose; NUM_BODIES] {
        let mut poses = [base; NUM_BODIES];
        for j in 0..NUM_JOINTS {
            let spec = &self.joints[j];
            let parent = poses[spec.parent];
            poses[j + 1] =
                parent * Pose::from_parts(spec.origin, Rotation::from_axis_angle(spec.axis, q[j]));
        }
        poses
    }

    /// Adds a fixed terrain box (centre, half extents) that robots collide with.
    pub fn add_box(&mut self, center: [f32; 3], half: [f32; 3]) -> ColliderHandle {
        let c = ColliderBuilder::cuboid(half[0], half[1], half[2])
            .translation(Vector::from(center))
            .friction(self.cfg.friction)
            .collision_groups(InteractionGroups::new(
                GROUP_GROUND,
                GROUP_ROBOT,
                InteractionTestMode::And,
            ));
        self.physics.insert_collider(c, Some(self.ground_body))
    }

    /// Whether robot collider `c` touches the ground or any terrain (robot colliders only
    /// interact with the terrain group, so any active contact is a terrain contact).
    pub fn touches_ground(&self, c: ColliderHandle) -> bool {
        self.physics.narrow_phase.contact_pairs_with(c).any(|p| p.has_any_active_contact())
    }

    /// The contact force of each terrain collider touching robot collider `c` over the last
    /// physics substep (world frame, N, on `c`; the normal impulses, friction left out).
    pub fn contact_forces(&self, c: ColliderHandle) -> impl Iterator<Item = Vector> + '_ {
        let dt = self.cfg.dt;
        self.physics
            .narrow_phase
            .contact_pairs_with(c)
            .filter(|p| p.has_any_active_contact())
            // The impulse pushes collider2 away from collider1.
            .map(
                move |p| if p.collider1 == c { -p.total_impulse() } else { p.total_impulse() } / dt,
            )
    }

    /// Adds a terrain grid: its boxes, and the ground half-space moved `pit_depth` below the
    /// floor (what a robot falls into at a gap).
    pub fn add_terrain(&mut self, t: &crate::terrain::Terrain) {
        self.set_ground_z(-t.cfg.pit_depth);
        for b in t.boxes() {
            self.add_box(b.center, b.half);
        }
    }

    /// Moves the ground half-space to height `z` (the terrain's floor slabs sit above it).
    pub fn set_ground_z(&mut self, z: f32) {
        self.physics.colliders[self.ground].set_translation_wrt_parent(Vector::new(0.0, 0.0, z));
    }

    /// Brings scene queries (ray casts) up to date with colliders added or moved since the
    /// last step, without integrating.
    pub fn refresh_queries(&mut self) {
        self.physics.detect_collisions(&(), &());
    }

    /// Robot `r`'s torso carries `payload` kg more (negative: less) with its centre of mass
    /// shifted by `com_shift` (body frame); the inertia scales with the mass.
    pub fn set_payload(&mut self, r: usize, payload: f32, com_shift: Vector) {
        let mut mp = self.torso_mprops;
        let m = mp.mass();
        mp.set_mass((m + payload).max(0.1 * m), true);
        mp.local_com += com_shift;
        self.physics.bodies[self.robots[r].bodies[0]].set_additional_mass_properties(mp, false);
    }

    /// Robot `r`'s friction coefficient against the terrain (its colliders multiply with the
    /// terrain's `sim.friction`).
    pub fn set_friction(&mut self, r: usize, friction: f32) {
        let h = &self.robots[r];
        for &c in h.feet.iter().chain(&h.torso).chain(&h.limbs) {
            let col = &mut self.physics.colliders[c];
            col.set_friction(friction);
            col.set_friction_combine_rule(CoefficientCombineRule::Multiply);
        }
    }

    /// Adds `dv` to robot `r`'s base linear velocity, joint rates unchanged: every body of
    /// the robot gets it, as a push sets a floating base's velocity in reduced coordinates
    /// (legged_gym, MuJoCo). Adding it to the torso alone made a push about half as strong
    /// (the torso is 5.6 of the robot's 11.9 kg, and the joints shared the momentum out),
    /// and kicked the legs (`gallop bench fidelity`, push and slide).
    pub fn push(&mut self, r: usize, dv: Vector) {
        for &b in &self.robots[r].bodies {
            let body = &mut self.physics.bodies[b];
            let v = body.linvel();
            body.set_linvel(v + dv, false);
        }
    }

    /// World positions of robot `r`'s four foot centres, from the body poses (valid right
    /// after a teleport, before the colliders are synchronised).
    pub fn feet_positions(&self, r: usize) -> [Vector; 4] {
        let h = &self.robots[r];
        std::array::from_fn(|k| {
            let c = &self.physics.colliders[h.feet[k]];
            let body = &self.physics.bodies[c.parent().expect("feet are attached")];
            (*body.position() * *c.position_wrt_parent().expect("feet are attached")).translation
        })
    }

    /// Robot `r`'s base pose.
    pub fn base_pose(&self, r: usize) -> Pose {
        *self.physics.bodies[self.robots[r].bodies[0]].position()
    }

    /// Robot `r`'s base linear velocity in its body frame (no joint readout).
    pub fn base_lin_vel_body(&self, r: usize) -> Vector {
        let torso = &self.physics.bodies[self.robots[r].bodies[0]];
        torso.rotation().inverse() * torso.linvel()
    }
}

/// Angle of a revolute joint about `axis` (in the parent frame) from the two body rotations.
pub fn revolute_angle(parent: &Rotation, child: &Rotation, axis: Vector) -> f32 {
    let rel = parent.inverse() * *child;
    let rel = if rel.w < 0.0 { -rel } else { rel };
    let s = Vector::new(rel.x, rel.y, rel.z).dot(axis);
    2.0 * atan2_half_plane(s, rel.w)
}

/// atan2(y, x) for x >= 0 (Cephes' `atanf` after the division): within 2e-7 rad of libm's, and
/// inlined, where libm's `atan2f` call showed in the physics step's profile (every joint,
/// every step).
fn atan2_half_plane(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, FRAC_PI_4};
    debug_assert!(x >= 0.0 || x.is_nan());
    if x == 0.0 {
        return if y == 0.0 { 0.0 } else { FRAC_PI_2.copysign(y) };
    }
    let t = (y / x).abs();
    // Reduce to |t| <= tan(pi/8): atan t = pi/2 - atan(1/t) = pi/4 + atan((t - 1)/(t + 1)).
    let (base, t) = if t > 2.414_213_6 {
        (FRAC_PI_2, -1.0 / t)
    } else if t > 0.414_213_57 {
        (FRAC_PI_4, (t - 1.0) / (t + 1.0))
    } else {
        (0.0, t)
    };
    let z = t * t;
    let p =
        (((8.053_744_5e-2 * z - 1.387_768_6e-1) * z + 1.997_771_1e-1) * z - 3.333_295e-1) * z * t
            + t;
    (base + p).copysign(y)
}

#[cfg(test)]
mod tests;
