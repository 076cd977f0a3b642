//! `gallop bench sim`: Lite3 env-steps/s per core, side by side with MuJoCo in one run.
//!
//! Both sides load `configs/robots/lite3.urdf`, use the same dt, decimation, PD gains and
//! torque limits, the same collision shapes (the URDF cylinders as capsules on both sides
//! when `sim.cylinders_as_capsules` is on), the same terrain (flat ground, then a box-stairs tile), the same number
//! of robots, and run on one core. The MuJoCo peer (`bench/mujoco_peer.py`) runs from a
//! venv the bench creates on first use (`target/bench-venv`, PyPI `mujoco`).
//!
//! Then sensing: the same robots on the curriculum terrain grid, physics only next to all
//! sensors on (front depth camera at 10 Hz, cube map at 10 Hz, foot depth every step), and
//! ray-cast throughput on that scene next to MuJoCo's `mj_multiRay` casting the same ray
//! bundles against the same boxes, with the hit distances compared.
use super::peer::{self, median};
use anyhow::Result;
use gallop_sim::env::{EnvConfig, VecEnv};
use gallop_sim::robot::RobotModel;
use gallop_sim::sensors::{self, CameraRig, RayScene, Rays};
use gallop_sim::sim::SimConfig;
use rapier3d::math::Vector;
use std::path::Path;
use std::time::Instant;

/// The box-stairs tile: 8 steps of 0.10 m rise and 0.30 m run, in front of each robot.
pub fn stairs_boxes(origin_x: f32, origin_y: f32) -> Vec<[f32; 6]> {
    (0..8)
        .map(|k| {
            let h = 0.10 * (k as f32 + 1.0);
            [origin_x + 0.5 + 0.3 * k as f32 + 0.15, origin_y, h / 2.0, 0.15, 0.6, h / 2.0]
        })
        .collect()
}

/// Gallop's env-steps/s with `sim`'s physics, `robots` robots, flat or box-stairs.
pub(crate) fn rust_side(sim: &SimConfig, robots: usize, steps: usize, stairs: bool) -> f64 {
    // 5 m between robots: each robot's 2.9 m staircase stays clear of its neighbours.
    let sim = SimConfig { spacing: 5.0, ..sim.clone() };
    let cfg = EnvConfig { num_envs: robots, episode_length_s: 1e6, ..Default::default() };
    let mut env = VecEnv::new(&RobotModel::lite3(), &sim, &cfg, 0);
    if stairs {
        let origins: Vec<_> = env.world.robots.iter().map(|r| r.origin).collect();
        for o in origins {
            for b in stairs_boxes(o.x, o.y) {
                env.world.add_box([b[0], b[1], b[2]], [b[3], b[4], b[5]]);
            }
        }
    }
    random_steps(&mut env, steps)
}

/// Steps `env` with small random actions; env-steps per second.
fn random_steps(env: &mut VecEnv, steps: usize) -> f64 {
    let robots = env.num_envs();
    let mut rng = 0x2545_F491u32;
    let mut a = vec![0.0f32; robots * 12];
    let t0 = Instant::now();
    for _ in 0..steps {
        for x in a.iter_mut() {
            rng ^= rng << 13;
            rng ^= rng >> 17;
            rng ^= rng << 5;
            *x = 0.2 * ((rng as f32 / u32::MAX as f32) * 2.0 - 1.0);
        }
        env.step(&a);
    }
    (steps * robots) as f64 / t0.elapsed().as_secs_f64()
}

/// Robots on the default curriculum grid, with or without the sensors.
fn terrain_env(robots: usize, sensing: bool, depth: [usize; 2]) -> VecEnv {
    let mut cfg = EnvConfig { num_envs: robots, episode_length_s: 1e6, ..Default::default() };
    cfg.terrain.enabled = true;
    cfg.sensors.enabled = sensing;
    cfg.sensors.depth.resolution = depth;
    VecEnv::new(&RobotModel::lite3(), &SimConfig::default(), &cfg, 0)
}

/// One origin and its unit ray directions.
type Bundle = (Vector, Vec<Vector>);

/// Per robot: the nominal depth camera and the five cube faces, as the sensors cast them.
fn ray_bundles(env: &VecEnv) -> Vec<Bundle> {
    let cfg = &env.cfg.sensors;
    let cam = CameraRig::nominal(&cfg.depth);
    let cube = sensors::cube_pinhole(&cfg.cube);
    let mut out = Vec::new();
    for r in 0..env.num_envs() {
        let base = env.world.base_pose(r);
        let frame = base * cam.mount;
        let fwd = base.rotation * Vector::X;
        let frames = std::iter::once((frame, cam.pinhole))
            .chain(sensors::cube_frames(base.translation, fwd.y.atan2(fwd.x)).map(|f| (f, cube)));
        for (frame, pinhole) in frames {
            let rays = sensors::pinhole_rays(frame, &pinhole).1;
            out.push((
                frame.translation,
                (0..rays.len()).map(|i| rays.get(i).dir.normalize()).collect(),
            ));
        }
    }
    out
}

/// Casts every bundle `repeats` times with `qp`, as the sensors do (`cast_bundle`) or
/// `one_by_one`; rays/s and the distances.
fn rust_rays(
    qp: &RayScene,
    bundles: &[Bundle],
    cutoff: f32,
    repeats: usize,
    one_by_one: bool,
) -> (f64, Vec<f32>) {
    let bundles: Vec<Rays> = bundles
        .iter()
        .map(|(o, dirs)| {
            let mut rays = Rays::default();
            dirs.iter().for_each(|d| rays.push(*o, *d));
            rays
        })
        .collect();
    let mut dist = Vec::new();
    let mut out = Vec::new();
    let t0 = Instant::now();
    for k in 0..repeats {
        for rays in &bundles {
            out.resize(rays.len(), 0.0);
            if one_by_one {
                out.iter_mut().enumerate().for_each(|(i, t)| *t = qp.cast(&rays.get(i), cutoff));
            } else {
                qp.cast_bundle(rays, cutoff, &mut out);
            }
            if k == 0 {
                dist.extend_from_slice(&out);
            }
        }
    }
    let n: usize = bundles.iter().map(|b| b.len()).sum::<usize>() * repeats;
    (n as f64 / t0.elapsed().as_secs_f64(), dist)
}

/// The same bundles against the same boxes in MuJoCo: rays/s, distances, version, geoms.
fn mujoco_rays(
    root: &Path,
    env: &VecEnv,
    bundles: &[Bundle],
    cutoff: f32,
    repeats: usize,
) -> Result<(f64, Vec<f32>, String, u64)> {
    let t = env.terrain().expect("terrain on");
    let boxes: Vec<[f32; 6]> = t
        .boxes()
        .map(|b| [b.center[0], b.center[1], b.center[2], b.half[0], b.half[1], b.half[2]])
        .collect();
    let bundles: Vec<_> = bundles
        .iter()
        .map(|(o, d)| serde_json::json!({"origin": [o.x, o.y, o.z], "dirs": d.iter().flat_map(|v| [v.x, v.y, v.z]).collect::<Vec<f32>>()}))
        .collect();
    let args = serde_json::json!({"mode": "rays", "ground_z": -t.cfg.pit_depth, "boxes": boxes, "bundles": bundles, "cutoff": cutoff, "repeats": repeats});
    let v = peer::run_peer(root, "mujoco_peer.py", &args)?;
    let dist = v["dist"]
        .as_array()
        .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(-1.0) as f32).collect())
        .unwrap_or_default();
    Ok((
        v["rays_per_s"].as_f64().unwrap_or(0.0),
        dist,
        v["mujoco"].as_str().unwrap_or("?").to_string(),
        v["ngeom"].as_u64().unwrap_or(0),
    ))
}

/// MuJoCo's env-steps/s on the same robots, dt and decimation as `sim`; its version.
pub(crate) fn mujoco_side(
    root: &Path,
    sim: &SimConfig,
    robots: usize,
    steps: usize,
    stairs: bool,
) -> Result<(f64, String)> {
    let urdf = peer::urdf_file()?;
    let boxes: Option<Vec<[f32; 6]>> = stairs.then(|| stairs_boxes(0.0, 0.0));
    let args = serde_json::json!({
        "urdf": urdf.path(), "robots": robots, "steps": steps, "kp": sim.kp, "kd": sim.kd,
        "dt": sim.dt, "decimation": sim.decimation, "stairs": boxes, "capsules": sim.cylinders_as_capsules,
    });
    let v = peer::run_peer(root, "mujoco_peer.py", &args)?;
    Ok((
        v["env_steps_per_s"].as_f64().unwrap_or(0.0),
        v["mujoco"].as_str().unwrap_or("?").to_string(),
    ))
}

/// `gallop bench sim` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct SimArgs {
    /// Robots per world.
    #[arg(long, default_value_t = 16)]
    pub robots: usize,
    /// Policy steps per measurement.
    #[arg(long, default_value_t = 500)]
    pub steps: usize,
    /// Measurements per side (the median is printed).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Skip the MuJoCo peer.
    #[arg(long)]
    pub no_peer: bool,
    /// Only the flat and box-stairs physics rows (skip the sensing section).
    #[arg(long)]
    pub physics_only: bool,
    /// The depth camera's resolution in the sensing section, HxW (the MOVE preset's by
    /// default; the test preset's is 24x32).
    #[arg(long, default_value = "48x64", value_parser = parse_resolution)]
    pub depth: [usize; 2],
    #[command(flatten)]
    pub config: crate::config::ConfigArgs,
}

/// `HxW`, e.g. `48x64`.
fn parse_resolution(s: &str) -> Result<[usize; 2], String> {
    let err = || format!("{s:?}: expected HxW, e.g. 48x64");
    let (h, w) = s.split_once('x').ok_or_else(err)?;
    match (h.parse::<usize>(), w.parse::<usize>()) {
        (Ok(h), Ok(w)) if h > 0 && w > 0 => Ok([h, w]),
        _ => Err(err()),
    }
}

/// Runs the sim benchmark and prints both sides and their ratio, then (unless
/// `--physics-only`) the sensing section at the `--depth` resolution.
pub fn sim(args: &SimArgs) -> Result<()> {
    let SimArgs { robots, steps, repeats, no_peer, physics_only, depth, .. } = *args;
    let (peer, sensing_at) = (!no_peer, (!physics_only).then_some(depth));
    let root = &peer::root();
    let sim = args.config.load()?.sim;
    println!(
        "gallop bench sim: {robots} robots x {steps} policy steps (dt {}, decimation {}, {} solver iterations x {} PGS, kp {}, kd {}), one core, median of {repeats}",
        sim.dt, sim.decimation, sim.solver_iterations, sim.pgs_iterations, sim.kp, sim.kd
    );
    println!("{:<12} {:>16} {:>16} {:>8}", "terrain", "gallop (rapier)", "mujoco", "ratio");
    for (name, stairs) in [("flat", false), ("box-stairs", true)] {
        // Interleaved (ours, theirs, ours, ...): the machine's noise hits both sides alike.
        let (mut ours, mut theirs, mut ver) = (Vec::new(), Vec::new(), "-".to_string());
        for _ in 0..repeats {
            ours.push(rust_side(&sim, robots, steps, stairs));
            if peer {
                let (r, v) = mujoco_side(root, &sim, robots, steps, stairs)?;
                theirs.push(r);
                ver = v;
            }
        }
        let ratios: Vec<f64> = ours.iter().zip(&theirs).map(|(a, b)| a / b).collect();
        let (ours, theirs) = (median(ours), if peer { median(theirs) } else { f64::NAN });
        let ratio = if peer { median(ratios) } else { f64::NAN };
        println!(
            "{name:<12} {ours:>12.0} /s {theirs:>12.0} /s {ratio:>7.2}x   (mujoco {ver}; ratio: median of the {repeats} interleaved pairs)"
        );
    }
    match sensing_at {
        Some(depth) => sensing(root, robots, steps, repeats, peer, depth),
        None => Ok(()),
    }
}

/// Sensing cost on the curriculum grid, and ray-cast throughput next to `mj_multiRay`.
fn sensing(
    root: &Path,
    robots: usize,
    steps: usize,
    repeats: usize,
    peer: bool,
    depth: [usize; 2],
) -> Result<()> {
    let probe = terrain_env(robots, true, depth);
    let t = probe.terrain().expect("terrain on");
    let s = &probe.cfg.sensors;
    println!();
    println!(
        "sensing on the curriculum grid ({} levels x {} types, {} boxes), {robots} robots: depth {}x{} at {} Hz, cube 5x{}x{} at {} Hz, foot {} rays every step",
        t.cfg.num_levels,
        t.columns(),
        t.boxes().count(),
        s.depth.resolution[0],
        s.depth.resolution[1],
        s.depth.refresh_hz,
        s.cube.resolution,
        s.cube.resolution,
        s.depth.refresh_hz,
        s.foot.len()
    );
    // Interleaved pairs, so that drift on a shared machine hits both sides alike; the
    // overhead is the median of the per-pair ratios.
    let pairs: Vec<(f64, f64)> = (0..repeats)
        .map(|_| {
            (
                random_steps(&mut terrain_env(robots, false, depth), steps),
                random_steps(&mut terrain_env(robots, true, depth), steps),
            )
        })
        .collect();
    let physics = median(pairs.iter().map(|p| p.0).collect());
    let full = median(pairs.iter().map(|p| p.1).collect());
    let overhead = median(pairs.iter().map(|p| p.0 / p.1 - 1.0).collect());
    println!("{:<22} {physics:>10.0} env-steps/s", "physics only");
    println!(
        "{:<22} {full:>10.0} env-steps/s   sensing adds {:.0}% to the step (median of {repeats} interleaved pairs; goal <= 50%)",
        "all sensors on",
        overhead * 100.0
    );
    let bundles = ray_bundles(&probe);
    let cutoff = s.depth.far;
    let nrays: usize = bundles.iter().map(|b| b.1.len()).sum();
    let rep = 20;
    let runs: Vec<(f64, Vec<f32>)> =
        (0..repeats).map(|_| rust_rays(&probe.ray_scene(), &bundles, cutoff, rep, false)).collect();
    let ours = median(runs.iter().map(|r| r.0).collect());
    let single: Vec<(f64, Vec<f32>)> =
        (0..repeats).map(|_| rust_rays(&probe.ray_scene(), &bundles, cutoff, rep, true)).collect();
    let pipeline = RayScene::pipeline(&probe.world.physics);
    let via_pipeline: Vec<(f64, Vec<f32>)> =
        (0..repeats).map(|_| rust_rays(&pipeline, &bundles, cutoff, rep, true)).collect();
    let same = |other: &[f32]| {
        runs[0].1.iter().zip(other).filter(|(a, b)| (*a - *b).abs() < 1e-3).count() as f64
            / nrays as f64
            * 100.0
    };
    let rate = |r: &[(f64, Vec<f32>)]| median(r.iter().map(|r| r.0).collect());
    println!(
        "rays, one by one: rapier query pipeline (robots excluded) {:.2} M rays/s, terrain BVH {:.2} M rays/s; as the sensors cast them (bundles) {:.2} M rays/s ({:.1}x the BVH one by one); same hits for {:.1}% / {:.1}% of rays",
        rate(&via_pipeline) / 1e6,
        rate(&single) / 1e6,
        ours / 1e6,
        ours / rate(&single),
        same(&via_pipeline[0].1),
        same(&single[0].1)
    );
    if !peer {
        println!("ray casts ({nrays} rays x {rep}): gallop {:.2} M rays/s", ours / 1e6);
        return Ok(());
    }
    let peer_runs: Result<Vec<_>> =
        (0..repeats).map(|_| mujoco_rays(root, &probe, &bundles, cutoff, rep)).collect();
    let peer_runs = peer_runs?;
    let theirs = median(peer_runs.iter().map(|r| r.0).collect());
    let (ver, ngeom) = (peer_runs[0].2.clone(), peer_runs[0].3);
    let diffs: Vec<f64> =
        runs[0].1.iter().zip(&peer_runs[0].1).map(|(a, b)| (a - b).abs() as f64).collect();
    let agree = diffs.iter().filter(|&&d| d < 0.01).count() as f64 / diffs.len().max(1) as f64;
    println!(
        "ray casts ({nrays} rays x {rep}): gallop {:.2} M rays/s, mujoco mj_multiRay {:.2} M rays/s ({ngeom} geoms, mujoco {ver}), ratio {:.2}x; hits within 1 cm: {:.1}%",
        ours / 1e6,
        theirs / 1e6,
        ours / theirs,
        agree * 100.0
    );
    Ok(())
}
