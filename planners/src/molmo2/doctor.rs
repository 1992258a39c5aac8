//! What `gam planner doctor` checks on a served Molmo2 before the first episode: that the
//! server lists the configured model, and that probe requests (built by the caller from
//! an embedded scene) come back with points on the named object. Every known failure is
//! explained with its fix ([`explain`]): the images-per-request limit, the model name,
//! authentication, the context length, answers cut at `max_tokens`, a model that needs
//! remote code, and captions the model does not tie to their images.

use super::http::ChatError;
use super::parse::DropReason;
use super::planner::{Exchange, ExchangeOutcome};
use gam_core::PixelPoint;

/// One check's outcome.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Finding {
    /// What was checked (`models`, `one image`, `two images`).
    pub check: String,
    pub ok: bool,
    /// What was seen.
    pub detail: String,
    /// What to change, for a failed check whose cause is known.
    pub fix: Option<String>,
}

impl Finding {
    pub fn ok(check: &str, detail: String) -> Self {
        Self { check: check.to_owned(), ok: true, detail, fix: None }
    }

    pub fn failed(check: &str, detail: String, fix: Option<String>) -> Self {
        Self { check: check.to_owned(), ok: false, detail, fix }
    }
}

/// The check of the server's model list against the configured `model`.
pub fn check_models(listed: &Result<Vec<String>, ChatError>, model: &str) -> Finding {
    match listed {
        Ok(ids) if ids.iter().any(|id| id == model) => {
            Finding::ok("models", format!("the server serves `{model}` (of {})", ids.join(", ")))
        }
        Ok(ids) => Finding::failed(
            "models",
            format!("the server serves {}, not `{model}`", if ids.is_empty() { "no model".into() } else { ids.join(", ") }),
            Some(match ids.first() {
                Some(first) => format!(
                    "model name: set `model = \"{first}\"` in the planner's configuration (or serve `{model}`: `vllm serve {model}`)"
                ),
                None => format!("model name: serve the model, `vllm serve {model}`"),
            }),
        ),
        Err(e) => {
            let fix = explain_error(&e.to_string());
            Finding::failed("models", format!("GET /v1/models: {e}"), fix)
        }
    }
}

/// The known failure an error text shows, and its fix.
pub fn explain_error(error: &str) -> Option<String> {
    let e = error.to_ascii_lowercase();
    let has = |words: &[&str]| words.iter().any(|w| e.contains(w));
    if has(&["http 401", "http 403", "unauthorized", "invalid api key", "forbidden"]) {
        return Some(
            "authentication: give the server's key (`auth.api_key_env`, default GAM_MOLMO2_API_KEY, or `auth.api_key_file`); vLLM checks the key given with `--api-key`".into(),
        );
    }
    if has(&["at most", "limit_mm_per_prompt", "mm_per_prompt", "multi-modal", "multimodal"]) && has(&["image"]) {
        return Some(
            "images per request: start vLLM with `--limit-mm-per-prompt '{\"image\": 4}'` (the current frame and up to three context frames per request)".into(),
        );
    }
    if has(&["maximum context length", "context length", "max_model_len", "max-model-len", "too long"]) {
        return Some(
            "context length: lower `image.max_side_px` (fewer image tokens per image) or start vLLM with a larger `--max-model-len`".into(),
        );
    }
    if has(&["trust_remote_code", "trust-remote-code", "remote code"]) {
        return Some("remote code: start vLLM with `--trust-remote-code` (Molmo2 ships its own model code)".into());
    }
    if has(&["http 404"]) && has(&["model"]) {
        return Some("model name: set `model` to one the server serves (`GET /v1/models` lists them)".into());
    }
    if has(&["cannot connect", "connection refused"]) {
        return Some("connection: check `url` and that the server is up and reachable from here".into());
    }
    if has(&["timed out", "timeout"]) {
        return Some("timeout: raise `http.request_timeout_s` (a cold model's first answer can take a minute)".into());
    }
    None
}

/// The check of one probe's exchange: its first used point must satisfy `on_target`
/// (a pixel of the named object in the current image). `earlier_spot` is where the
/// object was in the earlier image of a two-image probe: a point there (or only on the
/// earlier image) shows captions the model does not tie to their images.
pub fn check_probe(
    check: &str,
    exchange: &Exchange,
    max_tokens: u32,
    on_target: &dyn Fn(PixelPoint) -> bool,
    earlier_spot: Option<&dyn Fn(PixelPoint) -> bool>,
) -> Finding {
    let answer = exchange.answer.as_deref().unwrap_or_default();
    let shown = super::ellipsize(answer.trim(), 160);
    let cut = exchange.finish_reason.as_deref() == Some("length");
    let placement_fix = "image token placement: the model does not tie the captions to their images (Molmo2 places image tokens before the text): name the current image by its place in the templates, e.g. `prompts.object = \"Point to {query} in the last of the {images} images.\"`".to_owned();
    match exchange.outcome {
        ExchangeOutcome::Failed | ExchangeOutcome::Unavailable => {
            let error = exchange.error.clone().unwrap_or_default();
            Finding::failed(check, error.clone(), explain_error(&error))
        }
        ExchangeOutcome::None => Finding::failed(
            check,
            format!("the model says there is none: `{shown}`"),
            Some("the model does not see the object: check that the images arrive (`image.encoding`, `image.max_side_px`) and that the model is a pointing model".into()),
        ),
        ExchangeOutcome::NoUsablePoint if cut => Finding::failed(
            check,
            format!("the answer was cut at max_tokens = {max_tokens}: `{shown}`"),
            Some(format!("cut answers: raise `max_tokens` (now {max_tokens}) in the planner's configuration")),
        ),
        ExchangeOutcome::NoUsablePoint => {
            let on_earlier = exchange.parsed.as_ref().is_some_and(|p| {
                p.dropped.iter().any(|d| matches!(d.reason, DropReason::ContextImage { .. }))
            });
            if on_earlier {
                Finding::failed(check, format!("the answer points only on the earlier image: `{shown}`"), Some(placement_fix))
            } else {
                Finding::failed(
                    check,
                    format!("no usable point in `{shown}`"),
                    Some("answer format: the model does not answer in Molmo2's pointing format; check that `model` is a Molmo2 checkpoint".into()),
                )
            }
        }
        ExchangeOutcome::Points => {
            let Some(p) = exchange.used.first().copied() else {
                return Finding::failed(check, "no point used".into(), None);
            };
            if on_target(p) {
                Finding::ok(check, format!("({:.0}, {:.0}) is on the object", p.x_px, p.y_px))
            } else if earlier_spot.is_some_and(|f| f(p)) {
                Finding::failed(
                    check,
                    format!("({:.0}, {:.0}) is where the object was in the earlier image, not where it is now", p.x_px, p.y_px),
                    Some(placement_fix),
                )
            } else {
                Finding::failed(
                    check,
                    format!("({:.0}, {:.0}) is not on the object: `{shown}`", p.x_px, p.y_px),
                    Some("pointing: the model points elsewhere; check the images it gets (`gam planner probe` draws the points) and `image.max_side_px`".into()),
                )
            }
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::super::http::parse_models;
    use super::*;

    #[test]
    fn known_errors_name_their_fix() {
        let cases = [
            ("HTTP 401: Unauthorized", "auth.api_key_env"),
            ("HTTP 400: At most 1 image(s) may be provided in one request.", "--limit-mm-per-prompt"),
            ("HTTP 400: This model's maximum context length is 4096 tokens.", "--max-model-len"),
            ("HTTP 500: requires trust_remote_code=True", "--trust-remote-code"),
            ("HTTP 404: The model `x` does not exist.", "set `model`"),
            ("cannot connect: Connection refused", "check `url`"),
        ];
        for (error, fix) in cases {
            let got = explain_error(error).unwrap_or_default();
            assert!(got.contains(fix), "{error}: {got}");
        }
        assert_eq!(explain_error("HTTP 418: teapot"), None);
    }

    #[test]
    fn the_model_list_is_checked() {
        let ids = parse_models(r#"{"object":"list","data":[{"id":"allenai/Molmo2-8B","object":"model"}]}"#).unwrap();
        assert!(check_models(&Ok(ids.clone()), "allenai/Molmo2-8B").ok);
        let f = check_models(&Ok(ids), "allenai/Molmo2-4B");
        assert!(!f.ok && f.fix.unwrap().contains("model = \"allenai/Molmo2-8B\""));
        assert!(parse_models("[]").is_err());
    }
}
