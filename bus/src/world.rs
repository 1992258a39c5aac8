//! A typed client of the world protocol: camera frames, robot state, lockstep execute,
//! and the simulator-only keys. Works the same against the embedded world and against a
//! robot bridge (which serves only the camera and robot keys).

use std::time::Duration;

use zenoh::query::ConsolidationMode;
use zenoh::Session;

use crate as bus;
use crate::BusError;

use gam_core::codec;
use gam_core::keys::KeySpace;
use gam_core::wire::{
    ActionTarget, EventRequest, ExecuteReply, ExecuteRequest, Frame, Predicate, ResetRequest, RobotInfo, RobotState,
    SceneSpec, SimEvent, SimInfo, TruthReply, TruthRequest, WorldReply, PROTOCOL_VERSION,
};

/// How long a world request waits for its reply unless told otherwise.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// Talks to one world (robot + camera, and the simulator keys where served).
#[derive(Debug, Clone)]
pub struct WorldClient {
    session: Session,
    keys: KeySpace,
    camera: String,
    timeout: Duration,
    /// How long an execute reply may take (`robot/info.execute_timeout_s`); `timeout`
    /// when `None`.
    execute_timeout: Option<Duration>,
    /// The controller id its executes carry (the world's lease); anonymous when `None`.
    controller: Option<String>,
}

impl WorldClient {
    pub fn new(session: Session, keys: KeySpace, camera: &str) -> Self {
        Self {
            session,
            keys,
            camera: camera.to_owned(),
            timeout: DEFAULT_TIMEOUT,
            execute_timeout: None,
            controller: None,
        }
    }

    /// Executes as controller `id` (they then take and hold the world's exclusive lease
    /// on the arm while a liveliness token [`Self::declare_controller`] lives).
    pub fn with_controller(mut self, id: Option<String>) -> Self {
        self.controller = id;
        self
    }

    /// Declares this client's controller liveliness token
    /// `<ns>/alive/controller/<id>/<session zid>`: the world's lease held by `id` ends
    /// when every token under `<ns>/alive/controller/<id>` is gone. `Ok(None)` for
    /// an anonymous client.
    pub async fn declare_controller(&self) -> Result<Option<zenoh::liveliness::LivelinessToken>, BusError> {
        let Some(id) = &self.controller else { return Ok(None) };
        if !gam_core::keys::valid_controller_id(id) {
            return Err(BusError::Config {
                key: "controller".into(),
                message: format!("`{id}` is not one key chunk (no `/`, `*`, `$`, `?`, `#` or spaces)"),
            });
        }
        // One key per session: the eval and its skill may act as one controller.
        let key = format!("{}/{}", self.keys.alive_controller(id), self.session.zid());
        bus::declare_alive(&self.session, &key).await.map(Some)
    }

    /// Sets how long a request may wait for its reply.
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// How long a request waits for its reply.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// Sets how long an execute reply may take (a bridge whose chunks take longer than
    /// the request timeout says so in `robot/info.execute_timeout_s`).
    pub fn with_execute_timeout(mut self, timeout: Option<Duration>) -> Self {
        self.execute_timeout = timeout;
        self
    }

    /// The same client set up from what the world says of itself: the camera to look
    /// through and the execute timeout.
    pub fn with_info(self, info: &RobotInfo) -> Self {
        let execute = info
            .execute_timeout_s
            .filter(|t| t.is_finite() && *t > 0.0)
            .map(|t| Duration::from_secs_f64(t).max(self.timeout));
        self.with_camera(info.camera_name()).with_execute_timeout(execute)
    }

    pub fn keys(&self) -> &KeySpace {
        &self.keys
    }

    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Waits for the world's liveliness token.
    pub async fn wait_alive(&self, timeout: Duration) -> Result<(), BusError> {
        bus::wait_alive(&self.session, &self.keys.alive("world"), timeout).await
    }

    pub async fn reset(&self, scene: &SceneSpec, seed: u64) -> Result<WorldReply, BusError> {
        let req = ResetRequest { v: PROTOCOL_VERSION, scene: scene.clone(), seed };
        bus::query_json(&self.session, &self.keys.sim_reset(), &req, self.timeout).await
    }

    pub async fn event(&self, event: &SimEvent) -> Result<WorldReply, BusError> {
        let req = EventRequest { v: PROTOCOL_VERSION, event: event.clone() };
        bus::query_json(&self.session, &self.keys.sim_event(), &req, self.timeout).await
    }

    pub async fn truth(&self, predicates: &[Predicate]) -> Result<TruthReply, BusError> {
        let req = TruthRequest { v: PROTOCOL_VERSION, predicates: predicates.to_vec() };
        bus::query_json(&self.session, &self.keys.sim_truth(), &req, self.timeout).await
    }

    /// What only a simulator says of itself (`sim/info`).
    pub async fn sim_info(&self) -> Result<SimInfo, BusError> {
        let key = self.keys.sim_info();
        let bytes = bus::query(&self.session, &key, Vec::new(), self.timeout).await?;
        codec::decode_json(&bytes).map_err(|error| BusError::Decode { key, error })
    }

    /// What the world says of itself (`robot/info`).
    pub async fn info(&self) -> Result<RobotInfo, BusError> {
        let key = self.keys.robot_info();
        let bytes = bus::query(&self.session, &key, Vec::new(), self.timeout).await?;
        codec::decode_json(&bytes).map_err(|error| BusError::Decode { key, error })
    }

    /// [`Self::info`], or [`RobotInfo::assumed`] (with a warning) when the world does not
    /// serve `robot/info` at all (no reply within `timeout`); an error reply is an error.
    pub async fn info_or_assumed(&self, timeout: Duration) -> Result<RobotInfo, BusError> {
        let key = self.keys.robot_info();
        match bus::query(&self.session, &key, Vec::new(), timeout).await {
            Ok(bytes) => codec::decode_json(&bytes).map_err(|error| BusError::Decode { key, error }),
            Err(BusError::NoReply { .. }) => {
                let assumed = RobotInfo::assumed();
                tracing::warn!(
                    key,
                    control_period_s = assumed.control_period_s,
                    camera = assumed.camera_name(),
                    "the world does not serve robot/info; assuming the defaults"
                );
                Ok(assumed)
            }
            Err(e) => Err(e),
        }
    }

    /// The same client looking through camera `camera`.
    pub fn with_camera(mut self, camera: &str) -> Self {
        self.camera = camera.to_owned();
        self
    }

    /// The camera this client asks for frames.
    pub fn camera(&self) -> &str {
        &self.camera
    }

    pub async fn state(&self) -> Result<RobotState, BusError> {
        let key = self.keys.robot_state();
        let bytes = bus::query(&self.session, &key, Vec::new(), self.timeout).await?;
        codec::decode_json(&bytes).map_err(|error| BusError::Decode { key, error })
    }

    /// Runs a chunk and returns the state after it.
    pub async fn execute(&self, targets: &[ActionTarget]) -> Result<ExecuteReply, BusError> {
        let req =
            ExecuteRequest { v: PROTOCOL_VERSION, targets: targets.to_vec(), controller: self.controller.clone() };
        let timeout = self.execute_timeout.unwrap_or(self.timeout);
        bus::query_json(&self.session, &self.keys.robot_execute(), &req, timeout).await
    }

    /// The latest frame; `with_instance` asks the simulator for instance ids too.
    pub async fn frame(&self, with_instance: bool) -> Result<Frame, BusError> {
        let key = self.keys.camera_frame(&self.camera);
        let selector = if with_instance { format!("{key}?instance=true") } else { key.clone() };
        let replies = self
            .session
            .get(selector)
            .consolidation(ConsolidationMode::None)
            .timeout(self.timeout)
            .await
            .map_err(|e| BusError::Zenoh(e.to_string()))?;
        let reply = replies
            .recv_async()
            .await
            .map_err(|_| BusError::NoReply { key: key.clone(), timeout_s: self.timeout.as_secs_f64() })?;
        match reply.into_result() {
            Ok(sample) => Frame::decode(&sample.payload().to_bytes()).map_err(|error| BusError::Decode { key, error }),
            Err(err) => match codec::decode_json(&err.payload().to_bytes()) {
                Ok(reply) => Err(BusError::Remote { key, reply }),
                Err(error) => Err(BusError::Decode { key, error }),
            },
        }
    }
}
