//! The `gam` subcommands.

pub mod bench;
pub mod bench_physics;
pub mod bench_rtt;
pub mod demo;
pub mod eval;
pub mod eval_bench;
pub mod head;
pub mod operator;
pub mod operator_web;
pub mod planner;
pub mod robot;
pub mod serve;
pub mod supervise;
pub mod workers;

/// A multi-threaded tokio runtime (zenoh needs one).
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().worker_threads(2).build()?)
}
