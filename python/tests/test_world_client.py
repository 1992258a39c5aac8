"""The Python WorldClient against the Rust world (`gam serve world` in its own process):
robot/info, a reset, frames with and without instance ids, a short chunk with the state
and frame it publishes, truth predicates, an event, sim/info, and bad input answered with
error replies naming the field while the world keeps serving."""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from gam_peer import messages as m
from gam_peer.errors import RemoteError
from gam_peer.session import open_session
from gam_peer.world import WorldClient

from conftest import Procs, endpoint

NS = "test/py-client"

SCENE = m.SceneSpec(
    objects=[
        m.ObjectSpec(id="red", kind="block", color_rgb=[220, 30, 40], size_m=[0.04, 0.04, 0.04], position_m=[0.5, 0.1]),
        m.ObjectSpec(
            id="bowl", kind="bowl", color_rgb=[40, 60, 220], size_m=[0.16, 0.16, 0.06], position_m=[0.45, -0.2]
        ),
    ]
)


@pytest.fixture(scope="module")
def world(module_procs: Procs) -> Iterator[WorldClient]:
    port = module_procs.serve_world(NS)
    session = open_session(connect=[endpoint(port)])
    try:
        client = WorldClient(session, NS)
        client.wait_alive(60.0)
        yield client
    finally:
        session.close()


def remote(fn, *args):  # type: ignore[no-untyped-def]
    with pytest.raises(RemoteError) as e:
        fn(*args)
    return e.value


def test_info_describes_the_embedded_panda(world: WorldClient) -> None:
    info = world.info()
    assert (info.v, info.robot, info.control_period_s) == (2, "panda", 0.1)
    assert info.serves == ["sim/reset", "sim/event", "sim/truth", "sim/info"] and info.simulated
    assert [j.name for j in info.joints] == [f"panda_joint{i}" for i in range(1, 8)]
    assert info.cameras[0].name == "front" and info.cameras[0].distortion == m.NoDistortion()
    assert info.urdf is not None and info.urdf.text is not None
    assert hashlib.sha256(info.urdf.text.encode()).hexdigest() == info.urdf.sha256
    assert world.sim_info().engine.startswith("gam-sim ")


def test_reset_frames_and_a_short_chunk(world: WorldClient) -> None:
    reply = world.reset(SCENE, seed=3)
    assert [o.id for o in reply.objects] == ["red", "bowl"]
    assert reply.state.seq == 0 and reply.state.stamp_s == 0.0 and reply.camera.name == "front"
    red = reply.objects[0]
    assert red.instance_id == 10 and not red.held and red.resting_on is None

    plain = world.frame()
    assert plain.instance is None
    assert plain.rgb.shape == (480, 640, 3) and plain.depth.shape == (480, 640) and plain.depth.dtype == np.float32
    again = world.frame()
    assert again.header.seq == plain.header.seq and np.array_equal(again.rgb, plain.rgb), (
        "nothing changed: the same frame"
    )
    ids = world.frame(instance=True)
    assert ids.instance is not None and ids.header.seq == plain.header.seq
    # The block's centre, projected with the frame's calibration, lands on its instance id.
    px = ids.camera().project(red.box_base.center_m)
    assert px is not None
    assert ids.instance[round(px.y_px), round(px.x_px)] == red.instance_id
    assert set(np.unique(ids.instance).tolist()) >= {1, 2, 10, 11}
    assert np.isfinite(ids.depth[round(px.y_px), round(px.x_px)])

    states: list[m.RobotState] = []
    frames: list[m.Frame] = []
    got = threading.Event()

    def on_frame(f: m.Frame) -> None:
        frames.append(f)
        got.set()

    subs = [world.subscribe_state(states.append), world.subscribe_frames(on_frame)]
    try:
        import time

        time.sleep(1.0)  # let the world see the subscribers (frames are put only while one matches)
        q = list(reply.state.q_rad)
        chunk = [m.ActionTarget(q_rad=q, gripper_width_m=0.08 - 0.01 * (i + 1)) for i in range(3)]
        done = world.execute(chunk)
        assert done.executed_steps == 3 and done.control_period_s == 0.1
        assert done.state.seq == 3 and abs(done.state.stamp_s - 0.3) < 1e-9
        assert abs(done.state.gripper_width_m - 0.05) < 1e-9
        assert got.wait(5.0), "no frame published after the chunk"
    finally:
        for s in subs:
            s.undeclare()
    assert [s.seq for s in states] == [3]
    assert frames[0].instance is None and frames[0].header.seq > plain.header.seq
    assert frames[0].header.stamp_s == done.state.stamp_s
    assert world.state() == done.state


def test_truth_and_events(world: WorldClient) -> None:
    world.reset(SCENE, seed=0)
    preds: list[m.Predicate] = [
        m.Near(object="red", position_m=[0.5, 0.1], tolerance_m=0.01),
        m.Held(object="red"),
        m.Inside(object="red", container="bowl"),
        m.Covered(block="red"),
    ]
    truth = world.truth(preds)
    assert truth.values == [True, False, False, False] and truth.held is None
    assert truth.object("red").pose.translation_m[:2] == pytest.approx([0.5, 0.1])
    moved = world.event(m.MoveObjects(moves=[m.ObjectMove(id="red", position_m=[0.4, 0.2])]))
    assert moved.objects[0].pose.translation_m[:2] == pytest.approx([0.4, 0.2])
    assert world.truth(preds[:1]).values == [False]
    e = remote(world.event, m.MoveObjects(moves=[m.ObjectMove(id="green", position_m=[0.4, 0.2])]))
    assert e.code == "unknown-object"


def test_bad_input_gets_error_replies_naming_the_field(world: WorldClient) -> None:
    world.reset(SCENE, seed=0)
    q = list(world.state().q_rad)
    out = list(q)
    out[3] = 0.2  # panda_joint4 lives in [-3.0718, -0.0698]
    e = remote(
        world.execute, [m.ActionTarget(q_rad=q, gripper_width_m=0.08), m.ActionTarget(q_rad=out, gripper_width_m=0.08)]
    )
    assert (e.code, e.field) == ("safety-rejected", "targets[1].q_rad[3]")
    assert "panda_joint4" in e.message and e.key == f"{NS}/robot/execute"
    assert world.state().seq == 0, "a refused chunk executes nothing"

    def raw(key: str, payload: object) -> RemoteError:
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        return remote(world.request, f"{NS}/{key}", data)

    e = raw("robot/execute", {"v": 3, "targets": []})
    assert (e.code, e.field) == ("unsupported-version", "v")
    e = raw("sim/truth", {"v": 7, "predicates": []})
    assert (e.code, e.field) == ("unsupported-version", "v")
    e = raw("robot/execute", {"v": 2, "targets": [{"q_rad": [None] + q[1:], "gripper_width_m": 0.08}]})
    assert (e.code, e.field) == ("bad-request", "targets[0].q_rad[0]")
    e = raw("robot/execute", {"v": 2, "targets": []})
    assert (e.code, e.field) == ("bad-request", "targets")
    e = raw("robot/execute", b'{"v": 2, "targets": [NaN]}')
    assert (e.code, e.field) == ("bad-request", None)
    e = remote(world.truth, [m.Held(object="nope")])
    assert (e.code, e.field) == ("unknown-object", "predicates[0].object")
    assert "red" in e.message, "the message lists the ids the scene has"
    bad_scene = m.SceneSpec(
        objects=[],
        camera=m.CameraModel(
            name="side",
            intrinsics=world.info().cameras[0].intrinsics,
            T_base_camera=world.info().cameras[0].T_base_camera,
        ),
    )
    e = remote(world.reset, bad_scene, 0)
    assert (e.code, e.field) == ("bad-request", "scene.camera.name")
    # The world keeps serving, with its scene unchanged.
    assert [o.id for o in world.truth().objects] == ["red", "bowl"]
