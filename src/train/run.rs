//! What a training command runs: its flags (`gallop train`, `gallop learner`) resolved into
//! a config, a run folder and the checkpoint it resumes from.
use crate::config::{ConfigArgs, GallopConfig};
use anyhow::Result;
use std::path::PathBuf;

/// The flags of a training run (single node or learner process).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RunArgs {
    /// The run's config (`--resume` without it reuses the run folder's).
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Run folder (snapshots/, checkpoints/, metrics.jsonl). Default runs/<timestamp>.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Total learner iterations (overrides run.iterations).
    #[arg(long)]
    pub iterations: Option<u64>,
    /// Resume the run in this folder (its checkpoints/latest.bin and config.toml).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Resume from --run-dir when it holds a checkpoint, else start there (a restarted
    /// container picks up its run from its volume).
    #[arg(long, requires = "run_dir", conflicts_with = "resume")]
    pub auto_resume: bool,
    /// Serve Prometheus metrics (GET /metrics) on this address, e.g. 0.0.0.0:9100.
    #[arg(long)]
    pub metrics_listen: Option<String>,
}

/// A resolved training run.
#[derive(Debug, Clone)]
pub struct Run {
    /// The whole config (with `--iterations` applied).
    pub cfg: GallopConfig,
    /// The run folder.
    pub dir: PathBuf,
    /// The checkpoint to resume from (`--resume`, `--auto-resume`).
    pub checkpoint: Option<PathBuf>,
    /// Where the Prometheus endpoint listens, if anywhere.
    pub metrics_listen: Option<String>,
}

impl RunArgs {
    /// Config, run folder and checkpoint from the flags. `--resume DIR` reuses DIR's saved
    /// config (unless `--config` overrides it) and its `checkpoints/latest.bin`.
    pub fn resolve(mut self) -> Result<Run> {
        if self.auto_resume
            && let Some(dir) = &self.run_dir
            && dir.join("checkpoints/latest.bin").exists()
        {
            eprintln!("gallop: resuming the run in {}", dir.display());
            self.resume = Some(dir.clone());
        }
        let mut cfg = match &self.resume {
            Some(dir) if self.config.paths.is_empty() && dir.join("config.toml").exists() => {
                GallopConfig::load(Some(&dir.join("config.toml")))?
            }
            _ => self.config.load()?,
        };
        if let Some(n) = self.iterations {
            cfg.run.iterations = n;
        }
        let checkpoint = match &self.resume {
            Some(dir) => {
                let p = dir.join("checkpoints/latest.bin");
                anyhow::ensure!(
                    p.exists(),
                    "--resume {}: no checkpoints/latest.bin there",
                    dir.display()
                );
                Some(p)
            }
            None => None,
        };
        let dir = self.run_dir.or(self.resume).unwrap_or_else(|| {
            let t = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap_or_default()
                .as_secs();
            PathBuf::from(format!("runs/{t}"))
        });
        Ok(Run { cfg, dir, checkpoint, metrics_listen: self.metrics_listen })
    }
}
