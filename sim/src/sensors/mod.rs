//! Exteroception by ray casts: the robot's limited, noisy front view and the privileged views.
//!
//! Rays see only the terrain, never a robot. Two backends cast them ([`RayScene`]):
//! - `terrain_bvh` (default): parry's SAH-built `Bvh` over the obstacle boxes alone
//!   (parry's ray-AABB cast at the leaves: the boxes are axis-aligned), the floor's top face
//!   as a plane with the tiles' holes cut out, the floor slabs only for rays that go below
//!   it, the ground half-space analytically. Built once per world (the terrain is static).
//!   The sensors cast whole images and foot grids through it as bundles
//!   ([`TerrainRays::cast_bundle`], rays as [`Rays`]): the boxes near each 8 x 8 block of
//!   rays are gathered once, the floor slabs' top faces standing in for the floor plane, and
//!   eight rays at a time test them in SIMD lanes, several times the rate of casting the
//!   same rays one by one (`gallop bench sim` prints both).
//! - `query_pipeline`: rapier's query pipeline over the physics world with dynamic bodies
//!   excluded. The same hits (a test casts 20,000 random rays through both); it traverses
//!   the broad-phase tree, which also holds every robot collider and is built by incremental
//!   insertion, and is several times slower here (`gallop bench sim` prints both).
//! - [`render_depth`]: the front depth camera (pinhole; a pixel holds the depth along the
//!   optical axis in metres, clipped to `far`; 0 means "no reading").
//! - [`render_cube`]: the privileged cube map, five 90-degree egocentric faces (front, up,
//!   down, left, right) around the base, in the yaw-aligned frame.
//! - [`foot_depth`]: a small grid of downward rays around each foot.
//! - [`apply_noise`] / [`blind`]: the stereo noise model and the obstructed-camera mode.
//! - [`CameraRig`]: one robot's camera (randomised pose, FOV, blind and offset variants) and
//!   its 10 Hz refresh with latency.
//!
//! All outputs are finite by construction.
use crate::terrain::Terrain;
use rand::SeedableRng;
use rand::rngs::SmallRng;
use rand::{Rng, rngs::StdRng};
use rand_distr::{Distribution, Geometric, StandardNormal};
use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::parry::bounding_volume::{Aabb, BoundingVolume};
use rapier3d::parry::partitioning::{Bvh, BvhBuildStrategy};
use rapier3d::parry::query::RayCast;
use rapier3d::prelude::*;
use std::cell::RefCell;
use std::collections::VecDeque;
use wide::f32x8;

mod config;
pub use config::{CUBE_FACES, CubeConfig, DepthConfig, FootConfig, RayBackend, SensorConfig};

/// Pinhole intrinsics of one camera (tangents of the half fields of view).
#[derive(Debug, Clone, Copy)]
pub struct Pinhole {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// tan(hfov / 2).
    pub tan_h: f32,
    /// tan(vfov / 2).
    pub tan_v: f32,
}

impl Pinhole {
    /// From fields of view in degrees.
    pub fn from_fov(height: usize, width: usize, hfov_deg: f32, vfov_deg: f32) -> Self {
        Self {
            height,
            width,
            tan_h: (hfov_deg.to_radians() / 2.0).tan(),
            tan_v: (vfov_deg.to_radians() / 2.0).tan(),
        }
    }
}

/// The static terrain for the `terrain_bvh` backend: obstacle boxes in a SAH-built parry
/// BVH, the ground half-space below them, and (built from a [`Terrain`]) the tiles' floor:
/// its top face at z = 0 is tested analytically (a plane with the tile's holes cut out), and
/// its slabs, whose walls line the gaps and pits, only for rays that go below z = 0.
#[derive(Clone)]
pub struct TerrainRays {
    obstacles: Boxes,
    floor: Option<(Terrain, Boxes)>,
    ground_z: f32,
}

/// Axis-aligned boxes in a BVH (each box is its own AABB, so parry's ray-AABB cast is the
/// exact cuboid cast).
#[derive(Clone)]
struct Boxes {
    bvh: Bvh,
    aabbs: Vec<Aabb>,
}

impl Boxes {
    fn new(boxes: impl IntoIterator<Item = ([f32; 3], [f32; 3])>) -> Self {
        let aabbs: Vec<Aabb> = boxes
            .into_iter()
            .map(|(c, h)| {
                Aabb::new(Vector::from(c) - Vector::from(h), Vector::from(c) + Vector::from(h))
            })
            .collect();
        Self { bvh: Bvh::from_leaves(BvhBuildStrategy::Binned, &aabbs), aabbs }
    }

    /// The boxes that meet `aabb`.
    fn meeting(&self, aabb: &Aabb) -> Vec<Aabb> {
        if self.aabbs.is_empty() {
            return Vec::new();
        }
        self.bvh.intersect_aabb(aabb).map(|i| self.aabbs[i as usize]).collect()
    }

    fn cast(&self, ray: &Ray, best: f32) -> Option<f32> {
        if self.aabbs.is_empty() {
            return None;
        }
        self.bvh
            .cast_ray(ray, best, |i, best| self.aabbs[i as usize].cast_local_ray(ray, best, true))
            .map(|(_, t)| t)
    }
}

impl TerrainRays {
    /// From box centres and half extents, and the ground height (no floor grid).
    pub fn new(boxes: impl IntoIterator<Item = ([f32; 3], [f32; 3])>, ground_z: f32) -> Self {
        Self { obstacles: Boxes::new(boxes), floor: None, ground_z }
    }

    /// The curriculum grid: obstacles, floor and the ground `pit_depth` below.
    pub fn from_terrain(t: &Terrain) -> Self {
        let obstacles =
            Boxes::new(t.tiles.iter().flat_map(|x| &x.boxes).map(|b| (b.center, b.half)));
        let slabs = Boxes::new(t.tiles.iter().flat_map(|x| &x.floor).map(|b| (b.center, b.half)));
        Self { obstacles, floor: Some((t.clone(), slabs)), ground_z: -t.cfg.pit_depth }
    }

    /// Time of impact of `ray` within `max`, if any.
    pub fn cast(&self, ray: &Ray, max: f32) -> Option<f32> {
        let (mut best, mut hit, below) = self.cast_floor(ray, max);
        let mut keep = |t: Option<f32>, best: &mut f32| {
            if let Some(t) = t.filter(|&t| t <= *best) {
                *best = t;
                hit = true;
            }
        };
        if below {
            keep(self.floor.as_ref().and_then(|(_, slabs)| slabs.cast(ray, best)), &mut best);
        }
        keep(self.obstacles.cast(ray, best), &mut best);
        hit.then_some(best)
    }

    /// The ground half-space and the floor's top face: the nearest time within `max` (`max`
    /// when neither is hit), whether one was hit, and whether the ray may meet a floor slab
    /// (it crosses z = 0 over a hole within that time, or starts below z = 0).
    #[inline]
    fn cast_floor(&self, ray: &Ray, max: f32) -> (f32, bool, bool) {
        let (o, d) = (ray.origin, ray.dir);
        let (mut best, mut hit) = (max, false);
        let ground = if d.z < 0.0 {
            Some(((self.ground_z - o.z) / d.z).max(0.0))
        } else {
            (o.z <= self.ground_z).then_some(0.0)
        };
        if let Some(t) = ground.filter(|&t| t <= best) {
            (best, hit) = (t, true);
        }
        let Some((terrain, _)) = &self.floor else { return (best, hit, false) };
        // Above the floor, a ray reaches the slabs only through their top face, unless it
        // crosses z = 0 over a hole; from below z = 0 it may meet a slab's wall.
        let below = if o.z > 0.0 && d.z < 0.0 {
            let t = -o.z / d.z;
            let (x, y) = (o.x + d.x * t, o.y + d.y * t);
            if t > best {
                false
            } else if terrain.tile_at(x, y).is_some_and(|tile| tile.has_floor(x, y)) {
                (best, hit) = (t, true);
                false
            } else {
                true
            }
        } else {
            o.z <= 0.0
        };
        (best, hit, below)
    }

    /// Casts every ray of `rays` within `max` into `out` (`max` where nothing is hit): the
    /// same times as [`cast`](Self::cast) ray by ray, found faster. The boxes (obstacles and
    /// floor slabs, whose top faces are the floor) that the bundle's bounding box meets are
    /// taken from the BVHs once; then each run of [`GROUP`] consecutive rays keeps those that
    /// meet its own bounding box and tests them eight rays at a time (one SIMD lane per
    /// ray), after the ground half-space. Callers order the rays so that neighbours look at
    /// the same patch of the scene ([`pinhole_rays`]: 8 x 8 pixel blocks).
    pub fn cast_bundle(&self, rays: &Rays, max: f32, out: &mut [f32]) {
        let n = rays.len();
        assert_eq!(n, out.len(), "one output per ray");
        let groups: Vec<Aabb> =
            (0..n).step_by(GROUP).map(|g| rays.segments_aabb(g..(g + GROUP).min(n), max)).collect();
        let whole = groups.iter().fold(Aabb::new_invalid(), |a, b| a.merged(b));
        let mut coarse = self.obstacles.meeting(&whole);
        if let Some((_, slabs)) = &self.floor {
            coarse.extend(slabs.meeting(&whole));
        }
        let mut near: Vec<[f32x8; 6]> = Vec::new();
        for (g, bounds) in groups.iter().enumerate() {
            near.clear();
            near.extend(coarse.iter().filter(|b| overlap(b, bounds)).map(|b| {
                let s = |x: f32| f32x8::splat(x);
                [s(b.mins.x), s(b.mins.y), s(b.mins.z), s(b.maxs.x), s(b.maxs.y), s(b.maxs.z)]
            }));
            for p in (g * GROUP..((g + 1) * GROUP).min(n)).step_by(LANES) {
                let best = self.cast_packet(rays, p, max, &near);
                let len = LANES.min(n - p);
                out[p..p + len].copy_from_slice(&best.to_array()[..len]);
            }
        }
    }

    /// Rays `first..first + 8` of `rays` (the last one repeated past the end) against the
    /// ground and `boxes` (splatted corners: min x, y, z, max x, y, z): the slab test.
    #[inline]
    fn cast_packet(&self, rays: &Rays, first: usize, max: f32, boxes: &[[f32x8; 6]]) -> f32x8 {
        let last = rays.len() - 1;
        let lane = |v: &Vec<f32>| f32x8::new(std::array::from_fn(|l| v[(first + l).min(last)]));
        let o = [lane(&rays.origin[0]), lane(&rays.origin[1]), lane(&rays.origin[2])];
        let d = [lane(&rays.dir[0]), lane(&rays.dir[1]), lane(&rays.dir[2])];
        // 1 / d with zero components nudged to a tiny value of their sign: no 0 x inf below.
        let tiny = f32x8::splat(1e-30);
        let inv = d.map(|d| f32x8::ONE / d.abs().simd_lt(tiny).select(tiny.copysign(d), d));
        let (zero, far) = (f32x8::ZERO, f32x8::splat(max));
        let gz = f32x8::splat(self.ground_z);
        let down = ((gz - o[2]) * inv[2]).fast_max(zero);
        let ground = d[2].simd_lt(zero).select(down, o[2].simd_le(gz).select(zero, far));
        let mut best = ground.fast_min(far);
        for b in boxes {
            let (mut tmin, mut tmax) = (zero, best);
            for k in 0..3 {
                let (t1, t2) = ((b[k] - o[k]) * inv[k], (b[k + 3] - o[k]) * inv[k]);
                tmin = tmin.fast_max(t1.fast_min(t2));
                tmax = tmax.fast_min(t1.fast_max(t2));
            }
            best = tmin.simd_le(tmax).select(tmin, best);
        }
        best
    }
}

/// Rays as structure of arrays (`origin[axis][ray]`), what [`TerrainRays::cast_bundle`] casts.
#[derive(Debug, Clone, Default)]
pub struct Rays {
    /// Origins, per axis.
    pub origin: [Vec<f32>; 3],
    /// Directions, per axis (a time of impact is in units of their length).
    pub dir: [Vec<f32>; 3],
}

impl Rays {
    /// Number of rays.
    pub fn len(&self) -> usize {
        self.origin[0].len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Forgets every ray (keeps the buffers).
    pub fn clear(&mut self) {
        self.origin.iter_mut().chain(self.dir.iter_mut()).for_each(Vec::clear);
    }
    /// Appends a ray.
    pub fn push(&mut self, origin: Vector, dir: Vector) {
        for k in 0..3 {
            self.origin[k].push(origin[k]);
            self.dir[k].push(dir[k]);
        }
    }
    /// Ray `i`.
    pub fn get(&self, i: usize) -> Ray {
        let v = |a: &[Vec<f32>; 3]| Vector::new(a[0][i], a[1][i], a[2][i]);
        Ray::new(v(&self.origin), v(&self.dir))
    }

    /// The bounding box of the segments `origin + t dir`, t in [0, max], of rays `range`.
    fn segments_aabb(&self, range: std::ops::Range<usize>, max: f32) -> Aabb {
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for k in 0..3 {
            for (&o, &d) in self.origin[k][range.clone()].iter().zip(&self.dir[k][range.clone()]) {
                let (a, b) = (o, o + d * max);
                let (a, b) = if a < b { (a, b) } else { (b, a) };
                lo[k] = if a < lo[k] { a } else { lo[k] };
                hi[k] = if b > hi[k] { b } else { hi[k] };
            }
        }
        Aabb::new(Vector::from(lo), Vector::from(hi))
    }
}

/// Rays cast together share one candidate list per this many (an 8 x 8 pixel block).
pub const GROUP: usize = 64;
/// Rays cast at once (an AVX register of f32).
pub const LANES: usize = 8;

/// Whether two boxes overlap (touching counts).
fn overlap(a: &Aabb, b: &Aabb) -> bool {
    (0..3).all(|k| a.mins[k] <= b.maxs[k] && b.mins[k] <= a.maxs[k])
}

/// What the sensors cast rays against: the terrain only.
pub enum RayScene<'a> {
    /// The static terrain BVH.
    Terrain(&'a TerrainRays),
    /// rapier's query pipeline with dynamic bodies (robots) excluded.
    Pipeline(QueryPipeline<'a>),
}

impl RayScene<'_> {
    /// rapier's query pipeline over `physics`, robots excluded.
    pub fn pipeline(physics: &PhysicsWorld) -> RayScene<'_> {
        RayScene::Pipeline(physics.query_pipeline_with_filter(QueryFilter::exclude_dynamic()))
    }

    /// Time of impact of `ray` within `max`, or `max` when nothing is hit.
    #[inline]
    pub fn cast(&self, ray: &Ray, max: f32) -> f32 {
        match self {
            RayScene::Terrain(t) => t.cast(ray, max),
            RayScene::Pipeline(qp) => qp.cast_ray(ray, max, true).map(|(_, t)| t),
        }
        .unwrap_or(max)
    }

    /// Casts every ray of `rays` within `max` into `out` (`max` where nothing is hit); see
    /// [`TerrainRays::cast_bundle`].
    pub fn cast_bundle(&self, rays: &Rays, max: f32, out: &mut [f32]) {
        match self {
            RayScene::Terrain(t) => t.cast_bundle(rays, max, out),
            RayScene::Pipeline(_) => {
                out.iter_mut().enumerate().for_each(|(i, o)| *o = self.cast(&rays.get(i), max))
            }
        }
    }
}

/// Renders a depth image looking along `frame`'s +x (image right is -y, image up +z), into
/// `out` (`[height, width]`, row-major, row 0 at the top). Each pixel is the depth along the
/// optical axis, clipped to `far` (the ray direction has unit forward component, so the time
/// of impact is that depth).
pub fn render_depth(qp: &RayScene, frame: Pose, cam: &Pinhole, far: f32, out: &mut [f32]) {
    assert_eq!(out.len(), cam.height * cam.width, "depth buffer must be [height, width]");
    thread_local! {
        /// The pixel order, rays and depths of the last image, kept so that an image
        /// allocates nothing (at 48 x 64 they are 100 KB, which the allocator would
        /// otherwise take fresh from the kernel for each frame).
        static SCRATCH: RefCell<(Vec<usize>, Rays, Vec<f32>)> = RefCell::new(Default::default());
    }
    SCRATCH.with_borrow_mut(|(order, rays, depth)| {
        fill_pinhole_rays(frame, cam, order, rays);
        depth.resize(rays.len(), 0.0);
        qp.cast_bundle(rays, far, depth);
        for (&k, &d) in order.iter().zip(depth.iter()) {
            out[k] = d;
        }
    })
}

/// The ray of every pixel of `cam` at `frame` (image right is -y, image up +z; each
/// direction has unit component along the optical axis, so a time of impact is a depth), in
/// the order the sensors cast them: 8 x 8 pixel blocks, so that each group of rays cast
/// together looks at one patch; with each ray's row-major pixel index.
pub fn pinhole_rays(frame: Pose, cam: &Pinhole) -> (Vec<usize>, Rays) {
    let (mut order, mut rays) = (Vec::new(), Rays::default());
    fill_pinhole_rays(frame, cam, &mut order, &mut rays);
    (order, rays)
}

/// [`pinhole_rays`] into buffers.
fn fill_pinhole_rays(frame: Pose, cam: &Pinhole, order: &mut Vec<usize>, rays: &mut Rays) {
    let r = frame.rotation;
    let (fwd, left, up) = (r * Vector::X, r * Vector::Y, r * Vector::Z);
    let axis = |k: usize, n: usize, tan: f32| ((k as f32 + 0.5) / n as f32 * 2.0 - 1.0) * tan;
    let (h, w) = (cam.height, cam.width);
    let columns: Vec<Vector> = (0..w).map(|j| fwd - left * axis(j, w, cam.tan_h)).collect();
    order.clear();
    rays.clear();
    order.reserve(h * w);
    for i0 in (0..h).step_by(8) {
        for j0 in (0..w).step_by(8) {
            for i in i0..(i0 + 8).min(h) {
                let v = up * axis(i, h, cam.tan_v);
                for (j, c) in columns.iter().enumerate().take((j0 + 8).min(w)).skip(j0) {
                    order.push(i * w + j);
                    rays.push(frame.translation, *c - v);
                }
            }
        }
    }
}

/// The cube map's pinhole (90 degrees each way).
pub fn cube_pinhole(cfg: &CubeConfig) -> Pinhole {
    Pinhole { height: cfg.resolution, width: cfg.resolution, tan_h: 1.0, tan_v: 1.0 }
}

/// The five cube-map face frames (front, up, down, left, right) around `pos` with heading `yaw`.
pub fn cube_frames(pos: Vector, yaw: f32) -> [Pose; 5] {
    let h = Rotation::from_rotation_z(yaw);
    let face = |r: Rotation| Pose::from_parts(pos, h * r);
    use std::f32::consts::FRAC_PI_2;
    [
        face(Rotation::IDENTITY),
        face(Rotation::from_rotation_y(-FRAC_PI_2)),
        face(Rotation::from_rotation_y(FRAC_PI_2)),
        face(Rotation::from_rotation_z(FRAC_PI_2)),
        face(Rotation::from_rotation_z(-FRAC_PI_2)),
    ]
}

/// Renders the cube map (`[5, res, res]`, faces in [`CUBE_FACES`] order) around `pos`.
pub fn render_cube(qp: &RayScene, pos: Vector, yaw: f32, cfg: &CubeConfig, out: &mut [f32]) {
    let n = cfg.resolution;
    assert_eq!(out.len(), 5 * n * n, "cube buffer must be [5, res, res]");
    let cam = cube_pinhole(cfg);
    for (f, frame) in cube_frames(pos, yaw).into_iter().enumerate() {
        render_depth(qp, frame, &cam, cfg.range, &mut out[f * n * n..(f + 1) * n * n]);
    }
}

/// Downward depth from each foot centre on a `grid x grid` pattern (heading-aligned), into
/// `out` (`[4, grid * grid]`), clipped to `range`.
pub fn foot_depth(qp: &RayScene, feet: &[Vector; 4], yaw: f32, cfg: &FootConfig, out: &mut [f32]) {
    let g = cfg.grid;
    assert_eq!(out.len(), cfg.len(), "foot buffer must be [4, grid^2]");
    let h = Rotation::from_rotation_z(yaw);
    let half = (g as f32 - 1.0) / 2.0;
    let mut rays = Rays::default();
    for p in feet {
        for a in 0..g {
            for b in 0..g {
                let off = h * Vector::new(
                    (a as f32 - half) * cfg.spacing,
                    (b as f32 - half) * cfg.spacing,
                    0.0,
                );
                rays.push(*p + off, -Vector::Z);
            }
        }
    }
    qp.cast_bundle(&rays, cfg.range, out);
}

/// The stereo noise model on a clean image (`[h, w]`, metres): readings below `near` become 0
/// (invalid), depth-dependent Gaussian noise (std from `near_std` to `far_std`, growing with
/// depth squared), occlusion blocks of a random constant depth (0 when nearer than `near`),
/// per-pixel dropouts; result
/// clipped to [0, far]. The per-pixel draws come from a fast generator seeded from `rng`
/// (so the image is still a function of the seed): ChaCha cost a third of a frame's render.
pub fn apply_noise(img: &mut [f32], h: usize, w: usize, cfg: &DepthConfig, rng: &mut StdRng) {
    let mut px = SmallRng::from_rng(rng);
    for x in img.iter_mut() {
        if *x < cfg.near {
            *x = 0.0;
            continue;
        }
        let s = (*x / cfg.far).min(1.0);
        let std = cfg.near_std + (cfg.far_std - cfg.near_std) * s * s;
        let n: f32 = px.sample(StandardNormal);
        *x = (*x + std * n).clamp(0.0, cfg.far);
    }
    for _ in 0..cfg.max_blocks {
        if rng.random::<f32>() >= cfg.block_prob {
            continue;
        }
        let bh = ((h as f32 * rng.random_range(0.05..0.25f32)).ceil() as usize).clamp(1, h);
        let bw = ((w as f32 * rng.random_range(0.1..0.4f32)).ceil() as usize).clamp(1, w);
        let (i0, j0) = (rng.random_range(0..=h - bh), rng.random_range(0..=w - bw));
        // An occluder nearer than stereo's minimum reads 0, as the scene does.
        let value = Some(rng.random_range(0.0..cfg.far)).filter(|&v| v >= cfg.near).unwrap_or(0.0);
        for i in i0..i0 + bh {
            img[i * w + j0..i * w + j0 + bw].fill(value);
        }
    }
    // Dropouts: the gaps between them are geometric, so only the dropped pixels cost a draw.
    if let Some(gap) = (cfg.dropout_prob > 0.0)
        .then(|| Geometric::new(cfg.dropout_prob.min(1.0) as f64).ok())
        .flatten()
    {
        let mut k = gap.sample(&mut px);
        while let Some(x) = usize::try_from(k).ok().and_then(|k| img.get_mut(k)) {
            *x = 0.0;
            k = k.saturating_add(1).saturating_add(gap.sample(&mut px));
        }
    }
}

/// The obstructed camera: every pixel a near-object reading in [0, `blind_max`].
pub fn blind(img: &mut [f32], cfg: &DepthConfig, rng: &mut StdRng) {
    for x in img.iter_mut() {
        *x = rng.random_range(0.0..=cfg.blind_max);
    }
}

/// One robot's camera for an episode: its randomised mount and FOV, its variant, and the
/// frames in flight (taken but not yet delivered, for the latency).
#[derive(Debug, Clone)]
pub struct CameraRig {
    /// Camera pose in the base frame (offset and pitch included).
    pub mount: Pose,
    /// Intrinsics for this episode.
    pub pinhole: Pinhole,
    /// Obstructed for the episode.
    pub blind: bool,
    /// Raised by this much (m) for the episode.
    pub z_offset: f32,
    in_flight: VecDeque<(f64, u64, Vec<f32>)>,
    delivered: (u64, Vec<f32>),
}

impl CameraRig {
    /// Draws this episode's camera: the blind and offset variants, and with `randomise` the
    /// domain-randomised pose and FOV.
    pub fn sample(cfg: &DepthConfig, randomise: bool, rng: &mut StdRng) -> Self {
        let j = |rng: &mut StdRng, a: f32| {
            if randomise && a > 0.0 { rng.random_range(-a..=a) } else { 0.0 }
        };
        let blind = rng.random::<f32>() < cfg.blind_prob;
        let z_offset = if rng.random::<f32>() < cfg.z_offset_prob {
            rng.random_range(0.0..=cfg.z_offset_max)
        } else {
            0.0
        };
        let pos = Vector::new(
            cfg.pos[0] + j(rng, cfg.rand_pos),
            cfg.pos[1] + j(rng, cfg.rand_pos),
            cfg.pos[2] + j(rng, cfg.rand_pos) + z_offset,
        );
        let pitch = (cfg.pitch_deg + j(rng, cfg.rand_pitch_deg)).to_radians();
        let [lo, hi] = cfg.rand_hfov_deg;
        let hfov = if randomise && hi > lo { rng.random_range(lo..=hi) } else { cfg.hfov_deg };
        let vfov = cfg.vfov_deg * hfov / cfg.hfov_deg;
        let [h, w] = cfg.resolution;
        Self {
            mount: Pose::from_parts(pos, Rotation::from_rotation_y(pitch)),
            pinhole: Pinhole::from_fov(h, w, hfov, vfov),
            blind,
            z_offset,
            in_flight: VecDeque::new(),
            delivered: (0, vec![0.0; h * w]),
        }
    }

    /// The nominal camera: no randomisation, no variant.
    pub fn nominal(cfg: &DepthConfig) -> Self {
        let [h, w] = cfg.resolution;
        let pos = Vector::from(cfg.pos);
        Self {
            mount: Pose::from_parts(pos, Rotation::from_rotation_y(cfg.pitch_deg.to_radians())),
            pinhole: Pinhole::from_fov(h, w, cfg.hfov_deg, cfg.vfov_deg),
            blind: false,
            z_offset: 0.0,
            in_flight: VecDeque::new(),
            delivered: (0, vec![0.0; h * w]),
        }
    }

    /// Takes a frame at time `now` from base pose `base` (rendered, then noised or blinded).
    /// `id` names the frame (unique per actor) so a chunk can pool repeated frames.
    pub fn capture(
        &mut self,
        qp: &RayScene,
        base: Pose,
        now: f64,
        id: u64,
        cfg: &DepthConfig,
        rng: &mut StdRng,
    ) {
        let mut img = vec![0.0; self.pinhole.height * self.pinhole.width];
        render_depth(qp, base * self.mount, &self.pinhole, cfg.far, &mut img);
        if self.blind {
            blind(&mut img, cfg, rng);
        } else if cfg.noise {
            apply_noise(&mut img, self.pinhole.height, self.pinhole.width, cfg, rng);
        }
        self.in_flight.push_back((now, id, img));
    }

    /// The frame the policy sees at `now`: the newest one taken at least `latency` ago (at
    /// the start of an episode, before any is that old, the oldest one).
    pub fn deliver(&mut self, now: f64, latency: f32) -> (u64, &[f32]) {
        while let Some((t, _, _)) = self.in_flight.front() {
            let ready = *t + latency as f64 <= now + 1e-6;
            if !ready && self.delivered.0 != 0 {
                break;
            }
            let (_, id, img) = self.in_flight.pop_front().unwrap();
            self.delivered = (id, img);
            if !ready {
                break;
            }
        }
        (self.delivered.0, &self.delivered.1)
    }

    /// The frame delivered last (id 0 before any).
    pub fn delivered(&self) -> (u64, &[f32]) {
        (self.delivered.0, &self.delivered.1)
    }

    /// Forgets frames of the last episode.
    pub fn clear(&mut self) {
        self.in_flight.clear();
        self.delivered.0 = 0;
    }
}

#[cfg(test)]
mod tests;
