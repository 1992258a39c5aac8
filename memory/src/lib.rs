//! gam-memory: the episode memory of the orchestrator.
//!
//! It owns what an episode remembers and how that is persisted: keyframes (a camera
//! frame with the robot state it was taken at, labelled `start`, `step:<id>:end`, ...)
//! under a bounded budget, and an ordered log of text records ([`Entry`]: planner
//! requests and answers, tracker reinits, skill goals, feedback and results, scripted
//! events, step outcomes, notes). It talks to no one: the orchestrator feeds it, the
//! planners read context frames from it, and at episode end it is written under the run
//! directory ([`EpisodeMemory::save`]) and can be read back ([`EpisodeMemory::load`]).
//!
//! The executor feeds it through an [`EpisodeStream`]: one typed stream of
//! [`EpisodeEvent`]s (step started, selection judged, tracker reinit, skill feedback,
//! outcome, keyframe, event applied, ...) that the memory and every
//! [`EpisodeSubscriber`] (the rerun recorder of `gam-rerun`, the run's trace) take in
//! the same order.
//!
//! # Keyframe budget
//!
//! At most [`MemoryConfig::keyframe_budget`] keyframes are held; a budget below
//! [`MIN_KEYFRAME_BUDGET`] (3) behaves as 3. When adding a keyframe would exceed the
//! budget, keyframes are evicted, one at a time, before the new one is added:
//!
//! - the **first** keyframe of the episode (index 0, normally `start`) is never evicted:
//!   memory-dependent tasks ("put it back where it was") need the initial scene;
//! - the [`NEWEST_KEPT`] (2) **newest** keyframes, the one being added included, are
//!   never evicted: the current step's context is its own boundary and the one before;
//! - of the others, the **oldest** (lowest index) goes first.
//!
//! The memory therefore always holds the first keyframe and the newest `budget - 1`
//! ones. An evicted keyframe leaves an [`Entry::Note`] (`keyframe 3 (step:x:end)
//! evicted: budget 16`); its index is never reused, and queries that would have
//! returned it ([`EpisodeMemory::keyframe`], [`EpisodeMemory::keyframe_at_step`])
//! return `None`. Entries are never evicted.
//!
//! # Clock
//!
//! Every entry is stamped with the stamp of the latest robot state the memory has seen:
//! the state of a keyframe, the state inside a skill feedback, or one handed to
//! [`EpisodeMemory::observe_state`]. Before any state it is 0.
//!
//! # On disk
//!
//! [`EpisodeMemory::save`] writes, under a directory of its own:
//!
//! ```text
//! episode.json                      version, episode id, config, keyframe metadata, entries
//! keyframes/003_step-x-end.png      RGB, 8 bits per channel
//! keyframes/003_depth.png           depth, 16-bit grey, millimetres, 0 = invalid
//! keyframes/003_instance.png        instance ids, 16-bit grey (only when the frame had them)
//! ```
//!
//! The RGB file name is the keyframe index (3 digits at least) and the label with every
//! run of characters other than ASCII letters, digits and `-` turned into one `-` (at
//! most 48 characters; a label that would read `depth`, `instance` or nothing gets a
//! `kf-` prefix). Depth is rounded to the millimetre and clamped to 1..=65535 mm; NaN,
//! infinite and non-positive depths are stored as 0 and read back as NaN. File names are
//! recorded in `episode.json`; files of keyframes evicted since an earlier save into the
//! same directory are left there and ignored.

#![warn(missing_docs)]

mod entry;
mod event;
mod persist;

use serde::{Deserialize, Serialize};

use gam_core::wire::{Frame, RobotState};

pub use entry::{ContextRef, Entry, PlannerRequestRecord, RecordedEntry};
pub use event::{EpisodeEvent, EpisodeStream, EpisodeSubscriber, Fanout, SinkReport};
pub use persist::{
    depth_from_mm, depth_to_mm, sanitize_label, EpisodeRecord, KeyframeInfo, EPISODE_FILE, FORMAT_VERSION,
    KEYFRAMES_DIR,
};

/// The smallest effective keyframe budget: the first keyframe plus the [`NEWEST_KEPT`] newest.
pub const MIN_KEYFRAME_BUDGET: usize = 1 + NEWEST_KEPT;

/// How many of the newest keyframes (the one being added included) eviction never touches.
pub const NEWEST_KEPT: usize = 2;

/// The keyframe labels the orchestrator uses.
pub mod labels {
    /// The keyframe taken at episode start.
    pub const START: &str = "start";

    /// The keyframe taken when step `step` ends: `step:<step>:end`.
    pub fn step_end(step: &str) -> String {
        format!("step:{step}:end")
    }

    /// The keyframe taken when step `step` starts: `step:<step>:start`.
    pub fn step_start(step: &str) -> String {
        format!("step:{step}:start")
    }
}

/// What went wrong saving or loading an episode memory. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum MemoryError {
    /// Reading or writing a file or directory failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// `episode.json` does not parse or does not match the schema.
    #[error("{path}:{line}:{column}: field `{field}`: {message}")]
    Json {
        /// The file.
        path: String,
        /// 1-based line of the error.
        line: usize,
        /// 1-based column of the error.
        column: usize,
        /// The field path (`keyframes[0].state.seq`), `.` for the document itself.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// `episode.json` was written by a format version this crate does not read.
    #[error("{path}: unsupported memory format version {got} (this crate reads {expected})")]
    UnsupportedVersion {
        /// The file.
        path: String,
        /// The version found.
        got: u64,
        /// The version this crate reads and writes.
        expected: u32,
    },
    /// A PNG could not be encoded or decoded.
    #[error("{path}: png: {message}")]
    Png {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// The contents are readable but inconsistent (sizes, orders, pixel formats).
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// A camera frame remembered with the robot state it was taken at.
#[derive(Debug, Clone, PartialEq)]
pub struct Keyframe {
    /// Index in the episode, from 0, never reused (not a position in a list).
    pub index: usize,
    /// What the keyframe marks: `start`, `step:<id>:end`, ... (see [`labels`]).
    pub label: String,
    /// The task-graph step it belongs to, if any.
    pub step: Option<String>,
    /// The frame: RGB, metric depth, optionally instance ids, with its header.
    pub frame: Frame,
    /// The robot state at the keyframe.
    pub state: RobotState,
    /// The robot (simulated) time of the keyframe: `state.stamp_s`.
    pub stamp_s: f64,
}

/// How much an episode memory keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MemoryConfig {
    /// Keyframes held at most (values below [`MIN_KEYFRAME_BUDGET`] behave as it).
    pub keyframe_budget: usize,
    /// Whether skill feedback entries are kept (one per executed chunk).
    pub keep_feedback: bool,
}

impl Default for MemoryConfig {
    fn default() -> Self {
        Self { keyframe_budget: 16, keep_feedback: true }
    }
}

impl MemoryConfig {
    /// The budget eviction works with: `keyframe_budget`, at least [`MIN_KEYFRAME_BUDGET`].
    pub fn effective_budget(&self) -> usize {
        self.keyframe_budget.max(MIN_KEYFRAME_BUDGET)
    }
}

/// The memory of one episode: keyframes under a budget and an ordered log of entries.
#[derive(Debug, Clone)]
pub struct EpisodeMemory {
    episode_id: String,
    config: MemoryConfig,
    /// Held keyframes, by increasing index.
    keyframes: Vec<Keyframe>,
    next_keyframe_index: usize,
    entries: Vec<RecordedEntry>,
    next_seq: u64,
    stamp_s: f64,
}

impl EpisodeMemory {
    /// An empty memory for episode `episode_id`.
    pub fn new(episode_id: &str, config: MemoryConfig) -> Self {
        Self {
            episode_id: episode_id.to_string(),
            config,
            keyframes: Vec::new(),
            next_keyframe_index: 0,
            entries: Vec::new(),
            next_seq: 0,
            stamp_s: 0.0,
        }
    }

    /// The episode's id.
    pub fn episode_id(&self) -> &str {
        &self.episode_id
    }

    /// The configuration.
    pub fn config(&self) -> &MemoryConfig {
        &self.config
    }

    /// The stamp the next entry gets: that of the latest robot state seen, seconds.
    pub fn stamp_s(&self) -> f64 {
        self.stamp_s
    }

    /// Notes a robot state: later entries are stamped with its stamp.
    pub fn observe_state(&mut self, state: &RobotState) {
        self.stamp_s = state.stamp_s;
    }

    /// Adds a keyframe (evicting older ones as the budget requires, see the crate docs),
    /// records an [`Entry::Keyframe`] for it and returns its index. Indices count up
    /// from 0 and are never reused.
    pub fn add_keyframe(&mut self, label: &str, step: Option<&str>, frame: Frame, state: RobotState) -> usize {
        let index = self.next_keyframe_index;
        self.next_keyframe_index += 1;
        self.stamp_s = state.stamp_s;
        self.make_room_for_one();
        let step = step.map(str::to_string);
        self.keyframes.push(Keyframe {
            index,
            label: label.to_string(),
            step: step.clone(),
            frame,
            stamp_s: state.stamp_s,
            state,
        });
        self.record(Entry::Keyframe { keyframe: index, label: label.to_string(), step });
        index
    }

    /// Evicts keyframes until one more fits the budget.
    fn make_room_for_one(&mut self) {
        let budget = self.config.effective_budget();
        while self.keyframes.len() + 1 > budget {
            // Positions: 0 is the first keyframe (protected); the last NEWEST_KEPT - 1 held
            // ones are, with the one being added, the newest (protected).
            let protected_tail = NEWEST_KEPT - 1;
            if self.keyframes.len() < 2 + protected_tail {
                break;
            }
            let victim = self.keyframes.remove(1);
            tracing::debug!(episode = %self.episode_id, index = victim.index, label = %victim.label, budget, "keyframe evicted");
            self.record(Entry::Note {
                text: format!("keyframe {} ({}) evicted: budget {budget}", victim.index, victim.label),
            });
        }
    }

    /// Appends an entry with the next `seq` and the current stamp. A skill feedback
    /// first advances the stamp to its state's; with `keep_feedback` off it is then dropped.
    /// The object clouds of a feedback are not kept (a recording gets them from the
    /// [`EpisodeStream`]).
    pub fn record(&mut self, mut entry: Entry) {
        if let Entry::SkillFeedback { feedback, .. } = &mut entry {
            self.stamp_s = feedback.state.stamp_s;
            feedback.clouds.clear();
            if !self.config.keep_feedback {
                return;
            }
        }
        self.entries.push(RecordedEntry { seq: self.next_seq, stamp_s: self.stamp_s, entry });
        self.next_seq += 1;
    }

    /// Appends an [`Entry::Note`].
    pub fn note(&mut self, text: impl Into<String>) {
        self.record(Entry::Note { text: text.into() });
    }

    /// The first keyframe of the episode (never evicted).
    pub fn first_keyframe(&self) -> Option<&Keyframe> {
        self.keyframes.first().filter(|k| k.index == 0)
    }

    /// The latest held keyframe of step `step` (the one taken at its boundary); `None`
    /// when there is none or it was evicted.
    pub fn keyframe_at_step(&self, step: &str) -> Option<&Keyframe> {
        self.keyframes.iter().rev().find(|k| k.step.as_deref() == Some(step))
    }

    /// The latest held keyframe with label `label`.
    pub fn keyframe_labelled(&self, label: &str) -> Option<&Keyframe> {
        self.keyframes.iter().rev().find(|k| k.label == label)
    }

    /// The `n` newest held keyframes, newest last (fewer when fewer are held).
    pub fn last_keyframes(&self, n: usize) -> Vec<&Keyframe> {
        let start = self.keyframes.len().saturating_sub(n);
        self.keyframes[start..].iter().collect()
    }

    /// The keyframe with index `index`, if it is held.
    pub fn keyframe(&self, index: usize) -> Option<&Keyframe> {
        self.keyframes.binary_search_by_key(&index, |k| k.index).ok().map(|i| &self.keyframes[i])
    }

    /// The held keyframes, oldest first.
    pub fn keyframes(&self) -> &[Keyframe] {
        &self.keyframes
    }

    /// The index the next keyframe will get (= keyframes added so far).
    pub fn next_keyframe_index(&self) -> usize {
        self.next_keyframe_index
    }

    /// All entries, in order of increasing `seq`.
    pub fn entries(&self) -> &[RecordedEntry] {
        &self.entries
    }
}

/// Deterministic frames and robot states for tests of this crate and of sinks.
#[cfg(any(test, feature = "test-support"))]
#[allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]
pub mod test_support {
    use gam_core::wire::{FrameHeader, PROTOCOL_VERSION};
    use gam_core::{DepthImage, Intrinsics, Pose, Rgb8Image};

    use super::*;

    /// A small synthetic frame whose pixels depend on `seed`; depth has NaNs.
    pub fn frame(seed: u64, width: u32, height: u32) -> Frame {
        let mut rgb = Rgb8Image::filled(width, height, 0);
        let mut depth = DepthImage::filled(width, height, 0.0);
        for row in 0..height {
            for col in 0..width {
                let v = (u64::from(row) * 31 + u64::from(col) * 17 + seed * 101) % 256;
                rgb.put(col, row, [v as u8, (v as u8).wrapping_mul(3), 255 - v as u8]);
                let i = depth.index(col, row);
                depth.data[i] = if (row + col + seed as u32) % 7 == 0 {
                    f32::NAN
                } else {
                    0.3 + 0.001_37 * (row * width + col) as f32 + 0.01 * seed as f32
                };
            }
        }
        Frame {
            header: FrameHeader {
                v: PROTOCOL_VERSION,
                camera: "front".into(),
                seq: 100 + seed,
                stamp_s: 0.1 * seed as f64,
                intrinsics: Intrinsics::from_hfov(width, height, 1.1),
                T_base_camera: Pose::from_xyz_rpy([0.9, 0.1, 0.7], [-2.3, 0.01, 1.6]),
            },
            rgb,
            depth,
            instance: None,
        }
    }

    /// A robot state at `stamp_s`.
    pub fn state(seq: u64, stamp_s: f64) -> RobotState {
        RobotState {
            v: PROTOCOL_VERSION,
            seq,
            stamp_s,
            q_rad: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785 + 0.001 * seq as f64],
            gripper_width_m: 0.08,
        }
    }
}

#[cfg(test)]
mod tests {
    use gam_core::skill_wire::{Outcome, Phase, SkillFeedback, SkillGoal, SkillResult};
    use gam_core::wire::{SimEvent, PROTOCOL_VERSION};

    use super::test_support::{frame, state};
    use super::*;

    fn memory_with_steps(budget: usize, steps: usize) -> EpisodeMemory {
        let mut m = EpisodeMemory::new("ep-1", MemoryConfig { keyframe_budget: budget, keep_feedback: true });
        m.add_keyframe(labels::START, None, frame(0, 8, 6), state(0, 0.0));
        for s in 1..=steps {
            let step = format!("s{s}");
            m.add_keyframe(&labels::step_end(&step), Some(&step), frame(s as u64, 8, 6), state(s as u64, s as f64));
        }
        m
    }

    #[test]
    fn queries_first_at_step_and_last_n() {
        let m = memory_with_steps(16, 3);
        assert_eq!(m.first_keyframe().unwrap().label, "start");
        assert_eq!(m.first_keyframe().unwrap().index, 0);
        let k = m.keyframe_at_step("s2").unwrap();
        assert_eq!((k.index, k.label.as_str(), k.stamp_s), (2, "step:s2:end", 2.0));
        assert!(m.keyframe_at_step("nope").is_none());
        let last: Vec<usize> = m.last_keyframes(2).iter().map(|k| k.index).collect();
        assert_eq!(last, [2, 3]);
        assert_eq!(m.last_keyframes(10).len(), 4);
        assert!(m.last_keyframes(0).is_empty());
        assert_eq!(m.keyframe(1).unwrap().step.as_deref(), Some("s1"));
        assert!(m.keyframe(4).is_none());
        assert_eq!(m.keyframe_labelled("step:s3:end").unwrap().index, 3);
        // The latest keyframe of a step wins.
        let mut m = m;
        m.add_keyframe("step:s2:retry", Some("s2"), frame(9, 8, 6), state(9, 4.0));
        assert_eq!(m.keyframe_at_step("s2").unwrap().index, 4);
        // Empty memory.
        let empty = EpisodeMemory::new("e", MemoryConfig::default());
        assert!(empty.first_keyframe().is_none() && empty.last_keyframes(3).is_empty());
    }

    #[test]
    fn eviction_under_budget_of_four_keeps_first_and_newest() {
        let m = memory_with_steps(4, 6); // keyframes 0..=6 added
        let held: Vec<usize> = m.keyframes().iter().map(|k| k.index).collect();
        assert_eq!(held, [0, 4, 5, 6], "first + newest budget-1");
        assert_eq!(m.next_keyframe_index(), 7);
        assert_eq!(m.first_keyframe().unwrap().label, "start");
        // Evicted steps answer None; held ones keep their indices.
        for s in ["s1", "s2", "s3"] {
            assert!(m.keyframe_at_step(s).is_none(), "{s}");
        }
        assert_eq!(m.keyframe_at_step("s4").unwrap().index, 4);
        assert!(m.keyframe(2).is_none());
        assert_eq!(m.keyframe(5).unwrap().label, "step:s5:end");
        // One note per eviction, in order, before the keyframe that caused it.
        let notes: Vec<&str> = m
            .entries()
            .iter()
            .filter_map(|e| match &e.entry {
                Entry::Note { text } => Some(text.as_str()),
                _ => None,
            })
            .collect();
        assert_eq!(
            notes,
            [
                "keyframe 1 (step:s1:end) evicted: budget 4",
                "keyframe 2 (step:s2:end) evicted: budget 4",
                "keyframe 3 (step:s3:end) evicted: budget 4",
            ]
        );
        let kinds: Vec<&str> = m.entries().iter().map(|e| e.entry.kind()).collect();
        assert_eq!(kinds[4..7], ["note", "keyframe", "note"]);
        match &m.entries()[5].entry {
            Entry::Keyframe { keyframe, .. } => assert_eq!(*keyframe, 4),
            other => panic!("{other:?}"),
        }
        // Every added keyframe has its Keyframe entry, evicted or not.
        assert_eq!(kinds.iter().filter(|k| **k == "keyframe").count(), 7);
    }

    #[test]
    fn tiny_budgets_behave_as_three() {
        for budget in [0, 1, 2, 3] {
            let m = memory_with_steps(budget, 5);
            let held: Vec<usize> = m.keyframes().iter().map(|k| k.index).collect();
            assert_eq!(held, [0, 4, 5], "budget {budget}");
        }
    }

    #[test]
    fn entries_are_ordered_with_increasing_seq_and_stamped() {
        let mut m = memory_with_steps(16, 1);
        let request = PlannerRequestRecord {
            context: vec![
                ContextRef { keyframe: 0, label: "start".into() },
                ContextRef { keyframe: 1, label: "x".into() },
            ],
            frame_seq: 2,
            queries: Vec::new(),
        };
        m.record(Entry::PlannerRequest { step: "s2".into(), request });
        let fb_state = state(7, 1.75);
        m.record(Entry::SkillFeedback {
            step: "s2".into(),
            feedback: SkillFeedback {
                goal_id: "g".into(),
                chunk_index: 0,
                phase: Phase::Approach,
                grounded: vec![],
                prompts: vec![],
                frame_seq: 3,
                state: fb_state,
                executed: vec![],
                clouds: vec![],
            },
        });
        m.note("after feedback");
        m.observe_state(&state(8, 2.5));
        m.record(Entry::StepOutcome { step: "s2".into(), completed: true, cause: None, attempts: 1 });
        let seqs: Vec<u64> = m.entries().iter().map(|e| e.seq).collect();
        assert_eq!(seqs, (0..seqs.len() as u64).collect::<Vec<_>>());
        assert!(m.entries().windows(2).all(|w| w[0].seq < w[1].seq));
        let stamps: Vec<f64> = m.entries().iter().map(|e| e.stamp_s).collect();
        assert_eq!(stamps, [0.0, 1.0, 1.0, 1.75, 1.75, 2.5]);
        assert_eq!(m.entries()[3].entry.step(), Some("s2"));

        // Without feedback: dropped, but the clock still advances and seq stays dense.
        let mut m = EpisodeMemory::new("e", MemoryConfig { keep_feedback: false, ..MemoryConfig::default() });
        m.note("a");
        let feedback = SkillFeedback {
            goal_id: "g".into(),
            chunk_index: 0,
            phase: Phase::Grasp,
            grounded: vec![],
            prompts: vec![],
            frame_seq: 1,
            state: state(1, 3.0),
            executed: vec![],
            clouds: vec![],
        };
        m.record(Entry::SkillFeedback { step: "s".into(), feedback });
        m.note("b");
        assert_eq!(m.entries().len(), 2);
        assert_eq!((m.entries()[1].seq, m.entries()[1].stamp_s), (1, 3.0));
    }

    #[test]
    fn entries_are_tagged_json() {
        let e = RecordedEntry {
            seq: 4,
            stamp_s: 1.5,
            entry: Entry::SkillResult {
                step: "s1".into(),
                result: SkillResult {
                    goal_id: "g1".into(),
                    outcome: Outcome::Succeeded,
                    cause: None,
                    message: String::new(),
                    chunks: 3,
                    duration_s: 2.0,
                },
            },
        };
        let json = serde_json::to_string(&e).unwrap();
        assert!(json.contains(r#""entry":{"type":"skill_result","step":"s1""#), "{json}");
        assert_eq!(serde_json::from_str::<RecordedEntry>(&json).unwrap(), e);
        let ev = Entry::Event {
            event: SimEvent::CoverBlocks { covers: vec![], shuffle_blocks: true, seed: 3 },
            at: "after:s1".into(),
        };
        let json = serde_json::to_string(&ev).unwrap();
        assert!(json.starts_with(r#"{"type":"event","event":{"type":"cover_blocks""#), "{json}");
        let goal = Entry::SkillGoal {
            step: "s1".into(),
            goal: SkillGoal {
                v: PROTOCOL_VERSION,
                goal_id: "g".into(),
                operation: "pick".into(),
                targets: vec![],
                limits: Default::default(),
                preempt: false,
                report_clouds: false,
            },
        };
        assert_eq!(goal.kind(), "skill_goal");
        assert!(serde_json::to_string(&goal).unwrap().contains(r#""type":"skill_goal""#));
    }
}
