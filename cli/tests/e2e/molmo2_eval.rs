//! `gam eval --planner molmo2=URL` end to end against a chat-completions server on
//! loopback, and `gam planner probe` against the same server.
//!
//! The server stands in for a served Molmo2: it reads the target from the prompt ("Point
//! to the red block in image 2."), checks that the image it got is the camera's frame,
//! and points where the target is visible, from the world's truth (which only the test
//! reads), writing the point the way Molmo2 does (`<points coords="N 1 XXX YYY">`). The
//! world and the skill are their own processes; the eval process reaches the model over
//! HTTP only.

use std::path::Path;
use std::time::Instant;

use crate::support::chat_server::{ChatServer, Reply, SeenRequest};
use crate::support::gam_command;
use gam_bus::world::WorldClient;
use gam_core::PixelPoint;
use gam_planners::molmo2::{format_points, GroupSeparator, ImagePoints};

/// "Point to the red block in image 2." -> ("red_block", "the red block").
fn target(prompt: &str) -> Option<(String, String)> {
    let rest = prompt.strip_prefix("Point to ")?;
    let end = rest.find(['.', '\n'])?;
    let phrase = rest[..end].split(" in image ").next()?.trim();
    let words = phrase.strip_prefix("the ")?;
    Some((words.replace(' ', "_"), phrase.to_owned()))
}

/// Answers from the world's truth, as described in the module docs.
fn answer(world: &WorldClient, rt: &tokio::runtime::Handle, r: &SeenRequest) -> Reply {
    let Some((id, phrase)) = target(r.prompt()) else {
        return Reply::Answer("There are none.".into());
    };
    let Some(img) = r.images.last() else { return Reply::Status(400, "no image".into()) };
    let found = rt.block_on(async {
        let truth = world.truth(&[]).await.ok()?;
        let frame = world.frame(true).await.ok()?;
        let object = truth.objects.iter().find(|o| o.id == id)?;
        let (c, row) = frame.instance.as_ref()?.visible_pixel(object.instance_id)?;
        Some((frame.rgb.width_px, frame.rgb.height_px, PixelPoint::new(f64::from(c), f64::from(row))))
    });
    match found {
        Some((w, h, p)) if (w, h) == (img.width_px, img.height_px) => {
            let points = [p];
            let group = ImagePoints { image: r.images.len(), width_px: w, height_px: h, points: &points };
            Reply::Answer(format_points(&phrase, Some(&phrase), &[group], GroupSeparator::Semicolon))
        }
        Some((w, h, _)) => {
            Reply::Status(400, format!("expected a {w}x{h} frame, got {}x{}", img.width_px, img.height_px))
        }
        None => Reply::Answer("There are none.".into()),
    }
}

fn scenario(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/tasks").join(name).display().to_string()
}

#[tokio::test(flavor = "multi_thread")]
async fn eval_with_molmo2_over_http_records_the_transcripts() {
    let ns = "test/molmo2-e2e";
    let (_world, _skill, ports, world) = crate::support::world_and_skill(ns).await;
    let [wport, sport] = ports;
    let rt = tokio::runtime::Handle::current();
    // The first ask for the red block gets a garbled answer: the planner asks again.
    let garbled = std::sync::atomic::AtomicBool::new(false);
    let server = ChatServer::start(move |r| {
        let red = target(r.prompt()).is_some_and(|(id, _)| id == "red_block");
        if red && !garbled.swap(true, std::sync::atomic::Ordering::SeqCst) {
            return Reply::Answer(r#"<points coords="2 1 4">red block</points>"#.into());
        }
        answer(&world, &rt, r)
    })
    .unwrap();

    let dir = std::env::temp_dir().join(format!("gam-test-molmo2-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.join("run");
    let planner = format!("molmo2={}", server.url());
    let mut args: Vec<String> = [
        "eval",
        &scenario("sort_into_bowls.toml"),
        "--trials-id",
        "1",
        "--trials-ood",
        "0",
        "--planner",
        &planner,
        "--namespace",
        ns,
        "--external",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    for p in [wport, sport] {
        args.extend(["--connect".into(), format!("tcp/127.0.0.1:{p}")]);
    }
    args.extend(["--out".into(), out.display().to_string()]);
    let t = Instant::now();
    let output = tokio::task::spawn_blocking(move || {
        gam_command().args(&args).env("RUST_LOG", "warn").env("GAM_MOLMO2_API_KEY", "sk-e2e").output()
    })
    .await
    .unwrap()
    .unwrap();
    eprintln!("eval --planner molmo2: {:.1} s", t.elapsed().as_secs_f64());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "gam eval: {stderr}");

    let seen = server.requests();
    assert!(!seen.is_empty(), "the planner never called the server");
    for r in &seen {
        assert!(r.problems.is_empty(), "request {}: {:?}", r.n, r.problems);
        assert_eq!(r.bearer.as_deref(), Some("sk-e2e"));
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["planner"], planner);
    let completed = report["tasks"][0]["id"]["steps_completed"].as_u64().unwrap_or(0);
    eprintln!("{} requests; ID: {}", seen.len(), report["tasks"][0]["id"]);
    assert!(completed >= 3, "molmo2 through the stand-in completed {completed} of 4 steps: {}", report["tasks"]);

    // The episode record holds every exchange: prompt, answer, attempts, latency.
    let episode = std::fs::read_to_string(out.join("episodes/sort_into_bowls_id_000/episode.json")).unwrap();
    let record: serde_json::Value = serde_json::from_str(&episode).unwrap();
    let entries = record["entries"].as_array().expect("entries");
    let exchanges: Vec<&serde_json::Value> =
        entries.iter().map(|e| &e["entry"]).filter(|e| e["type"] == "planner_exchange").collect();
    assert_eq!(exchanges.len(), seen.len(), "one recorded exchange per HTTP request");
    let red: Vec<&&serde_json::Value> =
        exchanges.iter().filter(|e| e["exchange"]["query"] == "the red block").collect();
    assert!(red.len() >= 2, "the garbled answer and the ask again: {red:?}");
    assert_eq!(
        (red[0]["exchange"]["attempt"].as_u64(), red[0]["exchange"]["outcome"].as_str()),
        (Some(1), Some("no_usable_point"))
    );
    assert_eq!(
        (red[1]["exchange"]["attempt"].as_u64(), red[1]["exchange"]["outcome"].as_str()),
        (Some(2), Some("points"))
    );
    assert!(red[1]["exchange"]["follow_up"].as_str().unwrap().contains(r#"coords="2 1 4""#));
    let lines = std::fs::read_to_string(out.join("episodes.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    let step = line["steps"].as_array().unwrap().iter().find(|s| s["id"] == "red_block").unwrap();
    assert_eq!(step["completed"], true, "the step completes on the second ask: {step}");
    let first = red[1];
    assert_eq!(first["step"], "red_block");
    // The planner's latency, from the records: every request, the model calls, the ask again.
    let latency: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("planner-latency.json")).unwrap()).unwrap();
    let requests = entries.iter().filter(|e| e["entry"]["type"] == "planner_request").count() as u64;
    assert_eq!(latency["requests"].as_u64(), Some(requests), "{latency}");
    assert_eq!(latency["model_calls"].as_u64(), Some(seen.len() as u64), "{latency}");
    assert_eq!(latency["asks_again"].as_u64(), Some(1), "{latency}");
    assert!(
        latency["median_ms"].as_f64().unwrap() > 0.0 && latency["p90_ms"].as_f64() >= latency["median_ms"].as_f64()
    );
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("<h2>Planner latency</h2>"), "the page shows it");
    assert!(first["latency_ms"].as_f64().unwrap() > 0.0);
    let x = &first["exchange"];
    assert!(x["answer"].as_str().unwrap().contains(" coords=\"1 1 "), "{}", x["answer"]);
    assert_eq!(x["outcome"], "points");
    assert_eq!(x["attempts"][0]["status"], 200);
    assert!(!episode.contains("base64") && !episode.contains("sk-e2e"), "no image bytes or key in the record");
    assert!(!stderr.contains("sk-e2e"), "the key is not logged");

    // `gam planner probe` on a saved keyframe, against the same server.
    let keyframe = out.join("episodes/sort_into_bowls_id_000/keyframes");
    let png = std::fs::read_dir(&keyframe)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.file_name().is_some_and(|n| n.to_string_lossy().ends_with("_start.png")))
        .expect("an rgb keyframe");
    let annotated = dir.join("probe.png");
    let probe = gam_command()
        .args(["planner", "probe", "--planner", &planner, "--image"])
        .arg(&png)
        .args(["--query", "the blue bowl", "--out"])
        .arg(&annotated)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&probe.stdout);
    assert!(probe.status.success(), "probe: {stdout}{}", String::from_utf8_lossy(&probe.stderr));
    assert!(stdout.contains("raw answer:\n<points alt=\"the blue bowl\" coords=\"1 1 "), "{stdout}");
    assert!(stdout.contains("point: image 1 object 1 at ("), "{stdout}");
    assert!(stdout.contains("Point to the blue bowl.\nPlease say 'There are none.'"), "{stdout}");
    let before = image::open(&png).unwrap().to_rgb8();
    let after = image::open(&annotated).unwrap().to_rgb8();
    let changed = before.pixels().zip(after.pixels()).filter(|(a, b)| a != b).count();
    assert!(changed > 30, "the point is drawn ({changed} pixels changed)");
    let _ = std::fs::remove_dir_all(&dir);
}
