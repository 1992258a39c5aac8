//! Planners over zenoh (PROTOCOL.md "Planner"), so that a planner written in any language
//! can serve:
//!
//! - [`ZenohPlanner`] (`--planner zenoh=KEY`) asks a planner served on the bus: it sends
//!   `begin_episode` to `<prefix>/begin` and every selection to `<prefix>/select`, where
//!   the prefix is `<ns>/planner/KEY` when KEY is a bare name (`zenoh=oracle`) and KEY
//!   itself when it holds a `/` (`zenoh=lab/arm2/planner/molmo`; a trailing `/select` is
//!   dropped). `zenoh=KEY?timeout_s=N` sets how long a request may wait (default 60 s).
//! - [`PlannerServer`] serves any [`Planner`] on `<ns>/planner/<name>/{begin,select}` with
//!   the liveliness token `<ns>/alive/planner/<name>` (`gam serve planner`).
//!
//! Instance ids: the begin reply ([`PlannerInfo`]) says whether the served planner needs
//! them; from then on [`ZenohPlanner::needs_instance_ids`] answers the same, so the
//! executor asks the world for them, and the client sends them whenever the frames have
//! them. The server strips them before a planner that does not need them sees the frames.

use std::time::Duration;

use async_trait::async_trait;
use gam_bus as bus;
use gam_bus::world::WorldClient;
use gam_core::codec;
use gam_core::planner_wire::{
    self, ContextFrameHeader, PlannerBeginRequest, PlannerInfo, PlannerSelectReply, PlannerSelectRequest, BEGIN, SELECT,
};
use gam_core::wire::{ErrorCode, ErrorReply, Frame, PROTOCOL_VERSION};

use crate::{ContextFrame, EpisodeInfo, Planner, PlannerEnv, PlannerError, SelectAnswer, SelectRequest};

/// How long a request waits for its reply unless `?timeout_s=N` says otherwise.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(60);

/// Whether `key` is a valid planner key prefix (chunks without wildcards or spaces).
fn valid_prefix(key: &str) -> bool {
    !key.is_empty()
        && key
            .split('/')
            .all(|c| !c.is_empty() && !c.contains(['*', '$', '?', '#']) && !c.contains(char::is_whitespace))
}

/// A planner served over zenoh (see the module docs).
#[derive(Debug)]
pub struct ZenohPlanner {
    /// The session and namespace to ask on.
    world: WorldClient,
    /// The KEY as given (for the planner's name).
    key: String,
    prefix: String,
    timeout: Duration,
    info: Option<PlannerInfo>,
    /// The served planner's transcript of the last selections.
    transcript: Vec<serde_json::Value>,
}

impl ZenohPlanner {
    /// Asks the planner at `key` (a bare name under the namespace of `env.world`, or a key
    /// prefix holding a `/`) on the session of `env.world`.
    pub fn new(env: &PlannerEnv, key: &str) -> Result<Self, PlannerError> {
        let fail = |message: String| PlannerError::Failed { planner: format!("zenoh={key}"), message };
        let prefix = if key.contains('/') {
            key.strip_suffix(&format!("/{SELECT}")).unwrap_or(key).to_owned()
        } else {
            planner_wire::planner_prefix(env.world.keys(), key)
        };
        if !valid_prefix(&prefix) {
            return Err(fail(format!(
                "`{prefix}` is not a planner key: give a planner name (`zenoh=oracle`) or a key prefix without wildcards"
            )));
        }
        Ok(Self {
            world: env.world.clone(),
            key: key.to_owned(),
            prefix,
            timeout: DEFAULT_TIMEOUT,
            info: None,
            transcript: Vec::new(),
        })
    }

    /// Parses the text after `zenoh=`: `KEY[?timeout_s=N]`.
    pub fn from_arg(env: &PlannerEnv, arg: Option<&str>) -> Result<Self, PlannerError> {
        let fail = |message: String| PlannerError::Failed { planner: "zenoh".into(), message };
        let arg = arg.filter(|a| !a.is_empty()).ok_or_else(|| {
            fail("give the planner's name or key: --planner zenoh=NAME or zenoh=<ns>/planner/NAME".into())
        })?;
        let (key, options) = match arg.split_once('?') {
            Some((k, o)) => (k, Some(o)),
            None => (arg, None),
        };
        let mut planner = Self::new(env, key)?;
        for option in options.into_iter().flat_map(|o| o.split('&')).filter(|o| !o.is_empty()) {
            match option.split_once('=') {
                Some(("timeout_s", v)) => {
                    let s: f64 = v.parse().ok().filter(|s: &f64| s.is_finite() && *s > 0.0).ok_or_else(|| {
                        fail(format!("option `timeout_s` of `zenoh={arg}`: expected seconds > 0, got `{v}`"))
                    })?;
                    planner.timeout = Duration::from_secs_f64(s);
                }
                _ => return Err(fail(format!("unknown option `{option}` of `zenoh={arg}` (known: timeout_s=N)"))),
            }
        }
        Ok(planner)
    }

    /// Sets how long a request may wait for its reply.
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// The key prefix asked (`<prefix>/begin`, `<prefix>/select`).
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// What the served planner said it is at the last `begin_episode`.
    pub fn info(&self) -> Option<&PlannerInfo> {
        self.info.as_ref()
    }

    fn err(&self, message: impl Into<String>) -> PlannerError {
        PlannerError::Failed { planner: self.name(), message: message.into() }
    }
}

#[async_trait]
impl Planner for ZenohPlanner {
    fn name(&self) -> String {
        format!("zenoh={}", self.key)
    }

    /// What the served planner said at the last `begin_episode`; false before the first.
    fn needs_instance_ids(&self) -> bool {
        self.info.as_ref().is_some_and(|i| i.needs_instance_ids)
    }

    async fn begin_episode(&mut self, episode: &EpisodeInfo) -> Result<(), PlannerError> {
        let key = format!("{}/{BEGIN}", self.prefix);
        let request = PlannerBeginRequest { v: PROTOCOL_VERSION, episode: episode.id.clone() };
        let info: PlannerInfo = bus::query_json(self.world.session(), &key, &request, self.timeout)
            .await
            .map_err(|e| self.err(e.to_string()))?;
        tracing::debug!(key, planner = info.name, needs_instance_ids = info.needs_instance_ids, "remote planner began");
        self.info = Some(info);
        Ok(())
    }

    /// The served planner's transcript, as its replies carried it.
    fn take_transcript(&mut self) -> Vec<serde_json::Value> {
        std::mem::take(&mut self.transcript)
    }

    async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
        let key = format!("{}/{SELECT}", self.prefix);
        let header = PlannerSelectRequest {
            v: PROTOCOL_VERSION,
            step: request.step.to_owned(),
            instruction: request.instruction.to_owned(),
            queries: request.queries.to_vec(),
            objects: request.objects.to_vec(),
            frame: request.frame.header.clone(),
            context: request
                .context
                .iter()
                .map(|c| ContextFrameHeader {
                    label: c.label.to_owned(),
                    stamp_s: c.stamp_s,
                    frame: c.frame.header.clone(),
                })
                .collect(),
        };
        let context: Vec<&Frame> = request.context.iter().map(|c| c.frame).collect();
        let bytes = planner_wire::encode_select_request(&header, request.frame, &context);
        let reply =
            bus::query(self.world.session(), &key, bytes, self.timeout).await.map_err(|e| self.err(e.to_string()))?;
        let mut reply: PlannerSelectReply = codec::decode_json(&reply)
            .map_err(|e| self.err(format!("`{key}` answered with an undecodable message: {e}")))?;
        self.transcript.append(&mut reply.transcript);
        for q in request.queries {
            if !reply.selections.iter().any(|s| s.role == q.role) {
                return Err(self.err(format!("`{key}` answered no selection for role `{}`", q.role)));
            }
        }
        Ok(reply.into())
    }
}

/// Serves a [`Planner`] on `<ns>/planner/<name>/{begin,select}` (see the module docs).
pub struct PlannerServer {
    /// The session and namespace to serve on.
    world: WorldClient,
    name: String,
    planner: Box<dyn Planner>,
}

impl std::fmt::Debug for PlannerServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PlannerServer").field("name", &self.name).field("planner", &self.planner.name()).finish()
    }
}

impl PlannerServer {
    /// A server of `planner` under `name` on the session and namespace of `env.world`.
    pub fn new(env: &PlannerEnv, name: &str, planner: Box<dyn Planner>) -> Result<Self, PlannerError> {
        if name.contains('/') || !valid_prefix(name) {
            return Err(PlannerError::Failed {
                planner: planner.name(),
                message: format!("`{name}` is not a planner name (one key chunk: no `/`, wildcards or spaces)"),
            });
        }
        Ok(Self { world: env.world.clone(), name: name.to_owned(), planner })
    }

    /// `<ns>/planner/<name>`.
    pub fn prefix(&self) -> String {
        planner_wire::planner_prefix(self.world.keys(), &self.name)
    }

    /// The liveliness token it declares: `<ns>/alive/planner/<name>`.
    pub fn alive_key(&self) -> String {
        self.world.keys().alive(&format!("planner/{}", self.name))
    }

    /// Declares the queryable and the liveliness token, then answers requests one at a
    /// time until the session closes. A bad request gets an error reply and the server
    /// keeps serving.
    pub async fn serve(mut self) -> Result<(), PlannerError> {
        let session = self.world.session().clone();
        let prefix = self.prefix();
        let planner_name = self.planner.name();
        let fail = |what: &str, e: String| PlannerError::Failed {
            planner: planner_name.clone(),
            message: format!("serving on `{prefix}`: {what}: {e}"),
        };
        let queryable =
            session.declare_queryable(format!("{prefix}/*")).await.map_err(|e| fail("declaring", e.to_string()))?;
        let _token =
            bus::declare_alive(&session, &self.alive_key()).await.map_err(|e| fail("liveliness", e.to_string()))?;
        tracing::info!(prefix, planner = planner_name, "planner served");
        while let Ok(query) = queryable.recv_async().await {
            let key = query.key_expr().as_str().to_owned();
            let op = key.strip_prefix(&prefix).and_then(|s| s.strip_prefix('/')).unwrap_or(&key).to_owned();
            let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let sent = match self.handle(&op, &payload).await {
                Ok(bytes) => query.reply(query.key_expr().clone(), bytes).await,
                Err(reply) => {
                    tracing::warn!(key, error = %reply, "planner request refused");
                    query.reply_err(codec::encode_json(&reply)).await
                }
            };
            if let Err(e) = sent {
                tracing::warn!(key, error = %e, "sending the planner reply");
            }
        }
        tracing::info!(prefix, "planner no longer served (the session closed)");
        Ok(())
    }

    /// Answers one request on `<prefix>/<op>` (see [`answer`]).
    pub async fn handle(&mut self, op: &str, payload: &[u8]) -> Result<Vec<u8>, ErrorReply> {
        answer(self.planner.as_mut(), op, payload).await
    }
}

/// Answers one planner request on `<prefix>/<op>` (`op` is `begin` or `select`) with
/// `planner`: the reply's payload, or the error reply (`bad-request` naming the field for
/// a malformed request, `internal` when the planner fails).
pub async fn answer(planner: &mut dyn Planner, op: &str, payload: &[u8]) -> Result<Vec<u8>, ErrorReply> {
    match op {
        BEGIN => {
            let request: PlannerBeginRequest = codec::decode_json(payload).map_err(|e| ErrorReply::from_codec(&e))?;
            let episode = EpisodeInfo { id: request.episode };
            planner
                .begin_episode(&episode)
                .await
                .map_err(|e| ErrorReply::new(ErrorCode::Internal, e.to_string(), None))?;
            Ok(codec::encode_json(&PlannerInfo {
                v: PROTOCOL_VERSION,
                name: planner.name(),
                needs_instance_ids: planner.needs_instance_ids(),
            }))
        }
        SELECT => {
            let mut decoded = planner_wire::decode_select_request(payload).map_err(|e| ErrorReply::from_codec(&e))?;
            if !planner.needs_instance_ids() {
                decoded.frame.instance = None;
                for f in &mut decoded.context {
                    f.instance = None;
                }
            }
            let h = &decoded.header;
            let request = SelectRequest {
                step: &h.step,
                instruction: &h.instruction,
                queries: &h.queries,
                frame: &decoded.frame,
                context: h
                    .context
                    .iter()
                    .zip(&decoded.context)
                    .map(|(c, frame)| ContextFrame { label: &c.label, stamp_s: c.stamp_s, frame })
                    .collect(),
                objects: &h.objects,
            };
            let selected = planner.select(&request).await;
            let transcript = planner.take_transcript();
            let answer = selected.map_err(|e| {
                if !transcript.is_empty() {
                    tracing::warn!(exchanges = ?transcript, "planner failed; its transcript does not reach the client");
                }
                ErrorReply::new(ErrorCode::Internal, e.to_string(), None)
            })?;
            Ok(codec::encode_json(&PlannerSelectReply { transcript, ..PlannerSelectReply::from(answer) }))
        }
        other => Err(ErrorReply::new(
            ErrorCode::BadRequest,
            format!("unknown planner request `{other}` (known: {BEGIN}, {SELECT})"),
            None,
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gam_core::planner_wire::{QueryForm, Selection, TargetQuery};
    use gam_core::wire::FrameHeader;
    use gam_core::{DepthImage, InstanceImage, Intrinsics, PixelPoint, Pose, Rgb8Image};

    /// Answers with what it was given: the step, the frames' seqs and whether they carry
    /// instance ids.
    struct Echo {
        needs_instance_ids: bool,
        episode: Option<String>,
    }

    #[async_trait]
    impl Planner for Echo {
        fn name(&self) -> String {
            "echo".into()
        }
        fn needs_instance_ids(&self) -> bool {
            self.needs_instance_ids
        }
        async fn begin_episode(&mut self, episode: &EpisodeInfo) -> Result<(), PlannerError> {
            self.episode = Some(episode.id.clone());
            Ok(())
        }
        async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
            if request.step == "fail" {
                return Err(PlannerError::Failed { planner: self.name(), message: "asked to fail".into() });
            }
            let ctx: Vec<String> = request
                .context
                .iter()
                .map(|c| format!("{}@{}:{}:{}", c.label, c.stamp_s, c.frame.header.seq, c.frame.instance.is_some()))
                .collect();
            Ok(SelectAnswer {
                selections: request
                    .queries
                    .iter()
                    .map(|q| Selection { role: q.role.clone(), points: vec![PixelPoint::new(1.0, 2.0)], none: false })
                    .collect(),
                raw: format!(
                    "{} {:?} {}:{} [{}]",
                    request.step,
                    self.episode,
                    request.frame.header.seq,
                    request.frame.instance.is_some(),
                    ctx.join(",")
                ),
            })
        }
    }

    fn frame(seq: u64) -> Frame {
        let (w, h) = (6, 4);
        Frame {
            header: FrameHeader {
                v: PROTOCOL_VERSION,
                camera: "front".into(),
                seq,
                stamp_s: 0.0,
                intrinsics: Intrinsics::from_hfov(w, h, 1.0),
                T_base_camera: Pose::identity(),
            },
            rgb: Rgb8Image::filled(w, h, 9),
            depth: DepthImage::filled(w, h, 1.0),
            instance: Some(InstanceImage::filled(w, h, 12)),
        }
    }

    fn select_bytes(step: &str, f: &Frame, c: &Frame) -> Vec<u8> {
        let header = PlannerSelectRequest {
            v: PROTOCOL_VERSION,
            step: step.into(),
            instruction: "restore".into(),
            queries: vec![TargetQuery {
                role: "object".into(),
                text: "the red block".into(),
                form: QueryForm::Object,
                referent: None,
                candidates: vec![],
                position_m: None,
            }],
            objects: vec![],
            frame: f.header.clone(),
            context: vec![ContextFrameHeader { label: "start".into(), stamp_s: 0.5, frame: c.header.clone() }],
        };
        planner_wire::encode_select_request(&header, f, &[c])
    }

    /// Polls a future that never waits (the echo planner's calls are synchronous inside).
    fn block_on<F: std::future::Future>(f: F) -> F::Output {
        let mut cx = std::task::Context::from_waker(std::task::Waker::noop());
        let mut f = std::pin::pin!(f);
        loop {
            if let std::task::Poll::Ready(v) = f.as_mut().poll(&mut cx) {
                return v;
            }
        }
    }

    #[test]
    fn answers_begin_and_select_with_a_context_frame() {
        let mut echo = Echo { needs_instance_ids: false, episode: None };
        let begin = codec::encode_json(&PlannerBeginRequest { v: PROTOCOL_VERSION, episode: "t_id_000".into() });
        let info: PlannerInfo = codec::decode_json(&block_on(answer(&mut echo, BEGIN, &begin)).unwrap()).unwrap();
        assert_eq!(info, PlannerInfo { v: PROTOCOL_VERSION, name: "echo".into(), needs_instance_ids: false });
        let bytes = select_bytes("a", &frame(5), &frame(2));
        let reply: PlannerSelectReply =
            codec::decode_json(&block_on(answer(&mut echo, SELECT, &bytes)).unwrap()).unwrap();
        // Instance ids are stripped for a planner that does not need them.
        assert_eq!(reply.raw, "a Some(\"t_id_000\") 5:false [start@0.5:2:false]");
        assert_eq!(reply.selections[0].points, vec![PixelPoint::new(1.0, 2.0)]);
        let mut oracle_like = Echo { needs_instance_ids: true, episode: None };
        let reply: PlannerSelectReply =
            codec::decode_json(&block_on(answer(&mut oracle_like, SELECT, &bytes)).unwrap()).unwrap();
        assert_eq!(reply.raw, "a None 5:true [start@0.5:2:true]");
    }

    #[test]
    fn malformed_requests_get_errors_naming_the_field() {
        let mut echo = Echo { needs_instance_ids: false, episode: None };
        let mut bytes = select_bytes("a", &frame(5), &frame(2));
        bytes.truncate(bytes.len() - 10);
        let err = block_on(answer(&mut echo, SELECT, &bytes)).unwrap_err();
        assert_eq!(err.error.code, ErrorCode::BadRequest);
        assert_eq!(err.error.field.as_deref(), Some("blobs.context[0].instance"), "{err}");
        let err = block_on(answer(&mut echo, BEGIN, br#"{"v":1,"episode":3}"#)).unwrap_err();
        assert_eq!(err.error.field.as_deref(), Some("episode"), "{err}");
        let err = block_on(answer(&mut echo, BEGIN, br#"{"v":9,"episode":"x"}"#)).unwrap_err();
        assert_eq!(err.error.code, ErrorCode::UnsupportedVersion);
        let err = block_on(answer(&mut echo, "nope", b"{}")).unwrap_err();
        assert!(err.error.message.contains("unknown planner request `nope`"), "{err}");
        // A failing planner is an internal error with its message; the next request is served.
        let err = block_on(answer(&mut echo, SELECT, &select_bytes("fail", &frame(5), &frame(2)))).unwrap_err();
        assert_eq!(err.error.code, ErrorCode::Internal);
        assert!(err.error.message.contains("asked to fail"), "{err}");
        assert!(block_on(answer(&mut echo, SELECT, &select_bytes("b", &frame(5), &frame(2)))).is_ok());
    }
}
