//! The Molmo2 planner against a real HTTP server on loopback
//! ([`crate::support::chat_server`]): the request is what the configuration says (images that
//! decode, captions, the prompt template, temperature, bearer token), realistic Molmo2
//! answers are read into points, and the faults behave: malformed answers and "There
//! are none.", 500 then success (retried), 429 (retried), 400 (not retried), an answer
//! slower than the timeout, and a refused connection; unusable answers asked again with a
//! follow-up (garbage once, garbage always, an answer cut at max_tokens, a point off the
//! table); a dead server opens the circuit breaker (calls fail at once) until a probe
//! finds it back.

use std::path::PathBuf;
use std::time::Duration;

use crate::support::chat_server::{ChatServer, Reply, SeenRequest};
use gam_core::planner_wire::{QueryForm, TargetQuery};
use gam_core::wire::{Frame, FrameHeader, PROTOCOL_VERSION};
use gam_core::{DepthImage, Intrinsics, PixelPoint, Pose, Rgb8Image};
use gam_planners::molmo2::{Molmo2Config, Molmo2Planner};
use gam_planners::{ContextFrame, Planner, SelectRequest};

const KEY: &str = "sk-test-0123456789";

fn frame(seq: u64, shade: u8) -> Frame {
    let (w, h) = (80, 60);
    let mut rgb = Rgb8Image::filled(w, h, shade);
    for c in 30..40 {
        for r in 10..20 {
            rgb.put(c, r, [220, 20, 30]);
        }
    }
    Frame {
        header: FrameHeader {
            v: PROTOCOL_VERSION,
            camera: "front".into(),
            seq,
            stamp_s: seq as f64 * 0.5,
            intrinsics: Intrinsics::from_hfov(w, h, 1.0),
            T_base_camera: Pose::identity(),
        },
        rgb,
        depth: DepthImage::filled(w, h, 1.0),
        instance: None,
    }
}

fn query(role: &str, text: &str, form: QueryForm) -> TargetQuery {
    TargetQuery { role: role.into(), text: text.into(), form, referent: None, candidates: vec![], position_m: None }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gam-molmo2-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A planner for `server` with a key file, short timeouts and quick retries.
fn planner(server: &ChatServer, dir: &std::path::Path, edit: impl FnOnce(&mut Molmo2Config)) -> Molmo2Planner {
    let key_file = dir.join("key");
    std::fs::write(&key_file, format!("{KEY}\n")).unwrap();
    let mut config = Molmo2Config::for_url(server.url());
    config.auth.api_key_file = Some(key_file);
    config.http.request_timeout_s = 5.0;
    config.http.retries = 2;
    config.http.backoff_initial_s = 0.05;
    config.http.backoff_max_s = 0.2;
    edit(&mut config);
    Molmo2Planner::new(config).unwrap()
}

async fn select_one(
    p: &mut Molmo2Planner,
    q: &TargetQuery,
) -> (Result<gam_core::planner_wire::SelectAnswer, String>, Vec<serde_json::Value>) {
    select_on(p, q, &frame(20, 60)).await
}

/// One query on `current`, without context frames: the answer and the transcript.
async fn select_on(
    p: &mut Molmo2Planner,
    q: &TargetQuery,
    current: &Frame,
) -> (Result<gam_core::planner_wire::SelectAnswer, String>, Vec<serde_json::Value>) {
    let queries = vec![q.clone()];
    let request = SelectRequest {
        step: "s",
        instruction: "sort",
        queries: &queries,
        frame: current,
        context: vec![],
        objects: &[],
    };
    let r = p.select(&request).await.map_err(|e| e.to_string());
    (r, p.take_transcript())
}

#[tokio::test(flavor = "multi_thread")]
async fn the_request_is_as_configured_and_the_answer_is_read() {
    let dir = temp_dir("request");
    // Molmo2's html-v2 answer: a point on the start image (1) and one on the current (3).
    let server = ChatServer::start(|r: &SeenRequest| {
        if r.prompt().contains("red bowl") {
            Reply::Answer("There are none.".into())
        } else {
            Reply::Answer(r#"Sure. <points coords="1 1 437 250;3 2 437 250">red block</points>"#.into())
        }
    })
    .unwrap();
    let mut p = planner(&server, &dir, |c| {
        c.model = "allenai/Molmo2-8B".into();
        c.image.encoding = gam_planners::molmo2::ImageEncoding::Jpeg;
        c.image.max_side_px = 40;
    });
    let (start, mid, current) = (frame(0, 20), frame(8, 40), frame(20, 60));
    let queries = vec![
        query("object", "the red block", QueryForm::Object),
        query("destination", "the red bowl", QueryForm::Object),
    ];
    let request = SelectRequest {
        step: "red_block",
        instruction: "put the red block in the red bowl",
        queries: &queries,
        frame: &current,
        context: vec![
            ContextFrame { label: "start", stamp_s: 0.0, frame: &start },
            ContextFrame { label: "step:x:end", stamp_s: 4.0, frame: &mid },
        ],
        objects: &[],
    };
    let answer = p.select(&request).await.unwrap();
    assert_eq!(answer.selections.len(), 2);
    let object = &answer.selections[0];
    assert!(!object.none);
    // 437/1000 * 80 - 0.5 and 250/1000 * 60 - 0.5, on the full-size frame.
    assert_eq!(object.points, vec![PixelPoint::new(34.46, 14.5)]);
    assert!(answer.selections[1].none, "There are none. is a none selection");

    let seen = server.requests();
    assert_eq!(seen.len(), 2, "one request per target query");
    let r = &seen[0];
    assert!(r.problems.is_empty(), "{:?}", r.problems);
    assert_eq!(r.path, "/v1/chat/completions");
    assert_eq!(r.bearer.as_deref(), Some(KEY));
    assert_eq!(r.body["model"], "allenai/Molmo2-8B");
    assert_eq!(r.body["temperature"], 0.0);
    assert_eq!(r.body["max_tokens"], 256);
    assert_eq!(r.images.len(), 3, "two context frames and the current one");
    for img in &r.images {
        assert_eq!((img.mime.as_str(), img.width_px, img.height_px), ("image/jpeg", 40, 30));
    }
    // The current image is the last; its red patch survives the encoding.
    let cur = &r.images[2];
    let i = ((7 * cur.width_px + 17) * 3) as usize;
    assert!(cur.rgb[i] > 150 && cur.rgb[i + 1] < 90, "pixel {:?}", &cur.rgb[i..i + 3]);
    assert_eq!(
        r.texts,
        vec![
            "Image 1 is an earlier image (`start`), taken at t = 0.0 s (10.0 s before the current image).",
            "Image 2 is an earlier image (`step:x:end`), taken at t = 4.0 s (6.0 s before the current image).",
            "Image 3 is the current image, taken at t = 10.0 s.",
            "Point to the red block in image 3.\nPlease say 'There are none.' if it is not in the image.",
        ]
    );

    // The transcript: every request and answer, no image bytes, no key.
    let transcript = p.take_transcript();
    assert_eq!(transcript.len(), 2);
    let t = &transcript[0];
    assert_eq!(t["outcome"], "points");
    assert_eq!(t["answer"], r#"Sure. <points coords="1 1 437 250;3 2 437 250">red block</points>"#);
    assert_eq!(t["attempts"].as_array().unwrap().len(), 1);
    assert_eq!(t["attempts"][0]["status"], 200);
    assert!(t["latency_ms"].as_f64().unwrap() > 0.0);
    assert_eq!(t["request"]["messages"][0]["content"][1]["image_url"]["url"], "<image 1>");
    assert_eq!(t["images"][2]["sent_width_px"], 40);
    assert_eq!(t["bearer_token"], true);
    let dropped = t["parsed"]["dropped"].as_array().unwrap();
    assert_eq!(dropped.len(), 1, "the start-image point is recorded, not used");
    assert_eq!(dropped[0]["reason"]["reason"], "context_image");
    assert_eq!(dropped[0]["reason"]["image"], 1);
    // The whole record of the exchange, timings and the port redacted.
    let mut snap = t.clone();
    snap["latency_ms"] = "[ms]".into();
    snap["endpoint"] = "[url]".into();
    for a in snap["attempts"].as_array_mut().unwrap() {
        a["latency_ms"] = "[ms]".into();
    }
    insta::assert_json_snapshot!("molmo2_exchange_with_context_frames", snap);
    let text = serde_json::to_string(&transcript).unwrap();
    assert!(!text.contains(KEY) && !text.contains("base64"), "no key and no image bytes in the record");
    assert!(p.take_transcript().is_empty(), "taken once");
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread")]
async fn answers_without_a_usable_point_are_failures_with_the_text_kept() {
    let dir = temp_dir("malformed");
    let server = ChatServer::start(|r: &SeenRequest| match r.prompt() {
        p if p.contains("garbled") => Reply::Answer(r#"<points coords="1 1 43">red</points>"#.into()),
        p if p.contains("prose") => Reply::Answer("The red block is on the left of the bowl.".into()),
        p if p.contains("outside") => Reply::Answer(r#"<points coords="1 1 1200 500">x</points>"#.into()),
        p if p.contains("molmo1") => {
            Reply::Answer(r#"<point x="50.0" y="25.0" alt="red block">red block</point>"#.into())
        }
        _ => Reply::Answer("There are none.".into()),
    })
    .unwrap();
    // The key from an environment variable this time.
    std::env::set_var("GAM_TEST_MOLMO2_KEY_ENV", "sk-from-env");
    let mut p = planner(&server, &dir, |c| {
        c.auth.api_key_file = None;
        c.auth.api_key_env = "GAM_TEST_MOLMO2_KEY_ENV".into();
        c.retries_unusable = 0;
    });
    for what in ["garbled", "prose", "outside"] {
        let (r, t) = select_one(&mut p, &query("object", what, QueryForm::Object)).await;
        let e = r.unwrap_err();
        assert!(e.contains("molmo2") && e.contains("object"), "{e}");
        assert_eq!(t.len(), 1);
        assert_eq!(t[0]["outcome"], "no_usable_point", "{what}");
        assert!(t[0]["answer"].as_str().is_some_and(|a| !a.is_empty()), "the raw text is kept");
        assert_eq!(t[0]["attempts"].as_array().unwrap().len(), 1, "a bad answer is not an HTTP retry");
        assert!(e.contains("no usable answer"), "{e}");
    }
    let (r, _) = select_one(&mut p, &query("object", "molmo1", QueryForm::Object)).await;
    assert_eq!(r.unwrap().selections[0].points, vec![PixelPoint::new(39.5, 14.5)], "Molmo 1 form on 0-100");
    let (r, t) = select_one(&mut p, &query("object", "the green block", QueryForm::Object)).await;
    let a = r.unwrap();
    assert!(a.selections[0].none && a.selections[0].points.is_empty());
    assert_eq!(t[0]["outcome"], "none");
    assert!(server.requests().iter().all(|r| r.bearer.as_deref() == Some("sk-from-env")));
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread")]
async fn server_errors_are_retried_and_client_errors_are_not() {
    let dir = temp_dir("faults");
    let server = ChatServer::start(|r: &SeenRequest| {
        let ok = Reply::Answer(r#"<points coords="1 1 500 500">x</points>"#.into());
        match r.prompt() {
            // The first request of this query fails with 500, the next succeeds.
            p if p.contains("flaky") && r.n == 1 => Reply::Status(500, "CUDA out of memory".into()),
            p if p.contains("busy") && r.n == 3 => Reply::Status(429, "rate limited".into()),
            p if p.contains("refused") => Reply::Status(400, "image too large".into()),
            p if p.contains("down") => Reply::Status(503, "loading".into()),
            p if p.contains("slow") => Reply::After(Duration::from_millis(1500), Box::new(ok)),
            _ => ok,
        }
    })
    .unwrap();
    let mut p = planner(&server, &dir, |c| c.http.request_timeout_s = 0.5);

    let (r, t) = select_one(&mut p, &query("object", "flaky", QueryForm::Object)).await;
    assert!(r.is_ok(), "{r:?}");
    let attempts = t[0]["attempts"].as_array().unwrap();
    assert_eq!(attempts.len(), 2, "500 then success");
    assert_eq!(attempts[0]["status"], 500);
    assert!(attempts[0]["error"].as_str().unwrap().contains("CUDA out of memory"));
    assert!(attempts[0]["retry_in_s"].as_f64().unwrap() > 0.0);
    assert_eq!(attempts[1]["status"], 200);

    let (r, t) = select_one(&mut p, &query("object", "busy", QueryForm::Object)).await;
    assert!(r.is_ok(), "{r:?}");
    assert_eq!(t[0]["attempts"][0]["status"], 429);
    assert_eq!(t[0]["attempts"].as_array().unwrap().len(), 2, "429 is retried");

    let before = server.requests().len();
    let (r, t) = select_one(&mut p, &query("object", "refused", QueryForm::Object)).await;
    let e = r.unwrap_err();
    assert!(e.contains("HTTP 400") && e.contains("image too large") && e.contains("after 1 attempt"), "{e}");
    assert_eq!(server.requests().len(), before + 1, "400 is not retried");
    assert_eq!(t[0]["outcome"], "failed");

    let before = server.requests().len();
    let (r, t) = select_one(&mut p, &query("object", "down", QueryForm::Object)).await;
    let e = r.unwrap_err();
    assert!(e.contains("HTTP 503") && e.contains("after 3 attempts"), "{e}");
    assert_eq!(server.requests().len(), before + 3, "retried up to the bound (2 retries)");
    assert_eq!(t[0]["attempts"].as_array().unwrap().len(), 3);
    assert!(t[0]["attempts"][2]["retry_in_s"].is_null(), "no wait after the last attempt");

    let (r, t) = select_one(&mut p, &query("object", "slow", QueryForm::Object)).await;
    let e = r.unwrap_err();
    assert!(e.contains("timeout") && e.contains("0.5 s") && e.contains("after 3 attempts"), "{e}");
    for a in t[0]["attempts"].as_array().unwrap() {
        assert!(a["status"].is_null() && a["error"].as_str().unwrap().contains("timeout"), "{a}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_refused_connection_is_retried_then_named() {
    let dir = temp_dir("refused");
    let port = crate::support::free_port();
    let mut config = Molmo2Config::for_url(&format!("http://127.0.0.1:{port}"));
    config.http.retries = 1;
    config.http.backoff_initial_s = 0.01;
    config.auth.api_key_env = "GAM_TEST_MOLMO2_KEY_REFUSED".into();
    let mut p = Molmo2Planner::new(config).unwrap();
    let (r, t) = select_one(&mut p, &query("object", "the red block", QueryForm::Object)).await;
    let e = r.unwrap_err();
    assert!(e.contains(&format!("127.0.0.1:{port}")) && e.contains("cannot connect"), "{e}");
    assert_eq!(t[0]["attempts"].as_array().unwrap().len(), 2);
    assert_eq!(t[0]["bearer_token"], false, "no key configured, none sent");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A frame from a camera 1 m above the table looking straight down: depth 1 m is the
/// table; columns 0-19 are the floor beyond it (depth 1.3 m, 0.3 m below the table).
fn frame_over_the_table() -> Frame {
    let mut f = frame(20, 60);
    let down = gam_core::nalgebra::Isometry3::from_parts(
        gam_core::nalgebra::Translation3::new(0.5, 0.0, 1.0),
        gam_core::nalgebra::UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0),
    );
    f.header.T_base_camera = Pose::from_isometry(&down);
    let (w, h) = (f.depth.width_px, f.depth.height_px);
    let mut depth = DepthImage::filled(w, h, 1.0);
    for c in 0..20 {
        for r in 0..h {
            let i = (r * w + c) as usize;
            depth.data[i] = 1.3;
        }
    }
    f.depth = depth;
    f
}

#[tokio::test(flavor = "multi_thread")]
async fn unusable_answers_are_asked_again_with_what_was_wrong() {
    let dir = temp_dir("ask-again");
    // The block's centre (35, 15) of 80x60 on the 0-1000 scale.
    const BLOCK: &str = r#"<points coords="1 1 443 258">red block</points>"#;
    let server = ChatServer::start(|r: &SeenRequest| match (r.prompt(), r.follow_up()) {
        (p, None) if p.contains("once") => Reply::Answer(r#"<points coords="1 1 43">red</points>"#.into()),
        (p, None) if p.contains("floor") => Reply::Answer(r#"<points coords="1 1 100 500">red</points>"#.into()),
        (p, _) if p.contains("always") => Reply::Answer("I think it is the red one.".into()),
        (p, _) if p.contains("cut") => Reply::Cut(r#"<points coords="1 1 4"#.into()),
        _ => Reply::Answer(BLOCK.into()),
    })
    .unwrap();
    let mut p = planner(&server, &dir, |_| {});
    assert_eq!(p.config().retries_unusable, 2, "the default");

    // Garbage once: the second ask gives the point, and the transcript has both.
    let (r, t) = select_one(&mut p, &query("object", "the red block (once)", QueryForm::Object)).await;
    assert_eq!(r.unwrap().selections[0].points, vec![PixelPoint::new(34.94, 14.98)]);
    assert_eq!(t.len(), 2, "{t:?}");
    assert_eq!((t[0]["attempt"].as_u64(), t[0]["outcome"].as_str()), (Some(1), Some("no_usable_point")));
    assert_eq!((t[1]["attempt"].as_u64(), t[1]["outcome"].as_str()), (Some(2), Some("points")));
    let seen = server.requests();
    let again = seen.last().unwrap();
    let follow_up = again.follow_up().unwrap();
    assert!(follow_up.contains(r#"<points coords="1 1 43">red</points>"#), "it quotes the answer: {follow_up}");
    assert!(follow_up.contains("Malformed") && follow_up.contains("image 1"), "{follow_up}");
    assert_eq!(again.prompt(), seen[seen.len() - 2].prompt(), "the same prompt, one more text part");
    assert_eq!(t[1]["follow_up"].as_str(), Some(follow_up));

    // Garbage always: three asks, then the planner-unusable error.
    let before = server.requests().len();
    let (r, t) = select_one(&mut p, &query("object", "the red block (always)", QueryForm::Object)).await;
    let e = r.unwrap_err();
    assert!(e.contains("no usable answer") && e.contains("after 3 asks"), "{e}");
    assert_eq!((t.len(), server.requests().len() - before), (3, 3));

    // Cut at max_tokens: the error says so and names the key.
    let (r, t) = select_one(&mut p, &query("object", "the red block (cut)", QueryForm::Object)).await;
    let e = r.unwrap_err();
    assert!(e.contains("cut at max_tokens = 256") && e.contains("raise `max_tokens`"), "{e}");
    assert_eq!(t[0]["finish_reason"], "length");

    // A point on the floor beyond the table is asked again.
    let floor = query("object", "the red block (floor)", QueryForm::Object);
    let (r, t) = select_on(&mut p, &floor, &frame_over_the_table()).await;
    assert_eq!(r.unwrap().selections[0].points, vec![PixelPoint::new(34.94, 14.98)]);
    assert_eq!(t.len(), 2);
    let why = t[0]["error"].as_str().unwrap();
    assert!(why.contains("off the table") && why.contains("0.30 m below"), "{why}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A `start_position` query on the current frame with `start` as the context frame.
async fn ask_start_position(
    p: &mut Molmo2Planner,
    start: Frame,
) -> (Result<gam_core::planner_wire::SelectAnswer, String>, Vec<serde_json::Value>) {
    let current = frame(20, 60);
    let queries = vec![query("destination", "where the red block was", QueryForm::StartPosition)];
    let request = SelectRequest {
        step: "s",
        instruction: "restore",
        queries: &queries,
        frame: &current,
        context: vec![ContextFrame { label: "start", stamp_s: 0.0, frame: &start }],
        objects: &[],
    };
    let r = p.select(&request).await.map_err(|e| e.to_string());
    (r, p.take_transcript())
}

#[tokio::test(flavor = "multi_thread")]
async fn a_start_position_on_an_earlier_image_of_the_same_view_is_used() {
    let dir = temp_dir("context-points");
    // Points only on image 1 (the start frame), at the block's centre.
    let server =
        ChatServer::start(|_: &SeenRequest| Reply::Answer(r#"<points coords="1 1 443 258">spot</points>"#.into()))
            .unwrap();
    let mut p = planner(&server, &dir, |c| c.retries_unusable = 0);
    let (r, t) = ask_start_position(&mut p, frame(0, 20)).await;
    assert_eq!(r.unwrap().selections[0].points, vec![PixelPoint::new(34.94, 14.98)]);
    assert_eq!((t[0]["mapped_from_image"].as_u64(), t[0]["outcome"].as_str()), (Some(1), Some("points")));
    // A start frame from another pose: its pixels are not the current image's.
    let mut moved = frame(0, 20);
    moved.header.T_base_camera.translation_m[0] += 0.05;
    let (r, t) = ask_start_position(&mut p, moved).await;
    assert!(r.unwrap_err().contains("no usable answer"));
    assert!(t[0].get("mapped_from_image").is_none());
    // Off by configuration.
    let mut p = planner(&server, &dir, |c| {
        c.retries_unusable = 0;
        c.map_context_points = false;
    });
    let (r, _) = ask_start_position(&mut p, frame(0, 20)).await;
    assert!(r.is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_dead_server_opens_the_breaker_and_a_probe_closes_it() {
    let dir = temp_dir("breaker");
    let answer = || Reply::Answer(r#"<points coords="1 1 437 250">red block</points>"#.into());
    let server = ChatServer::start(move |_| answer()).unwrap();
    let url = server.url().to_owned();
    let mut p = planner(&server, &dir, |c| {
        c.http.retries = 1;
        c.http.breaker_failures = 2;
        c.http.breaker_probe_s = 0.05;
    });
    let q = query("object", "the red block", QueryForm::Object);
    assert!(select_one(&mut p, &q).await.0.is_ok(), "the server answers");
    drop(server);
    // Two calls in a row fail on the transport (each after its retry): the second opens
    // the breaker, and says so in its record.
    for k in 0..2 {
        let (r, t) = select_one(&mut p, &q).await;
        assert!(r.unwrap_err().contains("cannot connect"), "call {k}");
        assert_eq!((t[0]["outcome"].as_str(), t[0]["attempts"].as_array().unwrap().len()), (Some("failed"), 2));
        let breaker = t[0].get("breaker").and_then(|b| b.as_str());
        match k {
            0 => assert_eq!(breaker, None),
            _ => assert!(breaker.unwrap().starts_with("opened after 2 calls in a row"), "{breaker:?}"),
        }
    }
    // Open: the next call is not sent (no attempt) and fails as unavailable.
    let (r, t) = select_one(&mut p, &q).await;
    let e = r.unwrap_err();
    assert!(e.contains("unavailable") && e.contains("taken as down"), "{e}");
    assert_eq!(t[0]["outcome"], "unavailable");
    assert!(t[0]["attempts"].as_array().unwrap().is_empty());
    // The server comes back on its port: the probe closes the breaker and calls go out.
    let back = ChatServer::start_at(&url, move |_| answer()).unwrap();
    let mut closed = None;
    for _ in 0..200 {
        let (r, t) = select_one(&mut p, &q).await;
        if r.is_ok() {
            closed = Some(t);
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let t = closed.expect("the probe never closed the breaker");
    assert!(t[0]["breaker"].as_str().unwrap().starts_with("closed: the server answered a probe"), "{t:?}");
    assert_eq!(back.requests().len(), 1, "only the call after the probe reached the server");
    let _ = std::fs::remove_dir_all(&dir);
}
