//! A tracker as a service: [`TrackerSlot`] holds a tracker with what it was last
//! initialised on and does one tracking step (reinit when asked, then follow the tracks
//! into a frame); [`SlotBackend`] serves a slot over zenoh as a
//! `gam_bus::tracker::TrackerBackend` (`<ns>/tracker/<name>/{reinit,track,info}`),
//! whether the slot belongs to the embedded skill or to `gam serve tracker`.

use std::sync::{Arc, Mutex};

use async_trait::async_trait;
use gam_bus::tracker::TrackerBackend;
use gam_bus::world::WorldClient;
use gam_core::robot::RobotModel;
use gam_core::skill_wire::{TrackReinit, TrackReply, TrackRequest, TrackerAck, TrackerInfo, TrackerReinit, ROLES};
use gam_core::wire::{ErrorCode, ErrorReply, Frame, RobotState, PROTOCOL_VERSION};

use super::{LabelledPoint, TrackedPoint, Tracker, TrackerError};
use gam_perception::{RobotView, DEFAULT_ROBOT_MARGIN_M};

/// A tracking step that failed, and in which part.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrackStepError {
    /// Reinitialising on the frame failed; the previous tracks are kept.
    #[error("tracker reinit: {0}")]
    Reinit(TrackerError),
    /// Following the tracks into the frame failed; the previous tracks are kept.
    #[error("tracker update: {0}")]
    Update(TrackerError),
}

/// The tracker and what it was last initialised on.
pub struct TrackerSlot {
    tracker: Box<dyn Tracker>,
    /// The name it is served under (the tracker's own name unless given).
    name: String,
    /// The frame sequence number and labels of the last reinit.
    reinit: Option<(u64, Vec<String>)>,
    /// The robot model, for the self-filter of requests that carry only the joint state.
    robot: Option<RobotModel>,
}

impl std::fmt::Debug for TrackerSlot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrackerSlot")
            .field("tracker", &self.tracker.name())
            .field("name", &self.name)
            .field("reinit", &self.reinit)
            .finish()
    }
}

/// The roles present among `points`, in slot order (object, destination).
pub fn roles_of(points: &[LabelledPoint]) -> Vec<String> {
    ROLES.iter().filter(|r| points.iter().any(|p| p.label == **r)).map(|r| (*r).to_owned()).collect()
}

impl TrackerSlot {
    /// A slot for `tracker`, shared by the skill and the service.
    pub fn new(tracker: Box<dyn Tracker>) -> Arc<Mutex<Self>> {
        let name = tracker.name().to_owned();
        Self::with_name(tracker, &name)
    }

    /// A slot served under `name` instead of the tracker's own name.
    pub fn with_name(tracker: Box<dyn Tracker>, name: &str) -> Arc<Mutex<Self>> {
        Arc::new(Mutex::new(Self { tracker, name: name.to_owned(), reinit: None, robot: None }))
    }

    /// The name it is served under.
    pub fn name(&self) -> String {
        self.name.clone()
    }

    /// Whether the tracker needs the simulator's instance ids in every frame.
    pub fn needs_instance_ids(&self) -> bool {
        self.tracker.name() == super::SimTruthTracker::NAME
    }

    /// Sets the robot model that requests with only a joint state are self-filtered with.
    pub fn set_robot(&mut self, robot: RobotModel) {
        self.robot = Some(robot);
    }

    /// The robot's own pixels on `frame` at `state`, when the slot knows the robot (its
    /// model is posed in place: no copy per frame).
    pub fn robot_view(&mut self, frame: &Frame, state: &RobotState) -> Option<Arc<RobotView>> {
        let robot = self.robot.as_mut()?;
        Some(Arc::new(RobotView::compute(
            robot,
            &frame.camera(),
            &state.q_rad,
            state.gripper_width_m,
            DEFAULT_ROBOT_MARGIN_M,
        )))
    }

    /// One tracking step on `frame`. With `reinit`, the tracks are first replaced by its
    /// points with the labels `roles`, unless they were initialised on frame
    /// `reinit.keep_seq` with the same roles. Then, unless `frame` is the frame of the
    /// last reinit (whose tracks are current), the tracks follow into `frame`. `view` is
    /// the robot's pixels on `frame`. Returns the tracks and whether they were reinitialised.
    pub fn track(
        &mut self,
        frame: &Frame,
        view: Option<Arc<RobotView>>,
        reinit: Option<&TrackReinit>,
        roles: &[String],
    ) -> Result<(Vec<TrackedPoint>, bool), TrackStepError> {
        let mut reinitialised = false;
        if let Some(r) = reinit {
            let keep =
                matches!((&self.reinit, r.keep_seq), (Some((seq, labels)), Some(k)) if *seq == k && labels == roles);
            if !keep {
                self.tracker.set_robot_view(view.clone());
                self.tracker.reinit(frame, &r.points).map_err(TrackStepError::Reinit)?;
                self.reinit = Some((frame.header.seq, roles.to_vec()));
                reinitialised = true;
            }
        }
        let same_frame = self.reinit.as_ref().is_some_and(|(seq, _)| *seq == frame.header.seq);
        let points = if same_frame {
            self.tracker.points()
        } else {
            self.tracker.set_robot_view(view);
            self.tracker.update(frame).map_err(TrackStepError::Update)?
        };
        Ok((points, reinitialised))
    }
}

/// Serves a [`TrackerSlot`]: `reinit` places the points on the world's latest frame (the
/// named frame when a `seq` is given), `track` works on the frame it is sent.
#[derive(Debug, Clone)]
pub struct SlotBackend {
    slot: Arc<Mutex<TrackerSlot>>,
    world: WorldClient,
}

impl SlotBackend {
    /// A backend for `slot`; `world` is where `reinit` reads the latest frame and state.
    pub fn new(slot: Arc<Mutex<TrackerSlot>>, world: WorldClient) -> Self {
        Self { slot, world }
    }
}

fn poisoned() -> ErrorReply {
    ErrorReply::new(ErrorCode::Internal, "tracker poisoned", None)
}

fn step_error(e: TrackStepError) -> ErrorReply {
    let (TrackStepError::Reinit(inner) | TrackStepError::Update(inner)) = &e;
    match inner {
        TrackerError::NotInitialised { .. } => ErrorReply::new(ErrorCode::InvalidState, e.to_string(), None),
        TrackerError::PointOutsideFrame { .. } => {
            ErrorReply::new(ErrorCode::BadRequest, e.to_string(), Some("reinit.points".into()))
        }
        _ => ErrorReply::new(ErrorCode::BadRequest, e.to_string(), Some("frame".into())),
    }
}

#[async_trait]
impl TrackerBackend for SlotBackend {
    fn info(&self) -> TrackerInfo {
        let (tracker, needs_instance_ids) =
            self.slot.lock().map(|s| (s.name(), s.needs_instance_ids())).unwrap_or_default();
        TrackerInfo { v: PROTOCOL_VERSION, tracker, needs_instance_ids }
    }

    async fn reinit(&self, req: TrackerReinit) -> Result<TrackerAck, ErrorReply> {
        let (name, with_instance, knows_robot) = {
            let s = self.slot.lock().map_err(|_| poisoned())?;
            (s.name(), s.needs_instance_ids(), s.robot.is_some())
        };
        let frame = self
            .world
            .frame(with_instance)
            .await
            .map_err(|e| ErrorReply::new(ErrorCode::Internal, format!("reading the frame: {e}"), None))?;
        if frame.header.camera != req.frame.camera {
            return Err(ErrorReply::new(
                ErrorCode::BadRequest,
                format!("unknown frame: camera `{}` (this tracker sees `{}`)", req.frame.camera, frame.header.camera),
                Some("frame.camera".into()),
            ));
        }
        if let Some(seq) = req.frame.seq {
            if seq != frame.header.seq {
                return Err(ErrorReply::new(
                    ErrorCode::InvalidState,
                    format!("frame {seq} is not the latest frame ({})", frame.header.seq),
                    Some("frame.seq".into()),
                ));
            }
        }
        // The robot's own pixels on this frame, when the slot knows the robot's model.
        let state =
            match knows_robot {
                true => Some(self.world.state().await.map_err(|e| {
                    ErrorReply::new(ErrorCode::Internal, format!("reading the robot state: {e}"), None)
                })?),
                false => None,
            };
        let mut s = self.slot.lock().map_err(|_| poisoned())?;
        let view = state.and_then(|st| s.robot_view(&frame, &st));
        s.tracker.set_robot_view(view);
        s.tracker
            .reinit(&frame, &req.points)
            .map_err(|e| ErrorReply::new(ErrorCode::BadRequest, e.to_string(), Some("points".into())))?;
        s.reinit = Some((frame.header.seq, roles_of(&req.points)));
        Ok(TrackerAck { v: PROTOCOL_VERSION, tracker: name, points: req.points.len(), frame_seq: frame.header.seq })
    }

    async fn track(&self, req: TrackRequest, frame: Frame) -> Result<TrackReply, ErrorReply> {
        let mut s = self.slot.lock().map_err(|_| poisoned())?;
        let view = req.state.as_ref().and_then(|st| s.robot_view(&frame, st));
        let roles = req.reinit.as_ref().map(|r| roles_of(&r.points)).unwrap_or_default();
        let (points, reinitialised) = s.track(&frame, view, req.reinit.as_ref(), &roles).map_err(step_error)?;
        Ok(TrackReply { v: PROTOCOL_VERSION, tracker: s.name(), frame_seq: frame.header.seq, reinitialised, points })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use std::time::Duration;

    use gam_bus::tracker::{TrackerClient, TrackerServer};
    use gam_bus::{self as bus, BusConfig};
    use gam_core::keys::KeySpace;

    use super::*;
    use crate::tracker::by_name;
    use gam_perception::test_scenes::*;

    /// Every known tracker served over zenoh gives, frame by frame, the tracks the same
    /// tracker gives in-process, through a reinit on the first frame, a pick and place
    /// that carries the block over the table, and a kept reinit on the first frame again.
    #[tokio::test(flavor = "multi_thread")]
    async fn a_served_tracker_tracks_as_the_same_tracker_in_process() {
        let session = bus::open(&BusConfig::default()).await.unwrap();
        let keys = KeySpace::new("test/tracker-service").unwrap();
        let robot = RobotModel::panda().unwrap();
        for name in super::super::KNOWN_TRACKERS {
            let mut w = world(&scene(
                vec![block("red", RED, [0.45, 0.12], 0.3), block("blue", BLUE, [0.4, -0.05], 0.0)],
                gam_core::wire::Appearance::default(),
            ));
            let world_client = gam_bus::world::WorldClient::new(session.clone(), keys.clone(), "front");
            let served = TrackerSlot::new(by_name(name).unwrap());
            served.lock().unwrap().set_robot(robot.clone());
            let server =
                TrackerServer::start(&session, &keys, Arc::new(SlotBackend::new(served, world_client))).await.unwrap();
            let client = TrackerClient::new(session.clone(), keys.clone(), name, Duration::from_secs(10));
            client.wait_alive(Duration::from_secs(10)).await.unwrap();
            let info = client.info().await.unwrap();
            assert_eq!((info.tracker.as_str(), info.needs_instance_ids), (name, name == "sim-truth"));

            let local = TrackerSlot::new(by_name(name).unwrap());
            let f0 = w.render_now();
            let p = visible_point(&f0, truth(&w, "red").instance_id).unwrap();
            let points =
                vec![LabelledPoint::new("object", p.x_px, p.y_px), LabelledPoint::new("destination", 320.0, 400.0)];
            let roles = roles_of(&points);
            let mut frames =
                vec![(f0.clone(), w.state(), Some(TrackReinit { points: points.clone(), keep_seq: None }))];
            for c in pick_place_chunks(&w, "red", [0.47, -0.2], 0.0, 4) {
                w.execute(&c).unwrap();
                frames.push((w.render_now(), w.state(), None));
            }
            for (k, (frame, state, reinit)) in frames.iter().enumerate() {
                // In-process the skill computes the robot's pixels itself, from the same model.
                let mut robot_here = robot.clone();
                let view = Some(Arc::new(RobotView::compute(
                    &mut robot_here,
                    &frame.camera(),
                    &state.q_rad,
                    state.gripper_width_m,
                    DEFAULT_ROBOT_MARGIN_M,
                )));
                let expected = local.lock().unwrap().track(frame, view, reinit.as_ref(), &roles).unwrap();
                let req = TrackRequest {
                    v: PROTOCOL_VERSION,
                    frame: frame.header.clone(),
                    state: Some(state.clone()),
                    reinit: reinit.clone(),
                };
                let got = client.track(&req, frame).await.unwrap();
                // The same tracks; positions travel as JSON numbers (within 1e-9 px).
                let (points, reinitialised) = expected;
                assert_eq!(got.reinitialised, reinitialised, "{name}: frame {k}");
                assert_eq!(got.points.len(), points.len(), "{name}: frame {k}");
                for (g, e) in got.points.iter().zip(&points) {
                    assert_eq!((&g.label, g.visible, g.error), (&e.label, e.visible, e.error), "{name}: frame {k}");
                    let d = (g.point.x_px - e.point.x_px).abs().max((g.point.y_px - e.point.y_px).abs());
                    assert!(d < 1e-9, "{name}: frame {k}: {g:?} vs {e:?}");
                }
                assert_eq!(got.frame_seq, frame.header.seq);
            }
            // A reinit on a frame the tracks were initialised on, with `keep_seq` naming it,
            // keeps them.
            let keep = TrackReinit { points, keep_seq: Some(f0.header.seq) };
            let req = TrackRequest { v: PROTOCOL_VERSION, frame: f0.header.clone(), state: None, reinit: Some(keep) };
            let got = client.track(&req, &f0).await.unwrap();
            assert!(!got.reinitialised, "{name}: the reinit on frame {} was not kept", f0.header.seq);
            drop(server);
        }
    }

    /// A track before any reinit is refused as `invalid-state`, and a frame whose blobs do
    /// not match its header as `bad-request` naming the blob; the service keeps serving.
    #[tokio::test(flavor = "multi_thread")]
    async fn bad_track_requests_are_refused_with_the_reason() {
        let session = bus::open(&BusConfig::default()).await.unwrap();
        let keys = KeySpace::new("test/tracker-service-errors").unwrap();
        let world_client = gam_bus::world::WorldClient::new(session.clone(), keys.clone(), "front");
        let slot = TrackerSlot::new(by_name("lk").unwrap());
        let _server =
            TrackerServer::start(&session, &keys, Arc::new(SlotBackend::new(slot, world_client))).await.unwrap();
        let client = TrackerClient::new(session.clone(), keys.clone(), "lk", Duration::from_secs(10));
        client.wait_alive(Duration::from_secs(10)).await.unwrap();
        let mut w = world(&scene(vec![block("red", RED, [0.45, 0.12], 0.3)], gam_core::wire::Appearance::default()));
        let f = w.render_now();
        let req = TrackRequest { v: PROTOCOL_VERSION, frame: f.header.clone(), state: None, reinit: None };
        match client.track(&req, &f).await {
            Err(gam_bus::BusError::Remote { reply, .. }) => {
                assert_eq!(reply.error.code, ErrorCode::InvalidState, "{reply}")
            }
            other => panic!("expected invalid-state, got {other:?}"),
        }
        let mut bytes = gam_core::skill_wire::encode_track_request(&req, &f);
        bytes.truncate(bytes.len() - 10);
        let key = keys.tracker_track("lk");
        match bus::query(&session, &key, bytes, Duration::from_secs(10)).await {
            Err(gam_bus::BusError::Remote { reply, .. }) => {
                assert_eq!(reply.error.code, ErrorCode::BadRequest, "{reply}")
            }
            other => panic!("expected bad-request, got {other:?}"),
        }
        assert_eq!(client.info().await.unwrap().tracker, "lk", "the service stopped serving");
    }
}
