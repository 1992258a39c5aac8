//! The `gam` command line.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod commands;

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
    /// Run the embedded world and a scripted pick-and-place over zenoh in this process.
    Demo(commands::demo::DemoArgs),
}

#[derive(Debug, Subcommand)]
enum Serve {
    /// The embedded tabletop world (camera, robot, simulator keys).
    World(commands::serve::WorldArgs),
    /// The GAM skill (goal / feedback / result / cancel) and its tracker service.
    Skill(commands::serve::SkillArgs),
}

#[derive(Debug, Subcommand)]
enum Bench {
    /// Render 640x480 RGB + depth + instance frames of the benchmark scene.
    Render(commands::bench::RenderArgs),
    /// Skill goal -> first feedback round trip over loopback (protocol only).
    SkillRtt(commands::bench::SkillRttArgs),
    /// GAM observation building for a 640x480 frame and four objects.
    Observation(commands::bench::ObservationArgs),
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn,k=warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Serve { what: Serve::World(args) } => commands::serve::world(args),
        Command::Serve { what: Serve::Skill(args) } => commands::serve::skill(args),
        Command::Bench { what: Bench::Render(args) } => commands::bench::render(args),
        Command::Bench { what: Bench::SkillRtt(args) } => commands::bench::skill_rtt(args),
        Command::Bench { what: Bench::Observation(args) } => commands::bench::observation(args),
        Command::Demo(args) => commands::demo::run(args),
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
