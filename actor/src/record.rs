//! MCAP episodes of the simulated robot: the adapters from the env (and the robot model)
//! to [`gallop_record::Recorder`].
//!
//! [`EnvRecorder`] reads what the env already holds after each step (one robot's state,
//! reward terms, command, action, the sensors' current frames); nothing is threaded through
//! the simulation. It records either from now on (`gallop eval --record`) or one whole
//! episode starting at the robot's next reset (the actors' `actor.record_every`).
use gallop_record::kinematics::{self, Joint, Kinematics, Visual};
use gallop_record::{Camera, Level, RecordError, Recorder, RobotFrame};
use gallop_sim::env::{StepOut, TERMINATIONS, VecEnv};
use gallop_sim::robot::{RobotModel, Shape};
use gallop_sim::sensors::{CUBE_FACES, DepthConfig};
use gallop_sim::sim::World;
use gallop_sim::terrain::Terrain;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn v(x: rapier3d::math::Vector) -> [f32; 3] {
    [x.x, x.y, x.z]
}

fn q(r: rapier3d::math::Rotation) -> [f32; 4] {
    [r.x, r.y, r.z, r.w]
}

/// The URDF's frame tree and collision shapes (drawn as the robot).
pub fn kinematics(model: &RobotModel) -> Kinematics {
    let mut actuated = 0;
    let joints = model
        .joints
        .iter()
        .map(|j| Joint {
            name: j.name.clone(),
            parent: model.links[j.parent].name.clone(),
            child: model.links[j.child].name.clone(),
            origin: v(j.origin),
            origin_rot: q(j.origin_rot),
            axis: j.axis.map(|a| {
                actuated += 1;
                (v(a), actuated - 1)
            }),
        })
        .collect();
    let visuals = model
        .links
        .iter()
        .flat_map(|l| {
            l.geoms.iter().map(|g| Visual {
                link: l.name.clone(),
                pos: v(g.xyz),
                rot: q(g.rot),
                shape: match g.shape {
                    Shape::Box(s) => kinematics::Shape::Box(v(s)),
                    Shape::Cylinder { radius, length } => {
                        kinematics::Shape::Cylinder { radius, length }
                    }
                    Shape::Sphere(r) => kinematics::Shape::Sphere(r),
                },
            })
        })
        .collect();
    Kinematics { root: model.links[0].name.clone(), joints, visuals }
}

/// The front camera at its nominal mount (as a snapshot manifest names it).
pub fn camera(cfg: &DepthConfig) -> Camera {
    let [h, w] = cfg.resolution;
    Camera::from_fov(h as u32, w as u32, cfg.hfov_deg, cfg.vfov_deg, cfg.pos, cfg.pitch_deg)
}

/// The terrain's boxes as (centre, full size); with no terrain, the ground plane (top at
/// z = 0) as a slab around `around`.
pub fn terrain_boxes(terrain: Option<&Terrain>, around: [f32; 3]) -> Vec<([f32; 3], [f32; 3])> {
    match terrain {
        Some(t) => t
            .boxes()
            .map(|b| (b.center, [2.0 * b.half[0], 2.0 * b.half[1], 2.0 * b.half[2]]))
            .collect(),
        None => vec![([around[0], around[1], -0.05], [40.0, 40.0, 0.1])],
    }
}

/// Robot `r`'s frame (pose, joints, the drive's torques) from the world.
pub fn write_robot(rec: &mut Recorder, t: f64, world: &World, r: usize) -> Result<(), RecordError> {
    let st = world.state(r);
    let tau = world.pd_torques(r);
    rec.robot(t, &RobotFrame { pos: v(st.pos), rot: q(st.rot), q: &st.q, dq: &st.dq, tau: &tau })
}

/// One robot's episodes from an env.
pub struct EnvRecorder {
    robot: usize,
    kin: Kinematics,
    state: State,
    /// Policy steps recorded.
    steps: u64,
    depth_id: u64,
    cube_id: u64,
}

#[allow(clippy::large_enum_variant)] // One per recorder, never in a collection.
enum State {
    /// Waiting for the robot's next reset to start `path`.
    Armed(PathBuf, BTreeMap<String, String>),
    /// Recording: one episode only, or until [`EnvRecorder::finish`].
    On { rec: Recorder, one_episode: bool },
    /// Finished or discarded: records nothing more.
    Done,
}

/// The reward of the step that ended at `t` for robot `r`.
fn write_reward(
    rec: &mut Recorder,
    t: f64,
    env: &VecEnv,
    r: usize,
    out: &StepOut,
) -> Result<(), RecordError> {
    let terms: Vec<(&str, f32)> = env.last_step(r).0.collect();
    rec.reward(t, out.rewards[r], &terms)
}

impl EnvRecorder {
    /// Records robot `robot` of `env` (whose robot is `kin`) from now on, into `path`.
    pub fn continuous(
        path: &Path,
        kin: Kinematics,
        env: &VecEnv,
        robot: usize,
        metadata: BTreeMap<String, String>,
    ) -> Result<Self, RecordError> {
        let mut me = Self { robot, kin, state: State::Done, steps: 0, depth_id: 0, cube_id: 0 };
        me.start(env, path, metadata, false)?;
        Ok(me)
    }

    /// Records the next whole episode of robot `robot` into `path` (starting at its next
    /// reset, ending at the episode's end).
    pub fn next_episode(
        path: &Path,
        kin: Kinematics,
        robot: usize,
        metadata: BTreeMap<String, String>,
    ) -> Self {
        Self {
            robot,
            kin,
            state: State::Armed(path.to_path_buf(), metadata),
            steps: 0,
            depth_id: 0,
            cube_id: 0,
        }
    }

    fn start(
        &mut self,
        env: &VecEnv,
        path: &Path,
        metadata: BTreeMap<String, String>,
        one_episode: bool,
    ) -> Result<(), RecordError> {
        let sensors = &env.cfg.sensors;
        let cam = sensors.enabled.then(|| camera(&sensors.depth));
        let mut rec = Recorder::create(path, self.kin.clone(), cam, metadata)?;
        let base = v(env.world.state(self.robot).pos);
        rec.terrain(0.0, terrain_boxes(env.terrain(), base))?;
        self.steps = 0;
        (self.depth_id, self.cube_id) = (0, 0);
        self.state = State::On { rec, one_episode };
        self.frame(env, None)
    }

    /// Writes the robot's state now (time `steps` x the policy period), with the step's
    /// reward and action if `step` gives the step that led here.
    fn frame(&mut self, env: &VecEnv, step: Option<&StepOut>) -> Result<(), RecordError> {
        let State::On { rec, .. } = &mut self.state else { return Ok(()) };
        let r = self.robot;
        let t = self.steps as f64 * env.control_dt() as f64;
        write_robot(rec, t, &env.world, r)?;
        rec.command(t, env.command(r))?;
        if let Some(out) = step {
            let (raw, target) = env.last_action(r);
            rec.action(t, &raw, &target)?;
            write_reward(rec, t, env, r, out)?;
        }
        if let Some((id, img)) = env.depth_frame(r)
            && id != self.depth_id
        {
            let [h, w] = env.cfg.sensors.depth.resolution;
            rec.depth(t, img, h, w)?;
            self.depth_id = id;
        }
        if let Some((id, faces)) = env.cube_frame(r)
            && id != self.cube_id
        {
            rec.cube_map(t, faces, env.cfg.sensors.cube.resolution, &CUBE_FACES)?;
            self.cube_id = id;
        }
        Ok(())
    }

    /// After each env step: records it; returns the path of an episode file it finished.
    pub fn after_step(
        &mut self,
        env: &VecEnv,
        out: &StepOut,
    ) -> Result<Option<PathBuf>, RecordError> {
        let r = self.robot;
        let done = out.dones[r] == 1;
        match &mut self.state {
            State::Done => Ok(None),
            State::Armed(path, metadata) => {
                if done {
                    let (path, metadata) = (path.clone(), std::mem::take(metadata));
                    self.start(env, &path, metadata, true)?;
                }
                Ok(None)
            }
            State::On { rec, one_episode } => {
                self.steps += 1;
                if !done {
                    self.frame(env, Some(out))?;
                    return Ok(None);
                }
                // The env has reset the robot already: the step's reward, then the end.
                let t = self.steps as f64 * env.control_dt() as f64;
                write_reward(rec, t, env, r, out)?;
                let cause = env.last_step(r).1.unwrap_or("unknown");
                let level = if cause == TERMINATIONS[2] { Level::Info } else { Level::Warning };
                rec.log(t, level, "env", &format!("episode ended: {cause} after {:.2} s", t))?;
                if *one_episode {
                    return self.finish();
                }
                self.frame(env, None)?;
                Ok(None)
            }
        }
    }

    /// Ends the recording; the path it wrote, if it had started.
    pub fn finish(&mut self) -> Result<Option<PathBuf>, RecordError> {
        match std::mem::replace(&mut self.state, State::Done) {
            State::On { rec, .. } => rec.finish().map(Some),
            State::Armed(..) | State::Done => Ok(None),
        }
    }

    /// Drops an unfinished recording and its partial file (a shutdown mid-episode).
    pub fn discard(&mut self) {
        if let State::On { rec, .. } = std::mem::replace(&mut self.state, State::Done) {
            rec.discard();
        }
    }
}
