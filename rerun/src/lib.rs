//! gam-rerun: episode recordings. It owns the rerun side of gam: the episode as the
//! memory sees it, written as a rerun `.rrd` file (rerun 0.36.3) and/or streamed to a
//! running rerun viewer, and reading such a file back ([`inspect`]).
//!
//! A [`Recorder`] is a handle on a writer thread that owns the rerun
//! `RecordingStream`. It is a `gam_memory::EpisodeSubscriber`: subscribed to an
//! episode's `gam_memory::EpisodeStream`, it gets every entry, keyframe, robot state
//! and extra camera frame of the episode, and the thread turns them into rerun archetypes, encodes images (JPEG for colour, 16-bit PNG in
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

use std::path::PathBuf;
use std::sync::mpsc::{self, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use gam_core::robot::RobotModel;
use gam_core::wire::{Frame, RobotState};

use gam_memory::{Entry, EpisodeEvent, EpisodeSubscriber, SinkReport};

mod inspect;
mod rr;
mod writer;

pub use inspect::{inspect, EntitySummary, RecordingSummary};
use writer::Writer;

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
pub(crate) const FLUSH_TIMEOUT: Duration = Duration::from_secs(10);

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

pub(crate) enum Msg {
    Entry { stamp_s: f64, entry: Box<Entry> },
    Keyframe { label: String, frame: Box<Frame>, state: RobotState },
    Frame { frame: Arc<Frame>, with_depth: bool },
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
    /// The figures of the finished recording, once finished.
    finished: Arc<Mutex<Option<RecordingStats>>>,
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
        let builder = rr::RecordingStreamBuilder::new(APP_ID).recording_id(episode_id.to_owned());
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
                    rr::sink::FileSink::new(path)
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
        Ok(Self { tx, dead, thread: Arc::new(Mutex::new(Some(thread))), finished: Arc::default(), description })
    }

    /// The figures of the recording once it is finished (by any clone of this handle).
    pub fn stats(&self) -> Option<RecordingStats> {
        self.finished.lock().ok().and_then(|f| f.clone())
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

    fn entry_msg(&self, stamp_s: f64, entry: &Entry) {
        self.send(Msg::Entry { stamp_s, entry: Box::new(entry.clone()) });
    }

    fn keyframe_msg(&self, label: &str, frame: &Frame, state: &RobotState) {
        self.send(Msg::Keyframe { label: label.to_owned(), frame: Box::new(frame.clone()), state: state.clone() });
    }

    fn frame_msg(&self, frame: Arc<Frame>, with_depth: bool) {
        self.send(Msg::Frame { frame, with_depth });
    }

    fn state_msg(&self, state: &RobotState) {
        self.send(Msg::State(state.clone()));
    }

    /// Flushes everything to the file (and the viewer, waiting up to 10 s for it) and
    /// stops the writer. Errors when the writer died before. (As an [`EpisodeSubscriber`],
    /// the same through `close`.)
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
            Ok(s) => {
                if let Ok(mut f) = self.finished.lock() {
                    *f = Some(s.clone());
                }
                Ok(s)
            }
            Err(_) => {
                let why = self.dead.lock().ok().and_then(|d| d.clone()).unwrap_or_else(|| "it stopped".into());
                Err(RecordingError::Writer(why))
            }
        }
    }
}

impl EpisodeSubscriber for Recorder {
    fn event(&mut self, stamp_s: f64, event: &EpisodeEvent) {
        match event {
            EpisodeEvent::Logged(entry) => self.entry_msg(stamp_s, entry),
            EpisodeEvent::Keyframe { label, frame, state, .. } => self.keyframe_msg(label, frame, state),
            EpisodeEvent::Frame { frame, with_depth } => self.frame_msg(Arc::clone(frame), *with_depth),
            EpisodeEvent::State(state) => self.state_msg(state),
            // The memory's note about a wrong selection reaches the recording as an entry.
            EpisodeEvent::StepStarted { .. }
            | EpisodeEvent::StepSkipped { .. }
            | EpisodeEvent::SelectionWrong { .. }
            | EpisodeEvent::Notice(_) => {}
        }
    }

    fn wants_frames(&self) -> bool {
        true
    }

    fn close(&mut self) -> Result<SinkReport, String> {
        let stats = self.finish().map_err(|e| e.to_string())?;
        tracing::debug!(?stats, "recording finished");
        Ok(SinkReport { failed_writes: stats.failed_logs, first_error: stats.first_error })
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

fn proxy_uri(url: &str) -> Result<rr::external::re_uri::ProxyUri, RecordingError> {
    use rr::external::re_uri::RedapUri;
    let parsed: RedapUri =
        url.parse().map_err(|e| RecordingError::Url { url: url.to_owned(), reason: format!("{e}") })?;
    match parsed {
        RedapUri::Proxy(uri) => Ok(uri),
        _ => Err(RecordingError::Url { url: url.to_owned(), reason: "not a proxy URL (it must end in /proxy)".into() }),
    }
}

fn grpc_sink(url: &str) -> Result<rr::sink::GrpcSink, RecordingError> {
    proxy_uri(url).map(rr::sink::GrpcSink::new)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests;
