//! The privileged terrain scan: what a teacher policy reads of the terrain instead of a camera.
//!
//! A body-centred grid of points (legged_gym's 17 x 11 over x in [-0.8, 0.8], y in
//! [-0.5, 0.5] by default), turned with the robot's yaw, and per point two channels: the
//! height of the walkable surface under it relative to the base, and the clearance above that
//! surface (a 2.5D height map reads an overhang's top as a platform; the clearance channel
//! tells a slab to crawl under from a block to climb). Then a small grid under each foot
//! (the foot depth grids): how far below the foot the surface is. Vertical noise and x-y
//! jitter per point and step model the teacher's imperfect map.
//!
//! The values come from the terrain's boxes directly (no rays): a point's column of solid
//! intervals is merged into runs, each run's top is a surface, and the surface nearest the
//! feet (the floor under an overhang, not the overhang's top) is the one read. A
//! [`ScanIndex`] buckets the boxes on a 2D grid once per env, so a point looks at the two or
//! three boxes over it, not the thousands of the grid.
use crate::terrain::{Terrain, TerrainBox};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// `[env.scan]`: the teacher's privileged terrain input.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ScanConfig {
    /// Compute the scan and put it in every chunk (`terrain_scan`). Default false.
    pub enabled: bool,
    /// Grid extent along the body's x (forward), in the yaw frame (m). Default [-0.8, 0.8].
    pub x: [f32; 2],
    /// Grid extent along the body's y (left) (m). Default [-0.5, 0.5].
    pub y: [f32; 2],
    /// Points along x and y. Default [17, 11] (legged_gym's 187).
    pub points: [usize; 2],
    /// Heights relative to the base are clipped to this range (m). Default [-1, 1].
    pub height_clip: [f32; 2],
    /// Clearance above the surface is capped here (m): the value of open sky. Default 1.0.
    pub clearance_max: f32,
    /// Vertical noise, Gaussian std on every height, clearance and foot value (m).
    /// Default 0.02.
    pub z_noise: f32,
    /// Each point is read U[-this, this] away in x and y, drawn per point and step (m).
    /// Default 0.02.
    pub xy_jitter: f32,
    /// Points per side of the square grid under each foot (0: none). Default 3.
    pub foot_grid: usize,
    /// Spacing of the foot grid (m). Default 0.08.
    pub foot_spacing: f32,
    /// Foot values (foot height above the surface) are clipped to ±this (m). Default 0.5.
    pub foot_range: f32,
    /// Append the base's linear velocity in the body frame (3 values, m/s, as the critic's
    /// v_t reads it, no noise): legged_gym's teacher reads it, and with it one frame of
    /// proprioception carries the motion that otherwise takes a history. Default false.
    pub base_velocity: bool,
}

impl Default for ScanConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            x: [-0.8, 0.8],
            y: [-0.5, 0.5],
            points: [17, 11],
            height_clip: [-1.0, 1.0],
            clearance_max: 1.0,
            z_noise: 0.02,
            xy_jitter: 0.02,
            foot_grid: 3,
            foot_spacing: 0.08,
            foot_range: 0.5,
            base_velocity: false,
        }
    }
}

impl ScanConfig {
    /// Grid points (each has a height and a clearance).
    pub fn grid_len(&self) -> usize {
        self.points[0] * self.points[1]
    }

    /// Values per robot: heights, clearances, four foot grids, then the base velocity if
    /// asked for (0 when off).
    pub fn len(&self) -> usize {
        if !self.enabled {
            return 0;
        }
        2 * self.grid_len() + 4 * self.foot_grid * self.foot_grid + 3 * self.base_velocity as usize
    }

    /// Whether the scan is off (no values).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Point `(i, j)` of the grid in the yaw frame (m): `i` along x, `j` along y.
    pub fn point(&self, i: usize, j: usize) -> [f32; 2] {
        let at = |r: [f32; 2], n: usize, k: usize| {
            if n <= 1 {
                (r[0] + r[1]) / 2.0
            } else {
                r[0] + (r[1] - r[0]) * k as f32 / (n - 1) as f32
            }
        };
        [at(self.x, self.points[0], i), at(self.y, self.points[1], j)]
    }

    /// The left-right mirror of a scan row (`len()` values): the grid's columns reversed
    /// across the body's x axis, the left and right feet's grids swapped and reversed, the
    /// base velocity's y negated. None
    /// when the grid is not symmetric about the x axis (`y = [-a, a]`).
    pub fn mirror(&self) -> Option<gallop_proto::mirror::Mirror> {
        if (self.y[0] + self.y[1]).abs() > 1e-6 {
            return None;
        }
        let (nx, ny, fg) = (self.points[0], self.points[1], self.foot_grid);
        let g = nx * ny;
        let mut index = Vec::with_capacity(self.len());
        for channel in 0..2 {
            for i in 0..nx {
                for j in 0..ny {
                    index.push(channel * g + i * ny + (ny - 1 - j));
                }
            }
        }
        for foot in 0..4 {
            for a in 0..fg {
                for b in 0..fg {
                    // Legs FL, FR, HL, HR: the other side's foot, its grid's dy reversed.
                    index.push(2 * g + (foot ^ 1) * fg * fg + a * fg + (fg - 1 - b));
                }
            }
        }
        let mut sign = vec![1.0; index.len()];
        if self.base_velocity {
            let v = index.len();
            index.extend([v, v + 1, v + 2]);
            sign.extend([1.0, -1.0, 1.0]);
        }
        Some(gallop_proto::mirror::Mirror { index, sign })
    }

    /// Checks sizes; errors name the key.
    pub fn validate(&self) -> Result<(), String> {
        if !self.enabled {
            return Ok(());
        }
        if self.points.contains(&0) {
            return Err("env.scan.points must be positive".into());
        }
        if !(self.x[0] <= self.x[1] && self.y[0] <= self.y[1]) {
            return Err("env.scan.x / y: need [low, high]".into());
        }
        if !(self.height_clip[0] < self.height_clip[1]) {
            return Err("env.scan.height_clip: need [low, high]".into());
        }
        if !(self.clearance_max > 0.0 && self.foot_range > 0.0) {
            return Err("env.scan.clearance_max and foot_range must be positive".into());
        }
        if !(self.z_noise >= 0.0 && self.xy_jitter >= 0.0) {
            return Err("env.scan.z_noise and xy_jitter must be >= 0".into());
        }
        Ok(())
    }
}

/// The walkable surface at a point: its height and the free space above it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    /// Height of the surface (world z, m).
    pub top: f32,
    /// Free space above it up to the next solid (m; infinite under open sky).
    pub clearance: f32,
}

/// The terrain's boxes bucketed on a 2D grid, and the ground half-space under everything.
#[derive(Debug, Clone)]
pub struct ScanIndex {
    boxes: Vec<TerrainBox>,
    /// Top of the ground half-space (z): 0 on flat ground, `-pit_depth` under a terrain grid.
    ground_z: f32,
    origin: [f32; 2],
    cell: f32,
    dims: [usize; 2],
    /// Per cell, its box indices: `cell_start[c]..cell_start[c + 1]` into `cell_boxes`.
    cell_start: Vec<u32>,
    cell_boxes: Vec<u32>,
}

/// Solid intervals over one point at most (the terrain stacks two or three).
const MAX_STACK: usize = 16;

impl ScanIndex {
    /// Cell size of the bucket grid (m).
    const CELL: f32 = 0.25;

    /// Flat ground at z = 0 (no terrain grid).
    pub fn flat() -> Self {
        Self::from_boxes(Vec::new(), 0.0)
    }

    /// The index of `terrain`'s boxes, over its ground half-space.
    pub fn from_terrain(terrain: &Terrain) -> Self {
        Self::from_boxes(terrain.boxes().copied().collect(), -terrain.cfg.pit_depth)
    }

    /// The index of `boxes` over a ground half-space whose top is `ground_z`.
    pub fn from_boxes(boxes: Vec<TerrainBox>, ground_z: f32) -> Self {
        let cell = Self::CELL;
        let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
        for b in &boxes {
            for a in 0..2 {
                lo[a] = lo[a].min(b.center[a] - b.half[a]);
                hi[a] = hi[a].max(b.center[a] + b.half[a]);
            }
        }
        if boxes.is_empty() {
            (lo, hi) = ([0.0; 2], [0.0; 2]);
        }
        let dims = [0, 1].map(|a| (((hi[a] - lo[a]) / cell).ceil() as usize).max(1));
        let cell_of =
            |v: f32, a: usize| (((v - lo[a]) / cell).floor().max(0.0) as usize).min(dims[a] - 1);
        let mut lists = vec![Vec::<u32>::new(); dims[0] * dims[1]];
        for (k, b) in boxes.iter().enumerate() {
            let (i0, i1) =
                (cell_of(b.center[0] - b.half[0], 0), cell_of(b.center[0] + b.half[0], 0));
            let (j0, j1) =
                (cell_of(b.center[1] - b.half[1], 1), cell_of(b.center[1] + b.half[1], 1));
            for i in i0..=i1 {
                for j in j0..=j1 {
                    lists[i * dims[1] + j].push(k as u32);
                }
            }
        }
        let mut cell_start = Vec::with_capacity(lists.len() + 1);
        let mut cell_boxes = Vec::new();
        for l in &lists {
            cell_start.push(cell_boxes.len() as u32);
            cell_boxes.extend_from_slice(l);
        }
        cell_start.push(cell_boxes.len() as u32);
        Self { boxes, ground_z, origin: lo, cell, dims, cell_start, cell_boxes }
    }

    /// The surface at `(x, y)` nearest the height `z_ref` (the feet): the point's solid
    /// intervals merged into runs (boxes that touch or overlap are one run, the ground
    /// half-space the lowest), and of the runs' tops the one closest to `z_ref`.
    pub fn surface(&self, x: f32, y: f32, z_ref: f32) -> Surface {
        let mut stack = [(0.0f32, 0.0f32); MAX_STACK];
        stack[0] = (f32::NEG_INFINITY, self.ground_z);
        let mut n = 1;
        let (ci, cj) = (
            ((x - self.origin[0]) / self.cell).floor(),
            ((y - self.origin[1]) / self.cell).floor(),
        );
        if ci >= 0.0 && cj >= 0.0 && (ci as usize) < self.dims[0] && (cj as usize) < self.dims[1] {
            let c = ci as usize * self.dims[1] + cj as usize;
            let ids =
                &self.cell_boxes[self.cell_start[c] as usize..self.cell_start[c + 1] as usize];
            for &k in ids {
                let b = &self.boxes[k as usize];
                if (x - b.center[0]).abs() <= b.half[0]
                    && (y - b.center[1]).abs() <= b.half[1]
                    && n < MAX_STACK
                {
                    stack[n] = (b.bottom(), b.top());
                    n += 1;
                }
            }
        }
        let runs = &mut stack[..n];
        runs.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        // Merge in place: runs[..m] are disjoint, ascending.
        let mut m = 0;
        for k in 0..runs.len() {
            let (lo, hi) = runs[k];
            if m > 0 && lo <= runs[m - 1].1 + 1e-4 {
                runs[m - 1].1 = runs[m - 1].1.max(hi);
            } else {
                runs[m] = (lo, hi);
                m += 1;
            }
        }
        let mut best = 0;
        for k in 1..m {
            if (runs[k].1 - z_ref).abs() < (runs[best].1 - z_ref).abs() {
                best = k;
            }
        }
        let top = runs[best].1;
        let clearance = if best + 1 < m { runs[best + 1].0 - top } else { f32::INFINITY };
        Surface { top, clearance }
    }
}

/// Where a robot is, for its scan: base position and yaw, and the feet (world, m).
#[derive(Debug, Clone, Copy)]
pub struct ScanPose {
    /// Base position.
    pub base: [f32; 3],
    /// Heading (rad about z).
    pub yaw: f32,
    /// Foot centres, legs FL, FR, HL, HR.
    pub feet: [[f32; 3]; 4],
    /// Base linear velocity in the body frame (read with `base_velocity` on).
    pub lin_vel_b: [f32; 3],
}

/// Writes one robot's scan into `out` (`cfg.len()` values: heights relative to the base,
/// clipped; clearances, capped; then per foot its grid of foot heights above the surface,
/// clipped; then the base velocity if on), with `cfg`'s noise and jitter drawn from `rng` (none when both are 0).
pub fn scan<R: Rng>(
    index: &ScanIndex,
    pose: &ScanPose,
    cfg: &ScanConfig,
    rng: &mut R,
    out: &mut [f32],
) {
    let g = cfg.grid_len();
    let (s, c) = (pose.yaw.sin(), pose.yaw.cos());
    let feet_z = pose.feet.iter().map(|f| f[2]).sum::<f32>() / 4.0;
    let noise = |rng: &mut R| {
        if cfg.z_noise > 0.0 {
            let e: f32 = StandardNormal.sample(rng);
            cfg.z_noise * e
        } else {
            0.0
        }
    };
    let jitter = |rng: &mut R| {
        if cfg.xy_jitter > 0.0 { rng.random_range(-cfg.xy_jitter..=cfg.xy_jitter) } else { 0.0 }
    };
    for i in 0..cfg.points[0] {
        for j in 0..cfg.points[1] {
            let [px, py] = cfg.point(i, j);
            let (px, py) = (px + jitter(rng), py + jitter(rng));
            let (x, y) = (pose.base[0] + c * px - s * py, pose.base[1] + s * px + c * py);
            let sf = index.surface(x, y, feet_z);
            let k = i * cfg.points[1] + j;
            let [lo, hi] = cfg.height_clip;
            out[k] = (sf.top - pose.base[2] + noise(rng)).clamp(lo, hi);
            out[g + k] =
                (sf.clearance.min(cfg.clearance_max) + noise(rng)).clamp(0.0, cfg.clearance_max);
        }
    }
    let fg = cfg.foot_grid;
    let half = (fg as f32 - 1.0) / 2.0;
    let mut k = 2 * g;
    for foot in &pose.feet {
        for a in 0..fg {
            for b in 0..fg {
                let (dx, dy) =
                    ((a as f32 - half) * cfg.foot_spacing, (b as f32 - half) * cfg.foot_spacing);
                let (x, y) = (foot[0] + c * dx - s * dy, foot[1] + s * dx + c * dy);
                let sf = index.surface(x, y, foot[2]);
                out[k] = (foot[2] - sf.top + noise(rng)).clamp(-cfg.foot_range, cfg.foot_range);
                k += 1;
            }
        }
    }
    if cfg.base_velocity {
        out[k..k + 3].copy_from_slice(&pose.lin_vel_b);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::terrain::{TerrainConfig, TerrainKind};
    use rand::{SeedableRng, rngs::StdRng};

    fn exact() -> ScanConfig {
        ScanConfig { enabled: true, z_noise: 0.0, xy_jitter: 0.0, ..Default::default() }
    }

    fn standing_at(x: f32, y: f32, floor: f32) -> ScanPose {
        let foot = |dx: f32, dy: f32| [x + dx, y + dy, floor + 0.02];
        ScanPose {
            base: [x, y, floor + 0.3],
            yaw: 0.0,
            feet: [foot(0.2, 0.1), foot(0.2, -0.1), foot(-0.2, 0.1), foot(-0.2, -0.1)],
            lin_vel_b: [0.0; 3],
        }
    }

    #[test]
    fn a_known_box_at_a_known_place_reads_its_height() {
        // A 0.2 m block from x = 0.5 to 1.0 on a floor slab, robot at the origin facing +x.
        let floor = TerrainBox::span([-5.0, 5.0], [-5.0, 5.0], [-1.0, 0.0]);
        let block = TerrainBox::span([0.5, 1.0], [-5.0, 5.0], [0.0, 0.2]);
        let index = ScanIndex::from_boxes(vec![floor, block], -1.0);
        let cfg = exact();
        let mut out = vec![0.0; cfg.len()];
        scan(&index, &standing_at(0.0, 0.0, 0.0), &cfg, &mut StdRng::seed_from_u64(1), &mut out);
        for i in 0..cfg.points[0] {
            let [px, _] = cfg.point(i, 5);
            let h = out[i * cfg.points[1] + 5];
            let want = if (0.5..=0.8).contains(&px) { 0.2 - 0.3 } else { -0.3 };
            assert!((h - want).abs() < 1e-5, "x = {px}: {h}, want {want}");
            assert_eq!(out[cfg.grid_len() + i * cfg.points[1] + 5], 1.0, "open sky");
        }
        // Turned to face -x, the block is behind: the last row forward reads the floor and
        // the rows at x <= -0.5 read the block.
        let mut pose = standing_at(0.0, 0.0, 0.0);
        pose.yaw = std::f32::consts::PI;
        scan(&index, &pose, &cfg, &mut StdRng::seed_from_u64(1), &mut out);
        assert!((out[5] - (0.2 - 0.3)).abs() < 1e-5, "x = -0.8 body is +0.8 world: {}", out[5]);
        assert!((out[(cfg.points[0] - 1) * cfg.points[1] + 5] + 0.3).abs() < 1e-5);
        // The feet stand on the floor: 0.02 above it.
        assert!(out[2 * cfg.grid_len()..].iter().all(|&f| (f - 0.02).abs() < 1e-5));
    }

    #[test]
    fn an_overhang_reads_its_clearance_and_a_platform_its_top() {
        let t = Terrain::build(&TerrainConfig {
            enabled: true,
            types: vec![TerrainKind::Overhang, TerrainKind::Platform],
            num_levels: 2,
            ..Default::default()
        });
        let index = ScanIndex::from_terrain(&t);
        let cfg = exact();
        let mut out = vec![0.0; cfg.len()];
        for (column, kind) in [(0, TerrainKind::Overhang), (1, TerrainKind::Platform)] {
            let tile = t.tile(1, column);
            let (x0, y0) = (tile.origin[0] + t.cfg.obstacle_start, tile.origin[1] + 2.0);
            // Standing 0.4 m before the obstacle: points 0.5..0.8 ahead are over it.
            scan(
                &index,
                &standing_at(x0 - 0.4, y0, 0.0),
                &cfg,
                &mut StdRng::seed_from_u64(1),
                &mut out,
            );
            let ahead = (cfg.points[0] - 1) * cfg.points[1] + 5;
            let here = (cfg.points[0] / 2) * cfg.points[1] + 5;
            match kind {
                TerrainKind::Overhang => {
                    let c = t.cfg.overhang_clearance[1];
                    assert!(
                        (out[ahead] + 0.3).abs() < 1e-5,
                        "the floor under the slab: {}",
                        out[ahead]
                    );
                    assert!((out[cfg.grid_len() + ahead] - c).abs() < 1e-5, "clearance {c}");
                    assert_eq!(out[cfg.grid_len() + here], 1.0);
                }
                _ => {
                    let h = t.cfg.platform_height[1];
                    assert!(
                        (out[ahead] - (h - 0.3)).abs() < 1e-5,
                        "platform top {h}: {}",
                        out[ahead]
                    );
                    assert_eq!(out[cfg.grid_len() + ahead], 1.0);
                    assert!((out[here] + 0.3).abs() < 1e-5);
                }
            }
        }
        // On top of the slab (a robot standing on it), the slab's top is the surface.
        let tile = t.tile(1, 0);
        let top = t.cfg.overhang_clearance[1] + t.cfg.overhang_thickness;
        let (x, y) = (tile.origin[0] + t.cfg.obstacle_start + 0.5, tile.origin[1] + 2.0);
        assert!((index.surface(x, y, top).top - top).abs() < 1e-5);
        assert!(index.surface(x, y, 0.0).top.abs() < 1e-5);
    }

    #[test]
    fn the_scan_of_a_mirrored_world_is_the_mirrored_scan() {
        // A block on the robot's left front and one under its left hind foot; the mirrored
        // world has them on the right, and the robot moving forward-left moves forward-right
        // in it. The mirror map turns one scan into the other.
        let floor = TerrainBox::span([-5.0, 5.0], [-5.0, 5.0], [-1.0, 0.0]);
        let world = |side: f32| {
            let ys = |lo: f32, hi: f32| if side > 0.0 { [lo, hi] } else { [-hi, -lo] };
            let a = TerrainBox::span([0.33, 0.57], ys(0.13, 0.37), [0.0, 0.15]);
            let b = TerrainBox::span([-0.31, -0.14], ys(0.04, 0.17), [0.0, 0.05]);
            ScanIndex::from_boxes(vec![floor, a, b], -1.0)
        };
        let cfg = ScanConfig { base_velocity: true, ..exact() };
        let m = cfg.mirror().expect("the default grid is symmetric");
        assert_eq!(m.len(), cfg.len());
        assert_eq!(cfg.len(), exact().len() + 3);
        let pose = ScanPose { lin_vel_b: [0.4, 0.2, -0.1], ..standing_at(0.0, 0.0, 0.0) };
        let seen = ScanPose { lin_vel_b: [0.4, -0.2, -0.1], ..pose };
        let (mut left, mut right) = (vec![0.0; cfg.len()], vec![0.0; cfg.len()]);
        let mut rng = StdRng::seed_from_u64(1);
        scan(&world(1.0), &pose, &cfg, &mut rng, &mut left);
        scan(&world(-1.0), &seen, &cfg, &mut rng, &mut right);
        assert_eq!(left[cfg.len() - 3..], [0.4, 0.2, -0.1], "the base velocity comes last");
        assert_ne!(left, right);
        let mirrored = m.apply(&left);
        let worst = mirrored.iter().zip(&right).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
        assert!(worst < 1e-5, "{worst}");
        assert_eq!(m.apply(&mirrored), left, "its own inverse");
        let lopsided = ScanConfig { y: [-0.5, 0.3], ..exact() };
        assert!(lopsided.mirror().is_none());
    }

    #[test]
    fn a_gap_reads_the_pit_and_noise_stays_in_range() {
        let t = Terrain::build(&TerrainConfig {
            enabled: true,
            types: vec![TerrainKind::Gap],
            num_levels: 2,
            ..Default::default()
        });
        let index = ScanIndex::from_terrain(&t);
        let tile = t.tile(1, 0);
        let x = tile.origin[0] + t.cfg.obstacle_start + 0.3;
        let sf = index.surface(x, tile.origin[1] + 2.0, 0.0);
        assert_eq!(sf.top, -t.cfg.pit_depth);
        assert_eq!(sf.clearance, f32::INFINITY);
        let cfg = ScanConfig { enabled: true, ..Default::default() };
        let mut out = vec![0.0; cfg.len()];
        let mut rng = StdRng::seed_from_u64(3);
        scan(&index, &standing_at(x - 0.5, tile.origin[1] + 2.0, 0.0), &cfg, &mut rng, &mut out);
        let g = cfg.grid_len();
        assert!(out[..g].iter().all(|&h| (-1.0..=1.0).contains(&h)));
        assert!(out[g..2 * g].iter().all(|&c| (0.0..=1.0).contains(&c)));
        assert!(out.iter().all(|v| v.is_finite()));
        // Noise moves values: not every height is the exact floor or pit.
        assert!(out[..g].iter().any(|&h| (h + 0.3).abs() > 1e-4 && h > -1.0));
    }
}
