//! Recordings written through the memory and read back.

use gam_core::geometry::{Box2, OrientedBox3};
use gam_core::nalgebra::{UnitQuaternion, Vector3};
use gam_core::skill_wire::{GroundedTarget, ObjectCloud, Phase, PromptPoint};
use gam_core::wire::ActionTarget;

use std::path::PathBuf;

use gam_core::geometry::PixelPoint;
use gam_core::robot::RobotModel;
use gam_core::skill_wire::SkillFeedback;
use gam_memory::Entry;

use super::*;
use gam_memory::test_support::{frame, state};
use gam_memory::{EpisodeEvent, EpisodeMemory, EpisodeStream, MemoryConfig};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gam-rec-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn feedback(seq: u64, frame_seq: u64, stamp_s: f64) -> SkillFeedback {
    let b = OrientedBox3::new(Vector3::new(0.5, 0.0, 0.02), Vector3::new(0.04, 0.04, 0.04), UnitQuaternion::identity());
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
    let mut m = EpisodeStream::new(EpisodeMemory::new("ep-1", MemoryConfig::default()));
    let rec = Recorder::start("ep-1", &target, robot, 0.1).unwrap();
    m.subscribe(Box::new(rec.clone()));
    assert!(m.wants_frames());
    m.emit(EpisodeEvent::Keyframe { label: "start".into(), step: None, frame: frame(0, 64, 48), state: state(0, 0.0) });
    m.log(Entry::PlannerRequest {
        step: "s1".into(),
        request: serde_json::from_value(serde_json::json!({"context": [], "frame_seq": 1, "queries": [{
            "role": "object", "text": "the red block", "form": "object", "referent": null, "candidates": [], "position_m": null
        }]}))
        .unwrap(),
    });
    m.emit(EpisodeEvent::Frame { frame: std::sync::Arc::new(frame(1, 64, 48)), with_depth: true });
    m.log(Entry::PlannerAnswer {
        step: "s1".into(),
        answer: gam_core::planner_wire::SelectAnswer {
            selections: vec![gam_core::planner_wire::Selection {
                role: "object".into(),
                points: vec![gam_core::PixelPoint::new(20.0, 20.0)],
                none: false,
            }],
            raw: "r".into(),
        },
        latency_ms: 1.0,
    });
    m.log(Entry::SkillFeedback { step: "s1".into(), feedback: feedback(1, 101, 0.3) });
    m.emit(EpisodeEvent::Frame { frame: std::sync::Arc::new(frame(4, 64, 48)), with_depth: false });
    m.log(Entry::StepOutcome { step: "s1".into(), completed: true, cause: None, attempts: 1 });
    let (m, reports) = m.finish();
    reports[0].as_ref().unwrap();
    let stats = rec.stats().unwrap();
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
    let mut m = EpisodeStream::new(EpisodeMemory::new("ep-2", MemoryConfig::default()));
    let rec = Recorder::start("ep-2", &target, RobotModel::panda().unwrap(), 0.1).unwrap();
    m.subscribe(Box::new(rec.clone()));
    m.emit(EpisodeEvent::Keyframe { label: "start".into(), step: None, frame: frame(0, 64, 48), state: state(0, 0.0) });
    m.emit(EpisodeEvent::Frame { frame: std::sync::Arc::new(frame(1, 64, 48)), with_depth: false });
    // Frame 101 (0.1 s) was recorded, frame 999 never was.
    m.log(Entry::SkillFeedback { step: "s1".into(), feedback: feedback(1, 101, 0.3) });
    m.log(Entry::SkillFeedback { step: "s1".into(), feedback: feedback(2, 999, 0.6) });
    m.finish().1[0].as_ref().unwrap();
    let stats = rec.stats().unwrap();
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
