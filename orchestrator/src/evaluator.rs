//! Evaluators score every step independently of what the skill reported:
//!
//! - `sim`: the step's success predicates through the world's `sim/truth` queryable
//!   (poses at the episode start are remembered for "back where it was"), with the order
//!   rule of the Uncover task (a later block already uncovered breaks it).
//! - `operator`: asks a person on the terminal to label each step (and to perform the
//!   scripted events), for runs on a real robot.
//!
//! The `sim` evaluator also judges every planner selection against the truth (the
//! instance under a selected point, the place a destination point back-projects to), so
//! that a failed step whose target was chosen wrong is blamed on the planner. This is
//! evaluation only: planners never see it. What the right target of a query is and
//! which predicates achieve a step come from `gam_scenarios::meaning`, which the oracle
//! planner asks too.

use std::io::{BufRead, Write};

use gam_bus::world::WorldClient;
use gam_core::planner_wire::{SelectAnswer, TargetQuery};
use gam_core::wire::{instance_ids, Frame, ObjectTruth, SimEvent};
use gam_scenarios::meaning::{right_target, Achieved, RightTarget, StepCheck};
use gam_scenarios::{Step, Trial};

use crate::episode::StepCause;

/// How far (metres) a destination point may land from the place asked for before the
/// selection counts as wrong.
pub const SELECTION_PLACE_TOLERANCE_M: f64 = 0.03;

/// How steps are scored.
#[derive(Debug, Clone)]
pub enum Evaluator {
    Sim { start: Vec<ObjectTruth> },
    Operator,
}

fn ask(question: &str) -> Result<String, String> {
    let mut err = std::io::stderr();
    let _ = write!(err, "{question} ");
    let _ = err.flush();
    let mut line = String::new();
    std::io::stdin().lock().read_line(&mut line).map_err(|e| format!("reading the terminal: {e}"))?;
    Ok(line.trim().to_lowercase())
}

impl Evaluator {
    /// Builds an evaluator by name: `sim` or `operator`.
    pub fn by_name(name: &str) -> Result<Self, String> {
        match name {
            "sim" => Ok(Evaluator::Sim { start: Vec::new() }),
            "operator" => Ok(Evaluator::Operator),
            other => Err(format!("unknown evaluator `{other}` (known: sim, operator)")),
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Evaluator::Sim { .. } => "sim",
            Evaluator::Operator => "operator",
        }
    }

    /// Remembers what the start of the episode looked like.
    pub async fn begin_episode(&mut self, world: &WorldClient) -> Result<(), String> {
        if let Evaluator::Sim { start } = self {
            *start = world.truth(&[]).await.map_err(|e| e.to_string())?.objects;
        }
        Ok(())
    }

    /// Whether this evaluator judges selections (and so wants frames with instance ids).
    pub fn judges_selections(&self) -> bool {
        matches!(self, Evaluator::Sim { .. })
    }

    /// Judges each selection of `answer` on `frame` (which must carry instance ids)
    /// against the truth: `Some(reason)` for a selection that names something other than
    /// the query's target, `None` when it is right or cannot be judged.
    pub async fn judge_selection(
        &self,
        world: &WorldClient,
        frame: &Frame,
        queries: &[TargetQuery],
        answer: &SelectAnswer,
    ) -> Result<Vec<(String, Option<String>)>, String> {
        let Evaluator::Sim { start } = self else { return Ok(Vec::new()) };
        let Some(inst) = frame.instance.as_ref() else { return Ok(Vec::new()) };
        let now = world.truth(&[]).await.map_err(|e| e.to_string())?.objects;
        let name_of = |id: u16| -> String {
            match id {
                instance_ids::NOTHING => "nothing".into(),
                instance_ids::TABLE => "the table".into(),
                instance_ids::ROBOT => "the robot".into(),
                _ => {
                    now.iter().find(|o| o.instance_id == id).map_or_else(|| format!("instance {id}"), |o| o.id.clone())
                }
            }
        };
        let camera = frame.camera();
        let mut verdicts = Vec::new();
        for sel in &answer.selections {
            let Some(q) = queries.iter().find(|q| q.role == sel.role) else { continue };
            let Some(p) = sel.points.first() else { continue };
            let Some((c, r)) = p.pixel(inst.width_px, inst.height_px) else {
                verdicts.push((sel.role.clone(), Some(format!("({:.0}, {:.0}) is off the image", p.x_px, p.y_px))));
                continue;
            };
            let hit = inst.get(c, r);
            let depth = frame.depth.get(c, r);
            let at = (depth.is_finite()).then(|| camera.backproject_base(*p, f64::from(depth)));
            let verdict = match right_target(q, start, &now) {
                RightTarget::Object(o) => {
                    (o.instance_id != hit).then(|| format!("pointed at {} instead of {}", name_of(hit), o.id))
                }
                RightTarget::AnyOf(objects) => (!objects.iter().any(|o| o.instance_id == hit))
                    .then(|| format!("pointed at {}, which is not a remaining candidate", name_of(hit))),
                RightTarget::StartPlace { object, xy_m } => at.and_then(|at| {
                    let d = (at.x - xy_m[0]).hypot(at.y - xy_m[1]);
                    (d > SELECTION_PLACE_TOLERANCE_M)
                        .then(|| format!("the point is {:.0} mm from where {} was at the start", d * 1e3, object.id))
                }),
                RightTarget::FreeSpot { xy_m } => at.and_then(|at| {
                    let d = (at.x - xy_m[0]).hypot(at.y - xy_m[1]);
                    if hit != instance_ids::TABLE {
                        Some(format!("the spot is on {}, not on the free table", name_of(hit)))
                    } else {
                        (d > 2.0 * SELECTION_PLACE_TOLERANCE_M)
                            .then(|| format!("the spot is {:.0} mm from the asked place", d * 1e3))
                    }
                }),
                RightTarget::Unknown => None,
            };
            verdicts.push((sel.role.clone(), verdict));
        }
        Ok(verdicts)
    }

    /// Carries out a scripted event: the simulator does it, or a person is asked to.
    pub async fn perform(&self, world: &WorldClient, event: &SimEvent) -> Result<(), String> {
        match self {
            Evaluator::Sim { .. } => world.event(event).await.map(|_| ()).map_err(|e| e.to_string()),
            Evaluator::Operator => {
                let what = serde_json::to_string(event).unwrap_or_default();
                let e = event.clone();
                tokio::task::spawn_blocking(move || {
                    ask(&format!("Please perform this event, then press Enter: {what}")).map(|_| drop(e))
                })
                .await
                .map_err(|e| e.to_string())?
            }
        }
    }

    /// Whether scored step `iteration` of `step` is completed now, and why not.
    pub async fn score(
        &self,
        world: &WorldClient,
        trial: &Trial,
        step: &Step,
        iteration: u32,
    ) -> Result<(bool, Option<StepCause>), String> {
        let start = match self {
            Evaluator::Sim { start } => start,
            Evaluator::Operator => {
                let q = format!("Step `{}` (\"{}\"): completed? [y/n]", step.id, step.operation);
                let answer = tokio::task::spawn_blocking(move || ask(&q)).await.map_err(|e| e.to_string())??;
                let ok = answer.starts_with('y');
                return Ok((ok, (!ok).then_some(StepCause::NotAchieved)));
            }
        };
        let check = StepCheck::new(trial, step, start)?;
        let values = world.truth(&check.predicates).await.map_err(|e| e.to_string())?.values;
        Ok(match check.achieved(&values, iteration) {
            Achieved::Yes => (true, None),
            Achieved::No => (false, None),
            Achieved::WrongOrder => (false, Some(StepCause::WrongOrder)),
        })
    }
}
