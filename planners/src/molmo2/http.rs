//! An OpenAI-compatible chat-completions client (`POST /v1/chat/completions`, what vLLM
//! serves), with the retry policy of the Molmo2 planner: timeouts, refused connections,
//! 429 and 5xx are retried with exponential backoff and equal jitter up to
//! `http.retries`; other 4xx and answers that are not chat completions are not. Every
//! attempt is reported with its latency. The API key is sent as a bearer token and
//! appears in no message, record or log (it is redacted from error bodies too).

use std::path::Path;
use std::time::{Duration, Instant};

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::breaker::{Admit, Breaker, Transition};
use super::config::{AuthConfig, HttpConfig};

/// At most this much of an error body goes into messages.
const BODY_CLIP: usize = 300;
/// A `Retry-After` longer than this is not waited for (the backoff is used instead).
const RETRY_AFTER_MAX_S: f64 = 60.0;

/// An API key: its `Debug` prints no secret.
#[derive(Clone, PartialEq, Eq)]
pub struct ApiKey(String);

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApiKey(<redacted>)")
    }
}

impl ApiKey {
    /// From `auth.api_key_file` when given (it must exist and not be empty), else from the
    /// environment variable `auth.api_key_env` when set and not empty, else none.
    pub fn from_config(auth: &AuthConfig) -> Result<Option<Self>, String> {
        if let Some(path) = &auth.api_key_file {
            return Self::from_file(path).map(Some);
        }
        Ok(std::env::var(&auth.api_key_env).ok().map(|k| k.trim().to_owned()).filter(|k| !k.is_empty()).map(Self))
    }

    fn from_file(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("`auth.api_key_file` {}: cannot read: {e}", path.display()))?;
        let key = text.trim();
        if key.is_empty() {
            return Err(format!("`auth.api_key_file` {}: the file is empty", path.display()));
        }
        Ok(Self(key.to_owned()))
    }

    fn redact(&self, text: &str) -> String {
        text.replace(&self.0, "<api key>")
    }
}

/// Why one attempt failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ChatError {
    #[error("no answer within {after_s} s (timeout)")]
    Timeout { after_s: f64 },
    #[error("cannot connect: {message}")]
    Connect { message: String },
    #[error("HTTP {status}: {body}")]
    Status { status: u16, body: String },
    #[error("the answer is not a chat completion: {message}")]
    BadAnswer { message: String },
    #[error("request failed: {message}")]
    Other { message: String },
    /// The circuit breaker is open: the call was not sent.
    #[error(
        "the server is taken as down: {failures} calls in a row failed on the transport {open_for_s:.1} s ago; \
         failing at once until it answers a probe (`http.breaker_failures`, `http.breaker_probe_s`)"
    )]
    Unavailable { failures: u32, open_for_s: f64 },
}

impl ChatError {
    /// Whether another attempt may succeed.
    pub fn retryable(&self) -> bool {
        match self {
            Self::Timeout { .. } | Self::Connect { .. } => true,
            Self::Status { status, .. } => *status == 429 || *status >= 500,
            Self::BadAnswer { .. } | Self::Other { .. } | Self::Unavailable { .. } => false,
        }
    }
}

/// One attempt, for the record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attempt {
    /// 1-based.
    pub attempt: u32,
    pub status: Option<u16>,
    pub latency_ms: f64,
    pub error: Option<String>,
    /// How long the client waited before the next attempt.
    pub retry_in_s: Option<f64>,
}

/// A chat completion's text and what came with it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Completion {
    pub text: String,
    pub finish_reason: Option<String>,
    /// The server's `usage` object (token counts), as given.
    pub usage: Option<serde_json::Value>,
    pub model: Option<String>,
}

/// The outcome of a call: the completion or the last error, and every attempt.
#[derive(Debug, Clone)]
pub struct CallOutcome {
    pub result: Result<Completion, ChatError>,
    pub attempts: Vec<Attempt>,
}

/// A chat-completions client bound to one endpoint.
#[derive(Debug, Clone)]
pub struct ChatClient {
    endpoint: String,
    client: reqwest::Client,
    key: Option<ApiKey>,
    http: HttpConfig,
    /// Shared by the client's clones.
    breaker: Breaker,
}

#[derive(Deserialize)]
struct ChatResponse {
    choices: Vec<Choice>,
    usage: Option<serde_json::Value>,
    model: Option<String>,
}

#[derive(Deserialize)]
struct Choice {
    message: Message,
    finish_reason: Option<String>,
}

#[derive(Deserialize)]
struct Message {
    content: Option<Content>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum Content {
    Text(String),
    Parts(Vec<Part>),
}

#[derive(Deserialize)]
struct Part {
    #[serde(rename = "type")]
    kind: String,
    text: Option<String>,
}

fn clip(text: &str) -> String {
    super::ellipsize(text.trim(), BODY_CLIP)
}

/// The message of an OpenAI-style error body (`{"error": {"message": ..}}`, vLLM's
/// `{"message": ..}`), or the body itself.
fn error_message(body: &str) -> String {
    let v: Option<serde_json::Value> = serde_json::from_str(body).ok();
    let m = v.as_ref().and_then(|v| {
        v.pointer("/error/message")
            .or_else(|| v.get("message"))
            .or_else(|| v.get("error").filter(|e| e.is_string()))
            .and_then(|m| m.as_str())
    });
    clip(m.unwrap_or(body))
}

fn parse_completion(body: &str) -> Result<Completion, ChatError> {
    let bad = |message: String| ChatError::BadAnswer { message };
    let r: ChatResponse = serde_json::from_str(body).map_err(|e| bad(format!("{e}: {}", clip(body))))?;
    let choice = r.choices.into_iter().next().ok_or_else(|| bad("`choices` is empty".into()))?;
    let text = match choice.message.content {
        Some(Content::Text(t)) => t,
        Some(Content::Parts(parts)) => {
            parts.into_iter().filter(|p| p.kind == "text").filter_map(|p| p.text).collect::<Vec<_>>().join("")
        }
        None => return Err(bad("`choices[0].message.content` is null".into())),
    };
    Ok(Completion { text, finish_reason: choice.finish_reason, usage: r.usage, model: r.model })
}

#[derive(Deserialize)]
struct ModelList {
    data: Vec<ModelEntry>,
}

#[derive(Deserialize)]
struct ModelEntry {
    id: String,
}

/// Reads an OpenAI `GET /v1/models` body: the model ids.
pub fn parse_models(body: &str) -> Result<Vec<String>, String> {
    serde_json::from_str::<ModelList>(body)
        .map(|l| l.data.into_iter().map(|m| m.id).collect())
        .map_err(|e| format!("not a model list ({e})"))
}

impl ChatClient {
    pub fn new(endpoint: &str, http: &HttpConfig, key: Option<ApiKey>) -> Result<Self, String> {
        let mut builder = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs_f64(http.connect_timeout_s))
            .timeout(Duration::from_secs_f64(http.request_timeout_s));
        if let Some(path) = &http.ca_file {
            let pem =
                std::fs::read(path).map_err(|e| format!("`http.ca_file` {}: cannot read: {e}", path.display()))?;
            let certs = reqwest::Certificate::from_pem_bundle(&pem)
                .map_err(|e| format!("`http.ca_file` {}: not PEM certificates: {e}", path.display()))?;
            if certs.is_empty() {
                return Err(format!("`http.ca_file` {}: holds no certificate", path.display()));
            }
            for cert in certs {
                builder = builder.add_root_certificate(cert);
            }
        }
        let client = builder.build().map_err(|e| format!("cannot build the HTTP client: {e}"))?;
        let breaker = Breaker::new(http.breaker_failures, http.breaker_probe_s);
        Ok(Self { endpoint: endpoint.to_owned(), client, key, http: http.clone(), breaker })
    }

    pub fn endpoint(&self) -> &str {
        &self.endpoint
    }

    /// Whether requests carry a bearer token.
    pub fn has_key(&self) -> bool {
        self.key.is_some()
    }

    fn redact(&self, text: String) -> String {
        match &self.key {
            Some(k) => k.redact(&text),
            None => text,
        }
    }

    async fn attempt(&self, body: &serde_json::Value) -> (Option<u16>, Option<f64>, Result<Completion, ChatError>) {
        let mut request = self.client.post(&self.endpoint).json(body);
        if let Some(ApiKey(k)) = &self.key {
            request = request.bearer_auth(k);
        }
        let response = match request.send().await {
            Ok(r) => r,
            Err(e) => return (None, None, Err(self.transport_error(&e))),
        };
        let status = response.status().as_u16();
        let retry_after_s = response
            .headers()
            .get(reqwest::header::RETRY_AFTER)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<f64>().ok())
            .filter(|s| s.is_finite() && *s >= 0.0);
        let text = match response.text().await {
            Ok(t) => t,
            Err(e) => return (Some(status), retry_after_s, Err(self.transport_error(&e))),
        };
        if !(200..300).contains(&status) {
            let body = self.redact(error_message(&text));
            return (Some(status), retry_after_s, Err(ChatError::Status { status, body }));
        }
        (Some(status), None, parse_completion(&text))
    }

    fn transport_error(&self, e: &reqwest::Error) -> ChatError {
        // reqwest's Display hides the cause chain ("error sending request"); the causes
        // say what happened ("Connection refused").
        let mut message = e.to_string();
        let mut source = std::error::Error::source(e);
        while let Some(s) = source {
            message = format!("{message}: {s}");
            source = s.source();
        }
        let message = self.redact(message);
        if e.is_timeout() {
            ChatError::Timeout { after_s: self.http.request_timeout_s }
        } else if e.is_connect() {
            ChatError::Connect { message }
        } else {
            ChatError::Other { message }
        }
    }

    /// The wait before retry `retry` (1-based): `initial * 2^(retry-1)` capped at
    /// `backoff_max_s`, half of it fixed and half random (equal jitter); a server's
    /// `Retry-After` is honoured when longer and at most a minute.
    fn backoff_s(&self, retry: u32, retry_after_s: Option<f64>) -> f64 {
        let exp = self.http.backoff_initial_s * 2f64.powi(retry.saturating_sub(1).min(30) as i32);
        let capped = exp.min(self.http.backoff_max_s);
        let jittered = capped * (0.5 + 0.5 * rand::thread_rng().gen::<f64>());
        match retry_after_s {
            Some(s) if s <= RETRY_AFTER_MAX_S => jittered.max(s),
            _ => jittered,
        }
    }

    /// `<base>/v1/models` beside the endpoint.
    fn models_url(&self) -> String {
        match self.endpoint.strip_suffix("/chat/completions") {
            Some(base) => format!("{base}/models"),
            None => format!("{}/models", self.endpoint.trim_end_matches('/')),
        }
    }

    /// The breaker's state changes since the last call (each reported once).
    pub fn take_breaker_transitions(&self) -> Vec<Transition> {
        self.breaker.take_transitions()
    }

    /// Probes `GET <base>/v1/models` every `http.breaker_probe_s` while the breaker is
    /// open; the first HTTP answer below 500 closes it. Stops with the client.
    fn spawn_probe(&self) {
        let (client, url, key, breaker) =
            (self.client.clone(), self.models_url(), self.key.clone(), self.breaker.downgrade());
        let every = self.breaker.probe_every();
        let timeout = Duration::from_secs_f64(self.http.connect_timeout_s).max(every);
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(every).await;
                let Some(breaker) = breaker.upgrade() else { return };
                if !breaker.is_open() {
                    return;
                }
                let mut request = client.get(&url).timeout(timeout);
                if let Some(ApiKey(k)) = &key {
                    request = request.bearer_auth(k);
                }
                if request.send().await.is_ok_and(|r| r.status().as_u16() < 500) {
                    breaker.close();
                    return;
                }
            }
        });
    }

    /// `GET <base>/v1/models` beside the endpoint, once: the model ids the server serves.
    pub async fn list_models(&self) -> Result<Vec<String>, ChatError> {
        let url = self.models_url();
        let mut request = self.client.get(&url);
        if let Some(ApiKey(k)) = &self.key {
            request = request.bearer_auth(k);
        }
        let response = request.send().await.map_err(|e| self.transport_error(&e))?;
        let status = response.status().as_u16();
        let text = response.text().await.map_err(|e| self.transport_error(&e))?;
        if !(200..300).contains(&status) {
            return Err(ChatError::Status { status, body: self.redact(error_message(&text)) });
        }
        parse_models(&text).map_err(|message| ChatError::BadAnswer { message })
    }

    /// Posts `body` (a chat-completions request) with the retry policy, unless the
    /// circuit breaker is open (then it fails at once, with no attempt).
    pub async fn complete(&self, body: &serde_json::Value) -> CallOutcome {
        if let Admit::FailFast { open_for_s } = self.breaker.admit() {
            let failures = self.http.breaker_failures;
            return CallOutcome { result: Err(ChatError::Unavailable { failures, open_for_s }), attempts: Vec::new() };
        }
        let outcome = self.complete_with_retries(body).await;
        let transport = outcome.result.as_ref().err().filter(|e| e.retryable()).map(ToString::to_string);
        if self.breaker.record(transport.as_deref()) {
            self.spawn_probe();
        }
        outcome
    }

    async fn complete_with_retries(&self, body: &serde_json::Value) -> CallOutcome {
        let mut attempts = Vec::new();
        let mut n = 0;
        loop {
            n += 1;
            let t = Instant::now();
            let (status, retry_after_s, result) = self.attempt(body).await;
            let latency_ms = t.elapsed().as_secs_f64() * 1e3;
            let error = result.as_ref().err().map(ToString::to_string);
            let again = result.as_ref().is_err_and(ChatError::retryable) && n <= self.http.retries;
            let retry_in_s = again.then(|| self.backoff_s(n, retry_after_s));
            if let Some(e) = &error {
                tracing::warn!(endpoint = self.endpoint, attempt = n, retry_in_s, "chat completion failed: {e}");
            }
            attempts.push(Attempt { attempt: n, status, latency_ms, error, retry_in_s });
            match retry_in_s {
                Some(wait_s) => tokio::time::sleep(Duration::from_secs_f64(wait_s)).await,
                None => return CallOutcome { result, attempts },
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn answers_and_error_bodies_are_read() {
        let body = r#"{"id":"x","choices":[{"index":0,"message":{"role":"assistant","content":"There are none."},"finish_reason":"stop"}],"usage":{"total_tokens":9}}"#;
        let c = parse_completion(body).unwrap();
        assert_eq!(c.text, "There are none.");
        assert_eq!(c.finish_reason.as_deref(), Some("stop"));
        let parts = r#"{"choices":[{"message":{"content":[{"type":"text","text":"a"},{"type":"text","text":"b"}]}}]}"#;
        assert_eq!(parse_completion(parts).unwrap().text, "ab");
        assert!(matches!(parse_completion(r#"{"choices":[]}"#), Err(ChatError::BadAnswer { .. })));
        assert!(matches!(parse_completion("<html>"), Err(ChatError::BadAnswer { .. })));
        assert_eq!(error_message(r#"{"error":{"message":"bad image","type":"BadRequestError"}}"#), "bad image");
        assert_eq!(error_message(r#"{"object":"error","message":"too long"}"#), "too long");
        assert_eq!(error_message("plain"), "plain");
    }

    #[test]
    fn what_is_retried() {
        let status = |status| ChatError::Status { status, body: String::new() };
        assert!(status(429).retryable() && status(500).retryable() && status(503).retryable());
        assert!(!status(400).retryable() && !status(401).retryable() && !status(404).retryable());
        assert!(ChatError::Timeout { after_s: 1.0 }.retryable());
        assert!(ChatError::Connect { message: String::new() }.retryable());
        assert!(!ChatError::BadAnswer { message: String::new() }.retryable());
    }

    #[test]
    fn backoff_doubles_within_its_bound_with_jitter() {
        let http = HttpConfig { backoff_initial_s: 0.5, backoff_max_s: 3.0, ..HttpConfig::default() };
        let c = ChatClient::new("http://127.0.0.1:9/v1/chat/completions", &http, None).unwrap();
        for _ in 0..50 {
            let b1 = c.backoff_s(1, None);
            assert!((0.25..=0.5).contains(&b1), "{b1}");
            let b3 = c.backoff_s(3, None);
            assert!((1.0..=2.0).contains(&b3), "{b3}");
            let b9 = c.backoff_s(9, None);
            assert!((1.5..=3.0).contains(&b9), "{b9}");
            assert!(c.backoff_s(1, Some(4.0)) >= 4.0);
            assert!(c.backoff_s(1, Some(600.0)) <= 0.5, "a long Retry-After is not waited for");
        }
    }

    #[test]
    fn a_bad_ca_file_is_named() {
        let dir = std::env::temp_dir().join(format!("gam-ca-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let missing = HttpConfig { ca_file: Some(dir.join("nope.pem")), ..HttpConfig::default() };
        let e = ChatClient::new("https://h/v1/chat/completions", &missing, None).unwrap_err();
        assert!(e.contains("http.ca_file") && e.contains("nope.pem") && e.contains("cannot read"), "{e}");
        let file = dir.join("empty.pem");
        std::fs::write(&file, "not a certificate\n").unwrap();
        let empty = HttpConfig { ca_file: Some(file), ..HttpConfig::default() };
        let e = ChatClient::new("https://h/v1/chat/completions", &empty, None).unwrap_err();
        assert!(e.contains("http.ca_file") && e.contains("empty.pem"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_key_is_never_printed() {
        let k = ApiKey("sk-secret".into());
        assert_eq!(format!("{k:?}"), "ApiKey(<redacted>)");
        assert_eq!(k.redact("bad key sk-secret"), "bad key <api key>");
        let dir = std::env::temp_dir().join(format!("gam-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("key");
        std::fs::write(&file, "  sk-file\n").unwrap();
        let auth = AuthConfig { api_key_env: "GAM_TEST_UNSET_KEY_VAR".into(), api_key_file: Some(file.clone()) };
        assert_eq!(ApiKey::from_config(&auth).unwrap(), Some(ApiKey("sk-file".into())));
        std::fs::write(&file, "\n").unwrap();
        assert!(ApiKey::from_config(&auth).unwrap_err().contains("empty"));
        let auth = AuthConfig { api_key_env: "GAM_TEST_UNSET_KEY_VAR".into(), api_key_file: Some(dir.join("nope")) };
        assert!(ApiKey::from_config(&auth).unwrap_err().contains("nope"));
        let auth = AuthConfig { api_key_env: "GAM_TEST_UNSET_KEY_VAR".into(), api_key_file: None };
        assert_eq!(ApiKey::from_config(&auth).unwrap(), None);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
