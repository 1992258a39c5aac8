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
//! evaluation only: planners never see it.

use std::io::{BufRead, Write};

use gam_bus::world::WorldClient;
use gam_core::planner_wire::{QueryForm, SelectAnswer, TargetQuery};
use gam_core::wire::{instance_ids, Frame, ObjectTruth, Predicate, SimEvent};
use gam_scenarios::{Step, Success, Trial};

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
            let find = |id: &str| now.iter().find(|o| o.id == id);
            let expect_instance = |id: Option<&ObjectTruth>| -> Option<String> {
                match id {
                    Some(o) if o.instance_id == hit => None,
                    Some(o) => Some(format!("pointed at {} instead of {}", name_of(hit), o.id)),
                    None => None,
                }
            };
            let verdict = match q.form {
                QueryForm::Object => expect_instance(q.referent.as_deref().and_then(find)),
                QueryForm::CoveringCup => {
                    let cup = q.referent.as_deref().and_then(find).and_then(|b| b.covered_by.clone());
                    expect_instance(cup.as_deref().and_then(find))
                }
                QueryForm::AnyRemaining => {
                    let ok = q.candidates.iter().filter_map(|id| find(id)).any(|o| {
                        o.instance_id == hit
                            && !o.held
                            && !o.resting_on.as_deref().and_then(find).is_some_and(|s| s.kind.is_container())
                    });
                    (!ok).then(|| format!("pointed at {}, which is not a remaining candidate", name_of(hit)))
                }
                QueryForm::StartPosition => {
                    let was = q.referent.as_deref().and_then(|id| start.iter().find(|o| o.id == id));
                    match (was, at) {
                        (Some(o), Some(at)) => {
                            let d = (at.x - o.pose.translation_m[0]).hypot(at.y - o.pose.translation_m[1]);
                            (d > SELECTION_PLACE_TOLERANCE_M)
                                .then(|| format!("the point is {:.0} mm from where {} was at the start", d * 1e3, o.id))
                        }
                        _ => None,
                    }
                }
                QueryForm::FreeSpot => match (q.position_m, at) {
                    (Some(want), Some(at)) => {
                        let d = (at.x - want[0]).hypot(at.y - want[1]);
                        if hit != instance_ids::TABLE {
                            Some(format!("the spot is on {}, not on the free table", name_of(hit)))
                        } else {
                            (d > 2.0 * SELECTION_PLACE_TOLERANCE_M)
                                .then(|| format!("the spot is {:.0} mm from the asked place", d * 1e3))
                        }
                    }
                    _ => None,
                },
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
        let mut predicates = Vec::new();
        let mut count_groups: Vec<(usize, usize)> = Vec::new();
        let mut uncovered = Vec::new();
        for s in &step.success {
            match s {
                Success::Inside { object, container } => {
                    predicates.push(Predicate::Inside { object: object.clone(), container: container.clone() })
                }
                Success::NearStart { object, tolerance_m } => {
                    let o =
                        start.iter().find(|o| &o.id == object).ok_or_else(|| format!("no start pose of `{object}`"))?;
                    let p = o.pose.translation_m;
                    predicates.push(Predicate::Near {
                        object: object.clone(),
                        position_m: [p[0], p[1]],
                        tolerance_m: *tolerance_m,
                    });
                }
                Success::Uncovered { block } => uncovered.push(block.clone()),
                Success::InsideCount { objects, container } => {
                    let from = predicates.len();
                    for o in objects {
                        predicates.push(Predicate::Inside { object: o.clone(), container: container.clone() });
                    }
                    count_groups.push((from, predicates.len()));
                }
            }
        }
        let order_index = predicates.len();
        for b in &trial.uncover_order {
            predicates.push(Predicate::Covered { block: b.clone() });
        }
        let extra = predicates.len();
        for b in &uncovered {
            predicates.push(Predicate::Covered { block: b.clone() });
        }
        let v = world.truth(&predicates).await.map_err(|e| e.to_string())?.values;
        let mut ok = true;
        let grouped: Vec<usize> = count_groups.iter().flat_map(|(a, b)| *a..*b).collect();
        for (i, value) in v.iter().enumerate().take(order_index) {
            if !grouped.contains(&i) && !value {
                ok = false;
            }
        }
        for (a, b) in &count_groups {
            let n = v[*a..*b].iter().filter(|x| **x).count();
            ok &= n > iteration as usize;
        }
        for (k, b) in uncovered.iter().enumerate() {
            if v[extra + k] {
                ok = false;
            }
            // Order rule: no block later in the order may already be uncovered.
            if let Some(pos) = trial.uncover_order.iter().position(|x| x == b) {
                let later_uncovered = (pos + 1..trial.uncover_order.len()).any(|j| !v[order_index + j]);
                if later_uncovered {
                    return Ok((false, Some(StepCause::WrongOrder)));
                }
            }
        }
        Ok((ok, None))
    }
}
