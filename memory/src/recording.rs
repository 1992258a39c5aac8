//! Episode recordings: the episode as the memory sees it, written as a rerun `.rrd` file
//! (rerun 0.36.3) and/or streamed to a running rerun viewer.
//!
//! A [`Recorder`] is a handle on a writer thread that owns the rerun
//! `RecordingStream`: the memory hands it every entry, keyframe, robot state and extra
//! camera frame it sees ([`crate::EpisodeMemory::attach_recorder`]), the thread turns
//! them into rerun archetypes, encodes images (JPEG for colour, 16-bit PNG in
//! millimetres for depth) and logs them. The episode's own thread only copies data into
//! a bounded channel, so the encoding runs beside the episode rather than inside it.
//!
//! # Timelines
//!
//! - `sim_time`: the robot's (simulated) clock, seconds (a duration timeline);
//! - `step`: 0 before the first step, then 1, 2, ... for each scored step in the order
//!   the episode reached them (`clear#1`, `clear#2` are two steps).
//!
//! # Entity paths
//!
//! All 3D data is in the robot base frame `world` (right-handed, z up).
//!
//! | Path | Archetype | When |
//! |---|---|---|
//! | `world` | ViewCoordinates (static) | once |
//! | `world/camera/<cam>` | Transform3D (`T_base_camera`) + Pinhole | first frame, and whenever they change |
//! | `world/camera/<cam>/rgb` | EncodedImage (JPEG) | every frame: keyframes, planner frames, one per skill chunk |
//! | `world/camera/<cam>/depth` | EncodedDepthImage (16-bit PNG, mm) | keyframes and planner frames |
//! | `world/camera/<cam>/planner` | Points2D, labels `role: query` | each planner answer, on the frame it looked at |
//! | `world/camera/<cam>/tracked` | Points2D, labels = role | each tracker reinit and skill chunk |
//! | `world/camera/<cam>/grounded` | Boxes2D, labels `role: label (score)` | each skill chunk |
//! | `world/grounded` | Boxes3D (oriented) | each skill chunk |
//! | `world/clouds/<role>` | Points3D | each skill chunk (the points the skill cropped) |
//! | `world/robot/<link>` | Transform3D (`T_base_link`) | every robot state |
//! | `world/robot/<link>/visual_<i>` | Transform3D (`T_link_visual`) + Boxes3D, Cylinders3D or Ellipsoids3D (static) | once |
//! | `robot/q_target/<joint>` | Scalars (rad) | every executed target, at its control step |
//! | `robot/gripper_target_m` | Scalars | every executed target |
//! | `robot/q/<joint>`, `robot/gripper_m` | Scalars | every robot state |
//! | `log/steps`, `log/planner`, `log/tracker`, `log/skill`, `log/events`, `log/notes` | TextLog | as they happen |
//!
//! Image-space overlays live under the camera entity that holds the Pinhole, so the
//! viewer draws them registered on the image; pixel coordinates are shifted by half a
//! pixel (gam puts the centre of the top-left pixel at (0, 0), rerun its corner).
//! Overlays computed from a frame are logged at that frame's `sim_time`.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use gam_core::geometry::PixelPoint;
use gam_core::nalgebra::Isometry3;
use gam_core::robot::{RobotModel, Shape};
use gam_core::skill_wire::{Outcome, SkillFeedback};
use gam_core::wire::{Frame, RobotState};

use crate::Entry;

/// The file name of an episode's recording, beside its `episode.json`.
pub const RECORDING_FILE: &str = "episode.rrd";
/// The application id of gam's recordings.
pub const APP_ID: &str = "gam";
/// The timeline of the robot's clock (seconds).
pub const TIMELINE_SIM: &str = "sim_time";
/// The timeline of scored steps (0 before the first step).
pub const TIMELINE_STEP: &str = "step";
/// JPEG quality of the colour images.
pub const JPEG_QUALITY: u8 = 85;
/// Messages queued for the writer before the episode waits for it.
const QUEUE: usize = 32;
/// How long finishing waits for a viewer connection to take the last data.
const FLUSH_TIMEOUT: Duration = Duration::from_secs(10);

/// Where a recording goes: a file, a viewer, or both.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordingTarget {
    /// The `.rrd` file to write (its directory is created).
    pub file: Option<PathBuf>,
    /// A rerun viewer's gRPC proxy URL to stream to, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    pub connect_url: Option<String>,
}

impl RecordingTarget {
    /// Whether the target records anything.
    pub fn is_empty(&self) -> bool {
        self.file.is_none() && self.connect_url.is_none()
    }
}

/// What went wrong with a recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The file could not be created.
    #[error("recording {}: {reason}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The viewer URL is not a rerun proxy URL.
    #[error("rerun viewer URL `{url}`: {reason} (expected e.g. rerun+http://127.0.0.1:9876/proxy)")]
    Url {
        /// The URL as given.
        url: String,
        /// Why it was refused.
        reason: String,
    },
    /// Nothing answers at the viewer URL.
    #[error("no rerun viewer is listening at {url} ({reason}); start one with `rerun` (0.36) first")]
    NoViewer {
        /// The URL as given.
        url: String,
        /// What the connection attempt said.
        reason: String,
    },
    /// The rerun stream refused to start.
    #[error("starting the recording: {0}")]
    Stream(String),
    /// The writer thread stopped (it failed or panicked); what it logged before is kept.
    #[error("the recording writer stopped: {0}")]
    Writer(String),
    /// A recording file could not be read back.
    #[error("reading recording {}: {reason}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// Figures of a finished recording.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordingStats {
    /// Camera frames logged.
    pub frames: usize,
    /// Depth images logged.
    pub depth_images: usize,
    /// Robot states logged.
    pub states: usize,
    /// Skill feedbacks logged.
    pub feedbacks: usize,
    /// Text log lines.
    pub texts: usize,
    /// Log calls the stream refused (the first error is in `first_error`).
    pub failed_logs: usize,
    /// The first refused log call.
    pub first_error: Option<String>,
    /// Feedbacks whose frame (by `frame_seq`) was never handed to the recorder: their 2D
    /// overlays are left out rather than drawn on another frame.
    pub unregistered_overlays: usize,
}

enum Msg {
    Entry { stamp_s: f64, entry: Box<Entry> },
    Keyframe { label: String, frame: Box<Frame>, state: RobotState },
    Frame { frame: Box<Frame>, with_depth: bool },
    State(RobotState),
    Finish(mpsc::Sender<RecordingStats>),
}

/// A handle on an episode's recording writer (cheap to clone; all clones feed one
/// recording). Sending never blocks for long: the queue holds [`QUEUE`] messages.
#[derive(Clone)]
pub struct Recorder {
    tx: SyncSender<Msg>,
    /// Set when the writer is gone: what it said, if anything.
    dead: Arc<Mutex<Option<String>>>,
    thread: Arc<Mutex<Option<std::thread::JoinHandle<()>>>>,
    description: String,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder").field("to", &self.description).finish()
    }
}

impl Recorder {
    /// Starts recording episode `episode_id` to `target`. `robot` poses the links;
    /// `control_period_s` places the executed targets of a chunk on the clock.
    pub fn start(
        episode_id: &str,
        target: &RecordingTarget,
        robot: RobotModel,
        control_period_s: f64,
    ) -> Result<Self, RecordingError> {
        let builder = rerun::RecordingStreamBuilder::new(APP_ID).recording_id(episode_id.to_owned());
        let grpc = match &target.connect_url {
            Some(url) => Some(grpc_sink(url)?),
            None => None,
        };
        let file = match &target.file {
            Some(path) => {
                if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir)
                        .map_err(|e| RecordingError::File { path: path.clone(), reason: e.to_string() })?;
                }
                Some(
                    rerun::sink::FileSink::new(path)
                        .map_err(|e| RecordingError::File { path: path.clone(), reason: e.to_string() })?,
                )
            }
            None => None,
        };
        let rec = match (file, grpc) {
            (Some(f), Some(g)) => builder.set_sinks((f, g)),
            (Some(f), None) => builder.set_sinks((f,)),
            (None, Some(g)) => builder.set_sinks((g,)),
            (None, None) => return Err(RecordingError::Stream("no file and no viewer to record to".into())),
        }
        .map_err(|e| RecordingError::Stream(e.to_string()))?;
        let description = match (&target.file, &target.connect_url) {
            (Some(p), Some(u)) => format!("{} and {u}", p.display()),
            (Some(p), None) => p.display().to_string(),
            (None, Some(u)) => u.clone(),
            (None, None) => String::new(),
        };
        let (tx, rx) = mpsc::sync_channel(QUEUE);
        let dead = Arc::new(Mutex::new(None));
        let worker = Writer::new(rec, robot, control_period_s);
        let dead_w = dead.clone();
        let thread = std::thread::Builder::new()
            .name(format!("rrd-{episode_id}"))
            .spawn(move || {
                let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| worker.run(rx)));
                if let Err(p) = outcome {
                    let why = p
                        .downcast_ref::<&str>()
                        .map(|s| (*s).to_owned())
                        .or_else(|| p.downcast_ref::<String>().cloned())
                        .unwrap_or_else(|| "panicked".into());
                    tracing::error!(why, "the recording writer panicked");
                    if let Ok(mut d) = dead_w.lock() {
                        *d = Some(format!("panicked: {why}"));
                    }
                }
            })
            .map_err(|e| RecordingError::Stream(format!("starting the writer thread: {e}")))?;
        Ok(Self { tx, dead, thread: Arc::new(Mutex::new(Some(thread))), description })
    }

    /// Where the recording goes, in words.
    pub fn description(&self) -> &str {
        &self.description
    }

    fn send(&self, msg: Msg) {
        if self.tx.send(msg).is_err() {
            if let Ok(mut d) = self.dead.lock() {
                if d.is_none() {
                    tracing::warn!(to = %self.description, "the recording writer is gone; the episode goes on unrecorded");
                    *d = Some("it stopped taking messages".into());
                }
            }
        }
    }

    pub(crate) fn entry(&self, stamp_s: f64, entry: &Entry) {
        self.send(Msg::Entry { stamp_s, entry: Box::new(entry.clone()) });
    }

    pub(crate) fn keyframe(&self, label: &str, frame: &Frame, state: &RobotState) {
        self.send(Msg::Keyframe { label: label.to_owned(), frame: Box::new(frame.clone()), state: state.clone() });
    }

    pub(crate) fn frame(&self, frame: Frame, with_depth: bool) {
        self.send(Msg::Frame { frame: Box::new(frame), with_depth });
    }

    pub(crate) fn state(&self, state: &RobotState) {
        self.send(Msg::State(state.clone()));
    }

    /// Flushes everything to the file (and the viewer, waiting up to 10 s for it) and
    /// stops the writer. Errors when the writer died before.
    pub fn finish(&self) -> Result<RecordingStats, RecordingError> {
        let (tx, rx) = mpsc::channel();
        self.send(Msg::Finish(tx));
        let stats = rx.recv();
        if let Ok(mut t) = self.thread.lock() {
            if let Some(t) = t.take() {
                let _ = t.join();
            }
        }
        match stats {
            Ok(s) => Ok(s),
            Err(_) => {
                let why = self.dead.lock().ok().and_then(|d| d.clone()).unwrap_or_else(|| "it stopped".into());
                Err(RecordingError::Writer(why))
            }
        }
    }
}

/// Checks that `url` is a rerun viewer's proxy URL (`rerun+http://HOST:PORT/proxy`) and
/// that something accepts TCP connections at its host and port within 2 s (the rerun
/// SDK itself would buffer and retry quietly).
pub fn check_viewer(url: &str) -> Result<(), RecordingError> {
    use std::net::ToSocketAddrs;
    let uri = proxy_uri(url)?;
    let addr = format!("{}:{}", uri.origin.format_host(), uri.origin.port);
    let no = |reason: String| RecordingError::NoViewer { url: url.to_owned(), reason };
    let addrs: Vec<_> = addr.to_socket_addrs().map_err(|e| no(format!("{addr}: {e}")))?.collect();
    let mut last = format!("{addr}: no address");
    for a in addrs {
        match std::net::TcpStream::connect_timeout(&a, Duration::from_secs(2)) {
            Ok(_) => return Ok(()),
            Err(e) => last = format!("{a}: {e}"),
        }
    }
    Err(no(last))
}

fn proxy_uri(url: &str) -> Result<rerun::external::re_uri::ProxyUri, RecordingError> {
    use rerun::external::re_uri::RedapUri;
    let parsed: RedapUri =
        url.parse().map_err(|e| RecordingError::Url { url: url.to_owned(), reason: format!("{e}") })?;
    match parsed {
        RedapUri::Proxy(uri) => Ok(uri),
        _ => Err(RecordingError::Url { url: url.to_owned(), reason: "not a proxy URL (it must end in /proxy)".into() }),
    }
}

fn grpc_sink(url: &str) -> Result<rerun::sink::GrpcSink, RecordingError> {
    proxy_uri(url).map(rerun::sink::GrpcSink::new)
}

/// The writer thread's state.
struct Writer {
    rec: rerun::RecordingStream,
    robot: RobotModel,
    control_period_s: f64,
    /// Entity paths per arm joint, in joint order: (`robot/q/<joint>`, `robot/q_target/<joint>`).
    joint_paths: Vec<(String, String)>,
    /// Links with visuals and their entity paths (`world/robot/<link>`), filled at the first state.
    links: Vec<(String, String)>,
    visuals_logged: bool,
    /// The camera whose frames were seen last, with what was logged for it.
    camera: Option<(String, [f64; 6], [f64; 7])>,
    /// Recent frames: (seq, stamp).
    frames: VecDeque<(u64, f64)>,
    step_ids: Vec<String>,
    step_index: i64,
    /// Query texts of the latest planner request, by role.
    queries: HashMap<String, String>,
    last_state_seq: Option<u64>,
    stats: RecordingStats,
}

impl Writer {
    fn new(rec: rerun::RecordingStream, robot: RobotModel, control_period_s: f64) -> Self {
        let joint_paths = robot
            .limits()
            .iter()
            .map(|l| (format!("robot/q/{}", l.name), format!("robot/q_target/{}", l.name)))
            .collect();
        Self {
            rec,
            robot,
            control_period_s,
            joint_paths,
            links: Vec::new(),
            visuals_logged: false,
            camera: None,
            frames: VecDeque::new(),
            step_ids: Vec::new(),
            step_index: 0,
            queries: HashMap::new(),
            last_state_seq: None,
            stats: RecordingStats::default(),
        }
    }

    fn run(mut self, rx: Receiver<Msg>) {
        self.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP());
        while let Ok(msg) = rx.recv() {
            match msg {
                Msg::Entry { stamp_s, entry } => self.on_entry(stamp_s, &entry),
                Msg::Keyframe { label, frame, state } => {
                    self.on_frame(&frame, true);
                    self.on_state(&state);
                    self.at(frame.header.stamp_s);
                    self.text("log/steps", &format!("keyframe `{label}`"), rerun::TextLogLevel::INFO);
                }
                Msg::Frame { frame, with_depth } => self.on_frame(&frame, with_depth),
                Msg::State(state) => self.on_state(&state),
                Msg::Finish(reply) => {
                    self.flush();
                    let _ = reply.send(self.stats.clone());
                    return;
                }
            }
        }
        // Every handle dropped without finishing: still flush what was logged.
        self.flush();
    }

    fn flush(&mut self) {
        if let Err(e) = self.rec.flush_with_timeout(FLUSH_TIMEOUT) {
            self.failed(format!("flushing: {e}"));
        }
    }

    fn failed(&mut self, why: String) {
        self.stats.failed_logs += 1;
        if self.stats.first_error.is_none() {
            tracing::warn!(error = %why, "a recording log call failed");
            self.stats.first_error = Some(why);
        }
    }

    fn log<A: rerun::AsComponents + ?Sized>(&mut self, path: &str, what: &A) {
        if let Err(e) = self.rec.log(path, what) {
            self.failed(format!("{path}: {e}"));
        }
    }

    fn log_static<A: rerun::AsComponents + ?Sized>(&mut self, path: &str, what: &A) {
        if let Err(e) = self.rec.log_static(path, what) {
            self.failed(format!("{path}: {e}"));
        }
    }

    fn at(&self, stamp_s: f64) {
        self.rec.set_duration_secs(TIMELINE_SIM, stamp_s.max(0.0));
        self.rec.set_time_sequence(TIMELINE_STEP, self.step_index);
    }

    fn text(&mut self, path: &str, text: &str, level: &str) {
        self.stats.texts += 1;
        self.log(path, &rerun::TextLog::new(text).with_level(level));
    }

    /// The stamp of frame `seq` if it was logged, else the latest frame's.
    fn frame_stamp(&self, seq: u64) -> Option<f64> {
        self.frames.iter().rev().find(|(s, _)| *s == seq).or(self.frames.back()).map(|(_, t)| *t)
    }

    fn camera_path(&self) -> String {
        format!("world/camera/{}", self.camera.as_ref().map_or("front", |c| c.0.as_str()))
    }

    fn enter_step(&mut self, step: &str) {
        if !self.step_ids.iter().any(|s| s == step) {
            self.step_ids.push(step.to_owned());
            self.step_index = self.step_ids.len() as i64;
        }
    }

    fn on_frame(&mut self, frame: &Frame, with_depth: bool) {
        let h = &frame.header;
        self.at(h.stamp_s);
        let k = h.intrinsics;
        let intr = [k.fx_px, k.fy_px, k.cx_px, k.cy_px, f64::from(k.width_px), f64::from(k.height_px)];
        let t = h.T_base_camera.to_isometry();
        let (tr, q) = (t.translation.vector, t.rotation.coords);
        let pose = [tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w];
        let changed = self.camera.as_ref().is_none_or(|(name, i, p)| name != &h.camera || *i != intr || *p != pose);
        let path = format!("world/camera/{}", h.camera);
        if changed {
            self.camera = Some((h.camera.clone(), intr, pose));
            self.log(&path, &transform(&t));
            let pinhole = rerun::Pinhole::from_focal_length_and_resolution(
                [k.fx_px as f32, k.fy_px as f32],
                [k.width_px as f32, k.height_px as f32],
            )
            .with_principal_point([k.cx_px as f32 + 0.5, k.cy_px as f32 + 0.5])
            .with_image_plane_distance(0.2);
            self.log(&path, &pinhole);
        }
        match encode_jpeg(frame) {
            Ok(jpeg) => {
                let img = rerun::EncodedImage::new(jpeg).with_media_type(rerun::components::MediaType::JPEG);
                self.log(&format!("{path}/rgb"), &img);
                self.stats.frames += 1;
            }
            Err(e) => self.failed(format!("{path}/rgb: JPEG: {e}")),
        }
        if with_depth {
            match encode_depth_png(frame) {
                Ok(png) => {
                    // 16-bit integers: the viewer reads them as millimetres.
                    let img = rerun::EncodedDepthImage::new(png).with_media_type(rerun::components::MediaType::PNG);
                    self.log(&format!("{path}/depth"), &img);
                    self.stats.depth_images += 1;
                }
                Err(e) => self.failed(format!("{path}/depth: PNG: {e}")),
            }
        }
        self.frames.push_back((h.seq, h.stamp_s));
        while self.frames.len() > 16 {
            self.frames.pop_front();
        }
    }

    fn on_state(&mut self, state: &RobotState) {
        if self.last_state_seq == Some(state.seq) {
            return;
        }
        self.last_state_seq = Some(state.seq);
        self.stats.states += 1;
        if !self.visuals_logged {
            self.log_visuals(state);
        }
        self.at(state.stamp_s);
        for (link, path) in std::mem::take(&mut self.links) {
            if let Some(t) = self.robot.link_pose(&state.q_rad, state.gripper_width_m, &link) {
                self.log(&path, &transform(&t));
            }
            self.links.push((link, path));
        }
        for (i, q) in state.q_rad.iter().enumerate() {
            if let Some((path, _)) = self.joint_paths.get(i).cloned() {
                self.log(&path, &rerun::Scalars::single(*q));
            }
        }
        self.log("robot/gripper_m", &rerun::Scalars::single(state.gripper_width_m));
    }

    /// The links' visual geometry, static, in each link's frame.
    fn log_visuals(&mut self, state: &RobotState) {
        self.visuals_logged = true;
        let shapes = self.robot.posed_shapes(&state.q_rad, state.gripper_width_m);
        let mut count: BTreeMap<String, usize> = BTreeMap::new();
        for s in shapes {
            let Some(t_base_link) = self.robot.link_pose(&state.q_rad, state.gripper_width_m, &s.link) else {
                continue;
            };
            if !self.links.iter().any(|(l, _)| l == &s.link) {
                self.links.push((s.link.clone(), format!("world/robot/{}", s.link)));
            }
            let i = count.entry(s.link.clone()).or_default();
            let path = format!("world/robot/{}/visual_{i}", s.link);
            *i += 1;
            let t_link_shape = t_base_link.inverse() * s.T_base_shape;
            self.log_static(&path, &transform(&t_link_shape));
            let colour = rerun::Color::from_rgb(200, 200, 205);
            match s.shape {
                Shape::Box { size_m } => self.log_static(
                    &path,
                    &rerun::Boxes3D::from_sizes([[size_m[0] as f32, size_m[1] as f32, size_m[2] as f32]])
                        .with_colors([colour])
                        .with_fill_mode(rerun::components::FillMode::Solid),
                ),
                Shape::Cylinder { radius_m, length_m } => self.log_static(
                    &path,
                    &rerun::Cylinders3D::from_lengths_and_radii([length_m as f32], [radius_m as f32])
                        .with_colors([colour])
                        .with_fill_mode(rerun::components::FillMode::Solid),
                ),
                Shape::Sphere { radius_m } => self.log_static(
                    &path,
                    &rerun::Ellipsoids3D::from_radii([radius_m as f32])
                        .with_colors([colour])
                        .with_fill_mode(rerun::components::FillMode::Solid),
                ),
            }
        }
    }

    fn on_entry(&mut self, stamp_s: f64, entry: &Entry) {
        if let Some(step) = entry_scored_step(entry) {
            let new = !self.step_ids.iter().any(|s| s == step);
            self.enter_step(step);
            if new {
                self.at(stamp_s);
                self.text("log/steps", &format!("step {step} begins"), rerun::TextLogLevel::INFO);
            }
        }
        self.at(stamp_s);
        match entry {
            Entry::Keyframe { .. } => {}
            Entry::PlannerRequest { step, request } => {
                self.queries.clear();
                if let Some(qs) = request.get("queries").and_then(|q| q.as_array()) {
                    for q in qs {
                        if let (Some(role), Some(text)) =
                            (q.get("role").and_then(|v| v.as_str()), q.get("text").and_then(|v| v.as_str()))
                        {
                            self.queries.insert(role.to_owned(), text.to_owned());
                        }
                    }
                }
                let mut asked: Vec<String> = self.queries.iter().map(|(r, t)| format!("{r}: {t}")).collect();
                asked.sort();
                self.text(
                    "log/planner",
                    &format!("{step}: asked for {}", asked.join("; ")),
                    rerun::TextLogLevel::DEBUG,
                );
            }
            Entry::PlannerAnswer { step, answer, latency_ms } => self.on_answer(step, answer, *latency_ms),
            Entry::PlannerExchange { step, exchange, latency_ms } => {
                let outcome = exchange.get("outcome").and_then(|v| v.as_str()).unwrap_or("?");
                let raw = exchange.get("raw_answer").and_then(|v| v.as_str()).unwrap_or("");
                let ms = latency_ms.map(|l| format!(" in {l:.0} ms")).unwrap_or_default();
                self.text(
                    "log/planner",
                    &format!("{step}: model exchange{ms}: {outcome}: {raw}"),
                    rerun::TextLogLevel::DEBUG,
                );
            }
            Entry::TrackerReinit { step, tracker, points, frame_seq } => {
                if let Some(t) = self.frame_stamp(*frame_seq) {
                    self.at(t);
                }
                let pts: Vec<PixelPoint> = points.iter().map(|p| p.point).collect();
                let labels: Vec<String> = points.iter().map(|p| p.label.clone()).collect();
                let colours: Vec<rerun::Color> = labels.iter().map(|l| role_colour(l, true)).collect();
                let path = format!("{}/tracked", self.camera_path());
                self.log(&path, &points2d(&pts).with_labels(labels).with_colors(colours).with_radii([4.0f32]));
                self.at(stamp_s);
                self.text(
                    "log/tracker",
                    &format!("{step}: {tracker} reinitialised with {} points on frame {frame_seq}", points.len()),
                    rerun::TextLogLevel::INFO,
                );
            }
            Entry::SkillGoal { step, goal } => {
                let targets: Vec<String> = goal
                    .targets
                    .iter()
                    .map(|t| format!("{} `{}` ({} points)", t.role, t.label, t.points.len()))
                    .collect();
                self.text(
                    "log/skill",
                    &format!("{step}: goal {}: {} [{}]", goal.goal_id, goal.operation, targets.join(", ")),
                    rerun::TextLogLevel::INFO,
                );
            }
            Entry::SkillFeedback { step: _, feedback } => self.on_feedback(feedback),
            Entry::SkillResult { step, result } => {
                let level = if result.outcome == Outcome::Succeeded {
                    rerun::TextLogLevel::INFO
                } else {
                    rerun::TextLogLevel::WARN
                };
                let cause = result.cause.map(|c| format!(" ({})", c.as_str())).unwrap_or_default();
                self.text(
                    "log/skill",
                    &format!(
                        "{step}: {:?}{cause} after {} chunks, {:.1} s{}",
                        result.outcome,
                        result.chunks,
                        result.duration_s,
                        if result.message.is_empty() { String::new() } else { format!(": {}", result.message) }
                    ),
                    level,
                );
            }
            Entry::Event { event, at } => {
                let what = serde_json::to_string(event).unwrap_or_default();
                self.text("log/events", &format!("{at}: {what}"), rerun::TextLogLevel::INFO);
            }
            Entry::StepOutcome { step, completed, cause, attempts } => {
                let level = if *completed { rerun::TextLogLevel::INFO } else { rerun::TextLogLevel::WARN };
                let text = format!(
                    "step {step}: {}{} after {attempts} attempt(s)",
                    if *completed { "completed" } else { "not completed" },
                    cause.as_ref().map(|c| format!(" ({c})")).unwrap_or_default()
                );
                self.text("log/steps", &text, level);
            }
            Entry::Note { text } => self.text("log/notes", text, rerun::TextLogLevel::DEBUG),
        }
    }

    fn on_answer(&mut self, step: &str, answer: &serde_json::Value, latency_ms: f64) {
        let mut pts = Vec::new();
        let mut labels = Vec::new();
        let mut colours = Vec::new();
        for s in answer.get("selections").and_then(|v| v.as_array()).into_iter().flatten() {
            let role = s.get("role").and_then(|v| v.as_str()).unwrap_or("?");
            let query = self.queries.get(role).cloned().unwrap_or_default();
            for p in s.get("points").and_then(|v| v.as_array()).into_iter().flatten() {
                if let (Some(x), Some(y)) =
                    (p.get("x_px").and_then(|v| v.as_f64()), p.get("y_px").and_then(|v| v.as_f64()))
                {
                    pts.push(PixelPoint::new(x, y));
                    labels.push(format!("{role}: {query}"));
                    colours.push(role_colour(role, false));
                }
            }
        }
        let raw = answer.get("raw").and_then(|v| v.as_str()).unwrap_or("");
        self.text("log/planner", &format!("{step}: answered in {latency_ms:.0} ms: {raw}"), rerun::TextLogLevel::INFO);
        // On the frame the planner looked at: the latest one logged.
        if let Some(t) = self.frames.back().map(|f| f.1) {
            self.at(t);
        }
        let cam = self.camera_path();
        self.log(
            &format!("{cam}/planner"),
            &points2d(&pts).with_labels(labels).with_colors(colours).with_radii([6.0f32]),
        );
        // A new selection: the previous sub-task's boxes and clouds are gone.
        self.log(&format!("{cam}/grounded"), &rerun::Boxes2D::from_half_sizes(std::iter::empty::<[f32; 2]>()));
        self.log("world/grounded", &rerun::Boxes3D::from_half_sizes(std::iter::empty::<[f32; 3]>()));
        for role in ["object", "destination"] {
            self.log(&format!("world/clouds/{role}"), &rerun::Points3D::new(std::iter::empty::<[f32; 3]>()));
        }
    }

    fn on_feedback(&mut self, f: &SkillFeedback) {
        self.stats.feedbacks += 1;
        let cam = self.camera_path();
        // Overlays on the frame the chunk was computed from, and only there: the executor
        // fetches a frame after each feedback, and when the skill has already moved on
        // (a loaded machine) that frame is a later one, so this chunk's frame is missing.
        let registered = self.frames.iter().rev().find(|(s, _)| *s == f.frame_seq).map(|(_, t)| *t);
        match registered {
            Some(t) => {
                self.at(t);
                self.feedback_overlays(f, &cam);
            }
            None => {
                self.stats.unregistered_overlays += 1;
                self.at(f.state.stamp_s);
                self.text(
                    "log/skill",
                    &format!(
                        "chunk {}: its frame {} was not recorded; its 2D overlays are left out",
                        f.chunk_index, f.frame_seq
                    ),
                    rerun::TextLogLevel::WARN,
                );
            }
        }
        self.feedback_3d(f);
    }

    /// The tracked points and the grounded 2D boxes of a feedback, on its frame.
    fn feedback_overlays(&mut self, f: &SkillFeedback, cam: &str) {
        let pts: Vec<PixelPoint> = f.prompts.iter().map(|p| p.point).collect();
        let labels: Vec<String> =
            f.prompts.iter().map(|p| if p.visible { p.role.clone() } else { format!("{} (hidden)", p.role) }).collect();
        let colours: Vec<rerun::Color> = f.prompts.iter().map(|p| role_colour(&p.role, p.visible)).collect();
        self.log(
            &format!("{cam}/tracked"),
            &points2d(&pts).with_labels(labels).with_colors(colours).with_radii([4.0f32]),
        );
        let grounded: Vec<_> = f.grounded.iter().filter_map(|g| g.box_2d.map(|b| (g, b))).collect();
        let boxes = rerun::Boxes2D::from_mins_and_sizes(
            grounded.iter().map(|(_, b)| [b.x0_px as f32 + 0.5, b.y0_px as f32 + 0.5]),
            grounded.iter().map(|(_, b)| [b.width_px() as f32, b.height_px() as f32]),
        )
        .with_labels(grounded.iter().map(|(g, _)| format!("{}: {} ({:.2})", g.role, g.label, g.score)))
        .with_colors(grounded.iter().map(|(g, _)| role_colour(&g.role, true)));
        self.log(&format!("{cam}/grounded"), &boxes);
    }

    /// The 3D boxes, clouds, executed targets and the state after a feedback's chunk.
    fn feedback_3d(&mut self, f: &SkillFeedback) {
        let boxes3: Vec<_> = f.grounded.iter().filter_map(|g| g.box_base.map(|b| (g, b))).collect();
        let b3 = rerun::Boxes3D::from_centers_and_half_sizes(
            boxes3.iter().map(|(_, b)| {
                let c = b.center();
                [c.x as f32, c.y as f32, c.z as f32]
            }),
            boxes3.iter().map(|(_, b)| {
                let e = b.extents();
                [0.5 * e.x as f32, 0.5 * e.y as f32, 0.5 * e.z as f32]
            }),
        )
        .with_quaternions(boxes3.iter().map(|(_, b)| {
            let q = b.rotation();
            rerun::Quaternion::from_xyzw([q.i as f32, q.j as f32, q.k as f32, q.w as f32])
        }))
        .with_labels(boxes3.iter().map(|(g, _)| format!("{}: {}", g.role, g.label)))
        .with_colors(boxes3.iter().map(|(g, _)| role_colour(&g.role, true)));
        self.log("world/grounded", &b3);
        for role in ["object", "destination"] {
            let cloud = f.clouds.iter().find(|c| c.role == role);
            let pts: Vec<[f32; 3]> = cloud.map(|c| c.points_base.clone()).unwrap_or_default();
            if cloud.is_some() || f.grounded.iter().any(|g| g.role == role) {
                self.log(
                    &format!("world/clouds/{role}"),
                    &rerun::Points3D::new(pts).with_colors([role_colour(role, true)]).with_radii([0.002f32]),
                );
            }
        }
        // The executed targets, one per control step, ending at the state after them.
        let n = f.executed.len();
        for (k, t) in f.executed.iter().enumerate() {
            let stamp = f.state.stamp_s - (n - 1 - k) as f64 * self.control_period_s;
            self.at(stamp);
            for (i, q) in t.q_rad.iter().enumerate() {
                if let Some((_, path)) = self.joint_paths.get(i).cloned() {
                    self.log(&path, &rerun::Scalars::single(*q));
                }
            }
            self.log("robot/gripper_target_m", &rerun::Scalars::single(t.gripper_width_m));
        }
        self.on_state(&f.state);
        self.at(f.state.stamp_s);
        self.text(
            "log/skill",
            &format!("chunk {} ({:?}): {} targets executed", f.chunk_index, f.phase, f.executed.len()),
            rerun::TextLogLevel::DEBUG,
        );
    }
}

/// The scored step an entry opens or belongs to (keyframes name only base steps).
fn entry_scored_step(entry: &Entry) -> Option<&str> {
    match entry {
        Entry::Keyframe { .. } => None,
        e => e.step(),
    }
}

fn transform(t: &Isometry3<f64>) -> rerun::Transform3D {
    let v = t.translation.vector;
    let q = t.rotation.coords;
    rerun::Transform3D::from_translation_rotation(
        [v.x as f32, v.y as f32, v.z as f32],
        rerun::Quaternion::from_xyzw([q.x as f32, q.y as f32, q.z as f32, q.w as f32]),
    )
}

fn points2d(pts: &[PixelPoint]) -> rerun::Points2D {
    rerun::Points2D::new(pts.iter().map(|p| [p.x_px as f32 + 0.5, p.y_px as f32 + 0.5]))
}

/// Object magenta, destination cyan; greyed when hidden.
fn role_colour(role: &str, visible: bool) -> rerun::Color {
    match (role, visible) {
        (_, false) => rerun::Color::from_rgb(128, 128, 128),
        ("destination", true) => rerun::Color::from_rgb(0, 220, 255),
        _ => rerun::Color::from_rgb(255, 0, 200),
    }
}

fn encode_jpeg(frame: &Frame) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::with_capacity(64 * 1024);
    let enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY);
    image::ImageEncoder::write_image(
        enc,
        &frame.rgb.data,
        frame.rgb.width_px,
        frame.rgb.height_px,
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(out)
}

/// Depth as 16-bit grey PNG in millimetres, 0 where invalid (as in the keyframe files).
fn encode_depth_png(frame: &Frame) -> Result<Vec<u8>, image::ImageError> {
    let d = &frame.depth;
    let mm: Vec<u16> = d.data.iter().map(|v| crate::depth_to_mm(*v)).collect();
    let img =
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(d.width_px, d.height_px, mm).ok_or_else(|| {
            image::ImageError::Parameter(image::error::ParameterError::from_kind(
                image::error::ParameterErrorKind::DimensionMismatch,
            ))
        })?;
    let mut out = Vec::new();
    img.write_with_encoder(image::codecs::png::PngEncoder::new_with_quality(
        &mut out,
        image::codecs::png::CompressionType::Fast,
        image::codecs::png::FilterType::Sub,
    ))?;
    Ok(out)
}

/// What a recording file holds for one entity.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EntitySummary {
    /// Component identifiers logged (`Points2D:positions`, ...).
    pub components: BTreeSet<String>,
    /// Rows logged, static ones included.
    pub rows: usize,
    /// Whether some of it was logged static.
    pub has_static: bool,
    /// The `step` timeline values it has data at.
    pub steps: BTreeSet<i64>,
    /// The `sim_time` values it has data at, nanoseconds.
    pub sim_times_ns: BTreeSet<i64>,
}

/// What a recording file holds: its entities, read back chunk by chunk.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordingSummary {
    /// The recording (episode) ids found.
    pub recording_ids: BTreeSet<String>,
    /// Entity path -> what it holds.
    pub entities: BTreeMap<String, EntitySummary>,
    /// Chunks read.
    pub chunks: usize,
}

impl RecordingSummary {
    /// The largest `step` value of the recording.
    pub fn last_step(&self) -> Option<i64> {
        self.entities.values().filter_map(|e| e.steps.iter().next_back().copied()).max()
    }
}

/// Reads a `.rrd` file back and summarises its chunks per entity (paths without the
/// leading `/`, as the module docs write them). A file without chunks is an error.
pub fn inspect(path: &Path) -> Result<RecordingSummary, RecordingError> {
    use rerun::external::re_log_encoding::DecoderApp;
    use rerun::log::{Chunk, LogMsg};
    let read_err = |reason: String| RecordingError::Read { path: path.to_owned(), reason };
    let file = std::fs::File::open(path).map_err(|e| read_err(e.to_string()))?;
    let decoder = DecoderApp::decode_eager(std::io::BufReader::new(file)).map_err(|e| read_err(e.to_string()))?;
    let mut out = RecordingSummary::default();
    let step_tl = rerun::TimelineName::from(TIMELINE_STEP);
    let sim_tl = rerun::TimelineName::from(TIMELINE_SIM);
    for msg in decoder {
        let msg = msg.map_err(|e| read_err(e.to_string()))?;
        let LogMsg::ArrowMsg(store, arrow) = msg else { continue };
        out.recording_ids.insert(store.recording_id().to_string());
        let chunk = Chunk::from_arrow_msg(&arrow).map_err(|e| read_err(e.to_string()))?;
        out.chunks += 1;
        let entity = chunk.entity_path().to_string();
        let e = out.entities.entry(entity.trim_start_matches('/').to_owned()).or_default();
        e.rows += chunk.num_rows();
        e.has_static |= chunk.is_static();
        for d in chunk.component_descriptors() {
            e.components.insert(d.component.to_string());
        }
        if let Some(col) = chunk.timelines().get(&step_tl) {
            e.steps.extend(col.times_raw().iter().copied());
        }
        if let Some(col) = chunk.timelines().get(&sim_tl) {
            e.sim_times_ns.extend(col.times_raw().iter().copied());
        }
    }
    if out.chunks == 0 {
        return Err(read_err("no data in it: not a rerun recording, or an empty one".into()));
    }
    Ok(out)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use gam_core::geometry::{Box2, OrientedBox3};
    use gam_core::nalgebra::{UnitQuaternion, Vector3};
    use gam_core::skill_wire::{GroundedTarget, ObjectCloud, Phase, PromptPoint};
    use gam_core::wire::ActionTarget;

    use super::*;
    use crate::test_support::{frame, state};
    use crate::{EpisodeMemory, MemoryConfig};

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gam-rec-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn feedback(seq: u64, frame_seq: u64, stamp_s: f64) -> SkillFeedback {
        let b =
            OrientedBox3::new(Vector3::new(0.5, 0.0, 0.02), Vector3::new(0.04, 0.04, 0.04), UnitQuaternion::identity());
        SkillFeedback {
            goal_id: "g".into(),
            chunk_index: 0,
            phase: Phase::Approach,
            grounded: vec![GroundedTarget {
                role: "object".into(),
                label: "the red block".into(),
                box_2d: Some(Box2::new(10.0, 12.0, 30.0, 28.0)),
                box_base: Some(b),
                score: 0.9,
            }],
            prompts: vec![PromptPoint { role: "object".into(), point: PixelPoint::new(20.0, 20.0), visible: true }],
            frame_seq,
            state: state(seq, stamp_s),
            executed: vec![ActionTarget { q_rad: state(seq, stamp_s).q_rad, gripper_width_m: 0.08 }; 3],
            clouds: vec![ObjectCloud { role: "object".into(), points_base: vec![[0.5, 0.0, 0.02]; 20] }],
        }
    }

    #[test]
    fn what_the_memory_sees_is_in_the_file_and_clouds_stay_out_of_the_memory() {
        let dir = temp("roundtrip");
        let path = dir.join("a/episode.rrd");
        let robot = RobotModel::panda().unwrap();
        let target = RecordingTarget { file: Some(path.clone()), connect_url: None };
        let mut m = EpisodeMemory::new("ep-1", MemoryConfig::default());
        m.attach_recorder(Recorder::start("ep-1", &target, robot, 0.1).unwrap());
        m.add_keyframe("start", None, frame(0, 64, 48), state(0, 0.0));
        m.record(Entry::PlannerRequest {
            step: "s1".into(),
            request: serde_json::json!({"queries": [{"role": "object", "text": "the red block"}]}),
        });
        m.observe_frame(frame(1, 64, 48), true);
        m.record(Entry::PlannerAnswer {
            step: "s1".into(),
            answer: serde_json::json!({"raw": "r", "selections": [{"role": "object", "points": [{"x_px": 20.0, "y_px": 20.0}]}]}),
            latency_ms: 1.0,
        });
        m.record(Entry::SkillFeedback { step: "s1".into(), feedback: feedback(1, 101, 0.3) });
        m.observe_frame(frame(4, 64, 48), false);
        m.record(Entry::StepOutcome { step: "s1".into(), completed: true, cause: None, attempts: 1 });
        let stats = m.finish_recording().unwrap().unwrap();
        assert!(!m.is_recording());
        assert_eq!((stats.frames, stats.depth_images, stats.feedbacks), (3, 2, 1), "{stats:?}");
        assert_eq!(stats.failed_logs, 0, "{stats:?}");
        // The memory keeps the feedback without its clouds.
        let kept = m.entries().iter().find_map(|e| match &e.entry {
            Entry::SkillFeedback { feedback, .. } => Some(feedback),
            _ => None,
        });
        assert!(kept.unwrap().clouds.is_empty());

        let s = inspect(&path).unwrap();
        assert_eq!(s.last_step(), Some(1));
        for e in [
            "world/camera/front/rgb",
            "world/camera/front/depth",
            "world/camera/front/planner",
            "world/camera/front/tracked",
            "world/camera/front/grounded",
            "world/grounded",
            "world/clouds/object",
            "world/robot/panda_link1",
            "robot/q_target/panda_joint1",
            "log/steps",
        ] {
            assert!(s.entities.contains_key(e), "{e}: {:?}", s.entities.keys().collect::<Vec<_>>());
        }
        // The overlays of the feedback are at the time of frame 101 (0.1 s), not of the state.
        let t = &s.entities["world/camera/front/grounded"].sim_times_ns;
        assert_eq!(t.iter().copied().collect::<Vec<_>>(), [100_000_000]);
        // Three targets at 0.1 s steps ending at the state's 0.3 s.
        let q = &s.entities["robot/q_target/panda_joint1"].sim_times_ns;
        assert_eq!(q.iter().copied().collect::<Vec<_>>(), [100_000_000, 200_000_000, 300_000_000]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn overlays_whose_frame_was_not_recorded_are_left_out() {
        let dir = temp("unregistered");
        let path = dir.join("episode.rrd");
        let target = RecordingTarget { file: Some(path.clone()), connect_url: None };
        let mut m = EpisodeMemory::new("ep-2", MemoryConfig::default());
        m.attach_recorder(Recorder::start("ep-2", &target, RobotModel::panda().unwrap(), 0.1).unwrap());
        m.add_keyframe("start", None, frame(0, 64, 48), state(0, 0.0));
        m.observe_frame(frame(1, 64, 48), false);
        // Frame 101 (0.1 s) was recorded, frame 999 never was.
        m.record(Entry::SkillFeedback { step: "s1".into(), feedback: feedback(1, 101, 0.3) });
        m.record(Entry::SkillFeedback { step: "s1".into(), feedback: feedback(2, 999, 0.6) });
        let stats = m.finish_recording().unwrap().unwrap();
        assert_eq!((stats.feedbacks, stats.unregistered_overlays), (2, 1), "{stats:?}");
        let s = inspect(&path).unwrap();
        let t = &s.entities["world/camera/front/grounded"].sim_times_ns;
        assert_eq!(t.iter().copied().collect::<Vec<_>>(), [100_000_000], "no overlay drawn on another frame");
        assert!(s.entities["world/grounded"].sim_times_ns.contains(&600_000_000), "the 3D boxes are still there");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_targets_are_named() {
        let robot = RobotModel::panda().unwrap();
        let url = RecordingTarget { file: None, connect_url: Some("http://localhost:9876".into()) };
        let e = Recorder::start("x", &url, robot.clone(), 0.1).unwrap_err().to_string();
        assert!(e.contains("http://localhost:9876") && e.contains("/proxy"), "{e}");
        let dir = temp("bad-file");
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("plain"), b"x").unwrap();
        let file = RecordingTarget { file: Some(dir.join("plain/episode.rrd")), connect_url: None };
        let e = Recorder::start("x", &file, robot, 0.1).unwrap_err().to_string();
        assert!(e.contains("plain/episode.rrd"), "{e}");
        assert!(inspect(&dir.join("plain")).unwrap_err().to_string().contains("plain"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
