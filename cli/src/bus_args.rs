//! Command-line options shared by every command that opens a zenoh session.

use std::path::PathBuf;

use gam_bus::{BusConfig, Mode};
use gam_core::keys::KeySpace;

/// Where the session listens and connects, and under which namespace it works.
#[derive(Debug, Clone, clap::Args)]
pub struct BusArgs {
    /// Endpoint to listen on (repeatable), e.g. `tcp/127.0.0.1:7447`.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint of a peer or router to connect to (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// A standard zenoh JSON5 config file; `--listen`/`--connect` are added to it.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// zenoh mode: peer, client or router.
    #[arg(long, default_value = "peer", value_parser = parse_mode)]
    pub mode: Mode,
    /// Key namespace of the robot.
    #[arg(long, default_value = "gam/panda")]
    pub namespace: String,
}

fn parse_mode(s: &str) -> Result<Mode, String> {
    match s {
        "peer" => Ok(Mode::Peer),
        "client" => Ok(Mode::Client),
        "router" => Ok(Mode::Router),
        other => Err(format!("unknown zenoh mode `{other}` (peer, client, router)")),
    }
}

impl BusArgs {
    /// The session config; `default_listen` applies when nothing says where to listen
    /// (neither `--listen` nor a `--zenoh-config` file, whose own endpoints then stand).
    pub fn config(&self, default_listen: &str) -> BusConfig {
        let listen = match (self.listen.is_empty(), &self.zenoh_config) {
            (false, _) => self.listen.clone(),
            (true, Some(_)) => Vec::new(),
            (true, None) => vec![default_listen.to_owned()],
        };
        BusConfig { mode: self.mode, listen, connect: self.connect.clone(), config_file: self.zenoh_config.clone() }
    }

    pub fn keys(&self) -> Result<KeySpace, gam_core::keys::KeyError> {
        KeySpace::new(&self.namespace)
    }
}
