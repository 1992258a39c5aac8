//! Evaluators score every step independently of what the skill reported:
//!
//! - `sim`: the step's success predicates through the world's `sim/truth` queryable
//!   (poses at the episode start are remembered for "back where it was"), with the order
//!   rule of the Uncover task (a later block already uncovered breaks it).
//! - `operator`: asks a person to label each step, for runs on a real robot. Where the
//!   world cannot set a scene up or perform a scripted event itself (no `sim/reset`, no
//!   `sim/event` in its `robot/info.serves`), the person is shown the layout
//!   ([`crate::layout::Layout`]) and confirms when the table matches.
//!
//! The `sim` evaluator also judges every planner selection against the truth (the
//! instance under a selected point, the place a destination point back-projects to), so
//! that a failed step whose target was chosen wrong is blamed on the planner. This is
//! evaluation only: planners never see it. What the right target of a query is and
//! which predicates achieve a step come from `gam_scenarios::meaning`, which the oracle
//! planner asks too.

use std::sync::Arc;

use async_trait::async_trait;
use gam_bus::world::WorldClient;
use gam_core::planner_wire::{SelectAnswer, TargetQuery};
use gam_core::plugin::{Arg, PluginError, Registry};
use gam_core::wire::{instance_ids, optional_keys, Frame, ObjectTruth, Predicate, RobotInfo, SimEvent};
use gam_scenarios::meaning::{right_target, Achieved, RightTarget, StepCheck};
use gam_scenarios::{Step, Trial};

use crate::episode::StepCause;
use crate::layout::{Layout, ViewRenderer};

mod mechanism;
pub use mechanism::{let_go, Attempt, ABOVE_CONTAINER_MARGIN_M, KNOCKED_M, TOPPLED_RAD};

/// How far (metres) a destination point may land from the place asked for before the
/// selection counts as wrong.
pub const SELECTION_PLACE_TOLERANCE_M: f64 = 0.03;

/// What went wrong evaluating.
#[derive(Debug, thiserror::Error)]
pub enum EvaluatorError {
    /// An `--evaluator` spec the registry cannot build.
    #[error(transparent)]
    Spec(#[from] PluginError),
    /// The world did not answer (truth, event).
    #[error("{0}")]
    World(#[from] gam_bus::BusError),
    /// The operator could not be asked.
    #[error("{0}")]
    Operator(String),
    /// A success rule the truth cannot decide (no start pose of an object).
    #[error("{0}")]
    Rule(String),
}

/// Scores steps independently of what the skill reported; built from `--evaluator` by
/// [`builtin`] (or a registry of the user's).
#[async_trait]
pub trait Evaluator: Send + Sync {
    /// The name it was registered under.
    fn name(&self) -> &str;

    /// The optional world keys (`robot/info.serves`) it cannot work without; checked
    /// before the first episode.
    fn needs(&self) -> &'static [&'static str] {
        &[]
    }

    /// Sets the trial's scene up on a world that cannot reset itself (no `sim/reset`): a
    /// person is shown the layout and confirms. Evaluators that cannot refuse.
    async fn set_up(&self, world: &WorldClient, trial: &Trial, episode: &str) -> Result<(), EvaluatorError> {
        let _ = (world, trial, episode);
        Err(EvaluatorError::Operator(format!(
            "the world does not serve sim/reset and the `{}` evaluator cannot set a scene up",
            self.name()
        )))
    }

    /// Remembers what the start of the episode looked like.
    async fn begin_episode(&mut self, world: &WorldClient) -> Result<(), EvaluatorError>;

    /// Remembers what the table looked like before an attempt at a step (to tell, if it
    /// fails, what the attempt did). By default nothing.
    async fn begin_attempt(&mut self, world: &WorldClient) -> Result<(), EvaluatorError> {
        let _ = world;
        Ok(())
    }

    /// Whether it judges selections (and so wants frames with instance ids).
    fn judges_selections(&self) -> bool {
        false
    }

    /// Judges each selection of `answer` on `frame` against the truth: `Some(reason)`
    /// for a selection that names something other than the query's target, `None` when
    /// it is right or cannot be judged. Evaluators that do not judge return nothing.
    async fn judge_selection(
        &self,
        world: &WorldClient,
        frame: &Frame,
        queries: &[TargetQuery],
        answer: &SelectAnswer,
    ) -> Result<Vec<(String, Option<String>)>, EvaluatorError> {
        let _ = (world, frame, queries, answer);
        Ok(Vec::new())
    }

    /// Carries out scripted event `index` of the episode: the simulator does it, or a
    /// person is asked to.
    async fn perform(&self, world: &WorldClient, at: &EventAt<'_>) -> Result<(), EvaluatorError>;

    /// How far the step's placed object rests from its spot now, for a step that puts a
    /// known object on a spot; `None` when the evaluator cannot tell (no truth) or the
    /// step places nothing.
    async fn placement(
        &self,
        world: &WorldClient,
        trial: &Trial,
        step: &Step,
    ) -> Result<Option<crate::episode::StepPlacement>, EvaluatorError> {
        let _ = (world, trial, step);
        Ok(None)
    }

    /// Whether scored iteration `at` of `step` is completed now, and why not (the order
    /// rule, a mechanism the truth shows, a person's choice).
    async fn score(
        &self,
        world: &WorldClient,
        trial: &Trial,
        step: &Step,
        at: Iteration,
    ) -> Result<Verdict, EvaluatorError>;
}

/// Which scored iteration of a step is scored: its index (0 for a step that does not
/// repeat) and how many of the step's earlier iterations were achieved (a count rule asks
/// for one more object than those).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Iteration {
    pub index: u32,
    pub achieved_before: u32,
}

/// An evaluator's word on a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub completed: bool,
    /// Why not, when it knows (the Uncover order rule; the cause a person chose).
    pub cause: Option<StepCause>,
    /// The person's label, when a person gave it (recorded in the episode).
    pub label: Option<Label>,
    /// One of the step's objects is still in the gripper after the attempt (the truth
    /// says so): a skill that reported it slipped out had lost sight of it.
    pub still_held: bool,
}

impl Verdict {
    /// A verdict without a person's label.
    pub fn judged(completed: bool, cause: Option<StepCause>) -> Self {
        Self { completed, cause, label: None, still_held: false }
    }
}

/// A person's label of a step.
#[derive(Debug, Clone, PartialEq)]
pub struct Label {
    pub completed: bool,
    /// The cause chosen from the report's list, when failed.
    pub cause: Option<StepCause>,
    /// Free text.
    pub note: String,
    /// The name the person gave.
    pub who: String,
    /// When, seconds since the Unix epoch.
    pub at_unix_s: f64,
}

/// What a person is asked to label.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelRequest {
    pub episode: String,
    /// The scored step's id (`restore_red`, `clear#2`).
    pub step: String,
    /// What the step asked of the robot.
    pub operation: String,
}

/// Seconds since the Unix epoch, now.
pub fn unix_now_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// A scripted event at the moment the scenario says.
#[derive(Debug, Clone, Copy)]
pub struct EventAt<'a> {
    pub trial: &'a Trial,
    pub episode: &'a str,
    /// Its index among the episode's events.
    pub index: usize,
    pub event: &'a SimEvent,
}

/// A person at the robot: sets scenes up, performs scripted events and labels steps. The
/// library never reads a terminal itself; the CLI hands it one.
pub trait Operator: Send + Sync {
    /// Asks `question` and returns the answer, trimmed and lower-cased.
    fn ask(&self, question: &str) -> Result<String, String>;

    /// Shows `layout` (what to set up or do) and returns once the person confirms that
    /// the table matches. By default: its instruction as a question.
    fn set_up(&self, layout: &Layout) -> Result<(), String> {
        self.ask(&format!("{}\n{}\nPress Enter when done.", layout.label, layout.instruction)).map(|_| ())
    }

    /// Asks for the label of a step. By default a yes/no question (`y...` is completed),
    /// labelled by [`Operator::who`].
    fn label(&self, request: &LabelRequest) -> Result<Label, String> {
        let answer = self.ask(&format!("Step `{}` (\"{}\"): completed? [y/n]", request.step, request.operation))?;
        let completed = answer.starts_with('y');
        Ok(Label {
            completed,
            cause: (!completed).then_some(StepCause::NotAchieved),
            note: String::new(),
            who: self.who(),
            at_unix_s: unix_now_s(),
        })
    }

    /// The name labels are recorded under.
    fn who(&self) -> String {
        "operator".into()
    }
}

/// What an evaluator constructor is given.
#[derive(Clone)]
pub struct EvaluatorEnv {
    /// Who the `operator` evaluator asks.
    pub operator: Arc<dyn Operator>,
    /// What the world says of itself (which optional keys it serves).
    pub info: RobotInfo,
    /// Renders the robot camera's view of a layout, when the caller has a renderer.
    pub view: Option<ViewRenderer>,
}

impl std::fmt::Debug for EvaluatorEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EvaluatorEnv").finish_non_exhaustive()
    }
}

/// The evaluators: `sim` and `operator`.
pub fn builtin() -> Registry<Box<dyn Evaluator>, EvaluatorEnv, EvaluatorError> {
    let mut r: Registry<Box<dyn Evaluator>, EvaluatorEnv, EvaluatorError> = Registry::new("evaluator");
    r.register(
        "sim",
        Arg::None,
        "the step's success predicates through the world's sim/truth (the default)",
        |_, _| Ok(Box::new(SimEvaluator::default()) as Box<dyn Evaluator>),
    );
    r.register(
        "operator-web",
        Arg::None,
        "as `operator`, on the operator page in a browser (gam eval --http ADDR): live camera with the points, layouts, labels, stop",
        operator,
    );
    r.register("operator", Arg::None, "a person labels each step and performs the events (a real robot)", operator);
    r
}

/// `operator` and `operator-web`: the same evaluator; the CLI hands each its person.
fn operator(env: &EvaluatorEnv, _: Option<&str>) -> Result<Box<dyn Evaluator>, EvaluatorError> {
    Ok(Box::new(OperatorEvaluator {
        operator: env.operator.clone(),
        world_resets: env.info.serves(optional_keys::SIM_RESET),
        world_performs: env.info.serves(optional_keys::SIM_EVENT),
        view: env.view.clone(),
    }))
}

/// `sim`: the world's truth decides (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct SimEvaluator {
    start: Vec<ObjectTruth>,
    /// The truth before the attempt being scored.
    before: Vec<ObjectTruth>,
}

#[async_trait]
impl Evaluator for SimEvaluator {
    fn name(&self) -> &str {
        "sim"
    }

    fn needs(&self) -> &'static [&'static str] {
        &[optional_keys::SIM_RESET, optional_keys::SIM_EVENT, optional_keys::SIM_TRUTH]
    }

    async fn begin_episode(&mut self, world: &WorldClient) -> Result<(), EvaluatorError> {
        self.start = world.truth(&[]).await?.objects;
        self.before = self.start.clone();
        Ok(())
    }

    async fn begin_attempt(&mut self, world: &WorldClient) -> Result<(), EvaluatorError> {
        self.before = world.truth(&[]).await?.objects;
        Ok(())
    }

    fn judges_selections(&self) -> bool {
        true
    }

    /// Judges each selection of `answer` on `frame` (which must carry instance ids)
    /// against the truth: `Some(reason)` for a selection that names something other than
    /// the query's target, `None` when it is right or cannot be judged.
    async fn judge_selection(
        &self,
        world: &WorldClient,
        frame: &Frame,
        queries: &[TargetQuery],
        answer: &SelectAnswer,
    ) -> Result<Vec<(String, Option<String>)>, EvaluatorError> {
        let start = &self.start;
        let Some(inst) = frame.instance.as_ref() else {
            return Err(EvaluatorError::Rule("the frame has no instance ids (the world ignored instance=true)".into()));
        };
        let now = world.truth(&[]).await?.objects;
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

    async fn perform(&self, world: &WorldClient, at: &EventAt<'_>) -> Result<(), EvaluatorError> {
        world.event(at.event).await?;
        Ok(())
    }

    async fn placement(
        &self,
        world: &WorldClient,
        trial: &Trial,
        step: &Step,
    ) -> Result<Option<crate::episode::StepPlacement>, EvaluatorError> {
        let Some(target) = gam_scenarios::meaning::placement_target(trial, step, &self.start) else {
            return Ok(None);
        };
        let now = world.truth(&[]).await?.objects;
        // To 0.1 mm: the line records a measurement, not the last bits of a float sum (two
        // planners pointing a hair apart must give the same lines).
        Ok(gam_scenarios::meaning::placement_error_m(&target, &now).map(|error_m| crate::episode::StepPlacement {
            error_m: (error_m * 1e4).round() / 1e4,
            tolerance_m: target.tolerance_m,
        }))
    }

    async fn score(
        &self,
        world: &WorldClient,
        trial: &Trial,
        step: &Step,
        at: Iteration,
    ) -> Result<Verdict, EvaluatorError> {
        let check = StepCheck::new(trial, step, &self.start).map_err(EvaluatorError::Rule)?;
        let reply = world.truth(&check.predicates).await?;
        let values = reply.values;
        // One value per predicate asked, in order: a world that answers fewer (or more)
        // would score the step on values that belong to no predicate.
        if values.len() != check.predicates.len() {
            return Err(EvaluatorError::World(gam_bus::BusError::Decode {
                key: "sim/truth".into(),
                error: gam_core::codec::CodecError::Schema {
                    field: "values".into(),
                    message: format!(
                        "{} values for {} predicates (one per predicate, in order)",
                        values.len(),
                        check.predicates.len()
                    ),
                },
            }));
        }
        Ok(match check.achieved(&values, at.achieved_before) {
            Achieved::Yes => Verdict::judged(true, None),
            Achieved::No => {
                let attempt = Attempt::new(step, &self.before, &reply.objects);
                Verdict {
                    still_held: attempt.still_held(),
                    ..Verdict::judged(false, self.mechanism(world, &attempt).await?)
                }
            }
            Achieved::WrongOrder => Verdict::judged(false, Some(StepCause::WrongOrder)),
        })
    }
}

impl SimEvaluator {
    /// What the table shows made the attempt fail ([`Attempt::diagnose`]); asks the
    /// world which of the step's objects let go of are inside its container.
    async fn mechanism(&self, world: &WorldClient, attempt: &Attempt<'_>) -> Result<Option<StepCause>, EvaluatorError> {
        let released = attempt.released_own();
        let inside: Vec<bool> = match attempt.container() {
            Some(container) if !released.is_empty() => {
                let predicates: Vec<Predicate> = released
                    .iter()
                    .map(|id| Predicate::Inside { object: id.clone(), container: container.to_owned() })
                    .collect();
                world.truth(&predicates).await?.values
            }
            _ => Vec::new(),
        };
        let is_inside = |id: &str| released.iter().zip(&inside).any(|(r, v)| r == id && *v);
        Ok(attempt.diagnose(&is_inside))
    }
}

/// `operator`: a person labels each step, and sets scenes up and performs the scripted
/// events where the world cannot.
#[derive(Clone)]
pub struct OperatorEvaluator {
    operator: Arc<dyn Operator>,
    /// The world serves `sim/reset` (the executor resets it; nothing to set up).
    world_resets: bool,
    /// The world serves `sim/event` (the simulator performs events).
    world_performs: bool,
    view: Option<ViewRenderer>,
}

impl std::fmt::Debug for OperatorEvaluator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OperatorEvaluator").finish_non_exhaustive()
    }
}

impl OperatorEvaluator {
    async fn show(&self, layout: Layout) -> Result<(), EvaluatorError> {
        let operator = self.operator.clone();
        tokio::task::spawn_blocking(move || operator.set_up(&layout))
            .await
            .map_err(|e| EvaluatorError::Operator(e.to_string()))?
            .map_err(EvaluatorError::Operator)
    }
}

#[async_trait]
impl Evaluator for OperatorEvaluator {
    fn name(&self) -> &str {
        "operator"
    }

    async fn begin_episode(&mut self, _world: &WorldClient) -> Result<(), EvaluatorError> {
        Ok(())
    }

    async fn set_up(&self, _world: &WorldClient, trial: &Trial, episode: &str) -> Result<(), EvaluatorError> {
        if self.world_resets {
            return Ok(());
        }
        let view = self.view.clone();
        let layout = Layout::set_up(trial, episode, view.as_ref());
        self.show(layout).await
    }

    async fn perform(&self, world: &WorldClient, at: &EventAt<'_>) -> Result<(), EvaluatorError> {
        if self.world_performs {
            world.event(at.event).await?;
            return Ok(());
        }
        let layout = Layout::event(at.trial, at.episode, at.index, at.event, self.view.as_ref());
        self.show(layout).await
    }

    async fn score(
        &self,
        _world: &WorldClient,
        trial: &Trial,
        step: &Step,
        at: Iteration,
    ) -> Result<Verdict, EvaluatorError> {
        let request = LabelRequest {
            episode: crate::episode::episode_id(&trial.task, trial.variant, trial.trial),
            step: match step.repeat_max {
                Some(_) => format!("{}#{}", step.id, at.index + 1),
                None => step.id.clone(),
            },
            operation: step.operation.clone(),
        };
        let operator = self.operator.clone();
        let label = tokio::task::spawn_blocking(move || operator.label(&request))
            .await
            .map_err(|e| EvaluatorError::Operator(e.to_string()))?
            .map_err(EvaluatorError::Operator)?;
        Ok(Verdict { completed: label.completed, cause: label.cause, label: Some(label), still_held: false })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gam_core::codec;
    use gam_core::wire::{RobotState, TruthReply, PROTOCOL_VERSION};
    use zenoh::Wait;

    /// A world whose `sim/truth` answers no values, whatever it is asked: the step is an
    /// error naming the key and the field, not a step scored on missing values.
    #[tokio::test(flavor = "multi_thread")]
    async fn a_truth_reply_with_too_few_values_is_an_error_naming_the_key() {
        let session = gam_bus::open(&gam_bus::BusConfig::default()).await.unwrap();
        let keys = gam_core::KeySpace::new("test/short-truth").unwrap();
        let _truth = session
            .declare_queryable(keys.sim_truth())
            .callback(|query| {
                let reply = TruthReply {
                    v: PROTOCOL_VERSION,
                    sim_time_s: 0.0,
                    state: RobotState {
                        v: PROTOCOL_VERSION,
                        seq: 0,
                        stamp_s: 0.0,
                        q_rad: gam_core::robot::PANDA_READY_Q,
                        gripper_width_m: 0.08,
                    },
                    objects: Vec::new(),
                    held: None,
                    values: Vec::new(),
                };
                let _ = query.reply(query.key_expr().clone(), codec::encode_json(&reply)).wait();
            })
            .await
            .unwrap();
        let world = WorldClient::new(session.clone(), keys, "front");
        let scenario = gam_scenarios::builtin().unwrap().into_iter().find(|s| s.name() == "sort_into_bowls").unwrap();
        let variant = gam_scenarios::Variant::Id;
        let trial = scenario.trial(variant, 0, scenario.trial_seed(0, variant, 0)).unwrap();
        let mut evaluator = SimEvaluator::default();
        evaluator.begin_episode(&world).await.unwrap();
        let err = evaluator.score(&world, &trial, &trial.steps[0], Iteration::default()).await.unwrap_err().to_string();
        assert!(err.contains("sim/truth") && err.contains("values") && err.contains("0 values for"), "{err}");
    }
}
