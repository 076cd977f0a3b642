//! `gallop eval --table`: MOVE's Table I, the success rate of each skill under its commands,
//! for any snapshots side by side.
//!
//! Each row puts `--robots` robots on tiles of its terrain, spread evenly over `levels`
//! difficulty levels from the easiest (difficulty 0) to the hardest (1) of the row's range,
//! and gives each one episode with a fixed command across the obstacle (the robot is turned
//! so the commanded body direction points along the course). A robot **succeeds** when its
//! base passes the tile's goal line (the obstacle's end plus `terrain.goal_margin`) within
//! `time_limit_s`, with no termination before (bad orientation, base contact) and without
//! leaving its lane (the tile's width). Robots never touch each other (the physics has no
//! robot-robot contacts and the sensors do not see robots), so a level's robots share its
//! tile.
//!
//! The work is split into units of (policy, row, level), each with its own env and a seed
//! derived from (`--seed`, row, level): the result does not depend on how many threads run
//! them, and `--shard K/N` runs the units with (row x levels + level) % N == K, writing a
//! shard file that `--merge` combines with the others.
use super::evaluator::{Evaluator, Scene};
use crate::config::{GallopConfig, TableConfig};
use anyhow::{Context, Result, bail, ensure};
use gallop_deploy::policy::Policy;
use gallop_sim::robot::RobotModel;
use gallop_sim::terrain::{TerrainConfig, TerrainKind, Tile};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

/// What a row changes about the camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Variant {
    /// The configured camera.
    Nominal,
    /// Fully obstructed for the episode (near-object noise, as the blind variant trains).
    Blind,
    /// Raised by up to `camera_offset_max`.
    Offset,
}

/// One row of the table: a skill under one command direction.
#[derive(Debug, Clone)]
pub struct Row {
    /// Skill name, as the paper prints it.
    pub skill: &'static str,
    /// Command direction(s): forward, lateral (left or right), backward, omnidirectional.
    pub direction: &'static str,
    /// Terrain type of its tiles.
    pub terrain: TerrainKind,
    /// Its place in the paper's table: a unit's seed comes from it, so a row scores the
    /// same whether or not `skills` leaves the others out.
    pub index: usize,
    dirs: &'static [&'static str],
    variant: Variant,
}

/// The rows the config selects (`skills`; all when empty), in the paper's order.
pub fn rows(tc: &TableConfig) -> Vec<Row> {
    let mut rows = all_rows(tc);
    if !tc.skills.is_empty() {
        rows.retain(|r| tc.skills.iter().any(|s| r.skill.eq_ignore_ascii_case(s)));
    }
    rows
}

/// Every row of the paper's table, in its order.
pub fn all_rows(tc: &TableConfig) -> Vec<Row> {
    use TerrainKind::{Gap, Overhang, Platform, StairsUp};
    let row = |skill, direction, terrain: TerrainKind, dirs, variant| Row {
        skill,
        direction,
        terrain,
        index: 0,
        dirs,
        variant,
    };
    const FWD: &[&str] = &["forward"];
    const LAT: &[&str] = &["left", "right"];
    const BWD: &[&str] = &["backward"];
    const OMNI: &[&str] = &["forward", "backward", "left", "right"];
    let mut rows = vec![
        row("High Jump", "forward", Platform, FWD, Variant::Nominal),
        row("Long Jump", "forward", Gap, FWD, Variant::Nominal),
        row("Stairs Traversal", "forward", StairsUp, FWD, Variant::Nominal),
        row("Stairs Traversal", "lateral", StairsUp, LAT, Variant::Nominal),
        row("Stairs Traversal", "backward", StairsUp, BWD, Variant::Nominal),
        row("Crawl", "forward", Overhang, FWD, Variant::Nominal),
        row("Crawl", "lateral", Overhang, LAT, Variant::Nominal),
        row("Crawl", "backward", Overhang, BWD, Variant::Nominal),
        row("Blind Crawl", "omnidirectional", Overhang, OMNI, Variant::Blind),
        row("Camera-offset Traversal", "forward", tc.camera_offset_terrain, FWD, Variant::Offset),
    ];
    for (i, r) in rows.iter_mut().enumerate() {
        r.index = i;
    }
    rows
}

/// How one robot's episode ended (or that it has not).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Still on the course.
    Running,
    /// Past the goal line in time, upright, in its lane.
    Success,
    /// Terminated (bad orientation or base contact) before the goal.
    Fell,
    /// The time limit came first.
    TimedOut,
    /// Left its lane (the tile's width) before the goal.
    LeftLane,
}

/// Judges a robot after a step: `ended` is the env's termination of this step (then the
/// robot has been reset already and its position says nothing), `timed_out` whether that
/// was the time limit; else its base position `pos` on `tile`.
pub fn judge(
    tile: &Tile,
    tc: &TerrainConfig,
    pos: [f32; 3],
    ended: bool,
    timed_out: bool,
) -> Outcome {
    if ended {
        return if timed_out { Outcome::TimedOut } else { Outcome::Fell };
    }
    let (x, y) = (pos[0] - tile.origin[0], pos[1] - tile.origin[1]);
    if !(0.0..=tc.tile_width).contains(&y) {
        Outcome::LeftLane
    } else if x >= tile.goal_x {
        Outcome::Success
    } else {
        Outcome::Running
    }
}

/// Progress along the course: 0 at the spawn line, 1 at the goal line.
pub fn progress(tile: &Tile, tc: &TerrainConfig, pos: [f32; 3]) -> f32 {
    ((pos[0] - tile.origin[0] - tc.spawn_x) / (tile.goal_x - tc.spawn_x).max(1e-3)).clamp(0.0, 1.0)
}

/// The tally of one (policy, row, level).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Difficulty of the level.
    pub difficulty: f32,
    /// Robots run.
    pub robots: u32,
    /// Successes.
    pub successes: u32,
    /// Terminations before the goal.
    pub fell: u32,
    /// Time limits reached.
    pub timed_out: u32,
    /// Lanes left.
    pub left_lane: u32,
    /// Sum of the robots' best progress (0..1).
    pub progress_sum: f64,
    /// Policies with a z_c output: per channel, the sum and the sum of squares of the
    /// l2-normalised z_hat_c over every (robot, step) on the course, and their count.
    #[serde(default)]
    pub z_c: Option<ZcMoments>,
}

/// Running moments of the l2-normalised z_hat_c per channel.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ZcMoments {
    /// Samples.
    pub n: u64,
    /// Per channel: sum.
    pub sum: Vec<f64>,
    /// Per channel: sum of squares.
    pub sq: Vec<f64>,
}

impl ZcMoments {
    /// Adds each `d`-sized row of `z` (one per robot in `keep`), l2-normalised.
    fn add(&mut self, z: &[f32], keep: impl Iterator<Item = usize>) {
        let d = self.sum.len();
        for r in keep {
            let row = &z[r * d..(r + 1) * d];
            let norm = row.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt().max(1e-12);
            for (c, x) in row.iter().enumerate() {
                let v = *x as f64 / norm;
                self.sum[c] += v;
                self.sq[c] += v * v;
            }
            self.n += 1;
        }
    }

    /// Adds `o`'s moments to these (a level's, into its row's).
    pub fn merge(&mut self, o: &ZcMoments) {
        if self.sum.is_empty() {
            *self = o.clone();
            return;
        }
        self.n += o.n;
        self.sum.iter_mut().zip(&o.sum).for_each(|(a, b)| *a += b);
        self.sq.iter_mut().zip(&o.sq).for_each(|(a, b)| *a += b);
    }

    /// MOVE's collapse metric: the mean over channels of the std of the l2-normalised
    /// z_hat_c (about 1/sqrt(d) when healthy, 0 when collapsed).
    pub fn collapse(&self) -> f64 {
        if self.n == 0 || self.sum.is_empty() {
            return 0.0;
        }
        let n = self.n as f64;
        self.sum
            .iter()
            .zip(&self.sq)
            .map(|(s, q)| (q / n - (s / n).powi(2)).max(0.0).sqrt())
            .sum::<f64>()
            / self.sum.len() as f64
    }
}

/// A table run (or one shard of it): per policy, row and level, its cell.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TableRun {
    /// Column names (the snapshots' file names).
    pub policies: Vec<String>,
    /// Their sha256.
    pub digests: Vec<String>,
    /// Robots per row.
    pub robots: usize,
    /// The seed.
    pub seed: u64,
    /// The harness settings.
    pub table: TableConfig,
    /// `(K, N)` if a shard.
    pub shard: Option<(usize, usize)>,
    /// `cells[row][policy][level]` (None: in another shard, or no robot at that level).
    pub cells: Vec<Vec<Vec<Option<Cell>>>>,
}

/// Robots of level `l` when `n` are spread over `levels`.
fn robots_at(n: usize, levels: usize, l: usize) -> usize {
    n * (l + 1) / levels - n * l / levels
}

/// What a policy reads besides proprioception, so its rows render it.
#[derive(Debug, Clone, Copy, Default)]
struct Reads {
    /// The depth camera (vision policies).
    depth: bool,
    /// The privileged terrain scan (teachers): the config's `[env.scan]` grid.
    scan: bool,
}

/// The env settings of one (row, level): the harness's own rules, the same for every
/// policy whatever config it was trained with (the terrain of the row's type over the row's
/// range on the default tile layout, its command, its camera variant, the time limit, the
/// terminations and dynamics of `[table]`, no pushes), with only the policy's robot and
/// hardware taken from `cfg` (pose, action scaling, spawn height, sensors, scan).
fn row_env(cfg: &GallopConfig, row: &Row, n: usize, reads: Reads) -> gallop_sim::env::EnvConfig {
    let tc = &cfg.table;
    let own = &cfg.env;
    let mut e = gallop_sim::env::EnvConfig {
        num_envs: n,
        episode_length_s: tc.time_limit_s,
        default_leg_pose: own.default_leg_pose,
        action_scale: own.action_scale,
        action_clip: own.action_clip,
        init_height: own.init_height,
        sensors: own.sensors.clone(),
        scan: own.scan.clone(),
        max_tilt_gravity: tc.max_tilt_gravity,
        base_contact_ends: tc.base_contact_ends,
        domain_rand: gallop_sim::env::DomainRandConfig {
            push_interval_s: 0.0,
            ..tc.domain_rand.clone()
        },
        terrain: TerrainConfig {
            enabled: true,
            types: vec![row.terrain],
            num_levels: tc.levels,
            max_difficulty: 1.0,
            start_level_max: 0,
            platform_height: tc.platform_height,
            gap_width: tc.gap_width,
            step_height: tc.step_height,
            overhang_clearance: tc.overhang_clearance,
            ..TerrainConfig::default()
        },
        ..gallop_sim::env::EnvConfig::default()
    };
    e.skills.traverse_directions = row.dirs.iter().map(|s| s.to_string()).collect();
    e.skills.traverse_speed = [tc.traverse_speed; 2];
    e.skills.jump_speed = [tc.jump_speed; 2];
    e.sensors.enabled = e.sensors.enabled || reads.depth;
    e.scan.enabled = e.scan.enabled || reads.scan;
    let d = &mut e.sensors.depth;
    d.blind_prob = if row.variant == Variant::Blind { 1.0 } else { 0.0 };
    d.z_offset_prob = if row.variant == Variant::Offset { 1.0 } else { 0.0 };
    d.z_offset_max = tc.camera_offset_max;
    e
}

/// Runs one (policy, row, level): `n` robots, one episode each.
fn run_unit(
    cfg: &GallopConfig,
    model: &RobotModel,
    row: &Row,
    level: usize,
    n: usize,
    onnx: &[u8],
    seed: u64,
) -> Result<Cell> {
    let tc = &cfg.table;
    let policy = Policy::load(onnx, n)?;
    let reads = Reads { depth: policy.depth_len() > 0, scan: policy.scan_len() > 0 };
    let env_cfg = row_env(cfg, row, n, reads);
    env_cfg.validate().map_err(anyhow::Error::msg)?;
    let scene = Scene { model, sim: &cfg.sim, env: &env_cfg, seed };
    let mut ev = Evaluator::new(scene, policy, false, |env| {
        for r in 0..n {
            env.set_level(r, level);
            env.restart(r);
        }
    });
    let tile = ev.env().terrain().expect("terrain on").tile(level, 0).clone();
    let tcfg = env_cfg.terrain.clone();
    let mut outcome = vec![Outcome::Running; n];
    let mut best = vec![0.0f32; n];
    let mut z_c: Option<ZcMoments> = None;
    let steps = (tc.time_limit_s / ev.env().control_dt()).ceil() as usize + 1;
    for _ in 0..steps {
        let chunk = ev.step(1)?;
        // The latent the policy acted on in this step, for the robots still on the course.
        if !ev.rollout.z_c.is_empty() {
            let d = ev.rollout.z_c.len() / n;
            let m =
                z_c.get_or_insert_with(|| ZcMoments { n: 0, sum: vec![0.0; d], sq: vec![0.0; d] });
            m.add(&ev.rollout.z_c, (0..n).filter(|&r| outcome[r] == Outcome::Running));
        }
        let dones = gallop_proto::codec::decode_u8(chunk.dones.as_ref(), &[1, n])?;
        let timeouts = gallop_proto::codec::decode_u8(chunk.timeouts.as_ref(), &[1, n])?;
        for r in 0..n {
            if outcome[r] != Outcome::Running {
                continue;
            }
            let p = ev.env().world.state(r).pos;
            let pos = [p.x, p.y, p.z];
            outcome[r] = judge(&tile, &tcfg, pos, dones[r] == 1, timeouts[r] == 1);
            match outcome[r] {
                Outcome::Running | Outcome::LeftLane => {
                    best[r] = best[r].max(progress(&tile, &tcfg, pos))
                }
                Outcome::Success => best[r] = 1.0,
                _ => {}
            }
        }
        if outcome.iter().all(|o| *o != Outcome::Running) {
            break;
        }
    }
    let count = |o: Outcome| outcome.iter().filter(|x| **x == o).count() as u32;
    Ok(Cell {
        difficulty: tcfg.difficulty(level),
        robots: n as u32,
        successes: count(Outcome::Success),
        fell: count(Outcome::Fell),
        // A robot still running after the last step ran out of time too.
        timed_out: count(Outcome::TimedOut) + count(Outcome::Running),
        left_lane: count(Outcome::LeftLane),
        progress_sum: best.iter().map(|&b| b as f64).sum(),
        z_c,
    })
}

/// The seed of (row, level): the same for every policy, so columns face the same starts.
fn unit_seed(seed: u64, row: usize, level: usize) -> u64 {
    gallop_learner::rng::SplitMix64::new(seed ^ ((row as u64) << 32 | level as u64)).next_u64()
}

/// The shortest tail of `p` (its file stem, then with its folders) that no other path in
/// `all` shares: two runs' `snapshots/latest.onnx` become `run-a/snapshots/latest` and
/// `run-b/snapshots/latest`.
pub fn column_name(p: &Path, all: &[PathBuf]) -> String {
    let tail = |q: &Path, k: usize| -> String {
        let parts: Vec<String> = q
            .with_extension("")
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        parts[parts.len().saturating_sub(k)..].join("/")
    };
    let depth = p.components().count();
    (1..=depth)
        .map(|k| tail(p, k))
        .find(|name| {
            all.iter().filter(|q| tail(q, name.matches('/').count() + 1) == *name).count() <= 1
        })
        .unwrap_or_else(|| p.display().to_string())
}

/// One policy of the table: its column.
#[derive(Debug, Clone)]
pub struct Column {
    /// The column's name (`column_name`, or the caller's).
    pub name: String,
    /// The snapshot (ONNX bytes).
    pub onnx: Vec<u8>,
    /// Its sha256, kept with the run so a merge can check its shards ran the same policies.
    pub sha256: String,
    /// It reads the simulator's terrain scan (a teacher): the camera rows (Blind Crawl,
    /// Camera-offset Traversal) test what a camera's loss or offset does, which a policy that
    /// never looks through it cannot show, so they are n/a for it and not run.
    pub privileged: bool,
}

impl Column {
    /// A column of `onnx` named `name` (not privileged; [`load_policies`] sets that).
    pub fn new(name: String, onnx: Vec<u8>) -> Self {
        let sha256 = gallop_proto::snapshot::sha256_hex(&onnx);
        Self { name, onnx, sha256, privileged: false }
    }

    /// Whether `row` applies to this policy (else its cells stay empty: n/a).
    pub fn runs(&self, row: &Row) -> bool {
        !(self.privileged && row.variant != Variant::Nominal)
    }
}

/// One unit of work: a policy on one level of one row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Unit {
    /// Index into the rows run (`rows(tc)`).
    pub row: usize,
    /// Index into the policies.
    pub policy: usize,
    /// Difficulty level.
    pub level: usize,
}

/// The snapshots to compare, each loaded once to check it is one. A teacher's column says
/// that it reads the simulator's terrain (`NAME (privileged terrain)`), so it is never
/// mistaken for a policy that sees only what a robot can.
pub fn load_policies(paths: &[PathBuf]) -> Result<Vec<Column>> {
    let mut out = Vec::new();
    for p in paths {
        let bytes = std::fs::read(p).with_context(|| format!("read {}", p.display()))?;
        let policy =
            Policy::load(&bytes, 1).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
        let mut name = column_name(p, paths);
        let privileged = policy.scan_len() > 0;
        if privileged {
            name.push_str(" (privileged terrain)");
        }
        out.push(Column { privileged, ..Column::new(name, bytes) });
    }
    Ok(out)
}

/// The units a run (or shard) does, in order: every (row, level) with robots, for each
/// policy the row applies to ([`Column::runs`]).
pub fn plan(
    tc: &TableConfig,
    policies: &[Column],
    robots: usize,
    shard: Option<(usize, usize)>,
) -> Vec<Unit> {
    let mut units = Vec::new();
    for (ri, row) in rows(tc).iter().enumerate() {
        for l in 0..tc.levels {
            if robots_at(robots, tc.levels, l) == 0
                || shard.is_some_and(|(k, n)| (row.index * tc.levels + l) % n != k)
            {
                continue;
            }
            units.extend(
                (0..policies.len()).filter(|&p| policies[p].runs(row)).map(|policy| Unit {
                    row: ri,
                    policy,
                    level: l,
                }),
            );
        }
    }
    units
}

/// Runs the table (or shard `shard` of it) for `policies` on all cores; `progress` hears
/// (units done, units).
pub fn run(
    cfg: &GallopConfig,
    policies: &[Column],
    robots: usize,
    seed: u64,
    shard: Option<(usize, usize)>,
    progress: impl Fn(usize, usize) + Sync,
) -> Result<TableRun> {
    let tc = &cfg.table;
    ensure!(robots > 0, "--robots must be positive");
    if let Some((k, n)) = shard {
        ensure!(n > 0 && k < n, "--shard K/N needs 0 <= K < N (got {k}/{n})");
    }
    let rows = rows(tc);
    let units = plan(tc, policies, robots, shard);
    let model = gallop_sim::robot::load_model(&cfg.sim.urdf)?;
    let results: Mutex<Vec<Option<Result<Cell>>>> =
        Mutex::new((0..units.len()).map(|_| None).collect());
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let threads =
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1).min(units.len().max(1));
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&Unit { row: ri, policy: pi, level: l }) = units.get(i) else { break };
                    let r = run_unit(
                        cfg,
                        &model,
                        &rows[ri],
                        l,
                        robots_at(robots, tc.levels, l),
                        &policies[pi].onnx,
                        unit_seed(seed, rows[ri].index, l),
                    );
                    results.lock().expect("results lock")[i] = Some(r);
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1, units.len());
                }
            });
        }
    });
    let mut cells = vec![vec![vec![None; tc.levels]; policies.len()]; rows.len()];
    for (&Unit { row: ri, policy: pi, level: l }, r) in
        units.iter().zip(results.into_inner().expect("results lock"))
    {
        let r = r.expect("every unit ran").with_context(|| {
            format!(
                "{} ({}) level {l}, policy {}",
                rows[ri].skill, rows[ri].direction, policies[pi].name
            )
        })?;
        cells[ri][pi][l] = Some(r);
    }
    Ok(TableRun {
        policies: policies.iter().map(|p| p.name.clone()).collect(),
        digests: policies.iter().map(|p| p.sha256.clone()).collect(),
        robots,
        seed,
        table: tc.clone(),
        shard,
        cells,
    })
}

/// Combines shard files into the whole table; they must come from one command line.
pub fn merge(shards: Vec<TableRun>) -> Result<TableRun> {
    let mut it = shards.into_iter();
    let Some(mut all) = it.next() else { bail!("--merge needs shard files") };
    for s in it {
        ensure!(
            s.digests == all.digests
                && s.robots == all.robots
                && s.seed == all.seed
                && s.table == all.table,
            "shards of different runs (policies, robots, seed or [table] differ)"
        );
        for (ri, row) in s.cells.into_iter().enumerate() {
            for (pi, pol) in row.into_iter().enumerate() {
                for (l, c) in pol.into_iter().enumerate() {
                    if let Some(c) = c {
                        ensure!(
                            all.cells[ri][pi][l].is_none(),
                            "two shards ran row {ri} level {l}"
                        );
                        all.cells[ri][pi][l] = Some(c);
                    }
                }
            }
        }
    }
    all.shard = None;
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gallop_sim::terrain::{Terrain, TerrainConfig};

    fn tile(kind: &str) -> (Tile, TerrainConfig) {
        let tc = TerrainConfig {
            enabled: true,
            types: vec![kind.parse().unwrap()],
            num_levels: 3,
            ..Default::default()
        };
        (Terrain::build(&tc).tile(1, 0).clone(), tc)
    }

    #[test]
    fn past_the_obstacle_succeeds_and_a_fall_does_not() {
        let (t, tc) = tile("stairs_up");
        let y = t.origin[1] + tc.tile_width / 2.0;
        let past = [t.origin[0] + t.goal_x + 0.01, y, 0.3];
        assert_eq!(judge(&t, &tc, past, false, false), Outcome::Success);
        assert_eq!(
            judge(&t, &tc, [t.origin[0] + tc.spawn_x, y, 0.3], false, false),
            Outcome::Running
        );
        // A termination is a failure wherever the (already reset) robot is.
        assert_eq!(judge(&t, &tc, past, true, false), Outcome::Fell);
        assert_eq!(judge(&t, &tc, past, true, true), Outcome::TimedOut);
        assert_eq!(
            judge(&t, &tc, [past[0], t.origin[1] - 0.1, 0.3], false, false),
            Outcome::LeftLane
        );
        assert_eq!(progress(&t, &tc, past), 1.0);
        assert_eq!(progress(&t, &tc, [t.origin[0], y, 0.3]), 0.0);
    }

    #[test]
    fn columns_are_named_by_the_shortest_distinct_tail() {
        let all = [
            PathBuf::from("runs/a/snapshots/latest.onnx"),
            PathBuf::from("runs/b/snapshots/latest.onnx"),
            PathBuf::from("x/stairs.onnx"),
        ];
        assert_eq!(column_name(&all[0], &all), "a/snapshots/latest");
        assert_eq!(column_name(&all[2], &all), "stairs");
    }

    /// The harness's rules do not come from the policy's config: a teacher's config (rearing
    /// allowed, no base-contact end, randomised dynamics, its own tiles) and the flat
    /// preset's give the same row env but for the robot's hardware (the scan).
    #[test]
    fn the_rules_are_the_same_whatever_config_the_table_is_given() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let load = |f: &str| GallopConfig::load(Some(&root.join("configs/train").join(f))).unwrap();
        let (flat, teacher) = (load("flat.toml"), load("teacher.toml"));
        assert_ne!(flat.env.max_tilt_gravity, teacher.env.max_tilt_gravity);
        let mut odd = teacher.clone();
        odd.env.base_contact_ends = false;
        odd.env.domain_rand.enabled = true;
        odd.env.terrain.tile_length = 12.0;
        odd.env.terrain.num_steps = 7;
        odd.env.episode_length_s = 3.0;
        for row in &rows(&flat.table) {
            let a = row_env(&flat, row, 4, Reads::default());
            let mut b = row_env(&odd, row, 4, Reads::default());
            assert!(b.scan.enabled, "the teacher's hardware comes along");
            b.scan = a.scan.clone();
            assert_eq!(a, b, "row {}", row.skill);
            assert_eq!((a.max_tilt_gravity, a.base_contact_ends), (0.99, true));
            assert!(!a.domain_rand.enabled && a.domain_rand.push_interval_s == 0.0);
        }
    }

    /// The real env: a robot placed past the obstacle succeeds after a step; one placed
    /// upside down is terminated and fails.
    #[test]
    fn in_the_env_past_the_goal_succeeds_and_upside_down_fails() {
        let cfg = GallopConfig::default();
        let row = &rows(&cfg.table)[2];
        let env_cfg = row_env(&cfg, row, 2, Reads::default());
        let mut env = gallop_sim::env::VecEnv::new(
            &gallop_sim::robot::RobotModel::lite3(),
            &cfg.sim,
            &env_cfg,
            1,
        );
        for r in 0..2 {
            env.set_level(r, 3);
            env.restart(r);
        }
        let t = env.terrain().unwrap().tile(3, 0).clone();
        let q = env_cfg.default_q();
        let y = t.origin[1] + env_cfg.terrain.tile_width / 2.0;
        use rapier3d::math::{Rotation, Vector};
        env.place(0, Vector::new(t.origin[0] + t.goal_x + 0.3, y, 0.35), Rotation::IDENTITY, &q);
        env.place(
            1,
            Vector::new(t.origin[0] + env_cfg.terrain.spawn_x, y, 0.35),
            Rotation::from_rotation_x(std::f32::consts::PI),
            &q,
        );
        let out = env.step(&[0.0; 24]);
        let pos = |r: usize| {
            let p = env.world.state(r).pos;
            [p.x, p.y, p.z]
        };
        assert_eq!(
            judge(&t, &env_cfg.terrain, pos(0), out.dones[0] == 1, out.timeouts[0] == 1),
            Outcome::Success
        );
        assert_eq!(
            judge(&t, &env_cfg.terrain, pos(1), out.dones[1] == 1, out.timeouts[1] == 1),
            Outcome::Fell
        );
    }

    #[test]
    fn collapse_is_zero_for_one_latent_and_1_over_sqrt_d_for_spread_ones() {
        let d = 4;
        let mut same = ZcMoments { n: 0, sum: vec![0.0; d], sq: vec![0.0; d] };
        same.add(&[1.0, 2.0, 3.0, 4.0, 2.0, 4.0, 6.0, 8.0], 0..2);
        assert!(same.collapse() < 1e-9, "one direction for every robot is collapsed");
        // +e_c and -e_c for every channel c: each channel reads +1 and -1 once in 2d samples
        // (0 otherwise), so its std is 1/sqrt(d).
        let mut spread = ZcMoments { n: 0, sum: vec![0.0; d], sq: vec![0.0; d] };
        let z: Vec<f32> = (0..2 * d)
            .flat_map(|k| {
                (0..d).map(
                    move |c| if c == k / 2 { if k % 2 == 0 { 1.0 } else { -1.0 } } else { 0.0 },
                )
            })
            .collect();
        spread.add(&z, 0..2 * d);
        assert!(
            (spread.collapse() - 1.0 / (d as f64).sqrt()).abs() < 1e-9,
            "{}",
            spread.collapse()
        );
    }

    #[test]
    fn skills_select_their_rows_and_an_unknown_one_is_refused() {
        let mut tc = TableConfig { skills: vec!["crawl".into()], ..TableConfig::default() };
        assert!(tc.validate().is_ok());
        let picked: Vec<_> = rows(&tc).iter().map(|r| (r.skill, r.direction)).collect();
        assert_eq!(
            picked,
            [("Crawl", "forward"), ("Crawl", "lateral"), ("Crawl", "backward")],
            "Blind Crawl is its own skill"
        );
        let two = [Column::new("a".into(), vec![]), Column::new("b".into(), vec![])];
        assert_eq!(plan(&tc, &two, 100, None).len(), 3 * 10 * 2);
        assert_eq!(rows(&TableConfig::default()).len(), 10);
        tc.skills = vec!["Crawling".into()];
        let e = tc.validate().unwrap_err();
        assert!(
            e.contains("table.skills") && e.contains("\"Crawling\"") && e.contains("Blind Crawl"),
            "{e}"
        );
    }

    #[test]
    fn a_teacher_runs_every_row_but_the_camera_ones() {
        let tc = TableConfig::default();
        let vision = Column::new("vision".into(), vec![]);
        let teacher = Column { privileged: true, ..Column::new("teacher".into(), vec![]) };
        let units = plan(&tc, &[vision, teacher], 100, None);
        let rows = rows(&tc);
        let of = |p: usize| -> Vec<&str> {
            let mut names: Vec<&str> =
                units.iter().filter(|u| u.policy == p).map(|u| rows[u.row].skill).collect();
            names.dedup();
            names
        };
        assert_eq!(units.iter().filter(|u| u.policy == 0).count(), 10 * 10);
        assert_eq!(units.iter().filter(|u| u.policy == 1).count(), 8 * 10);
        assert!(of(0).contains(&"Blind Crawl") && of(0).contains(&"Camera-offset Traversal"));
        assert!(!of(1).contains(&"Blind Crawl") && !of(1).contains(&"Camera-offset Traversal"));
        assert!(of(1).contains(&"Crawl") && of(1).contains(&"High Jump"));
    }

    #[test]
    fn robots_spread_evenly_over_the_levels() {
        let n: Vec<usize> = (0..10).map(|l| robots_at(1000, 10, l)).collect();
        assert!(n.iter().all(|&k| k == 100));
        let n: Vec<usize> = (0..10).map(|l| robots_at(15, 10, l)).collect();
        assert_eq!(n.iter().sum::<usize>(), 15);
        assert!(n.iter().all(|&k| k == 1 || k == 2));
    }

    #[test]
    fn a_shard_file_keeps_every_bit_of_its_cells() {
        // serde_json's default float parser is off by an ulp on about one decimal in ten
        // (this value among them): merged shards then differed from the unsharded table in
        // the last digit. The workspace builds it with `float_roundtrip`.
        let x = 0.0009200217987060547_f64;
        let cell = Cell {
            progress_sum: x,
            z_c: Some(ZcMoments { n: 3, sum: vec![x / 3.0], sq: vec![x * x] }),
            ..Default::default()
        };
        let back: Cell = serde_json::from_str(&serde_json::to_string(&cell).unwrap()).unwrap();
        assert_eq!(back.progress_sum.to_bits(), x.to_bits());
        assert_eq!(back, cell);
    }
}
