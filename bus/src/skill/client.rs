//! The client side of the skill protocol: [`SkillClient`] sends goals (the put form when
//! the skill subscribes to it, the query form otherwise) and [`GoalHandle`] streams a
//! goal's feedback and result, or `Lost` when the skill's liveliness token goes.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use gam_core::codec::{self, CodecError};
use gam_core::keys::KeySpace;
use gam_core::skill_wire::{CancelRequest, SkillFeedback, SkillGoal, SkillReply, SkillResult};
use gam_core::wire::{ErrorReply, PROTOCOL_VERSION};
use tokio::sync::{mpsc, watch};
use zenoh::qos::CongestionControl;
use zenoh::query::ConsolidationMode;
use zenoh::sample::SampleKind;
use zenoh::Session;

use super::SkillError;

/// What a goal streams back.
#[derive(Debug, Clone, PartialEq)]
pub enum GoalEvent {
    Feedback(SkillFeedback),
    Result(SkillResult),
}

/// Sends goals to one skill.
#[derive(Debug, Clone)]
pub struct SkillClient {
    session: Session,
    keys: KeySpace,
    name: String,
    /// The skill's liveliness, watched from the first goal on (one subscription for the
    /// client's life, so that a goal costs no liveliness round trip).
    liveness: Arc<tokio::sync::OnceCell<Arc<Liveness>>>,
    /// The put form's publisher and reply subscriber, declared at the first goal.
    pub(super) puts: Arc<tokio::sync::OnceCell<Arc<PutForm>>>,
    /// Send every goal as a query, even to a skill that takes puts.
    query_only: bool,
}

/// What a reply subscriber hands a goal in flight: a reply, or one it could not read.
type Incoming = Result<SkillReply, CodecError>;

/// The goals in flight of one client on the put form, by goal id.
type InFlight = Arc<Mutex<HashMap<String, mpsc::UnboundedSender<Incoming>>>>;

/// One client's side of the put form: its goal publisher (`goals/<client>`), its
/// reply subscriber (`replies/<client>`) and the goals waiting for replies.
pub(super) struct PutForm {
    publisher: zenoh::pubsub::Publisher<'static>,
    _replies: zenoh::pubsub::Subscriber<()>,
    pub(super) in_flight: InFlight,
}

impl std::fmt::Debug for PutForm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PutForm").field("goals", &self.publisher.key_expr().as_str()).finish()
    }
}

/// Tells apart the clients of one process that share a session.
static CLIENT_COUNTER: AtomicU64 = AtomicU64::new(0);

impl PutForm {
    async fn declare(session: &Session, keys: &KeySpace, skill: &str) -> Result<Self, zenoh::Error> {
        let client = format!("{}-{}", session.zid(), CLIENT_COUNTER.fetch_add(1, Ordering::Relaxed));
        let in_flight: InFlight = Arc::default();
        let routes = in_flight.clone();
        let replies = session
            .declare_subscriber(keys.skill_replies(skill, &client))
            .callback(move |sample| {
                let bytes = sample.payload().to_bytes();
                let incoming = codec::decode_json::<SkillReply>(&bytes);
                let Ok(routes) = routes.lock() else { return };
                match incoming {
                    Ok(reply) => match routes.get(reply_goal_id(&reply)) {
                        Some(tx) => {
                            let _ = tx.send(Ok(reply));
                        }
                        None => tracing::debug!(goal_id = reply_goal_id(&reply), "reply to no goal in flight"),
                    },
                    // Unreadable: every goal in flight hears of it (each its own copy of
                    // the error) rather than wait.
                    Err(_) => {
                        for tx in routes.values() {
                            let _ = tx.send(codec::decode_json::<SkillReply>(&bytes));
                        }
                    }
                }
            })
            .await?;
        let publisher = session
            .declare_publisher(keys.skill_goal_put(skill, &client))
            .express(true)
            .congestion_control(CongestionControl::Block)
            .await?;
        Ok(Self { publisher, _replies: replies, in_flight })
    }
}

fn reply_goal_id(reply: &SkillReply) -> &str {
    match reply {
        SkillReply::Refused { goal_id, .. } | SkillReply::Accepted { goal_id, .. } => goal_id,
        SkillReply::Feedback { feedback, .. } => &feedback.goal_id,
        SkillReply::Result { result, .. } => &result.goal_id,
    }
}

/// Where a goal's replies come from.
enum Replies {
    Query(zenoh::handlers::FifoChannelHandler<zenoh::query::Reply>),
    Put { rx: mpsc::UnboundedReceiver<Incoming>, deadline: tokio::time::Instant, in_flight: InFlight },
}

/// Whether the skill's liveliness token is there, kept current by a subscriber.
struct Liveness {
    _subscriber: zenoh::pubsub::Subscriber<()>,
    alive: watch::Receiver<bool>,
}

impl std::fmt::Debug for Liveness {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Liveness").field("alive", &*self.alive.borrow()).finish()
    }
}

impl Liveness {
    async fn watch(session: &Session, key: &str) -> Result<Self, zenoh::Error> {
        let (tx, rx) = watch::channel(false);
        let subscriber = session
            .liveliness()
            .declare_subscriber(key)
            .history(true)
            .callback(move |sample| {
                tx.send_replace(sample.kind() == SampleKind::Put);
            })
            .await?;
        Ok(Self { _subscriber: subscriber, alive: rx })
    }
}

/// A goal in flight: its feedback stream, its result, its cancel.
pub struct GoalHandle {
    pub goal_id: String,
    session: Session,
    cancel_key: String,
    skill: String,
    replies: Replies,
    alive: watch::Receiver<bool>,
    /// Keeps the liveliness subscription while the goal runs.
    _liveness: Arc<Liveness>,
    finished: bool,
}

impl Drop for GoalHandle {
    fn drop(&mut self) {
        if let Replies::Put { in_flight, .. } = &self.replies {
            if let Ok(mut m) = in_flight.lock() {
                m.remove(&self.goal_id);
            }
        }
    }
}

impl std::fmt::Debug for GoalHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GoalHandle").field("goal_id", &self.goal_id).field("skill", &self.skill).finish()
    }
}

impl SkillClient {
    pub fn new(session: Session, keys: KeySpace, name: &str) -> Self {
        Self {
            session,
            keys,
            name: name.into(),
            liveness: Arc::new(tokio::sync::OnceCell::new()),
            puts: Arc::new(tokio::sync::OnceCell::new()),
            query_only: false,
        }
    }

    /// The same client, sending every goal in the query form (to compare the forms, or
    /// to reach a skill through a router that does not forward puts).
    pub fn query_form_only(mut self) -> Self {
        self.query_only = true;
        self
    }

    /// Waits for the skill's liveliness token.
    pub async fn wait_alive(&self, timeout: Duration) -> Result<(), crate::BusError> {
        crate::wait_alive(&self.session, &self.keys.alive(&format!("skill/{}", self.name)), timeout).await
    }

    /// Sends a goal and waits until it is accepted or refused.
    pub async fn send(&self, goal: &SkillGoal) -> Result<GoalHandle, SkillError> {
        let zerr = |e: zenoh::Error| SkillError::Zenoh(e.to_string());
        let alive_key = self.keys.alive(&format!("skill/{}", self.name));
        let liveness =
            self.liveness.get_or_try_init(|| async { Liveness::watch(&self.session, &alive_key).await.map(Arc::new) });
        let liveness = liveness.await.map_err(zerr)?.clone();
        // The skill must be there now (the subscription's history brings its token).
        let mut alive = liveness.alive.clone();
        let present =
            tokio::time::timeout(Duration::from_secs(1), alive.wait_for(|a| *a)).await.is_ok_and(|r| r.is_ok());
        if !present {
            return Err(SkillError::Lost {
                skill: self.name.clone(),
                detail: format!("no liveliness token at `{alive_key}`"),
            });
        }
        alive.mark_unchanged();
        let timeout = Duration::from_secs_f64(goal.limits.max_duration_s.clamp(1.0, 86_400.0) + 30.0);
        // The put form when the skill subscribes to it (the subscription is known
        // locally: the skill declares it before its liveliness token), else the query.
        let puts = match self.query_only {
            true => None,
            false => Some(
                self.puts
                    .get_or_try_init(|| async {
                        PutForm::declare(&self.session, &self.keys, &self.name).await.map(Arc::new)
                    })
                    .await
                    .map_err(zerr)?,
            ),
        };
        let puts = match puts {
            Some(p) if p.publisher.matching_status().await.map_err(zerr)?.matching() => Some(p),
            _ => None,
        };
        let replies = if let Some(puts) = puts {
            let (tx, rx) = mpsc::unbounded_channel();
            if let Ok(mut m) = puts.in_flight.lock() {
                m.insert(goal.goal_id.clone(), tx);
            }
            let replies =
                Replies::Put { rx, deadline: tokio::time::Instant::now() + timeout, in_flight: puts.in_flight.clone() };
            if let Err(e) = puts.publisher.put(codec::encode_json(goal)).await {
                if let Ok(mut m) = puts.in_flight.lock() {
                    m.remove(&goal.goal_id);
                }
                return Err(zerr(e));
            }
            replies
        } else {
            Replies::Query(
                self.session
                    .get(self.keys.skill_goal(&self.name))
                    .payload(codec::encode_json(goal))
                    .consolidation(ConsolidationMode::None)
                    .express(true)
                    .timeout(timeout)
                    .await
                    .map_err(zerr)?,
            )
        };
        let mut handle = GoalHandle {
            goal_id: goal.goal_id.clone(),
            session: self.session.clone(),
            cancel_key: self.keys.skill_cancel(&self.name),
            skill: self.name.clone(),
            replies,
            alive,
            _liveness: liveness,
            finished: false,
        };
        match handle.next_reply().await? {
            Some(SkillReply::Accepted { .. }) => Ok(handle),
            Some(other) => Err(SkillError::Decode(CodecError::Schema {
                field: "type".into(),
                message: format!("expected `accepted` first, got {other:?}"),
            })),
            None => Err(SkillError::NoResult),
        }
    }

    /// Sends a goal and waits for its result, handing each feedback to `on_feedback`.
    pub async fn run(
        &self,
        goal: &SkillGoal,
        mut on_feedback: impl FnMut(&SkillFeedback),
    ) -> Result<SkillResult, SkillError> {
        let mut handle = self.send(goal).await?;
        loop {
            match handle.next().await? {
                GoalEvent::Feedback(f) => on_feedback(&f),
                GoalEvent::Result(r) => return Ok(r),
            }
        }
    }
}

impl GoalHandle {
    /// The next reply of either form; `None` when the stream ended (the query closed,
    /// or the put form's deadline passed) without one.
    async fn recv(replies: &mut Replies) -> Result<Option<SkillReply>, SkillError> {
        let reply = match replies {
            Replies::Query(handler) => {
                let Ok(reply) = handler.recv_async().await else { return Ok(None) };
                match reply.into_result() {
                    Ok(sample) => codec::decode_json::<SkillReply>(&sample.payload().to_bytes()),
                    Err(err) => {
                        return match codec::decode_json::<ErrorReply>(&err.payload().to_bytes()) {
                            Ok(e) => Err(SkillError::Refused(e)),
                            Err(e) => Err(SkillError::Decode(e)),
                        };
                    }
                }
            }
            Replies::Put { rx, deadline, .. } => match tokio::time::timeout_at(*deadline, rx.recv()).await {
                Ok(Some(incoming)) => incoming,
                Ok(None) | Err(_) => return Ok(None),
            },
        };
        match reply {
            Ok(SkillReply::Refused { v, error, .. }) => Err(SkillError::Refused(ErrorReply { v, error })),
            Ok(reply) => Ok(Some(reply)),
            Err(e) => Err(SkillError::Decode(e)),
        }
    }

    async fn next_reply(&mut self) -> Result<Option<SkillReply>, SkillError> {
        loop {
            tokio::select! {
                reply = Self::recv(&mut self.replies) => return reply,
                changed = self.alive.changed() => {
                    match changed {
                        Ok(()) if !*self.alive.borrow_and_update() => {
                            return Err(SkillError::Lost { skill: self.skill.clone(), detail: "its liveliness token went away".into() });
                        }
                        Ok(()) => continue,
                        Err(_) => return Err(SkillError::Lost { skill: self.skill.clone(), detail: "liveliness subscription closed".into() }),
                    }
                }
            }
        }
    }

    /// The next feedback or the result. After the result, calling again is an error.
    pub async fn next(&mut self) -> Result<GoalEvent, SkillError> {
        if self.finished {
            return Err(SkillError::NoResult);
        }
        match self.next_reply().await? {
            Some(SkillReply::Feedback { feedback, .. }) => Ok(GoalEvent::Feedback(feedback)),
            Some(SkillReply::Result { result, .. }) => {
                self.finished = true;
                Ok(GoalEvent::Result(result))
            }
            Some(SkillReply::Accepted { .. }) => Box::pin(self.next()).await,
            // `recv` turns a refusal into an error.
            Some(SkillReply::Refused { v, error, .. }) => Err(SkillError::Refused(ErrorReply { v, error })),
            None => Err(SkillError::Lost {
                skill: self.skill.clone(),
                detail: "the reply stream ended without a result".into(),
            }),
        }
    }

    /// Asks the server to cancel this goal; the result (cancelled) still arrives.
    pub async fn cancel(&self) -> Result<(), SkillError> {
        let req = CancelRequest { v: PROTOCOL_VERSION, goal_id: self.goal_id.clone() };
        self.session
            .put(self.cancel_key.clone(), codec::encode_json(&req))
            .await
            .map_err(|e| SkillError::Zenoh(e.to_string()))
    }

    /// Waits for the result, dropping feedback.
    pub async fn result(mut self) -> Result<SkillResult, SkillError> {
        loop {
            if let GoalEvent::Result(r) = self.next().await? {
                return Ok(r);
            }
        }
    }
}
