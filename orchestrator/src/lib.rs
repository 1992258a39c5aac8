//! gam-orchestrator: the task-graph executor, evaluators, the evaluation loop, run
//! directories and reports, as a library (the `gam` binary is `gam-cli`).
//!
//! It talks to the world, the skill and the trackers only over zenoh (`gam-bus`); it
//! links neither the simulator nor the skill, nor any recording back end: the executor
//! emits one typed event stream per episode (`gam_memory::EpisodeStream`), which the
//! memory, the trace and a recording (a `gam_memory::EpisodeSubscriber` handed in
//! through [`executor::Components`]) subscribe to.

pub mod episode;
pub mod evaluator;
pub mod executor;
pub mod layout;
pub mod manifest;
pub mod merge;
pub mod report;
pub mod run_dir;
pub mod suite;
