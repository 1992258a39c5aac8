//! `--evaluator operator-web`: the operator page. A small HTTP server (tiny_http, on its
//! own thread: a page polled by one person needs no async stack) serves one
//! self-contained page (no CDN, works offline) and a JSON API over one shared state:
//! the episode and step, the planner's and the tracker's points (from the episode's
//! event stream), what the person must do now (set a layout up, perform an event, label
//! a step), the session's table, and a stop button that cancels the running skill goal.
//! The evaluator's questions block on that state until the page answers. PROTOCOL.md
//! ("Operator page") specifies the API.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};

use gam_bus::world::WorldClient;
use gam_core::skill_wire::CancelRequest;
use gam_memory::{Entry, EpisodeEvent, EpisodeSubscriber};
use gam_orchestrator::episode::StepCause;
use gam_orchestrator::evaluator::{unix_now_s, Label, LabelRequest, Operator};
use gam_orchestrator::layout::Layout;
use serde::{Deserialize, Serialize};
use serde_json::json;

/// The page itself.
const PAGE_HTML: &str = include_str!("../../assets/operator.html");

/// The version of the page's JSON API (`"v"` of `/api/state`).
pub const OPERATOR_API_VERSION: u32 = 1;

/// A point drawn over the live image.
#[derive(Debug, Clone, PartialEq, Serialize)]
struct PointView {
    role: String,
    x_px: f64,
    y_px: f64,
    /// For tracked points: whether the tracker sees it.
    #[serde(skip_serializing_if = "Option::is_none")]
    visible: Option<bool>,
}

#[derive(Debug, Clone, Serialize)]
struct StepView {
    id: String,
    attempt: u32,
    operation: String,
}

#[derive(Debug, Clone, Serialize)]
struct GoalView {
    goal_id: String,
    running: bool,
    chunks: u32,
    /// The result's outcome once it ended (`succeeded`, `failed`, `cancelled`).
    outcome: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
struct Row {
    episode: String,
    step: String,
    completed: bool,
    cause: Option<String>,
    who: Option<String>,
}

#[derive(Debug, Clone)]
enum Ask {
    Layout(Layout),
    Label(LabelRequest),
}

#[derive(Debug, Clone)]
struct Pending {
    id: u64,
    ask: Ask,
}

#[derive(Debug)]
enum Answer {
    Confirmed,
    Label(Label),
}

#[derive(Debug, Default)]
struct Page {
    who: Option<String>,
    episode: Option<String>,
    step: Option<StepView>,
    planner_points: Vec<PointView>,
    tracked_points: Vec<PointView>,
    goal: Option<GoalView>,
    pending: Option<Pending>,
    answer: Option<(u64, Answer)>,
    next_id: u64,
    table: Vec<Row>,
    /// The goal the stop button cancelled last.
    stopped: Option<String>,
    /// Who labelled which step of the current episode.
    labelled_by: Vec<(String, String)>,
}

#[derive(Debug, Default)]
struct Shared {
    page: Mutex<Page>,
    answered: Condvar,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Page> {
        // A panic while holding the lock leaves plain data behind: keep serving it.
        self.page.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Puts `ask` up and waits until the page answers it.
    fn ask(&self, ask: Ask) -> Answer {
        let mut page = self.lock();
        page.next_id += 1;
        let id = page.next_id;
        page.pending = Some(Pending { id, ask });
        page.answer = None;
        loop {
            if let Some((answered, _)) = &page.answer {
                if *answered == id {
                    if let Some((_, answer)) = page.answer.take() {
                        page.pending = None;
                        return answer;
                    }
                }
            }
            page = self.answered.wait(page).unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }
}

/// The person at the operator page.
pub(crate) struct WebOperator {
    shared: Arc<Shared>,
    server: Arc<tiny_http::Server>,
}

impl Drop for WebOperator {
    fn drop(&mut self) {
        self.server.unblock();
    }
}

impl WebOperator {
    /// Serves the page on `addr` (`127.0.0.1:8088`; port 0 picks a free one), reading
    /// frames from `world` and cancelling goals of skill `skill` on the tokio runtime
    /// `runtime`.
    pub fn start(
        addr: &str,
        world: WorldClient,
        skill: &str,
        runtime: tokio::runtime::Handle,
    ) -> anyhow::Result<Arc<Self>> {
        let server = tiny_http::Server::http(addr)
            .map_err(|e| anyhow::anyhow!("--http {addr}: serving the operator page: {e}"))?;
        let bound = server.server_addr().to_ip().map_or_else(|| addr.to_owned(), |a| a.to_string());
        let server = Arc::new(server);
        let shared = Arc::new(Shared::default());
        let cancel_key = world.keys().skill_cancel(skill);
        let ctx = Ctx { shared: shared.clone(), world, cancel_key, runtime };
        let srv = server.clone();
        std::thread::Builder::new()
            .name("gam-operator-page".into())
            .spawn(move || {
                for request in srv.incoming_requests() {
                    handle(&ctx, request);
                }
            })
            .map_err(|e| anyhow::anyhow!("starting the operator page's thread: {e}"))?;
        tracing::warn!("operator page: http://{bound}/ (open it in a browser)");
        Ok(Arc::new(Self { shared, server }))
    }

    /// A subscriber that shows episode `episode`'s progress on the page.
    pub fn subscriber(&self, episode: &str) -> Box<dyn EpisodeSubscriber> {
        let mut page = self.shared.lock();
        page.episode = Some(episode.to_owned());
        page.step = None;
        page.planner_points.clear();
        page.tracked_points.clear();
        page.goal = None;
        page.labelled_by.clear();
        Box::new(PageEvents { shared: self.shared.clone(), episode: episode.to_owned() })
    }
}

impl Operator for WebOperator {
    fn ask(&self, question: &str) -> Result<String, String> {
        Err(format!("the operator page answers set-ups, events and labels, not free questions: {question}"))
    }

    fn set_up(&self, layout: &Layout) -> Result<(), String> {
        match self.shared.ask(Ask::Layout(layout.clone())) {
            Answer::Confirmed => Ok(()),
            Answer::Label(_) => Err("the page answered a layout with a label".into()),
        }
    }

    fn label(&self, request: &LabelRequest) -> Result<Label, String> {
        match self.shared.ask(Ask::Label(request.clone())) {
            Answer::Label(label) => {
                self.shared.lock().labelled_by.push((request.step.clone(), label.who.clone()));
                Ok(label)
            }
            Answer::Confirmed => Err("the page confirmed a label request without a label".into()),
        }
    }

    fn who(&self) -> String {
        self.shared.lock().who.clone().unwrap_or_else(|| "operator".into())
    }
}

/// The page's view of one episode's event stream.
#[derive(Debug)]
struct PageEvents {
    shared: Arc<Shared>,
    episode: String,
}

impl EpisodeSubscriber for PageEvents {
    fn event(&mut self, _stamp_s: f64, event: &EpisodeEvent) {
        let mut page = self.shared.lock();
        match event {
            EpisodeEvent::StepStarted { step, attempt, operation } => {
                page.step = Some(StepView { id: step.clone(), attempt: *attempt, operation: operation.clone() });
                page.planner_points.clear();
                page.tracked_points.clear();
                page.goal = None;
            }
            EpisodeEvent::Logged(Entry::PlannerAnswer { answer, .. }) => {
                page.planner_points = answer
                    .selections
                    .iter()
                    .flat_map(|s| {
                        s.points.iter().map(|p| PointView {
                            role: s.role.clone(),
                            x_px: p.x_px,
                            y_px: p.y_px,
                            visible: None,
                        })
                    })
                    .collect();
            }
            EpisodeEvent::Logged(Entry::SkillGoal { goal, .. }) => {
                page.goal = Some(GoalView { goal_id: goal.goal_id.clone(), running: true, chunks: 0, outcome: None });
            }
            EpisodeEvent::Logged(Entry::SkillFeedback { feedback, .. }) => {
                page.tracked_points = feedback
                    .prompts
                    .iter()
                    .map(|p| PointView {
                        role: p.role.clone(),
                        x_px: p.point.x_px,
                        y_px: p.point.y_px,
                        visible: Some(p.visible),
                    })
                    .collect();
                if let Some(g) = page.goal.as_mut() {
                    g.chunks = feedback.chunk_index + 1;
                }
            }
            EpisodeEvent::Logged(Entry::SkillResult { result, .. }) => {
                if let Some(g) = page.goal.as_mut() {
                    g.running = false;
                    g.outcome = serde_json::to_value(result.outcome).ok().and_then(|v| v.as_str().map(str::to_owned));
                }
            }
            EpisodeEvent::Logged(Entry::StepOutcome { step, completed, cause, .. }) => {
                let who = page.labelled_by.iter().rev().find(|(s, _)| s == step).map(|(_, w)| w.clone());
                page.table.push(Row {
                    episode: self.episode.clone(),
                    step: step.clone(),
                    completed: *completed,
                    cause: cause.clone(),
                    who,
                });
            }
            _ => {}
        }
    }
}

/// What the server thread holds.
struct Ctx {
    shared: Arc<Shared>,
    world: WorldClient,
    cancel_key: String,
    runtime: tokio::runtime::Handle,
}

fn respond(request: tiny_http::Request, status: u16, content_type: &str, body: Vec<u8>) {
    let mut response = tiny_http::Response::from_data(body).with_status_code(status);
    // Both headers are plain ASCII: `from_bytes` cannot refuse them.
    for (name, value) in [("Content-Type", content_type), ("Cache-Control", "no-store")] {
        if let Ok(h) = tiny_http::Header::from_bytes(name, value) {
            response.add_header(h);
        }
    }
    if let Err(e) = request.respond(response) {
        tracing::debug!(error = %e, "the operator page's client went away");
    }
}

fn json_reply(request: tiny_http::Request, status: u16, value: &serde_json::Value) {
    respond(request, status, "application/json", serde_json::to_vec(value).unwrap_or_default());
}

fn error_reply(request: tiny_http::Request, status: u16, message: &str, field: Option<&str>) {
    json_reply(request, status, &json!({"error": {"message": message, "field": field}}));
}

fn handle(ctx: &Ctx, mut request: tiny_http::Request) {
    let method = request.method().clone();
    let url = request.url().to_owned();
    let path = url.split('?').next().unwrap_or_default().to_owned();
    let mut body = String::new();
    if method == tiny_http::Method::Post {
        if let Err(e) = std::io::Read::read_to_string(request.as_reader(), &mut body) {
            return error_reply(request, 400, &format!("reading the body: {e}"), None);
        }
    }
    match (&method, path.as_str()) {
        (tiny_http::Method::Get, "/") => {
            respond(request, 200, "text/html; charset=utf-8", PAGE_HTML.as_bytes().to_vec())
        }
        (tiny_http::Method::Get, "/api/state") => json_reply(request, 200, &state_json(&ctx.shared.lock())),
        (tiny_http::Method::Get, "/api/frame.png") => match frame_png(ctx) {
            Ok(png) => respond(request, 200, "image/png", png),
            Err(e) => error_reply(request, 503, &e, None),
        },
        (tiny_http::Method::Get, "/api/layout.svg") => match pending_layout(&ctx.shared.lock()) {
            Some(l) => respond(request, 200, "image/svg+xml", l.top_down_svg.into_bytes()),
            None => error_reply(request, 404, "no layout is shown now", None),
        },
        (tiny_http::Method::Get, "/api/layout.png") => {
            match pending_layout(&ctx.shared.lock()).and_then(|l| l.camera_png) {
                Some(png) => respond(request, 200, "image/png", png),
                None => error_reply(request, 404, "no camera view of a layout is shown now", None),
            }
        }
        (tiny_http::Method::Post, "/api/who") => post_who(ctx, request, &body),
        (tiny_http::Method::Post, "/api/confirm") => post_confirm(ctx, request, &body),
        (tiny_http::Method::Post, "/api/label") => post_label(ctx, request, &body),
        (tiny_http::Method::Post, "/api/stop") => post_stop(ctx, request),
        _ => error_reply(request, 404, &format!("no {method} {path} here"), None),
    }
}

fn pending_layout(page: &Page) -> Option<Layout> {
    match &page.pending {
        Some(Pending { ask: Ask::Layout(l), .. }) => Some(l.clone()),
        _ => None,
    }
}

fn state_json(page: &Page) -> serde_json::Value {
    let pending = page.pending.as_ref().map(|p| match &p.ask {
        Ask::Layout(l) => json!({
            "id": p.id,
            "kind": if l.label == "set-up" { "set-up" } else { "event" },
            "episode": l.episode,
            "label": l.label,
            "instruction": l.instruction,
            "objects": l.objects,
            "camera_view": l.camera_png.is_some(),
        }),
        Ask::Label(r) => json!({
            "id": p.id,
            "kind": "label",
            "episode": r.episode,
            "step": r.step,
            "operation": r.operation,
        }),
    });
    json!({
        "v": OPERATOR_API_VERSION,
        "who": page.who,
        "episode": page.episode,
        "step": page.step,
        "goal": page.goal,
        "planner_points": page.planner_points,
        "tracked_points": page.tracked_points,
        "pending": pending,
        "table": page.table,
        "stopped": page.stopped,
        "causes": StepCause::ALL.iter().map(|c| c.as_str()).collect::<Vec<_>>(),
    })
}

fn frame_png(ctx: &Ctx) -> Result<Vec<u8>, String> {
    let frame = ctx.runtime.block_on(ctx.world.frame(false)).map_err(|e| format!("reading a frame: {e}"))?;
    let img = image::RgbImage::from_raw(frame.rgb.width_px, frame.rgb.height_px, frame.rgb.data)
        .ok_or("the frame has the wrong size")?;
    let mut png = std::io::Cursor::new(Vec::new());
    img.write_to(&mut png, image::ImageFormat::Png).map_err(|e| format!("encoding the frame: {e}"))?;
    Ok(png.into_inner())
}

/// Parses a POST body, or answers 400 naming the field.
fn parse<T: for<'de> Deserialize<'de>>(request: tiny_http::Request, body: &str) -> Option<(tiny_http::Request, T)> {
    let mut de = serde_json::Deserializer::from_str(body);
    match serde_path_to_error::deserialize(&mut de) {
        Ok(v) => Some((request, v)),
        Err(e) => {
            let field = e.path().to_string();
            error_reply(request, 400, &format!("the request body: {}", e.inner()), Some(&field));
            None
        }
    }
}

fn post_who(ctx: &Ctx, request: tiny_http::Request, body: &str) {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Who {
        who: String,
    }
    let Some((request, w)) = parse::<Who>(request, body) else { return };
    let who = w.who.trim().to_owned();
    if who.is_empty() {
        return error_reply(request, 400, "the name is empty", Some("who"));
    }
    ctx.shared.lock().who = Some(who.clone());
    json_reply(request, 200, &json!({"who": who}));
}

/// Checks that `id` is what is pending now and of the right kind.
fn check_pending(page: &Page, id: u64, want_label: bool) -> Result<(), (u16, String)> {
    if page.who.is_none() {
        return Err((400, "enter your name first (POST /api/who)".into()));
    }
    match &page.pending {
        None => Err((409, format!("nothing is pending (the answer to {id} came too late)"))),
        Some(p) if p.id != id => Err((409, format!("{id} is not pending; {} is", p.id))),
        Some(Pending { ask: Ask::Label(_), .. }) if !want_label => Err((409, format!("{id} asks for a label"))),
        Some(Pending { ask: Ask::Layout(_), .. }) if want_label => Err((409, format!("{id} asks for a confirmation"))),
        Some(_) => Ok(()),
    }
}

fn post_confirm(ctx: &Ctx, request: tiny_http::Request, body: &str) {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Confirm {
        pending: u64,
    }
    let Some((request, c)) = parse::<Confirm>(request, body) else { return };
    let mut page = ctx.shared.lock();
    if let Err((status, message)) = check_pending(&page, c.pending, false) {
        drop(page);
        return error_reply(request, status, &message, Some("pending"));
    }
    page.answer = Some((c.pending, Answer::Confirmed));
    drop(page);
    ctx.shared.answered.notify_all();
    json_reply(request, 200, &json!({"confirmed": c.pending}));
}

fn post_label(ctx: &Ctx, request: tiny_http::Request, body: &str) {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct LabelBody {
        pending: u64,
        completed: bool,
        #[serde(default)]
        cause: Option<String>,
        #[serde(default)]
        note: String,
    }
    let Some((request, l)) = parse::<LabelBody>(request, body) else { return };
    let cause = match (&l.cause, l.completed) {
        (Some(c), false) => match StepCause::ALL.iter().find(|k| k.as_str() == c) {
            Some(k) => Some(*k),
            None => {
                let known: Vec<&str> = StepCause::ALL.iter().map(|c| c.as_str()).collect();
                return error_reply(
                    request,
                    400,
                    &format!("unknown cause `{c}` (one of: {})", known.join(", ")),
                    Some("cause"),
                );
            }
        },
        (Some(_), true) => return error_reply(request, 400, "a completed step has no cause", Some("cause")),
        (None, false) => Some(StepCause::NotAchieved),
        (None, true) => None,
    };
    let mut page = ctx.shared.lock();
    if let Err((status, message)) = check_pending(&page, l.pending, true) {
        drop(page);
        return error_reply(request, status, &message, Some("pending"));
    }
    let who = page.who.clone().unwrap_or_default();
    let label = Label { completed: l.completed, cause, note: l.note.trim().to_owned(), who, at_unix_s: unix_now_s() };
    page.answer = Some((l.pending, Answer::Label(label)));
    drop(page);
    ctx.shared.answered.notify_all();
    json_reply(request, 200, &json!({"labelled": l.pending}));
}

fn post_stop(ctx: &Ctx, request: tiny_http::Request) {
    let goal = ctx.shared.lock().goal.clone().filter(|g| g.running);
    let Some(goal) = goal else {
        return json_reply(request, 200, &json!({"cancelled": null, "message": "no skill goal is running"}));
    };
    let req = CancelRequest { v: gam_core::wire::PROTOCOL_VERSION, goal_id: goal.goal_id.clone() };
    let put = ctx
        .runtime
        .block_on(async { ctx.world.session().put(ctx.cancel_key.clone(), gam_core::codec::encode_json(&req)).await });
    match put {
        Ok(()) => {
            tracing::warn!(goal_id = goal.goal_id, "stopped from the operator page");
            ctx.shared.lock().stopped = Some(goal.goal_id.clone());
            json_reply(request, 200, &json!({"cancelled": goal.goal_id}));
        }
        Err(e) => error_reply(request, 503, &format!("sending the cancel: {e}"), None),
    }
}
