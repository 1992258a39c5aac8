//! A real HTTP server on loopback that speaks OpenAI chat completions
//! (`POST /v1/chat/completions`) the way vLLM serving Molmo2 does, for the Molmo2
//! planner's tests. It checks every request (JSON shape, model, temperature, bearer
//! token, every `image_url` a base64 PNG or JPEG data URL that decodes), keeps what it
//! saw, and answers with whatever the test's handler says: a completion text, an HTTP
//! error with an OpenAI-style error body, or either after a delay.
//!
//! Each request is answered on its own thread, so a slow answer does not hold up the next.

use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use base64::Engine;

/// An image the server found in a request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SeenImage {
    pub mime: String,
    pub width_px: u32,
    pub height_px: u32,
    /// The decoded pixels, RGB8.
    pub rgb: Vec<u8>,
}

/// A request as the server saw it.
#[derive(Debug, Clone)]
pub struct SeenRequest {
    /// 1-based, in arrival order.
    pub n: usize,
    pub path: String,
    /// The token of `Authorization: Bearer <token>`.
    pub bearer: Option<String>,
    pub body: serde_json::Value,
    /// The text parts of the user message, in order.
    pub texts: Vec<String>,
    pub images: Vec<SeenImage>,
    /// What was wrong with the request (empty when it is a well-formed chat completion).
    pub problems: Vec<String>,
}

impl SeenRequest {
    /// The prompt after the images: the last text part, or the one before it when the
    /// last is an ask-again follow-up.
    pub fn prompt(&self) -> &str {
        match self.follow_up() {
            Some(_) => self.texts.iter().rev().nth(1),
            None => self.texts.last(),
        }
        .map_or("", String::as_str)
    }

    /// The ask-again follow-up (the last text part when it quotes a previous answer).
    pub fn follow_up(&self) -> Option<&str> {
        self.texts.last().map(String::as_str).filter(|t| t.starts_with("Your previous answer was"))
    }
}

/// How to answer a request.
#[derive(Debug, Clone)]
pub enum Reply {
    /// `200` with a chat completion whose content is this text.
    Answer(String),
    /// `200` with this text and `finish_reason: length` (cut at `max_tokens`).
    Cut(String),
    /// This status with `{"error": {"message": ..}}`.
    Status(u16, String),
    /// The reply after sleeping.
    After(Duration, Box<Reply>),
}

type Handler = dyn Fn(&SeenRequest) -> Reply + Send + Sync;

/// How `GET /v1/models` is answered.
#[derive(Debug, Clone)]
pub enum Models {
    /// `200` with these model ids.
    List(Vec<String>),
    /// This status with an OpenAI-style error body.
    Status(u16, String),
}

/// The running server; stops when dropped.
pub struct ChatServer {
    url: String,
    server: Arc<tiny_http::Server>,
    seen: Arc<Mutex<Vec<SeenRequest>>>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for ChatServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ChatServer").field("url", &self.url).finish()
    }
}

fn decode_image(url: &str) -> Result<SeenImage, String> {
    let rest = url.strip_prefix("data:").ok_or("the image_url is not a data URL")?;
    let (mime, data) = rest.split_once(";base64,").ok_or("the data URL is not base64")?;
    let format = match mime {
        "image/png" => image::ImageFormat::Png,
        "image/jpeg" => image::ImageFormat::Jpeg,
        other => return Err(format!("unsupported image type `{other}`")),
    };
    let bytes = base64::engine::general_purpose::STANDARD.decode(data).map_err(|e| format!("base64: {e}"))?;
    let img =
        image::load_from_memory_with_format(&bytes, format).map_err(|e| format!("{mime} does not decode: {e}"))?;
    let rgb = img.to_rgb8();
    Ok(SeenImage { mime: mime.into(), width_px: rgb.width(), height_px: rgb.height(), rgb: rgb.into_raw() })
}

/// Reads a request the way vLLM's OpenAI front end would, noting every problem.
fn inspect(n: usize, path: &str, bearer: Option<String>, body: &str) -> SeenRequest {
    let mut seen = SeenRequest {
        n,
        path: path.into(),
        bearer,
        body: serde_json::Value::Null,
        texts: Vec::new(),
        images: Vec::new(),
        problems: Vec::new(),
    };
    if path != "/v1/chat/completions" {
        seen.problems.push(format!("path `{path}`"));
    }
    let Ok(body) = serde_json::from_str::<serde_json::Value>(body) else {
        seen.problems.push("the body is not JSON".into());
        return seen;
    };
    if !body.get("model").is_some_and(serde_json::Value::is_string) {
        seen.problems.push("no `model`".into());
    }
    if body.get("temperature").and_then(serde_json::Value::as_f64).is_none() {
        seen.problems.push("no `temperature`".into());
    }
    match body.pointer("/messages/0/content").and_then(serde_json::Value::as_array) {
        None => seen.problems.push("`messages[0].content` is not a list of parts".into()),
        Some(parts) => {
            for (i, part) in parts.iter().enumerate() {
                match part.get("type").and_then(serde_json::Value::as_str) {
                    Some("text") => match part.get("text").and_then(serde_json::Value::as_str) {
                        Some(t) => seen.texts.push(t.to_owned()),
                        None => seen.problems.push(format!("part {i}: a text part without `text`")),
                    },
                    Some("image_url") => {
                        match part.pointer("/image_url/url").and_then(serde_json::Value::as_str).map(decode_image) {
                            Some(Ok(img)) => seen.images.push(img),
                            Some(Err(e)) => seen.problems.push(format!("part {i}: {e}")),
                            None => seen.problems.push(format!("part {i}: no `image_url.url`")),
                        }
                    }
                    other => seen.problems.push(format!("part {i}: unknown type {other:?}")),
                }
            }
        }
    }
    seen.body = body;
    seen
}

fn json_response(body: &serde_json::Value, status: u16) -> tiny_http::Response<std::io::Cursor<Vec<u8>>> {
    let r = tiny_http::Response::from_string(body.to_string()).with_status_code(status);
    match tiny_http::Header::from_bytes("Content-Type", "application/json") {
        Ok(h) => r.with_header(h),
        Err(()) => r,
    }
}

fn respond(request: tiny_http::Request, reply: Reply, model: &str, n: usize) {
    match reply {
        Reply::After(d, inner) => {
            std::thread::sleep(d);
            respond(request, *inner, model, n);
        }
        Reply::Answer(text) => completion(request, text, "stop", model, n),
        Reply::Cut(text) => completion(request, text, "length", model, n),
        Reply::Status(status, message) => {
            let body = serde_json::json!({"error": {"message": message, "type": "Error", "code": status}});
            let _ = request.respond(json_response(&body, status));
        }
    }
}

fn completion(request: tiny_http::Request, text: String, finish_reason: &str, model: &str, n: usize) {
    let body = serde_json::json!({
        "id": format!("chatcmpl-{n}"),
        "object": "chat.completion",
        "created": 1_765_000_000u64,
        "model": model,
        "choices": [{
            "index": 0,
            "message": {"role": "assistant", "content": text},
            "finish_reason": finish_reason,
        }],
        "usage": {"prompt_tokens": 1000, "completion_tokens": 20, "total_tokens": 1020},
    });
    let _ = request.respond(json_response(&body, 200));
}

impl ChatServer {
    /// Listens on a free loopback port; `handler` decides every reply. A request with
    /// problems (see [`SeenRequest::problems`]) is answered 400 without asking it.
    /// `GET /v1/models` lists `allenai/Molmo2-8B`.
    pub fn start(handler: impl Fn(&SeenRequest) -> Reply + Send + Sync + 'static) -> std::io::Result<Self> {
        Self::start_with_models(Models::List(vec!["allenai/Molmo2-8B".into()]), handler)
    }

    /// [`Self::start`] with `GET /v1/models` answered by `models` (not recorded).
    pub fn start_with_models(
        models: Models,
        handler: impl Fn(&SeenRequest) -> Reply + Send + Sync + 'static,
    ) -> std::io::Result<Self> {
        Self::listen("127.0.0.1:0", models, handler)
    }

    /// [`Self::start`] on the port of `url` (a server that was stopped comes back).
    pub fn start_at(
        url: &str,
        handler: impl Fn(&SeenRequest) -> Reply + Send + Sync + 'static,
    ) -> std::io::Result<Self> {
        let addr = url.trim_start_matches("http://");
        Self::listen(addr, Models::List(vec!["allenai/Molmo2-8B".into()]), handler)
    }

    fn listen(
        addr: &str,
        models: Models,
        handler: impl Fn(&SeenRequest) -> Reply + Send + Sync + 'static,
    ) -> std::io::Result<Self> {
        let server = tiny_http::Server::http(addr).map_err(std::io::Error::other)?;
        let port = server.server_addr().to_ip().map(|a| a.port()).unwrap_or(0);
        let server = Arc::new(server);
        let seen: Arc<Mutex<Vec<SeenRequest>>> = Arc::default();
        let handler: Arc<Handler> = Arc::new(handler);
        let thread = {
            let (server, seen) = (server.clone(), seen.clone());
            std::thread::spawn(move || {
                let mut n = 0;
                for mut request in server.incoming_requests() {
                    n += 1;
                    let bearer = request
                        .headers()
                        .iter()
                        .find(|h| h.field.equiv("Authorization"))
                        .and_then(|h| h.value.as_str().strip_prefix("Bearer ").map(str::to_owned));
                    let mut body = String::new();
                    let _ = request.as_reader().read_to_string(&mut body);
                    let path = request.url().to_owned();
                    if *request.method() == tiny_http::Method::Get && path.ends_with("/models") {
                        let (status, body) = match &models {
                            Models::List(ids) => (
                                200,
                                serde_json::json!({"object": "list", "data": ids.iter().map(|id| serde_json::json!({"id": id, "object": "model"})).collect::<Vec<_>>()}),
                            ),
                            Models::Status(status, message) => {
                                (*status, serde_json::json!({"error": {"message": message, "code": status}}))
                            }
                        };
                        let _ = request.respond(json_response(&body, status));
                        continue;
                    }
                    let method_ok = *request.method() == tiny_http::Method::Post;
                    let mut saw = inspect(n, &path, bearer, &body);
                    if !method_ok {
                        saw.problems.push(format!("method {}", request.method()));
                    }
                    if let Ok(mut s) = seen.lock() {
                        s.push(saw.clone());
                    }
                    let handler = handler.clone();
                    std::thread::spawn(move || {
                        let model = saw.body.get("model").and_then(serde_json::Value::as_str).unwrap_or("").to_owned();
                        let reply = if saw.problems.is_empty() {
                            handler(&saw)
                        } else {
                            Reply::Status(400, saw.problems.join("; "))
                        };
                        respond(request, reply, &model, saw.n);
                    });
                }
            })
        };
        Ok(Self { url: format!("http://127.0.0.1:{port}"), server, seen, thread: Some(thread) })
    }

    /// The base URL (`http://127.0.0.1:PORT`), as `--planner molmo2=URL` takes it.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Every request so far, in arrival order.
    pub fn requests(&self) -> Vec<SeenRequest> {
        self.seen.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

impl Drop for ChatServer {
    fn drop(&mut self) {
        self.server.unblock();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
