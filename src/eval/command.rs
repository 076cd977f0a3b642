//! `gallop eval`'s flags and dispatch: a snapshot's velocity tracking (the tracker), or with
//! `--table` MOVE's Table I for one or more snapshots.
use super::table_cmd::{self, TableArgs};
use super::tracker::{self, EvalSpec};
use crate::config::ConfigArgs;
use anyhow::Result;
use std::path::PathBuf;

/// `gallop eval` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// The snapshot (ONNX), e.g. runs/<run>/snapshots/policy_001500.onnx; with --table,
    /// one column per --policy.
    #[arg(long)]
    pub policy: Vec<PathBuf>,
    /// The task's config.
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Robots.
    #[arg(long, default_value_t = 32)]
    pub envs: usize,
    /// Simulated seconds.
    #[arg(long, default_value_t = 60.0)]
    pub seconds: f32,
    /// Sample actions from the policy's Gaussian, as the actors do.
    #[arg(long)]
    pub stochastic: bool,
    /// Seed for resets and commands.
    #[arg(long, default_value_t = 12345)]
    pub seed: u64,
    /// Record robot 0 (pose, joints, sensors, rewards, terrain) as MCAP for Foxglove.
    #[arg(long)]
    pub record: Option<PathBuf>,
    #[command(flatten)]
    pub table: TableArgs,
}

/// Runs `gallop eval`.
pub fn run(args: &EvalArgs) -> Result<()> {
    if args.table.wanted() {
        return table_cmd::run(&args.config, &args.policy, args.seed, &args.table);
    }
    anyhow::ensure!(args.policy.len() == 1, "give one --policy (several only with --table)");
    let spec = EvalSpec {
        envs: args.envs,
        seconds: args.seconds,
        stochastic: args.stochastic,
        seed: args.seed,
        record: args.record.clone(),
    };
    tracker::run(&args.config.load()?, &args.policy[0], &spec)
}
