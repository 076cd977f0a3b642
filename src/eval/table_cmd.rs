//! `gallop eval --table`: runs MOVE's Table I (or merges shard files), prints it, writes the
//! JSON, CSV and bar chart asked for.
use super::{chart, report, table};
use crate::config::ConfigArgs;
use anyhow::{Context, Result};
use std::path::PathBuf;

/// `gallop eval --table` flags (besides the policies, config and seed `gallop eval` takes).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TableArgs {
    /// MOVE's Table I: success rate per skill and command for each --policy.
    #[arg(long)]
    pub table: bool,
    /// Table: robots per row, spread evenly over `table.levels` difficulty levels.
    #[arg(long, default_value_t = 1000)]
    pub robots: usize,
    /// Table: a TOML file of reference success rates (`[[row]] skill, direction, success`)
    /// shown as its own column.
    #[arg(long)]
    pub paper: Option<PathBuf>,
    /// Table: also write it as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Table: also write it as CSV here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Table: a bar chart of the success rates (PNG).
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Table: run only shard K of N (K/N) and write the shard file to --out.
    #[arg(long)]
    pub shard: Option<String>,
    /// Table: where --shard writes its shard file.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Table: combine these shard files (instead of running).
    #[arg(long, num_args = 1..)]
    pub merge: Vec<PathBuf>,
    /// Table: run only this skill's rows (the paper's name, e.g. "Crawl"; repeat for
    /// several). Overrides `table.skills`.
    #[arg(long = "skill")]
    pub skills: Vec<String>,
}

impl TableArgs {
    /// Whether `gallop eval` is to run (or merge) the table rather than the tracker.
    pub fn wanted(&self) -> bool {
        self.table || !self.merge.is_empty()
    }
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || anyhow::anyhow!("--shard {s:?}: expected K/N, e.g. 0/4");
    let (k, n) = s.split_once('/').ok_or_else(bad)?;
    Ok((k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?))
}

/// `gallop eval --table`: runs (or merges) the table, prints it, writes the files asked for.
pub fn run(config: &ConfigArgs, policies: &[PathBuf], seed: u64, opt: &TableArgs) -> Result<()> {
    let mut cfg = config.load()?;
    if !opt.skills.is_empty() {
        cfg.table.skills = opt.skills.clone();
        cfg.table.validate().map_err(|e| anyhow::anyhow!("--skill: {e}"))?;
    }
    let started = std::time::Instant::now();
    let run = if !opt.merge.is_empty() {
        anyhow::ensure!(
            policies.is_empty() && opt.shard.is_none(),
            "--merge combines shard files: give no --policy or --shard with it"
        );
        let shards = opt
            .merge
            .iter()
            .map(|p| -> Result<table::TableRun> {
                let text =
                    std::fs::read_to_string(p).with_context(|| format!("read {}", p.display()))?;
                serde_json::from_str(&text)
                    .with_context(|| format!("{}: not a table shard file", p.display()))
            })
            .collect::<Result<Vec<_>>>()?;
        table::merge(shards)?
    } else {
        anyhow::ensure!(!policies.is_empty(), "--table needs at least one --policy");
        let shard = opt.shard.as_deref().map(parse_shard).transpose()?;
        anyhow::ensure!(
            shard.is_none() || opt.out.is_some(),
            "--shard writes a shard file: give --out FILE"
        );
        let loaded = table::load_policies(policies)?;
        let units = table::plan(&cfg.table, &loaded, opt.robots, shard).len();
        let bar = std::sync::Mutex::new(crate::progress::Progress::new(
            "gallop eval --table",
            "units",
            units as u64,
            0,
        ));
        let run = table::run(&cfg, &loaded, opt.robots, seed, shard, |done, total| {
            bar.lock()
                .expect("bar")
                .update(done as u64, format!("| {done}/{total} (policy, row, level) units"));
        })?;
        bar.into_inner().expect("bar").finish();
        if let Some(out) = &opt.out {
            gallop_proto::durable::write_atomic(out, serde_json::to_string(&run)?.as_bytes())
                .with_context(|| format!("write {}", out.display()))?;
            if shard.is_some() {
                eprintln!(
                    "gallop eval --table: shard {} written to {} in {:.0} s",
                    opt.shard.as_deref().unwrap_or_default(),
                    out.display(),
                    started.elapsed().as_secs_f64()
                );
                return Ok(());
            }
        }
        run
    };
    let reference =
        opt.paper.as_deref().map(|p| report::load_reference(p, &run.table)).transpose()?;
    let rep = report::report(&run, reference.as_ref());
    print!("{}", report::render(&rep));
    println!("({:.0} s)", started.elapsed().as_secs_f64());
    if let Some(p) = &opt.json {
        gallop_proto::durable::write_atomic(p, serde_json::to_string_pretty(&rep)?.as_bytes())
            .with_context(|| format!("write {}", p.display()))?;
    }
    if let Some(p) = &opt.csv {
        gallop_proto::durable::write_atomic(p, report::csv(&rep).as_bytes())
            .with_context(|| format!("write {}", p.display()))?;
    }
    if let Some(p) = &opt.plot {
        chart::bar_chart(p, &rep).with_context(|| format!("write {}", p.display()))?;
    }
    Ok(())
}
