"""`gam-peer serve-skill`, `serve-tracker` and `serve-grounder`, each started as its own
process (`python -m gam_peer serve-...`) on a free port:

- serve-skill with a scripted skill (tests/peers/served.py, built with the PeerEnv and
  its `--set` options): the Python SkillClient gets one goal's feedback and result; a
  SIGTERM while a goal runs withdraws the liveliness token (the client reports the skill
  lost, `wait_alive` finds no token) and the process exits 0;
- serve-tracker with the per-frame sim-truth tracker (tests/peers/sim_tracker.py), wrapped
  in a TrackerService reading a Rust `gam serve world`: info, a reinit on the world's
  frame and a track into a later frame through the TrackerClient; SIGTERM withdraws its
  token;
- serve-grounder with the truth grounder (tests/peers/truth_grounder.py) over the same
  Rust world: one request through the GrounderClient; SIGINT (Ctrl-C) stops it with
  exit 0;
- what the commands refuse with a message (no process), and which trackers get wrapped.
"""

from __future__ import annotations

import logging
import signal
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from gam_peer import messages as m
from gam_peer.bus import NoReplyError
from gam_peer.cli import PeerEnv, main, tracker_service
from gam_peer.errors import NotAliveError
from gam_peer.grounder import GrounderClient, GrounderPrompt, GrounderReply
from gam_peer.keys import KeySpace
from gam_peer.session import open_session, wait_alive
from gam_peer.skill import FrameRef, SkillClient, SkillFeedback, SkillGoal, SkillLimits, SkillLostError, SkillTarget
from gam_peer.tracker import LabelledPoint, TrackerClient, TrackerService
from gam_peer.world import WorldClient

from conftest import Procs, endpoint, free_port
from peers.sim_tracker import SimTruthTracker

log = logging.getLogger(__name__)

NS = "test/py-serve"

RED = m.ObjectSpec(
    id="red_block", kind="block", color_rgb=[220, 30, 40], size_m=[0.04, 0.04, 0.04], position_m=[0.5, 0.1]
)


def goal(gid: str, max_chunks: int) -> SkillGoal:
    return SkillGoal(
        goal_id=gid,
        operation="pick up the red block",
        targets=[SkillTarget(role="object", frame=FrameRef(camera="front"), points=[m.PixelPoint(x_px=1.0, y_px=2.0)])],
        limits=SkillLimits(max_chunks=max_chunks, max_duration_s=30.0),
    )


def test_serve_skill_answers_a_goal_and_withdraws_its_token_on_sigterm(procs: Procs) -> None:
    ns = f"{NS}-skill"
    port = free_port()
    proc = procs.python_peer(
        "serve-skill",
        "serve-skill",
        "peers.served:ScriptedSkill",
        "--name",
        "scripted",
        "--listen",
        endpoint(port),
        "--namespace",
        ns,
        "--set",
        "chunks=200",
        "--set",
        "period_s=0.05",
    )
    session = open_session(connect=[endpoint(port)])
    try:
        client = SkillClient(session, ns, "scripted")
        client.wait_alive(30.0)
        h = client.send(goal("g1", 3))
        fb = list(h)
        r = h.result()
        assert [f.chunk_index for f in fb] == [0, 1, 2] and all(f.goal_id == "g1" for f in fb)
        assert (r.goal_id, r.outcome, r.chunks) == ("g1", "succeeded", 3)
        assert r.message == "scripted: pick up the red block", "built with the PeerEnv (--name, --set)"

        # A goal of 200 chunks (10 s): SIGTERM after its first feedback. The server
        # withdraws its token before it cancels the goal, so the client hears of the
        # loss first.
        h = client.send(goal("g2", 200))
        assert isinstance(h.next(), SkillFeedback)
        t0 = time.monotonic()
        proc.popen.terminate()
        with pytest.raises(SkillLostError, match="liveliness token went away"):
            h.result()
        noticed = time.monotonic() - t0
        log.info("lost noticed %.3f s after SIGTERM", noticed)
        assert noticed < 2.0
        assert proc.popen.wait(10) == 0, "a clean stop on SIGTERM"
        with pytest.raises(NotAliveError):
            client.wait_alive(0.5)
        with pytest.raises(SkillLostError):
            client.send(goal("g3", 3))
        client.close()
    finally:
        session.close()  # type: ignore[no-untyped-call]


@pytest.fixture(scope="module")
def world(module_procs: Procs) -> Iterator[tuple[Procs, int, zenoh.Session, WorldClient]]:
    """A Rust world with a red block, and a session reaching it."""
    port = module_procs.serve_world(NS)
    session = open_session(connect=[endpoint(port)])
    try:
        wait_alive(session, f"{NS}/alive/world", 60.0)
        client = WorldClient(session, NS)
        client.reset(m.SceneSpec(objects=[RED]), 0)
        yield module_procs, port, session, client
    finally:
        session.close()  # type: ignore[no-untyped-call]


def point_on(frame: m.Frame, instance_id: int) -> LabelledPoint:
    """The instance pixel nearest its centroid."""
    assert frame.instance is not None
    rows, cols = np.nonzero(frame.instance == instance_id)
    assert rows.size > 0, f"instance {instance_id} is not in the frame"
    k = int(np.argmin((rows - rows.mean()) ** 2 + (cols - cols.mean()) ** 2))
    return LabelledPoint.at("object", float(cols[k]), float(rows[k]))


def on_instance(frame: m.Frame, p: m.PixelPoint) -> int:
    assert frame.instance is not None
    return int(frame.instance[int(np.floor(p.y_px + 0.5)), int(np.floor(p.x_px + 0.5))])


def test_serve_tracker_wraps_a_per_frame_tracker_over_the_world(procs: Procs, world: Any) -> None:
    _, world_port, _, wc = world
    port = free_port()
    proc = procs.python_peer(
        "serve-tracker",
        "serve-tracker",
        "peers.sim_tracker:SimTruthTracker",
        "--name",
        "py-cli",
        "--listen",
        endpoint(port),
        "--connect",
        endpoint(world_port),
        "--namespace",
        NS,
    )
    session = open_session(connect=[endpoint(port), endpoint(world_port)])
    try:
        client = TrackerClient(session, NS, "py-cli")
        client.wait_alive(30.0)
        info = client.info()
        assert (info.tracker, info.needs_instance_ids) == ("py-cli", True)
        wc.reset(m.SceneSpec(objects=[RED]), 0)
        frame = wc.frame(instance=True)
        red = wc.truth().object("red_block").instance_id
        ack = client.reinit([point_on(frame, red)], seq=frame.header.seq)
        assert (ack.tracker, ack.points, ack.frame_seq) == ("py-cli", 1, frame.header.seq), "read the world's frame"
        # The block moves and the arm with it: a later frame.
        wc.event(m.MoveObjects(moves=[m.ObjectMove(id="red_block", position_m=[0.52, 0.16])]))
        q = list(wc.state().q_rad)
        q[0] += 0.01
        wc.execute([m.ActionTarget(q_rad=q, gripper_width_m=0.08)])
        later = wc.frame(instance=True)
        assert later.header.seq != frame.header.seq
        reply = client.track(later, wc.state())
        assert (reply.tracker, reply.frame_seq, reply.reinitialised) == ("py-cli", later.header.seq, False)
        [p] = reply.points
        assert p.label == "object" and p.visible and on_instance(later, p.point) == red
        given = point_on(frame, red).point
        assert abs(p.point.x_px - given.x_px) + abs(p.point.y_px - given.y_px) > 2.0, "it followed the block"
        assert proc.stop() == 0, "a clean stop on SIGTERM"
        with pytest.raises(NotAliveError):
            client.wait_alive(0.5)
    finally:
        session.close()  # type: ignore[no-untyped-call]


def ground_when_served(client: GrounderClient, frame: m.Frame, prompts: list[GrounderPrompt]) -> GrounderReply:
    """The first reply once the grounder (which has no liveliness token) answers."""
    deadline = time.monotonic() + 30.0
    while True:
        try:
            return client.ground(frame.rgb, frame.header.intrinsics, prompts)
        except NoReplyError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def test_serve_grounder_answers_from_the_world(procs: Procs, world: Any) -> None:
    _, world_port, _, wc = world
    port = free_port()
    key = f"{NS}/grounder/py-cli/detect"
    proc = procs.python_peer(
        "serve-grounder",
        "serve-grounder",
        "peers.served:truth_grounder",
        "--key",
        key,
        "--listen",
        endpoint(port),
        "--connect",
        endpoint(world_port),
        "--namespace",
        NS,
    )
    session = open_session(connect=[endpoint(port)])
    try:
        wc.reset(m.SceneSpec(objects=[RED]), 0)
        frame = wc.frame(instance=True)
        truth = wc.truth().object("red_block")
        p = point_on(frame, truth.instance_id).point
        client = GrounderClient(session, key, timeout_s=5.0)
        reply = ground_when_served(client, frame, [GrounderPrompt(text="the red block", points=[[p.x_px, p.y_px, 1]])])
        [d] = reply.detections()
        assert d is not None and d.score == 1.0
        m_bc = frame.header.T_base_camera.matrix()
        c = m_bc[:3, :3] @ np.array(d.box_camera.center_m) + m_bc[:3, 3]
        assert c == pytest.approx(truth.box_base.center_m, abs=1e-9), "the block's true box, in camera coordinates"
        proc.popen.send_signal(signal.SIGINT)  # Ctrl-C
        assert proc.popen.wait(10) == 0, "a clean stop on SIGINT"
    finally:
        session.close()  # type: ignore[no-untyped-call]


def test_the_serve_commands_refuse_what_they_cannot_serve(capsys: pytest.CaptureFixture[str]) -> None:
    listen = ["--listen", "tcp/127.0.0.1:0", "--namespace", f"{NS}-refused"]
    assert main(["serve-skill", "no_colon", *listen]) == 1
    assert "expected MODULE:CLASS" in capsys.readouterr().err
    assert main(["serve-skill", "peers.served:Nope", *listen]) == 1
    assert "has no `Nope`" in capsys.readouterr().err
    assert main(["serve-skill", "peers.fake_robot:FakeRobot", *listen]) == 1
    assert "no run(goal, ctx) method" in capsys.readouterr().err
    assert main(["serve-skill", "peers.served:ScriptedSkill", "--name", "a/b", *listen]) == 1
    assert "not a skill name" in capsys.readouterr().err
    assert main(["serve-tracker", "peers.served:ScriptedSkill", "--name", "t", *listen]) == 1
    assert "neither info/reinit/track" in capsys.readouterr().err
    assert main(["serve-tracker", "peers.sim_tracker:SimTruthTracker", "--name", "a b", *listen]) == 1
    assert "not a tracker name" in capsys.readouterr().err
    assert main(["serve-grounder", "peers.served:ScriptedSkill", "--key", "a/b", *listen]) == 1
    assert "no ground(request) method" in capsys.readouterr().err
    assert main(["serve-grounder", "peers.served:truth_grounder", "--key", "a/*/b", *listen]) == 1
    assert "not a grounder key" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["serve-tracker", "peers.sim_tracker:SimTruthTracker", *listen])  # --name is required
    assert "--name" in capsys.readouterr().err


def test_serve_tracker_wraps_only_per_frame_trackers() -> None:
    session = open_session()
    try:
        env = PeerEnv(session=session, keys=KeySpace(NS))
        point = SimTruthTracker()
        wrapped = tracker_service(point, env, "py", camera="wrist")
        assert isinstance(wrapped, TrackerService) and wrapped.tracker is point
        assert wrapped.world is not None and (wrapped.world.camera, wrapped.world.keys.namespace) == ("wrist", NS)
        assert wrapped.info().tracker == "py"
        assert tracker_service(wrapped, env, "py") is wrapped, "a protocol tracker is served as it is"
        with pytest.raises(TypeError, match="neither"):
            tracker_service(object(), env, "py")
    finally:
        session.close()  # type: ignore[no-untyped-call]
