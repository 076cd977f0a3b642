//! `gallop bench sim`: Lite3 env-steps/s per core, side by side with MuJoCo in one run.
//!
//! Both sides load `configs/robots/lite3.urdf`, use the same dt, decimation, PD gains and
//! torque limits, the same terrain (flat ground, then a box-stairs tile), the same number
//! of robots, and run on one core. The MuJoCo peer (`bench/mujoco_peer.py`) runs from a
//! venv the bench creates on first use (`target/bench-venv`, PyPI `mujoco`).
use anyhow::{Context, Result, bail};
use gallop_actor::env::{EnvConfig, VecEnv};
use gallop_actor::robot::{LITE3_URDF, RobotModel};
use gallop_actor::sim::SimConfig;
use std::path::{Path, PathBuf};
use std::process::Command;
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

fn rust_side(robots: usize, steps: usize, stairs: bool) -> f64 {
    // 5 m between robots: each robot's 2.9 m staircase stays clear of its neighbours.
    let sim = SimConfig { spacing: 5.0, ..SimConfig::default() };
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

fn venv_python(root: &Path) -> Result<PathBuf> {
    let venv = root.join("target/bench-venv");
    let py = venv.join("bin/python");
    if !py.exists() {
        eprintln!("bench: creating {} with PyPI mujoco (first run only)...", venv.display());
        let ok = Command::new("python3").args(["-m", "venv"]).arg(&venv).status()?.success()
            && Command::new(venv.join("bin/pip")).args(["install", "-q", "mujoco"]).status()?.success();
        if !ok {
            bail!("could not install the MuJoCo peer into {}", venv.display());
        }
    }
    Ok(py)
}

fn mujoco_side(root: &Path, robots: usize, steps: usize, stairs: bool) -> Result<(f64, String)> {
    let py = venv_python(root)?;
    let urdf = std::env::temp_dir().join(format!("gallop-bench-{}.urdf", std::process::id()));
    std::fs::write(&urdf, LITE3_URDF)?;
    let sim = SimConfig::default();
    let boxes: Option<Vec<[f32; 6]>> = stairs.then(|| stairs_boxes(0.0, 0.0));
    let args = serde_json::json!({
        "urdf": urdf, "robots": robots, "steps": steps, "kp": sim.kp, "kd": sim.kd,
        "dt": sim.dt, "decimation": sim.decimation, "stairs": boxes,
    });
    let out = Command::new(py).arg(root.join("bench/mujoco_peer.py")).arg(args.to_string()).output().context("run the MuJoCo peer")?;
    if !out.status.success() {
        bail!("MuJoCo peer failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).context("peer output")?;
    Ok((v["env_steps_per_s"].as_f64().unwrap_or(0.0), v["mujoco"].as_str().unwrap_or("?").to_string()))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Runs the sim benchmark and prints both sides and their ratio.
pub fn sim(robots: usize, steps: usize, repeats: usize, peer: bool) -> Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    println!("gallop bench sim: {robots} robots x {steps} policy steps (dt 0.005, decimation 4, kp 30, kd 1), one core, median of {repeats}");
    println!("{:<12} {:>16} {:>16} {:>8}", "terrain", "gallop (rapier)", "mujoco", "ratio");
    for (name, stairs) in [("flat", false), ("box-stairs", true)] {
        let ours = median((0..repeats).map(|_| rust_side(robots, steps, stairs)).collect());
        let (theirs, ver) = if peer {
            let runs: Result<Vec<_>> = (0..repeats).map(|_| mujoco_side(root, robots, steps, stairs)).collect();
            let runs = runs?;
            let ver = runs[0].1.clone();
            (median(runs.into_iter().map(|r| r.0).collect()), ver)
        } else {
            (f64::NAN, "-".into())
        };
        println!("{name:<12} {ours:>12.0} /s {theirs:>12.0} /s {:>7.2}x   (mujoco {ver})", ours / theirs);
    }
    Ok(())
}
