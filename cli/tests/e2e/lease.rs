//! The world's exclusive controller lease, across processes: the first controller to
//! execute holds the arm; a second one, and an anonymous client, are refused `busy`
//! naming the holder while the arm does not move; the lease ends with the holder's
//! liveliness and the second controller then drives the arm.

use std::time::Duration;

use crate::support::{connect_and_wait_world, spawn_world};
use gam_bus::world::WorldClient;
use gam_bus::BusError;
use gam_core::keys::KeySpace;
use gam_core::wire::{ActionTarget, ErrorCode};

fn step(q: [f64; 7]) -> [ActionTarget; 1] {
    [ActionTarget { q_rad: q, gripper_width_m: 0.08 }]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_controller_is_refused_busy_until_the_holder_is_gone() {
    let ns = format!("test/lease{}", std::process::id());
    let keys = KeySpace::new(&ns).unwrap();
    let (_world, port) = spawn_world(&ns);
    let a_session = connect_and_wait_world(port, &keys).await;
    let b_session = connect_and_wait_world(port, &keys).await;
    let a = WorldClient::new(a_session.clone(), keys.clone(), "front").with_controller(Some("arm-a".into()));
    let b = WorldClient::new(b_session.clone(), keys.clone(), "front").with_controller(Some("arm-b".into()));
    let anonymous = WorldClient::new(b_session.clone(), keys.clone(), "front");
    a.reset(&gam_sim::scenes::blocks_and_cups(), 0).await.unwrap();
    let q0 = a.state().await.unwrap().q_rad;
    let _a_token = a.declare_controller().await.unwrap();
    let _b_token = b.declare_controller().await.unwrap();

    // A controller without a token cannot take the lease.
    let c = WorldClient::new(b_session.clone(), keys.clone(), "front").with_controller(Some("no-token".into()));
    match c.execute(&step(q0)).await {
        Err(BusError::Remote { reply, .. }) => {
            assert_eq!(reply.error.code, ErrorCode::BadRequest);
            assert!(reply.error.message.contains("alive/controller/no-token"), "{}", reply.error.message);
        }
        other => panic!("expected a refusal, got {other:?}"),
    }

    let mut q1 = q0;
    q1[0] += 0.02;
    a.execute(&step(q1)).await.unwrap();
    let mut q2 = q1;
    q2[0] += 0.02;
    for (who, client) in [("arm-b", &b), ("anonymous", &anonymous)] {
        match client.execute(&step(q2)).await {
            Err(BusError::Remote { reply, .. }) => {
                assert_eq!(reply.error.code, ErrorCode::Busy, "{who}");
                assert!(reply.error.message.contains("`arm-a`"), "{who}: {}", reply.error.message);
                assert_eq!(reply.error.field.as_deref(), Some("controller"));
            }
            other => panic!("{who}: expected busy, got {other:?}"),
        }
    }
    let q_now = b.state().await.unwrap().q_rad;
    assert!((q_now[0] - q1[0]).abs() < 1e-9, "the refused executes did not move the arm: {q_now:?}");
    // The holder keeps driving.
    a.execute(&step(q2)).await.unwrap();

    // The holder goes away: its liveliness ends, and with it the lease.
    drop(_a_token);
    a_session.close().await.unwrap();
    let mut q3 = q2;
    q3[0] += 0.02;
    let deadline = tokio::time::Instant::now() + Duration::from_secs(10);
    loop {
        match b.execute(&step(q3)).await {
            Ok(r) => {
                assert!((r.state.q_rad[0] - q3[0]).abs() < 1e-6);
                break;
            }
            Err(e) if tokio::time::Instant::now() < deadline => {
                tracing::debug!("still leased: {e}");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => panic!("the lease did not end with the holder: {e}"),
        }
    }
    // Now arm-b holds it: the anonymous client is refused, naming arm-b.
    let err = anonymous.execute(&step(q3)).await.unwrap_err().to_string();
    assert!(err.contains("`arm-b`"), "{err}");
}
