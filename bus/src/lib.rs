//! gam-bus: the node API a Rust peer of gam uses, over zenoh.
//!
//! It owns the transport and nothing of the vocabulary (that is `gam-core`): open
//! sessions from our defaults (peer mode, loopback only, multicast scouting off) or from
//! a standard zenoh JSON5 config file, query peers with typed error replies, announce or
//! watch liveliness tokens; [`world`] is the typed client of the world protocol,
//! [`skill`] the long-running skill action (goal, feedback, result, cancel) with its
//! server and client, and [`tracker`] the tracker service with its server and client.

use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use zenoh::query::ConsolidationMode;
use zenoh::Session;

use gam_core::codec::{self, CodecError};
use gam_core::wire::ErrorReply;

pub mod skill;
pub mod tracker;
pub mod world;

pub use world::WorldClient;

/// The default TCP port a serving component listens on (`gam serve ...`).
pub const DEFAULT_PORT: u16 = 7447;

/// What went wrong on the bus.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    #[error("zenoh config `{key}`: {message}")]
    Config { key: String, message: String },
    #[error("zenoh config file {path}: {message}")]
    ConfigFile { path: String, message: String },
    #[error("opening the zenoh session: {0}")]
    Open(String),
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("no reply from `{key}` within {timeout_s} s (is the component running and connected?)")]
    NoReply { key: String, timeout_s: f64 },
    #[error("`{key}` answered with an error: {reply}")]
    Remote { key: String, reply: ErrorReply },
    #[error("`{key}` answered with an undecodable message: {error}")]
    Decode { key: String, error: CodecError },
    #[error("`{key}` is not alive within {timeout_s} s")]
    NotAlive { key: String, timeout_s: f64 },
}

impl BusError {
    fn zenoh(e: impl std::fmt::Display) -> Self {
        BusError::Zenoh(e.to_string())
    }
}

/// The zenoh mode of a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    #[default]
    Peer,
    Client,
    Router,
}

/// How to open a session. With `config_file` set, the file is the whole zenoh config
/// (standard JSON5) and `listen`/`connect` are added to it when non-empty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BusConfig {
    pub mode: Mode,
    /// Endpoints to listen on, for example `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints of peers or routers to connect to.
    pub connect: Vec<String>,
    pub config_file: Option<PathBuf>,
}

impl Default for BusConfig {
    /// Peer mode on loopback, an ephemeral port, no multicast scouting.
    fn default() -> Self {
        Self { mode: Mode::Peer, listen: vec!["tcp/127.0.0.1:0".into()], connect: Vec::new(), config_file: None }
    }
}

impl BusConfig {
    /// A serving component: listens on loopback `port`.
    pub fn serve_on(port: u16) -> Self {
        Self { listen: vec![format!("tcp/127.0.0.1:{port}")], ..Self::default() }
    }

    /// A client of components serving on loopback `port`.
    pub fn connect_to(port: u16) -> Self {
        Self { connect: vec![format!("tcp/127.0.0.1:{port}")], ..Self::default() }
    }

    /// The zenoh configuration this describes.
    pub fn to_zenoh(&self) -> Result<zenoh::Config, BusError> {
        let mut config = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| BusError::ConfigFile { path: path.display().to_string(), message: e.to_string() })?,
            None => {
                let mut c = zenoh::Config::default();
                insert(&mut c, "scouting/multicast/enabled", "false")?;
                insert(&mut c, "mode", &json(&self.mode)?)?;
                // The default peer listens on every interface: always say where.
                insert(&mut c, "listen/endpoints", &json(&self.listen)?)?;
                c
            }
        };
        if self.config_file.is_some() && !self.listen.is_empty() && self.listen != BusConfig::default().listen {
            insert(&mut config, "listen/endpoints", &json(&self.listen)?)?;
        }
        if !self.connect.is_empty() {
            insert(&mut config, "connect/endpoints", &json(&self.connect)?)?;
        }
        Ok(config)
    }
}

fn json<T: Serialize>(v: &T) -> Result<String, BusError> {
    serde_json::to_string(v).map_err(|e| BusError::Config { key: "(value)".into(), message: e.to_string() })
}

fn insert(c: &mut zenoh::Config, key: &str, value: &str) -> Result<(), BusError> {
    c.insert_json5(key, value).map_err(|e| BusError::Config { key: key.into(), message: e.to_string() })
}

/// Opens a zenoh session.
pub async fn open(cfg: &BusConfig) -> Result<Session, BusError> {
    let config = cfg.to_zenoh()?;
    zenoh::open(config).await.map_err(|e| BusError::Open(e.to_string()))
}

/// Sends a query and returns the first reply's payload; an error reply becomes
/// [`BusError::Remote`], no reply within `timeout` becomes [`BusError::NoReply`].
pub async fn query(session: &Session, key: &str, payload: Vec<u8>, timeout: Duration) -> Result<Vec<u8>, BusError> {
    let replies = session
        .get(key)
        .payload(payload)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(BusError::zenoh)?;
    match replies.recv_async().await {
        Ok(reply) => match reply.into_result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(err) => {
                let bytes = err.payload().to_bytes();
                match codec::decode_json::<ErrorReply>(&bytes) {
                    Ok(reply) => Err(BusError::Remote { key: key.into(), reply }),
                    Err(error) => Err(BusError::Decode { key: key.into(), error }),
                }
            }
        },
        Err(_) => Err(BusError::NoReply { key: key.into(), timeout_s: timeout.as_secs_f64() }),
    }
}

/// Sends a JSON request and decodes the JSON reply.
pub async fn query_json<Req: Serialize, Rep: serde::de::DeserializeOwned>(
    session: &Session,
    key: &str,
    request: &Req,
    timeout: Duration,
) -> Result<Rep, BusError> {
    let bytes = query(session, key, codec::encode_json(request), timeout).await?;
    codec::decode_json(&bytes).map_err(|error| BusError::Decode { key: key.into(), error })
}

/// Announces a component as alive for as long as the token lives.
pub async fn declare_alive(session: &Session, key: &str) -> Result<zenoh::liveliness::LivelinessToken, BusError> {
    session.liveliness().declare_token(key.to_owned()).await.map_err(BusError::zenoh)
}

/// Waits until a liveliness token matching `key` exists.
pub async fn wait_alive(session: &Session, key: &str, timeout: Duration) -> Result<(), BusError> {
    let deadline = tokio::time::Instant::now() + timeout;
    loop {
        let replies = session
            .liveliness()
            .get(key.to_owned())
            .timeout(Duration::from_millis(500))
            .await
            .map_err(BusError::zenoh)?;
        if let Ok(reply) = replies.recv_async().await {
            if reply.result().is_ok() {
                return Ok(());
            }
        }
        if tokio::time::Instant::now() >= deadline {
            return Err(BusError::NotAlive { key: key.into(), timeout_s: timeout.as_secs_f64() });
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_is_loopback_peer_without_multicast() {
        let c = BusConfig::default().to_zenoh().unwrap();
        let s = format!("{c}");
        assert!(s.contains("127.0.0.1"), "{s}");
        assert!(BusConfig { config_file: Some("/nonexistent.json5".into()), ..Default::default() }
            .to_zenoh()
            .unwrap_err()
            .to_string()
            .contains("/nonexistent.json5"));
    }
}
