//! The typed event stream of an episode: what the executor saw, in the order it saw it,
//! and the [`EpisodeStream`] that hands each event to the memory and to every
//! [`EpisodeSubscriber`] (a recording, a live viewer, the human-readable trace).

use std::sync::Arc;

use gam_core::wire::{Frame, RobotState};

use crate::{Entry, EpisodeMemory};

/// One thing that happened in an episode. The executor emits these and nothing else;
/// the memory, the recording and the trace each take what they need from them.
#[derive(Debug, Clone, PartialEq)]
pub enum EpisodeEvent {
    /// An attempt at a scored step begins (`attempt` counts from 1).
    StepStarted {
        /// The scored step (`take#2` for the second iteration of a repeated step).
        step: String,
        /// The attempt.
        attempt: u32,
        /// What the step asks of the robot (its operation).
        operation: String,
    },
    /// A step is not run: the episode was aborted, or a step it depends on failed.
    StepSkipped {
        /// The step.
        step: String,
        /// Why, in words (`episode aborted`, `a dependency failed`).
        reason: String,
    },
    /// A robot state (after the reset, inside a skill feedback): the clock advances to it.
    State(RobotState),
    /// A camera frame that is not a keyframe (the planner's frame, the frame after a
    /// skill chunk); only sent when a subscriber [wants frames](EpisodeSubscriber::wants_frames).
    Frame {
        /// The frame (shared: a recording hands it to its writer thread without a copy).
        frame: Arc<Frame>,
        /// Whether its depth matters to the subscriber (the planner's frame).
        with_depth: bool,
    },
    /// A keyframe: the memory keeps it under its budget, a recording logs it.
    Keyframe {
        /// Its label (`start`, `step:<id>:end`).
        label: String,
        /// Its step, if any.
        step: Option<String>,
        /// The frame.
        frame: Frame,
        /// The robot state it was taken at.
        state: RobotState,
    },
    /// The evaluator judged a selected target wrong (simulation only); the memory keeps
    /// it as a note.
    SelectionWrong {
        /// The scored step.
        step: String,
        /// The target's role.
        role: String,
        /// Why, in words.
        why: String,
    },
    /// A log entry: planner requests, answers and exchanges, tracker reinits, skill goals,
    /// feedback and results, scripted events applied, step outcomes, notes.
    Logged(Entry),
    /// A line for people only (a planner that could not begin the episode); not logged.
    Notice(String),
}

impl EpisodeEvent {
    /// The robot-state stamp this event carries, if it moves the episode's clock.
    fn stamp_s(&self) -> Option<f64> {
        match self {
            EpisodeEvent::State(s) | EpisodeEvent::Keyframe { state: s, .. } => Some(s.stamp_s),
            EpisodeEvent::Logged(Entry::SkillFeedback { feedback, .. }) => Some(feedback.state.stamp_s),
            _ => None,
        }
    }
}

/// A consumer of an episode's events. Calls must not block for long: a subscriber that
/// is slow or gone drops data rather than stall the episode, and says so in
/// [`EpisodeSubscriber::close`].
pub trait EpisodeSubscriber: Send + std::fmt::Debug {
    /// An event, stamped with the episode's clock (the latest robot state's stamp, this
    /// event's own when it carries one). A skill feedback still carries its object
    /// clouds here; the memory drops them.
    fn event(&mut self, stamp_s: f64, event: &EpisodeEvent);
    /// Whether it wants [`EpisodeEvent::Frame`]s and the object clouds of skill feedback
    /// (a recording does); the executor fetches and asks for them only then.
    fn wants_frames(&self) -> bool {
        false
    }
    /// Flushes and stops; an error when it died before.
    fn close(&mut self) -> Result<SinkReport, String> {
        Ok(SinkReport::default())
    }
}

/// What a closed [`EpisodeSubscriber`] reports.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SinkReport {
    /// Writes the subscriber could not carry out (the first is in `first_error`).
    pub failed_writes: usize,
    /// The first failed write.
    pub first_error: Option<String>,
}

/// Several subscribers as one (a recording and an operator page, for one
/// [`EpisodeStream::subscribe`] slot): each gets every event in order; it wants frames
/// when any does; closing closes all and reports the failed writes of all, the first
/// error first.
#[derive(Debug, Default)]
pub struct Fanout(pub Vec<Box<dyn EpisodeSubscriber>>);

impl EpisodeSubscriber for Fanout {
    fn event(&mut self, stamp_s: f64, event: &EpisodeEvent) {
        for s in &mut self.0 {
            s.event(stamp_s, event);
        }
    }

    fn wants_frames(&self) -> bool {
        self.0.iter().any(|s| s.wants_frames())
    }

    fn close(&mut self) -> Result<SinkReport, String> {
        let mut report = SinkReport::default();
        let mut died = None;
        for s in &mut self.0 {
            match s.close() {
                Ok(r) => {
                    report.failed_writes += r.failed_writes;
                    if report.first_error.is_none() {
                        report.first_error = r.first_error;
                    }
                }
                Err(e) => {
                    died.get_or_insert(e);
                }
            }
        }
        died.map_or(Ok(report), Err)
    }
}

/// One episode's event stream: the memory and the subscribers, fed in order.
///
/// For each event the subscribers come first (with the event's stamp), then the memory
/// takes it; the entries the memory derives from it (the keyframe entry, eviction and
/// selection notes) then go to the subscribers as [`EpisodeEvent::Logged`].
#[derive(Debug)]
pub struct EpisodeStream<'a> {
    memory: EpisodeMemory,
    subscribers: Vec<Box<dyn EpisodeSubscriber + 'a>>,
}

impl<'a> EpisodeStream<'a> {
    /// A stream into `memory`.
    pub fn new(memory: EpisodeMemory) -> Self {
        Self { memory, subscribers: Vec::new() }
    }

    /// Adds a subscriber: it gets every event from now on.
    pub fn subscribe(&mut self, subscriber: Box<dyn EpisodeSubscriber + 'a>) {
        self.subscribers.push(subscriber);
    }

    /// The memory as it stands (context keyframes for the planner, the episode id).
    pub fn memory(&self) -> &EpisodeMemory {
        &self.memory
    }

    /// Whether a subscriber wants frames and object clouds.
    pub fn wants_frames(&self) -> bool {
        self.subscribers.iter().any(|s| s.wants_frames())
    }

    /// Hands `event` to the subscribers and to the memory.
    pub fn emit(&mut self, event: EpisodeEvent) {
        let stamp_s = event.stamp_s().unwrap_or(self.memory.stamp_s());
        for s in &mut self.subscribers {
            s.event(stamp_s, &event);
        }
        let derived = self.memory.apply(event);
        let stamp_s = self.memory.stamp_s();
        for entry in derived {
            let event = EpisodeEvent::Logged(entry);
            for s in &mut self.subscribers {
                s.event(stamp_s, &event);
            }
        }
    }

    /// Logs an entry (shorthand for [`EpisodeEvent::Logged`]).
    pub fn log(&mut self, entry: Entry) {
        self.emit(EpisodeEvent::Logged(entry));
    }

    /// Logs an [`Entry::Note`].
    pub fn note(&mut self, text: impl Into<String>) {
        self.log(Entry::Note { text: text.into() });
    }

    /// Closes every subscriber (a recording flushes its file) and gives the memory back
    /// with what each subscriber reported, in the order they were added.
    pub fn finish(mut self) -> (EpisodeMemory, Vec<Result<SinkReport, String>>) {
        let reports = self.subscribers.iter_mut().map(|s| s.close()).collect();
        (self.memory, reports)
    }
}

impl EpisodeMemory {
    /// Takes one event: a state moves the clock, a keyframe is kept, a log entry is
    /// recorded, a wrong selection becomes a note; the rest is not memory's. Returns the
    /// entries it derived (the keyframe's entry, eviction and selection notes), not the
    /// logged entry itself.
    pub fn apply(&mut self, event: EpisodeEvent) -> Vec<Entry> {
        let from = self.entries.len();
        match event {
            EpisodeEvent::State(state) => {
                self.observe_state(&state);
                return Vec::new();
            }
            EpisodeEvent::Logged(entry) => {
                self.record(entry);
                return Vec::new();
            }
            EpisodeEvent::Keyframe { label, step, frame, state } => {
                self.add_keyframe(&label, step.as_deref(), frame, state);
            }
            EpisodeEvent::SelectionWrong { step, role, why } => {
                self.note(format!("selection check on {step}: {role}: wrong: {why}"));
            }
            EpisodeEvent::StepStarted { .. }
            | EpisodeEvent::StepSkipped { .. }
            | EpisodeEvent::Frame { .. }
            | EpisodeEvent::Notice(_) => return Vec::new(),
        }
        self.entries[from..].iter().map(|e| e.entry.clone()).collect()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::*;
    use crate::test_support::{frame, state};
    use crate::MemoryConfig;

    /// Keeps what it was handed.
    #[derive(Debug, Default, Clone)]
    struct Seen(Arc<Mutex<Vec<(f64, String)>>>);

    impl EpisodeSubscriber for Seen {
        fn event(&mut self, stamp_s: f64, event: &EpisodeEvent) {
            let what = match event {
                EpisodeEvent::Logged(e) => format!("logged {}", e.kind()),
                EpisodeEvent::Keyframe { label, .. } => format!("keyframe {label}"),
                EpisodeEvent::State(_) => "state".into(),
                other => format!("{other:?}").split([' ', '(']).next().unwrap_or("").to_owned(),
            };
            self.0.lock().unwrap().push((stamp_s, what));
        }
    }

    /// Dies on close.
    #[derive(Debug)]
    struct Dies;

    impl EpisodeSubscriber for Dies {
        fn event(&mut self, _: f64, _: &EpisodeEvent) {}
        fn close(&mut self) -> Result<SinkReport, String> {
            Err("writer gone".into())
        }
    }

    #[test]
    fn a_fanout_feeds_every_subscriber_and_reports_a_death() {
        let (a, b) = (Seen::default(), Seen::default());
        let mut fan = Fanout(vec![Box::new(a.clone()), Box::new(b.clone())]);
        fan.event(1.5, &EpisodeEvent::State(state(3, 1.5)));
        assert_eq!(a.0.lock().unwrap().as_slice(), [(1.5, "state".to_owned())]);
        assert_eq!(b.0.lock().unwrap().as_slice(), [(1.5, "state".to_owned())]);
        assert!(!fan.wants_frames());
        assert_eq!(fan.close().unwrap(), SinkReport::default());
        let mut dying = Fanout(vec![Box::new(a), Box::new(Dies)]);
        assert_eq!(dying.close().unwrap_err(), "writer gone");
    }

    #[test]
    fn subscribers_see_each_event_then_what_the_memory_derived_from_it() {
        let seen = Seen::default();
        let config = MemoryConfig { keyframe_budget: 3, ..MemoryConfig::default() };
        let mut stream = EpisodeStream::new(EpisodeMemory::new("ep", config));
        stream.subscribe(Box::new(seen.clone()));
        assert!(!stream.wants_frames());
        stream.emit(EpisodeEvent::Keyframe {
            label: "start".into(),
            step: None,
            frame: frame(0, 8, 6),
            state: state(0, 0.5),
        });
        stream.emit(EpisodeEvent::StepStarted { step: "s".into(), attempt: 1, operation: "pick".into() });
        stream.emit(EpisodeEvent::State(state(1, 1.5)));
        stream.emit(EpisodeEvent::SelectionWrong { step: "s".into(), role: "object".into(), why: "a bowl".into() });
        for k in 1..4 {
            stream.emit(EpisodeEvent::Keyframe {
                label: format!("k{k}"),
                step: None,
                frame: frame(k, 8, 6),
                state: state(k, 2.0 + k as f64),
            });
        }
        let (memory, reports) = stream.finish();
        assert_eq!(reports, vec![Ok(SinkReport::default())]);
        let seen = seen.0.lock().unwrap().clone();
        let names: Vec<&str> = seen.iter().map(|(_, w)| w.as_str()).collect();
        assert_eq!(
            names,
            [
                "keyframe start",
                "logged keyframe",
                "StepStarted",
                "state",
                "SelectionWrong",
                "logged note",
                "keyframe k1",
                "logged keyframe",
                "keyframe k2",
                "logged keyframe",
                "keyframe k3",
                "logged note",
                "logged keyframe",
            ]
        );
        // Stamps: the keyframe's own, then the clock.
        assert_eq!(seen[0].0, 0.5);
        assert_eq!(seen[2].0, 0.5);
        assert_eq!(seen[4].0, 1.5);
        assert_eq!(seen[10].0, 5.0);
        // The memory holds the same entries the subscriber was handed as logged.
        let kinds: Vec<&str> = memory.entries().iter().map(|e| e.entry.kind()).collect();
        assert_eq!(kinds, ["keyframe", "note", "keyframe", "keyframe", "note", "keyframe"]);
        let Entry::Note { text } = &memory.entries()[1].entry else { panic!() };
        assert_eq!(text, "selection check on s: object: wrong: a bowl");
    }
}
