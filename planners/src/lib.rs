//! gam-planners: the [`Planner`] trait the orchestrator asks at every sub-task
//! transition, the [`Registry`] that maps a name on the command line to an
//! implementation (users add their own), and the built-in planners:
//!
//! - `oracle`: answers from the world's truth queryable: it points at the visible part of
//!   the target in the current frame and answers memory queries from the poses it saw at
//!   the start of the episode. It exists to measure the rest of the pipeline with perfect
//!   selection; it needs a simulator.
//! - `replay=DIR`: replays the selections recorded in an earlier run's episode records
//!   (`DIR/episodes/<id>/episode.json`), so an episode can be re-run exactly.
//! - `amnesic`: the oracle without memory: it answers memory queries from what it sees
//!   now, as a planner that ignores the episode history would. Memory tasks expose it.
//! - `molmo2=URL` or `molmo2=FILE.toml`: Molmo2 served behind an OpenAI-compatible
//!   chat-completions API (vLLM), [`molmo2::Molmo2Planner`].
//! - `zenoh=KEY`: a planner served over zenoh, in any language ([`remote`], PROTOCOL.md
//!   "Planner"); [`remote::PlannerServer`] serves any of these on the bus.
//! - `vision`: answers from pixels only ([`vision`]): the current frame's RGB and depth,
//!   the context frames from memory and the object descriptions; it never reads instance
//!   ids and gets no handle to the world's truth.
//!
//! [`molmo2`] reads Molmo2's pointing answers (`<points coords=..>`, `<tracks ..>`, the
//! Molmo 1 forms) into points on the current frame.

pub mod molmo2;
pub mod remote;
pub mod vision;

use std::collections::BTreeMap;

use gam_core::plugin::{Arg, PluginError, Registry as PluginRegistry};

use async_trait::async_trait;
use gam_bus::world::WorldClient;
use gam_core::planner_wire::{ObjectDescription, QueryForm, SelectAnswer, Selection, TargetQuery};
use gam_core::wire::{Frame, ObjectKind, ObjectTruth};
use gam_core::PixelPoint;

/// A frame the planner gets from episode memory.
#[derive(Debug, Clone, Copy)]
pub struct ContextFrame<'a> {
    /// What the frame is ("start", "step:red_block:end").
    pub label: &'a str,
    /// When it was taken (simulated or robot time).
    pub stamp_s: f64,
    pub frame: &'a Frame,
}

/// One selection request: a step's target queries on the current frame, with the context
/// frames the step asks memory for.
#[derive(Debug, Clone)]
pub struct SelectRequest<'a> {
    pub step: &'a str,
    pub instruction: &'a str,
    pub queries: &'a [TargetQuery],
    pub frame: &'a Frame,
    pub context: Vec<ContextFrame<'a>>,
    pub objects: &'a [ObjectDescription],
}

/// What went wrong selecting.
#[derive(Debug, thiserror::Error)]
pub enum PlannerError {
    #[error("planner `{planner}`: {message}")]
    Failed { planner: String, message: String },
    /// The planner answered, but with no usable target after asking again (the step's
    /// cause `planner-unusable`).
    #[error("planner `{planner}`: no usable answer: {message}")]
    Unusable { planner: String, message: String },
    /// The planner's server is taken as down and the request was not sent (the step's
    /// cause `planner-unavailable`).
    #[error("planner `{planner}`: unavailable: {message}")]
    Unavailable { planner: String, message: String },
    /// A `--planner` spec the registry cannot build (unknown name, missing argument).
    #[error(transparent)]
    Spec(#[from] PluginError),
}

/// A target selector.
#[async_trait]
pub trait Planner: Send {
    fn name(&self) -> String;
    /// Whether the frames it gets must carry instance ids (simulator-only planners).
    fn needs_instance_ids(&self) -> bool {
        false
    }
    /// Called once after the episode's start keyframe, before any event.
    async fn begin_episode(&mut self, episode: &EpisodeInfo) -> Result<(), PlannerError> {
        let _ = episode;
        Ok(())
    }
    async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError>;
    /// What the planner exchanged with a model since the last call (requests without
    /// image bytes, answers, latencies), for the episode record; the executor takes it
    /// after every `select`, whether it succeeded or not.
    fn take_transcript(&mut self) -> Vec<serde_json::Value> {
        Vec::new()
    }
}

/// Another planner's answers after a fixed delay per selection: a stand-in for a remote
/// model's latency (`gam serve planner --delay-ms`, `gam bench eval-scaling`). Its name is
/// the inner planner's.
pub struct Delayed {
    inner: Box<dyn Planner>,
    delay: std::time::Duration,
}

impl std::fmt::Debug for Delayed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Delayed").field("inner", &self.inner.name()).field("delay", &self.delay).finish()
    }
}

impl Delayed {
    /// `inner`, answering each selection `delay` after it was asked.
    pub fn new(inner: Box<dyn Planner>, delay: std::time::Duration) -> Self {
        Self { inner, delay }
    }
}

#[async_trait]
impl Planner for Delayed {
    fn name(&self) -> String {
        self.inner.name()
    }

    fn needs_instance_ids(&self) -> bool {
        self.inner.needs_instance_ids()
    }

    async fn begin_episode(&mut self, episode: &EpisodeInfo) -> Result<(), PlannerError> {
        self.inner.begin_episode(episode).await
    }

    async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
        let until = tokio::time::Instant::now() + self.delay;
        let answer = self.inner.select(request).await;
        tokio::time::sleep_until(until).await;
        answer
    }

    fn take_transcript(&mut self) -> Vec<serde_json::Value> {
        self.inner.take_transcript()
    }
}

/// Which episode is starting.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeInfo {
    /// `<task>_<variant>_<trial:03>`, the name of its record directory.
    pub id: String,
}

/// What planner constructors may use.
#[derive(Debug, Clone)]
pub struct PlannerEnv {
    /// The world (robot) client; its `sim/truth` is there only in simulation.
    pub world: WorldClient,
}

/// Maps `--planner NAME[=ARG]` to planners (the one plug-in pattern,
/// `gam_core::plugin::Registry`); users add their own with `register`.
pub type Registry = PluginRegistry<Box<dyn Planner>, PlannerEnv, PlannerError>;

/// The built-in planners.
pub fn builtin() -> Registry {
    let mut r = Registry::new("planner");
    r.register("oracle", Arg::None, "the world's truth, with memory (simulator only)", |env, _| {
        Ok(Box::new(OraclePlanner::new(env.world.clone(), true)))
    });
    r.register("amnesic", Arg::None, "the oracle without memory: memory queries answered from now", |env, _| {
        Ok(Box::new(OraclePlanner::new(env.world.clone(), false)))
    });
    r.register("vision", Arg::None, "pixels and depth only, context frames from memory (the default)", |_, _| {
        Ok(Box::new(vision::VisionPlanner::new()))
    });
    r.register("molmo2", Arg::Required("URL|FILE.toml"), "Molmo2 behind an OpenAI chat-completions API", |_, arg| {
        Ok(Box::new(molmo2::Molmo2Planner::from_arg(arg)?))
    });
    r.register("zenoh", Arg::Required("NAME|KEY"), "a planner served over zenoh (<ns>/planner/NAME)", |env, arg| {
        Ok(Box::new(remote::ZenohPlanner::from_arg(env, arg)?))
    });
    r.register("replay", Arg::Required("DIR"), "the selections recorded in an earlier run directory", |_, arg| {
        let dir = arg.unwrap_or_default();
        Ok(Box::new(ReplayPlanner::from_run_dir(std::path::Path::new(dir))?))
    });
    r
}

/// The visible pixel of an instance nearest to its mask's centroid.
pub fn visible_point(frame: &Frame, instance_id: u16) -> Option<PixelPoint> {
    let inst = frame.instance.as_ref()?;
    inst.visible_pixel(instance_id).map(|(c, r)| PixelPoint::new(f64::from(c), f64::from(r)))
}

/// Selects from simulator truth (see the crate docs).
#[derive(Debug)]
pub struct OraclePlanner {
    world: WorldClient,
    remembers: bool,
    start: Vec<ObjectTruth>,
}

impl OraclePlanner {
    /// With `remembers` false it forgets the start of the episode (the `amnesic` planner).
    pub fn new(world: WorldClient, remembers: bool) -> Self {
        Self { world, remembers, start: Vec::new() }
    }

    fn err(&self, message: impl Into<String>) -> PlannerError {
        PlannerError::Failed { planner: self.name(), message: message.into() }
    }
}

fn xy(o: &ObjectTruth) -> [f64; 2] {
    gam_scenarios::meaning::xy_of(o)
}

fn project_xy(frame: &Frame, p: [f64; 2]) -> Option<PixelPoint> {
    let (px, _) = frame.camera().project_base(&gam_core::nalgebra::Point3::new(p[0], p[1], 0.0))?;
    px.is_inside(frame.rgb.width_px, frame.rgb.height_px).then_some(px)
}

#[async_trait]
impl Planner for OraclePlanner {
    fn name(&self) -> String {
        if self.remembers {
            "oracle".into()
        } else {
            "amnesic".into()
        }
    }

    fn needs_instance_ids(&self) -> bool {
        true
    }

    async fn begin_episode(&mut self, _episode: &EpisodeInfo) -> Result<(), PlannerError> {
        let truth = self.world.truth(&[]).await.map_err(|e| self.err(format!("the world's truth: {e}")))?;
        self.start = truth.objects;
        Ok(())
    }

    async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
        if request.frame.instance.is_none() {
            return Err(self.err("the frame has no instance ids"));
        }
        let now = self.world.truth(&[]).await.map_err(|e| self.err(format!("the world's truth: {e}")))?.objects;
        let find = |list: &[ObjectTruth], id: &str| list.iter().find(|o| o.id == id).cloned();
        let mut selections = Vec::new();
        let mut raw = Vec::new();
        for q in request.queries {
            let referent = || q.referent.clone().ok_or_else(|| self.err(format!("query `{}` has no referent", q.text)));
            let point = match q.form {
                QueryForm::Object => find(&now, &referent()?).and_then(|o| visible_point(request.frame, o.instance_id)),
                QueryForm::CoveringCup => {
                    let block = referent()?;
                    // Where the block was (memory), or where it is now (no memory: the
                    // planner can only see the cups, and picks the first one).
                    let at = if self.remembers { find(&self.start, &block).map(|o| xy(&o)) } else { None };
                    let cups: Vec<&ObjectTruth> = now.iter().filter(|o| o.kind == ObjectKind::Cup && !o.held).collect();
                    let cup = match at {
                        Some(p) => cups
                            .iter()
                            .filter(|c| (xy(c)[0] - p[0]).hypot(xy(c)[1] - p[1]) < 0.5 * c.size_m[0])
                            .min_by(|a, b| {
                                let da = (xy(a)[0] - p[0]).hypot(xy(a)[1] - p[1]);
                                let db = (xy(b)[0] - p[0]).hypot(xy(b)[1] - p[1]);
                                da.total_cmp(&db)
                            })
                            .copied(),
                        None => cups
                            .iter()
                            .filter(|c| visible_point(request.frame, c.instance_id).is_some())
                            .min_by(|a, b| a.id.cmp(&b.id))
                            .copied(),
                    };
                    cup.and_then(|c| visible_point(request.frame, c.instance_id))
                }
                QueryForm::StartPosition => {
                    let id = referent()?;
                    let source = if self.remembers { &self.start } else { &now };
                    find(source, &id).and_then(|o| project_xy(request.frame, xy(&o)))
                }
                QueryForm::AnyRemaining => q
                    .candidates
                    .iter()
                    .filter_map(|id| find(&now, id))
                    .filter(|o| gam_scenarios::meaning::is_remaining(&now, o))
                    .find_map(|o| visible_point(request.frame, o.instance_id)),
                QueryForm::FreeSpot => q.position_m.and_then(|p| project_xy(request.frame, p)),
            };
            match point {
                Some(p) => {
                    raw.push(format!("{}: ({:.0}, {:.0})", q.role, p.x_px, p.y_px));
                    selections.push(Selection { role: q.role.clone(), points: vec![p], none: false });
                }
                None => {
                    raw.push(format!("{}: none", q.role));
                    selections.push(Selection { role: q.role.clone(), points: Vec::new(), none: true });
                }
            }
        }
        Ok(SelectAnswer { selections, raw: raw.join("; ") })
    }
}

/// Replays recorded planner answers, episode by episode, in the order they were given.
#[derive(Debug)]
pub struct ReplayPlanner {
    dir: std::path::PathBuf,
    answers: BTreeMap<String, Vec<(String, SelectAnswer)>>,
    current: Vec<(String, SelectAnswer)>,
    next: usize,
}

impl ReplayPlanner {
    /// Reads every `episodes/*/episode.json` under a run directory.
    pub fn from_run_dir(dir: &std::path::Path) -> Result<Self, PlannerError> {
        let err = |message: String| PlannerError::Failed { planner: "replay".into(), message };
        let episodes = dir.join("episodes");
        let entries = std::fs::read_dir(&episodes).map_err(|e| err(format!("{}: {e}", episodes.display())))?;
        let mut answers = BTreeMap::new();
        for entry in entries.flatten() {
            if !entry.path().join(gam_memory::EPISODE_FILE).is_file() {
                continue;
            }
            let record = gam_memory::EpisodeRecord::read(&entry.path()).map_err(|e| err(e.to_string()))?;
            let list = record
                .entries()
                .filter_map(|e| match e {
                    gam_memory::Entry::PlannerAnswer { step, answer, .. } => Some((step.clone(), answer.clone())),
                    _ => None,
                })
                .collect();
            answers.insert(entry.file_name().to_string_lossy().into_owned(), list);
        }
        Ok(Self { dir: dir.to_path_buf(), answers, current: Vec::new(), next: 0 })
    }
}

#[async_trait]
impl Planner for ReplayPlanner {
    fn name(&self) -> String {
        "replay".into()
    }

    async fn begin_episode(&mut self, episode: &EpisodeInfo) -> Result<(), PlannerError> {
        self.current = self.answers.get(&episode.id).cloned().ok_or_else(|| PlannerError::Failed {
            planner: self.name(),
            message: format!("{} has no record of episode `{}`", self.dir.display(), episode.id),
        })?;
        self.next = 0;
        Ok(())
    }

    async fn select(&mut self, request: &SelectRequest<'_>) -> Result<SelectAnswer, PlannerError> {
        let Some((step, answer)) = self.current.get(self.next).cloned() else {
            return Err(PlannerError::Failed {
                planner: self.name(),
                message: format!("no recorded answer left for `{}`", request.step),
            });
        };
        if step != request.step {
            return Err(PlannerError::Failed {
                planner: self.name(),
                message: format!("the record answered `{step}` here, the episode asks for `{}`", request.step),
            });
        }
        self.next += 1;
        Ok(answer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gam_core::wire::FrameHeader;
    use gam_core::{DepthImage, InstanceImage, Intrinsics, Pose, Rgb8Image};

    fn frame_with(instance: InstanceImage) -> Frame {
        let (w, h) = (instance.width_px, instance.height_px);
        Frame {
            header: FrameHeader {
                v: gam_core::PROTOCOL_VERSION,
                camera: "front".into(),
                seq: 1,
                stamp_s: 0.0,
                intrinsics: Intrinsics::from_hfov(w, h, 1.0),
                T_base_camera: Pose::identity(),
            },
            rgb: Rgb8Image::filled(w, h, 0),
            depth: DepthImage::filled(w, h, 1.0),
            instance: Some(instance),
        }
    }

    #[test]
    fn visible_point_is_on_the_mask_near_its_centroid() {
        // An L-shaped mask: its centroid lies off the mask; the point must be on it.
        let mut inst = InstanceImage::filled(20, 20, 0);
        for x in 2..18 {
            let i = inst.index(x, 2);
            inst.data[i] = 11;
        }
        for y in 2..18 {
            let i = inst.index(2, y);
            inst.data[i] = 11;
        }
        let f = frame_with(inst);
        let p = visible_point(&f, 11).unwrap();
        let (c, r) = p.pixel(20, 20).unwrap();
        assert_eq!(f.instance.as_ref().unwrap().get(c, r), 11);
        assert!(visible_point(&f, 12).is_none(), "an instance without pixels has no point");
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn unknown_planners_list_the_known_ones() {
        let r = builtin();
        assert_eq!(r.names(), vec!["amnesic", "molmo2", "oracle", "replay", "vision", "zenoh"]);
        assert!(!r.contains("nope"));
        let session = gam_bus::open(&gam_bus::BusConfig::default()).await.unwrap();
        let world = WorldClient::new(session, gam_core::KeySpace::new("test/registry").unwrap(), "front");
        let env = PlannerEnv { world };
        let err = r.build("nope", &env).err().unwrap();
        assert_eq!(err.to_string(), "unknown planner `nope` (known: amnesic, molmo2, oracle, replay, vision, zenoh)");
        let err = r.build("replay", &env).err().unwrap();
        assert_eq!(err.to_string(), "planner `replay` needs an argument: replay=DIR");
    }

    #[test]
    fn replay_reads_answers_and_checks_the_step() {
        let dir = std::env::temp_dir().join(format!("gam-replay-{}", std::process::id()));
        let ep = dir.join("episodes/t_id_000");
        std::fs::create_dir_all(&ep).unwrap();
        let answer = SelectAnswer {
            selections: vec![Selection { role: "object".into(), points: vec![PixelPoint::new(3.0, 4.0)], none: false }],
            raw: "object: (3, 4)".into(),
        };
        let mut memory = gam_memory::EpisodeMemory::new("t/id/000", gam_memory::MemoryConfig::default());
        memory.record(gam_memory::Entry::PlannerAnswer { step: "a".into(), answer, latency_ms: 1.0 });
        memory.save(&ep).unwrap();
        let mut p = ReplayPlanner::from_run_dir(&dir).unwrap();
        let rt = tokio_free_block_on(p.begin_episode(&EpisodeInfo { id: "t_id_000".into() }));
        assert!(rt.is_ok());
        assert!(tokio_free_block_on(p.begin_episode(&EpisodeInfo { id: "other".into() })).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Polls a future that never waits (the replay planner's calls are synchronous inside).
    fn tokio_free_block_on<F: std::future::Future>(f: F) -> F::Output {
        let waker = std::task::Waker::noop();
        let mut cx = std::task::Context::from_waker(waker);
        let mut f = std::pin::pin!(f);
        loop {
            if let std::task::Poll::Ready(v) = f.as_mut().poll(&mut cx) {
                return v;
            }
        }
    }
}
