//! The scenario file format (TOML), as Rust types. `gam scenario schema` prints the JSON
//! schema generated from these types for editors.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use toml::Spanned;

/// A scenario file.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// Short machine name, used in reports (`sort_into_bowls`).
    pub name: String,
    /// The paper's title of the task.
    pub title: String,
    /// `long-horizon` or `memory`.
    pub kind: TaskKind,
    /// The instruction, as a person would give it.
    pub instruction: String,
    #[serde(default)]
    pub trials: Trials,
    /// Where objects without a fixed position are placed.
    pub layout: Layout,
    /// The objects of the scene.
    pub objects: Vec<ObjectDecl>,
    /// Scripted events (the human of the memory tasks).
    #[serde(default)]
    pub events: Vec<EventDecl>,
    /// The task graph.
    pub steps: Vec<StepDecl>,
    /// Blocks that must be uncovered in this order (the Uncover task's order rule).
    #[serde(default)]
    #[schemars(with = "Vec<String>")]
    pub uncover_order: Vec<Spanned<String>>,
    #[serde(default)]
    pub variants: Variants,
    /// The world the task must run on (`kinematic` or `physics`), when it depends on one
    /// (a task about contact needs physics); any world when absent.
    #[serde(default)]
    #[schemars(with = "Option<gam_core::wire::WorldKind>")]
    pub world: Option<Spanned<gam_core::wire::WorldKind>>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum TaskKind {
    LongHorizon,
    Memory,
}

/// Trial counts per variant.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Trials {
    pub id: u32,
    pub ood: u32,
}

impl Default for Trials {
    fn default() -> Self {
        Self { id: 20, ood: 10 }
    }
}

/// The table region objects are drawn in, and their spacing.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Layout {
    pub x_m: [f64; 2],
    pub y_m: [f64; 2],
    /// Minimum distance between footprint edges, metres.
    pub spacing_m: f64,
}

/// One object of the scene.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObjectDecl {
    #[schemars(with = "String")]
    pub id: Spanned<String>,
    /// block, cylinder, ball, bowl, cup, bin, plate.
    pub kind: gam_core::wire::ObjectKind,
    /// A colour name of the palette (red, green, blue, yellow, orange, purple, white, gray, brown, pink, black).
    #[schemars(with = "String")]
    pub color: Spanned<String>,
    pub size_m: [f64; 3],
    /// A fixed position; drawn from the layout when absent.
    #[serde(default)]
    pub position_m: Option<[f64; 2]>,
    /// Whether OOD variants may swap it for another instance (shape and size) of its role.
    #[serde(default = "yes")]
    pub vary_instance: bool,
    /// Mass in kilograms, for the physics world (each kind has a default).
    #[serde(default)]
    pub mass_kg: Option<f64>,
    /// Friction coefficient, for the physics world (each kind has a default).
    #[serde(default)]
    pub friction: Option<f64>,
}

fn yes() -> bool {
    true
}

/// When an event happens.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum When {
    /// Right after the start keyframe.
    AfterStart,
    /// Just before a step starts.
    BeforeStep(#[schemars(with = "String")] Spanned<String>),
}

/// Kinds of scripted events.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// Put each cup of `covers` over its block.
    CoverBlocks,
    /// Move `objects` to new places drawn from the layout (away from where they were).
    MoveAway,
}

/// A scripted event (a struct rather than a tagged enum so that every id keeps its
/// position in the file for error messages).
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EventDecl {
    #[serde(rename = "type")]
    pub kind: EventKind,
    pub when: When,
    #[serde(default)]
    pub covers: Vec<CoverDecl>,
    #[serde(default)]
    #[schemars(with = "Vec<String>")]
    pub objects: Vec<Spanned<String>>,
}

#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CoverDecl {
    #[schemars(with = "String")]
    pub cup: Spanned<String>,
    #[schemars(with = "String")]
    pub block: Spanned<String>,
}

/// How a target is asked for: the form decides what a planner must do to answer.
pub use gam_core::planner_wire::QueryForm;

/// A target query of a step, for one role.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetDecl {
    /// The query in words, as a VLM planner gets it.
    pub text: String,
    pub form: QueryForm,
    /// The object it refers to (`object`, `covering_cup`: the block; `start_position`: the object).
    #[serde(default, rename = "ref")]
    #[schemars(with = "Option<String>")]
    pub referent: Option<Spanned<String>>,
    /// For `any_remaining`: the candidates.
    #[serde(default)]
    #[schemars(with = "Vec<String>")]
    pub candidates: Vec<Spanned<String>>,
    /// For `free_spot`: the spot (x, y) on the table.
    #[serde(default)]
    pub position_m: Option<[f64; 2]>,
}

/// What the planner gets from memory besides the current frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema, Default)]
#[serde(rename_all = "snake_case")]
pub enum Context {
    #[default]
    None,
    /// The episode's first keyframe.
    FirstKeyframe,
    /// The last three keyframes.
    Recent,
}

/// What a failed step does to the episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, JsonSchema, Default)]
#[serde(rename_all = "snake_case")]
pub enum OnFailure {
    #[default]
    Continue,
    Abort,
}

/// Repeat a step until the planner answers none (each iteration is scored as a step).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Repeat {
    /// Iterations at most, and the step count it contributes.
    pub max: u32,
}

/// A success predicate.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum SuccessDecl {
    /// The object is inside the container.
    Inside {
        #[schemars(with = "String")]
        object: Spanned<String>,
        #[schemars(with = "String")]
        container: Spanned<String>,
    },
    /// The object is back within `tolerance_m` of where it was at the start.
    NearStart {
        #[schemars(with = "String")]
        object: Spanned<String>,
        tolerance_m: f64,
    },
    /// The block is no longer covered.
    Uncovered(#[schemars(with = "String")] Spanned<String>),
    /// The step's placed object (its `object` target) rests within `tolerance_m` of the
    /// step's destination spot (its `start_position` or `free_spot` target).
    PlacedNear { tolerance_m: f64 },
    /// More of the objects are inside the container than the step's iterations achieved
    /// before this one (each iteration adds one).
    InsideCount {
        #[schemars(with = "Vec<String>")]
        objects: Vec<Spanned<String>>,
        #[schemars(with = "String")]
        container: Spanned<String>,
    },
}

/// A step of the task graph.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StepDecl {
    #[schemars(with = "String")]
    pub id: Spanned<String>,
    /// The operation text for the skill.
    pub operation: String,
    /// Target queries per role (`object`, `destination`).
    pub targets: std::collections::BTreeMap<String, TargetDecl>,
    #[serde(default)]
    pub context: Context,
    #[serde(default)]
    #[schemars(with = "Vec<String>")]
    pub depends_on: Vec<Spanned<String>>,
    /// Skill goals at most for this step.
    #[serde(default = "one")]
    pub attempts: u32,
    #[serde(default = "time_limit")]
    pub time_limit_s: f64,
    #[serde(default)]
    pub on_failure: OnFailure,
    #[serde(default)]
    pub repeat: Option<Repeat>,
    pub success: Vec<SuccessDecl>,
}

fn one() -> u32 {
    1
}

fn time_limit() -> f64 {
    120.0
}

/// Variant definitions.
#[derive(Debug, Clone, Default, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Variants {
    #[serde(default)]
    pub ood: OodDecl,
}

/// What OOD trials change (each drawn by seed); the ID variant randomizes layout only.
#[derive(Debug, Clone, Deserialize, Serialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct OodDecl {
    /// Draw a textured table and background.
    #[serde(default = "yes")]
    pub backgrounds: bool,
    /// Light intensity range.
    #[serde(default = "intensity")]
    pub light_intensity: [f64; 2],
    /// Ambient range.
    #[serde(default = "ambient")]
    pub ambient: [f64; 2],
    /// Colour temperature range, kelvin.
    #[serde(default = "kelvin")]
    pub color_temperature_k: [f64; 2],
    /// Swap objects for other instances of their role (shape and size).
    #[serde(default = "yes")]
    pub instances: bool,
    /// Hue shift of task colours within their names, degrees (+-).
    #[serde(default = "hue")]
    pub hue_shift_deg: f64,
    /// Number of distractors to add, range.
    #[serde(default = "distractors")]
    pub distractors: [u32; 2],
}

fn intensity() -> [f64; 2] {
    [0.3, 1.4]
}
fn ambient() -> [f64; 2] {
    [0.25, 0.6]
}
fn kelvin() -> [f64; 2] {
    [2700.0, 9000.0]
}
fn hue() -> f64 {
    18.0
}
fn distractors() -> [u32; 2] {
    [2, 4]
}

impl Default for OodDecl {
    fn default() -> Self {
        Self {
            backgrounds: true,
            light_intensity: intensity(),
            ambient: ambient(),
            color_temperature_k: kelvin(),
            instances: true,
            hue_shift_deg: hue(),
            distractors: distractors(),
        }
    }
}
