//! gam-scenarios: scenario files and what a trial of one is.
//!
//! A scenario (TOML, see [`schema`]) carries the instruction, the scene (objects with
//! kinds, colour names and sizes, a layout region and spacing), scripted events, the task
//! graph with target queries and success predicates, the ID / OOD variant definitions and
//! trial counts. [`load_file`] validates it with errors that name file, line, column and
//! field and suggest the closest valid name; [`Scenario::trial`] draws one trial's scene,
//! events and steps from a seed, so every trial is reproducible. The paper's four Franka
//! tasks ship in this crate's directory and are embedded ([`builtin`]). [`meaning`] says,
//! once for everyone, what the right target of each query form is and when a step is
//! achieved.

pub mod meaning;
pub mod schema;
mod variants;

pub use variants::ood_appearance;

use std::collections::BTreeSet;
use std::path::Path;

use serde::{Deserialize, Serialize};
use toml::Spanned;

pub use schema::{Context, OnFailure, QueryForm, ScenarioFile, TaskKind};
use schema::{EventKind, SuccessDecl, When};

/// In-distribution or out-of-distribution trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    Id,
    Ood,
}

impl Variant {
    pub fn as_str(self) -> &'static str {
        match self {
            Variant::Id => "id",
            Variant::Ood => "ood",
        }
    }
}

pub use gam_core::color::{color_rgb, PALETTE};

/// The roles a target may have.
pub const ROLES: [&str; 2] = ["object", "destination"];

/// A scenario file that did not load, with where and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{file}:{line}:{column}: {message}{}", hint.as_ref().map(|h| format!(" (hint: {h})")).unwrap_or_default())]
pub struct ScenarioError {
    pub file: String,
    pub line: usize,
    pub column: usize,
    /// The field or key the error is about, when known.
    pub field: Option<String>,
    pub message: String,
    pub hint: Option<String>,
}

fn line_col(src: &str, offset: usize) -> (usize, usize) {
    let before = &src[..offset.min(src.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rfind('\n').map_or(before.len(), |i| before.len() - i - 1) + 1;
    (line, column)
}

/// The closest candidate to `word`, if it is close enough to be a likely typo.
pub fn closest<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    candidates
        .into_iter()
        .map(|c| (strsim::damerau_levenshtein(word, c), c))
        .filter(|(d, c)| *d <= 2.max(c.len() / 3))
        .min_by_key(|(d, _)| *d)
        .map(|(_, c)| c)
}

/// Pulls `` `a`, `b` `` names out of a serde "expected one of" message.
fn expected_names(message: &str) -> Vec<String> {
    let Some(at) = message.find("expected") else { return Vec::new() };
    message[at..].split('`').skip(1).step_by(2).map(str::to_owned).collect()
}

fn backticked(message: &str) -> Option<String> {
    message.split('`').nth(1).map(str::to_owned)
}

/// A validated scenario.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub file: ScenarioFile,
    /// Where it was loaded from (a path or `builtin:<name>`).
    pub source: String,
    /// SHA-256 of the file's text, lowercase hex: what a run directory records so that a
    /// resumed or merged run can tell that the scenario did not change.
    pub sha256: String,
    /// The line of its `world` key, when it pins one.
    world_line: Option<usize>,
}

impl Scenario {
    /// The world the scenario pins, with where it says so (`file:line`).
    pub fn pinned_world(&self) -> Option<(gam_core::wire::WorldKind, String)> {
        let w = self.file.world.as_ref()?;
        Some((*w.get_ref(), format!("{}:{}", self.source, self.world_line.unwrap_or(0))))
    }
}

struct Checker<'a> {
    src: &'a str,
    file: &'a str,
}

impl Checker<'_> {
    fn at<T>(&self, s: &Spanned<T>, field: &str, message: String, hint: Option<String>) -> ScenarioError {
        let (line, column) = line_col(self.src, s.span().start);
        ScenarioError { file: self.file.into(), line, column, field: Some(field.into()), message, hint }
    }

    fn object_ref(&self, r: &Spanned<String>, ids: &[&str], field: &str) -> Result<(), ScenarioError> {
        if ids.contains(&r.get_ref().as_str()) {
            return Ok(());
        }
        let hint = closest(r.get_ref(), ids.iter().copied()).map(|c| format!("did you mean `{c}`?"));
        Err(self.at(r, field, format!("unknown object id `{}`", r.get_ref()), hint))
    }

    fn step_ref(&self, r: &Spanned<String>, ids: &[&str], field: &str) -> Result<(), ScenarioError> {
        if ids.contains(&r.get_ref().as_str()) {
            return Ok(());
        }
        let hint = closest(r.get_ref(), ids.iter().copied()).map(|c| format!("did you mean `{c}`?"));
        Err(self.at(r, field, format!("unknown step id `{}`", r.get_ref()), hint))
    }
}

/// Parses and validates a scenario from its text; `file` names it in errors.
pub fn load_str(src: &str, file: &str) -> Result<Scenario, ScenarioError> {
    let parsed: ScenarioFile = toml::from_str(src).map_err(|e| {
        let (line, column) = e.span().map_or((1, 1), |s| line_col(src, s.start));
        let message = e.message().trim().to_owned();
        let candidates = expected_names(&message);
        let hint = backticked(&message)
            .filter(|_| message.starts_with("unknown"))
            .and_then(|w| closest(&w, candidates.iter().map(String::as_str)).map(|c| format!("did you mean `{c}`?")));
        let field = if message.starts_with("missing field") || message.starts_with("unknown field") {
            backticked(&message)
        } else {
            None
        };
        ScenarioError { file: file.into(), line, column, field, message, hint }
    })?;
    validate(&parsed, src, file)?;
    let world_line = parsed.world.as_ref().map(|w| line_col(src, w.span().start).0);
    Ok(Scenario { file: parsed, source: file.into(), sha256: sha256_hex(src.as_bytes()), world_line })
}

/// SHA-256 of `bytes` as lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest as _;
    use std::fmt::Write as _;
    sha2::Sha256::digest(bytes).iter().fold(String::with_capacity(64), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

/// Loads and validates a scenario file.
pub fn load_file(path: &Path) -> Result<Scenario, ScenarioError> {
    let name = path.display().to_string();
    let src = std::fs::read_to_string(path).map_err(|e| ScenarioError {
        file: name.clone(),
        line: 0,
        column: 0,
        field: None,
        message: format!("cannot read: {e}"),
        hint: None,
    })?;
    load_str(&src, &name)
}

/// Loads every `*.toml` in a directory (sorted by name), or one file.
pub fn load_path(path: &Path) -> Result<Vec<Scenario>, ScenarioError> {
    if path.is_dir() {
        let mut files: Vec<_> = std::fs::read_dir(path)
            .map_err(|e| ScenarioError {
                file: path.display().to_string(),
                line: 0,
                column: 0,
                field: None,
                message: format!("cannot read the directory: {e}"),
                hint: None,
            })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        files.sort();
        files.iter().map(|p| load_file(p)).collect()
    } else {
        Ok(vec![load_file(path)?])
    }
}

/// The paper's four Franka tasks, embedded.
pub const BUILTIN: [(&str, &str); 4] = [
    ("sort_into_bowls.toml", include_str!("../tasks/sort_into_bowls.toml")),
    ("clear_the_table.toml", include_str!("../tasks/clear_the_table.toml")),
    ("uncover_rgb.toml", include_str!("../tasks/uncover_rgb.toml")),
    ("restore_layout.toml", include_str!("../tasks/restore_layout.toml")),
];

/// The four paper scenarios.
pub fn builtin() -> Result<Vec<Scenario>, ScenarioError> {
    BUILTIN.iter().map(|(name, src)| load_str(src, &format!("builtin:{name}"))).collect()
}

/// The JSON schema of scenario files, for editors.
pub fn json_schema() -> String {
    serde_json::to_string_pretty(&schemars::schema_for!(ScenarioFile)).unwrap_or_default()
}

fn validate(f: &ScenarioFile, src: &str, file: &str) -> Result<(), ScenarioError> {
    let c = Checker { src, file };
    let top = |message: String, field: &str| ScenarioError {
        file: file.into(),
        line: 1,
        column: 1,
        field: Some(field.into()),
        message,
        hint: None,
    };
    let mut ids: Vec<&str> = Vec::new();
    for (i, o) in f.objects.iter().enumerate() {
        let id = o.id.get_ref().as_str();
        if id.is_empty() || ids.contains(&id) {
            return Err(c.at(
                &o.id,
                &format!("objects[{i}].id"),
                format!("object id `{id}` is empty or used twice"),
                None,
            ));
        }
        ids.push(id);
        if color_rgb(o.color.get_ref()).is_none() {
            let hint =
                closest(o.color.get_ref(), PALETTE.iter().map(|(n, _)| *n)).map(|n| format!("did you mean `{n}`?"));
            return Err(c.at(
                &o.color,
                &format!("objects[{i}].color"),
                format!("unknown colour `{}`", o.color.get_ref()),
                hint,
            ));
        }
        if o.size_m.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            return Err(c.at(
                &o.id,
                &format!("objects[{i}].size_m"),
                format!("object `{id}`: sizes must be > 0"),
                None,
            ));
        }
        let ranges = [
            ("mass_kg", o.mass_kg, gam_core::wire::MASS_RANGE_KG, " kg"),
            ("friction", o.friction, gam_core::wire::FRICTION_RANGE, ""),
        ];
        for (name, value, [lo, hi], unit) in ranges {
            if let Some(v) = value.filter(|v| !(v.is_finite() && (lo..=hi).contains(v))) {
                return Err(c.at(
                    &o.id,
                    &format!("objects[{i}].{name}"),
                    format!("object `{id}`: {name} {v}{unit} must be in [{lo}, {hi}]"),
                    None,
                ));
            }
        }
    }
    let l = &f.layout;
    if !(l.x_m[0] < l.x_m[1] && l.y_m[0] < l.y_m[1] && l.spacing_m >= 0.0) {
        return Err(top("layout ranges must be increasing and spacing >= 0".into(), "layout"));
    }
    let step_ids: Vec<&str> = f.steps.iter().map(|s| s.id.get_ref().as_str()).collect();
    if f.steps.is_empty() {
        return Err(top("a scenario needs at least one step".into(), "steps"));
    }
    for (i, s) in f.steps.iter().enumerate() {
        let sid = s.id.get_ref();
        if step_ids[..i].contains(&sid.as_str()) {
            return Err(c.at(&s.id, &format!("steps[{i}].id"), format!("step id `{sid}` is used twice"), None));
        }
        for (k, d) in s.depends_on.iter().enumerate() {
            if d.get_ref() == sid {
                return Err(c.at(
                    d,
                    &format!("steps[{i}].depends_on[{k}]"),
                    format!("step `{sid}` depends on itself"),
                    None,
                ));
            }
            c.step_ref(d, &step_ids, &format!("steps[{i}].depends_on[{k}]"))?;
        }
        if s.targets.is_empty() {
            return Err(c.at(&s.id, &format!("steps[{i}].targets"), format!("step `{sid}` has no targets"), None));
        }
        if !s.targets.contains_key("object") {
            return Err(c.at(
                &s.id,
                &format!("steps[{i}].targets"),
                format!("step `{sid}` needs an `object` target"),
                None,
            ));
        }
        for (role, t) in &s.targets {
            let field = format!("steps[{i}].targets.{role}");
            if !ROLES.contains(&role.as_str()) {
                let hint = closest(role, ROLES).map(|r| format!("did you mean `{r}`?"));
                return Err(c.at(&s.id, &field, format!("unknown role `{role}` in step `{sid}`"), hint));
            }
            match t.form {
                QueryForm::Object | QueryForm::CoveringCup | QueryForm::StartPosition => match &t.referent {
                    Some(r) => c.object_ref(r, &ids, &format!("{field}.ref"))?,
                    None => {
                        return Err(c.at(
                            &s.id,
                            &format!("{field}.ref"),
                            format!("a `{:?}` target needs `ref`", t.form),
                            None,
                        ))
                    }
                },
                QueryForm::AnyRemaining => {
                    if t.candidates.is_empty() {
                        return Err(c.at(
                            &s.id,
                            &format!("{field}.candidates"),
                            "an `any_remaining` target needs candidates".into(),
                            None,
                        ));
                    }
                    for (k, r) in t.candidates.iter().enumerate() {
                        c.object_ref(r, &ids, &format!("{field}.candidates[{k}]"))?;
                    }
                }
                QueryForm::FreeSpot => {
                    if t.position_m.is_none() {
                        return Err(c.at(
                            &s.id,
                            &format!("{field}.position_m"),
                            "a `free_spot` target needs `position_m`".into(),
                            None,
                        ));
                    }
                }
            }
        }
        for (k, p) in s.success.iter().enumerate() {
            let field = format!("steps[{i}].success[{k}]");
            match p {
                SuccessDecl::Inside { object, container } => {
                    c.object_ref(object, &ids, &format!("{field}.object"))?;
                    c.object_ref(container, &ids, &format!("{field}.container"))?;
                }
                SuccessDecl::NearStart { object, .. } => c.object_ref(object, &ids, &format!("{field}.object"))?,
                SuccessDecl::Uncovered(b) => c.object_ref(b, &ids, &field)?,
                SuccessDecl::PlacedNear { tolerance_m } => {
                    if !(tolerance_m.is_finite() && *tolerance_m > 0.0) {
                        return Err(c.at(
                            &s.id,
                            &format!("{field}.placed_near.tolerance_m"),
                            format!("expected metres > 0, got {tolerance_m}"),
                            None,
                        ));
                    }
                    let place =
                        s.targets.values().any(|t| matches!(t.form, QueryForm::StartPosition | QueryForm::FreeSpot));
                    let object = s
                        .targets
                        .get("object")
                        .is_some_and(|t| matches!(t.form, QueryForm::Object | QueryForm::CoveringCup));
                    if !(place && object) {
                        return Err(c.at(
                            &s.id,
                            &format!("{field}.placed_near"),
                            "needs an `object` target of form object or covering_cup and a destination of form start_position or free_spot".into(),
                            None,
                        ));
                    }
                }
                SuccessDecl::InsideCount { objects, container } => {
                    c.object_ref(container, &ids, &format!("{field}.container"))?;
                    for o in objects {
                        c.object_ref(o, &ids, &format!("{field}.objects"))?;
                    }
                }
            }
        }
        if s.attempts == 0 || s.time_limit_s.is_nan() || s.time_limit_s <= 0.0 {
            return Err(c.at(&s.id, &format!("steps[{i}]"), "attempts and time_limit_s must be > 0".into(), None));
        }
    }
    // No dependency cycles.
    let mut done: BTreeSet<&str> = BTreeSet::new();
    while done.len() < f.steps.len() {
        let before = done.len();
        for s in &f.steps {
            if !done.contains(s.id.get_ref().as_str())
                && s.depends_on.iter().all(|d| done.contains(d.get_ref().as_str()))
            {
                done.insert(s.id.get_ref().as_str());
            }
        }
        if done.len() == before {
            let s = f.steps.iter().find(|s| !done.contains(s.id.get_ref().as_str()));
            if let Some(s) = s {
                return Err(c.at(
                    &s.id,
                    "depends_on",
                    format!("step `{}` is in a dependency cycle", s.id.get_ref()),
                    None,
                ));
            }
        }
    }
    for (k, e) in f.events.iter().enumerate() {
        let (when, field) = (&e.when, format!("events[{k}].when"));
        match e.kind {
            EventKind::CoverBlocks => {
                if e.covers.is_empty() {
                    return Err(top(
                        format!("event {k}: `cover_blocks` needs `covers`"),
                        &format!("events[{k}].covers"),
                    ));
                }
                for (j, cv) in e.covers.iter().enumerate() {
                    c.object_ref(&cv.cup, &ids, &format!("events[{k}].covers[{j}].cup"))?;
                    c.object_ref(&cv.block, &ids, &format!("events[{k}].covers[{j}].block"))?;
                }
            }
            EventKind::MoveAway => {
                if e.objects.is_empty() {
                    return Err(top(
                        format!("event {k}: `move_away` needs `objects`"),
                        &format!("events[{k}].objects"),
                    ));
                }
                for (j, o) in e.objects.iter().enumerate() {
                    c.object_ref(o, &ids, &format!("events[{k}].objects[{j}]"))?;
                }
            }
        }
        if let When::BeforeStep(s) = when {
            c.step_ref(s, &step_ids, &field)?;
        }
    }
    for (k, b) in f.uncover_order.iter().enumerate() {
        c.object_ref(b, &ids, &format!("uncover_order[{k}]"))?;
    }
    Ok(())
}

/// Where a trial event happens.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventTime {
    AfterStart,
    BeforeStep(String),
}

/// A scripted event of one trial, resolved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrialEvent {
    pub when: EventTime,
    pub event: gam_core::wire::SimEvent,
}

/// What a planner may be told about an object, in words.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectInfo {
    pub id: String,
    pub kind: gam_core::wire::ObjectKind,
    pub color: String,
    pub size_m: [f64; 3],
    /// Added by an OOD variant, not part of the task.
    pub distractor: bool,
}

pub use gam_core::planner_wire::TargetQuery;

/// A success predicate, resolved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Success {
    Inside {
        object: String,
        container: String,
    },
    NearStart {
        object: String,
        tolerance_m: f64,
    },
    Uncovered {
        block: String,
    },
    InsideCount {
        objects: Vec<String>,
        container: String,
    },
    /// The step's placed object rests within `tolerance_m` of its destination spot
    /// ([`meaning::placement_target`]).
    PlacedNear {
        tolerance_m: f64,
    },
}

/// A step of one trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub id: String,
    pub operation: String,
    pub targets: Vec<TargetQuery>,
    pub context: Context,
    pub depends_on: Vec<String>,
    pub attempts: u32,
    pub time_limit_s: f64,
    pub on_failure: OnFailure,
    /// Iterations of a repeat step ("until none"); `None` = once.
    pub repeat_max: Option<u32>,
    pub success: Vec<Success>,
}

impl Step {
    /// How many scored steps this step contributes.
    pub fn scored_count(&self) -> u32 {
        self.repeat_max.unwrap_or(1)
    }
}

/// One trial: the scene to reset, the events, the steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trial {
    pub task: String,
    pub variant: Variant,
    pub trial: u32,
    pub seed: u64,
    pub instruction: String,
    pub scene: gam_core::wire::SceneSpec,
    pub objects: Vec<ObjectInfo>,
    pub events: Vec<TrialEvent>,
    pub steps: Vec<Step>,
    pub uncover_order: Vec<String>,
}

impl Trial {
    /// Scored steps per trial.
    pub fn steps_total(&self) -> u32 {
        self.steps.iter().map(Step::scored_count).sum()
    }

    /// What the task designer tells a planner about the objects, in words: the task's
    /// objects (kind, colour name, size), not the OOD distractors.
    pub fn object_descriptions(&self) -> Vec<gam_core::planner_wire::ObjectDescription> {
        self.objects
            .iter()
            .filter(|o| !o.distractor)
            .map(|o| gam_core::planner_wire::ObjectDescription {
                id: o.id.clone(),
                kind: o.kind,
                color: o.color.clone(),
                size_m: o.size_m,
            })
            .collect()
    }
}

impl Scenario {
    pub fn name(&self) -> &str {
        &self.file.name
    }

    pub fn trials(&self, variant: Variant) -> u32 {
        match variant {
            Variant::Id => self.file.trials.id,
            Variant::Ood => self.file.trials.ood,
        }
    }

    /// The seed of a trial: a hash of the run seed, task, variant and trial index.
    pub fn trial_seed(&self, run_seed: u64, variant: Variant, trial: u32) -> u64 {
        // FNV-1a: stable across platforms and releases (std's hasher is not).
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in run_seed
            .to_le_bytes()
            .iter()
            .chain(self.file.name.as_bytes())
            .chain(variant.as_str().as_bytes())
            .chain(trial.to_le_bytes().iter())
        {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        h
    }
}

#[cfg(test)]
mod tests;
