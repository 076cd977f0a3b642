//! MCAP episodes that Foxglove opens: what a robot did, step by step.
//!
//! [`Recorder`] writes one `.mcap` file with the `mcap` crate. Every channel is protobuf:
//! Foxglove's well-known schemas (from the `foxglove` crate's descriptor sets) where one
//! exists, Gallop's own `gallop.record` messages (`proto/record.proto`) for commands,
//! actions and reward terms. Log time is the simulation's (or robot's) time since the
//! recording started, so an episode plays back at the speed it ran.
//!
//! | topic | schema | |
//! |---|---|---|
//! | `/tf` | foxglove.FrameTransforms | `world` -> root (the base pose), then every joint's parent -> child from the URDF kinematics, root -> `front_camera` -> `front_camera_optical` |
//! | `/robot` | foxglove.SceneUpdate | the links' shapes, one entity per link, locked to its frame (written once) |
//! | `/terrain` | foxglove.SceneUpdate | the terrain boxes in `world` (written once) |
//! | `/joint_states` | foxglove.JointStates | position, velocity, effort (torque) per actuated joint |
//! | `/command` | gallop.record.Command | the velocity command |
//! | `/action` | gallop.record.Action | raw policy output and joint targets |
//! | `/reward` | gallop.record.Reward | total and per term |
//! | `/camera/front/depth` | foxglove.RawImage | `32FC1` metres (0 invalid), as the policy saw it |
//! | `/camera/front/calibration` | foxglove.CameraCalibration | the depth camera's pinhole |
//! | `/cube_map/<face>` | foxglove.RawImage | the five cube-map faces, `32FC1` |
//! | `/log` | foxglove.Log | safety-state changes, episode ends |
//!
//! The file is written as `.<name>.part` beside its final path and renamed when
//! [`Recorder::finish`] succeeds: a reader of a folder of episodes never sees a half-written
//! one under its final name (a `.part` left by a crash is still a readable MCAP prefix).
#![warn(missing_docs)]

pub mod kinematics;

use foxglove::Encode;
use foxglove::schemas::{
    CameraCalibration, Color, CubePrimitive, CylinderPrimitive, FrameTransform, FrameTransforms,
    JointState, JointStates, Log, Pose, Quaternion, RawImage, SceneEntity, SceneUpdate,
    SpherePrimitive, Timestamp, Vector3,
};
use kinematics::{Kinematics, Shape};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

pub use foxglove::schemas::log::Level;

/// Gallop's own channel messages (package `gallop.record`).
#[allow(missing_docs, clippy::all)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/gallop.record.rs"));

    /// The descriptor set of `proto/record.proto` (each channel's MCAP schema).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/record_descriptor.bin"));
}

/// Why a recording failed, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// Creating, writing or renaming the file.
    #[error("{path}: {source}")]
    Io {
        /// The recording's path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The MCAP writer refused.
    #[error("{path}: mcap: {source}")]
    Mcap {
        /// The recording's path.
        path: PathBuf,
        /// The cause.
        source: mcap::McapError,
    },
}

/// The front depth camera: mount and pinhole.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Position in the root (base) frame.
    pub pos: [f32; 3],
    /// Orientation in the root frame (x forward, y left, z up, like the base).
    pub rot: [f32; 4],
    /// Image width (pixels).
    pub width: u32,
    /// Image height (pixels).
    pub height: u32,
    /// tan(hfov / 2).
    pub tan_h: f32,
    /// tan(vfov / 2).
    pub tan_v: f32,
}

impl Camera {
    /// A pinhole of `h` x `w` pixels and the given fields of view (deg), at `pos` in the
    /// base frame, pitched down by `pitch_deg` (a snapshot manifest's camera).
    pub fn from_fov(
        h: u32,
        w: u32,
        hfov_deg: f32,
        vfov_deg: f32,
        pos: [f32; 3],
        pitch_deg: f32,
    ) -> Self {
        let (s, c) = (pitch_deg.to_radians() / 2.0).sin_cos();
        let tan = |deg: f32| (deg.to_radians() / 2.0).tan();
        Self {
            pos,
            rot: [0.0, s, 0.0, c],
            width: w,
            height: h,
            tan_h: tan(hfov_deg),
            tan_v: tan(vfov_deg),
        }
    }
}

/// One robot state to record.
#[derive(Debug, Clone, Copy)]
pub struct RobotFrame<'a> {
    /// Root position in the world.
    pub pos: [f32; 3],
    /// Root orientation (body to world).
    pub rot: [f32; 4],
    /// Joint angles, official order.
    pub q: &'a [f32],
    /// Joint velocities.
    pub dq: &'a [f32],
    /// Joint torques.
    pub tau: &'a [f32],
}

/// The topics (see the crate docs).
pub mod topic {
    /// Frame transforms.
    pub const TF: &str = "/tf";
    /// The robot's link shapes.
    pub const ROBOT: &str = "/robot";
    /// The terrain boxes.
    pub const TERRAIN: &str = "/terrain";
    /// Joint states.
    pub const JOINT_STATES: &str = "/joint_states";
    /// Velocity command.
    pub const COMMAND: &str = "/command";
    /// Policy output and targets.
    pub const ACTION: &str = "/action";
    /// Reward terms.
    pub const REWARD: &str = "/reward";
    /// Front depth image.
    pub const DEPTH: &str = "/camera/front/depth";
    /// Its calibration.
    pub const CALIBRATION: &str = "/camera/front/calibration";
    /// Cube-map faces: `/cube_map/<face>`.
    pub const CUBE_MAP: &str = "/cube_map";
    /// Log messages.
    pub const LOG: &str = "/log";
}

/// The camera's frames (`front_camera` is x forward like the base; the optical frame is
/// z forward, x right, y down, as Foxglove projects images).
pub const CAMERA_FRAME: &str = "front_camera";
/// See [`CAMERA_FRAME`].
pub const OPTICAL_FRAME: &str = "front_camera_optical";
/// The fixed frame.
pub const WORLD_FRAME: &str = "world";

/// An MCAP episode being written.
pub struct Recorder {
    w: mcap::Writer<BufWriter<File>>,
    path: PathBuf,
    part: PathBuf,
    kin: Kinematics,
    joint_names: Vec<String>,
    camera: Option<Camera>,
    channels: HashMap<String, u16>,
    seq: u32,
}

/// A recording's metadata from (key, value) pairs.
pub fn metadata<const N: usize>(pairs: [(&str, String); N]) -> BTreeMap<String, String> {
    pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
}

/// Seconds to a Foxglove timestamp.
fn stamp(t: f64) -> Timestamp {
    let t = t.max(0.0);
    Timestamp::new(t.trunc() as u32, ((t.fract() * 1e9) as u32).min(999_999_999))
}

fn v3(v: [f32; 3]) -> Vector3 {
    Vector3 { x: v[0] as f64, y: v[1] as f64, z: v[2] as f64 }
}

fn quat(q: [f32; 4]) -> Quaternion {
    Quaternion { x: q[0] as f64, y: q[1] as f64, z: q[2] as f64, w: q[3] as f64 }
}

fn pose(pos: [f32; 3], rot: [f32; 4]) -> Pose {
    Pose { position: Some(v3(pos)), orientation: Some(quat(rot)) }
}

fn le_bytes(img: &[f32]) -> Vec<u8> {
    img.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The optical frame in the camera frame: z forward (camera x), x right (-y), y down (-z).
const OPTICAL_ROT: [f32; 4] = [-0.5, 0.5, -0.5, 0.5];

impl Recorder {
    /// Starts `path`; `metadata` (source, policy, seed, config, ...) goes into an MCAP
    /// metadata record named `gallop`.
    pub fn create(
        path: &Path,
        kin: Kinematics,
        camera: Option<Camera>,
        metadata: BTreeMap<String, String>,
    ) -> Result<Self, RecordError> {
        let io = |source| RecordError::Io { path: path.to_path_buf(), source };
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&dir).map_err(io)?;
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("episode.mcap");
        let part = dir.join(format!(".{name}.part"));
        let file = File::create(&part).map_err(io)?;
        // No compression threads: an actor records beside its own simulation.
        let opts = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("gallop ", env!("CARGO_PKG_VERSION")))
            .compression_threads(0);
        let mcap_err = |source| RecordError::Mcap { path: path.to_path_buf(), source };
        let mut w = opts.create(BufWriter::new(file)).map_err(mcap_err)?;
        w.write_metadata(&mcap::records::Metadata { name: "gallop".into(), metadata })
            .map_err(mcap_err)?;
        let joint_names = kin.actuated_names();
        let mut r = Self {
            w,
            path: path.to_path_buf(),
            part,
            kin,
            joint_names,
            camera,
            channels: HashMap::new(),
            seq: 0,
        };
        r.robot_model()?;
        Ok(r)
    }

    fn mcap_err(&self, source: mcap::McapError) -> RecordError {
        RecordError::Mcap { path: self.path.clone(), source }
    }

    /// Writes `data` (schema `name` from `descriptor`) on `topic` at time `t`.
    fn write_raw(
        &mut self,
        topic: &str,
        name: &str,
        descriptor: &[u8],
        t: f64,
        data: &[u8],
    ) -> Result<(), RecordError> {
        let id = match self.channels.get(topic) {
            Some(&id) => id,
            None => {
                let schema = self
                    .w
                    .add_schema(name, "protobuf", descriptor)
                    .map_err(|e| self.mcap_err(e))?;
                let id = self
                    .w
                    .add_channel(schema, topic, "protobuf", &BTreeMap::new())
                    .map_err(|e| self.mcap_err(e))?;
                self.channels.insert(topic.to_string(), id);
                id
            }
        };
        let ns = (t.max(0.0) * 1e9).round() as u64;
        self.seq = self.seq.wrapping_add(1);
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence: self.seq,
            log_time: ns,
            publish_time: ns,
        };
        self.w.write_to_known_channel(&header, data).map_err(|e| self.mcap_err(e))
    }

    /// A well-known Foxglove message.
    fn write<M: Encode>(&mut self, topic: &str, t: f64, msg: &M) -> Result<(), RecordError> {
        let schema = M::get_schema().expect("foxglove's schemas carry their descriptors");
        let mut buf = Vec::with_capacity(msg.encoded_len().unwrap_or(256));
        msg.encode(&mut buf).expect("a Vec grows as needed");
        self.write_raw(topic, &schema.name, &schema.data, t, &buf)
    }

    /// A `gallop.record` message.
    fn write_own<M: prost::Message>(
        &mut self,
        topic: &str,
        name: &str,
        t: f64,
        msg: &M,
    ) -> Result<(), RecordError> {
        self.write_raw(topic, name, pb::FILE_DESCRIPTOR_SET, t, &msg.encode_to_vec())
    }

    /// The links' shapes, each locked to its frame, and the camera's calibration.
    fn robot_model(&mut self) -> Result<(), RecordError> {
        let grey = Color { r: 0.75, g: 0.75, b: 0.78, a: 1.0 };
        let mut entities: BTreeMap<&str, SceneEntity> = BTreeMap::new();
        for v in &self.kin.visuals {
            let e = entities.entry(v.link.as_str()).or_insert_with(|| SceneEntity {
                timestamp: Some(stamp(0.0)),
                frame_id: v.link.clone(),
                id: format!("robot/{}", v.link),
                frame_locked: true,
                ..Default::default()
            });
            let p = Some(pose(v.pos, v.rot));
            match v.shape {
                Shape::Box(s) => {
                    e.cubes.push(CubePrimitive { pose: p, size: Some(v3(s)), color: Some(grey) })
                }
                Shape::Cylinder { radius, length } => e.cylinders.push(CylinderPrimitive {
                    pose: p,
                    size: Some(v3([2.0 * radius, 2.0 * radius, length])),
                    bottom_scale: 1.0,
                    top_scale: 1.0,
                    color: Some(grey),
                }),
                Shape::Sphere(r) => e.spheres.push(SpherePrimitive {
                    pose: p,
                    size: Some(v3([2.0 * r; 3])),
                    color: Some(Color { r: 0.2, g: 0.2, b: 0.2, a: 1.0 }),
                }),
            }
        }
        let update = SceneUpdate { deletions: vec![], entities: entities.into_values().collect() };
        self.write(topic::ROBOT, 0.0, &update)?;
        if let Some(c) = self.camera.clone() {
            let (fx, fy) =
                (c.width as f64 / 2.0 / c.tan_h as f64, c.height as f64 / 2.0 / c.tan_v as f64);
            let (cx, cy) = (c.width as f64 / 2.0, c.height as f64 / 2.0);
            let cal = CameraCalibration {
                timestamp: Some(stamp(0.0)),
                frame_id: OPTICAL_FRAME.into(),
                width: c.width,
                height: c.height,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
                k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: vec![fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            };
            self.write(topic::CALIBRATION, 0.0, &cal)?;
        }
        Ok(())
    }

    /// The terrain as boxes (`(centre, full size)`, world frame), written once.
    pub fn terrain(
        &mut self,
        t: f64,
        boxes: impl IntoIterator<Item = ([f32; 3], [f32; 3])>,
    ) -> Result<(), RecordError> {
        let color = Color { r: 0.45, g: 0.5, b: 0.45, a: 1.0 };
        let cubes = boxes
            .into_iter()
            .map(|(c, s)| CubePrimitive {
                pose: Some(pose(c, [0.0, 0.0, 0.0, 1.0])),
                size: Some(v3(s)),
                color: Some(color),
            })
            .collect();
        let e = SceneEntity {
            timestamp: Some(stamp(t)),
            frame_id: WORLD_FRAME.into(),
            id: "terrain".into(),
            cubes,
            ..Default::default()
        };
        self.write(topic::TERRAIN, t, &SceneUpdate { deletions: vec![], entities: vec![e] })
    }

    /// The robot's pose, link frames and joint states at `t`.
    pub fn robot(&mut self, t: f64, s: &RobotFrame) -> Result<(), RecordError> {
        let ts = Some(stamp(t));
        let tf = |parent: &str, child: &str, p: [f32; 3], r: [f32; 4]| FrameTransform {
            timestamp: ts,
            parent_frame_id: parent.into(),
            child_frame_id: child.into(),
            translation: Some(v3(p)),
            rotation: Some(quat(r)),
        };
        let mut transforms = vec![tf(WORLD_FRAME, &self.kin.root, s.pos, s.rot)];
        transforms.extend(self.kin.joint_transforms(s.q).map(|(p, c, t, r)| tf(p, c, t, r)));
        if let Some(c) = &self.camera {
            transforms.push(tf(&self.kin.root, CAMERA_FRAME, c.pos, c.rot));
            transforms.push(tf(CAMERA_FRAME, OPTICAL_FRAME, [0.0; 3], OPTICAL_ROT));
        }
        self.write(topic::TF, t, &FrameTransforms { transforms })?;
        let joints = self
            .joint_names
            .iter()
            .enumerate()
            .map(|(j, name)| JointState {
                name: name.clone(),
                position: s.q.get(j).map(|&x| x as f64),
                velocity: s.dq.get(j).map(|&x| x as f64),
                acceleration: None,
                effort: s.tau.get(j).map(|&x| x as f64),
            })
            .collect();
        self.write(topic::JOINT_STATES, t, &JointStates { timestamp: ts, joints })
    }

    /// The velocity command (v_x, v_y, yaw rate).
    pub fn command(&mut self, t: f64, c: [f32; 3]) -> Result<(), RecordError> {
        self.write_own(
            topic::COMMAND,
            "gallop.record.Command",
            t,
            &pb::Command { t, lin_vel_x: c[0], lin_vel_y: c[1], ang_vel_z: c[2] },
        )
    }

    /// The policy's output and the joint targets made from it.
    pub fn action(&mut self, t: f64, raw: &[f32], target: &[f32]) -> Result<(), RecordError> {
        let msg = pb::Action {
            t,
            joints: self.joint_names.clone(),
            raw: raw.to_vec(),
            target: target.to_vec(),
        };
        self.write_own(topic::ACTION, "gallop.record.Action", t, &msg)
    }

    /// One step's reward terms (weighted, x dt) and their sum.
    pub fn reward(&mut self, t: f64, total: f32, terms: &[(&str, f32)]) -> Result<(), RecordError> {
        let terms =
            terms.iter().map(|&(name, value)| pb::Term { name: name.into(), value }).collect();
        self.write_own(topic::REWARD, "gallop.record.Reward", t, &pb::Reward { t, total, terms })
    }

    /// A `[h, w]` depth image in metres (row 0 at the top), as the policy saw it.
    pub fn depth(&mut self, t: f64, img: &[f32], h: usize, w: usize) -> Result<(), RecordError> {
        self.image(topic::DEPTH, OPTICAL_FRAME, t, img, h, w)
    }

    /// The cube map: `faces.len()` faces of `[s, s]`, named by `names`.
    pub fn cube_map(
        &mut self,
        t: f64,
        faces: &[f32],
        s: usize,
        names: &[&str],
    ) -> Result<(), RecordError> {
        for (k, name) in names.iter().enumerate() {
            let Some(face) = faces.get(k * s * s..(k + 1) * s * s) else { break };
            let topic = format!("{}/{name}", topic::CUBE_MAP);
            let root = self.kin.root.clone();
            self.image(&topic, &root, t, face, s, s)?;
        }
        Ok(())
    }

    fn image(
        &mut self,
        topic: &str,
        frame: &str,
        t: f64,
        img: &[f32],
        h: usize,
        w: usize,
    ) -> Result<(), RecordError> {
        let msg = RawImage {
            timestamp: Some(stamp(t)),
            frame_id: frame.into(),
            width: w as u32,
            height: h as u32,
            encoding: "32FC1".into(),
            step: (w * 4) as u32,
            data: le_bytes(img).into(),
        };
        self.write(topic, t, &msg)
    }

    /// A log line (safety-state changes, episode ends) from `name` (the component).
    pub fn log(
        &mut self,
        t: f64,
        level: Level,
        name: &str,
        message: &str,
    ) -> Result<(), RecordError> {
        let msg = Log {
            timestamp: Some(stamp(t)),
            level: level as i32,
            message: message.into(),
            name: name.into(),
            file: String::new(),
            line: 0,
        };
        self.write(topic::LOG, t, &msg)
    }

    /// Abandons the recording (an episode cut short by a shutdown): its `.part` file goes.
    pub fn discard(self) {
        let part = self.part.clone();
        drop(self);
        let _ = std::fs::remove_file(part);
    }

    /// Writes the summary and index, syncs, and moves the file to its final path.
    pub fn finish(mut self) -> Result<PathBuf, RecordError> {
        self.w.finish().map_err(|e| self.mcap_err(e))?;
        let io = |source| RecordError::Io { path: self.path.clone(), source };
        let file = self.w.into_inner().into_inner().map_err(|e| io(e.into_error()))?;
        file.sync_all().map_err(io)?;
        std::fs::rename(&self.part, &self.path).map_err(io)?;
        Ok(self.path)
    }
}
