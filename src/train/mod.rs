//! Training: a run's flags resolved (`run`), single-node mode (`single_node`), the learner
//! as a process (`learner`), and the Prometheus endpoint every process serves (`metrics`).
pub mod learner;
pub mod metrics;
pub mod run;
pub mod single_node;

pub use run::{Run, RunArgs};
