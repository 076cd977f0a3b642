use super::*;

/// The Lite3's default joint pose, every leg at (HipX 0, HipY -0.65, Knee 1.3).
const STAND: [f32; NUM_JOINTS] =
    [0.0, -0.65, 1.3, 0.0, -0.65, 1.3, 0.0, -0.65, 1.3, 0.0, -0.65, 1.3];

#[test]
fn atan2_half_plane_matches_libm() {
    let mut worst = 0.0f32;
    for i in 0..=2000 {
        // The unit half circle (what a joint's half-angle quaternion gives), then far-off radii.
        let a = -std::f32::consts::FRAC_PI_2 + std::f32::consts::PI * i as f32 / 2000.0;
        for r in [1.0f32, 1e-6, 3.0e4] {
            let (y, x) = (r * a.sin(), (r * a.cos()).max(0.0));
            worst = worst.max((atan2_half_plane(y, x) - y.atan2(x)).abs());
        }
    }
    assert!(worst < 2e-7, "max error {worst}");
    assert_eq!(atan2_half_plane(0.0, 0.0), 0.0);
    assert_eq!(atan2_half_plane(-1.0, 0.0), -std::f32::consts::FRAC_PI_2);
    assert_eq!(atan2_half_plane(2.0, 0.0), std::f32::consts::FRAC_PI_2);
    assert!(atan2_half_plane(f32::NAN, 1.0).is_nan());
}

#[test]
fn the_solver_keys_reach_rapier() {
    let cfg = SimConfig {
        solver_iterations: 3,
        pgs_iterations: 3,
        ground_contact_hz: 90.0,
        stabilization_iterations: 0,
        warmstart_joints: true,
        ..SimConfig::default()
    };
    let p = &World::new(&RobotModel::lite3(), 1, &cfg).physics.integration_parameters;
    assert_eq!(
        (
            p.num_solver_iterations,
            p.num_internal_pgs_iterations,
            p.num_internal_stabilization_iterations
        ),
        (3, 3, 0)
    );
    assert_eq!(p.static_contact_softness.natural_frequency, 90.0);
    assert!(p.warmstart_joints);
    // The defaults are rapier's own for what the presets do not set.
    let d = rapier3d::dynamics::IntegrationParameters::default();
    let p =
        &World::new(&RobotModel::lite3(), 1, &SimConfig::default()).physics.integration_parameters;
    assert_eq!(
        p.static_contact_softness.natural_frequency,
        d.static_contact_softness.natural_frequency
    );
    assert_eq!(
        (p.num_internal_stabilization_iterations, p.warmstart_joints),
        (d.num_internal_stabilization_iterations, d.warmstart_joints)
    );
}

#[test]
fn a_push_adds_its_velocity_to_the_whole_robot() {
    let model = RobotModel::lite3();
    let mut w = World::new(&model, 1, &SimConfig::default());
    w.teleport(
        0,
        Vector::new(0.0, 0.0, 1.0),
        Rotation::IDENTITY,
        &STAND,
        Vector::new(0.2, 0.0, 0.0),
        Vector::ZERO,
    );
    let momentum = |w: &World| {
        w.robots[0]
            .bodies
            .iter()
            .map(|&b| w.physics.bodies[b].linvel() * w.physics.bodies[b].mass())
            .fold(Vector::ZERO, |a, b| a + b)
    };
    let mass: f32 = w.robots[0].bodies.iter().map(|&b| w.physics.bodies[b].mass()).sum();
    let before = momentum(&w);
    w.push(0, Vector::new(0.0, 0.8, 0.0));
    let gained = momentum(&w) - before;
    // The robot's momentum grows by its whole mass times the push (a torso-only push gave
    // 5.6 of the 11.9 kg), and its base moves at the pushed velocity.
    assert!((gained.y - 0.8 * mass).abs() < 1e-3, "gained {gained:?}, mass {mass}");
    assert!(gained.x.abs() < 1e-4 && gained.z.abs() < 1e-4);
    let v = w.state(0).linvel;
    assert!((v.x - 0.2).abs() < 1e-5 && (v.y - 0.8).abs() < 1e-5, "{v:?}");
    // Joint rates unchanged: the push moves the robot, not its legs against each other.
    assert!(w.state(0).dq.iter().all(|d| d.abs() < 1e-4));
}

#[test]
fn standing_robot_holds_pose_and_reads_joints() {
    let model = RobotModel::lite3();
    let cfg = SimConfig::default();
    let mut w = World::new(&model, 1, &cfg);
    w.teleport(
        0,
        Vector::new(0.0, 0.0, 0.36),
        Rotation::IDENTITY,
        &STAND,
        Vector::ZERO,
        Vector::ZERO,
    );
    let s = w.state(0);
    for j in 0..12 {
        assert!((s.q[j] - STAND[j]).abs() < 1e-4, "joint {j}: {} vs {}", s.q[j], STAND[j]);
    }
    w.set_targets(0, &STAND, &[30.0; 12], &[1.0; 12], 1.0);
    for _ in 0..400 {
        w.step_physics();
    }
    let s = w.state(0);
    // Stands: base above 0.28 m (nominal 0.35 m; kp 30 lets the knees give ~0.1-0.25 rad
    // under the weight), level, joints near the targets.
    assert!(s.pos.z > 0.28 && s.pos.z < 0.40, "base z {}", s.pos.z);
    let g = gallop_proto::obs::gravity_in_body([s.rot.x, s.rot.y, s.rot.z, s.rot.w]);
    assert!(g[2] < -0.95, "tilted: {g:?}");
    for j in 0..12 {
        assert!(
            (s.q[j] - STAND[j]).abs() < 0.3,
            "joint {j}: {:?} vs {:?} (z {})",
            s.q,
            STAND,
            s.pos.z
        );
    }
    for f in w.robots[0].feet {
        assert!(w.touches_ground(f));
    }
    // The feet carry the robot: their contact forces add up to its weight, pointing up.
    let total: Vector = w.robots[0].feet.iter().flat_map(|&f| w.contact_forces(f)).sum();
    let weight = model.total_mass() * 9.81;
    assert!((total.z - weight).abs() < 0.15 * weight, "feet carry {total:?}, weight {weight}");
    assert!(total.x.hypot(total.y) < 0.1 * weight, "{total:?}");
    assert_eq!(w.contact_forces(w.robots[0].torso[0]).count(), 0);
}

/// The vendored rapier skips a pair of the ground half-space and a collider far above it
/// (vendor/README.md, patch 3): a torso that was far from the ground must still get its
/// contact the moment the ground comes within the prediction distance, and lose it again.
#[test]
fn a_limb_far_above_the_ground_gets_its_contact_when_the_ground_comes_near() {
    let cfg = SimConfig::default();
    let mut w = World::new(&RobotModel::lite3(), 1, &cfg);
    w.teleport(
        0,
        Vector::new(0.0, 0.0, 1.0),
        Rotation::IDENTITY,
        &STAND,
        Vector::ZERO,
        Vector::ZERO,
    );
    w.refresh_queries(); // moves the colliders onto the teleported bodies
    let torso = w.robots[0].torso[0];
    let bottom = w.physics.colliders[torso].compute_aabb().mins.z;
    assert!(bottom > 0.8, "the torso's bottom at {bottom} m");
    let touches_at = |w: &mut World, z: f32| {
        w.set_ground_z(z);
        w.refresh_queries();
        w.touches_ground(torso)
    };
    for _ in 0..2 {
        assert!(!touches_at(&mut w, 0.0), "1 m above the ground");
        // Twice the prediction distance below: still no contact.
        assert!(!touches_at(&mut w, bottom - 2.0 * cfg.prediction_distance));
        // Half of it below: a predicted contact.
        assert!(
            touches_at(&mut w, bottom - 0.5 * cfg.prediction_distance),
            "ground {} m below the torso",
            0.5 * cfg.prediction_distance
        );
        assert!(touches_at(&mut w, bottom + 0.01), "torso 1 cm into the ground");
    }
    assert!(!touches_at(&mut w, 0.0), "contact lost when the ground goes back");
}

#[test]
fn the_broad_phase_pairs_the_ground_only_with_colliders_near_it() {
    // rapier patch 4 (vendor/README.md): the ground half-space's broad-phase box ends at
    // its plane, so a standing robot's torso, hips and thighs get no pair with it.
    let cfg = SimConfig::default();
    let mut w = World::new(&RobotModel::lite3(), 1, &cfg);
    let ground_pairs = |w: &World| w.physics.narrow_phase.contact_pairs_with(w.ground).count();
    w.teleport(
        0,
        Vector::new(0.0, 0.0, 1.0),
        Rotation::IDENTITY,
        &STAND,
        Vector::ZERO,
        Vector::ZERO,
    );
    w.refresh_queries();
    assert_eq!(ground_pairs(&w), 0, "a robot 1 m up is paired with the ground");
    w.teleport(
        0,
        Vector::new(0.0, 0.0, 0.32),
        Rotation::IDENTITY,
        &STAND,
        Vector::ZERO,
        Vector::ZERO,
    );
    w.set_targets(0, &STAND, &[cfg.kp; NUM_JOINTS], &[cfg.kd; NUM_JOINTS], 1.0);
    for _ in 0..200 {
        w.step_physics();
    }
    let colliders = w.robots[0].torso.len() + w.robots[0].limbs.len() + w.robots[0].feet.len();
    let paired = ground_pairs(&w);
    assert!(w.robots[0].feet.iter().all(|&f| w.touches_ground(f)), "a foot in the air");
    assert!(
        paired >= 4 && paired < colliders / 2,
        "{paired} of {colliders} colliders paired with the ground"
    );
    // Moving the plane up to the torso pairs it again, as the broad phase is told.
    let torso = w.robots[0].torso[0];
    w.set_ground_z(w.physics.colliders[torso].compute_aabb().mins.z + 0.01);
    w.refresh_queries();
    assert!(w.touches_ground(torso), "the torso missed the raised ground");
}
