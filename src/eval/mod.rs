//! Scoring snapshots: the velocity tracker (`gallop eval`, `gallop import-policy`), MOVE's
//! Table I harness and its report (`gallop eval --table`), the promotion gate that both
//! feed (`gallop promote`, the learner's automatic gate), and the PNG charts of a table and
//! of a run's curves (`gallop plot-run`).
pub mod chart;
pub mod command;
pub mod curves;
pub mod evaluator;
pub mod promote;
pub mod report;
pub mod table;
pub mod table_cmd;
pub mod tracker;

pub use tracker::{EvalResult, EvalSpec, evaluate};
