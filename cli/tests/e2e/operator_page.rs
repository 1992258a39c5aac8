//! The operator page in headless Chromium (WebDriver), driven as a person would: an eval
//! of `restore_layout` (2 trials) against a world serving no `sim/*` key, paced like a
//! robot. The scripted person enters a name, reads each layout the page shows, sets the
//! table up and performs the event through the world's test hooks, clicks confirm, labels
//! steps completed or failed with a cause, and presses stop while a skill goal runs: the
//! arm moves at most one chunk after the stop and holds while the label is pending. The
//! labels land in `episodes.jsonl`, `episode.json` (with who) and the report; a screenshot
//! of the page is kept as `operator-page.png` in the run directory.

use std::time::{Duration, Instant};

use crate::support::browser::Browser;
use crate::support::{connect_to_ports, free_port, out_dir, spawn_gam, spawn_skill, spawn_world_with};
use gam_bus::skill::SkillClient;
use gam_bus::world::WorldClient;
use gam_core::keys::KeySpace;
use gam_core::wire::PROTOCOL_VERSION;
use serde_json::Value;

/// What the test reads off the page each poll.
const READ_PAGE: &str = "const p = document.getElementById('pending');
    const g = document.getElementById('goal-state');
    return {kind: p.dataset.kind, id: p.dataset.id, episode: p.dataset.episode || '', label: p.dataset.label || '',
            step: p.dataset.step || '', objects: [...document.querySelectorAll('#pending-objects li')].map(li => li.dataset.id),
            running: g.dataset.running, chunks: Number(g.dataset.chunks), stopped: document.getElementById('stop-status').textContent,
            planner_points: document.querySelectorAll('#overlay .planner-point').length,
            tracked_points: document.querySelectorAll('#overlay .tracked-point').length,
            rows: document.querySelectorAll('#session tbody tr').length,
            frame: document.getElementById('frame').dataset.loaded === '1',
            step_id: document.getElementById('step-id').textContent};";

#[tokio::test(flavor = "multi_thread")]
async fn the_operator_page_sets_up_labels_and_stops_an_eval_on_a_robot_like_world() {
    let dir = out_dir("operator-page");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let Some(b) = Browser::start(&dir).await else { return };
    let ns = "test/page";
    let keys = KeySpace::new(ns).unwrap();
    let (_world_proc, wport) = spawn_world_with(ns, &["--no-sim", "--test-hooks", "--real-time-factor", "4"]);
    let (_skill_proc, sport) = spawn_skill(ns, wport, &[]);
    let session = connect_to_ports(&[wport, sport]).await;
    let world = WorldClient::new(session.clone(), keys.clone(), "front");
    world.wait_alive(Duration::from_secs(60)).await.unwrap();
    SkillClient::new(session.clone(), keys.clone(), "gam").wait_alive(Duration::from_secs(60)).await.unwrap();

    let sc = format!("{}/../scenarios/tasks/restore_layout.toml", env!("CARGO_MANIFEST_DIR"));
    let run = dir.join("run");
    let http = format!("127.0.0.1:{}", free_port());
    let (wc, skc, out) =
        (format!("tcp/127.0.0.1:{wport}"), format!("tcp/127.0.0.1:{sport}"), run.display().to_string());
    let mut eval = spawn_gam(&[
        "eval",
        &sc,
        "--trials-id",
        "2",
        "--trials-ood",
        "0",
        "--external",
        "--namespace",
        ns,
        "--connect",
        &wc,
        "--connect",
        &skc,
        "--evaluator",
        "operator-web",
        "--http",
        &http,
        "--out",
        &out,
    ]);
    let page = format!("http://{http}/");
    let client = reqwest::Client::new();
    let t = Instant::now();
    while client.get(format!("{page}api/state")).send().await.is_err() {
        assert!(t.elapsed() < Duration::from_secs(60), "the operator page never came up");
        assert!(eval.is_running(), "gam eval exited before serving the page");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Bad answers get errors naming what was wrong, and change nothing.
    let post = |path: &'static str, body: Value| {
        let (client, url) = (client.clone(), format!("{page}{path}"));
        async move {
            let r = client.post(url).json(&body).send().await.unwrap();
            (r.status().as_u16(), r.json::<Value>().await.unwrap())
        }
    };
    let (status, v) = post("api/who", serde_json::json!({"who": "  "})).await;
    assert_eq!((status, v["error"]["field"].clone()), (400, "who".into()), "{v}");
    let (status, v) = post("api/confirm", serde_json::json!({"pending": 999})).await;
    assert!(status == 400 && v["error"]["message"].as_str().unwrap().contains("name"), "{v}");
    let (status, v) = post("api/label", serde_json::json!({"pending": 1, "completed": false, "cause": "bogus"})).await;
    assert!(
        status == 400
            && v["error"]["field"] == "cause"
            && v["error"]["message"].as_str().unwrap().contains("grasp-missed"),
        "{v}"
    );
    let (status, v) = post("api/confirm", serde_json::json!({"pending": "x"})).await;
    assert_eq!((status, v["error"]["field"].clone()), (400, "pending".into()), "{v}");

    b.open(&page).await;
    b.type_into("who-input", "Ada").await;
    b.click("who-save").await;
    let t = Instant::now();
    while client.get(format!("{page}api/state")).send().await.unwrap().json::<Value>().await.unwrap()["who"] != "Ada" {
        assert!(t.elapsed() < Duration::from_secs(10), "the name was not saved");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (status, v) = post("api/confirm", serde_json::json!({"pending": 999})).await;
    assert_eq!(status, 409, "{v}");

    let scenario = gam_scenarios::load_file(std::path::Path::new(&sc)).unwrap();
    let v = gam_scenarios::Variant::Id;
    let trials: Vec<_> = (0..2).map(|k| scenario.trial(v, k, scenario.trial_seed(0, v, k)).unwrap()).collect();
    let trial_of = |episode: &str| {
        trials
            .iter()
            .find(|t| gam_orchestrator::episode::episode_id(&t.task, t.variant, t.trial) == episode)
            .unwrap_or_else(|| panic!("no trial for {episode}"))
    };
    let hook = |key: String, body: Vec<u8>| {
        let session = session.clone();
        async move {
            let _: gam_core::wire::WorldReply = gam_bus::query_json(
                &session,
                &key,
                &serde_json::from_slice::<Value>(&body).unwrap(),
                Duration::from_secs(10),
            )
            .await
            .unwrap();
        }
    };

    let (mut answered, mut set_ups, mut events, mut labels) = (String::new(), 0, 0, 0);
    let mut stop_checked = false;
    let mut screenshot = false;
    let mut console: Vec<String> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(420);
    while eval.is_running() {
        assert!(Instant::now() < deadline, "the eval did not finish");
        let s = b.script(READ_PAGE).await;
        // Once the last label is in, the eval ends and its page goes away: what the
        // page logs after that (refused connections) is not the page's fault.
        let errors = b.console_errors().await;
        if labels < 4 {
            console.extend(errors);
        }
        let kind = s["kind"].as_str().unwrap_or_default().to_owned();
        let id = s["id"].as_str().unwrap_or_default().to_owned();
        let episode = s["episode"].as_str().unwrap_or_default().to_owned();
        if !kind.is_empty() && id != answered {
            let trial = trial_of(&episode);
            match kind.as_str() {
                "set-up" => {
                    // The layout shown names every object of the trial's scene.
                    let mut shown: Vec<String> =
                        s["objects"].as_array().unwrap().iter().map(|o| o.as_str().unwrap().to_owned()).collect();
                    let mut want: Vec<String> = trial.scene.objects.iter().map(|o| o.id.clone()).collect();
                    shown.sort();
                    want.sort();
                    assert_eq!(shown, want, "{s}");
                    let req = gam_core::wire::ResetRequest {
                        v: PROTOCOL_VERSION,
                        scene: trial.scene.clone(),
                        seed: trial.seed,
                    };
                    hook(keys.test_reset(), gam_core::codec::encode_json(&req)).await;
                    b.click("confirm").await;
                    set_ups += 1;
                }
                "event" => {
                    let k: usize = s["label"].as_str().unwrap().strip_prefix("event-").unwrap().parse().unwrap();
                    let req =
                        gam_core::wire::EventRequest { v: PROTOCOL_VERSION, event: trial.events[k].event.clone() };
                    hook(keys.test_event(), gam_core::codec::encode_json(&req)).await;
                    b.click("confirm").await;
                    events += 1;
                }
                "label" => {
                    let step = s["step"].as_str().unwrap();
                    match (trial.trial, step) {
                        (0, "restore_red") | (1, "restore_blue") => b.click("mark-completed").await,
                        (0, _) => {
                            b.script("document.getElementById('cause').value = 'grasp-missed'; return 0;").await;
                            b.type_into("note", "slipped out").await;
                            b.click("mark-failed").await;
                        }
                        _ => {
                            b.script("document.getElementById('cause').value = 'internal'; return 0;").await;
                            b.type_into("note", "stopped from the page").await;
                            b.click("mark-failed").await;
                        }
                    }
                    labels += 1;
                }
                other => panic!("unknown pending kind {other}: {s}"),
            }
            answered = id;
        } else if kind.is_empty()
            && !stop_checked
            && episode.is_empty()
            && s["running"] == "true"
            && s["step_id"].as_str().unwrap_or_default().starts_with("restore_red")
            && set_ups == 2
            && s["chunks"].as_u64().unwrap_or(0) >= 1
            && s["planner_points"].as_u64().unwrap_or(0) > 0
            && s["frame"] == true
        {
            // The second trial's first goal is running: keep a picture, then stop it.
            std::fs::write(run.join("operator-page.png"), b.screenshot().await).unwrap();
            screenshot = true;
            b.click("stop").await;
            let t = Instant::now();
            while b.script(READ_PAGE).await["stopped"].as_str().unwrap_or_default().is_empty() {
                assert!(t.elapsed() < Duration::from_secs(10), "the stop was not acknowledged");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            let seq_at_stop = world.state().await.unwrap().seq;
            let t = Instant::now();
            while b.script(READ_PAGE).await["running"] == "true" {
                assert!(t.elapsed() < Duration::from_secs(20), "the goal did not end after the stop");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            let seq_after = world.state().await.unwrap().seq;
            assert!(seq_after - seq_at_stop <= 8, "the arm moved {} steps after the stop", seq_after - seq_at_stop);
            tokio::time::sleep(Duration::from_millis(800)).await;
            assert_eq!(world.state().await.unwrap().seq, seq_after, "the arm holds while the label is pending");
            stop_checked = true;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(stop_checked, "the stop button was pressed during a goal");
    assert!(screenshot, "a screenshot with the planner's points was taken");
    assert_eq!((set_ups, events, labels), (2, 2, 4));
    assert!(console.is_empty(), "console errors on the operator page: {console:?}");

    let lines = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let eps: Vec<Value> = lines.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let steps = |k: usize| eps[k]["steps"].as_array().unwrap().clone();
    assert_eq!(eps.len(), 2, "{lines}");
    assert_eq!(steps(0)[0]["completed"], true);
    assert_eq!((steps(0)[1]["completed"].clone(), steps(0)[1]["cause"].clone()), (false.into(), "grasp-missed".into()));
    assert_eq!((steps(1)[0]["completed"].clone(), steps(1)[0]["cause"].clone()), (false.into(), "internal".into()));
    assert_eq!(steps(1)[1]["completed"], true);
    let record: Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("episodes/restore_layout_id_001/episode.json")).unwrap(),
    )
    .unwrap();
    let entries: Vec<Value> = record["entries"].as_array().unwrap().iter().map(|e| e["entry"].clone()).collect();
    let label = entries.iter().find(|e| e["type"] == "operator_label").unwrap();
    assert_eq!((label["who"].clone(), label["note"].clone()), ("Ada".into(), "stopped from the page".into()));
    let result = entries.iter().find(|e| e["type"] == "skill_result").unwrap();
    assert_eq!(result["result"]["outcome"], "cancelled", "{result}");
    let report: Value = serde_json::from_slice(&std::fs::read(run.join("report.json")).unwrap()).unwrap();
    assert!(report.to_string().contains("grasp-missed"), "the report counts the operator's causes: {report}");
    eprintln!("operator page screenshot: {}", run.join("operator-page.png").display());
}
