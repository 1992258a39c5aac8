"""The tracker role across languages.

- The Python TrackerClient against Rust `gam serve tracker --tracker segment` over a Rust
  `gam serve world` whose scene the Python WorldClient reset: a reinit with a point on the
  block, then frames while the arm moves and after the block is moved: the track stays on
  the block; a reinit naming a stale frame is refused (`invalid-state`, `frame.seq`).
- A Python tracker (tests/peers/sim_tracker.py, the `sim-truth` rules) served as `py`
  in this process answers `gam eval --tracker zenoh=py` (embedded world and skill): the
  same step results as `--tracker sim-truth`.
- Bad requests to the Python and the Rust tracker get error replies naming the same
  fields.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gam_peer import codec
from gam_peer import messages as m
from gam_peer.bus import query
from gam_peer.errors import RemoteError
from gam_peer.session import open_session, wait_alive
from gam_peer.tracker import (
    LabelledPoint,
    TrackerClient,
    TrackerServer,
    TrackerService,
    TrackReinit,
    TrackRequest,
)
from gam_peer.world import WorldClient

from conftest import Procs, endpoint, free_port, restore_layout_eval, run_gam
from peers.sim_tracker import SimTruthTracker

log = logging.getLogger(__name__)

NS = "test/py-tracker-unit"

RED = m.ObjectSpec(
    id="red_block", kind="block", color_rgb=[220, 30, 40], size_m=[0.04, 0.04, 0.04], position_m=[0.5, 0.1]
)
BLUE = m.ObjectSpec(
    id="blue_block", kind="block", color_rgb=[30, 60, 220], size_m=[0.04, 0.04, 0.04], position_m=[0.42, -0.12]
)


def point_on(frame: m.Frame, instance_id: int) -> LabelledPoint:
    """The instance pixel nearest its centroid."""
    assert frame.instance is not None
    rows, cols = np.nonzero(frame.instance == instance_id)
    assert rows.size > 0, f"instance {instance_id} is not in the frame"
    cy, cx = rows.mean(), cols.mean()
    k = int(np.argmin((rows - cy) ** 2 + (cols - cx) ** 2))
    return LabelledPoint.at("object", float(cols[k]), float(rows[k]))


def on_instance(frame: m.Frame, p: m.PixelPoint) -> int:
    assert frame.instance is not None
    return int(frame.instance[int(np.floor(p.y_px + 0.5)), int(np.floor(p.x_px + 0.5))])


def small_moves(world: WorldClient, n: int, dq: float) -> list[m.ActionTarget]:
    q = list(world.state().q_rad)
    out = []
    for k in range(1, n + 1):
        t = list(q)
        t[0] += dq * k
        out.append(m.ActionTarget(q_rad=t, gripper_width_m=0.08))
    return out


@pytest.fixture(scope="module")
def trackers(module_procs: Procs) -> Iterator[tuple[Any, WorldClient, TrackerServer]]:
    """A Rust world with two blocks, the Rust segment tracker over it, and the Python
    sim-truth tracker served as `py` on a session reaching both."""
    world_port = module_procs.serve_world(NS)
    rust = free_port()
    module_procs.gam(
        "segment-tracker",
        "serve",
        "tracker",
        "--tracker",
        "segment",
        "--listen",
        endpoint(rust),
        "--connect",
        endpoint(world_port),
        "--namespace",
        NS,
    )
    session = open_session(connect=[endpoint(world_port), endpoint(rust)])
    server = None
    try:
        wait_alive(session, f"{NS}/alive/world", 60.0)
        world = WorldClient(session, NS)
        world.reset(m.SceneSpec(objects=[RED, BLUE]), 0)
        server = TrackerServer(TrackerService(SimTruthTracker(), world, name="py"), session, NS).start()
        for name in ("segment", "py"):
            TrackerClient(session, NS, name).wait_alive(60.0)
        yield session, world, server
    finally:
        if server is not None:
            server.stop()
        session.close()


def test_the_python_client_follows_a_block_with_the_rust_segment_tracker(trackers) -> None:  # type: ignore[no-untyped-def]
    session, world, _ = trackers
    t0 = time.monotonic()
    world.reset(m.SceneSpec(objects=[RED, BLUE]), 0)
    client = TrackerClient(session, NS, "segment")
    info = client.info()
    assert (info.tracker, info.needs_instance_ids) == ("segment", False)
    frame = world.frame(instance=True)
    red = world.truth().object("red_block").instance_id
    p = point_on(frame, red)
    ack = client.reinit([p], seq=frame.header.seq)
    assert (ack.tracker, ack.points, ack.frame_seq) == ("segment", 1, frame.header.seq)
    # On the reinit's frame the tracks are the reinit's points.
    reply = client.track(frame, world.state())
    assert reply.frame_seq == frame.header.seq and not reply.reinitialised
    assert reply.points[0].visible and on_instance(frame, reply.points[0].point) == red
    # The arm moves: new frames; the track stays on the block.
    for _ in range(3):
        world.execute(small_moves(world, 4, 0.01))
        frame = world.frame(instance=True)
        reply = client.track(frame, world.state())
        assert reply.frame_seq == frame.header.seq
        (tp,) = reply.points
        assert tp.label == "object" and tp.visible, tp
        assert on_instance(frame, tp.point) == red, (tp, frame.header.seq)
    # A person moves the block by 3 cm: the track follows it.
    world.event(m.MoveObjects(moves=[m.ObjectMove(id="red_block", position_m=[0.5, 0.13])]))
    world.execute(small_moves(world, 1, 0.0))
    frame = world.frame(instance=True)
    (tp,) = client.track(frame, world.state()).points
    assert tp.visible and on_instance(frame, tp.point) == red, tp
    # A reinit that names a frame older than the latest is refused naming `frame.seq`,
    # and the tracks are kept.
    with pytest.raises(RemoteError) as e:
        client.reinit([point_on(frame, red)], seq=frame.header.seq - 1)
    assert (e.value.code, e.value.field) == ("invalid-state", "frame.seq")
    reply = client.track(frame)
    assert reply.points[0].visible and on_instance(frame, reply.points[0].point) == red
    log.info("segment tracker test: %.1f s", time.monotonic() - t0)


def test_the_python_sim_truth_tracker_serves_the_protocol(trackers) -> None:  # type: ignore[no-untyped-def]
    session, world, _ = trackers
    world.reset(m.SceneSpec(objects=[RED, BLUE]), 0)
    client = TrackerClient(session, NS, "py")
    info = client.info()
    assert (info.tracker, info.needs_instance_ids) == ("py", True)
    frame = world.frame(instance=True)
    red = world.truth().object("red_block").instance_id
    p = point_on(frame, red)
    table = LabelledPoint.at("destination", 40.0, 460.0)
    assert on_instance(frame, table.point) == 1, "the table at (40, 460)"
    ack = client.reinit([p, table], seq=frame.header.seq)
    assert (ack.tracker, ack.points, ack.frame_seq) == ("py", 2, frame.header.seq)
    world.event(m.MoveObjects(moves=[m.ObjectMove(id="red_block", position_m=[0.52, 0.16])]))
    world.execute(small_moves(world, 2, 0.01))
    frame = world.frame(instance=True)
    reply = client.track(frame, world.state())
    assert not reply.reinitialised and [q.label for q in reply.points] == ["object", "destination"]
    assert all(q.visible for q in reply.points)
    assert on_instance(frame, reply.points[0].point) == red
    # A reinit inside the track request, kept when keep_seq names the last reinit's frame
    # with the same roles, done otherwise.
    kept = client.track(frame, reinit=TrackReinit(points=[p, table], keep_seq=ack.frame_seq))
    assert not kept.reinitialised
    again = client.track(frame, reinit=TrackReinit(points=[point_on(frame, red)], keep_seq=ack.frame_seq))
    assert again.reinitialised and len(again.points) == 1


@pytest.mark.parametrize("name", ["py", "segment"])
def test_bad_tracker_requests_get_error_replies_naming_the_field(trackers, name: str) -> None:  # type: ignore[no-untyped-def]
    session, world, _ = trackers
    client = TrackerClient(session, NS, name)
    frame = world.frame(instance=True)
    p = point_on(frame, world.truth().object("red_block").instance_id)

    def refused(key: str, payload: bytes) -> RemoteError:
        with pytest.raises(RemoteError) as e:
            query(session, f"{NS}/tracker/{name}/{key}", payload, 10.0)
        return e.value

    reinit = {"v": 2, "frame": {"camera": "front", "seq": frame.header.seq}, "points": [p.to_json()]}
    e = refused("reinit", codec.encode_json({**reinit, "frame": {"camera": "back"}}))
    assert (e.code, e.field) == ("bad-request", "frame.camera")
    e = refused("reinit", codec.encode_json({**reinit, "frame": {"camera": "front", "seq": frame.header.seq + 5}}))
    assert (e.code, e.field) == ("invalid-state", "frame.seq")
    off = LabelledPoint.at("object", 700.0, 10.0).to_json()
    e = refused("reinit", codec.encode_json({**reinit, "points": [off]}))
    assert (e.code, e.field) == ("bad-request", "points")
    e = refused(
        "reinit", codec.encode_json({**reinit, "points": [{"label": "object", "point": {"x_px": "a", "y_px": 1}}]})
    )
    assert (e.code, e.field) == ("bad-request", "points[0].point.x_px")
    e = refused("reinit", codec.encode_json({**reinit, "v": 9}))
    assert (e.code, e.field) == ("unsupported-version", "v")
    e = refused("reinit", b"")
    # PROTOCOL.md "Errors": an empty payload is `bad-request` with field `v`; gam's
    # tracker service names no field (its JSON parser fails first).
    assert e.code == "bad-request" and e.field == ("v" if name == "py" else e.field)

    client.reinit([p], seq=frame.header.seq)
    request = TrackRequest(frame=frame)
    data = request.encode()
    e = refused("track", data[: len(data) - 100])
    assert (e.code, e.field) == ("bad-request", "blobs.frame.instance")
    header = request.header().to_json()
    no_depth = [(n, a) for n, a in frame.blobs("frame") if n != "frame.depth"]
    e = refused("track", codec.encode_bulk(header, no_depth))
    assert (e.code, e.field) == ("bad-request", "blobs.frame.depth")
    bad_point = {**header, "reinit": {"points": [off]}}
    e = refused("track", codec.encode_bulk(bad_point, frame.blobs("frame")))
    assert (e.code, e.field) == ("bad-request", "reinit.points")
    bad_seq = json.loads(json.dumps(header))
    bad_seq["frame"]["seq"] = -1
    e = refused("track", codec.encode_bulk(bad_seq, frame.blobs("frame")))
    assert (e.code, e.field) == ("bad-request", "frame.seq")
    small = json.loads(json.dumps(header))
    small["frame"]["intrinsics"].update(width_px=4, height_px=2)
    small["frame"]["seq"] = frame.header.seq + 1000
    tiny = [
        ("frame.rgb", np.zeros((2, 4, 3), np.uint8)),
        ("frame.depth", np.ones((2, 4), np.float32)),
        ("frame.instance", np.ones((2, 4), np.uint16)),
    ]
    e = refused("track", codec.encode_bulk(small, tiny))
    assert (e.code, e.field) == ("bad-request", "frame")
    e = refused("track", b"not a frame")
    assert e.code == "bad-request"
    if name == "py":
        # The sim-truth rules need instance ids in every frame.
        moved = dict(header)
        moved["frame"] = {**header["frame"], "seq": frame.header.seq + 1}
        e = refused("track", codec.encode_bulk(moved, frame.blobs("frame", instance=False)))
        assert (e.code, e.field) == ("bad-request", "frame")
    # The tracker keeps serving, with the tracks it had.
    reply = client.track(frame)
    assert reply.points[0].visible


def test_a_track_before_any_reinit_is_invalid_state(trackers) -> None:  # type: ignore[no-untyped-def]
    session, world, _ = trackers
    with TrackerServer(TrackerService(SimTruthTracker(), world, name="py-fresh"), session, NS):
        client = TrackerClient(session, NS, "py-fresh")
        client.wait_alive(10.0)
        with pytest.raises(RemoteError) as e:
            client.track(world.frame(instance=True))
        assert e.value.code == "invalid-state"


def steps(out_dir: Path) -> list[list[tuple[str, bool, Any, int]]]:
    lines = [json.loads(x) for x in (out_dir / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return [[(s["id"], s["completed"], s["cause"], s["attempts"]) for s in line["steps"]] for line in lines]


class Counting(TrackerService):
    """A TrackerService that counts what it was asked."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.asked = {"reinit": 0, "track": 0}

    def reinit(self, request):  # type: ignore[no-untyped-def]
        self.asked["reinit"] += 1
        return super().reinit(request)

    def track(self, request):  # type: ignore[no-untyped-def]
        self.asked["track"] += 1
        return super().track(request)


def test_gam_eval_with_the_python_tracker(tmp_path: Path) -> None:
    ns = "test/py-tracker-eval"
    common = restore_layout_eval(
        "--planner",
        "oracle",
        "--grounder",
        "sim-truth",
        "--namespace",
        ns,
    )
    base = run_gam([*common, "--tracker", "sim-truth", "--out", str(tmp_path / "base")])
    assert base.returncode == 0, base.stderr[-3000:]

    port = free_port()
    session = open_session(listen=endpoint(port))
    service = Counting(SimTruthTracker(), WorldClient(session, ns), name="py")
    try:
        with TrackerServer(service, session, ns):
            out = run_gam(
                [*common, "--tracker", "zenoh=py", "--connect", endpoint(port), "--out", str(tmp_path / "py")],
                timeout_s=120,
            )
    finally:
        session.close()
    assert out.returncode == 0, out.stderr[-3000:]
    expected = steps(tmp_path / "base")
    got = steps(tmp_path / "py")
    assert got == expected, f"python tracker {got} vs sim-truth {expected}"
    assert all(s[1] for ep in got for s in ep), got
    assert service.asked["reinit"] >= 4 and service.asked["track"] >= 4, service.asked
    lines = [json.loads(x) for x in (tmp_path / "py" / "episodes.jsonl").read_text().splitlines() if x.strip()]
    assert {line["tracker"] for line in lines} == {"py"}  # the service name
    record = json.loads((tmp_path / "py" / lines[0]["record"] / "episode.json").read_text())
    reinits = [e["entry"] for e in record["entries"] if e["entry"]["type"] == "tracker_reinit"]
    assert reinits and all(r["tracker"] == "py" for r in reinits)
