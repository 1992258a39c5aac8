//! `gam serve ...`: components as their own processes.

use std::path::PathBuf;

use anyhow::{Context, Result};
use gam_core::bus;
use gam_core::robot::{ArmSpec, RobotModel};
use gam_orchestrator::bus_args::BusArgs;
use gam_sim::server::WorldServer;
use gam_sim::world::{World, WorldConfig};

#[derive(Debug, clap::Args)]
pub struct WorldArgs {
    #[command(flatten)]
    pub bus: BusArgs,
    /// A robot URDF to use instead of the embedded Panda (same joint names).
    #[arg(long, value_name = "FILE")]
    pub urdf: Option<PathBuf>,
    /// Simulated seconds per action target.
    #[arg(long, default_value_t = 0.1)]
    pub control_period_s: f64,
}

pub fn world(args: WorldArgs) -> Result<()> {
    let mut config = WorldConfig::panda()?;
    if let Some(path) = &args.urdf {
        config.robot = RobotModel::from_urdf_file(path, ArmSpec::panda())?;
    }
    anyhow::ensure!(
        args.control_period_s.is_finite() && args.control_period_s > 0.0,
        "--control-period-s must be > 0, got {}",
        args.control_period_s
    );
    config.control_period_s = args.control_period_s;
    let keys = args.bus.keys()?;
    let bus_config = args.bus.config(&format!("tcp/127.0.0.1:{}", bus::DEFAULT_PORT));
    super::runtime()?.block_on(async move {
        let session = bus::open(&bus_config).await.context("opening the zenoh session")?;
        let server = WorldServer::start(&session, World::new(config), keys).await?;
        tracing::info!(listen = ?bus_config.listen, connect = ?bus_config.connect, "gam world ready; Ctrl-C stops it");
        tokio::signal::ctrl_c().await.context("waiting for Ctrl-C")?;
        server.shutdown();
        session.close().await.map_err(|e| anyhow::anyhow!("closing the session: {e}"))?;
        Ok(())
    })
}
