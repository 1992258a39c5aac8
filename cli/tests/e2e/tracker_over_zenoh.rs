//! The tracker as its own process (PROTOCOL.md "Tracker"): `gam serve tracker` beside
//! `gam serve world`, a `gam serve skill --tracker zenoh=segment` that sends it every
//! frame, and `gam eval --external --tracker zenoh=segment` whose executor reinitialises
//! it; the report equals the one of the same eval with the tracker inside the skill. A
//! killed tracker fails the next goal with the tracker named, without a hang.

use std::path::Path;
use std::time::{Duration, Instant};

use crate::support::{connect_to_ports, out_dir, spawn_served, spawn_skill, spawn_world};
use gam_bus::skill::SkillClient;
use gam_core::keys::KeySpace;
use gam_core::skill_wire::{FailureCause, FrameRef, Outcome, SkillGoal, SkillLimits, SkillTarget};
use gam_core::PROTOCOL_VERSION;

fn eval(ns: &str, tracker: &str, ports: &[u16], out: &Path) -> serde_json::Value {
    crate::support::eval_restore_layout(ns, &["--tracker", tracker], ports, out)
}

/// The report without the fields that name the tracker spec.
fn without_tracker(v: serde_json::Value) -> serde_json::Value {
    crate::support::without_key(v, "tracker")
}

#[tokio::test(flavor = "multi_thread")]
async fn a_served_tracker_gives_the_report_of_the_embedded_one_and_its_death_is_named() {
    let dir = out_dir("tracker-e2e");
    // The tracker in its own process.
    let ns = "test/tracker-e2e";
    let keys = KeySpace::new(ns).unwrap();
    let (_world, wport) = spawn_world(ns);
    let (mut tracker, tport) = spawn_served("tracker", "segment", ns, wport);
    let tracker_endpoint = format!("tcp/127.0.0.1:{tport}");
    let (_skill, sport) = spawn_skill(ns, wport, &["--tracker", "zenoh=segment", "--connect", &tracker_endpoint]);
    let session = connect_to_ports(&[wport, tport, sport]).await;
    let skill = SkillClient::new(session.clone(), keys.clone(), "gam");
    skill.wait_alive(Duration::from_secs(90)).await.unwrap();
    let served = eval(ns, "zenoh=segment", &[wport, tport, sport], &dir.join("served"));
    assert!(tracker.is_running(), "the tracker process died");

    // The same eval with the tracker inside the skill, in a namespace of its own.
    let ns_local = "test/tracker-e2e-local";
    let (_world_local, wport_local) = spawn_world(ns_local);
    let (_skill_local, sport_local) = spawn_skill(ns_local, wport_local, &["--tracker", "segment"]);
    let local_session = connect_to_ports(&[wport_local, sport_local]).await;
    let local_skill = SkillClient::new(local_session.clone(), KeySpace::new(ns_local).unwrap(), "gam");
    local_skill.wait_alive(Duration::from_secs(90)).await.unwrap();
    let local = eval(ns_local, "segment", &[wport_local, sport_local], &dir.join("local"));
    let completed = served["tasks"][0]["id"]["steps_completed"].as_u64().unwrap_or(0);
    assert!(completed > 0, "no step was completed with the served tracker: {}", served["tasks"]);
    assert_eq!(without_tracker(served), without_tracker(local), "the served tracker's report differs");

    // Kill the tracker: the next goal fails with the tracker named, well before its limits.
    tracker.kill();
    let goal = SkillGoal {
        v: PROTOCOL_VERSION,
        goal_id: "after-kill".into(),
        operation: "pick up the object".into(),
        targets: vec![SkillTarget {
            role: "object".into(),
            label: "block".into(),
            frame: FrameRef { camera: "front".into(), seq: None },
            points: vec![gam_core::PixelPoint::new(320.0, 300.0)],
            box_2d: None,
        }],
        limits: SkillLimits { max_chunks: 10, max_duration_s: 60.0 },
        preempt: false,
        report_clouds: false,
    };
    let t = Instant::now();
    let result = skill.run(&goal, |_| {}).await.unwrap();
    assert_eq!(result.outcome, Outcome::Failed, "{result:?}");
    assert_eq!(result.cause, Some(FailureCause::Internal), "{result:?}");
    assert!(result.message.contains("tracker `segment`"), "{}", result.message);
    assert!(t.elapsed() < Duration::from_secs(30), "the failure took {:?}", t.elapsed());
    let _ = std::fs::remove_dir_all(&dir);
}
