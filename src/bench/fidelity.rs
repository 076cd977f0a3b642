//! `gallop bench fidelity`: does Gallop's simulator move the Lite3 as MuJoCo does?
//!
//! Three parts, each Gallop next to MuJoCo (`bench/mujoco_fidelity.py`) on the same URDF
//! with the same PD law (τ = kp (q* - q) - kd q̇, clamped to the torque limits, applied at
//! every physics step):
//!
//! 1. Scripted trajectories, the same on both sides: stand (a drop from the reset height),
//!    drop (from 0.5 m), push (a 0.8 m/s lateral kick while standing), slide (a 0.8 m/s
//!    forward kick: friction), trot (an open-loop gait replay of joint targets). Per
//!    scenario and Gallop variant, the difference to MuJoCo with its PD at 1 kHz (the
//!    reference: the real drive closes its loop at 20 kHz) in base height, tilt, end
//!    position, body velocity and joint torques, and MuJoCo at the config's rate for scale.
//! 2. The physics speed of each variant (env-steps/s, 16 robots, flat), next to MuJoCo's.
//! 3. With `--policy`: the snapshot walking on `--config`'s flat task in Gallop (each
//!    variant) and in MuJoCo (its PD at the config's rate and at 1 kHz, and with its
//!    stiffest contacts), with velocity tracking and falls by cause.
use anyhow::{Context, Result};
use gallop_proto::obs_spec::NUM_JOINTS;
use gallop_sim::env::TERMINATIONS;
use gallop_sim::robot::RobotModel;
use gallop_sim::sim::{Drive, SimConfig, World};
use rapier3d::math::{Rotation, Vector};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

use super::peer::{self, median, run_peer, urdf_file};
use super::sim::{mujoco_side, rust_side};
use crate::config::GallopConfig;

/// A scripted trajectory: initial base position and velocity, one joint target per
/// control step, and pushes (a base velocity added before a control step).
struct Scenario {
    name: &'static str,
    pos: [f32; 3],
    linvel: [f32; 3],
    targets: Vec<[f32; NUM_JOINTS]>,
    pushes: Vec<(usize, [f32; 3])>,
}

/// Per control step: base x, y, z, roll, pitch, yaw, body velocity (3), PD torques (12).
type Sample = [f64; 21];

/// The scripted trajectories, from the default pose `q0` and the reset height `z0`.
fn scenarios(q0: [f32; NUM_JOINTS], z0: f32, control_dt: f32) -> Vec<Scenario> {
    let hold = |n: usize| vec![q0; n];
    // Trot: diagonal pairs (FL+HR, FR+HL) in antiphase at 2 Hz; the hip swings 0.2 rad,
    // the knee folds up to 0.45 rad more while its leg swings forward.
    let trot = |k: usize| -> [f32; NUM_JOINTS] {
        let t = k as f32 * control_dt;
        let mut q = q0;
        for leg in 0..4 {
            let phase = 2.0 * std::f32::consts::PI * 2.0 * t
                + if leg == 0 || leg == 3 { 0.0 } else { std::f32::consts::PI };
            q[3 * leg + 1] -= 0.2 * phase.sin();
            q[3 * leg + 2] += 0.45 * phase.cos().max(0.0);
        }
        q
    };
    let mut gait = hold(25);
    gait.extend((0..125).map(trot));
    vec![
        Scenario {
            name: "stand",
            pos: [0.0, 0.0, z0],
            linvel: [0.0; 3],
            targets: hold(100),
            pushes: vec![],
        },
        Scenario {
            name: "drop",
            pos: [0.0, 0.0, 0.5],
            linvel: [0.0; 3],
            targets: hold(75),
            pushes: vec![],
        },
        Scenario {
            name: "push",
            pos: [0.0, 0.0, z0],
            linvel: [0.0; 3],
            targets: hold(150),
            pushes: vec![(50, [0.0, 0.8, 0.0])],
        },
        Scenario {
            name: "slide",
            pos: [0.0, 0.0, z0],
            linvel: [0.0; 3],
            targets: hold(100),
            pushes: vec![(25, [0.8, 0.0, 0.0])],
        },
        Scenario {
            name: "trot",
            pos: [0.0, 0.0, z0],
            linvel: [0.0; 3],
            targets: gait,
            pushes: vec![],
        },
    ]
}

/// Roll, pitch, yaw of a body-to-world rotation (the peer's formula).
fn euler(r: &Rotation) -> [f64; 3] {
    let (w, x, y, z) = (r.w as f64, r.x as f64, r.y as f64, r.z as f64);
    [
        (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y)),
        (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin(),
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z)),
    ]
}

/// Runs `sc` in Gallop's sim with `sim`.
fn gallop_run(model: &RobotModel, sim: &SimConfig, sc: &Scenario) -> Vec<Sample> {
    let mut world = World::new(model, 1, sim);
    let origin = world.robots[0].origin;
    let (kp, kd) = ([sim.kp; NUM_JOINTS], [sim.kd; NUM_JOINTS]);
    world.teleport(
        0,
        origin + Vector::from(sc.pos),
        Rotation::IDENTITY,
        &sc.targets[0],
        Vector::from(sc.linvel),
        Vector::ZERO,
    );
    let mut out = Vec::with_capacity(sc.targets.len());
    for (k, target) in sc.targets.iter().enumerate() {
        if let Some((_, dv)) = sc.pushes.iter().find(|p| p.0 == k) {
            world.push(0, Vector::from(*dv));
        }
        world.set_targets(0, target, &kp, &kd, 1.0);
        for _ in 0..sim.decimation {
            world.step_physics();
        }
        let st = world.state(0);
        let p = st.pos - origin;
        let v = st.rot.inverse() * st.linvel;
        let tau = world.pd_torques(0);
        let mut s = [0.0; 21];
        s[..3].copy_from_slice(&[p.x as f64, p.y as f64, p.z as f64]);
        s[3..6].copy_from_slice(&euler(&st.rot));
        s[6..9].copy_from_slice(&[v.x as f64, v.y as f64, v.z as f64]);
        for j in 0..NUM_JOINTS {
            s[9 + j] = tau[j] as f64;
        }
        out.push(s);
    }
    out
}

/// The same scenarios in MuJoCo with its physics step `physics_dt`.
fn mujoco_run(
    root: &Path,
    sim: &SimConfig,
    scenarios: &[Scenario],
    physics_dt: f32,
) -> Result<(Vec<Vec<Sample>>, String)> {
    let urdf = urdf_file()?;
    let scs: Vec<Value> = scenarios
        .iter()
        .map(|s| json!({"name": s.name, "pos": s.pos, "q": s.targets[0], "linvel": s.linvel, "targets": s.targets, "pushes": s.pushes.iter().map(|(k, v)| [*k as f32, v[0], v[1], v[2]]).collect::<Vec<_>>()}))
        .collect();
    let args = json!({"mode": "script", "urdf": urdf.path(), "kp": sim.kp, "kd": sim.kd, "dt": sim.dt, "decimation": sim.decimation, "physics_dt": physics_dt, "scenarios": scs});
    let v = run_peer(root, "mujoco_fidelity.py", &args)?;
    let runs = v["scenarios"]
        .as_array()
        .context("peer: no scenarios")?
        .iter()
        .map(|s| {
            s["samples"].as_array().map(|rows| {
                rows.iter()
                    .map(|r| {
                        let mut x = [0.0; 21];
                        for (k, y) in r.as_array().into_iter().flatten().enumerate().take(21) {
                            x[k] = y.as_f64().unwrap_or(f64::NAN);
                        }
                        x
                    })
                    .collect()
            })
        })
        .collect::<Option<Vec<Vec<Sample>>>>()
        .context("peer: bad samples")?;
    Ok((runs, v["mujoco"].as_str().unwrap_or("?").to_string()))
}

/// How far trajectory `a` is from the reference `r`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Difference {
    /// RMS base height difference (m).
    pub z_rms: f64,
    /// Base height at the end, mean of the last 10 samples (m), of `a`.
    pub z_end: f64,
    /// RMS of the roll and pitch differences (rad).
    pub tilt_rms: f64,
    /// Horizontal distance between the end positions (m).
    pub xy_end: f64,
    /// RMS body velocity difference (m/s, the norm of the 3-vector).
    pub v_rms: f64,
    /// RMS joint torque difference over joints and steps (N m).
    pub tau_rms: f64,
}

/// Compares `a` to the reference `r`, sample by sample (the shorter length).
fn difference(a: &[Sample], r: &[Sample]) -> Difference {
    let n = a.len().min(r.len()).max(1);
    let rms = |f: &dyn Fn(&Sample, &Sample) -> f64| {
        (a.iter().zip(r).map(|(x, y)| f(x, y)).sum::<f64>() / n as f64).sqrt()
    };
    let tail = &a[a.len().saturating_sub(10)..];
    let (ea, er) = (a.last().copied().unwrap_or([0.0; 21]), r.last().copied().unwrap_or([0.0; 21]));
    Difference {
        z_rms: rms(&|x, y| (x[2] - y[2]).powi(2)),
        z_end: tail.iter().map(|s| s[2]).sum::<f64>() / tail.len().max(1) as f64,
        tilt_rms: rms(&|x, y| ((x[3] - y[3]).powi(2) + (x[4] - y[4]).powi(2)) / 2.0),
        xy_end: ((ea[0] - er[0]).powi(2) + (ea[1] - er[1]).powi(2)).sqrt(),
        v_rms: rms(&|x, y| (6..9).map(|k| (x[k] - y[k]).powi(2)).sum()),
        tau_rms: rms(&|x, y| (9..21).map(|k| (x[k] - y[k]).powi(2)).sum::<f64>() / 12.0),
    }
}

/// The Gallop variants the bench compares: the config's physics and one change each.
pub fn variants(base: &SimConfig) -> Vec<(String, SimConfig)> {
    let control = base.dt * base.decimation as f32;
    let at = |dt: f32| SimConfig { dt, decimation: (control / dt).round() as u32, ..base.clone() };
    // The other rate in question: at the default's, 200 Hz with 4 iterations (legged_gym's
    // and the Lite3 trainer's rate, the presets' before 400 Hz); elsewhere the default's.
    let default_dt = SimConfig::default().dt;
    let other_rate = if base.dt == default_dt {
        (
            "gallop, PD at 200 Hz, 4 iterations (the presets until 2026-12-22)".to_string(),
            SimConfig { solver_iterations: 4, pgs_iterations: 1, ..at(0.005) },
        )
    } else {
        (format!("gallop, PD at {:.0} Hz (the default)", 1.0 / default_dt), at(default_dt))
    };
    // The same solver work spent the other way: substeps instead of sweeps, or back.
    let (iterations, sweeps) =
        if (base.solver_iterations, base.pgs_iterations) == (2, 1) { (1, 2) } else { (2, 1) };
    vec![
        (
            format!(
                "gallop (config: {} drive, {:.0} Hz, {} iterations x {} PGS)",
                base.drive,
                1.0 / base.dt,
                base.solver_iterations,
                base.pgs_iterations
            ),
            base.clone(),
        ),
        other_rate,
        ("gallop, PD at 1 kHz (dt 0.001)".into(), at(0.001)),
        (
            format!("gallop, {iterations} solver iterations x {sweeps} PGS"),
            SimConfig { solver_iterations: iterations, pgs_iterations: sweeps, ..base.clone() },
        ),
        (
            "gallop, 3 PGS sweeps per iteration".into(),
            SimConfig { pgs_iterations: 3, ..base.clone() },
        ),
        (
            "gallop, motor drive (implicit)".into(),
            SimConfig {
                drive: if base.drive == Drive::Motor { Drive::Pd } else { Drive::Motor },
                ..base.clone()
            },
        ),
        (
            "gallop, URDF cylinders".into(),
            SimConfig { cylinders_as_capsules: !base.cylinders_as_capsules, ..base.clone() },
        ),
    ]
}

/// `gallop bench fidelity` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct FidelityArgs {
    /// The config whose [sim] and [env] (PD gains, rates, default pose, commands) both
    /// sides use.
    #[command(flatten)]
    pub config: crate::config::ConfigArgs,
    /// A snapshot to run on flat ground in Gallop and in MuJoCo.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Robots for the policy runs.
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
    /// Simulated seconds of the policy runs.
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f32,
    /// Speed measurements per side (the median is printed).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Skip the speed section.
    #[arg(long)]
    pub no_speed: bool,
    /// Also print this scenario over time (stand, drop, push, slide, trot).
    #[arg(long)]
    pub trace: Option<String>,
}

/// Runs the bench.
pub fn fidelity(args: &FidelityArgs) -> Result<()> {
    let FidelityArgs { envs, seconds, repeats, no_speed, .. } = *args;
    let (policy, speed, trace) = (args.policy.as_deref(), !no_speed, args.trace.as_deref());
    let root = &peer::root();
    let cfg: GallopConfig = args.config.load()?;
    let sim = cfg.sim.clone();
    let model = gallop_sim::robot::load_model(&sim.urdf)?;
    let q0 = cfg.env.default_q();
    let control_dt = sim.dt * sim.decimation as f32;
    let scs = scenarios(q0, cfg.env.init_height, control_dt);
    let (reference, ver) = mujoco_run(root, &sim, &scs, 0.001)?;
    let (same_rate, _) = mujoco_run(root, &sim, &scs, sim.dt)?;
    let vs = variants(&sim);
    println!(
        "gallop bench fidelity: scripted trajectories against MuJoCo {ver} on the same URDF, its PD at 1 kHz (reference); kp {} kd {}, control {:.0} Hz",
        sim.kp,
        sim.kd,
        1.0 / control_dt
    );
    println!(
        "{:<9} {:<56} {:>9} {:>14} {:>9} {:>9} {:>9} {:>10}",
        "scenario", "side", "z rms", "z end (ref)", "tilt rms", "xy end", "v rms", "tau rms"
    );
    for (i, sc) in scs.iter().enumerate() {
        let r = &reference[i];
        let zr = difference(r, r).z_end;
        let mut rows: Vec<(String, Difference)> = vs
            .iter()
            .map(|(name, s)| (name.clone(), difference(&gallop_run(&model, s, sc), r)))
            .collect();
        rows.push((format!("mujoco, PD at {:.0} Hz", 1.0 / sim.dt), difference(&same_rate[i], r)));
        for (k, (name, d)) in rows.iter().enumerate() {
            println!(
                "{:<9} {name:<56} {:>6.1} mm {:>6.0} ({:>3.0}) mm {:>5.2} deg {:>6.1} cm {:>5.3} m/s {:>6.2} N m",
                if k == 0 { sc.name } else { "" },
                d.z_rms * 1e3,
                d.z_end * 1e3,
                zr * 1e3,
                d.tilt_rms.to_degrees(),
                d.xy_end * 100.0,
                d.v_rms,
                d.tau_rms
            );
        }
    }
    if let Some(name) = trace {
        let i = scs
            .iter()
            .position(|s| s.name == name)
            .with_context(|| format!("--trace {name}: no such scenario"))?;
        print_trace(&scs[i], &gallop_run(&model, &sim, &scs[i]), &reference[i], control_dt);
    }
    if speed {
        println!();
        println!(
            "physics speed, 16 robots on flat ground x 300 policy steps, median of {repeats} (interleaved with MuJoCo at the same rate)"
        );
        for (name, s) in &vs {
            let (mut ours, mut theirs) = (Vec::new(), Vec::new());
            for _ in 0..repeats {
                ours.push(rust_side(s, 16, 300, false));
                theirs.push(mujoco_side(root, s, 16, 300, false)?.0);
            }
            let ratios: Vec<f64> = ours.iter().zip(&theirs).map(|(a, b)| a / b).collect();
            println!(
                "{name:<56} {:>8.0} env-steps/s   mujoco at {:.0} Hz {:>8.0}   {:.2}x",
                median(ours),
                1.0 / s.dt,
                median(theirs),
                median(ratios)
            );
        }
    }
    if let Some(path) = policy {
        transfer(root, &cfg, path, envs, seconds, &vs)?;
    }
    Ok(())
}

/// One scenario over time: Gallop (the config's physics) next to the reference.
fn print_trace(sc: &Scenario, g: &[Sample], r: &[Sample], control_dt: f32) {
    println!();
    println!(
        "{}: gallop | mujoco 1 kHz, every 5th control step (knee torque: mean of the four)",
        sc.name
    );
    println!(
        "{:>6} {:>15} {:>15} {:>15} {:>15} {:>15} {:>17}",
        "t s", "x m", "z m", "roll deg", "pitch deg", "v_x m/s", "knee tau N m"
    );
    let knee = |s: &Sample| (s[9 + 2] + s[9 + 5] + s[9 + 8] + s[9 + 11]) / 4.0;
    for (k, (a, b)) in g.iter().zip(r).enumerate().step_by(5) {
        println!(
            "{:>6.2} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.2} {:>7.2} {:>7.2} {:>7.2} {:>7.3} {:>7.3} {:>8.2} {:>8.2}",
            (k + 1) as f32 * control_dt,
            a[0],
            b[0],
            a[2],
            b[2],
            a[3].to_degrees(),
            b[3].to_degrees(),
            a[4].to_degrees(),
            b[4].to_degrees(),
            a[6],
            b[6],
            knee(a),
            knee(b)
        );
    }
    let fmt = |s: &Sample| s[9..].iter().map(|t| format!("{t:6.1}")).collect::<Vec<_>>().join(" ");
    if let (Some(a), Some(b)) = (g.last(), r.last()) {
        println!(
            "joint torques at the end (FL FR HL HR x HipX HipY Knee), N m:\n  gallop {}\n  mujoco {}",
            fmt(a),
            fmt(b)
        );
    }
}

/// Falls as "N (tilt a, base b)" from termination counts by cause (time-outs are not falls).
fn falls_cell<'a>(by_cause: impl IntoIterator<Item = (&'a str, u64)>) -> String {
    let [orientation, contact, time_out] = TERMINATIONS;
    let (mut tilt, mut base, mut other) = (0, 0, 0);
    for (cause, n) in by_cause {
        if cause == orientation {
            tilt += n;
        } else if cause == contact {
            base += n;
        } else if cause != time_out {
            other += n;
        }
    }
    let all = tilt + base + other;
    if all == 0 {
        return "0".into();
    }
    let more = if other > 0 { format!(", other {other}") } else { String::new() };
    format!("{all} (tilt {tilt}, base {base}{more})")
}

/// The policy on flat ground in each Gallop variant and in MuJoCo: its PD at the config's
/// rate and at 1 kHz, and at the config's rate with MuJoCo's stiffest contacts.
fn transfer(
    root: &Path,
    cfg: &GallopConfig,
    path: &Path,
    envs: usize,
    seconds: f32,
    vs: &[(String, SimConfig)],
) -> Result<()> {
    let onnx = std::fs::read(path).with_context(|| format!("read {}", path.display()))?;
    let mut flat = cfg.clone();
    flat.env.terrain.enabled = false;
    flat.env.domain_rand.enabled = false;
    flat.env.sensors.enabled = false;
    println!();
    println!(
        "policy transfer: {} on flat ground, {envs} robots x {seconds} s, mean actions, the config's commands and resets",
        path.display()
    );
    println!("{:<56} {:>9} {:>9} {:>9}  falls", "sim", "tracking", "yaw", "episodes");
    for (name, s) in vs {
        let mut c = flat.clone();
        c.sim = s.clone();
        let spec = crate::eval::EvalSpec::mean_actions(envs, seconds, 1);
        let r = crate::eval::evaluate(&c, &onnx, &spec, |_, _| {})?;
        let eps = r.terminations.values().sum::<u32>();
        let falls = falls_cell(r.terminations.iter().map(|(k, v)| (k.as_str(), u64::from(*v))));
        println!(
            "{name:<56} {:>9.3} {:>9.3} {eps:>9}  {falls}",
            r.tracking_lin_vel, r.tracking_ang_vel
        );
    }
    let urdf = urdf_file()?;
    let e = &flat.env;
    // The snapshot's own contract: its history length and tensor names (an imported policy
    // takes fewer frames and names its tensors its own way).
    let m = gallop_deploy::policy::Policy::load(&onnx, 1)
        .with_context(|| format!("load {}", path.display()))?
        .manifest;
    let own = flat.sim.dt;
    // MuJoCo's contacts are soft by default (solref: a 20 ms time constant); the stiffest
    // it allows is a time constant of two physics steps, nearer rapier's velocity-level
    // contacts.
    let stiff = json!([2.0 * own, 1.0]);
    for (pdt, solref, what) in [
        (own, Value::Null, ""),
        (0.001, Value::Null, ""),
        (own, stiff, ", stiff contacts (solref 2 dt)"),
    ] {
        let args = json!({
            "history": m.history_len, "obs_name": m.input_name, "state_name": m.state_input_name, "actions_name": m.output_name,
            "urdf": urdf.path(), "onnx": path.canonicalize()?, "robots": envs, "seconds": seconds, "seed": 1,
            "kp": flat.sim.kp, "kd": flat.sim.kd, "dt": flat.sim.dt, "decimation": flat.sim.decimation, "physics_dt": pdt,
            "solref": solref,
            "default_leg_pose": e.default_leg_pose, "action_scale": e.action_scale, "action_clip": e.action_clip,
            "init_height": e.init_height, "reset_joint_noise": e.reset_joint_noise, "reset_tilt": e.reset_tilt, "reset_lin_vel": e.reset_lin_vel,
            "lin_vel_x": e.lin_vel_x, "lin_vel_y": e.lin_vel_y, "ang_vel_z": e.ang_vel_z, "resample_s": e.resample_s,
            "standing_fraction": e.standing_fraction, "min_lin_cmd": e.min_lin_cmd, "episode_length_s": e.episode_length_s,
            "max_tilt_gravity": e.max_tilt_gravity,
        });
        let v = run_peer(root, "mujoco_fidelity.py", &args)?;
        let falls = falls_cell(
            v["falls"]
                .as_object()
                .into_iter()
                .flatten()
                .map(|(k, n)| (k.as_str(), n.as_u64().unwrap_or(0))),
        );
        println!(
            "{:<56} {:>9.3} {:>9.3} {:>9}  {falls}",
            format!(
                "mujoco {}, PD at {:.0} Hz{what}",
                v["mujoco"].as_str().unwrap_or("?"),
                1.0 / pdt
            ),
            v["tracking_lin_vel"].as_f64().unwrap_or(f64::NAN),
            v["tracking_ang_vel"].as_f64().unwrap_or(f64::NAN),
            v["episodes"].as_u64().unwrap_or(0),
        );
    }
    println!(
        "(episodes: those that ended, time-outs included; falls: bad orientation (tilt) or base contact)"
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn falls_count_every_cause_but_time_outs() {
        assert_eq!(falls_cell([("time_out", 30)]), "0");
        assert_eq!(
            falls_cell([("time_out", 30), ("bad_orientation", 1), ("base_contact", 2)]),
            "3 (tilt 1, base 2)"
        );
        assert_eq!(
            falls_cell([("base_contact", 1), ("nan_state", 2)]),
            "3 (tilt 0, base 1, other 2)"
        );
    }

    #[test]
    fn identical_trajectories_differ_by_nothing_and_a_drop_lands_standing() {
        let model = RobotModel::lite3();
        let sim = SimConfig::default();
        let q0 = [0.0, -0.65, 1.3, 0.0, -0.65, 1.3, 0.0, -0.65, 1.3, 0.0, -0.65, 1.3];
        let scs = scenarios(q0, 0.34, 0.02);
        let names: Vec<_> = scs.iter().map(|s| s.name).collect();
        assert_eq!(names, ["stand", "drop", "push", "slide", "trot"]);
        let drop = gallop_run(&model, &sim, &scs[1]);
        assert_eq!(drop.len(), 75);
        let d = difference(&drop, &drop);
        assert_eq!((d.z_rms, d.tilt_rms, d.xy_end, d.v_rms, d.tau_rms), (0.0, 0.0, 0.0, 0.0, 0.0));
        // Dropped from 0.5 m it lands and stands: the base settles between 0.2 and 0.4 m,
        // upright (kp 30 lets it pitch a few degrees nose-up).
        assert!((0.2..0.4).contains(&d.z_end), "{d:?}");
        let end = drop.last().unwrap();
        assert!(end[3].abs() < 0.5 && end[4].abs() < 0.5, "roll {} pitch {}", end[3], end[4]);
        // The slide's kick (before step 25) moves the robot forward.
        let slide = gallop_run(&model, &sim, &scs[3]);
        assert!(
            slide[29][0] - slide[24][0] > 0.02 && slide[25][6] > 0.3,
            "kicked: {:?} -> {:?}",
            slide[24],
            slide[29]
        );
        // A shifted copy differs by the shift.
        let shifted: Vec<Sample> = drop
            .iter()
            .map(|s| {
                let mut t = *s;
                t[2] += 0.01;
                t
            })
            .collect();
        assert!((difference(&shifted, &drop).z_rms - 0.01).abs() < 1e-9);
    }
}
