//! The run configuration: one TOML file whose sections each crate owns.
//!
//! `[run]` belongs to the binary; `[sim]`, `[env]`, `[actor]` to the actor; `[learner]` to
//! the learner; `[broker]` to the broker; `[security]` to gallop-proto (tokens, TLS, snapshot
//! keys: every process reads it); `[table]` to the binary's Table I harness and
//! `[promotion]` to its promotion gate. Unknown keys are errors (a typo never passes
//! silently), and every error names the file and the key.
//!
//! A leaf of the binary: it imports none of its other modules, and owns every section type
//! the binary itself reads, so the commands depend on it and never the other way.
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The embedded default (`configs/train/flat.toml`), used when no `--config` is given.
pub const DEFAULT_CONFIG: &str = include_str!("../configs/train/flat.toml");

/// `[run]`: what the binary itself reads.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Learner iterations (PPO updates). Default 1500.
    pub iterations: u64,
    /// Base seed; actor k uses seed + 1000 k. Default 1.
    pub seed: u64,
    /// Single-node mode: the actors pause while the learner updates and publishes, so the
    /// two take turns on the cores they share instead of fighting over them (the update
    /// runs at its bench speed and every chunk is at most one version old). False: both run
    /// at once, the rollout threads at `actor.nice`. Default true.
    pub take_turns: bool,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self { iterations: 1500, seed: 1, take_turns: true }
    }
}

/// The whole file.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GallopConfig {
    /// Run settings.
    pub run: RunConfig,
    /// Physics.
    pub sim: gallop_sim::sim::SimConfig,
    /// Task.
    pub env: gallop_sim::env::EnvConfig,
    /// Actors.
    pub actor: gallop_actor::stream::ActorConfig,
    /// Learner.
    pub learner: gallop_learner::config::LearnerConfig,
    /// Broker.
    pub broker: gallop_broker::BrokerConfig,
    /// The Table I harness (`gallop eval --table`).
    pub table: TableConfig,
    /// How a snapshot earns `promoted` (`gallop promote`, the learner's automatic gate).
    pub promotion: PromotionConfig,
    /// Tokens per role, TLS files, snapshot signing and trust (gallop-proto's section:
    /// every process dials or serves through it).
    pub security: gallop_proto::security::SecurityConfig,
}

impl GallopConfig {
    /// Parses `text`; `origin` names the file in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Self> {
        let table: toml::Table =
            toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        from_table(table, origin)
    }

    /// Loads `path`, or the embedded default. A file may start from another one with a
    /// top-level `extends = "other.toml"` (relative to the file): its tables are merged over
    /// the other's, key by key, so a preset says only what it changes.
    pub fn load(path: Option<&Path>) -> Result<Self> {
        match path {
            None => Self::parse(DEFAULT_CONFIG, "embedded configs/train/flat.toml"),
            Some(p) => from_table(load_merged(p, 0)?, &p.display().to_string()),
        }
    }

    /// Loads several files, each merged over the ones before it key by key (as `extends`
    /// does): a preset, then what a deployment adds, e.g. a `[security]` file. None: the
    /// embedded default.
    pub fn load_layers(paths: &[PathBuf]) -> Result<Self> {
        let Some((first, rest)) = paths.split_first() else { return Self::load(None) };
        if rest.is_empty() {
            return Self::load(Some(first));
        }
        let mut value = load_merged(first, 0)?;
        for p in rest {
            merge(&mut value, load_merged(p, 0)?);
        }
        let origin = paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" + ");
        from_table(value, &origin)
    }

    /// Value checks serde cannot express; errors name the key.
    pub fn validate(&self) -> Result<()> {
        if let Some(key) =
            toml::Value::try_from(self).ok().as_ref().and_then(|v| non_finite_key(v, ""))
        {
            bail!("{key}: not a finite number (nan and inf are not settings)");
        }
        self.learner.validate().map_err(|e| anyhow::anyhow!(e))?;
        self.env.validate().map_err(|e| anyhow::anyhow!(e))?;
        self.table.validate().map_err(|e| anyhow::anyhow!(e))?;
        self.promotion.validate().map_err(|e| anyhow::anyhow!(e))?;
        if self.actor.chunk_steps == 0 {
            bail!("actor.chunk_steps must be positive");
        }
        if self.actor.num_actors == 0 {
            bail!("actor.num_actors must be positive");
        }
        if !(self.sim.dt > 0.0) || self.sim.decimation == 0 {
            bail!("sim.dt and sim.decimation must be positive");
        }
        if self.sim.solver_iterations == 0
            || self.sim.pgs_iterations == 0
            || !(self.sim.ground_contact_hz > 0.0)
        {
            bail!(
                "sim.solver_iterations, sim.pgs_iterations and sim.ground_contact_hz must be positive"
            );
        }
        if self.learner.scan_dim != self.env.scan.len() {
            bail!(
                "learner.scan_dim = {} must equal the values env.scan makes ({}: 2 x points + 4 x foot_grid^2, or 0 with env.scan off)",
                self.learner.scan_dim,
                self.env.scan.len()
            );
        }
        if self.learner.network == gallop_learner::config::Network::Psnet {
            let (s, p) = (&self.env.sensors, &self.learner.psnet);
            if !s.enabled {
                bail!("learner.network = \"psnet\" needs env.sensors.enabled = true");
            }
            if p.depth != s.depth.resolution
                || p.cube != s.cube.resolution
                || p.foot != s.foot.len()
            {
                bail!(
                    "learner.psnet sizes (depth {:?}, cube {}, foot {}) must match env.sensors (depth.resolution {:?}, cube.resolution {}, foot {})",
                    p.depth,
                    p.cube,
                    p.foot,
                    s.depth.resolution,
                    s.cube.resolution,
                    s.foot.len()
                );
            }
        }
        Ok(())
    }

    /// The resolved config as TOML (saved to the run folder).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }
}

/// The dotted key of the first NaN or infinity in `v`.
/// The config in `table` (from `origin`), validated. A value of the wrong type or an unknown
/// mode names its key by its whole path (`learner.schedule: unknown variant ...`).
fn from_table(table: toml::Table, origin: &str) -> Result<GallopConfig> {
    let cfg: GallopConfig =
        serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
            let path = e.path().to_string();
            let at = if path == "." { String::new() } else { format!("{path}: ") };
            anyhow::anyhow!("{origin}: {at}{}", e.into_inner())
        })?;
    cfg.validate().with_context(|| origin.to_string())?;
    Ok(cfg)
}

fn non_finite_key(v: &toml::Value, at: &str) -> Option<String> {
    let join = |k: &str| if at.is_empty() { k.to_string() } else { format!("{at}.{k}") };
    match v {
        toml::Value::Float(x) if !x.is_finite() => Some(at.to_string()),
        toml::Value::Table(t) => t.iter().find_map(|(k, v)| non_finite_key(v, &join(k))),
        toml::Value::Array(a) => {
            a.iter().enumerate().find_map(|(i, v)| non_finite_key(v, &format!("{at}[{i}]")))
        }
        _ => None,
    }
}

/// `path` as a TOML table with its `extends` chain resolved.
fn load_merged(path: &Path, depth: usize) -> Result<toml::Table> {
    if depth > 8 {
        bail!("{}: extends chain deeper than 8 (a cycle?)", path.display());
    }
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    let mut table: toml::Table =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let Some(base) = table.remove("extends") else { return Ok(table) };
    let Some(base) = base.as_str() else {
        bail!("{}: extends must be a file name", path.display())
    };
    let base_path = path.parent().unwrap_or(Path::new(".")).join(base);
    let mut merged = load_merged(&base_path, depth + 1)
        .with_context(|| format!("{}: extends {base}", path.display()))?;
    merge(&mut merged, table);
    Ok(merged)
}

/// Merges `over` into `base`: tables key by key, anything else replaced.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// `--config`, as every command takes it: layered files, each later one merged over the
/// ones before it, key by key; the embedded `configs/train/flat.toml` when none is given.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArgs {
    /// Config file (TOML). Given more than once, each later file merges over the ones before
    /// it, key by key (e.g. a preset, then a `[security]` file). Default: the embedded
    /// configs/train/flat.toml.
    #[arg(long = "config")]
    pub paths: Vec<PathBuf>,
}

impl ConfigArgs {
    /// The merged, validated config.
    pub fn load(&self) -> Result<GallopConfig> {
        GallopConfig::load_layers(&self.paths)
    }
}

/// The skills of MOVE's Table I, by the paper's names and in its order (`table.skills`
/// picks rows by these; `eval::table` holds the rows themselves).
pub const TABLE_SKILLS: [&str; 6] = [
    "High Jump",
    "Long Jump",
    "Stairs Traversal",
    "Crawl",
    "Blind Crawl",
    "Camera-offset Traversal",
];

/// `[table]`: the harness's ranges (the paper's maxima by default) and protocol.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TableConfig {
    /// Difficulty levels per row, evenly from 0 to 1. Default 10.
    pub levels: usize,
    /// Episode time limit (s). Default 20.
    pub time_limit_s: f32,
    /// Forward command of the jump rows (m/s). Default 0.8.
    pub jump_speed: f32,
    /// Command speed of the stairs and crawl rows (m/s). Default 0.5.
    pub traverse_speed: f32,
    /// High Jump: platform height from easiest to hardest (m). Default [0.1, 0.7].
    pub platform_height: [f32; 2],
    /// Long Jump: gap width (m). Default [0.1, 0.9].
    pub gap_width: [f32; 2],
    /// Stairs Traversal: riser height (m). Default [0.05, 0.15].
    pub step_height: [f32; 2],
    /// Crawl: overhang clearance above the floor (m). Default [0.45, 0.2].
    pub overhang_clearance: [f32; 2],
    /// Camera-offset Traversal: the camera is raised by U[0, this] (m). Default 0.2.
    pub camera_offset_max: f32,
    /// Camera-offset Traversal: its terrain. Default `stairs_up`.
    pub camera_offset_terrain: gallop_sim::terrain::TerrainKind,
    /// The skills (rows, by the paper's names, e.g. "Crawl") to run; empty runs every row.
    /// `eval --table --skill NAME` sets it. Default empty.
    pub skills: Vec<String>,
    /// A robot has fallen when |g_x| or |g_y| in its body frame passes this (on its side or
    /// flipped), whatever its training config ended episodes on. Default 0.99 (~1.5 rad).
    pub max_tilt_gravity: f32,
    /// The base touching the terrain is a fall. Default true.
    pub base_contact_ends: bool,
    /// The robots' dynamics in the harness (`[table.domain_rand]`, the same keys as
    /// `[env.domain_rand]`): nominal by default; pushes are never applied.
    pub domain_rand: gallop_sim::env::DomainRandConfig,
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            levels: 10,
            time_limit_s: 20.0,
            jump_speed: 0.8,
            traverse_speed: 0.5,
            platform_height: [0.1, 0.7],
            gap_width: [0.1, 0.9],
            step_height: [0.05, 0.15],
            overhang_clearance: [0.45, 0.2],
            camera_offset_max: 0.2,
            camera_offset_terrain: gallop_sim::terrain::TerrainKind::StairsUp,
            skills: Vec::new(),
            max_tilt_gravity: 0.99,
            base_contact_ends: true,
            domain_rand: gallop_sim::env::DomainRandConfig::default(),
        }
    }
}

impl TableConfig {
    /// Value checks; errors name the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.levels == 0 {
            return Err("table.levels must be positive".into());
        }
        if !(self.time_limit_s > 0.0) {
            return Err("table.time_limit_s must be positive".into());
        }
        for s in &self.skills {
            if !TABLE_SKILLS.iter().any(|k| k.eq_ignore_ascii_case(s)) {
                return Err(format!(
                    "table.skills: unknown skill {s:?} (known: {})",
                    TABLE_SKILLS.join(", ")
                ));
            }
        }
        Ok(())
    }
}

/// `promotion.method`: what a promotion's score measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromotionMethod {
    /// The eval tracker (`gallop eval`): linear-velocity tracking as a fraction of its
    /// maximum, mean actions, on the config's task.
    Tracking,
    /// The mean success rate over MOVE's Table I rows (`[table]`, `gallop eval --table`).
    Table,
}

/// `[promotion]`: how a snapshot earns `promoted`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PromotionConfig {
    /// The learner evaluates its newest snapshot at most once every this many iterations
    /// (0: no automatic promotion; `gallop promote` still works).
    pub every: u64,
    /// `tracking`: the eval tracker (`gallop eval`): linear-velocity tracking as a fraction
    /// of its maximum, mean actions, on the config's task. `table`: the mean success rate
    /// over MOVE's Table I rows (`[table]`, `gallop eval --table`).
    pub method: PromotionMethod,
    /// Robots (per row, for `table`).
    pub envs: usize,
    /// Simulated seconds (`tracking`; the table's rows have their own episode length).
    pub seconds: f32,
    /// Seed of the evaluation: the candidate and the incumbent see the same resets and
    /// commands.
    pub seed: u64,
    /// The candidate must score at least this.
    pub min_score: f64,
    /// ...and more than the incumbent's score plus this.
    pub margin: f64,
}

impl Default for PromotionConfig {
    fn default() -> Self {
        Self {
            every: 100,
            method: PromotionMethod::Tracking,
            envs: 16,
            seconds: 20.0,
            seed: 777,
            min_score: 0.5,
            margin: 0.01,
        }
    }
}

impl PromotionConfig {
    /// Why these settings cannot work, naming the key.
    pub fn validate(&self) -> Result<(), String> {
        if self.envs == 0 {
            return Err("promotion.envs must be at least 1".into());
        }
        if !(self.seconds > 0.0) {
            return Err(format!("promotion.seconds = {}: must be positive", self.seconds));
        }
        if !self.min_score.is_finite() || !(self.margin >= 0.0) {
            return Err("promotion.min_score must be finite and promotion.margin >= 0".into());
        }
        Ok(())
    }

    /// What the scores measure, kept with the promotion record.
    pub fn metric(&self) -> String {
        match self.method {
            PromotionMethod::Table => {
                format!("table I mean success, {} robots per row, seed {}", self.envs, self.seed)
            }
            PromotionMethod::Tracking => format!(
                "tracking_lin_vel of max, {} robots x {} s, mean actions, seed {}",
                self.envs, self.seconds, self.seed
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_parses() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut n = 0;
        for sub in ["train", "test", "ablations"] {
            let Ok(rd) = std::fs::read_dir(dir.join(sub)) else { continue };
            for e in rd {
                let p = e.unwrap().path();
                if p.extension().is_some_and(|x| x == "toml") {
                    GallopConfig::load(Some(&p)).unwrap();
                    n += 1;
                }
            }
        }
        assert!(n >= 2);
        GallopConfig::load(None).unwrap();
    }

    #[test]
    fn the_gpu_overlay_loads_everywhere_and_opens_in_a_gpu_build() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let layers = [
            dir.join("train/flat.toml"),
            dir.join("cluster/secure.toml"),
            dir.join("cluster/gpu.toml"),
        ];
        let cfg = GallopConfig::load_layers(&layers).unwrap();
        assert_eq!(cfg.learner.device, gallop_learner::config::LearnerDevice::Vulkan);
        if !cfg!(feature = "gpu") {
            let e = gallop_learner::device::open(cfg.learner.device).unwrap_err();
            assert!(e.contains("learner.device") && e.contains("--features gpu"), "{e}");
        }
    }

    #[test]
    fn errors_name_file_and_key() {
        let e = GallopConfig::parse("[learner]\nlearnin_rate = 1.0\n", "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.toml") && e.contains("learnin_rate"), "{e}");
        let e =
            GallopConfig::parse("[env]\nnum_envs = \"many\"\n", "y.toml").unwrap_err().to_string();
        assert!(e.contains("y.toml") && e.contains("num_envs"), "{e}");
        let e = GallopConfig::parse("[learner]\nschedule = \"cosine\"\n", "z.toml").unwrap_err();
        assert!(format!("{e:#}").contains("learner.schedule"), "{e:#}");
        // Every mode key: an unknown value names the key's path and the values it takes.
        for (section, key, bad, allowed) in [
            ("learner", "network", "cnn", "psnet"),
            ("learner", "device", "tpu", "vulkan"),
            ("learner.psnet", "surround_attention", "none", "cross"),
            ("sim", "drive", "servo", "motor"),
            ("env.sensors", "backend", "gpu", "terrain_bvh"),
            ("promotion", "method", "vibes", "tracking"),
            ("table", "camera_offset_terrain", "lava", "stairs_up"),
        ] {
            let text = format!("[{section}]\n{key} = \"{bad}\"\n");
            let e = format!("{:#}", GallopConfig::parse(&text, "m.toml").unwrap_err());
            let path = format!("{section}.{key}");
            assert!(e.contains(&path) && e.contains(bad) && e.contains(allowed), "{path}: {e}");
        }
        let e = GallopConfig::parse("[env.terrain]\ntypes = [\"gap\", \"lava\"]\n", "t.toml");
        let e = format!("{:#}", e.unwrap_err());
        assert!(
            e.contains("env.terrain.types") && e.contains("lava") && e.contains("overhang"),
            "{e}"
        );
        for bad in
            ["history_frames = 0", "history_frames = 11", "network = \"psnet\"\nhistory_frames = 1"]
        {
            let e = GallopConfig::parse(&format!("[learner]\n{bad}\n"), "h.toml").unwrap_err();
            assert!(format!("{e:#}").contains("learner.history_frames"), "{bad}: {e:#}");
        }
        let e = GallopConfig::parse("[learner]\nlearning_rate = nan\n", "n.toml").unwrap_err();
        assert!(format!("{e:#}").contains("learner.learning_rate: not a finite number"), "{e:#}");
        let e = GallopConfig::parse("[env.rewards]\ncollision = -inf\n", "i.toml").unwrap_err();
        assert!(format!("{e:#}").contains("env.rewards.collision"), "{e:#}");
    }

    #[test]
    fn extends_merges_key_by_key() {
        let dir = std::env::temp_dir().join(format!("gallop-extends-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("base.toml"),
            "[env]\nnum_envs = 7\nepisode_length_s = 3.0\n[learner]\nseed = 4\n",
        )
        .unwrap();
        std::fs::write(dir.join("child.toml"), "extends = \"base.toml\"\n[env]\nnum_envs = 2\n")
            .unwrap();
        let c = GallopConfig::load(Some(&dir.join("child.toml"))).unwrap();
        assert_eq!((c.env.num_envs, c.env.episode_length_s, c.learner.seed), (2, 3.0, 4));
        std::fs::write(dir.join("bad.toml"), "extends = \"missing.toml\"\n").unwrap();
        let e = format!("{:#}", GallopConfig::load(Some(&dir.join("bad.toml"))).unwrap_err());
        assert!(e.contains("bad.toml") && e.contains("missing.toml"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn resolved_config_round_trips() {
        let c = GallopConfig::load(None).unwrap();
        assert_eq!(GallopConfig::parse(&c.to_toml(), "resolved").unwrap(), c);
    }
}
