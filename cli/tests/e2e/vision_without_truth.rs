//! The vision planner sees pixels only: against a world that does not serve `sim/truth`
//! (as a real robot does not) it makes exactly the selections it makes against one that
//! does, on every paper scenario's first ID and OOD trial.

use crate::support::{connect_to_ports, free_port, spawn_gam};
use gam_bus::world::WorldClient;
use gam_core::KeySpace;
use gam_planners::{ContextFrame, PlannerEnv, SelectRequest};
use gam_scenarios::{EventTime, Variant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn vision_selections_do_not_depend_on_the_truth_queryable() {
    let ns = format!("test/notruth{}", std::process::id());
    let (with_port, without_port) = (free_port(), free_port());
    let (l1, l2) = (format!("tcp/127.0.0.1:{with_port}"), format!("tcp/127.0.0.1:{without_port}"));
    let (ns1, ns2) = (format!("{ns}/a"), format!("{ns}/b"));
    let _with = spawn_gam(&["serve", "world", "--listen", &l1, "--namespace", &ns1]);
    let _without = spawn_gam(&["serve", "world", "--listen", &l2, "--namespace", &ns2, "--no-truth"]);
    let session = connect_to_ports(&[with_port, without_port]).await;
    let worlds: Vec<WorldClient> =
        [&ns1, &ns2].iter().map(|n| WorldClient::new(session.clone(), KeySpace::new(n).unwrap(), "front")).collect();
    for w in &worlds {
        w.wait_alive(std::time::Duration::from_secs(60)).await.expect("world alive");
    }
    // The truthless world really has no truth.
    let short = worlds[1].clone().with_timeout(std::time::Duration::from_secs(2));
    assert!(short.truth(&[]).await.is_err(), "a --no-truth world must not answer sim/truth");
    assert!(worlds[0].truth(&[]).await.is_ok());

    let registry = gam_planners::builtin();
    let mut compared = 0;
    for scenario in gam_scenarios::builtin().unwrap() {
        for variant in [Variant::Id, Variant::Ood] {
            let seed = scenario.trial_seed(0, variant, 0);
            let trial = scenario.trial(variant, 0, seed).unwrap();
            let objects = trial.object_descriptions();
            let mut answers = Vec::new();
            for w in &worlds {
                w.reset(&trial.scene, trial.seed).await.unwrap();
                // The vision planner needs no instance ids; ask for none.
                let start = w.frame(false).await.unwrap();
                for e in trial.events.iter().filter(|e| e.when == EventTime::AfterStart) {
                    w.event(&e.event).await.unwrap();
                }
                let now = w.frame(false).await.unwrap();
                let mut planner = registry.build("vision", &PlannerEnv { world: w.clone() }).unwrap();
                planner
                    .begin_episode(&gam_planners::EpisodeInfo { id: format!("{}_{}", trial.task, variant.as_str()) })
                    .await
                    .unwrap();
                let mut per_world = Vec::new();
                for step in &trial.steps {
                    let request = SelectRequest {
                        step: &step.id,
                        instruction: &trial.instruction,
                        queries: &step.targets,
                        frame: &now,
                        context: vec![ContextFrame { label: "start", stamp_s: start.header.stamp_s, frame: &start }],
                        objects: &objects,
                    };
                    let answer = planner.select(&request).await.unwrap();
                    per_world.push(answer);
                }
                answers.push(per_world);
            }
            assert_eq!(
                answers[0],
                answers[1],
                "{} {}: selections differ with and without truth",
                trial.task,
                variant.as_str()
            );
            assert!(
                answers[0].iter().any(|a| a.selections.iter().any(|s| !s.none)),
                "{} {}: the planner selected nothing at all",
                trial.task,
                variant.as_str()
            );
            compared += answers[0].len();
        }
    }
    // 10 scored selections per variant: sort 4, clear 1 (its repeat asks the same), uncover 3, restore 2.
    assert_eq!(compared, 2 * 10, "compared {compared} selections");
    session.close().await.unwrap();
}
