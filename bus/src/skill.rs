//! The skill protocol: a long-running action (goal -> feedback... -> result, cancel by
//! goal id) over zenoh, the [`Skill`] trait a server hosts, the [`SkillServer`] that
//! serves any implementation, and the [`SkillClient`] that sends goals and notices a
//! server that is gone (liveliness) within a second.
//!
//! A goal travels one of two ways, with the same messages: as a query on
//! `<ns>/skill/<name>/goal` answered by several replies (the form any zenoh peer can
//! call), or as a put on `<ns>/skill/<name>/goals/<client>` answered by puts on
//! `<ns>/skill/<name>/replies/<client>` (the fast form: about two thirds of a query's
//! round trip). The server serves both; the client uses the
//! put form whenever the skill subscribes to it, the query form otherwise.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::Poll;
use std::time::Instant;

use async_trait::async_trait;
use gam_core::codec::{self, CodecError};
use gam_core::keys::KeySpace;
use gam_core::skill_wire::{CancelRequest, FailureCause, SkillFeedback, SkillGoal, SkillReply, SkillResult, ROLES};
use gam_core::wire::{ErrorCode, ErrorReply, PROTOCOL_VERSION};
use tokio::sync::{mpsc, watch};
use zenoh::qos::CongestionControl;
use zenoh::query::Query;
use zenoh::{Session, Wait};

/// What a running goal sees of its server: where to send feedback, and whether it
/// was cancelled.
#[derive(Debug, Clone)]
pub struct GoalContext {
    feedback: FeedbackSink,
    cancel: watch::Receiver<bool>,
}

/// Where feedback goes: straight back to the goal's client (the server's case: no task
/// hop between the skill and the wire), or into a channel.
#[derive(Debug, Clone)]
enum FeedbackSink {
    Reply(Arc<Replier>),
    Channel(mpsc::UnboundedSender<SkillFeedback>),
}

/// A running goal's replies: `accepted` goes out once, before anything else, at the
/// first of: the skill's first feedback, its result, or its first wait. A skill that
/// answers at once thus sends `accepted` and its first feedback back to back, and the
/// client reads both on one wake-up.
#[derive(Debug)]
struct Replier {
    to: Responder,
    goal_id: String,
    /// Whether `accepted` went out; held while it is being sent, so that no other reply
    /// can overtake it.
    accepted: Mutex<bool>,
}

impl Replier {
    /// Sends `accepted` if it has not gone out yet: `express` when nothing follows it at
    /// once, else batched with the reply that follows.
    fn accept(&self, express: bool) {
        let Ok(mut sent) = self.accepted.lock() else { return };
        if !*sent {
            self.to.send(&SkillReply::Accepted { v: PROTOCOL_VERSION, goal_id: self.goal_id.clone() }, express);
            *sent = true;
        }
    }

    fn reply(&self, reply: &SkillReply) {
        self.accept(false);
        self.to.reply(reply);
    }
}

/// Polls a skill's run and sends `accepted` the first time the run waits.
struct AcceptOnWait<F> {
    run: Pin<Box<F>>,
    replier: Arc<Replier>,
}

impl<F: Future> Future for AcceptOnWait<F> {
    type Output = F::Output;

    fn poll(mut self: Pin<&mut Self>, cx: &mut std::task::Context<'_>) -> Poll<Self::Output> {
        let polled = self.run.as_mut().poll(cx);
        if polled.is_pending() {
            self.replier.accept(true);
        }
        polled
    }
}

/// Where a goal's replies go: its query (the query form), or puts on the client's reply
/// key (the put form).
#[derive(Debug, Clone)]
enum Responder {
    Query(Query),
    Put { session: Session, key: String },
}

impl Responder {
    /// Sends one reply, at once (express: not held back for batching).
    fn reply(&self, reply: &SkillReply) -> bool {
        self.send(reply, true)
    }

    /// Sends one reply; one that is not `express` may share a batch (one write) with the
    /// express reply that follows it at once.
    fn send(&self, reply: &SkillReply, express: bool) -> bool {
        let bytes = codec::encode_json(reply);
        match self {
            Responder::Query(query) => query.reply(query.key_expr().clone(), bytes).express(express).wait().is_ok(),
            Responder::Put { session, key } => session
                .put(key.as_str(), bytes)
                .express(express)
                .congestion_control(CongestionControl::Block)
                .wait()
                .is_ok(),
        }
    }

    /// Refuses goal `goal_id`: an error reply on the query, a `refused` put otherwise.
    fn refuse(&self, goal_id: &str, error: &ErrorReply) {
        tracing::warn!(error = %error, "goal refused");
        match self {
            Responder::Query(query) => {
                let _ = query.reply_err(codec::encode_json(error)).wait();
            }
            Responder::Put { .. } => {
                let refused = SkillReply::Refused {
                    v: PROTOCOL_VERSION,
                    goal_id: goal_id.to_owned(),
                    error: error.error.clone(),
                };
                self.reply(&refused);
            }
        }
    }
}

impl GoalContext {
    /// A context and the ends its owner keeps: the feedback receiver and the cancel switch.
    pub fn new() -> (Self, mpsc::UnboundedReceiver<SkillFeedback>, watch::Sender<bool>) {
        let (tx, rx) = mpsc::unbounded_channel();
        let (ctx, crx) = watch::channel(false);
        (Self { feedback: FeedbackSink::Channel(tx), cancel: crx }, rx, ctx)
    }

    /// A context whose feedback goes to the goal's client, and its cancel switch.
    fn replying_to(replier: Arc<Replier>) -> (Self, watch::Sender<bool>) {
        let (ctx, crx) = watch::channel(false);
        (Self { feedback: FeedbackSink::Reply(replier), cancel: crx }, ctx)
    }

    pub fn send_feedback(&self, feedback: SkillFeedback) {
        match &self.feedback {
            FeedbackSink::Reply(replier) => {
                replier.reply(&SkillReply::Feedback { v: PROTOCOL_VERSION, feedback });
            }
            FeedbackSink::Channel(tx) => {
                let _ = tx.send(feedback);
            }
        }
    }

    pub fn is_cancelled(&self) -> bool {
        *self.cancel.borrow()
    }
}

/// A skill a [`SkillServer`] can host.
///
/// The server first polls `validate` and `run` on the session's receive thread, up to
/// their first wait, and the runtime runs the rest: work that takes long should come
/// after an await (a world call, `tokio::task::yield_now`), not before it.
#[async_trait]
pub trait Skill: Send + Sync {
    /// Checks a goal before it is accepted; an error becomes the goal's error reply.
    async fn validate(&self, goal: &SkillGoal) -> Result<(), ErrorReply>;
    /// Runs an accepted goal to its result, sending feedback after every chunk and
    /// stopping within one chunk of a cancel.
    async fn run(&self, goal: SkillGoal, ctx: GoalContext) -> SkillResult;
}

/// The checks every goal gets, whatever the skill: an id, an operation, targets with
/// known roles, finite points or boxes.
pub fn validate_common(goal: &SkillGoal) -> Result<(), ErrorReply> {
    let bad = |msg: String, field: String| Err(ErrorReply::new(ErrorCode::BadRequest, msg, Some(field)));
    if goal.goal_id.is_empty() {
        return bad("goal_id is empty".into(), "goal_id".into());
    }
    if goal.operation.trim().is_empty() {
        return bad("operation is empty".into(), "operation".into());
    }
    if goal.targets.is_empty() {
        return bad("the goal has no targets".into(), "targets".into());
    }
    for (i, t) in goal.targets.iter().enumerate() {
        if !ROLES.contains(&t.role.as_str()) {
            return bad(
                format!("unknown role `{}` (known: {})", t.role, ROLES.join(", ")),
                format!("targets[{i}].role"),
            );
        }
        if t.points.is_empty() && t.box_2d.is_none() {
            return bad("a target needs points or a box".into(), format!("targets[{i}].points"));
        }
        for (k, p) in t.points.iter().enumerate() {
            if !p.x_px.is_finite() || !p.y_px.is_finite() {
                return bad("point is not finite".into(), format!("targets[{i}].points[{k}]"));
            }
        }
        if let Some(b) = &t.box_2d {
            if !b.is_valid() {
                return bad("box must be finite with x0 <= x1, y0 <= y1".into(), format!("targets[{i}].box"));
            }
        }
        if goal.targets[..i].iter().any(|o| o.role == t.role) {
            return bad(format!("role `{}` is given twice", t.role), format!("targets[{i}].role"));
        }
    }
    if !(goal.limits.max_duration_s.is_finite() && goal.limits.max_duration_s > 0.0) || goal.limits.max_chunks == 0 {
        return bad("limits must be positive".into(), "limits".into());
    }
    Ok(())
}

/// What went wrong on the client side.
#[derive(Debug, thiserror::Error)]
pub enum SkillError {
    #[error("the skill refused the goal: {0}")]
    Refused(ErrorReply),
    /// The server disappeared (its liveliness token went away, or it never answered).
    #[error("the skill `{skill}` is lost: {detail}")]
    Lost { skill: String, detail: String },
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("undecodable reply: {0}")]
    Decode(CodecError),
    #[error("the reply stream ended without a result")]
    NoResult,
}

struct Running {
    goal_id: String,
    cancel: watch::Sender<bool>,
    done: watch::Receiver<bool>,
}

/// Serves one [`Skill`] on `<ns>/skill/<name>/goal` (queries), `/goals/*` (puts) and
/// `/cancel`, with a liveliness token `<ns>/alive/skill/<name>`. One goal runs at a time.
pub struct SkillServer {
    _goal: zenoh::query::Queryable<()>,
    _goal_puts: zenoh::pubsub::Subscriber<()>,
    _cancel: zenoh::pubsub::Subscriber<()>,
    _token: zenoh::liveliness::LivelinessToken,
    name: String,
}

impl std::fmt::Debug for SkillServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SkillServer").field("name", &self.name).finish()
    }
}

impl SkillServer {
    pub async fn start(
        session: &Session,
        keys: &KeySpace,
        name: &str,
        skill: Arc<dyn Skill>,
    ) -> Result<Self, SkillError> {
        let zerr = |e: zenoh::Error| SkillError::Zenoh(e.to_string());
        let running: Arc<Mutex<Option<Running>>> = Arc::new(Mutex::new(None));
        let handle = tokio::runtime::Handle::current();
        let (r2, skill2, handle2) = (running.clone(), skill.clone(), handle.clone());
        let goal = session
            .declare_queryable(keys.skill_goal(name))
            .callback(move |query| {
                let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                start_here(&handle2, serve_goal(bytes, Responder::Query(query), skill2.clone(), r2.clone()));
            })
            .await
            .map_err(zerr)?;
        // The put form: the client's id is the last chunk of the key it put on.
        let (r2, keys2, name2, s2) = (running.clone(), keys.clone(), name.to_owned(), session.clone());
        let goal_puts = session
            .declare_subscriber(keys.skill_goal_puts(name))
            .callback(move |sample| {
                let client = sample.key_expr().as_str().rsplit('/').next().unwrap_or_default();
                let responder = Responder::Put { session: s2.clone(), key: keys2.skill_replies(&name2, client) };
                let bytes = sample.payload().to_bytes().into_owned();
                start_here(&handle, serve_goal(bytes, responder, skill.clone(), r2.clone()));
            })
            .await
            .map_err(zerr)?;
        let r3 = running.clone();
        let cancel = session
            .declare_subscriber(keys.skill_cancel(name))
            .callback(move |sample| match codec::decode_json::<CancelRequest>(&sample.payload().to_bytes()) {
                Ok(req) => {
                    if let Ok(guard) = r3.lock() {
                        if let Some(r) = guard.as_ref().filter(|r| r.goal_id == req.goal_id) {
                            tracing::info!(goal_id = %req.goal_id, "cancel requested");
                            let _ = r.cancel.send(true);
                        }
                    }
                }
                Err(e) => tracing::warn!(error = %e, "undecodable cancel"),
            })
            .await
            .map_err(zerr)?;
        let token = session.liveliness().declare_token(keys.alive(&format!("skill/{name}"))).await.map_err(zerr)?;
        tracing::info!(skill = name, key = %keys.skill_goal(name), "skill serving");
        Ok(Self { _goal: goal, _goal_puts: goal_puts, _cancel: cancel, _token: token, name: name.into() })
    }
}

/// Starts a goal's task on the calling thread (the session's receive callback): it runs
/// there until its first await that is not ready (decoding, validation, `accepted`, and
/// the skill's run up to its first wait), and the runtime runs the rest. A goal that
/// needs no wait (the echo of `gam bench skill-rtt`, a refusal) is answered without a
/// thread wake-up. Written here because tokio has no eager spawn: `spawn` always hands
/// the first poll to a worker.
fn start_here(handle: &tokio::runtime::Handle, task: impl Future<Output = ()> + Send + 'static) {
    // Timers and other runtime resources polled here belong to `handle`'s runtime.
    let _runtime = handle.enter();
    let mut task = Box::pin(task);
    // A resource that is not ready keeps this no-op waker only until the runtime's first
    // poll of the spawned task, which registers the task's own waker (every future must
    // tolerate being polled again with another waker).
    let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| task.as_mut().poll(&mut cx))) {
        Ok(Poll::Ready(())) => {}
        Ok(Poll::Pending) => {
            handle.spawn(task);
        }
        // `serve_goal` guards the skill's code; a panic here is a bug in this file.
        Err(_) => tracing::error!("a goal's task panicked before its first wait; the goal got no reply"),
    }
}

async fn serve_goal(bytes: Vec<u8>, to: Responder, skill: Arc<dyn Skill>, running: Arc<Mutex<Option<Running>>>) {
    let goal: SkillGoal = match codec::decode_json(&bytes) {
        Ok(g) => g,
        Err(e) => {
            // The id, if the goal was readable that far, so that the client can match the refusal.
            let id = serde_json::from_slice::<serde_json::Value>(&bytes)
                .ok()
                .and_then(|v| v.get("goal_id").and_then(|g| g.as_str()).map(str::to_owned))
                .unwrap_or_default();
            return to.refuse(&id, &ErrorReply::from_codec(&e));
        }
    };
    let id = goal.goal_id.clone();
    if let Err(e) = validate_common(&goal) {
        return to.refuse(&id, &e);
    }
    match CatchUnwind(Box::pin(skill.validate(&goal))).await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return to.refuse(&id, &e),
        Err(e) => {
            let e = ErrorReply::new(ErrorCode::Internal, format!("the skill's validation failed: {e}"), None);
            return to.refuse(&id, &e);
        }
    }
    // One goal at a time: refuse, or preempt the running one and wait for it to end.
    let previous = {
        let Ok(guard) = running.lock() else {
            return to.refuse(&id, &ErrorReply::new(ErrorCode::Internal, "server state poisoned", None));
        };
        match guard.as_ref() {
            Some(r) if !*r.done.borrow() => {
                if !goal.preempt {
                    return to.refuse(
                        &id,
                        &ErrorReply::new(
                            ErrorCode::Busy,
                            format!("goal `{}` is running; send with preempt = true to replace it", r.goal_id),
                            Some("preempt".into()),
                        ),
                    );
                }
                let _ = r.cancel.send(true);
                Some(r.done.clone())
            }
            _ => None,
        }
    };
    if let Some(mut done) = previous {
        while !*done.borrow() {
            if done.changed().await.is_err() {
                break;
            }
        }
    }
    let goal_id = goal.goal_id.clone();
    let replier = Arc::new(Replier { to, goal_id: goal_id.clone(), accepted: Mutex::new(false) });
    let (ctx, cancel_tx) = GoalContext::replying_to(replier.clone());
    let (done_tx, done_rx) = watch::channel(false);
    {
        let Ok(mut guard) = running.lock() else { return };
        if guard.as_ref().is_some_and(|r| !*r.done.borrow()) {
            // Another goal got in while this one waited.
            return replier.to.refuse(&id, &ErrorReply::new(ErrorCode::Busy, "another goal started first", None));
        }
        *guard = Some(Running { goal_id: goal.goal_id.clone(), cancel: cancel_tx, done: done_rx });
    }
    let started = Instant::now();
    // Feedback goes out from this task as the skill sends it (the context replies to the
    // client); the result follows once the run, and with it the context, has ended. The
    // run stays in this task (no hand-over to another: one thread wake-up less before
    // the first feedback), a panic in it still ends the goal with a result.
    let run = AcceptOnWait { run: Box::pin(skill.run(goal, ctx)), replier: replier.clone() };
    let result = CatchUnwind(Box::pin(run)).await;
    let result = result.unwrap_or_else(|e| {
        SkillResult::failed(
            &goal_id,
            FailureCause::Internal,
            format!("the skill task failed: {e}"),
            0,
            started.elapsed().as_secs_f64(),
        )
    });
    tracing::info!(goal_id = %goal_id, outcome = ?result.outcome, cause = ?result.cause, chunks = result.chunks, "goal ended");
    // Free the server before the result goes out: a client may send its next goal the
    // moment it reads the result.
    let _ = done_tx.send(true);
    replier.reply(&SkillReply::Result { v: PROTOCOL_VERSION, result });
    // Dropping the last handle on a query closes it (a context the skill kept holds one).
    drop(replier);
}

/// Polls a future in the calling task, turning a panic inside it into an error with the
/// panic's message (what `tokio::spawn` and its `JoinError` give, without handing the
/// future to another task). Written here because the one crate that has it (`futures`'
/// `catch_unwind`) is not otherwise a dependency.
struct CatchUnwind<F>(Pin<Box<F>>);

impl<F: Future> Future for CatchUnwind<F> {
    type Output = Result<F::Output, String>;

    fn poll(mut self: Pin<&mut Self>, cx: &mut std::task::Context<'_>) -> Poll<Self::Output> {
        let inner = self.0.as_mut();
        match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| inner.poll(cx))) {
            Ok(Poll::Ready(out)) => Poll::Ready(Ok(out)),
            Ok(Poll::Pending) => Poll::Pending,
            Err(panic) => {
                let what = panic
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_owned())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "a panic".into());
                Poll::Ready(Err(format!("panicked: {what}")))
            }
        }
    }
}

mod client;
pub use client::{GoalEvent, GoalHandle, SkillClient};

#[cfg(test)]
#[path = "skill_tests.rs"]
mod tests;
