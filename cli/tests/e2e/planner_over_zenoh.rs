//! Planners served over zenoh (PROTOCOL.md "Planner"): a `PlannerServer` and a
//! `ZenohPlanner` on two loopback sessions (begin, select with a context frame, malformed
//! requests refused with the field named, a missing planner named), and `gam eval
//! --planner zenoh=oracle` against `gam serve planner --planner oracle` in its own process
//! giving the report of `--planner oracle`.

use std::future::Future;
use std::path::Path;
use std::pin::Pin;
use std::time::{Duration, Instant};

use crate::support::{free_port, spawn_served, spawn_skill, spawn_world};
use gam_bus::world::WorldClient;
use gam_bus::{self as bus, BusConfig, BusError};
use gam_core::codec;
use gam_core::keys::KeySpace;
use gam_core::planner_wire::{QueryForm, SelectAnswer, Selection, TargetQuery};
use gam_core::wire::{ErrorCode, Frame, FrameHeader, PROTOCOL_VERSION};
use gam_core::{DepthImage, InstanceImage, Intrinsics, PixelPoint, Pose, Rgb8Image};
use gam_planners::remote::{PlannerServer, ZenohPlanner};
use gam_planners::{ContextFrame, EpisodeInfo, Planner, PlannerEnv, PlannerError, SelectRequest};

/// Tells what it was given, in `raw`.
struct Echo {
    episode: Option<String>,
    /// What it "exchanged" at the last select, handed over by `take_transcript`.
    transcript: Vec<serde_json::Value>,
}

type Answer<'a, T> = Pin<Box<dyn Future<Output = Result<T, PlannerError>> + Send + 'a>>;

// `async_trait` desugared by hand (this crate does not depend on it).
impl Planner for Echo {
    fn name(&self) -> String {
        "echo".into()
    }
    fn needs_instance_ids(&self) -> bool {
        true
    }
    fn begin_episode<'life0, 'life1, 'async_trait>(
        &'life0 mut self,
        episode: &'life1 EpisodeInfo,
    ) -> Answer<'async_trait, ()>
    where
        'life0: 'async_trait,
        'life1: 'async_trait,
        Self: 'async_trait,
    {
        self.episode = Some(episode.id.clone());
        Box::pin(async { Ok(()) })
    }
    fn select<'life0, 'life1, 'life2, 'async_trait>(
        &'life0 mut self,
        r: &'life1 SelectRequest<'life2>,
    ) -> Answer<'async_trait, SelectAnswer>
    where
        'life0: 'async_trait,
        'life1: 'async_trait,
        'life2: 'async_trait,
        Self: 'async_trait,
    {
        let c = &r.context[0];
        let raw = format!(
            "{:?} {} {} {} rgb={:?} inst={:?} ctx={}@{}:{}:{:?}",
            self.episode,
            r.step,
            r.instruction,
            r.frame.header.seq,
            r.frame.rgb.get(2, 1),
            r.frame.instance.as_ref().map(|i| i.get(2, 1)),
            c.label,
            c.stamp_s,
            c.frame.header.seq,
            c.frame.depth.get(0, 0)
        );
        let selections = r
            .queries
            .iter()
            .map(|q| Selection { role: q.role.clone(), points: vec![PixelPoint::new(2.0, 1.0)], none: false })
            .collect();
        self.transcript = vec![serde_json::json!({"asked": r.step, "latency_ms": 1.5})];
        Box::pin(async move { Ok(SelectAnswer { selections, raw }) })
    }
    fn take_transcript(&mut self) -> Vec<serde_json::Value> {
        std::mem::take(&mut self.transcript)
    }
}

fn frame(seq: u64, depth: f32) -> Frame {
    let (w, h) = (8, 6);
    let mut rgb = Rgb8Image::filled(w, h, 0);
    rgb.put(2, 1, [200, 10, 20]);
    let mut inst = InstanceImage::filled(w, h, 1);
    let i = inst.index(2, 1);
    inst.data[i] = 11;
    Frame {
        header: FrameHeader {
            v: PROTOCOL_VERSION,
            camera: "front".into(),
            seq,
            stamp_s: seq as f64,
            intrinsics: Intrinsics::from_hfov(w, h, 1.0),
            T_base_camera: Pose::identity(),
        },
        rgb,
        depth: DepthImage::filled(w, h, depth),
        instance: Some(inst),
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_served_planner_answers_over_two_sessions_and_refuses_bad_requests() {
    let t0 = Instant::now();
    let keys = KeySpace::new("test/planner-unit").unwrap();
    let port = free_port();
    let server_session = bus::open(&BusConfig::serve_on(port)).await.unwrap();
    let client_session = bus::open(&BusConfig::connect_to(port)).await.unwrap();
    let server_env = PlannerEnv { world: WorldClient::new(server_session.clone(), keys.clone(), "front") };
    let client_env = PlannerEnv { world: WorldClient::new(client_session.clone(), keys.clone(), "front") };
    let server =
        PlannerServer::new(&server_env, "echo", Box::new(Echo { episode: None, transcript: Vec::new() })).unwrap();
    let alive = server.alive_key();
    assert_eq!(alive, "test/planner-unit/alive/planner/echo");
    tokio::spawn(server.serve());
    bus::wait_alive(&client_session, &alive, Duration::from_secs(20)).await.unwrap();

    // Through the registry, as `--planner zenoh=echo` builds it.
    let mut planner = gam_planners::builtin().build("zenoh=echo?timeout_s=5", &client_env).unwrap();
    assert_eq!(planner.name(), "zenoh=echo");
    assert!(!planner.needs_instance_ids(), "unknown before the first episode");
    planner.begin_episode(&EpisodeInfo { id: "t_id_007".into() }).await.unwrap();
    assert!(planner.needs_instance_ids(), "the served planner says it needs instance ids");
    let (current, start) = (frame(9, 1.25), frame(2, 0.5));
    let queries = vec![TargetQuery {
        role: "object".into(),
        text: "the red block".into(),
        form: QueryForm::Object,
        referent: Some("block_red".into()),
        candidates: vec![],
        position_m: None,
    }];
    let request = SelectRequest {
        step: "red_block",
        instruction: "put it back",
        queries: &queries,
        frame: &current,
        context: vec![ContextFrame { label: "start", stamp_s: 0.5, frame: &start }],
        objects: &[],
    };
    let answer = planner.select(&request).await.unwrap();
    assert_eq!(
        answer.raw,
        "Some(\"t_id_007\") red_block put it back 9 rgb=[200, 10, 20] inst=Some(11) ctx=start@0.5:2:0.5"
    );
    assert_eq!(
        answer.selections,
        vec![Selection { role: "object".into(), points: vec![PixelPoint::new(2.0, 1.0)], none: false }]
    );
    // The served planner's transcript travels with the reply.
    assert_eq!(planner.take_transcript(), vec![serde_json::json!({"asked": "red_block", "latency_ms": 1.5})]);
    assert!(planner.take_transcript().is_empty());

    // A malformed request: an error reply naming the field; the server keeps serving.
    let key = "test/planner-unit/planner/echo/select";
    let bad = codec::encode_bulk(&serde_json::json!({"v": PROTOCOL_VERSION, "step": "s", "instruction": 3}), &[]);
    match bus::query(&client_session, key, bad, Duration::from_secs(5)).await {
        Err(BusError::Remote { reply, .. }) => {
            assert_eq!(reply.error.code, ErrorCode::BadRequest);
            assert_eq!(reply.error.field.as_deref(), Some("instruction"), "{reply}");
        }
        other => panic!("expected an error reply, got {other:?}"),
    }
    match bus::query(&client_session, key, b"not a frame".to_vec(), Duration::from_secs(5)).await {
        Err(BusError::Remote { reply, .. }) => assert_eq!(reply.error.code, ErrorCode::BadRequest, "{reply}"),
        other => panic!("expected an error reply, got {other:?}"),
    }
    assert!(planner.select(&request).await.is_ok(), "the server keeps serving after bad requests");

    // No planner on the key: the error names the key.
    let mut missing = ZenohPlanner::new(&client_env, "nobody").unwrap().with_timeout(Duration::from_millis(500));
    let err = missing.begin_episode(&EpisodeInfo { id: "x".into() }).await.unwrap_err().to_string();
    assert!(err.contains("zenoh=nobody") && err.contains("test/planner-unit/planner/nobody/begin"), "{err}");
    let err = missing.select(&request).await.unwrap_err().to_string();
    assert!(err.contains("test/planner-unit/planner/nobody/select") && err.contains("no reply"), "{err}");
    // Full keys work too; wildcards do not.
    let full = ZenohPlanner::new(&client_env, "test/planner-unit/planner/echo/select").unwrap();
    assert_eq!(full.prefix(), "test/planner-unit/planner/echo");
    assert!(gam_planners::builtin().build("zenoh=a/*", &client_env).is_err());
    assert!(gam_planners::builtin().build("zenoh=echo?nope=1", &client_env).is_err());
    assert!(gam_planners::builtin().build("zenoh", &client_env).is_err());
    eprintln!("in-process planner round trips: {:.1} s", t0.elapsed().as_secs_f64());
}

fn eval(planner: &str, ports: &[u16], out: &Path) -> serde_json::Value {
    crate::support::eval_restore_layout("test/planner-e2e", &["--planner", planner], ports, out)
}

fn without_planner(v: serde_json::Value) -> serde_json::Value {
    crate::support::without_key(v, "planner")
}

#[tokio::test(flavor = "multi_thread")]
async fn eval_with_a_served_oracle_gives_the_oracle_report() {
    let ns = "test/planner-e2e";
    let keys = KeySpace::new(ns).unwrap();
    let (_world, wport) = spawn_world(ns);
    let (_skill, sport) = spawn_skill(ns, wport, &[]);
    let (mut served, pport) = spawn_served("planner", "oracle", ns, wport);
    let session = crate::support::connect_to_ports(&[wport, sport, pport]).await;
    bus::wait_alive(&session, &keys.alive("planner/oracle"), Duration::from_secs(90)).await.unwrap();
    drop(session);

    let dir = std::env::temp_dir().join(format!("gam-test-planner-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let remote = eval("zenoh=oracle", &[wport, sport, pport], &dir.join("zenoh"));
    assert!(served.is_running(), "the planner server died");
    let local = eval("oracle", &[wport, sport], &dir.join("oracle"));
    assert_eq!(remote["planner"], "zenoh=oracle");
    assert_eq!(local["planner"], "oracle");
    assert_eq!(remote["episodes"].as_array().map(Vec::len), Some(3));
    let completed = remote["tasks"][0]["id"]["steps_completed"].as_u64().unwrap_or(0);
    assert!(completed > 0, "the served oracle completed no step: {}", remote["tasks"]);
    assert_eq!(without_planner(remote), without_planner(local), "the served oracle's report differs");
    let _ = std::fs::remove_dir_all(&dir);
}
