//! gam-orchestrator: the task-graph executor, the evaluation runner, reports, and the
//! `gam` command line that runs them and serves components.
//!
//! The orchestrator talks to the world, the skill and the trackers only over zenoh; it
//! links `gam-sim` solely to host the embedded world server in its own process.

pub mod bus_args;
pub mod chart;
pub mod episode;
pub mod evaluator;
pub mod executor;
pub mod html;
pub mod report;
