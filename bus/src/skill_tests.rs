//! Both goal forms against one server, a client against a skill that only answers
//! queries, and refusals on the put form.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use gam_core::skill_wire::{FrameRef, Outcome, Phase, SkillLimits, SkillTarget};
use gam_core::wire::RobotState;
use gam_core::PixelPoint;

use super::*;
use crate::{open, BusConfig};
use zenoh::query::ConsolidationMode;

/// Two feedbacks (chunks 0 and 1), then success after two chunks.
struct TwoChunks;

fn feedback(goal_id: &str, chunk_index: u32) -> SkillFeedback {
    SkillFeedback {
        goal_id: goal_id.into(),
        chunk_index,
        phase: Phase::Approach,
        grounded: Vec::new(),
        prompts: Vec::new(),
        frame_seq: u64::from(chunk_index),
        state: RobotState {
            v: PROTOCOL_VERSION,
            seq: u64::from(chunk_index),
            stamp_s: 0.1 * f64::from(chunk_index),
            q_rad: gam_core::robot::PANDA_READY_Q,
            gripper_width_m: 0.08,
        },
        executed: Vec::new(),
        clouds: Vec::new(),
    }
}

#[async_trait]
impl Skill for TwoChunks {
    async fn validate(&self, goal: &SkillGoal) -> Result<(), ErrorReply> {
        if goal.operation == "refuse me" {
            return Err(ErrorReply::new(ErrorCode::BadRequest, "refused by the skill", Some("operation".into())));
        }
        Ok(())
    }

    async fn run(&self, goal: SkillGoal, ctx: GoalContext) -> SkillResult {
        if goal.operation == "panic" {
            tokio::task::yield_now().await;
            panic!("boom in {}", goal.goal_id);
        }
        for k in 0..2 {
            ctx.send_feedback(feedback(&goal.goal_id, k));
        }
        SkillResult::succeeded(&goal.goal_id, 2, 0.2)
    }
}

fn goal(id: &str) -> SkillGoal {
    SkillGoal {
        v: PROTOCOL_VERSION,
        goal_id: id.into(),
        operation: "pick up the object".into(),
        targets: vec![SkillTarget {
            role: "object".into(),
            label: "the block".into(),
            frame: FrameRef { camera: "front".into(), seq: None },
            points: vec![PixelPoint::new(10.0, 10.0)],
            box_2d: None,
        }],
        limits: SkillLimits::default(),
        preempt: false,
        report_clouds: false,
    }
}

async fn sessions() -> (Session, Session) {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let server = open(&BusConfig::serve_on(port)).await.unwrap();
    let client = open(&BusConfig::connect_to(port)).await.unwrap();
    (server, client)
}

async fn events(client: &SkillClient, goal: &SkillGoal) -> Vec<GoalEvent> {
    let mut handle = client.send(goal).await.unwrap();
    let mut out = Vec::new();
    loop {
        let e = handle.next().await.unwrap();
        let last = matches!(e, GoalEvent::Result(_));
        out.push(e);
        if last {
            return out;
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn the_put_form_and_the_query_form_carry_the_same_replies() {
    let (server, client_session) = sessions().await;
    let keys = KeySpace::new("test/forms").unwrap();
    let _server = SkillServer::start(&server, &keys, "two", Arc::new(TwoChunks)).await.unwrap();
    let client = SkillClient::new(client_session.clone(), keys.clone(), "two");
    client.wait_alive(Duration::from_secs(10)).await.unwrap();

    // The client's own way: the skill subscribes to goal puts, so it puts.
    let by_put = events(&client, &goal("g1")).await;
    assert_eq!(
        by_put,
        vec![
            GoalEvent::Feedback(feedback("g1", 0)),
            GoalEvent::Feedback(feedback("g1", 1)),
            GoalEvent::Result(SkillResult::succeeded("g1", 2, 0.2)),
        ]
    );
    let puts = client.puts.get().expect("the put form was set up");
    assert!(puts.in_flight.lock().unwrap().is_empty(), "a finished goal leaves nothing in flight");
    // The same client in the query form: the same events.
    assert_eq!(events(&client.clone().query_form_only(), &goal("g1")).await, by_put);

    // The query form, by hand: accepted, the same feedback, the same result.
    let replies = client_session
        .get(keys.skill_goal("two"))
        .payload(codec::encode_json(&goal("g1")))
        .consolidation(ConsolidationMode::None)
        .timeout(Duration::from_secs(10))
        .await
        .unwrap();
    let mut by_query = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let sample = reply.into_result().unwrap();
        by_query.push(codec::decode_json::<SkillReply>(&sample.payload().to_bytes()).unwrap());
    }
    assert_eq!(by_query.len(), 4, "{by_query:?}");
    assert_eq!(by_query[0], SkillReply::Accepted { v: PROTOCOL_VERSION, goal_id: "g1".into() });
    for (q, p) in by_query[1..].iter().zip(&by_put) {
        match (q, p) {
            (SkillReply::Feedback { feedback: a, .. }, GoalEvent::Feedback(b)) => assert_eq!(a, b),
            (SkillReply::Result { result: a, .. }, GoalEvent::Result(b)) => assert_eq!(a, b),
            other => panic!("the forms differ: {other:?}"),
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn refusals_on_the_put_form_name_the_field_and_bad_bytes_get_one_too() {
    let (server, client_session) = sessions().await;
    let keys = KeySpace::new("test/refuse").unwrap();
    let _server = SkillServer::start(&server, &keys, "two", Arc::new(TwoChunks)).await.unwrap();
    let client = SkillClient::new(client_session.clone(), keys.clone(), "two");
    client.wait_alive(Duration::from_secs(10)).await.unwrap();

    let mut g = goal("r1");
    g.targets.clear();
    match client.send(&g).await {
        Err(SkillError::Refused(e)) => {
            assert_eq!((e.error.code, e.error.field.as_deref()), (ErrorCode::BadRequest, Some("targets")));
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    let mut g = goal("r2");
    g.operation = "refuse me".into();
    match client.send(&g).await {
        Err(SkillError::Refused(e)) => assert_eq!(e.error.message, "refused by the skill"),
        other => panic!("expected a refusal, got {other:?}"),
    }

    // Raw bytes on the put form, as a peer in another language would send them.
    let (tx, mut rx) = mpsc::unbounded_channel();
    let _replies = client_session
        .declare_subscriber(keys.skill_replies("two", "raw-1"))
        .callback(move |s| {
            let _ = tx.send(s.payload().to_bytes().into_owned());
        })
        .await
        .unwrap();
    let key = keys.skill_goal_put("two", "raw-1");
    for (raw, goal_id, code, field) in [
        (b"not json".to_vec(), "", ErrorCode::BadRequest, None),
        (
            br#"{"v":1,"goal_id":"n","operation":"pick","targets":[{"role":"object","frame":{"camera":"front"},"points":[{"x_px":null,"y_px":3.0}]}]}"#.to_vec(),
            "n",
            ErrorCode::BadRequest,
            Some("targets[0].points[0].x_px"),
        ),
        (br#"{"v":9,"goal_id":"old"}"#.to_vec(), "old", ErrorCode::UnsupportedVersion, Some("v")),
    ] {
        client_session.put(key.as_str(), raw).await.unwrap();
        let bytes = tokio::time::timeout(Duration::from_secs(10), rx.recv()).await.unwrap().unwrap();
        match codec::decode_json::<SkillReply>(&bytes).unwrap() {
            SkillReply::Refused { goal_id: id, error, .. } => {
                assert_eq!((id.as_str(), error.code, error.field.as_deref()), (goal_id, code, field));
            }
            other => panic!("expected refused, got {other:?}"),
        }
    }
    // A skill that panics ends its goal with an internal failure naming the panic.
    let mut g = goal("p");
    g.operation = "panic".into();
    let r = client.run(&g, |_| {}).await.unwrap();
    assert_eq!((r.outcome, r.cause), (Outcome::Failed, Some(FailureCause::Internal)), "{r:?}");
    assert!(r.message.contains("panicked: boom in p"), "{}", r.message);
    // Still serving.
    let r = client.run(&goal("ok"), |_| {}).await.unwrap();
    assert_eq!(r.outcome, Outcome::Succeeded);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_skill_that_only_answers_queries_gets_goals_by_query() {
    let (server, client_session) = sessions().await;
    let keys = KeySpace::new("test/query-only").unwrap();
    // A peer that implements the query form alone: accepted, one feedback, the result.
    let _goal = server
        .declare_queryable(keys.skill_goal("q"))
        .callback(|query| {
            let goal: SkillGoal = codec::decode_json(&query.payload().unwrap().to_bytes()).unwrap();
            for reply in [
                SkillReply::Accepted { v: PROTOCOL_VERSION, goal_id: goal.goal_id.clone() },
                SkillReply::Feedback { v: PROTOCOL_VERSION, feedback: feedback(&goal.goal_id, 0) },
                SkillReply::Result { v: PROTOCOL_VERSION, result: SkillResult::succeeded(&goal.goal_id, 1, 0.1) },
            ] {
                query.reply(query.key_expr().clone(), codec::encode_json(&reply)).wait().unwrap();
            }
        })
        .await
        .unwrap();
    let _token = server.liveliness().declare_token(keys.alive("skill/q")).await.unwrap();
    let client = SkillClient::new(client_session, keys, "q");
    client.wait_alive(Duration::from_secs(10)).await.unwrap();
    assert_eq!(
        events(&client, &goal("q1")).await,
        vec![GoalEvent::Feedback(feedback("q1", 0)), GoalEvent::Result(SkillResult::succeeded("q1", 1, 0.1))]
    );
}

/// Waits for the test to open its gate before the first feedback; panics in validation
/// when asked to.
struct Gated {
    gate: Arc<tokio::sync::Notify>,
}

#[async_trait]
impl Skill for Gated {
    async fn validate(&self, goal: &SkillGoal) -> Result<(), ErrorReply> {
        if goal.operation == "panic in validate" {
            panic!("validate boom");
        }
        Ok(())
    }

    async fn run(&self, goal: SkillGoal, ctx: GoalContext) -> SkillResult {
        self.gate.notified().await;
        ctx.send_feedback(feedback(&goal.goal_id, 0));
        SkillResult::succeeded(&goal.goal_id, 1, 0.1)
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn accepted_goes_out_when_the_skill_first_waits_and_a_panicking_validation_is_refused() {
    let (server, client_session) = sessions().await;
    let keys = KeySpace::new("test/gated").unwrap();
    let gate = Arc::new(tokio::sync::Notify::new());
    let _server = SkillServer::start(&server, &keys, "gated", Arc::new(Gated { gate: gate.clone() })).await.unwrap();
    let client = SkillClient::new(client_session.clone(), keys.clone(), "gated");
    client.wait_alive(Duration::from_secs(10)).await.unwrap();
    for (form, client) in [("put", client.clone()), ("query", client.clone().query_form_only())] {
        // The skill waits on the gate before anything else: `send` returns on `accepted`
        // alone (it would wait for ever if `accepted` rode only with the first feedback).
        let mut handle = tokio::time::timeout(Duration::from_secs(10), client.send(&goal(form)))
            .await
            .unwrap_or_else(|_| panic!("{form} form: no `accepted` while the skill waits"))
            .unwrap();
        gate.notify_one();
        assert_eq!(handle.next().await.unwrap(), GoalEvent::Feedback(feedback(form, 0)), "{form} form");
        assert_eq!(handle.next().await.unwrap(), GoalEvent::Result(SkillResult::succeeded(form, 1, 0.1)));
    }
    let mut g = goal("v");
    g.operation = "panic in validate".into();
    match client.send(&g).await {
        Err(SkillError::Refused(e)) => {
            assert_eq!(e.error.code, ErrorCode::Internal);
            assert!(e.error.message.contains("panicked: validate boom"), "{}", e.error.message);
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    // Still serving.
    gate.notify_one();
    assert_eq!(client.run(&goal("after"), |_| {}).await.unwrap().outcome, Outcome::Succeeded);
}
