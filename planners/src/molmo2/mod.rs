//! Molmo2 (allenai/Molmo2-8B) support for the planners: reading the model's pointing
//! answers ([`parse`]) into points on the current frame, with the record of every point it
//! did not use.

pub mod parse;

pub use parse::{
    format_points, parse_answer, AnswerFormat, AnswerPoint, DropReason, DroppedPoint, GroupSeparator, ImageInfo,
    ImagePoints, Molmo2Tag, ParsedAnswer,
};
