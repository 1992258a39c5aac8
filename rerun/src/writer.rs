//! The writer thread: turns what the memory saw into rerun archetypes, encodes images
//! and logs them.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::mpsc::Receiver;

use gam_core::geometry::PixelPoint;
use gam_core::nalgebra::Isometry3;
use gam_core::planner_wire::SelectAnswer;
use gam_core::robot::{RobotModel, Shape};
use gam_core::skill_wire::{Outcome, SkillFeedback};
use gam_core::wire::{Frame, RobotState};
use gam_memory::Entry;

use crate::rr;
use crate::{Msg, RecordingStats, FLUSH_TIMEOUT, JPEG_QUALITY, TIMELINE_SIM, TIMELINE_STEP};

/// The writer thread's state.
pub(crate) struct Writer {
    rec: rr::RecordingStream,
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
    pub(crate) fn new(rec: rr::RecordingStream, robot: RobotModel, control_period_s: f64) -> Self {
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

    pub(crate) fn run(mut self, rx: Receiver<Msg>) {
        self.log_static("world", &rr::ViewCoordinates::RIGHT_HAND_Z_UP());
        while let Ok(msg) = rx.recv() {
            match msg {
                Msg::Entry { stamp_s, entry } => self.on_entry(stamp_s, &entry),
                Msg::Keyframe { label, frame, state } => {
                    self.on_frame(&frame, true);
                    self.on_state(&state);
                    self.at(frame.header.stamp_s);
                    self.text("log/steps", &format!("keyframe `{label}`"), rr::TextLogLevel::INFO);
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

    fn log<A: rr::AsComponents + ?Sized>(&mut self, path: &str, what: &A) {
        if let Err(e) = self.rec.log(path, what) {
            self.failed(format!("{path}: {e}"));
        }
    }

    fn log_static<A: rr::AsComponents + ?Sized>(&mut self, path: &str, what: &A) {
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
        self.log(path, &rr::TextLog::new(text).with_level(level));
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
            let pinhole = rr::Pinhole::from_focal_length_and_resolution(
                [k.fx_px as f32, k.fy_px as f32],
                [k.width_px as f32, k.height_px as f32],
            )
            .with_principal_point([k.cx_px as f32 + 0.5, k.cy_px as f32 + 0.5])
            .with_image_plane_distance(0.2);
            self.log(&path, &pinhole);
        }
        match encode_jpeg(frame) {
            Ok(jpeg) => {
                let img = rr::EncodedImage::new(jpeg).with_media_type(rr::components::MediaType::JPEG);
                self.log(&format!("{path}/rgb"), &img);
                self.stats.frames += 1;
            }
            Err(e) => self.failed(format!("{path}/rgb: JPEG: {e}")),
        }
        if with_depth {
            match encode_depth_png(frame) {
                Ok(png) => {
                    // 16-bit integers: the viewer reads them as millimetres.
                    let img = rr::EncodedDepthImage::new(png).with_media_type(rr::components::MediaType::PNG);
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
                self.log(&path, &rr::Scalars::single(*q));
            }
        }
        self.log("robot/gripper_m", &rr::Scalars::single(state.gripper_width_m));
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
            let colour = rr::Color::from_rgb(200, 200, 205);
            match s.shape {
                Shape::Box { size_m } => self.log_static(
                    &path,
                    &rr::Boxes3D::from_sizes([[size_m[0] as f32, size_m[1] as f32, size_m[2] as f32]])
                        .with_colors([colour])
                        .with_fill_mode(rr::components::FillMode::Solid),
                ),
                Shape::Cylinder { radius_m, length_m } => self.log_static(
                    &path,
                    &rr::Cylinders3D::from_lengths_and_radii([length_m as f32], [radius_m as f32])
                        .with_colors([colour])
                        .with_fill_mode(rr::components::FillMode::Solid),
                ),
                Shape::Sphere { radius_m } => self.log_static(
                    &path,
                    &rr::Ellipsoids3D::from_radii([radius_m as f32])
                        .with_colors([colour])
                        .with_fill_mode(rr::components::FillMode::Solid),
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
                self.text("log/steps", &format!("step {step} begins"), rr::TextLogLevel::INFO);
            }
        }
        self.at(stamp_s);
        match entry {
            Entry::Keyframe { .. } => {}
            Entry::PlannerRequest { step, request } => {
                self.queries.clear();
                for q in &request.queries {
                    self.queries.insert(q.role.clone(), q.text.clone());
                }
                let mut asked: Vec<String> = self.queries.iter().map(|(r, t)| format!("{r}: {t}")).collect();
                asked.sort();
                self.text("log/planner", &format!("{step}: asked for {}", asked.join("; ")), rr::TextLogLevel::DEBUG);
            }
            Entry::PlannerAnswer { step, answer, latency_ms } => self.on_answer(step, answer, *latency_ms),
            Entry::PlannerExchange { step, exchange, latency_ms } => {
                let outcome = exchange.get("outcome").and_then(|v| v.as_str()).unwrap_or("?");
                let raw = exchange.get("raw_answer").and_then(|v| v.as_str()).unwrap_or("");
                let ms = latency_ms.map(|l| format!(" in {l:.0} ms")).unwrap_or_default();
                self.text(
                    "log/planner",
                    &format!("{step}: model exchange{ms}: {outcome}: {raw}"),
                    rr::TextLogLevel::DEBUG,
                );
            }
            Entry::TrackerReinit { step, tracker, points, frame_seq } => {
                if let Some(t) = self.frame_stamp(*frame_seq) {
                    self.at(t);
                }
                let pts: Vec<PixelPoint> = points.iter().map(|p| p.point).collect();
                let labels: Vec<String> = points.iter().map(|p| p.label.clone()).collect();
                let colours: Vec<rr::Color> = labels.iter().map(|l| role_colour(l, true)).collect();
                let path = format!("{}/tracked", self.camera_path());
                self.log(&path, &points2d(&pts).with_labels(labels).with_colors(colours).with_radii([4.0f32]));
                self.at(stamp_s);
                self.text(
                    "log/tracker",
                    &format!("{step}: {tracker} reinitialised with {} points on frame {frame_seq}", points.len()),
                    rr::TextLogLevel::INFO,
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
                    rr::TextLogLevel::INFO,
                );
            }
            Entry::SkillFeedback { step: _, feedback } => self.on_feedback(feedback),
            Entry::SkillResult { step, result } => {
                let level =
                    if result.outcome == Outcome::Succeeded { rr::TextLogLevel::INFO } else { rr::TextLogLevel::WARN };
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
                self.text("log/events", &format!("{at}: {what}"), rr::TextLogLevel::INFO);
            }
            Entry::StepOutcome { step, completed, cause, attempts } => {
                let level = if *completed { rr::TextLogLevel::INFO } else { rr::TextLogLevel::WARN };
                let text = format!(
                    "step {step}: {}{} after {attempts} attempt(s)",
                    if *completed { "completed" } else { "not completed" },
                    cause.as_ref().map(|c| format!(" ({c})")).unwrap_or_default()
                );
                self.text("log/steps", &text, level);
            }
            Entry::OperatorLabel { step, completed, cause, note, who, .. } => {
                let text = format!(
                    "step {step}: labelled {} by {who}{}{}",
                    if *completed { "completed" } else { "failed" },
                    cause.as_ref().map(|c| format!(" ({c})")).unwrap_or_default(),
                    if note.is_empty() { String::new() } else { format!(": {note}") }
                );
                self.text("log/steps", &text, rr::TextLogLevel::INFO);
            }
            Entry::Note { text } => self.text("log/notes", text, rr::TextLogLevel::DEBUG),
        }
    }

    fn on_answer(&mut self, step: &str, answer: &SelectAnswer, latency_ms: f64) {
        let mut pts = Vec::new();
        let mut labels = Vec::new();
        let mut colours = Vec::new();
        for s in &answer.selections {
            let role = s.role.as_str();
            let query = self.queries.get(role).cloned().unwrap_or_default();
            for p in &s.points {
                pts.push(*p);
                labels.push(format!("{role}: {query}"));
                colours.push(role_colour(role, false));
            }
        }
        self.text(
            "log/planner",
            &format!("{step}: answered in {latency_ms:.0} ms: {}", answer.raw),
            rr::TextLogLevel::INFO,
        );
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
        self.log(&format!("{cam}/grounded"), &rr::Boxes2D::from_half_sizes(std::iter::empty::<[f32; 2]>()));
        self.log("world/grounded", &rr::Boxes3D::from_half_sizes(std::iter::empty::<[f32; 3]>()));
        for role in ["object", "destination"] {
            self.log(&format!("world/clouds/{role}"), &rr::Points3D::new(std::iter::empty::<[f32; 3]>()));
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
                    rr::TextLogLevel::WARN,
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
        let colours: Vec<rr::Color> = f.prompts.iter().map(|p| role_colour(&p.role, p.visible)).collect();
        self.log(
            &format!("{cam}/tracked"),
            &points2d(&pts).with_labels(labels).with_colors(colours).with_radii([4.0f32]),
        );
        let grounded: Vec<_> = f.grounded.iter().filter_map(|g| g.box_2d.map(|b| (g, b))).collect();
        let boxes = rr::Boxes2D::from_mins_and_sizes(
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
        let b3 = rr::Boxes3D::from_centers_and_half_sizes(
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
            rr::Quaternion::from_xyzw([q.i as f32, q.j as f32, q.k as f32, q.w as f32])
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
                    &rr::Points3D::new(pts).with_colors([role_colour(role, true)]).with_radii([0.002f32]),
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
                    self.log(&path, &rr::Scalars::single(*q));
                }
            }
            self.log("robot/gripper_target_m", &rr::Scalars::single(t.gripper_width_m));
        }
        self.on_state(&f.state);
        self.at(f.state.stamp_s);
        self.text(
            "log/skill",
            &format!("chunk {} ({:?}): {} targets executed", f.chunk_index, f.phase, f.executed.len()),
            rr::TextLogLevel::DEBUG,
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

fn transform(t: &Isometry3<f64>) -> rr::Transform3D {
    let v = t.translation.vector;
    let q = t.rotation.coords;
    rr::Transform3D::from_translation_rotation(
        [v.x as f32, v.y as f32, v.z as f32],
        rr::Quaternion::from_xyzw([q.x as f32, q.y as f32, q.z as f32, q.w as f32]),
    )
}

fn points2d(pts: &[PixelPoint]) -> rr::Points2D {
    rr::Points2D::new(pts.iter().map(|p| [p.x_px as f32 + 0.5, p.y_px as f32 + 0.5]))
}

/// Object magenta, destination cyan; greyed when hidden.
fn role_colour(role: &str, visible: bool) -> rr::Color {
    match (role, visible) {
        (_, false) => rr::Color::from_rgb(128, 128, 128),
        ("destination", true) => rr::Color::from_rgb(0, 220, 255),
        _ => rr::Color::from_rgb(255, 0, 200),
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
    let mm: Vec<u16> = d.data.iter().map(|v| gam_memory::depth_to_mm(*v)).collect();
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
