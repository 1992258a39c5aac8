//! The world server: serves a [`World`] on zenoh exactly like a robot bridge would
//! (camera frames, robot state and info, lockstep `execute`) plus the simulator-only keys
//! (`sim/reset`, `sim/event`, `sim/truth`) and a liveliness token. See PROTOCOL.md.
//!
//! All requests are handled in order by one world thread that owns the world, so
//! replies are deterministic whatever the number of clients. A request that fails
//! gets an error reply and the world keeps serving.

use std::panic::AssertUnwindSafe;
use std::sync::mpsc;
use std::thread::JoinHandle;

use gam_core::codec::{self, CodecError};
use gam_core::keys::KeySpace;
use gam_core::wire::{
    optional_keys, ErrorCode, ErrorReply, EventRequest, ExecuteReply, ExecuteRequest, ResetRequest, RobotInfo, SimInfo,
    TruthReply, TruthRequest, UrdfRef, WorldReply, PROTOCOL_VERSION,
};
use zenoh::query::Query;
use zenoh::{Session, Wait};

use crate::lease::Lease;
use crate::world::{World, WorldError};

/// What went wrong starting the server.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("declaring `{key}` on zenoh: {message}")]
    Declare { key: String, message: String },
    #[error("starting the world thread: {0}")]
    Thread(String),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Frame,
    State,
    Execute,
    Info,
    Reset,
    Event,
    Truth,
    SimInfo,
}

/// A running world server; dropping it (or [`WorldServer::shutdown`]) stops serving and
/// withdraws the liveliness token.
#[derive(Debug)]
pub struct WorldServer {
    queryables: Vec<zenoh::query::Queryable<()>>,
    token: Option<zenoh::liveliness::LivelinessToken>,
    thread: Option<JoinHandle<()>>,
    keys: KeySpace,
}

/// What a world server serves beyond the robot and camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServeOptions {
    /// Serve `sim/truth` (object poses and predicates). Without it the world answers only
    /// what a real robot does (frames, state, execute, info) plus `sim/reset`,
    /// `sim/event` and `sim/info`, so perception that must not read truth can be run
    /// against it.
    pub truth: bool,
    /// Serve the `sim/*` keys at all. Without them the world is robot-like: frames,
    /// state, execute and `robot/info` only, and episodes need a person (an operator
    /// evaluator) to set the scene up.
    pub sim: bool,
    /// Serve `test/reset` and `test/event` (the payloads of `sim/reset` and `sim/event`):
    /// the stand-in for the person who sets a real table up, for tests of robot-like
    /// runs. Never listed in `robot/info.serves`.
    pub test_hooks: bool,
    /// Pace executes like a robot: a chunk's reply waits until its simulated duration,
    /// divided by this factor, has passed on the wall clock (1: real time). `None`: as
    /// fast as the world computes.
    pub real_time_factor: Option<f64>,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self { truth: true, sim: true, test_hooks: false, real_time_factor: None }
    }
}

/// The optional keys a world served with `options` lists in `robot/info.serves`.
fn served_keys(options: ServeOptions) -> Vec<String> {
    if !options.sim {
        return Vec::new();
    }
    let mut keys = vec![optional_keys::SIM_RESET, optional_keys::SIM_EVENT];
    if options.truth {
        keys.push(optional_keys::SIM_TRUTH);
    }
    keys.push(optional_keys::SIM_INFO);
    keys.into_iter().map(String::from).collect()
}

impl WorldServer {
    /// Starts serving `world` on `session` under `keys`, truth included.
    pub async fn start(session: &Session, world: World, keys: KeySpace) -> Result<Self, ServerError> {
        Self::start_with(session, world, keys, ServeOptions::default()).await
    }

    /// Starts serving `world` with `options`.
    pub async fn start_with(
        session: &Session,
        world: World,
        keys: KeySpace,
        options: ServeOptions,
    ) -> Result<Self, ServerError> {
        let camera = world.camera().name.clone();
        let (tx, rx) = mpsc::channel::<(Kind, Query)>();
        let mut routes = vec![
            (Kind::Frame, keys.camera_frame(&camera)),
            (Kind::State, keys.robot_state()),
            (Kind::Execute, keys.robot_execute()),
            (Kind::Info, keys.robot_info()),
        ];
        if options.sim {
            routes.extend([
                (Kind::Reset, keys.sim_reset()),
                (Kind::Event, keys.sim_event()),
                (Kind::SimInfo, keys.sim_info()),
            ]);
            if options.truth {
                routes.push((Kind::Truth, keys.sim_truth()));
            }
        }
        if options.test_hooks {
            routes.extend([(Kind::Reset, keys.test_reset()), (Kind::Event, keys.test_event())]);
        }
        let info = robot_info(&world, options);
        let declare_err = |key: &str, e: zenoh::Error| ServerError::Declare { key: key.into(), message: e.to_string() };
        let frame_pub = session
            .declare_publisher(keys.camera_frame(&camera))
            .await
            .map_err(|e| declare_err(&keys.camera_frame(&camera), e))?;
        let state_pub =
            session.declare_publisher(keys.robot_state()).await.map_err(|e| declare_err(&keys.robot_state(), e))?;
        let mut queryables = Vec::new();
        for (kind, key) in routes {
            let tx = tx.clone();
            let q = session
                .declare_queryable(key.clone())
                .callback(move |query| {
                    // The world thread is gone only when the server is shutting down.
                    let _ = tx.send((kind, query));
                })
                .await
                .map_err(|e| declare_err(&key, e))?;
            queryables.push(q);
        }
        drop(tx);
        let lease = Lease::start(session, &keys).await.map_err(|e| declare_err(&keys.alive_controllers(), e))?;
        let serving = Serving { info, real_time_factor: options.real_time_factor, frame_pub, state_pub, lease };
        let thread = std::thread::Builder::new()
            .name("gam-world".into())
            .spawn(move || world_thread(world, serving, rx))
            .map_err(|e| ServerError::Thread(e.to_string()))?;
        let alive = keys.alive("world");
        let token = session.liveliness().declare_token(alive.clone()).await.map_err(|e| declare_err(&alive, e))?;
        tracing::info!(namespace = keys.namespace(), camera, "world serving");
        Ok(Self { queryables, token: Some(token), thread: Some(thread), keys })
    }

    pub fn keys(&self) -> &KeySpace {
        &self.keys
    }

    /// Stops serving and waits for the world thread to finish its current request.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        self.token.take();
        self.queryables.clear();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for WorldServer {
    fn drop(&mut self) {
        self.stop();
    }
}

fn reply_error(query: &Query, reply: &ErrorReply) {
    tracing::warn!(key = %query.key_expr(), error = %reply, "request refused");
    if let Err(e) = query.reply_err(codec::encode_json(reply)).wait() {
        tracing::warn!(error = %e, "sending an error reply failed");
    }
}

fn reply_ok(query: &Query, payload: Vec<u8>) {
    if let Err(e) = query.reply(query.key_expr().clone(), payload).wait() {
        tracing::warn!(error = %e, key = %query.key_expr(), "sending a reply failed");
    }
}

fn payload(query: &Query) -> Vec<u8> {
    query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default()
}

fn decode<T: serde::de::DeserializeOwned>(query: &Query) -> Result<T, ErrorReply> {
    let bytes = payload(query);
    if bytes.is_empty() {
        return Err(ErrorReply::from_codec(&CodecError::MissingVersion));
    }
    codec::decode_json(&bytes).map_err(|e| ErrorReply::from_codec(&e))
}

/// What `robot/info` says of `world` (fixed for the server's life: the robot, the
/// camera and the control period do not change while serving).
fn robot_info(world: &World, options: ServeOptions) -> RobotInfo {
    let robot = &world.config().robot;
    let xml = robot.urdf_text();
    RobotInfo {
        v: PROTOCOL_VERSION,
        robot: robot.name().to_owned(),
        control_period_s: world.control_period_s(),
        cameras: vec![world.advertised_camera().into()],
        joints: robot.limits().to_vec(),
        gripper_min_width_m: 0.0,
        gripper_max_width_m: robot.max_gripper_width_m(),
        gripper_speed_m_s: Some(crate::world::GRIPPER_SPEED_M_S),
        urdf: Some(UrdfRef { sha256: gam_core::robot_info::sha256_hex(xml), text: Some(xml.to_owned()), url: None }),
        serves: served_keys(options),
        execute_timeout_s: None,
        simulated: options.sim,
    }
}

fn world_reply(world: &World) -> Vec<u8> {
    codec::encode_json(&WorldReply {
        v: PROTOCOL_VERSION,
        state: world.state(),
        objects: world.objects(),
        camera: world.advertised_camera(),
        control_period_s: world.control_period_s(),
    })
}

/// What the world thread serves with besides the world.
struct Serving {
    info: RobotInfo,
    real_time_factor: Option<f64>,
    frame_pub: zenoh::pubsub::Publisher<'static>,
    state_pub: zenoh::pubsub::Publisher<'static>,
    lease: Lease,
}

fn world_thread(mut world: World, serving: Serving, rx: mpsc::Receiver<(Kind, Query)>) {
    while let Ok((kind, query)) = rx.recv() {
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| handle(&mut world, &serving, kind, &query)));
        if outcome.is_err() {
            tracing::error!(?kind, "the world panicked handling a request");
            reply_error(&query, &ErrorReply::new(ErrorCode::Internal, "the world failed handling this request", None));
        }
    }
    tracing::info!("world thread stopped");
}

fn handle(world: &mut World, serving: &Serving, kind: Kind, query: &Query) {
    let Serving { info, real_time_factor, frame_pub, state_pub, lease } = serving;
    let result: Result<Vec<u8>, ErrorReply> = match kind {
        Kind::Frame => {
            let with_instance = query.parameters().get("instance").is_some_and(|v| v == "true" || v.is_empty());
            Ok(world.frame_encoded(with_instance))
        }
        Kind::State => Ok(codec::encode_json(&world.state())),
        Kind::Info => Ok(codec::encode_json(info)),
        Kind::SimInfo => Ok(codec::encode_json(&SimInfo {
            v: PROTOCOL_VERSION,
            engine: format!("gam-sim {}", env!("CARGO_PKG_VERSION")),
            true_cameras: vec![world.camera().clone()],
            camera_offset_m: world.config().camera_offset_m,
            world: Some(world.kind().name().to_owned()),
        })),
        Kind::Execute => decode::<ExecuteRequest>(query).and_then(|req| {
            lease.check(req.controller.as_deref())?;
            let started = std::time::Instant::now();
            let steps = world.execute(&req.targets).map_err(|e: WorldError| e.to_reply())?;
            if let Some(rtf) = *real_time_factor {
                let chunk = std::time::Duration::from_secs_f64(steps as f64 * world.control_period_s() / rtf);
                std::thread::sleep(chunk.saturating_sub(started.elapsed()));
            }
            let state = world.state();
            let bytes = codec::encode_json(&state);
            if let Err(e) = state_pub.put(bytes).wait() {
                tracing::warn!(error = %e, "publishing the robot state failed");
            }
            // Rendered and encoded only for a subscriber: most clients ask for frames.
            if frame_pub.matching_status().wait().map_or(true, |m| m.matching()) {
                if let Err(e) = frame_pub.put(world.frame_encoded(false)).wait() {
                    tracing::warn!(error = %e, "publishing the frame failed");
                }
            }
            Ok(codec::encode_json(&ExecuteReply {
                v: PROTOCOL_VERSION,
                state,
                executed_steps: steps,
                control_period_s: world.control_period_s(),
            }))
        }),
        Kind::Reset => decode::<ResetRequest>(query).and_then(|req| {
            if let Some(cam) = &req.scene.camera {
                if cam.name != world.camera().name {
                    return Err(ErrorReply::new(
                        ErrorCode::BadRequest,
                        format!("this world serves camera `{}`, not `{}`", world.camera().name, cam.name),
                        Some("scene.camera.name".into()),
                    ));
                }
            }
            world.reset(&req.scene, req.seed).map_err(|e| e.to_reply())?;
            Ok(world_reply(world))
        }),
        Kind::Event => decode::<EventRequest>(query).and_then(|req| {
            world.apply_event(&req.event).map_err(|e| e.to_reply())?;
            Ok(world_reply(world))
        }),
        Kind::Truth => decode::<TruthRequest>(query).and_then(|req| {
            // The physics world judges settled objects (a bounded wait, arm holding still);
            // a request for object states alone (a grounder's, mid-goal) does not wait.
            if !req.predicates.is_empty() {
                world.settle();
            }
            let values = world.evaluate(&req.predicates).map_err(|e| e.to_reply())?;
            Ok(codec::encode_json(&TruthReply {
                v: PROTOCOL_VERSION,
                sim_time_s: world.time_s(),
                state: world.state(),
                objects: world.objects(),
                held: world.held(),
                values,
            }))
        }),
    };
    match result {
        Ok(bytes) => reply_ok(query, bytes),
        Err(reply) => reply_error(query, &reply),
    }
}
