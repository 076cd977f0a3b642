use super::*;
use crate::terrain::TerrainConfig;

fn env(n: usize) -> VecEnv {
    let cfg = EnvConfig { num_envs: n, ..Default::default() };
    VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 7)
}

#[test]
fn shapes_and_zero_action_stands() {
    let mut e = env(3);
    let o = e.observe();
    assert_eq!(o.obs.len(), 3 * POLICY_OBS_DIM);
    assert_eq!(o.privileged.len(), 3 * PRIVILEGED_OBS_DIM);
    let mut falls = 0;
    for _ in 0..100 {
        let s = e.step(&[0.0; 36]);
        assert!(s.obs.iter().chain(&s.privileged).all(|x| x.is_finite()));
        falls += s.dones.iter().zip(&s.timeouts).filter(|(d, t)| **d == 1 && **t == 0).count();
    }
    assert_eq!(falls, 0, "holding the default pose must not fall");
    let log = e.take_log();
    assert_eq!(log.steps, 300);
    assert!(log.reward_terms.contains_key("tracking_lin_vel"));
    eprintln!("zero-action log {:?}", log.reward_terms);
}

#[test]
fn wild_actions_terminate_and_reset() {
    let mut e = env(2);
    let mut ended = 0;
    for k in 0..300 {
        let a: Vec<f32> = (0..24).map(|j| if (k / 10 + j) % 2 == 0 { 8.0 } else { -8.0 }).collect();
        let s = e.step(&a);
        ended += s.dones.iter().map(|&d| d as usize).sum::<usize>();
    }
    assert!(ended > 0, "flailing should end an episode");
    assert!(e.take_log().episodes as usize == ended);
}

/// A terrain grid of `types` (by name) with `levels` levels.
fn grid(types: &[&str], levels: usize) -> TerrainConfig {
    TerrainConfig {
        enabled: true,
        types: types.iter().map(|s| s.parse().unwrap()).collect(),
        num_levels: levels,
        ..Default::default()
    }
}

fn terrain_env(types: &[&str], n: usize, sensors: bool) -> VecEnv {
    let mut cfg = EnvConfig { num_envs: n, ..Default::default() };
    cfg.terrain = TerrainConfig { start_level_max: 2, ..grid(types, 5) };
    cfg.sensors.enabled = sensors;
    VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 11)
}

#[test]
fn robot_that_crosses_is_promoted_one_that_falls_is_demoted() {
    let mut e = terrain_env(&["stairs_up"], 2, false);
    for r in 0..2 {
        e.set_level(r, 2);
        e.reset(r);
    }
    let tile = e.terrain().unwrap().tile(2, 0).clone();
    // Robot 0 has walked across the obstacle and stands past the goal when time runs out.
    let q = e.default_q;
    let top = tile
        .boxes
        .iter()
        .filter(|b| b.x_range()[0] - tile.origin[0] > tile.goal_x - 0.01)
        .map(|b| b.top())
        .fold(0.0, f32::max);
    let past = Vector::new(tile.origin[0] + tile.goal_x + 0.3, tile.origin[1] + 2.0, top + 0.34);
    let yaw = Rotation::from_rotation_z(e.slots[0].heading.unwrap());
    e.world.teleport(0, past, yaw, &q, Vector::ZERO, Vector::ZERO);
    e.slots[0].step = e.max_steps - 1;
    // Robot 1 falls over at the start.
    let start = e.slots[1].start;
    e.world.teleport(1, start, Rotation::from_rotation_x(3.0), &q, Vector::ZERO, Vector::ZERO);
    let out = e.step(&[0.0; 24]);
    assert_eq!((out.dones[0], out.timeouts[0]), (1, 1));
    assert_eq!((out.dones[1], out.timeouts[1]), (1, 0));
    assert_eq!(e.tile_of(0), (0, 3), "crossed: promoted");
    assert_eq!(e.tile_of(1), (0, 1), "fell: demoted");
    let log = e.take_log();
    assert_eq!(log.curriculum.get("promoted"), Some(&1));
    assert_eq!(log.curriculum.get("stairs_up.demoted"), Some(&1));
    assert!(log.level_steps["stairs_up"] == 2);
    // Past the top level: a random level.
    e.set_level(0, 4);
    e.update_curriculum(0, false);
    assert!(e.tile_of(0).1 < 5);
}

#[test]
fn skill_commands_point_across_the_obstacle() {
    let mut e = terrain_env(&["stairs_up", "overhang", "gap", "flat"], 16, false);
    let mut lateral = 0;
    for _ in 0..3 {
        for r in 0..16 {
            e.reset(r);
            let s = &e.slots[r];
            let kind = &e.cfg.terrain.types[s.column];
            let st = e.world.state(r);
            let fwd = st.rot * Vector::X;
            let yaw = fwd.y.atan2(fwd.x);
            let (c, sn) = (yaw.cos(), yaw.sin());
            let world =
                [s.command[0] * c - s.command[1] * sn, s.command[0] * sn + s.command[1] * c];
            match kind.as_str() {
                "flat" => assert!(s.heading.is_none()),
                _ => {
                    let speed = (world[0].powi(2) + world[1].powi(2)).sqrt();
                    assert!(
                        world[0] > 0.9 * speed && speed > 0.2,
                        "{kind}: command {:?} at yaw {yaw} goes {world:?}",
                        s.command
                    );
                    if kind.as_str() == "gap" {
                        assert!(s.command[0] > 0.0 && s.command[1] == 0.0, "jumps are forward");
                    }
                    lateral += (s.command[1] != 0.0) as usize;
                }
            }
        }
    }
    assert!(lateral > 0, "stairs and crawl get lateral commands too");
}

#[test]
fn sensors_ride_along_at_ten_hertz() {
    let mut e = terrain_env(&["platform"], 2, true);
    let (h, w) = (24, 32);
    let mut ids = Vec::new();
    for _ in 0..12 {
        let out = e.step(&[0.0; 24]);
        assert_eq!(out.foot.len(), 2 * 36);
        assert!(out.foot.iter().all(|x| x.is_finite()));
        for r in 0..2 {
            let (id, depth) = e.depth_frame(r).unwrap();
            assert_eq!(id, out.depth_ids[r]);
            assert_eq!(depth.len(), h * w);
            let (cid, cube) = e.cube_frame(r).unwrap();
            assert_eq!(cid, out.cube_ids[r]);
            assert_eq!(cube.len(), 5 * 24 * 24);
            assert!(depth.iter().chain(cube).all(|x| x.is_finite()));
        }
        ids.push(out.depth_ids[0]);
    }
    let changes = ids.windows(2).filter(|p| p[0] != p[1]).count();
    assert!((1..=3).contains(&changes), "a new frame every 5 policy steps: {ids:?}");
    // Standing on the floor: the feet see the ground just below.
    let out = e.observe();
    assert!(out.foot[..36].iter().filter(|&&d| d < 0.1).count() > 18, "{:?}", &out.foot[..36]);
}

#[test]
fn domain_randomisation_stays_stable() {
    let mut cfg = EnvConfig { num_envs: 4, ..Default::default() };
    cfg.domain_rand.enabled = true;
    cfg.domain_rand.push_interval_s = 0.2;
    let mut e = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 5);
    let delays: Vec<u32> = e.slots.iter().map(|s| s.dynamics.delay).collect();
    let most = (0.015 / SimConfig::default().dt).round() as u32;
    assert!(delays.iter().all(|&d| d <= most), "0-15 ms is 0-{most} physics steps: {delays:?}");
    let kps: Vec<f32> = e.slots.iter().map(|s| s.dynamics.kp).collect();
    assert!(
        kps.iter().all(|&k| (27.0..=33.0).contains(&k)) && kps.windows(2).any(|p| p[0] != p[1]),
        "{kps:?}"
    );
    for _ in 0..50 {
        let out = e.step(&[0.0; 48]);
        assert!(out.obs.iter().all(|x| x.is_finite()));
    }
}

#[test]
fn ray_backends_agree_on_the_grid() {
    let e = terrain_env(&["stairs_down", "gap", "overhang", "rough", "platform"], 2, true);
    let (bvh, pipeline) = (e.ray_scene(), RayScene::pipeline(&e.world.physics));
    let mut rng = StdRng::seed_from_u64(9);
    let (mut diff, mut into_holes) = (0, 0);
    for _ in 0..20_000 {
        // Origins over the tiles (some inside pits and gaps), directions anywhere.
        let o = Vector::new(
            rng.random_range(-1.0..42.0),
            rng.random_range(-1.0..21.0),
            rng.random_range(-1.0..1.5),
        );
        let d = Vector::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let ray = rapier3d::prelude::Ray::new(o, d);
        let (a, b) = (bvh.cast(&ray, 3.0), pipeline.cast(&ray, 3.0));
        diff += ((a - b).abs() > 1e-3) as usize;
        into_holes += (a < 3.0 && o.z + d.z * a < -0.01) as usize;
    }
    assert!(into_holes > 100, "the sample reaches below the floor: {into_holes}");
    assert_eq!(diff, 0, "the terrain BVH and rapier's query pipeline disagree");

    // Bundles (what the sensors cast) give the times of the rays one by one: coherent
    // fans like a camera's, scattered rays, and straight-down rays like the feet's, some
    // of them starting inside boxes, in pits or exactly on a box face.
    let (mut worst, mut hits) = (0.0f32, 0);
    for b in 0..300 {
        let o = Vector::new(
            rng.random_range(-1.0..42.0),
            rng.random_range(-1.0..21.0),
            rng.random_range(-1.0..1.5),
        );
        let mean = Vector::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..0.5),
        );
        let n = rng.random_range(1..150);
        let mut rays = sensors::Rays::default();
        for k in 0..n {
            let jitter = if b % 3 == 0 { 1.0 } else { 0.2 };
            let d = mean
                + Vector::new(
                    rng.random_range(-jitter..jitter),
                    rng.random_range(-jitter..jitter),
                    rng.random_range(-jitter..jitter),
                );
            match b % 5 {
                4 => rays.push(o + Vector::new(0.05 * k as f32, 0.0, 0.0), -Vector::Z),
                3 => rays.push(Vector::new(o.x, o.y, 0.0), d),
                _ => rays.push(o, d),
            }
        }
        let mut got = vec![0.0; n];
        bvh.cast_bundle(&rays, 3.0, &mut got);
        for (i, &t) in got.iter().enumerate() {
            let want = bvh.cast(&rays.get(i), 3.0);
            worst = worst.max((t - want).abs());
            hits += (want < 3.0) as usize;
        }
    }
    assert!(hits > 5_000, "the bundles hit things: {hits}");
    assert!(worst < 1e-4, "a bundle's times differ from the single rays' by {worst}");
}

#[test]
fn robots_start_on_the_levels_a_run_left_them_at() {
    let mut e = terrain_env(&["stairs_up", "gap"], 40, false);
    // Where a run's robots were: stairs all on level 4, gaps split between 1 and 3; the step
    // logs the same counts back.
    let counts = std::collections::BTreeMap::from([
        ("stairs_up".to_string(), vec![0, 0, 0, 0, 50]),
        ("gap".to_string(), vec![0, 10, 0, 10]),
    ]);
    e.start_levels(&counts);
    let (mut stairs, mut gap) = (Vec::new(), Vec::new());
    for r in 0..40 {
        let (column, level) = e.tile_of(r);
        if column == 0 { stairs.push(level) } else { gap.push(level) }
    }
    assert!(stairs.iter().all(|&l| l == 4), "{stairs:?}");
    assert!(gap.iter().all(|&l| l == 1 || l == 3), "{gap:?}");
    assert!(gap.contains(&1) && gap.contains(&3), "{gap:?}");
    e.step(&[0.0; 40 * 12]);
    let log = e.take_log();
    assert_eq!(log.level_counts["stairs_up"], vec![0, 0, 0, 0, 20]);
    assert_eq!(log.level_counts["gap"].iter().sum::<u64>(), 20);
    // A robot placed from the counts is where its spawn is, and every robot still
    // times out at a different step.
    let (_, level) = e.tile_of(0);
    let spawn = e.terrain().unwrap().tile(level, 0).spawn(&e.cfg.terrain);
    assert!((e.world.base_pose(0).translation.x - spawn[0]).abs() < 0.5);
    let steps: std::collections::BTreeSet<u32> = e.slots.iter().map(|s| s.step).collect();
    assert!(steps.len() > 10, "time-outs spread: {steps:?}");
}

#[test]
fn the_terrain_scan_comes_with_every_step() {
    let mut cfg = EnvConfig { num_envs: 3, ..Default::default() };
    cfg.terrain = TerrainConfig {
        enabled: true,
        types: vec![TerrainKind::Platform],
        num_levels: 2,
        start_level_max: 1,
        ..Default::default()
    };
    cfg.scan.enabled = true;
    let d = cfg.scan.len();
    let mut e = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 3);
    assert_eq!(e.observe().scan.len(), 3 * d);
    for _ in 0..5 {
        let s = e.step(&[0.0; 36]);
        assert_eq!(s.scan.len(), 3 * d);
        assert!(s.scan.iter().all(|v| v.is_finite()));
    }
    // Standing at the spawn, the base is ~0.3 m over the floor, and nothing overhead.
    let s = e.terrain_scan(0);
    let g = cfg.scan.grid_len();
    let here = (cfg.scan.points[0] / 2) * cfg.scan.points[1] + cfg.scan.points[1] / 2;
    assert!((-0.4..-0.2).contains(&s[here]), "{}", s[here]);
    assert!(s[g + here] > 0.9);
    // With the base velocity, the scan ends with the v_t the critic reads.
    cfg.scan.base_velocity = true;
    let d = cfg.scan.len();
    let mut e = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 3);
    let mut moved = false;
    for _ in 0..20 {
        let s = e.step(&[0.3; 36]);
        for r in 0..3 {
            let v = &s.scan[(r + 1) * d - 3..(r + 1) * d];
            let p = &s.privileged[(r + 1) * PRIVILEGED_OBS_DIM - 3..(r + 1) * PRIVILEGED_OBS_DIM];
            assert_eq!(v, p, "robot {r}");
            moved |= v.iter().any(|x| x.abs() > 1e-3);
        }
    }
    assert!(moved, "the robots moved: the values are not all zero");
    // Off: no values, no cost.
    let plain = terrain_env(&["platform"], 2, false);
    assert!(plain.observe().scan.is_empty());
}

#[test]
fn a_mirrored_robot_observes_the_mirrored_frame() {
    use gallop_proto::mirror::Mirror;
    let mut e = env(2);
    let q0 = e.default_q;
    let mut q = q0;
    for (j, v) in q.iter_mut().enumerate() {
        *v += [0.12, -0.2, 0.15, -0.05, 0.1, -0.1, 0.08, 0.05, 0.2, -0.1, -0.15, 0.05][j];
    }
    let m = Mirror::joints();
    let mq: [f32; 12] =
        std::array::from_fn(|j| q0[j] + m.sign[j] * (q[m.index[j]] - q0[m.index[j]]));
    let (roll, yaw) = (0.1f32, 0.3f32);
    let rot = |r: f32, y: f32| Rotation::from_rotation_z(y) * Rotation::from_rotation_x(r);
    let p0 = e.world.robots[0].origin + Vector::new(0.0, 0.0, 0.4);
    let p1 = e.world.robots[1].origin + Vector::new(0.0, 0.0, 0.4);
    e.place(0, p0, rot(roll, yaw), &q);
    e.place(1, p1, rot(-roll, -yaw), &mq);
    e.set_command(0, [0.5, 0.3, 0.4]);
    e.set_command(1, [0.5, -0.3, -0.4]);
    let a: Vec<f32> = (0..12).map(|j| ((j * 7 % 5) as f32 - 2.0) * 0.3).collect();
    let mut both = a.clone();
    both.extend(m.apply(&a));
    let out = e.step(&both);
    let frame =
        |r: usize| out.obs[(r + 1) * POLICY_OBS_DIM - 45..(r + 1) * POLICY_OBS_DIM].to_vec();
    // The contact solver visits the two robots' contacts in different orders, so the two
    // physics steps agree to a few thousandths, not exactly; a wrong sign or a wrong leg
    // would be off by tenths (as the identity is).
    let worst = |m: &Mirror| {
        let mirrored = m.apply(&frame(0));
        mirrored.iter().zip(frame(1)).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max)
    };
    assert!(worst(&Mirror::frame()) < 1e-2, "{}", worst(&Mirror::frame()));
    assert!(worst(&Mirror::identity(45)) > 0.1);
    let v = |r: usize| {
        out.privileged[(r + 1) * PRIVILEGED_OBS_DIM - 3..(r + 1) * PRIVILEGED_OBS_DIM].to_vec()
    };
    let mv = Mirror::privileged().apply(&out.privileged[..PRIVILEGED_OBS_DIM]);
    assert!(mv[45..].iter().zip(v(1)).all(|(x, y)| (x - y).abs() < 1e-2), "{mv:?} {:?}", v(1));
}

#[test]
fn feet_clearance_costs_moving_feet_and_nothing_when_off() {
    let mut cfg = EnvConfig { num_envs: 2, ..Default::default() };
    cfg.rewards.feet_clearance = -1.0;
    let mut on = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 7);
    let mut off = env(2);
    for k in 0..40 {
        let a: Vec<f32> = (0..24).map(|j| if (k / 5 + j) % 2 == 0 { 1.5 } else { -1.5 }).collect();
        on.step(&a);
        off.step(&a);
    }
    assert!(on.take_log().reward_terms["feet_clearance"] < 0.0);
    assert_eq!(off.take_log().reward_terms["feet_clearance"], 0.0);
}

#[test]
fn a_foot_pressed_into_a_wall_stumbles_and_standing_feet_do_not() {
    let mut cfg = EnvConfig { num_envs: 1, ..Default::default() };
    cfg.rewards.feet_stumble = -1.0;
    let mut e = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 7);
    let hold = [0.0; 12];
    for _ in 0..50 {
        e.step(&hold);
    }
    e.take_log();
    for _ in 0..10 {
        e.step(&hold);
    }
    assert_eq!(e.take_log().reward_terms["feet_stumble"], 0.0, "standing feet push down");
    // A wall whose face cuts 5 mm into the front-left foot: the contact pushes it back.
    let f = e.world.feet_positions(0)[0];
    let face = f.x + 0.022 - 0.005;
    e.world.add_box([face + 0.1, f.y, 0.1], [0.1, 0.05, 0.1]);
    e.world.refresh_queries();
    e.step(&hold);
    let log = e.take_log();
    assert!(log.reward_terms["feet_stumble"] < 0.0, "{:?}", log.reward_terms);
}

#[test]
fn jump_tiles_take_the_jump_reward_weights() {
    let mut cfg = EnvConfig { num_envs: 8, ..Default::default() };
    cfg.terrain = grid(&["platform", "stairs_up"], 3);
    cfg.rewards.feet_gait = 0.5;
    cfg.skills.jump_rewards.feet_gait = Some(0.0);
    let mut e = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 3);
    e.step(&[0.0; 96]);
    let gait = TERM_NAMES.iter().position(|t| *t == "feet_gait").unwrap();
    for r in 0..8 {
        let kind = e.cfg.terrain.types[e.slots[r].column];
        let term = e.slots[r].terms[gait];
        match kind {
            TerrainKind::Platform => assert_eq!(term, 0.0, "robot {r} on a platform"),
            _ => assert!(term > 0.0, "robot {r} on {kind}: the trot term pays"),
        }
    }
}

#[test]
fn the_approach_to_an_obstacle_varies_within_its_jitter() {
    let mut cfg = EnvConfig { num_envs: 4, ..Default::default() };
    cfg.terrain = grid(&["gap", "stairs_up"], 2);
    cfg.skills.approach_jitter = 0.4;
    cfg.validate().unwrap();
    let mut e = VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 5);
    let spawn = cfg.terrain.spawn_x;
    let (mut lo, mut hi) = (f32::MAX, f32::MIN);
    for _ in 0..20 {
        for r in 0..4 {
            e.reset(r);
            let (column, level) = e.tile_of(r);
            let x = e.slots[r].start.x - e.terrain().unwrap().tile(level, column).origin[0];
            assert!((x - spawn).abs() <= 0.4 + 1e-4, "start {x}");
            (lo, hi) = (lo.min(x), hi.max(x));
        }
    }
    assert!(hi - lo > 0.5, "approach from {lo} to {hi}");
    cfg.skills.approach_jitter = 0.7;
    let err = cfg.validate().unwrap_err();
    assert!(err.contains("env.skills.approach_jitter"), "{err}");
}
