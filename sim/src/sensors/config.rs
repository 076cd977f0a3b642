//! `[sensors]`: what the actors render (the front depth camera with its noise, latency and
//! variants, the cube map, the foot depth) and which ray backend casts it.
use serde::{Deserialize, Serialize};

/// `[sensors]`: what the actors render.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    /// Render the sensors at all. Default false (proprioceptive training needs none).
    pub enabled: bool,
    /// Ray backend: "terrain_bvh" or "query_pipeline" (see the module doc). Default
    /// "terrain_bvh".
    pub backend: RayBackend,
    /// The front depth camera.
    pub depth: DepthConfig,
    /// The privileged cube map.
    pub cube: CubeConfig,
    /// The privileged foot depth.
    pub foot: FootConfig,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            backend: RayBackend::TerrainBvh,
            depth: DepthConfig::default(),
            cube: CubeConfig::default(),
            foot: FootConfig::default(),
        }
    }
}

/// `[sensors.depth]`: the front camera (a RealSense D435i on the Lite3).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    /// Image size [height, width]: the presets are [24, 32] (tests) and [48, 64] (full).
    /// Default [24, 32].
    pub resolution: [usize; 2],
    /// Horizontal field of view (deg). Default 87 (D435i).
    pub hfov_deg: f32,
    /// Vertical field of view (deg). Default 58 (D435i).
    pub vfov_deg: f32,
    /// Camera position in the base frame (m). Default [0.255, 0, 0.03] (no official mount
    /// pose exists; this is the Lite3 training repo's camera hint).
    pub pos: [f32; 3],
    /// Downward pitch (deg). Default 26 (same source).
    pub pitch_deg: f32,
    /// Readings nearer than this are invalid (0): stereo's minimum distance (m). Default 0.12.
    pub near: f32,
    /// Range clip (m). Default 2.0.
    pub far: f32,
    /// Refresh rate (Hz); a frame repeats between refreshes. Default 10.
    pub refresh_hz: f32,
    /// A frame reaches the policy this long after it was taken (s). Default 0.1.
    pub latency_s: f32,
    /// Stereo noise std at the near end (m). Default 0.02.
    pub near_std: f32,
    /// Stereo noise std at `far`; the std grows with depth squared in between (m). Default 0.08.
    pub far_std: f32,
    /// Per frame, each of `max_blocks` occlusion blocks appears with this probability.
    /// Default 0.1.
    pub block_prob: f32,
    /// Occlusion blocks per frame at most. Default 3.
    pub max_blocks: usize,
    /// Per-pixel dropout (reading 0) probability. Default 0.01.
    pub dropout_prob: f32,
    /// Fraction of robots whose camera is obstructed for the episode (blind variant).
    /// Default 0.05.
    pub blind_prob: f32,
    /// A blind camera reads uniform near-object values in [0, this] (m). Default 0.15.
    pub blind_max: f32,
    /// Fraction of robots whose camera is raised by U[0, z_offset_max] (offset variant).
    /// Default 0.2.
    pub z_offset_prob: f32,
    /// Largest camera z offset (m). Default 0.2.
    pub z_offset_max: f32,
    /// Domain randomisation (PIE): camera position ± this per axis (m). Default 0.01.
    pub rand_pos: f32,
    /// Domain randomisation: pitch ± this (deg). Default 1.
    pub rand_pitch_deg: f32,
    /// Domain randomisation: horizontal FOV range (deg). Default [86, 88].
    pub rand_hfov_deg: [f32; 2],
    /// Apply the noise model. Default true.
    pub noise: bool,
}

impl Default for DepthConfig {
    fn default() -> Self {
        Self {
            resolution: [24, 32],
            hfov_deg: 87.0,
            vfov_deg: 58.0,
            pos: [0.255, 0.0, 0.03],
            pitch_deg: 26.0,
            near: 0.12,
            far: 2.0,
            refresh_hz: 10.0,
            latency_s: 0.1,
            near_std: 0.02,
            far_std: 0.08,
            block_prob: 0.1,
            max_blocks: 3,
            dropout_prob: 0.01,
            blind_prob: 0.05,
            blind_max: 0.15,
            z_offset_prob: 0.2,
            z_offset_max: 0.2,
            rand_pos: 0.01,
            rand_pitch_deg: 1.0,
            rand_hfov_deg: [86.0, 88.0],
            noise: true,
        }
    }
}

/// `[sensors.cube]`: five egocentric depth faces around the base.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CubeConfig {
    /// Face resolution (square). Default 24.
    pub resolution: usize,
    /// Range clip (m). Default 2.0.
    pub range: f32,
}

impl Default for CubeConfig {
    fn default() -> Self {
        Self { resolution: 24, range: 2.0 }
    }
}

/// `[sensors.foot]`: sparse downward depth around each foot.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FootConfig {
    /// Points per side of the square grid around each foot. Default 3 (9 per foot, 36 in all).
    pub grid: usize,
    /// Grid spacing (m). Default 0.08.
    pub spacing: f32,
    /// Range clip below the foot centre (m). Default 1.0.
    pub range: f32,
}

impl Default for FootConfig {
    fn default() -> Self {
        Self { grid: 3, spacing: 0.08, range: 1.0 }
    }
}

impl FootConfig {
    /// Values per robot (four feet).
    pub fn len(&self) -> usize {
        4 * self.grid * self.grid
    }
    /// Whether the grid is empty.
    pub fn is_empty(&self) -> bool {
        self.grid == 0
    }
}

/// `sensors.backend`: what the sensors' rays are cast against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RayBackend {
    /// A SAH-built parry BVH of the static terrain, cast in 8-ray SIMD packets.
    TerrainBvh,
    /// rapier's query pipeline over the physics colliders, robots excluded.
    QueryPipeline,
}

/// Cube-map faces in their stored order.
pub const CUBE_FACES: [&str; 5] = ["front", "up", "down", "left", "right"];

impl SensorConfig {
    /// Checks sizes; errors name the key.
    pub fn validate(&self) -> Result<(), String> {
        let d = &self.depth;
        if d.resolution.contains(&0) || self.cube.resolution == 0 {
            return Err(
                "sensors.depth.resolution and sensors.cube.resolution must be positive".into()
            );
        }
        if !(d.far > d.near && d.near >= 0.0) {
            return Err("sensors.depth: need 0 <= near < far".into());
        }
        if !(d.hfov_deg > 0.0 && d.hfov_deg < 180.0 && d.vfov_deg > 0.0 && d.vfov_deg < 180.0) {
            return Err("sensors.depth.hfov_deg / vfov_deg must be in (0, 180)".into());
        }
        if !(d.refresh_hz > 0.0) {
            return Err("sensors.depth.refresh_hz must be positive".into());
        }
        Ok(())
    }
}
