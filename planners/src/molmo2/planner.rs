//! The Molmo2 planner (`--planner molmo2=URL` or `molmo2=FILE.toml`): it asks a Molmo2
//! served behind an OpenAI-compatible chat-completions API (vLLM) to point at each target
//! of a step, one request per target query.
//!
//! A request holds the step's context frames (oldest first) and then the current frame as
//! `image_url` data URLs, each preceded by a line that says which image it is and when it
//! was taken, then the query form's prompt template; temperature 0 by default. The answer
//! is read by [`parse_answer`]: points on the current image are the targets (the first
//! object's, when it points at several), points on a context image are recorded and not
//! used, "There are none." is a `none` selection.
//!
//! An answer with no usable point (none on the current image, nothing readable, cut at
//! `max_tokens`, or a first point whose depth puts it below the table: off the table) is
//! asked again up to `retries_unusable` times: the same request with one more text part
//! after the prompt, a follow-up that quotes the answer and says what was wrong. After the
//! last attempt the selection fails as [`PlannerError::Unusable`] (the step's cause
//! `planner-unusable`) with the raw text kept. Every request (images as a description,
//! never their bytes) and answer, with the latency of every HTTP attempt, is an
//! [`Exchange`] that the executor writes to the episode record
//! ([`crate::Planner::take_transcript`]); each ask again is an exchange of its own, its
//! `attempt` counting from 1.

use std::io::Cursor;
use std::time::Instant;

use async_trait::async_trait;
use base64::Engine;
use gam_core::planner_wire::{QueryForm, SelectAnswer, Selection, TargetQuery};
use gam_core::{PixelPoint, Rgb8Image};
use serde::{Deserialize, Serialize};

use super::config::{render, ImageEncoding, Molmo2Config, TemplateVars};
use super::http::{ApiKey, Attempt, CallOutcome, ChatClient, ChatError, Completion};
use super::parse::{parse_answer, ImageInfo, ParsedAnswer};
use crate::{Planner, PlannerError, SelectRequest};

/// One image of a prompt.
#[derive(Debug, Clone, Copy)]
pub struct PromptImage<'a> {
    pub rgb: &'a Rgb8Image,
    /// What it is (`start`, `step:red_block:end`, `current`).
    pub label: &'a str,
    pub stamp_s: Option<f64>,
    pub current: bool,
    /// A context frame taken by the same camera from the same pose as the current one
    /// (same intrinsics and `T_base_camera`): its pixels are the current image's.
    pub same_view: bool,
}

/// An image as it was sent, for the record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SentImage {
    /// 1-based index in the prompt.
    pub index: usize,
    pub label: String,
    pub stamp_s: Option<f64>,
    pub current: bool,
    pub width_px: u32,
    pub height_px: u32,
    /// After scaling to `image.max_side_px`.
    pub sent_width_px: u32,
    pub sent_height_px: u32,
    pub mime: String,
    pub bytes: usize,
    /// The text line that introduced it in the prompt.
    pub caption: String,
}

/// How an exchange ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExchangeOutcome {
    /// Points on the current image were selected.
    Points,
    /// The model said there is no such target.
    None,
    /// The model answered, with no point on the current image and no "There are none.".
    NoUsablePoint,
    /// No answer (the last attempt's error is in `error`).
    Failed,
    /// Not sent: the circuit breaker takes the server as down (`error` says since when).
    Unavailable,
}

/// One request and its answer, without image bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Exchange {
    pub planner: String,
    pub role: String,
    pub form: QueryForm,
    pub query: String,
    pub endpoint: String,
    pub model: String,
    /// The prompt's text parts in order (captions, then the template's prompt).
    pub prompt: String,
    pub images: Vec<SentImage>,
    /// The request body with every data URL replaced by `<image N>`.
    pub request: serde_json::Value,
    pub bearer_token: bool,
    pub attempts: Vec<Attempt>,
    /// From the first byte sent to the answer (or the last failure), retries included.
    pub latency_ms: f64,
    pub answer: Option<String>,
    pub finish_reason: Option<String>,
    pub usage: Option<serde_json::Value>,
    pub parsed: Option<ParsedAnswer>,
    /// The points used as targets, in pixels of the current frame.
    pub used: Vec<PixelPoint>,
    /// Points on the current image that were not used (further objects), in pixels.
    pub unused: Vec<PixelPoint>,
    pub outcome: ExchangeOutcome,
    pub error: Option<String>,
    /// The answer pointed only on this earlier image (1-based), taken from the current
    /// view: its points were used on the current image (`map_context_points`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mapped_from_image: Option<usize>,
    /// Which ask of this query it is, from 1 (asks again after unusable answers).
    #[serde(default = "first_attempt")]
    pub attempt: u32,
    /// The follow-up text part sent after the prompt (attempts after the first).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub follow_up: Option<String>,
    /// How the circuit breaker changed during this call ("opened after ...", "closed:
    /// ..."), when it did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub breaker: Option<String>,
}

fn first_attempt() -> u32 {
    1
}

/// What a query's prompt says besides its text (the `{instruction}`, `{one_of}` and
/// `{spot}` template variables).
#[derive(Debug, Clone)]
struct QueryWords<'a> {
    instruction: &'a str,
    one_of: String,
    spot: String,
}

/// `{one_of}`: an `any_remaining` query's candidates in words, from the object
/// descriptions (`the yellow block`); empty without candidates.
fn one_of(query: &TargetQuery, objects: &[gam_core::planner_wire::ObjectDescription]) -> String {
    if query.form != QueryForm::AnyRemaining || query.candidates.is_empty() {
        return String::new();
    }
    let names: Vec<String> = query
        .candidates
        .iter()
        .map(|id| match objects.iter().find(|o| &o.id == id) {
            Some(o) => format!("the {} {}", o.color, o.kind.name()),
            None => format!("the {}", id.replace('_', " ")),
        })
        .collect();
    format!(" (one of: {}; no other object counts)", names.join(", "))
}

/// The table's extent in the image: the 2nd and 98th percentiles of the columns and rows
/// of the pixels (every 4th in each direction) whose depth back-projects within 1 cm of
/// the table plane (z = 0); `None` with fewer than 50 such pixels.
fn table_extent_px(frame: &gam_core::wire::Frame) -> Option<[f64; 4]> {
    let camera = frame.camera();
    let (w, h) = (frame.depth.width_px, frame.depth.height_px);
    let (mut cols, mut rows) = (Vec::new(), Vec::new());
    for row in (0..h).step_by(4) {
        for col in (0..w).step_by(4) {
            let d = f64::from(frame.depth.get(col, row));
            if d.is_finite() && d > 0.0 {
                let p = PixelPoint::new(f64::from(col), f64::from(row));
                if camera.backproject_base(p, d).z.abs() < 0.01 {
                    cols.push(f64::from(col));
                    rows.push(f64::from(row));
                }
            }
        }
    }
    if cols.len() < 50 {
        return None;
    }
    let pct = |v: &mut Vec<f64>, q: f64| {
        v.sort_by(f64::total_cmp);
        v[((v.len() - 1) as f64 * q).round() as usize]
    };
    Some([pct(&mut cols, 0.02), pct(&mut cols, 0.98), pct(&mut rows, 0.02), pct(&mut rows, 0.98)])
}

/// `{spot}`: a `free_spot` query's place in image terms, from its `position_m` on the
/// table (z = 0) projected by the current frame's camera, within the table as the image
/// shows it (its extent by depth, [`table_extent_px`]): a third across (left, centre,
/// right) and a half down (upper, lower), `the free spot in the upper left part of the
/// table in image 2` (`in the image` with one image). Without table pixels the thirds and
/// halves are the whole image's: `the free spot on the table in the upper left of image
/// 2`. Empty when the query has no position or it falls outside the image.
fn spot(query: &TargetQuery, frame: &gam_core::wire::Frame, current: usize, images: usize) -> String {
    let Some([x, y]) = query.position_m.filter(|_| query.form == QueryForm::FreeSpot) else {
        return String::new();
    };
    let camera = frame.camera();
    let (w, h) = (f64::from(camera.intrinsics.width_px), f64::from(camera.intrinsics.height_px));
    let Some((p, depth_m)) = camera.project_base(&gam_core::nalgebra::Point3::new(x, y, 0.0)) else {
        return String::new();
    };
    if depth_m <= 0.0 || !p.is_inside(camera.intrinsics.width_px, camera.intrinsics.height_px) {
        return String::new();
    }
    let table = table_extent_px(frame);
    let [x0, x1, y0, y1] = table.unwrap_or([-0.5, w - 0.5, -0.5, h - 0.5]);
    let fraction = |v: f64, lo: f64, hi: f64| if hi > lo { (v - lo) / (hi - lo) } else { 0.5 };
    let across = match fraction(p.x_px, x0, x1) {
        f if f < 1.0 / 3.0 => "left",
        f if f < 2.0 / 3.0 => "centre",
        _ => "right",
    };
    let down = if fraction(p.y_px, y0, y1) < 0.5 { "upper" } else { "lower" };
    let image = if images > 1 { format!("image {current}") } else { "the image".to_owned() };
    match table {
        Some(_) => format!("the free spot in the {down} {across} part of the table in {image}"),
        None => format!("the free spot on the table in the {down} {across} of {image}"),
    }
}

/// Whether two frames are from the same camera and pose: same camera name and intrinsics,
/// `T_base_camera` within 1 mm and 1e-4 in each quaternion component.
fn same_view(a: &gam_core::wire::FrameHeader, b: &gam_core::wire::FrameHeader) -> bool {
    let close = |x: &[f64], y: &[f64], tol: f64| x.iter().zip(y).all(|(p, q)| (p - q).abs() <= tol);
    a.camera == b.camera
        && a.intrinsics == b.intrinsics
        && close(&a.T_base_camera.translation_m, &b.T_base_camera.translation_m, 1e-3)
        && (close(&a.T_base_camera.rotation_wxyz, &b.T_base_camera.rotation_wxyz, 1e-4)
            || close(&a.T_base_camera.rotation_wxyz, &b.T_base_camera.rotation_wxyz.map(|v| -v), 1e-4))
}

/// Why the first used point of an answer cannot be the target, from the frame's depth:
/// its back-projection lies more than 3 cm below the table plane (z = 0 in the base
/// frame), on the floor beyond the table. Unknown depth tells nothing.
fn off_the_table(frame: &gam_core::wire::Frame, p: PixelPoint) -> Option<String> {
    let (col, row) = p.pixel(frame.depth.width_px, frame.depth.height_px)?;
    let depth_m = f64::from(frame.depth.get(col, row));
    if !depth_m.is_finite() || depth_m <= 0.0 {
        return None;
    }
    let z_m = frame.camera().backproject_base(p, depth_m).z;
    (z_m < -0.03).then(|| format!("the point ({:.0}, {:.0}) is off the table ({:.2} m below it)", p.x_px, p.y_px, -z_m))
}

/// The follow-up of an ask again: the answer quoted, what was wrong, what to answer.
fn follow_up_text(exchange: &Exchange, current: usize) -> String {
    let answer = super::ellipsize(exchange.answer.as_deref().unwrap_or_default().trim(), 200);
    let why = exchange.error.as_deref().unwrap_or("it has no usable point");
    format!(
        "Your previous answer was: `{answer}`. It cannot be used: {why}. Answer again with a point on image {current} (the current image), or say 'There are none.' if it is not there."
    )
}

/// What went wrong building the planner.
#[derive(Debug, thiserror::Error)]
pub enum Molmo2Error {
    #[error(transparent)]
    Config(#[from] super::config::ConfigError),
    #[error("{0}")]
    Setup(String),
}

/// An image encoded for a data URL.
struct Encoded {
    data_url: String,
    width_px: u32,
    height_px: u32,
    bytes: usize,
}

/// Encodes an RGB image as the configured PNG or JPEG, scaled so that its longer side is at
/// most `max_side_px`.
fn encode(rgb: &Rgb8Image, config: &Molmo2Config) -> Result<Encoded, String> {
    let img = image::RgbImage::from_raw(rgb.width_px, rgb.height_px, rgb.data.clone())
        .ok_or_else(|| format!("a {}x{} image with {} bytes", rgb.width_px, rgb.height_px, rgb.data.len()))?;
    let max_side = config.image.max_side_px;
    let longer = rgb.width_px.max(rgb.height_px);
    let img = if longer > max_side {
        let scale = f64::from(max_side) / f64::from(longer);
        let w = ((f64::from(rgb.width_px) * scale).round() as u32).max(1);
        let h = ((f64::from(rgb.height_px) * scale).round() as u32).max(1);
        image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
    } else {
        img
    };
    let mut buf = Cursor::new(Vec::new());
    let encoding = config.image.encoding;
    let result = match encoding {
        ImageEncoding::Png => img.write_to(&mut buf, image::ImageFormat::Png),
        ImageEncoding::Jpeg => img.write_with_encoder(image::codecs::jpeg::JpegEncoder::new_with_quality(
            &mut buf,
            config.image.jpeg_quality,
        )),
    };
    result.map_err(|e| format!("cannot encode the image: {e}"))?;
    let bytes = buf.into_inner();
    let data_url =
        format!("data:{};base64,{}", encoding.mime(), base64::engine::general_purpose::STANDARD.encode(&bytes));
    Ok(Encoded { data_url, width_px: img.width(), height_px: img.height(), bytes: bytes.len() })
}

/// The caption line before image `index`.
fn caption(index: usize, image: &PromptImage<'_>, current_stamp_s: Option<f64>) -> String {
    let when = match (image.stamp_s, current_stamp_s) {
        (Some(t), Some(now)) if !image.current => {
            format!(", taken at t = {t:.1} s ({:.1} s before the current image)", (now - t).max(0.0))
        }
        (Some(t), _) => format!(", taken at t = {t:.1} s"),
        (None, _) => String::new(),
    };
    if image.current {
        format!("Image {index} is the current image{when}.")
    } else {
        format!("Image {index} is an earlier image (`{}`){when}.", image.label)
    }
}

/// The Molmo2 planner (see the module docs).
#[derive(Debug)]
pub struct Molmo2Planner {
    config: Molmo2Config,
    client: ChatClient,
    transcript: Vec<Exchange>,
}

impl Molmo2Planner {
    /// A planner for `config`, which is checked; the API key is read now.
    pub fn new(config: Molmo2Config) -> Result<Self, Molmo2Error> {
        config.check("the planner configuration")?;
        let key = ApiKey::from_config(&config.auth).map_err(Molmo2Error::Setup)?;
        let client = ChatClient::new(&config.endpoint(), &config.http, key).map_err(Molmo2Error::Setup)?;
        Ok(Self { config, client, transcript: Vec::new() })
    }

    /// Parses the text after `molmo2=`: a server URL (every default) or a TOML file.
    pub fn from_arg(arg: Option<&str>) -> Result<Self, PlannerError> {
        let config = Self::config_from_arg(arg)?;
        Self::new(config).map_err(|e| PlannerError::Failed { planner: "molmo2".into(), message: e.to_string() })
    }

    /// The configuration the text after `molmo2=` names: a server URL (every default) or
    /// a TOML file.
    pub fn config_from_arg(arg: Option<&str>) -> Result<Molmo2Config, PlannerError> {
        let fail = |message: String| PlannerError::Failed { planner: "molmo2".into(), message };
        let arg = arg.map(str::trim).filter(|a| !a.is_empty()).ok_or_else(|| {
            fail("give the server or a configuration: --planner molmo2=http://host:8000 or molmo2=FILE.toml".into())
        })?;
        if arg.starts_with("http://") || arg.starts_with("https://") {
            Ok(Molmo2Config::for_url(arg))
        } else {
            Molmo2Config::load(std::path::Path::new(arg)).map_err(|e| fail(e.to_string()))
        }
    }

    /// The model ids the server lists (`GET /v1/models`).
    pub async fn list_models(&self) -> Result<Vec<String>, super::http::ChatError> {
        self.client.list_models().await
    }

    pub fn config(&self) -> &Molmo2Config {
        &self.config
    }

    /// Asks for one target on `images` (the current one among them) and reads the answer.
    pub async fn ask(&self, images: &[PromptImage<'_>], query: &TargetQuery, instruction: &str) -> Exchange {
        let words = QueryWords { instruction, one_of: String::new(), spot: String::new() };
        self.ask_encoded(images, &self.encode_all(images), query, &words, None).await
    }

    /// The first object's points on an earlier image of the current view, for a query whose
    /// target is a place that image shows as well as the current one (`start_position`),
    /// when `map_context_points` is on: (the image, the points).
    fn context_points(
        &self,
        parsed: &ParsedAnswer,
        images: &[PromptImage<'_>],
        form: QueryForm,
    ) -> Option<(usize, Vec<PixelPoint>)> {
        if !self.config.map_context_points || form != QueryForm::StartPosition {
            return None;
        }
        let on_view = |d: &&super::parse::DroppedPoint| match d.reason {
            super::parse::DropReason::ContextImage { image } => {
                images.get(image.wrapping_sub(1)).is_some_and(|i| i.same_view) && d.point.is_some()
            }
            _ => false,
        };
        let first = parsed.dropped.iter().find(on_view)?;
        let points = parsed
            .dropped
            .iter()
            .filter(on_view)
            .filter(|d| d.image == first.image && d.object_id == first.object_id)
            .filter_map(|d| d.point)
            .collect();
        Some((first.image?, points))
    }

    /// Every image encoded for its data URL; the error names the first that fails.
    fn encode_all(&self, images: &[PromptImage<'_>]) -> Result<Vec<Encoded>, String> {
        images
            .iter()
            .enumerate()
            .map(|(i, image)| encode(image.rgb, &self.config).map_err(|e| format!("image {}: {e}", i + 1)))
            .collect()
    }

    /// [`Self::ask`] with the images already encoded (once per step, for all its queries).
    async fn ask_encoded(
        &self,
        images: &[PromptImage<'_>],
        encoded: &Result<Vec<Encoded>, String>,
        query: &TargetQuery,
        words: &QueryWords<'_>,
        follow_up: Option<&str>,
    ) -> Exchange {
        let current = images.iter().position(|i| i.current).map_or(images.len(), |i| i + 1);
        let current_stamp_s = images.iter().find(|i| i.current).and_then(|i| i.stamp_s);
        let template = self.config.prompts.get(query.form);
        let prompt = render(
            template,
            &TemplateVars {
                query: &query.text,
                current,
                images: images.len(),
                instruction: words.instruction,
                one_of: &words.one_of,
                spot: &words.spot,
            },
        );
        let mut exchange = Exchange {
            planner: self.name(),
            role: query.role.clone(),
            form: query.form,
            query: query.text.clone(),
            endpoint: self.client.endpoint().to_owned(),
            model: self.config.model.clone(),
            prompt: String::new(),
            images: Vec::new(),
            request: serde_json::Value::Null,
            bearer_token: self.client.has_key(),
            attempts: Vec::new(),
            latency_ms: 0.0,
            answer: None,
            finish_reason: None,
            usage: None,
            parsed: None,
            used: Vec::new(),
            unused: Vec::new(),
            outcome: ExchangeOutcome::Failed,
            error: None,
            attempt: 1,
            follow_up: follow_up.map(str::to_owned),
            breaker: None,
            mapped_from_image: None,
        };
        let encoded = match encoded {
            Ok(e) => e,
            Err(e) => {
                exchange.error = Some(e.clone());
                return exchange;
            }
        };
        let mut parts = Vec::new();
        let mut redacted = Vec::new();
        let mut texts = Vec::new();
        for (i, (image, encoded)) in images.iter().zip(encoded).enumerate() {
            let index = i + 1;
            let text = caption(index, image, current_stamp_s);
            parts.push(serde_json::json!({"type": "text", "text": text}));
            redacted.push(serde_json::json!({"type": "text", "text": text}));
            parts.push(serde_json::json!({"type": "image_url", "image_url": {"url": &encoded.data_url}}));
            redacted.push(serde_json::json!({"type": "image_url", "image_url": {"url": format!("<image {index}>")}}));
            exchange.images.push(SentImage {
                index,
                label: image.label.to_owned(),
                stamp_s: image.stamp_s,
                current: image.current,
                width_px: image.rgb.width_px,
                height_px: image.rgb.height_px,
                sent_width_px: encoded.width_px,
                sent_height_px: encoded.height_px,
                mime: self.config.image.encoding.mime().to_owned(),
                bytes: encoded.bytes,
                caption: text.clone(),
            });
            texts.push(text);
        }
        parts.push(serde_json::json!({"type": "text", "text": prompt}));
        redacted.push(serde_json::json!({"type": "text", "text": prompt}));
        texts.push(prompt);
        if let Some(text) = follow_up {
            parts.push(serde_json::json!({"type": "text", "text": text}));
            redacted.push(serde_json::json!({"type": "text", "text": text}));
            texts.push(text.to_owned());
        }
        exchange.prompt = texts.join("\n");
        let body = |content: Vec<serde_json::Value>| {
            serde_json::json!({
                "model": self.config.model,
                "messages": [{"role": "user", "content": content}],
                "temperature": self.config.temperature,
                "max_tokens": self.config.max_tokens,
            })
        };
        exchange.request = body(redacted);
        let t = Instant::now();
        let CallOutcome { result, attempts } = self.client.complete(&body(parts)).await;
        exchange.latency_ms = t.elapsed().as_secs_f64() * 1e3;
        exchange.attempts = attempts;
        let transitions = self.client.take_breaker_transitions();
        if !transitions.is_empty() {
            exchange.breaker = Some(transitions.iter().map(|t| t.describe()).collect::<Vec<_>>().join("; "));
        }
        match result {
            Ok(Completion { text, finish_reason, usage, .. }) => {
                // Points in the original frame's pixels: the 0-1000 scale is the same on
                // the scaled image.
                let infos: Vec<ImageInfo> = images
                    .iter()
                    .map(|i| {
                        let info = if i.current {
                            ImageInfo::current(i.rgb.width_px, i.rgb.height_px)
                        } else {
                            ImageInfo::context(i.rgb.width_px, i.rgb.height_px)
                        };
                        match i.stamp_s {
                            Some(s) => info.with_stamp_s(s),
                            None => info,
                        }
                    })
                    .collect();
                let parsed = parse_answer(&text, &infos);
                if let Some(first) = parsed.points.first() {
                    let (used, unused): (Vec<_>, Vec<_>) =
                        parsed.points.iter().partition(|p| p.object_id == first.object_id && p.image == first.image);
                    exchange.used = used.iter().map(|p| p.point).collect();
                    exchange.unused = unused.iter().map(|p| p.point).collect();
                    exchange.outcome = ExchangeOutcome::Points;
                } else if parsed.none {
                    exchange.outcome = ExchangeOutcome::None;
                } else if let Some((image, points)) = self.context_points(&parsed, images, query.form) {
                    exchange.used = points;
                    exchange.mapped_from_image = Some(image);
                    exchange.outcome = ExchangeOutcome::Points;
                } else {
                    exchange.outcome = ExchangeOutcome::NoUsablePoint;
                    let why = if finish_reason.as_deref() == Some("length") {
                        format!(
                            "the answer was cut at max_tokens = {}: raise `max_tokens` in the planner's configuration",
                            self.config.max_tokens
                        )
                    } else if parsed.dropped.is_empty() {
                        "no point".to_owned()
                    } else {
                        let reasons: Vec<String> = parsed.dropped.iter().map(|d| format!("{:?}", d.reason)).collect();
                        format!("no point on the current image ({} dropped: {})", reasons.len(), reasons.join(", "))
                    };
                    exchange.error = Some(why);
                }
                exchange.answer = Some(text);
                exchange.finish_reason = finish_reason;
                exchange.usage = usage;
                exchange.parsed = Some(parsed);
            }
            Err(e @ ChatError::Unavailable { .. }) => {
                exchange.outcome = ExchangeOutcome::Unavailable;
                exchange.error = Some(e.to_string());
            }
            Err(e) => {
                let tries = exchange.attempts.len();
                exchange.error = Some(format!("{e} (after {tries} attempt{})", if tries == 1 { "" } else { "s" }));
            }
        }
        exchange
    }
}

#[async_trait]
impl Planner for Molmo2Planner {
    fn name(&self) -> String {
        "molmo2".into()
    }

    async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
        let mut images: Vec<PromptImage<'_>> = request
            .context
            .iter()
            .map(|c| PromptImage {
                rgb: &c.frame.rgb,
                label: c.label,
                stamp_s: Some(c.stamp_s),
                current: false,
                same_view: same_view(&c.frame.header, &request.frame.header),
            })
            .collect();
        images.push(PromptImage {
            rgb: &request.frame.rgb,
            label: "current",
            stamp_s: Some(request.frame.header.stamp_s),
            current: true,
            same_view: true,
        });
        let encoded = self.encode_all(&images);
        let current = images.len();
        let mut selections = Vec::new();
        let mut raw = Vec::new();
        for query in request.queries {
            let mut follow_up: Option<String> = None;
            let mut attempt = 1;
            let words = QueryWords {
                instruction: request.instruction,
                one_of: one_of(query, request.objects),
                spot: spot(query, request.frame, current, images.len()),
            };
            let exchange = loop {
                let mut exchange = self.ask_encoded(&images, &encoded, query, &words, follow_up.as_deref()).await;
                exchange.attempt = attempt;
                if exchange.outcome == ExchangeOutcome::Points {
                    if let Some(why) = exchange.used.first().and_then(|p| off_the_table(request.frame, *p)) {
                        exchange.outcome = ExchangeOutcome::NoUsablePoint;
                        exchange.error = Some(why);
                    }
                }
                tracing::debug!(role = query.role, attempt, outcome = ?exchange.outcome, latency_ms = exchange.latency_ms, "molmo2");
                if exchange.outcome != ExchangeOutcome::NoUsablePoint || attempt > self.config.retries_unusable {
                    break exchange;
                }
                follow_up = Some(follow_up_text(&exchange, current));
                self.transcript.push(exchange);
                attempt += 1;
            };
            let answer = exchange.answer.clone().unwrap_or_default();
            raw.push(format!("{}: {}", query.role, answer));
            let attempts = if attempt == 1 { String::new() } else { format!(" (after {attempt} asks)") };
            let failure = match exchange.outcome {
                ExchangeOutcome::Points => {
                    selections.push(Selection { role: query.role.clone(), points: exchange.used.clone(), none: false });
                    None
                }
                ExchangeOutcome::None => {
                    selections.push(Selection { role: query.role.clone(), points: Vec::new(), none: true });
                    None
                }
                ExchangeOutcome::NoUsablePoint => Some(PlannerError::Unusable {
                    planner: self.name(),
                    message: format!(
                        "{}: {}{attempts}: `{}`",
                        query.role,
                        exchange.error.as_deref().unwrap_or("no usable point"),
                        super::ellipsize(&answer, 200)
                    ),
                }),
                outcome @ (ExchangeOutcome::Failed | ExchangeOutcome::Unavailable) => {
                    let (planner, endpoint) = (self.name(), self.client.endpoint());
                    let error = exchange.error.as_deref().unwrap_or("no answer");
                    let message = format!("{}: {endpoint}: {error}", query.role);
                    Some(match outcome {
                        ExchangeOutcome::Unavailable => PlannerError::Unavailable { planner, message },
                        _ => PlannerError::Failed { planner, message },
                    })
                }
            };
            self.transcript.push(exchange);
            if let Some(e) = failure {
                return Err(e);
            }
        }
        Ok(SelectAnswer { selections, raw: raw.join("\n") })
    }

    fn take_transcript(&mut self) -> Vec<serde_json::Value> {
        self.transcript.drain(..).map(|e| serde_json::to_value(e).unwrap_or_default()).collect()
    }
}

#[cfg(test)]
#[path = "planner_tests.rs"]
mod tests;
