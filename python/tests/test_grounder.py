"""The remote grounder role across languages.

- A Python grounder answering from `sim/truth` (tests/peers/truth_grounder.py), served
  in this process on a key, answers `gam eval --grounder remote=<key>` (embedded world and
  skill): the same step results as `--grounder sim-truth`.
- The Python GrounderClient against that grounder over a Rust `gam serve world`: a point
  prompt on a block gets the block's true box in camera coordinates and its instance's 2D
  box, a box prompt the same block, a prompt on the bare table a flat place, a prompt on
  nothing a score of 0; bad requests get error replies naming the field.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gam_peer import codec
from gam_peer import messages as m
from gam_peer.bus import query
from gam_peer.errors import ProtocolError, RemoteError
from gam_peer.grounder import GrounderClient, GrounderPrompt, GrounderReply, GrounderServer
from gam_peer.session import open_session, wait_alive
from gam_peer.world import WorldClient

from conftest import Procs, endpoint, free_port, restore_layout_eval, run_gam
from peers.truth_grounder import TruthGrounder

NS = "test/py-grounder-unit"

RED = m.ObjectSpec(
    id="red_block", kind="block", color_rgb=[220, 30, 40], size_m=[0.04, 0.04, 0.04], position_m=[0.5, 0.1], yaw_rad=0.4
)


def steps(out_dir: Path) -> list[list[tuple[str, bool, Any, int]]]:
    lines = [json.loads(x) for x in (out_dir / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return [[(s["id"], s["completed"], s["cause"], s["attempts"]) for s in line["steps"]] for line in lines]


def test_gam_eval_with_the_python_grounder(tmp_path: Path) -> None:
    ns = "test/py-grounder-eval"
    key = f"{ns}/grounder/py/detect"
    common = restore_layout_eval(
        "--planner",
        "oracle",
        "--tracker",
        "sim-truth",
        "--namespace",
        ns,
    )
    base = run_gam([*common, "--grounder", "sim-truth", "--out", str(tmp_path / "base")])
    assert base.returncode == 0, base.stderr[-3000:]

    port = free_port()
    session = open_session(listen=endpoint(port))
    grounder = TruthGrounder(WorldClient(session, ns))
    try:
        with GrounderServer(grounder, session, key):
            out = run_gam(
                [*common, "--grounder", f"remote={key}", "--connect", endpoint(port), "--out", str(tmp_path / "py")],
                timeout_s=120,
            )
    finally:
        session.close()
    assert out.returncode == 0, out.stderr[-3000:]
    expected = steps(tmp_path / "base")
    got = steps(tmp_path / "py")
    assert got == expected, f"python grounder {got} vs sim-truth {expected}"
    assert all(s[1] for ep in got for s in ep), got
    assert grounder.requests >= 4, grounder.requests
    lines = [json.loads(x) for x in (tmp_path / "py" / "episodes.jsonl").read_text().splitlines() if x.strip()]
    assert {line["grounder"] for line in lines} == {f"remote={key}"}


@pytest.fixture(scope="module")
def grounder(module_procs: Procs) -> Iterator[tuple[Any, WorldClient, GrounderClient]]:
    """A Rust world with a block, the Python grounder over it, and its client."""
    world_port = module_procs.serve_world(NS)
    session = open_session(connect=endpoint(world_port))
    key = f"{NS}/grounder/py/detect"
    try:
        wait_alive(session, f"{NS}/alive/world", 60.0)
        world = WorldClient(session, NS)
        world.reset(m.SceneSpec(objects=[RED]), 0)
        with GrounderServer(TruthGrounder(world), session, key):
            yield session, world, GrounderClient(session, key)
    finally:
        session.close()


def test_the_python_client_asks_the_python_grounder(grounder) -> None:  # type: ignore[no-untyped-def]
    _, world, client = grounder
    frame = world.frame(instance=True)
    truth = world.truth().object("red_block")
    assert frame.instance is not None
    rows, cols = np.nonzero(frame.instance == truth.instance_id)
    x, y = float(np.median(cols)), float(np.median(rows))
    box = [float(cols.min()) - 0.5, float(rows.min()) - 0.5, float(cols.max()) + 0.5, float(rows.max()) + 0.5]
    # A pixel of nothing or of the robot: no object, no table.
    nr, nc = np.nonzero((frame.instance == 0) | (frame.instance == 2))
    nothing = [float(nc[0]), float(nr[0]), 1.0]
    prompts = [
        GrounderPrompt(text="the red block", points=[[x, y, 1.0], [5.0, 5.0, 0.0]]),
        GrounderPrompt(box=box),
        GrounderPrompt(text="a free spot", points=[[40.0, 460.0, 1.0]]),
        GrounderPrompt(text="nothing", points=[nothing]),
    ]
    assert int(frame.instance[460, 40]) == 1
    reply = client.ground(frame.rgb, frame.header.intrinsics, prompts)
    assert len(reply) == 4
    found = reply.detections()
    assert found[3] is None and reply.scores[3] <= 0
    m_bc = frame.header.T_base_camera.matrix()
    for d in found[:2]:
        assert d is not None and d.score == 1.0
        assert d.box_2d == pytest.approx(box)
        # Camera coordinates back to base: the true box.
        c = m_bc[:3, :3] @ np.array(d.box_camera.center_m) + m_bc[:3, 3]
        assert c == pytest.approx(truth.box_base.center_m, abs=1e-9)
        assert d.box_camera.extents_m == pytest.approx(truth.box_base.extents_m)
        assert d.box_camera.center_m[2] > 0, "in front of the camera (OpenCV z forward)"
    spot = found[2]
    assert spot is not None and spot.box_camera.extents_m == pytest.approx([0.05, 0.05, 0.001])
    at = m_bc[:3, :3] @ np.array(spot.box_camera.center_m) + m_bc[:3, 3]
    assert abs(at[2]) < 0.01, f"the place is on the table (z = 0): {at}"


def test_bad_grounder_requests_get_error_replies_naming_the_field(grounder) -> None:  # type: ignore[no-untyped-def]
    session, world, client = grounder
    frame = world.frame()
    header = {
        "v": 2,
        "intrinsics": frame.header.intrinsics.to_json(),
        "prompts": [{"text": "the red block", "points": [[320.0, 240.0, 1.0]]}],
    }

    def refused(payload: bytes) -> RemoteError:
        with pytest.raises(RemoteError) as e:
            query(session, client.key, payload, 10.0)
        return e.value

    e = refused(codec.encode_bulk(header, []))
    assert (e.code, e.field) == ("bad-request", "blobs.rgb")
    e = refused(codec.encode_bulk(header, [("rgb", frame.rgb[:10])]))
    assert (e.code, e.field) == ("bad-request", "blobs.rgb")
    e = refused(codec.encode_bulk({**header, "prompts": [{"points": [[1.0, 2.0]]}]}, [("rgb", frame.rgb)]))
    assert (e.code, e.field) == ("bad-request", "prompts[0].points[0]")
    e = refused(codec.encode_bulk({**header, "prompts": [{"box": [1.0, 2.0, 3.0]}]}, [("rgb", frame.rgb)]))
    assert (e.code, e.field) == ("bad-request", "prompts[0].box")
    e = refused(codec.encode_bulk({**header, "prompts": [{}, {"text": 3}]}, [("rgb", frame.rgb)]))
    assert (e.code, e.field) == ("bad-request", "prompts[1].text")
    e = refused(codec.encode_bulk({**header, "prompts": [{"points": [[1.0, 2.0, 0.5]]}]}, [("rgb", frame.rgb)]))
    assert (e.code, e.field) == ("bad-request", "prompts[0].points[0][2]")
    no_w = json.loads(json.dumps(header))
    del no_w["intrinsics"]["width_px"]
    e = refused(codec.encode_bulk(no_w, [("rgb", frame.rgb)]))
    assert (e.code, e.field) == ("bad-request", "intrinsics.width_px")
    e = refused(codec.encode_bulk({**header, "v": 9}, [("rgb", frame.rgb)]))
    assert (e.code, e.field) == ("unsupported-version", "v")
    e = refused(b"")
    assert (e.code, e.field) == ("bad-request", "v")
    # It keeps serving; no prompt, no row.
    assert len(client.ground(frame.rgb, frame.header.intrinsics, [])) == 0
    assert client.ground(frame.rgb, frame.header.intrinsics, [GrounderPrompt(points=[[320.0, 240.0, 1.0]])])


def test_a_reply_round_trips_with_its_depth() -> None:
    depth = np.full((2, 3), 1.5, np.float32)
    reply = GrounderReply(
        boxes=[[0.0, 1.0, 2.0, 3.0]],
        boxes3d=[[0.1, 0.2, 0.9, 0.04, 0.04, 0.04, 1, 0, 0, 0]],
        scores=[0.93],
        depth=depth,
    )
    back = GrounderReply.decode(reply.encode())
    assert (back.boxes, back.boxes3d, back.scores) == (reply.boxes, reply.boxes3d, reply.scores)
    assert back.depth is not None and np.array_equal(back.depth, depth)
    with pytest.raises(ProtocolError):
        GrounderReply(boxes=[[0.0] * 4], boxes3d=[], scores=[1.0]).encode()
