//! The curriculum terrain: a grid of tiles built from boxes.
//!
//! Rows are difficulty levels, columns are terrain types (legged_gym's layout). Every tile is
//! traversed along +x: the robot spawns near its start (`spawn_x`), meets one obstacle that
//! begins at `obstacle_start`, and has crossed it at `goal_x`. Tile edges are floor at z = 0,
//! so a robot that walks on enters the next tile without a step. The floor is one slab per
//! stretch between holes (gaps, stair pits), and the global half-space lies `pit_depth` below
//! it, so a robot that misses a gap falls in. No heightfield: boxes are much cheaper for
//! rays. Everything is a plain function of (config, seed): the same seed gives the same
//! terrain, and each parameter ramps linearly from its difficulty-0 to its difficulty-1
//! value.
use rand::{Rng, SeedableRng, rngs::StdRng};
use serde::{Deserialize, Serialize};

/// A terrain type: what a tile's obstacle is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TerrainKind {
    /// Plain floor.
    Flat,
    /// Discrete rough blocks.
    Rough,
    /// Stairs up, then down.
    StairsUp,
    /// Stairs down, then up.
    StairsDown,
    /// A platform to jump onto.
    Platform,
    /// A gap to leap.
    Gap,
    /// An overhang to crawl under.
    Overhang,
    /// Two of stairs up, platform, gap and overhang in a row.
    Mixed,
}

/// The terrain types, in their default column order.
pub const TERRAIN_TYPES: [TerrainKind; 8] = [
    TerrainKind::Flat,
    TerrainKind::Rough,
    TerrainKind::StairsUp,
    TerrainKind::StairsDown,
    TerrainKind::Platform,
    TerrainKind::Gap,
    TerrainKind::Overhang,
    TerrainKind::Mixed,
];

impl TerrainKind {
    /// The config's spelling (also the key of the curriculum's logs).
    pub fn as_str(self) -> &'static str {
        match self {
            TerrainKind::Flat => "flat",
            TerrainKind::Rough => "rough",
            TerrainKind::StairsUp => "stairs_up",
            TerrainKind::StairsDown => "stairs_down",
            TerrainKind::Platform => "platform",
            TerrainKind::Gap => "gap",
            TerrainKind::Overhang => "overhang",
            TerrainKind::Mixed => "mixed",
        }
    }

    /// Every spelling, for error messages.
    pub fn names() -> String {
        TERRAIN_TYPES.map(TerrainKind::as_str).join(", ")
    }
}

impl std::fmt::Display for TerrainKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for TerrainKind {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        TERRAIN_TYPES
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| format!("unknown terrain {s:?} (known: {})", TerrainKind::names()))
    }
}

/// `[terrain]`: the tile grid. Each `[lo, hi]` pair is the value at difficulty 0 and 1.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TerrainConfig {
    /// Build the grid; false keeps the plain ground plane. Default false.
    pub enabled: bool,
    /// Columns, one type each; robots are spread over them evenly. Default: all eight
    /// ([`TERRAIN_TYPES`]).
    pub types: Vec<TerrainKind>,
    /// Rows (difficulty levels). Default 10.
    pub num_levels: usize,
    /// Difficulty of the last row; above 1 the parameters extrapolate (headroom past the
    /// paper's maxima). Row l has difficulty `l / (num_levels - 1) * max_difficulty`.
    /// Default 1.0.
    pub max_difficulty: f32,
    /// Tile length along x, the traversal direction (m). Default 8.
    pub tile_length: f32,
    /// Tile width along y (m). Default 4.
    pub tile_width: f32,
    /// Where robots spawn along the tile (m from its start). Default 1.0.
    pub spawn_x: f32,
    /// Where the obstacle begins (m from the tile start). Default 2.0.
    pub obstacle_start: f32,
    /// Past the obstacle's end by this much counts as traversed (m). Default 0.5.
    pub goal_margin: f32,
    /// Depth of the half-space below the floor: what a robot falls into at a gap (m).
    /// Default 1.2.
    pub pit_depth: f32,
    /// Robots start at a level drawn from 0..=this. Default 3.
    pub start_level_max: usize,
    /// Seed of the random parts (rough blocks, mixed tiles). Default 1.
    pub seed: u64,
    /// Discrete rough blocks: cell size (m). Default 0.4.
    pub rough_cell: f32,
    /// Rough block heights drawn from 0 to this (m). Default [0.02, 0.15].
    pub rough_height: [f32; 2],
    /// Length of the rough patch (m). Default 4.
    pub rough_length: f32,
    /// Stair riser height (m). Default [0.05, 0.25].
    pub step_height: [f32; 2],
    /// Stair tread depth (m). Default 0.3.
    pub step_tread: f32,
    /// Steps per flight (up then down for `stairs_up`, down then up for `stairs_down`).
    /// Default 4.
    pub num_steps: usize,
    /// Landing between the flights (m). Default 1.0.
    pub landing: f32,
    /// Platform height to jump onto (m). Default [0.1, 0.7].
    pub platform_height: [f32; 2],
    /// Platform length along x (m). Default 2.0.
    pub platform_length: f32,
    /// Gap width to leap (m). Default [0.1, 0.9].
    pub gap_width: [f32; 2],
    /// Overhang clearance above the floor (m). Default [0.45, 0.2].
    pub overhang_clearance: [f32; 2],
    /// Overhang length along x (m). Default 1.0.
    pub overhang_length: f32,
    /// Overhang slab thickness (m). Default 0.1.
    pub overhang_thickness: f32,
}

impl Default for TerrainConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            types: TERRAIN_TYPES.to_vec(),
            num_levels: 10,
            max_difficulty: 1.0,
            tile_length: 8.0,
            tile_width: 4.0,
            spawn_x: 1.0,
            obstacle_start: 2.0,
            goal_margin: 0.5,
            pit_depth: 1.2,
            start_level_max: 3,
            seed: 1,
            rough_cell: 0.4,
            rough_height: [0.02, 0.15],
            rough_length: 4.0,
            step_height: [0.05, 0.25],
            step_tread: 0.3,
            num_steps: 4,
            landing: 1.0,
            platform_height: [0.1, 0.7],
            platform_length: 2.0,
            gap_width: [0.1, 0.9],
            overhang_clearance: [0.45, 0.2],
            overhang_length: 1.0,
            overhang_thickness: 0.1,
        }
    }
}

impl TerrainConfig {
    /// Checks names and sizes; errors name the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.types.is_empty() {
            return Err("terrain.types must name at least one type".into());
        }
        if self.num_levels == 0 {
            return Err("terrain.num_levels must be positive".into());
        }
        if !(self.spawn_x < self.obstacle_start && self.obstacle_start < self.tile_length) {
            return Err("terrain: need spawn_x < obstacle_start < tile_length".into());
        }
        let deepest = self.num_steps as f32 * lerp(self.step_height, self.max_difficulty);
        if deepest >= self.pit_depth {
            return Err(format!(
                "terrain.pit_depth {} must exceed num_steps x step_height = {deepest}",
                self.pit_depth
            ));
        }
        Ok(())
    }

    /// A grid of one `kind` column whose tile (level 1, column 0) is at `difficulty` (the
    /// other settings from `self`): one tile to render or to stand a robot on.
    pub fn one_tile(&self, kind: TerrainKind, difficulty: f32) -> Self {
        Self {
            enabled: true,
            types: vec![kind],
            num_levels: 2,
            max_difficulty: difficulty,
            start_level_max: 1,
            ..self.clone()
        }
    }

    /// Difficulty of row `level`.
    pub fn difficulty(&self, level: usize) -> f32 {
        if self.num_levels <= 1 {
            0.0
        } else {
            level as f32 / (self.num_levels - 1) as f32 * self.max_difficulty
        }
    }
}

/// The value of a `[lo, hi]` parameter at difficulty `d`.
pub fn lerp(range: [f32; 2], d: f32) -> f32 {
    range[0] + (range[1] - range[0]) * d
}

/// An axis-aligned box in world coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TerrainBox {
    /// Centre (m).
    pub center: [f32; 3],
    /// Half extents (m).
    pub half: [f32; 3],
}

impl TerrainBox {
    /// A box spanning `[x0, x1] x [y0, y1] x [z0, z1]`.
    pub fn span(x: [f32; 2], y: [f32; 2], z: [f32; 2]) -> Self {
        Self {
            center: [(x[0] + x[1]) / 2.0, (y[0] + y[1]) / 2.0, (z[0] + z[1]) / 2.0],
            half: [(x[1] - x[0]) / 2.0, (y[1] - y[0]) / 2.0, (z[1] - z[0]) / 2.0],
        }
    }
    /// Top face height.
    pub fn top(&self) -> f32 {
        self.center[2] + self.half[2]
    }
    /// Bottom face height.
    pub fn bottom(&self) -> f32 {
        self.center[2] - self.half[2]
    }
    /// x extent.
    pub fn x_range(&self) -> [f32; 2] {
        [self.center[0] - self.half[0], self.center[0] + self.half[0]]
    }
}

/// The obstacle's headline dimension, for logs and tests.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Feature {
    /// Nothing to traverse.
    None,
    /// Rough block heights up to this (m).
    Rough(f32),
    /// Stair riser (m), positive up, negative down.
    Step(f32),
    /// Platform height (m).
    Platform(f32),
    /// Gap width (m).
    Gap(f32),
    /// Overhang clearance (m).
    Clearance(f32),
    /// Two obstacles in a row.
    Mixed,
}

/// One tile: its boxes and what a robot on it must do.
#[derive(Debug, Clone)]
pub struct Tile {
    /// Row.
    pub level: usize,
    /// Column.
    pub column: usize,
    /// Terrain type.
    pub kind: TerrainKind,
    /// Difficulty of the row.
    pub difficulty: f32,
    /// World position of the tile's start corner (x min, y min).
    pub origin: [f32; 2],
    /// Floor height at the spawn point (m).
    pub spawn_z: f32,
    /// Tile-local x past which the obstacle counts as traversed.
    pub goal_x: f32,
    /// The obstacle's headline dimension.
    pub feature: Feature,
    /// The obstacle's boxes, world coordinates.
    pub boxes: Vec<TerrainBox>,
    /// The floor slabs (top at z = 0) over the stretches between holes, world coordinates.
    pub floor: Vec<TerrainBox>,
}

impl Tile {
    /// Whether the floor (z = 0) exists at world (`x`, `y`): inside one of the slabs.
    pub fn has_floor(&self, x: f32, y: f32) -> bool {
        self.floor
            .iter()
            .any(|b| (x - b.center[0]).abs() <= b.half[0] && (y - b.center[1]).abs() <= b.half[1])
    }
}

impl Tile {
    /// World centre of the spawn line.
    pub fn spawn(&self, cfg: &TerrainConfig) -> [f32; 3] {
        [self.origin[0] + cfg.spawn_x, self.origin[1] + cfg.tile_width / 2.0, self.spawn_z]
    }
}

/// The whole grid.
#[derive(Debug, Clone)]
pub struct Terrain {
    /// Settings it was built from.
    pub cfg: TerrainConfig,
    /// `tiles[level * columns + column]`.
    pub tiles: Vec<Tile>,
}

/// Boxes and floor holes of one obstacle laid between tile-local x0 and its returned end.
struct Piece {
    boxes: Vec<TerrainBox>,
    holes: Vec<[f32; 2]>,
    end: f32,
    feature: Feature,
}

impl Terrain {
    /// Builds every tile from the config (deterministic in `cfg.seed`).
    pub fn build(cfg: &TerrainConfig) -> Self {
        let mut tiles = Vec::with_capacity(cfg.num_levels * cfg.types.len());
        for level in 0..cfg.num_levels {
            for (column, kind) in cfg.types.iter().enumerate() {
                tiles.push(build_tile(cfg, level, column, *kind));
            }
        }
        Self { cfg: cfg.clone(), tiles }
    }

    /// Number of columns (types).
    pub fn columns(&self) -> usize {
        self.cfg.types.len()
    }

    /// The tile at (`level`, `column`).
    pub fn tile(&self, level: usize, column: usize) -> &Tile {
        &self.tiles[level * self.columns() + column]
    }

    /// Every box of every tile, floor slabs included (what the physics collides with).
    pub fn boxes(&self) -> impl Iterator<Item = &TerrainBox> {
        self.tiles.iter().flat_map(|t| t.boxes.iter().chain(&t.floor))
    }

    /// The tile whose footprint holds world (`x`, `y`), if any.
    pub fn tile_at(&self, x: f32, y: f32) -> Option<&Tile> {
        let (l, c) = ((x / self.cfg.tile_length).floor(), (y / self.cfg.tile_width).floor());
        if l < 0.0 || c < 0.0 || l as usize >= self.cfg.num_levels || c as usize >= self.columns() {
            return None;
        }
        Some(self.tile(l as usize, c as usize))
    }
}

/// Builds one tile; its random parts depend only on (seed, level, column).
pub fn build_tile(cfg: &TerrainConfig, level: usize, column: usize, kind: TerrainKind) -> Tile {
    let d = cfg.difficulty(level);
    let mut rng = StdRng::seed_from_u64(
        cfg.seed ^ ((level as u64) << 32 | column as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    let origin = [level as f32 * cfg.tile_length, column as f32 * cfg.tile_width];
    let x0 = cfg.obstacle_start;
    let piece = match kind {
        TerrainKind::Mixed => {
            use TerrainKind::*;
            const PARTS: [TerrainKind; 4] = [StairsUp, Platform, Gap, Overhang];
            let a = rng.random_range(0..PARTS.len());
            let b = (a + rng.random_range(1..PARTS.len())) % PARTS.len();
            let mut first = obstacle(cfg, PARTS[a], d, x0, &mut rng);
            let second = obstacle(cfg, PARTS[b], d, first.end + 1.0, &mut rng);
            first.boxes.extend(second.boxes);
            first.holes.extend(second.holes);
            Piece { end: second.end, feature: Feature::Mixed, ..first }
        }
        k => obstacle(cfg, k, d, x0, &mut rng),
    };
    let goal_x = (piece.end + cfg.goal_margin).min(cfg.tile_length);
    // World coordinates; floor slabs over the complement of the holes.
    let (ox, oy) = (origin[0], origin[1]);
    let y = [oy, oy + cfg.tile_width];
    let boxes: Vec<TerrainBox> = piece
        .boxes
        .iter()
        .map(|b| TerrainBox {
            center: [b.center[0] + ox, b.center[1] + oy, b.center[2]],
            half: b.half,
        })
        .collect();
    let mut holes = piece.holes.clone();
    holes.sort_by(|a, b| a[0].total_cmp(&b[0]));
    let mut x = 0.0f32;
    let mut floor = Vec::new();
    for h in holes.iter().chain(std::iter::once(&[cfg.tile_length, cfg.tile_length])) {
        if h[0] > x + 1e-4 {
            floor.push(TerrainBox::span([ox + x, ox + h[0]], y, [-cfg.pit_depth, 0.0]));
        }
        x = x.max(h[1]);
    }
    Tile {
        level,
        column,
        kind,
        difficulty: d,
        origin,
        spawn_z: 0.0,
        goal_x,
        feature: piece.feature,
        boxes,
        floor,
    }
}

/// One obstacle starting at tile-local `x0` (boxes in tile-local coordinates: x from the tile
/// start, y from its side edge).
fn obstacle(cfg: &TerrainConfig, kind: TerrainKind, d: f32, x0: f32, rng: &mut StdRng) -> Piece {
    let w = cfg.tile_width;
    let full_y = [0.0, w];
    match kind {
        TerrainKind::Flat => {
            Piece { boxes: vec![], holes: vec![], end: x0, feature: Feature::None }
        }
        TerrainKind::Rough => {
            let hmax = lerp(cfg.rough_height, d);
            let nx = (cfg.rough_length / cfg.rough_cell).round() as usize;
            let ny = (w / cfg.rough_cell).round() as usize;
            let mut boxes = Vec::new();
            for i in 0..nx {
                for j in 0..ny {
                    let h = rng.random_range(0.0..=1.0f32) * hmax;
                    if h < 0.005 {
                        continue;
                    }
                    let xa = x0 + i as f32 * cfg.rough_cell;
                    let ya = j as f32 * cfg.rough_cell;
                    boxes.push(TerrainBox::span(
                        [xa, xa + cfg.rough_cell],
                        [ya, (ya + cfg.rough_cell).min(w)],
                        [0.0, h],
                    ));
                }
            }
            Piece {
                boxes,
                holes: vec![],
                end: x0 + nx as f32 * cfg.rough_cell,
                feature: Feature::Rough(hmax),
            }
        }
        TerrainKind::StairsUp | TerrainKind::StairsDown => {
            let h = lerp(cfg.step_height, d);
            let n = cfg.num_steps;
            let t = cfg.step_tread;
            let up = kind == TerrainKind::StairsUp;
            let sign = if up { 1.0 } else { -1.0 };
            // Tread heights: a flight of n steps, the landing at n risers, the flight back.
            let mut levels: Vec<(f32, f32)> = (1..n).map(|k| (t, sign * h * k as f32)).collect();
            levels.push((cfg.landing, sign * h * n as f32));
            levels.extend((1..n).rev().map(|k| (t, sign * h * k as f32)));
            let mut boxes = Vec::new();
            let mut x = x0;
            for (len, top) in levels {
                let z = if up { [0.0, top] } else { [-cfg.pit_depth, top] };
                boxes.push(TerrainBox::span([x, x + len], full_y, z));
                x += len;
            }
            let holes = if up { vec![] } else { vec![[x0, x]] };
            Piece { boxes, holes, end: x, feature: Feature::Step(sign * h) }
        }
        TerrainKind::Platform => {
            let h = lerp(cfg.platform_height, d);
            let boxes = vec![TerrainBox::span([x0, x0 + cfg.platform_length], full_y, [0.0, h])];
            Piece {
                boxes,
                holes: vec![],
                end: x0 + cfg.platform_length,
                feature: Feature::Platform(h),
            }
        }
        TerrainKind::Gap => {
            let g = lerp(cfg.gap_width, d);
            Piece {
                boxes: vec![],
                holes: vec![[x0, x0 + g]],
                end: x0 + g,
                feature: Feature::Gap(g),
            }
        }
        TerrainKind::Overhang => {
            let c = lerp(cfg.overhang_clearance, d);
            let l = cfg.overhang_length;
            let boxes =
                vec![TerrainBox::span([x0, x0 + l], full_y, [c, c + cfg.overhang_thickness])];
            Piece { boxes, holes: vec![], end: x0 + l, feature: Feature::Clearance(c) }
        }
        TerrainKind::Mixed => unreachable!("a mixed tile is built of two other obstacles"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> TerrainConfig {
        TerrainConfig { enabled: true, num_levels: 2, ..Default::default() }
    }

    fn tile<'a>(t: &'a Terrain, level: usize, kind: &str) -> &'a Tile {
        t.tiles.iter().find(|x| x.level == level && x.kind.as_str() == kind).unwrap()
    }

    #[test]
    fn difficulty_zero_and_one_have_the_stated_dimensions() {
        let t = Terrain::build(&cfg());
        let cases: [(&str, Feature, Feature); 6] = [
            ("gap", Feature::Gap(0.1), Feature::Gap(0.9)),
            ("platform", Feature::Platform(0.1), Feature::Platform(0.7)),
            ("overhang", Feature::Clearance(0.45), Feature::Clearance(0.2)),
            ("stairs_up", Feature::Step(0.05), Feature::Step(0.25)),
            ("stairs_down", Feature::Step(-0.05), Feature::Step(-0.25)),
            ("rough", Feature::Rough(0.02), Feature::Rough(0.15)),
        ];
        let close = |a: Feature, b: Feature| {
            format!("{a:?}") == format!("{b:?}")
                || match (a, b) {
                    (Feature::Gap(x), Feature::Gap(y))
                    | (Feature::Platform(x), Feature::Platform(y))
                    | (Feature::Clearance(x), Feature::Clearance(y))
                    | (Feature::Step(x), Feature::Step(y))
                    | (Feature::Rough(x), Feature::Rough(y)) => (x - y).abs() < 1e-5,
                    _ => false,
                }
        };
        for (kind, f0, f1) in cases {
            assert!(
                close(tile(&t, 0, kind).feature, f0),
                "{kind} level 0: {:?}",
                tile(&t, 0, kind).feature
            );
            assert!(
                close(tile(&t, 1, kind).feature, f1),
                "{kind} level 1: {:?}",
                tile(&t, 1, kind).feature
            );
        }
        // The geometry itself, not just the label: the gap is a hole of 0.9 m in the floor.
        let gap = tile(&t, 1, "gap");
        let mut floor: Vec<[f32; 2]> = gap.floor.iter().map(|b| b.x_range()).collect();
        floor.sort_by(|a, b| a[0].total_cmp(&b[0]));
        assert_eq!(floor.len(), 2);
        assert!((floor[1][0] - floor[0][1] - 0.9).abs() < 1e-5, "{floor:?}");
        // The platform top is 0.7 m; the overhang's underside is 0.2 m above the floor.
        assert!(
            tile(&t, 1, "platform")
                .boxes
                .iter()
                .any(|b| (b.top() - 0.7).abs() < 1e-5 && b.bottom() == 0.0)
        );
        assert!(tile(&t, 1, "overhang").boxes.iter().any(|b| (b.bottom() - 0.2).abs() < 1e-5));
        // Stairs: risers of 0.25 m up to 4 x 0.25 at the landing.
        let tops: Vec<f32> =
            tile(&t, 1, "stairs_up").boxes.iter().map(|b| b.top()).filter(|&z| z > 0.0).collect();
        assert!((tops.iter().cloned().fold(0.0, f32::max) - 1.0).abs() < 1e-5, "{tops:?}");
        // The paper's 0.15 m stairs sit inside the range.
        assert!((0.05..=0.25).contains(&lerp(cfg().step_height, 0.5)));
    }

    #[test]
    fn same_seed_same_terrain_and_tiles_do_not_overlap() {
        let c = TerrainConfig { num_levels: 4, ..cfg() };
        let a = Terrain::build(&c);
        let b = Terrain::build(&c);
        let ab: Vec<_> = a.boxes().collect();
        assert_eq!(ab, b.boxes().collect::<Vec<_>>());
        let other = Terrain::build(&TerrainConfig { seed: 2, ..c.clone() });
        assert_ne!(
            ab,
            other.boxes().collect::<Vec<_>>(),
            "the seed drives the rough blocks and mixed tiles"
        );
        for t in &a.tiles {
            for bx in t.boxes.iter().chain(&t.floor) {
                let [x0, x1] = bx.x_range();
                assert!(
                    x0 >= t.origin[0] - 1e-4 && x1 <= t.origin[0] + c.tile_length + 1e-4,
                    "{} box outside its tile",
                    t.kind
                );
                assert!(bx.half.iter().all(|&h| h > 0.0));
            }
            assert!(t.goal_x > c.spawn_x && t.goal_x <= c.tile_length);
        }
    }

    #[test]
    fn a_terrain_name_parses_or_names_the_known_ones() {
        let e = "lava".parse::<TerrainKind>().unwrap_err();
        assert!(e.contains("lava") && e.contains("stairs_up"), "{e}");
        for k in TERRAIN_TYPES {
            assert_eq!(k.as_str().parse(), Ok(k));
        }
        let e = TerrainConfig { pit_depth: 0.5, ..cfg() }.validate().unwrap_err();
        assert!(e.contains("pit_depth"), "{e}");
    }
}
