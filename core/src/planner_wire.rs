//! What a planner is asked and what it answers (the `Planner` trait's request and answer,
//! and later the `<ns>/planner/<name>/select` protocol).

use serde::{Deserialize, Serialize};

use crate::geometry::PixelPoint;
use crate::wire::ObjectKind;

/// How a target is asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(schemars::JsonSchema))]
#[serde(rename_all = "snake_case")]
pub enum QueryForm {
    /// An object by colour and kind ("the red block").
    Object,
    /// The cup that now covers a block (memory: where the block was at the start).
    CoveringCup,
    /// Where an object was at the start (memory: a destination point).
    StartPosition,
    /// Any candidate still outside its destination ("clear until none").
    AnyRemaining,
    /// A free spot on the table.
    FreeSpot,
}

/// One target query of a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetQuery {
    /// `object` or `destination`.
    pub role: String,
    /// The query in words ("the red block").
    pub text: String,
    pub form: QueryForm,
    /// The scenario object it refers to. Only oracle planners may use it.
    pub referent: Option<String>,
    /// Candidates of an `any_remaining` query (scenario object ids).
    pub candidates: Vec<String>,
    /// The spot of a `free_spot` query (base x, y).
    pub position_m: Option<[f64; 2]>,
}

/// What a planner is told about an object, in words.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectDescription {
    pub id: String,
    pub kind: ObjectKind,
    pub color: String,
    pub size_m: [f64; 3],
}

/// The planner's choice for one role.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    pub role: String,
    /// Points in pixels of the current frame; empty when `none`.
    pub points: Vec<PixelPoint>,
    /// The planner says there is no such target.
    pub none: bool,
}

/// A planner's answer to one request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SelectAnswer {
    pub selections: Vec<Selection>,
    /// The planner's raw output (text for a VLM).
    pub raw: String,
}
