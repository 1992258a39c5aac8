//! The Molmo2 planner's configuration (`--planner molmo2=FILE.toml`, or `molmo2=URL` with
//! every default): where the server is, which model, how images are sent, the prompt
//! template of each query form, timeouts and retries, and where the API key comes from.
//!
//! ```toml
//! url = "http://gpu-server:8000"      # `/v1/chat/completions` is appended when missing
//! model = "allenai/Molmo2-8B"
//! max_tokens = 256
//! retries_unusable = 2                # ask again when an answer has no usable point
//! map_context_points = true           # start_position points on an earlier image of the same view
//!
//! [image]
//! encoding = "png"                    # or "jpeg"
//! jpeg_quality = 90                   # 1-100, for "jpeg"
//! max_side_px = 1024                  # larger frames are scaled down, aspect kept
//!
//! [http]
//! connect_timeout_s = 5.0
//! request_timeout_s = 60.0            # per attempt, answer included
//! retries = 3                         # after the first attempt
//! backoff_initial_s = 0.5             # doubled per retry, equal jitter
//! backoff_max_s = 8.0
//! breaker_failures = 3                # calls in a row failing on the transport; then fail at once
//! breaker_probe_s = 5.0               # until GET /v1/models answers (probed this often); 0 failures: off
//! # ca_file = "/etc/gam/lab-ca.pem"  # extra root certificates for https://
//!
//! [auth]
//! api_key_env = "GAM_MOLMO2_API_KEY"  # used when set and not empty
//! api_key_file = "/etc/gam/molmo2.key" # wins over the variable when given
//!
//! [prompts]                           # one template per query form
//! object = "Point to {query}{in_current}.\nPlease say 'There are none.' if it is not in the image."
//! ```
//!
//! Template variables: `{query}` (the query text), `{current}` (the current image's
//! 1-based index in the prompt), `{in_current}` (empty with one image, otherwise
//! ` in image N`), `{instruction}` (the task's instruction), `{images}` (how many images the
//! prompt has), `{one_of}` (for `any_remaining` with candidates: ` (one of: the yellow
//! block, the orange cylinder, the purple block; no other object counts)`, else empty) and
//! `{spot}` (for `free_spot`: the spot in image terms, `the free spot in the upper left
//! part of the table in image 2`, from its position, the camera and the table the depth
//! shows; the query text and `{in_current}` when it does not project into the image). An unknown variable is an
//! error at load time naming the template.
//!
//! Why the defaults read so: a VLM reads a prompt literally. "An object on the table that
//! is not in the bin" says nothing of which objects count, so distractors get pointed at:
//! `{one_of}` names the scenario's candidates. A scenario states free spots in the robot's
//! frame ("front right of the table"), which the camera facing the robot sees in the upper
//! left of the image: `{spot}` says where it is in the image instead.

use std::path::{Path, PathBuf};

use gam_core::planner_wire::QueryForm;
use serde::{Deserialize, Serialize};

/// The model the vLLM recipe serves (`vllm serve allenai/Molmo2-8B`).
pub const DEFAULT_MODEL: &str = "allenai/Molmo2-8B";
/// The environment variable the API key is read from unless `auth.api_key_env` says otherwise.
pub const DEFAULT_API_KEY_ENV: &str = "GAM_MOLMO2_API_KEY";
/// The suffix appended to a base URL.
pub const CHAT_COMPLETIONS: &str = "/v1/chat/completions";

/// The template variables.
pub const TEMPLATE_VARIABLES: &[&str] = &["query", "current", "in_current", "instruction", "images", "one_of", "spot"];

/// What went wrong reading a configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{file}: cannot read: {source}")]
    Read { file: String, source: std::io::Error },
    /// toml's message names the line, the column and the key.
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    #[error("{file}: `{field}`: {message}")]
    Invalid { file: String, field: String, message: String },
}

/// How frames are encoded into the request's data URLs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageEncoding {
    Png,
    Jpeg,
}

impl ImageEncoding {
    pub fn mime(self) -> &'static str {
        match self {
            Self::Png => "image/png",
            Self::Jpeg => "image/jpeg",
        }
    }
}

/// `[image]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageConfig {
    pub encoding: ImageEncoding,
    pub jpeg_quality: u8,
    pub max_side_px: u32,
}

impl Default for ImageConfig {
    fn default() -> Self {
        Self { encoding: ImageEncoding::Png, jpeg_quality: 90, max_side_px: 1024 }
    }
}

/// `[http]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HttpConfig {
    pub connect_timeout_s: f64,
    /// Per attempt, from sending the request to the end of the answer.
    pub request_timeout_s: f64,
    /// Retries after the first attempt (timeouts, refused connections, 429 and 5xx).
    pub retries: u32,
    pub backoff_initial_s: f64,
    pub backoff_max_s: f64,
    /// A PEM file of extra root certificates for an `https://` server whose certificate
    /// is not signed by a public authority (a lab's own CA); the public roots stay trusted.
    pub ca_file: Option<PathBuf>,
    /// Calls in a row that fail on the transport (refused, timeout, 429, 5xx, after their
    /// retries) before the client takes the server as down and fails at once; 0: never.
    pub breaker_failures: u32,
    /// While the server is taken as down, how often `GET <base>/v1/models` is probed.
    pub breaker_probe_s: f64,
}

impl Default for HttpConfig {
    fn default() -> Self {
        Self {
            connect_timeout_s: 5.0,
            request_timeout_s: 60.0,
            retries: 3,
            backoff_initial_s: 0.5,
            backoff_max_s: 8.0,
            ca_file: None,
            breaker_failures: 3,
            breaker_probe_s: 5.0,
        }
    }
}

/// `[auth]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    pub api_key_env: String,
    pub api_key_file: Option<PathBuf>,
}

impl Default for AuthConfig {
    fn default() -> Self {
        Self { api_key_env: DEFAULT_API_KEY_ENV.into(), api_key_file: None }
    }
}

/// `[prompts]`: one template per query form.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PromptTemplates {
    pub object: String,
    pub covering_cup: String,
    pub start_position: String,
    pub any_remaining: String,
    pub free_spot: String,
}

const NONE_LINE: &str = "\nPlease say 'There are none.' if it is not in the image.";

impl Default for PromptTemplates {
    fn default() -> Self {
        Self {
            object: format!("Point to {{query}}{{in_current}}.{NONE_LINE}"),
            covering_cup: format!(
                "Point to {{query}}{{in_current}}. The earlier images show where everything was before.{NONE_LINE}"
            ),
            start_position: format!(
                "Point to the spot on the table in image {{current}} that is {{query}}; the earlier images show it there.{NONE_LINE}"
            ),
            any_remaining: format!("Point to {{query}}{{in_current}}{{one_of}}.{NONE_LINE}"),
            free_spot: format!("Point to {{spot}}.{NONE_LINE}"),
        }
    }
}

impl PromptTemplates {
    pub fn get(&self, form: QueryForm) -> &str {
        match form {
            QueryForm::Object => &self.object,
            QueryForm::CoveringCup => &self.covering_cup,
            QueryForm::StartPosition => &self.start_position,
            QueryForm::AnyRemaining => &self.any_remaining,
            QueryForm::FreeSpot => &self.free_spot,
        }
    }

    fn all(&self) -> [(&'static str, &str); 5] {
        [
            ("object", &self.object),
            ("covering_cup", &self.covering_cup),
            ("start_position", &self.start_position),
            ("any_remaining", &self.any_remaining),
            ("free_spot", &self.free_spot),
        ]
    }
}

/// The values of a template's variables.
#[derive(Debug, Clone)]
pub struct TemplateVars<'a> {
    pub query: &'a str,
    pub current: usize,
    pub images: usize,
    pub instruction: &'a str,
    /// `{one_of}`, already phrased (empty when the query has no candidates).
    pub one_of: &'a str,
    /// `{spot}`, already phrased; empty gives the query text and `{in_current}`.
    pub spot: &'a str,
}

/// Fills a template; unknown variables stay as written (they are refused at load time).
/// `{{` and `}}` write a literal brace.
pub fn render(template: &str, vars: &TemplateVars<'_>) -> String {
    let mut out = String::with_capacity(template.len() + vars.query.len());
    let mut rest = template;
    while let Some(at) = rest.find(['{', '}']) {
        out.push_str(&rest[..at]);
        let tail = &rest[at..];
        if tail.starts_with("{{") || tail.starts_with("}}") {
            out.push_str(&tail[..1]);
            rest = &tail[2..];
            continue;
        }
        match tail.strip_prefix('{').and_then(|t| t.split_once('}')) {
            Some((name, after)) if TEMPLATE_VARIABLES.contains(&name) => {
                match name {
                    "query" => out.push_str(vars.query),
                    "current" => out.push_str(&vars.current.to_string()),
                    "images" => out.push_str(&vars.images.to_string()),
                    "instruction" => out.push_str(vars.instruction),
                    "one_of" => out.push_str(vars.one_of),
                    "spot" if !vars.spot.is_empty() => out.push_str(vars.spot),
                    "spot" => {
                        out.push_str(vars.query);
                        if vars.images > 1 {
                            out.push_str(&format!(" in image {}", vars.current));
                        }
                    }
                    _ if vars.images > 1 => out.push_str(&format!(" in image {}", vars.current)),
                    _ => {}
                }
                rest = after;
            }
            _ => {
                out.push_str(&tail[..1]);
                rest = &tail[1..];
            }
        }
    }
    out.push_str(rest);
    out
}

/// The variables a template names that are not known, in order.
fn unknown_variables(template: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = template;
    while let Some(at) = rest.find('{') {
        let tail = &rest[at..];
        if let Some(after) = tail.strip_prefix("{{") {
            rest = after;
            continue;
        }
        match tail[1..].split_once('}') {
            Some((name, after)) => {
                if !TEMPLATE_VARIABLES.contains(&name) {
                    out.push(name.to_owned());
                }
                rest = after;
            }
            None => break,
        }
    }
    out
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Molmo2Config {
    /// The server: a base URL (`http://host:8000`, `http://host:8000/v1`) or the full
    /// chat-completions URL.
    pub url: String,
    pub model: String,
    pub max_tokens: u32,
    /// Sent as given; 0 makes the answers reproducible.
    pub temperature: f64,
    /// How many times a query is asked again, with a follow-up saying what was wrong, when
    /// the answer has no usable point (none on the current image, unreadable, cut at
    /// `max_tokens`, or off the table by the frame's depth).
    pub retries_unusable: u32,
    /// For `start_position` queries: when the answer points only on an earlier image
    /// taken from the current view (same camera, intrinsics and pose), use its points on
    /// the current image (the pixel of a place is the same under a fixed camera).
    pub map_context_points: bool,
    pub image: ImageConfig,
    pub http: HttpConfig,
    pub auth: AuthConfig,
    pub prompts: PromptTemplates,
}

impl Default for Molmo2Config {
    fn default() -> Self {
        Self {
            url: String::new(),
            model: DEFAULT_MODEL.into(),
            max_tokens: 256,
            temperature: 0.0,
            retries_unusable: 2,
            map_context_points: true,
            image: ImageConfig::default(),
            http: HttpConfig::default(),
            auth: AuthConfig::default(),
            prompts: PromptTemplates::default(),
        }
    }
}

impl Molmo2Config {
    /// Every default, for the server at `url`.
    pub fn for_url(url: &str) -> Self {
        Self { url: url.to_owned(), ..Self::default() }
    }

    /// Reads and checks a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let src = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { file: file.clone(), source })?;
        Self::from_toml(&src, &file)
    }

    /// Parses and checks TOML text; `file` names it in errors.
    pub fn from_toml(src: &str, file: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(src)
            .map_err(|e| ConfigError::Parse { file: file.into(), message: e.to_string().trim_end().to_owned() })?;
        config.check(file)?;
        Ok(config)
    }

    /// Checks every value; `file` names the source in errors.
    pub fn check(&self, file: &str) -> Result<(), ConfigError> {
        let bad =
            |field: &str, message: String| ConfigError::Invalid { file: file.into(), field: field.into(), message };
        if self.url.trim().is_empty() {
            return Err(bad("url", "give the server's URL (`http://host:8000`)".into()));
        }
        if !(self.url.starts_with("http://") || self.url.starts_with("https://")) {
            return Err(bad("url", format!("`{}` is not an http:// or https:// URL", self.url)));
        }
        if self.model.trim().is_empty() {
            return Err(bad("model", "must not be empty".into()));
        }
        if self.max_tokens == 0 {
            return Err(bad("max_tokens", "must be at least 1".into()));
        }
        if !(self.temperature.is_finite() && self.temperature >= 0.0) {
            return Err(bad("temperature", format!("expected a number >= 0, got {}", self.temperature)));
        }
        if !(1..=100).contains(&self.image.jpeg_quality) {
            return Err(bad("image.jpeg_quality", format!("expected 1-100, got {}", self.image.jpeg_quality)));
        }
        if self.image.max_side_px < 16 {
            return Err(bad("image.max_side_px", format!("expected at least 16, got {}", self.image.max_side_px)));
        }
        let h = &self.http;
        for (field, v) in [
            ("http.connect_timeout_s", h.connect_timeout_s),
            ("http.request_timeout_s", h.request_timeout_s),
            ("http.backoff_max_s", h.backoff_max_s),
            ("http.breaker_probe_s", h.breaker_probe_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(field, format!("expected seconds > 0, got {v}")));
            }
        }
        if !(h.backoff_initial_s.is_finite() && h.backoff_initial_s >= 0.0) {
            return Err(bad("http.backoff_initial_s", format!("expected seconds >= 0, got {}", h.backoff_initial_s)));
        }
        if self.retries_unusable > 10 {
            return Err(bad("retries_unusable", format!("at most 10, got {}", self.retries_unusable)));
        }
        if h.retries > 20 {
            return Err(bad("http.retries", format!("at most 20, got {}", h.retries)));
        }
        for (form, template) in self.prompts.all() {
            if let Some(name) = unknown_variables(template).first() {
                return Err(bad(
                    &format!("prompts.{form}"),
                    format!("unknown variable `{{{name}}}` (known: {})", TEMPLATE_VARIABLES.join(", ")),
                ));
            }
        }
        Ok(())
    }

    /// The chat-completions endpoint: `url` itself when it ends in `/chat/completions`,
    /// `url + /chat/completions` when it ends in `/v1`, otherwise `url + /v1/chat/completions`.
    pub fn endpoint(&self) -> String {
        let base = self.url.trim_end_matches('/');
        if base.ends_with("/chat/completions") {
            base.to_owned()
        } else if base.ends_with("/v1") {
            format!("{base}/chat/completions")
        } else {
            format!("{base}{CHAT_COMPLETIONS}")
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn the_default_object_prompt_is_the_model_cards() {
        let vars =
            TemplateVars { query: "the red block", current: 1, images: 1, instruction: "", one_of: "", spot: "" };
        assert_eq!(
            render(&PromptTemplates::default().object, &vars),
            "Point to the red block.\nPlease say 'There are none.' if it is not in the image."
        );
        let vars = TemplateVars { current: 2, images: 2, ..vars };
        assert_eq!(
            render(&PromptTemplates::default().object, &vars),
            "Point to the red block in image 2.\nPlease say 'There are none.' if it is not in the image."
        );
        let vars = TemplateVars { query: "q", current: 3, images: 3, instruction: "do it", one_of: " (o)", spot: "" };
        assert_eq!(render("{{x}} {instruction} {images} {current} {nope", &vars), "{x} do it 3 3 {nope");
        assert_eq!(render("{one_of}|{spot}", &vars), " (o)|q in image 3");
        assert_eq!(render("{spot}", &TemplateVars { spot: "the spot", ..vars }), "the spot");
    }

    #[test]
    fn the_example_file_holds_the_defaults() {
        let src = include_str!("../../molmo2.example.toml");
        let c = Molmo2Config::from_toml(src, "molmo2.example.toml").unwrap();
        assert_eq!(c, Molmo2Config::for_url("http://127.0.0.1:8000"));
    }

    #[test]
    fn a_full_file_loads_and_the_endpoint_is_completed() {
        let src = r#"
url = "http://gpu:8000/v1"
model = "m"
[image]
encoding = "jpeg"
jpeg_quality = 70
max_side_px = 320
[http]
retries = 1
request_timeout_s = 2.5
[auth]
api_key_env = "K"
[prompts]
object = "Find {query}."
"#;
        let c = Molmo2Config::from_toml(src, "m.toml").unwrap();
        assert_eq!(c.image.encoding, ImageEncoding::Jpeg);
        assert_eq!(c.http.retries, 1);
        assert_eq!(c.http.connect_timeout_s, 5.0, "defaults fill what is not given");
        assert_eq!(c.prompts.object, "Find {query}.");
        assert_eq!(c.prompts.free_spot, PromptTemplates::default().free_spot);
        assert_eq!(c.endpoint(), "http://gpu:8000/v1/chat/completions");
        assert_eq!(Molmo2Config::for_url("http://h:1/").endpoint(), "http://h:1/v1/chat/completions");
        assert_eq!(Molmo2Config::for_url("http://h:1/x/chat/completions").endpoint(), "http://h:1/x/chat/completions");
    }

    #[test]
    fn errors_name_the_file_line_and_key() {
        let e = Molmo2Config::from_toml("url = \"http://h\"\n[http]\nretires = 2\n", "p.toml").unwrap_err().to_string();
        assert!(e.starts_with("p.toml: ") && e.contains("line 3") && e.contains("retires"), "{e}");
        let e = Molmo2Config::from_toml("url = \"http://h\"\n[image]\nencoding = \"gif\"\n", "p.toml").unwrap_err();
        assert!(e.to_string().contains("line 3") && e.to_string().contains("gif"), "{e}");
        let e = Molmo2Config::from_toml("url = \"http://h\"\n[prompts]\nobject = \"Point to {qeury}.\"\n", "p.toml")
            .unwrap_err()
            .to_string();
        assert_eq!(e, "p.toml: `prompts.object`: unknown variable `{qeury}` (known: query, current, in_current, instruction, images, one_of, spot)");
        let e = Molmo2Config::from_toml("model = \"m\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("`url`"), "{e}");
        let e = Molmo2Config::from_toml("url = \"ftp://h\"\n", "p.toml").unwrap_err().to_string();
        assert!(e.contains("not an http"), "{e}");
        let e = Molmo2Config::from_toml("url = \"http://h\"\n[http]\nrequest_timeout_s = 0\n", "p.toml").unwrap_err();
        assert!(e.to_string().contains("http.request_timeout_s"), "{e}");
        let e = Molmo2Config::from_toml("url = \"http://h\"\n[image]\njpeg_quality = 0\n", "p.toml").unwrap_err();
        assert!(e.to_string().contains("image.jpeg_quality"), "{e}");
    }
}
