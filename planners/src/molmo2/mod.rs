//! Molmo2 (allenai/Molmo2-8B) as a planner: reading the model's pointing answers
//! ([`parse`]) into points on the current frame, with the record of every point it did not
//! use; the configuration ([`config`]); an OpenAI-compatible chat-completions client with
//! retries and a circuit breaker ([`http`], [`breaker`]); the planner that asks a served Molmo2 ([`planner`],
//! `--planner molmo2=URL`); and the checks `gam planner doctor` runs on a server
//! ([`doctor`]).

pub mod breaker;
pub mod config;
pub mod doctor;
pub mod http;
pub mod parse;
pub mod planner;

pub use config::{ImageEncoding, Molmo2Config};
pub use parse::{
    format_points, parse_answer, AnswerFormat, AnswerPoint, DropReason, DroppedPoint, GroupSeparator, ImageInfo,
    ImagePoints, Molmo2Tag, ParsedAnswer,
};
pub use planner::{Exchange, ExchangeOutcome, Molmo2Planner, PromptImage, SentImage};

/// `text` cut to at most `max_chars` characters, with `...` when cut (for messages).
pub(crate) fn ellipsize(text: &str, max_chars: usize) -> String {
    match text.char_indices().nth(max_chars) {
        Some((at, _)) => format!("{}...", &text[..at]),
        None => text.to_owned(),
    }
}
