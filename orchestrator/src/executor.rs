//! The task-graph executor: one episode of a trial (ARCHITECTURE.md, "Data flow of one
//! episode").
//!
//! Reset, start keyframe, scripted events, then for each step whose dependencies are met:
//! observe, ask the planner (with the context frames the step asks memory for),
//! reinitialise the skill's tracker with the selected points over zenoh, send the skill
//! goal and follow its feedback, score the step with the evaluator, record a keyframe.
//! It talks to the world, the skill and the tracker only over zenoh.

use std::sync::Arc;
use std::time::{Duration, Instant};

use gam_bus as bus;
use gam_bus::skill::{GoalEvent, SkillClient, SkillError};
use gam_bus::world::WorldClient;
use gam_core::planner_wire::{ObjectDescription, SelectAnswer};
use gam_core::skill_wire::{
    FailureCause, FrameRef, LabelledPoint, Outcome, SkillGoal, SkillLimits, SkillTarget, TrackerAck, TrackerReinit,
};
use gam_core::wire::{optional_keys, RobotInfo, PROTOCOL_VERSION};
use gam_memory::{
    ContextRef, Entry, EpisodeEvent, EpisodeMemory, EpisodeStream, EpisodeSubscriber, PlannerRequestRecord,
};
use gam_planners::{ContextFrame, Planner, SelectRequest};
use gam_scenarios::{Context, EventTime, OnFailure, Step, Trial};

use crate::episode::{EpisodeLine, StepCause, StepLine, EPISODE_LINE_VERSION};
use crate::evaluator::{Evaluator, Iteration};

/// The components an episode runs with.
pub struct Components {
    pub world: WorldClient,
    pub skill: SkillClient,
    /// The tracker the skill uses (its reinit key).
    pub tracker: String,
    pub planner: Box<dyn Planner>,
    pub evaluator: Box<dyn Evaluator>,
    /// Names for the episode line.
    pub grounder_name: String,
    /// The world's rules, as `sim/info` names them.
    pub world_kind: Option<String>,
    /// The robot model, for the observation pose between steps.
    pub robot: gam_core::robot::RobotModel,
    /// The world's control period.
    pub control_period_s: f64,
    /// What the world says of itself: whether it resets itself (`sim/reset`).
    pub info: RobotInfo,
    /// Starts each episode's recording (a rerun `.rrd`, a viewer); not recorded when `None`.
    pub recording: Option<SinkStarter>,
}

/// Starts the recording of one episode (a subscriber to its event stream), given the
/// episode id; `Ok(None)` records nothing, an error ends the episode before it starts.
pub type SinkStarter = Box<dyn Fn(&str) -> Result<Option<Box<dyn EpisodeSubscriber>>, String> + Send + Sync>;

impl std::fmt::Debug for Components {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Components").field("planner", &self.planner.name()).field("tracker", &self.tracker).finish()
    }
}

/// A component failed in a way that ends the episode.
#[derive(Debug, thiserror::Error)]
pub enum EpisodeError {
    #[error("world: {0}")]
    World(#[from] bus::BusError),
    #[error("evaluator: {0}")]
    Evaluator(String),
    #[error("{0}")]
    Recording(String),
}

/// What one episode produced.
#[derive(Debug)]
pub struct EpisodeRun {
    pub line: EpisodeLine,
    pub memory: EpisodeMemory,
}

/// Human-readable trace lines (for `gam run`).
pub trait Trace: Send {
    fn line(&mut self, text: &str);
}

/// The trace as a subscriber of the episode's events: the lines `gam run` prints.
struct TraceLines<'t> {
    trace: &'t mut dyn Trace,
    planner: String,
}

impl std::fmt::Debug for TraceLines<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TraceLines").field("planner", &self.planner).finish()
    }
}

impl EpisodeSubscriber for TraceLines<'_> {
    fn event(&mut self, _stamp_s: f64, event: &EpisodeEvent) {
        if let Some(line) = trace_line(event, &self.planner) {
            self.trace.line(&line);
        }
    }
}

/// The trace line of an event, if it has one.
fn trace_line(event: &EpisodeEvent, planner: &str) -> Option<String> {
    let cause = |c: &Option<String>| c.as_ref().map(|c| format!(" ({c})")).unwrap_or_default();
    Some(match event {
        EpisodeEvent::StepSkipped { step, reason } => format!("step {step}: skipped ({reason})"),
        EpisodeEvent::SelectionWrong { step, role, why } => format!("step {step}: selection of {role} is wrong: {why}"),
        EpisodeEvent::Notice(text) => text.clone(),
        EpisodeEvent::Logged(Entry::PlannerAnswer { step, answer, .. }) => {
            format!("step {step}: planner {planner}: {}", answer.raw)
        }
        EpisodeEvent::Logged(Entry::SkillResult { step, result }) => format!(
            "step {step}: skill {:?}{} after {} chunks",
            result.outcome,
            result.cause.map(|c| format!(" ({})", c.as_str())).unwrap_or_default(),
            result.chunks
        ),
        EpisodeEvent::Logged(Entry::StepOutcome { step, completed: true, .. }) => format!("step {step}: completed"),
        EpisodeEvent::Logged(Entry::StepOutcome { step, completed: false, cause: c, .. }) => {
            format!("step {step}: not completed{}", cause(c))
        }
        _ => return None,
    })
}

/// Discards the trace.
#[derive(Debug)]
pub struct NoTrace;

impl Trace for NoTrace {
    fn line(&mut self, _text: &str) {}
}

fn cause_of(f: FailureCause) -> StepCause {
    match f {
        FailureCause::TargetNotGrounded => StepCause::TargetNotGrounded,
        FailureCause::Unreachable => StepCause::Unreachable,
        FailureCause::GraspMissed => StepCause::GraspMissed,
        FailureCause::Slipped => StepCause::Slipped,
        FailureCause::Dropped => StepCause::Dropped,
        FailureCause::Collision => StepCause::Collision,
        FailureCause::Timeout => StepCause::Timeout,
        FailureCause::Cancelled | FailureCause::Internal => StepCause::Internal,
    }
}

/// A skill's failure that says what it saw, not what happened on the table.
fn is_symptom(f: FailureCause) -> bool {
    matches!(
        f,
        FailureCause::Unreachable
            | FailureCause::TargetNotGrounded
            | FailureCause::Timeout
            | FailureCause::Dropped
            | FailureCause::Internal
    )
}

/// A cause the evaluator read from the state of the table.
fn is_mechanism(c: StepCause) -> bool {
    matches!(c, StepCause::DroppedOutside | StepCause::Toppled | StepCause::Knocked)
}

async fn apply_events(
    c: &mut Components,
    trial: &Trial,
    episode: &str,
    when: &EventTime,
    stream: &mut EpisodeStream<'_>,
    at: &str,
) -> Result<(), EpisodeError> {
    for (index, e) in trial.events.iter().enumerate().filter(|(_, e)| &e.when == when) {
        let event_at = crate::evaluator::EventAt { trial, episode, index, event: &e.event };
        c.evaluator.perform(&c.world, &event_at).await.map_err(|e| EpisodeError::Evaluator(e.to_string()))?;
        stream.log(Entry::Event { event: e.event.clone(), at: at.into() });
    }
    Ok(())
}

/// Runs one episode of `trial`.
pub async fn run_episode(trial: &Trial, c: &mut Components, trace: &mut dyn Trace) -> Result<EpisodeRun, EpisodeError> {
    let episode_id = crate::episode::episode_id(&trial.task, trial.variant, trial.trial);
    let mut stream = EpisodeStream::new(EpisodeMemory::new(&episode_id, gam_memory::MemoryConfig::default()));
    let mut recording = false;
    if let Some(start) = &c.recording {
        if let Some(sink) = start(&episode_id).map_err(EpisodeError::Recording)? {
            stream.subscribe(sink);
            recording = true;
        }
    }
    stream.subscribe(Box::new(TraceLines { trace: &mut *trace, planner: c.planner.name() }));
    let mut scored = Scored::default();
    let result = match run_episode_in(trial, c, &episode_id, &mut stream, &mut scored).await {
        Err(e) if world_lost(&c.world, &e).await => {
            stream.emit(EpisodeEvent::Notice(format!("the world is lost: {e}")));
            Ok(scored.lost_line(trial, c, StepCause::WorldLost))
        }
        other => other,
    };
    // The recording is finished whatever happened, so that what was logged is kept.
    let (mut memory, reports) = stream.finish();
    if let Some(done) = reports.into_iter().next().filter(|_| recording) {
        match done {
            Ok(report) => {
                if let Some(e) = &report.first_error {
                    memory.note(format!("recording: {} log calls failed, the first: {e}", report.failed_writes));
                }
            }
            Err(e) => {
                trace.line(&format!("recording: {e}"));
                memory.note(format!("recording: {e}"));
            }
        }
    }
    let line = result?;
    Ok(EpisodeRun { line, memory })
}

/// How long the executor waits for a component's liveliness token after a failed
/// request before it takes the component as lost.
const ALIVE_PROBE: Duration = Duration::from_secs(1);

/// Whether `error` ended the episode because the world is gone: it did not answer in
/// time, or its liveliness token is no longer there.
async fn world_lost(world: &WorldClient, error: &EpisodeError) -> bool {
    match error {
        EpisodeError::World(bus::BusError::NoReply { .. } | bus::BusError::NotAlive { .. }) => true,
        EpisodeError::Recording(_) => false,
        _ => world.wait_alive(ALIVE_PROBE).await.is_err(),
    }
}

/// What an episode has scored so far: enough to write its line when a component is
/// lost mid-way.
#[derive(Debug, Default)]
struct Scored {
    lines: Vec<StepLine>,
    /// Skill goals sent for the step in progress.
    attempts: u32,
    /// The last simulated time the world told.
    stamp_s: f64,
}

impl Scored {
    /// The episode's line when `cause` ended it: the scored steps as they are, the step
    /// in progress with `cause`, every later one skipped.
    fn lost_line(mut self, trial: &Trial, c: &Components, cause: StepCause) -> EpisodeLine {
        let all: Vec<String> =
            trial.steps.iter().flat_map(|s| (0..s.scored_count()).map(|k| scored_id(s, k))).collect();
        for (k, id) in all.into_iter().skip(self.lines.len()).enumerate() {
            let (cause, attempts) = if k == 0 { (cause, self.attempts) } else { (StepCause::Skipped, 0) };
            self.lines.push(StepLine { id, completed: false, cause: Some(cause), attempts, placement: None });
        }
        episode_line(trial, c, self.lines, self.stamp_s)
    }
}

fn episode_line(trial: &Trial, c: &Components, steps: Vec<StepLine>, sim_time_s: f64) -> EpisodeLine {
    EpisodeLine {
        v: EPISODE_LINE_VERSION,
        task: trial.task.clone(),
        variant: trial.variant,
        trial: trial.trial,
        seed: trial.seed,
        planner: c.planner.name(),
        grounder: c.grounder_name.clone(),
        world: c.world_kind.clone(),
        tracker: c.tracker.clone(),
        steps,
        sim_time_s,
        record: None,
    }
}

async fn run_episode_in(
    trial: &Trial,
    c: &mut Components,
    episode_id: &str,
    stream: &mut EpisodeStream<'_>,
    scored: &mut Scored,
) -> Result<EpisodeLine, EpisodeError> {
    let episode_id = episode_id.to_owned();
    // A world that cannot reset itself (a real robot) has the scene set up by the
    // evaluator: a person shown the layout.
    if c.info.serves(optional_keys::SIM_RESET) {
        c.world.reset(&trial.scene, trial.seed).await?;
    } else {
        c.evaluator.set_up(&c.world, trial, &episode_id).await.map_err(|e| EpisodeError::Evaluator(e.to_string()))?;
    }
    let start_state = c.world.state().await?;
    scored.stamp_s = start_state.stamp_s;
    stream.emit(EpisodeEvent::State(start_state.clone()));
    let with_instance = wants_instance_ids(c);
    let frame = c.world.frame(with_instance).await?;
    stream.emit(EpisodeEvent::Keyframe {
        label: gam_memory::labels::START.into(),
        step: None,
        frame,
        state: start_state,
    });
    c.evaluator.begin_episode(&c.world).await.map_err(|e| EpisodeError::Evaluator(e.to_string()))?;
    if let Err(e) = c.planner.begin_episode(&gam_planners::EpisodeInfo { id: episode_id.clone() }).await {
        stream.emit(EpisodeEvent::Notice(format!("planner: {e}")));
    }
    apply_events(c, trial, &episode_id, &EventTime::AfterStart, stream, "start").await?;
    let objects = trial.object_descriptions();
    let mut done_steps: Vec<(String, bool)> = Vec::new();
    let mut aborted = false;
    for step in &trial.steps {
        let deps_ok = step.depends_on.iter().all(|d| done_steps.iter().any(|(id, ok)| id == d && *ok));
        if aborted || !deps_ok {
            for k in 0..step.scored_count() {
                scored.lines.push(StepLine {
                    id: scored_id(step, k),
                    completed: false,
                    cause: Some(StepCause::Skipped),
                    attempts: 0,
                    placement: None,
                });
            }
            stream.emit(EpisodeEvent::StepSkipped {
                step: step.id.clone(),
                reason: if aborted { "episode aborted" } else { "a dependency failed" }.into(),
            });
            done_steps.push((step.id.clone(), false));
            continue;
        }
        let before = format!("before:{}", step.id);
        apply_events(c, trial, &episode_id, &EventTime::BeforeStep(step.id.clone()), stream, &before).await?;
        let mut all_ok = true;
        let mut planner_said_none = false;
        let mut achieved_before = 0;
        for k in 0..step.scored_count() {
            let id = scored_id(step, k);
            let at = Iteration { index: k, achieved_before };
            let (completed, cause, attempts) = if planner_said_none {
                // "Until none": later iterations are scored by the truth alone.
                let v = c
                    .evaluator
                    .score(&c.world, trial, step, at)
                    .await
                    .map_err(|e| EpisodeError::Evaluator(e.to_string()))?;
                log_label(stream, &id, v.label.as_ref());
                (v.completed, v.cause.or(Some(StepCause::PlannerNone)), 0)
            } else {
                scored.attempts = 0;
                let r =
                    run_step(StepAt { trial, step, id: &id, at }, c, stream, &objects, &mut scored.attempts).await?;
                if r.1 == Some(StepCause::PlannerNone) && step.repeat_max.is_some() {
                    planner_said_none = true;
                }
                r
            };
            let completed = completed && cause.is_none();
            achieved_before += u32::from(completed);
            stream.log(Entry::StepOutcome {
                step: id.clone(),
                completed,
                cause: cause.map(|c| c.as_str().to_owned()),
                attempts,
            });
            let state = c.world.state().await?;
            scored.stamp_s = state.stamp_s;
            let frame = c.world.frame(with_instance).await?;
            stream.emit(EpisodeEvent::Keyframe {
                label: gam_memory::labels::step_end(&id),
                step: Some(step.id.clone()),
                frame,
                state,
            });
            all_ok &= completed;
            let placement = if attempts > 0 {
                c.evaluator
                    .placement(&c.world, trial, step)
                    .await
                    .map_err(|e| EpisodeError::Evaluator(e.to_string()))?
            } else {
                None
            };
            scored.lines.push(StepLine {
                id,
                completed,
                cause: if completed { None } else { cause.or(Some(StepCause::NotAchieved)) },
                attempts,
                placement,
            });
            if matches!(cause, Some(StepCause::Lost | StepCause::SkillLost)) {
                aborted = true;
            }
        }
        if !all_ok && step.on_failure == OnFailure::Abort {
            aborted = true;
        }
        done_steps.push((step.id.clone(), all_ok));
    }
    let sim_time_s = c.world.state().await?.stamp_s;
    Ok(episode_line(trial, c, std::mem::take(&mut scored.lines), sim_time_s))
}

/// Whether frames must carry instance ids: for a simulator-only planner, or for the
/// evaluator's judgement of selections (the planner then gets them stripped).
fn wants_instance_ids(c: &Components) -> bool {
    c.planner.needs_instance_ids() || c.evaluator.judges_selections()
}

/// The frame as a planner may see it: without instance ids unless it needs them.
fn planner_view(
    frame: &gam_core::wire::Frame,
    needs_instance_ids: bool,
) -> std::borrow::Cow<'_, gam_core::wire::Frame> {
    if needs_instance_ids || frame.instance.is_none() {
        std::borrow::Cow::Borrowed(frame)
    } else {
        let mut f = frame.clone();
        f.instance = None;
        std::borrow::Cow::Owned(f)
    }
}

/// Moves the arm to the observation pose (the Panda's ready pose, gripper open) so that
/// it does not hide the table from the camera when the planner looks, as a robot
/// retreats before a new selection. Joint-space path at half the velocity limits.
async fn observe_pose(c: &mut Components) -> Result<(), EpisodeError> {
    let state = c.world.state().await?;
    let robot = &c.robot;
    let target = gam_core::robot::PANDA_READY_Q;
    let far = state.q_rad.iter().zip(&target).any(|(a, b)| (a - b).abs() > 1e-3);
    if !far && state.gripper_width_m >= robot.max_gripper_width_m() - 1e-3 {
        return Ok(());
    }
    let open = robot.max_gripper_width_m();
    let period = c.control_period_s;
    let path = robot.joint_path(&state.q_rad, &target, period, 0.5);
    let targets: Vec<gam_core::wire::ActionTarget> =
        path.into_iter().map(|q| gam_core::wire::ActionTarget { q_rad: q, gripper_width_m: open }).collect();
    for chunk in targets.chunks(16) {
        c.world.execute(chunk).await?;
    }
    Ok(())
}

/// Records a person's label of step `id`, if there is one.
fn log_label(stream: &mut EpisodeStream<'_>, id: &str, label: Option<&crate::evaluator::Label>) {
    if let Some(l) = label {
        stream.log(Entry::OperatorLabel {
            step: id.into(),
            completed: l.completed,
            cause: l.cause.map(|c| c.as_str().to_owned()),
            note: l.note.clone(),
            who: l.who.clone(),
            at_unix_s: l.at_unix_s,
        });
    }
}

fn scored_id(step: &Step, k: u32) -> String {
    match step.repeat_max {
        Some(_) => format!("{}#{}", step.id, k + 1),
        None => step.id.clone(),
    }
}

/// One scored step: select, reinit, skill (with retries), evaluate.
/// The scored step `run_step` runs: iteration `at` of `step` of `trial`, scored as `id`.
struct StepAt<'a> {
    trial: &'a Trial,
    step: &'a Step,
    id: &'a str,
    at: Iteration,
}

async fn run_step(
    at: StepAt<'_>,
    c: &mut Components,
    stream: &mut EpisodeStream<'_>,
    objects: &[ObjectDescription],
    sent: &mut u32,
) -> Result<(bool, Option<StepCause>, u32), EpisodeError> {
    let StepAt { trial, step, id, at } = at;
    let mut attempts = 0;
    let mut last_cause = None;
    while attempts < step.attempts {
        attempts += 1;
        *sent = attempts;
        stream.emit(EpisodeEvent::StepStarted {
            step: id.into(),
            attempt: attempts,
            operation: step.operation.clone(),
        });
        observe_pose(c).await?;
        c.evaluator.begin_attempt(&c.world).await.map_err(|e| EpisodeError::Evaluator(e.to_string()))?;
        let frame = c.world.frame(wants_instance_ids(c)).await?;
        if stream.wants_frames() {
            stream.emit(EpisodeEvent::Frame { frame: Arc::new(frame.clone()), with_depth: true });
        }
        let memory = stream.memory();
        let context: Vec<gam_memory::Keyframe> = match step.context {
            Context::None => Vec::new(),
            Context::FirstKeyframe => memory.first_keyframe().into_iter().cloned().collect(),
            Context::Recent => memory.last_keyframes(3).into_iter().cloned().collect(),
        };
        let needs = c.planner.needs_instance_ids();
        let frame_view = planner_view(&frame, needs);
        let context_views: Vec<_> = context.iter().map(|k| planner_view(&k.frame, needs)).collect();
        let request = SelectRequest {
            step: id,
            instruction: &trial.instruction,
            queries: &step.targets,
            frame: &frame_view,
            context: context
                .iter()
                .zip(&context_views)
                .map(|(k, f)| ContextFrame { label: &k.label, stamp_s: k.stamp_s, frame: f })
                .collect(),
            objects,
        };
        let recorded = PlannerRequestRecord {
            context: context.iter().map(|k| ContextRef { keyframe: k.index, label: k.label.clone() }).collect(),
            frame_seq: frame.header.seq,
            queries: step.targets.clone(),
        };
        stream.log(Entry::PlannerRequest { step: id.into(), request: recorded });
        let t = Instant::now();
        let selected = c.planner.select(&request).await;
        for exchange in c.planner.take_transcript() {
            let latency_ms = exchange.get("latency_ms").and_then(serde_json::Value::as_f64);
            stream.log(Entry::PlannerExchange { step: id.into(), exchange, latency_ms });
        }
        let answer: SelectAnswer = match selected {
            Ok(a) => a,
            Err(e) => {
                stream.note(format!("planner failed on {id}: {e}"));
                last_cause = Some(match e {
                    gam_planners::PlannerError::Unusable { .. } => StepCause::PlannerUnusable,
                    gam_planners::PlannerError::Unavailable { .. } => StepCause::PlannerUnavailable,
                    _ => StepCause::PlannerFailed,
                });
                continue;
            }
        };
        stream.log(Entry::PlannerAnswer {
            step: id.into(),
            answer: answer.clone(),
            latency_ms: t.elapsed().as_secs_f64() * 1e3,
        });
        if answer.selections.iter().any(|s| s.none || s.points.is_empty()) {
            return Ok((false, Some(StepCause::PlannerNone), attempts));
        }
        // The evaluator's judgement of the selection (sim only), kept for blame.
        let mut wrong: Option<String> = None;
        match c.evaluator.judge_selection(&c.world, &frame, &step.targets, &answer).await {
            Ok(verdicts) => {
                for (role, verdict) in verdicts {
                    if let Some(why) = verdict {
                        wrong.get_or_insert(format!("{role}: {why}"));
                        stream.emit(EpisodeEvent::SelectionWrong { step: id.into(), role, why });
                    }
                }
            }
            Err(e) => stream.note(format!("selection check on {id} failed: {e}")),
        }
        // Reinitialise the skill's tracker with the selected points.
        let points: Vec<LabelledPoint> = answer
            .selections
            .iter()
            .flat_map(|s| s.points.iter().map(|p| LabelledPoint::new(s.role.clone(), p.x_px, p.y_px)))
            .collect();
        let reinit = TrackerReinit {
            v: PROTOCOL_VERSION,
            frame: FrameRef { camera: frame.header.camera.clone(), seq: Some(frame.header.seq) },
            points: points.clone(),
        };
        let key = c.world.keys().tracker_reinit(&c.tracker);
        // The tracker is asked within the same request timeout as the world.
        let timeout = c.world.timeout();
        match bus::query_json::<_, TrackerAck>(c.world.session(), &key, &reinit, timeout).await {
            Ok(ack) => stream.log(Entry::TrackerReinit {
                step: id.into(),
                tracker: ack.tracker,
                points,
                frame_seq: ack.frame_seq,
            }),
            Err(e) => {
                stream.note(format!("tracker reinit failed on {id}: {e}"));
                let cause = match e {
                    // The skill's own tracker goes with the skill.
                    bus::BusError::NoReply { .. } if c.skill.wait_alive(ALIVE_PROBE).await.is_err() => {
                        StepCause::SkillLost
                    }
                    bus::BusError::NoReply { .. } => StepCause::Lost,
                    _ => StepCause::Internal,
                };
                return Ok((false, Some(cause), attempts));
            }
        }
        let goal = SkillGoal {
            v: PROTOCOL_VERSION,
            goal_id: format!("{}-{id}-{attempts}", stream.memory().episode_id()),
            operation: step.operation.clone(),
            targets: answer
                .selections
                .iter()
                .map(|s| SkillTarget {
                    role: s.role.clone(),
                    label: step.targets.iter().find(|q| q.role == s.role).map(|q| q.text.clone()).unwrap_or_default(),
                    frame: FrameRef { camera: frame.header.camera.clone(), seq: Some(frame.header.seq) },
                    points: s.points.clone(),
                    box_2d: None,
                })
                .collect(),
            limits: SkillLimits { max_chunks: 60, max_duration_s: step.time_limit_s },
            preempt: false,
            report_clouds: stream.wants_frames(),
        };
        stream.log(Entry::SkillGoal { step: id.into(), goal: goal.clone() });
        let mut unseen_roles: Vec<String> = Vec::new();
        let result = match c.skill.send(&goal).await {
            Ok(mut handle) => loop {
                match handle.next().await {
                    Ok(GoalEvent::Feedback(f)) => {
                        unseen_roles = f
                            .prompts
                            .iter()
                            .filter(|p| !p.visible && !f.prompts.iter().any(|q| q.role == p.role && q.visible))
                            .map(|p| p.role.clone())
                            .collect();
                        stream.emit(EpisodeEvent::State(f.state.clone()));
                        stream.log(Entry::SkillFeedback { step: id.into(), feedback: f });
                        if stream.wants_frames() {
                            // The frame after the chunk (the world renders it once per
                            // chunk; the skill's next query gets the same one).
                            match c.world.frame(false).await {
                                Ok(frame) => {
                                    stream.emit(EpisodeEvent::Frame { frame: Arc::new(frame), with_depth: false })
                                }
                                Err(e) => tracing::debug!(error = %e, "no frame for the recording"),
                            }
                        }
                    }
                    Ok(GoalEvent::Result(r)) => break Ok(r),
                    Err(e) => break Err(e),
                }
            },
            Err(e) => Err(e),
        };
        let result = match result {
            Ok(r) => r,
            Err(e @ SkillError::Lost { .. }) => {
                stream.note(format!("on {id}: {e}"));
                return Ok((false, Some(StepCause::SkillLost), attempts));
            }
            Err(e) => {
                stream.note(format!("skill goal failed on {id}: {e}"));
                last_cause = Some(StepCause::Internal);
                continue;
            }
        };
        stream.log(Entry::SkillResult { step: id.into(), result: result.clone() });
        let verdict =
            c.evaluator.score(&c.world, trial, step, at).await.map_err(|e| EpisodeError::Evaluator(e.to_string()))?;
        log_label(stream, id, verdict.label.as_ref());
        if verdict.completed {
            return Ok((true, None, attempts));
        }
        let eval_cause = verdict.cause;
        last_cause = Some(match (result.outcome, result.cause) {
            // A person who saw the step says why it failed.
            _ if verdict.label.is_some() && eval_cause.is_some() => eval_cause.unwrap_or(StepCause::NotAchieved),
            // A wrong selection explains whatever followed from it.
            _ if wrong.is_some() => StepCause::PlannerWrong,
            (Outcome::Succeeded, _) => eval_cause.unwrap_or(StepCause::NotAchieved),
            // "Slipped out" while the truth has it in the gripper: the skill's tracked
            // points had moved to something else.
            (_, Some(FailureCause::Slipped)) if verdict.still_held => StepCause::TrackerLost,
            // What the truth shows happened on the table explains a skill that ended on a
            // symptom of it (a target now out of reach or out of sight, time run out).
            (_, Some(f)) if is_symptom(f) && eval_cause.is_some_and(is_mechanism) => {
                eval_cause.unwrap_or(StepCause::Internal)
            }
            // Not grounded because the tracker no longer saw the target's points.
            (_, Some(FailureCause::TargetNotGrounded)) if !unseen_roles.is_empty() => StepCause::TrackerLost,
            (_, Some(f)) => cause_of(f),
            _ => StepCause::Internal,
        });
    }
    Ok((false, last_cause, attempts))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use gam_core::skill_wire::SkillResult;

    use super::*;

    /// Collects the lines.
    #[derive(Debug, Default)]
    struct Lines(Vec<String>);

    impl Trace for Lines {
        fn line(&mut self, text: &str) {
            self.0.push(text.to_owned());
        }
    }

    #[test]
    fn the_trace_is_a_subscriber_that_prints_what_gam_run_shows() {
        let mut lines = Lines::default();
        let mut stream = EpisodeStream::new(EpisodeMemory::new("ep", gam_memory::MemoryConfig::default()));
        stream.subscribe(Box::new(TraceLines { trace: &mut lines, planner: "vision".into() }));
        stream.emit(EpisodeEvent::Notice("planner: not ready".into()));
        stream.emit(EpisodeEvent::StepStarted { step: "a".into(), attempt: 1, operation: "pick".into() });
        stream.log(Entry::PlannerAnswer {
            step: "a".into(),
            answer: SelectAnswer { selections: Vec::new(), raw: "<points/>".into() },
            latency_ms: 3.0,
        });
        stream.emit(EpisodeEvent::SelectionWrong { step: "a".into(), role: "object".into(), why: "a bowl".into() });
        stream.log(Entry::SkillResult {
            step: "a".into(),
            result: SkillResult::failed("g", FailureCause::GraspMissed, "empty", 4, 1.0),
        });
        stream.log(Entry::StepOutcome {
            step: "a".into(),
            completed: false,
            cause: Some("planner-wrong".into()),
            attempts: 1,
        });
        stream.emit(EpisodeEvent::StepSkipped { step: "b".into(), reason: "a dependency failed".into() });
        stream.log(Entry::StepOutcome { step: "c".into(), completed: true, cause: None, attempts: 2 });
        let (memory, _) = stream.finish();
        assert_eq!(
            lines.0,
            [
                "planner: not ready",
                "step a: planner vision: <points/>",
                "step a: selection of object is wrong: a bowl",
                "step a: skill Failed (grasp-missed) after 4 chunks",
                "step a: not completed (planner-wrong)",
                "step b: skipped (a dependency failed)",
                "step c: completed",
            ]
        );
        // The memory logged what is its own; notices and step starts are not.
        let kinds: Vec<&str> = memory.entries().iter().map(|e| e.entry.kind()).collect();
        assert_eq!(kinds, ["planner_answer", "note", "skill_result", "step_outcome", "step_outcome"]);
    }
}
