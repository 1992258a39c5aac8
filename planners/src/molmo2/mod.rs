//! Molmo2 (allenai/Molmo2-8B) as a planner: reading the model's pointing answers
//! ([`parse`]) into points on the current frame, with the record of every point it did not
//! use; the configuration ([`config`]); an OpenAI-compatible chat-completions client with
//! retries ([`http`]); and the planner that asks a served Molmo2 ([`planner`],
//! `--planner molmo2=URL`).

pub mod config;
pub mod http;
pub mod parse;
pub mod planner;

pub use config::{ImageEncoding, Molmo2Config};
pub use parse::{
    format_points, parse_answer, AnswerFormat, AnswerPoint, DropReason, DroppedPoint, GroupSeparator, ImageInfo,
    ImagePoints, Molmo2Tag, ParsedAnswer,
};
pub use planner::{Exchange, ExchangeOutcome, Molmo2Planner, PromptImage, SentImage};
