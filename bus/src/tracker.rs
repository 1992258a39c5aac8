//! The tracker service over zenoh: [`TrackerServer`] serves a [`TrackerBackend`] under
//! `<ns>/tracker/<name>/{reinit,track,info}` with the liveliness token
//! `<ns>/alive/tracker/<name>`; [`TrackerClient`] is its typed client. A tracker served
//! this way runs in its own process (`gam serve tracker`), and the skill, the executor or
//! a test talk to it the same way as to the tracker embedded in the skill.

use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use gam_core::codec;
use gam_core::keys::KeySpace;
use gam_core::skill_wire::{self, TrackReply, TrackRequest, TrackerAck, TrackerInfo, TrackerReinit};
use gam_core::wire::{ErrorReply, Frame};
use zenoh::query::Query;
use zenoh::Session;

use crate::BusError;

/// What a tracker service does; [`TrackerServer`] calls it for each request.
#[async_trait]
pub trait TrackerBackend: Send + Sync {
    /// The tracker's name and what it needs.
    fn info(&self) -> TrackerInfo;

    /// `reinit`: place the points on the world's latest frame of the named camera.
    async fn reinit(&self, req: TrackerReinit) -> Result<TrackerAck, ErrorReply>;

    /// `track`: reinitialise on `frame` when asked, then follow the tracks into it.
    async fn track(&self, req: TrackRequest, frame: Frame) -> Result<TrackReply, ErrorReply>;
}

/// Serves a tracker backend; dropping it withdraws the queryables and the token.
pub struct TrackerServer {
    _reinit: zenoh::query::Queryable<()>,
    _track: zenoh::query::Queryable<()>,
    _info: zenoh::query::Queryable<()>,
    _token: zenoh::liveliness::LivelinessToken,
    name: String,
}

impl std::fmt::Debug for TrackerServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrackerServer").field("name", &self.name).finish()
    }
}

fn answer<T: serde::Serialize>(query: &Query, result: Result<T, ErrorReply>) {
    use zenoh::Wait;
    let sent = match result {
        Ok(reply) => query.reply(query.key_expr().clone(), codec::encode_json(&reply)).wait(),
        Err(e) => {
            tracing::warn!(key = %query.key_expr(), error = %e, "tracker request refused");
            query.reply_err(codec::encode_json(&e)).wait()
        }
    };
    if let Err(e) = sent {
        tracing::warn!(key = %query.key_expr(), error = %e, "tracker reply not sent");
    }
}

fn payload(query: &Query) -> Vec<u8> {
    query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default()
}

impl TrackerServer {
    /// Serves `backend` under its name (`info().tracker`) in `keys`' namespace.
    pub async fn start(session: &Session, keys: &KeySpace, backend: Arc<dyn TrackerBackend>) -> Result<Self, BusError> {
        let name = backend.info().tracker;
        let handle = tokio::runtime::Handle::current();
        let (b, h) = (backend.clone(), handle.clone());
        let reinit = session
            .declare_queryable(keys.tracker_reinit(&name))
            .callback(move |query| {
                let b = b.clone();
                h.spawn(async move {
                    let result = match codec::decode_json::<TrackerReinit>(&payload(&query)) {
                        Ok(req) => b.reinit(req).await,
                        Err(e) => Err(ErrorReply::from_codec(&e)),
                    };
                    answer(&query, result);
                });
            })
            .await
            .map_err(BusError::zenoh)?;
        let (b, h) = (backend.clone(), handle);
        let track = session
            .declare_queryable(keys.tracker_track(&name))
            .callback(move |query| {
                let b = b.clone();
                h.spawn(async move {
                    let result = match skill_wire::decode_track_request(&payload(&query)) {
                        Ok((req, frame)) => b.track(req, frame).await,
                        Err(e) => Err(ErrorReply::from_codec(&e)),
                    };
                    answer(&query, result);
                });
            })
            .await
            .map_err(BusError::zenoh)?;
        let b = backend;
        let info = session
            .declare_queryable(keys.tracker_info(&name))
            .callback(move |query| answer(&query, Ok(b.info())))
            .await
            .map_err(BusError::zenoh)?;
        let token = crate::declare_alive(session, &keys.alive(&format!("tracker/{name}"))).await?;
        tracing::info!(tracker = %name, key = %keys.tracker_track(&name), "tracker serving");
        Ok(Self { _reinit: reinit, _track: track, _info: info, _token: token, name })
    }
}

/// Talks to one tracker service.
#[derive(Debug, Clone)]
pub struct TrackerClient {
    session: Session,
    keys: KeySpace,
    name: String,
    timeout: Duration,
}

impl TrackerClient {
    /// A client of `<ns>/tracker/<name>/...`; each request waits at most `timeout`.
    pub fn new(session: Session, keys: KeySpace, name: &str, timeout: Duration) -> Self {
        Self { session, keys, name: name.to_owned(), timeout }
    }

    /// The name the tracker is served under.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Waits for the tracker's liveliness token.
    pub async fn wait_alive(&self, timeout: Duration) -> Result<(), BusError> {
        crate::wait_alive(&self.session, &self.keys.alive(&format!("tracker/{}", self.name)), timeout).await
    }

    /// `info`: the tracker's name and what it needs.
    pub async fn info(&self) -> Result<TrackerInfo, BusError> {
        let key = self.keys.tracker_info(&self.name);
        let bytes = crate::query(&self.session, &key, Vec::new(), self.timeout).await?;
        codec::decode_json(&bytes).map_err(|error| BusError::Decode { key, error })
    }

    /// `reinit`: the points on the world's latest frame.
    pub async fn reinit(&self, req: &TrackerReinit) -> Result<TrackerAck, BusError> {
        crate::query_json(&self.session, &self.keys.tracker_reinit(&self.name), req, self.timeout).await
    }

    /// `track`: follows the tracks into `frame` (reinitialising first when `req` says).
    pub async fn track(&self, req: &TrackRequest, frame: &Frame) -> Result<TrackReply, BusError> {
        let key = self.keys.tracker_track(&self.name);
        let bytes =
            crate::query(&self.session, &key, skill_wire::encode_track_request(req, frame), self.timeout).await?;
        codec::decode_json(&bytes).map_err(|error| BusError::Decode { key, error })
    }
}
