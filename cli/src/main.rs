//! The `gam` command line.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod bus_args;
mod commands;
mod help;
mod memory;

#[derive(Debug, Parser)]
#[command(name = "gam", version, about = "Run the Grounded Action Model as a long-horizon robot system")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve a component over zenoh as its own process.
    Serve {
        #[command(subcommand)]
        what: Serve,
    },
    /// Print benchmark figures.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
    /// Run the embedded world and skill, and sort four blocks through skill goals.
    Demo(commands::demo::DemoArgs),
    /// Evaluate scenarios (the four paper tasks by default): episodes.jsonl and reports.
    Eval(commands::eval::EvalArgs),
    /// Run one episode of a scenario with a readable trace.
    Run(commands::eval::RunArgs),
    /// Rebuild reports from episodes.jsonl; several directories side by side.
    Report(commands::eval::ReportArgs),
    /// Planners: ask a pointing model about image files.
    Planner {
        #[command(subcommand)]
        what: PlannerCmd,
    },
    /// MM-DiT head directories.
    Head {
        #[command(subcommand)]
        what: HeadCmd,
    },
    /// The robot: checks before evaluating on it.
    Robot {
        #[command(subcommand)]
        what: RobotCmd,
    },
    /// Scenario files: JSON schema, validation.
    Scenario {
        #[command(subcommand)]
        what: commands::eval::ScenarioCmd,
    },
}

#[derive(Debug, Subcommand)]
enum Serve {
    /// The embedded tabletop world (camera, robot, simulator keys).
    World(commands::serve::WorldArgs),
    /// The GAM skill (goal / feedback / result / cancel) and its tracker service.
    Skill(commands::serve::SkillArgs),
    /// A point tracker on `<ns>/tracker/<name>/{reinit,track,info}`, for a skill run with
    /// `--tracker zenoh=<name>`.
    Tracker(commands::serve::TrackerArgs),
    /// A planner (any built-in one) on `<ns>/planner/<name>/{begin,select}`.
    Planner(commands::serve::PlannerArgs),
}

#[derive(Debug, Subcommand)]
enum HeadCmd {
    /// Write a head directory (config.json, model.safetensors, stats.json,
    /// embeddings.json) with random weights, for `--head mmdit=DIR`.
    Init(commands::head::InitArgs),
}

#[derive(Debug, Subcommand)]
enum RobotCmd {
    /// Check the camera calibration the robot advertises against its own silhouette in
    /// a live frame: print the mismatch and the camera offset, write the overlay PNG.
    Check(commands::robot::CheckArgs),
}

#[derive(Debug, Subcommand)]
enum PlannerCmd {
    /// Ask `molmo2=URL` one query about an image: print the raw answer and the parsed
    /// points, and write the image with the points drawn on it.
    Probe(commands::planner::ProbeArgs),
    /// Check a served Molmo2 before an eval: its model list and probes of an embedded
    /// scene with one and two images; each failure explained with its fix, non-zero exit.
    Doctor(commands::planner::DoctorArgs),
}

#[derive(Debug, Subcommand)]
enum Bench {
    /// Render 640x480 RGB + depth + instance frames of the benchmark scene.
    Render(commands::bench::RenderArgs),
    /// Skill goal -> first feedback round trip over loopback (protocol only).
    SkillRtt(commands::bench::SkillRttArgs),
    /// Planner select or world execute round trip from the Rust client over loopback,
    /// against a Rust peer in-process or any peer at --connect (a Python one).
    PeerRtt(commands::bench_rtt::PeerRttArgs),
    /// GAM observation building for a 640x480 frame and four objects.
    Observation(commands::bench::ObservationArgs),
    /// Time the vision planner's segmentation and selection on the paper scenarios.
    Planner(commands::bench::PlannerArgs),
    /// Time the vision grounder (with the robot self-filter) on the paper scenarios.
    Grounder(commands::bench::GrounderArgs),
    /// The default suite with and without --record: the overhead of recordings.
    Record(commands::eval_bench::BenchRecordArgs),
    /// The MM-DiT head: ms per chunk for the paper and a reduced config, in candle and
    /// (when torch is installed) in PyTorch on the same weights and inputs.
    Head(commands::head::BenchHeadArgs),
    /// Episodes per second for several --workers counts, on the embedded defaults and
    /// with a planner answering after a fixed delay.
    EvalScaling(commands::eval_bench::BenchEvalScalingArgs),
    /// The default suite again and again in one process, with its memory, file
    /// descriptors, sockets and threads sampled every 50 episodes.
    Soak(commands::eval_bench::BenchSoakArgs),
    /// Milliseconds of simulation per control period, physics world against kinematic
    /// (the robot and eight objects, one thread).
    Physics(commands::bench_physics::BenchPhysicsArgs),
}

/// Logs to stderr and ignores write errors: a closed stderr (a pipe whose reader left)
/// must not take down the components this process hosts.
struct LossyStderr;

impl std::io::Write for LossyStderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let _ = std::io::stderr().write_all(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let _ = std::io::stderr().flush();
        Ok(())
    }
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    // Benchmarks log warnings only (unless RUST_LOG says otherwise): a line per skill goal
    // or episode would be part of what they time.
    let default_filter =
        if matches!(cli.command, Command::Bench { .. }) { "warn,k=warn" } else { "info,zenoh=warn,k=warn" };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter)),
        )
        .with_writer(|| LossyStderr)
        .init();
    match cli.command {
        Command::Serve { what: Serve::World(args) } => commands::serve::world(args),
        Command::Serve { what: Serve::Skill(args) } => commands::serve::skill(args),
        Command::Serve { what: Serve::Tracker(args) } => commands::serve::tracker(args),
        Command::Serve { what: Serve::Planner(args) } => commands::serve::planner(args),
        Command::Bench { what: Bench::Render(args) } => commands::bench::render(args),
        Command::Bench { what: Bench::SkillRtt(args) } => commands::bench::skill_rtt(args),
        Command::Bench { what: Bench::PeerRtt(args) } => commands::bench_rtt::peer_rtt(args),
        Command::Bench { what: Bench::Observation(args) } => commands::bench::observation(args),
        Command::Bench { what: Bench::Planner(args) } => commands::bench::planner(args),
        Command::Bench { what: Bench::Grounder(args) } => commands::bench::grounder(args),
        Command::Bench { what: Bench::Record(args) } => commands::eval_bench::bench_record(args),
        Command::Bench { what: Bench::Head(args) } => commands::head::bench(args),
        Command::Bench { what: Bench::EvalScaling(args) } => commands::eval_bench::bench_eval_scaling(args),
        Command::Bench { what: Bench::Physics(args) } => commands::bench_physics::bench_physics(args),
        Command::Bench { what: Bench::Soak(args) } => commands::eval_bench::bench_soak(args),
        Command::Head { what: HeadCmd::Init(args) } => commands::head::init(args),
        Command::Demo(args) => commands::demo::run(args),
        Command::Eval(args) => commands::eval::eval(args),
        Command::Run(args) => commands::eval::run(args),
        Command::Report(args) => commands::eval::report_cmd(args),
        Command::Planner { what: PlannerCmd::Probe(args) } => commands::planner::probe(args),
        Command::Planner { what: PlannerCmd::Doctor(args) } => commands::planner::doctor(args),
        Command::Robot { what: RobotCmd::Check(args) } => commands::robot::check(args),
        Command::Scenario { what } => commands::eval::scenario(what),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cli_parses() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }
}
