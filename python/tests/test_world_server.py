"""The Python WorldServer.

1. In this process, a robot-like world (tests/peers/fake_robot.py) and a Python client:
   robot/info lists no optional keys and they are not served; frames leave instance ids
   out unless asked; bad input is refused before the bridge sees it, naming the field;
   errors the bridge raises reach the client; state and frame are published after each
   chunk; concurrent requests run one at a time.
2. Across languages: a Python world that forwards every call to a Rust `gam serve world`
   in another namespace (tests/peers/proxy_world.py), with a Rust `gam serve skill`
   connected to it; `gam eval --external` of restore_layout through it gives the same
   step results as the same eval run on the embedded world. `gam-peer info` prints its
   robot/info.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from gam_peer import messages as m
from gam_peer.errors import NoReplyError, RemoteError
from gam_peer.session import open_session, wait_alive
from gam_peer.world import WorldClient

from conftest import Procs, endpoint, free_port, restore_layout_eval, run_gam
from peers.fake_robot import READY, FakeRobot


@pytest.fixture
def fake() -> Iterator[tuple[FakeRobot, WorldClient]]:
    port = free_port()
    server_session = open_session(listen=[endpoint(port)])
    client_session = open_session(connect=[endpoint(port)])
    robot = FakeRobot()
    robot.start(server_session, "test/py-fake")
    try:
        client = WorldClient(client_session, "test/py-fake", timeout_s=5.0)
        client.wait_alive(20.0)
        yield robot, client
    finally:
        robot.stop()
        client_session.close()
        server_session.close()


def remote(fn, *args):  # type: ignore[no-untyped-def]
    with pytest.raises(RemoteError) as e:
        fn(*args)
    return e.value


def test_a_robot_bridge_serves_the_robot_keys_only(fake: tuple[FakeRobot, WorldClient]) -> None:
    robot, world = fake
    info = world.info()
    assert info.serves == [] and info.simulated is False and info.robot == "fake"
    with pytest.raises(NoReplyError):
        world.request("test/py-fake/sim/truth", m.encode(m.TruthRequest()), timeout_s=0.5)
    f = world.frame(instance=True)
    assert f.instance is not None, "a world that has instance ids sends them when asked"
    assert world.frame().instance is None, "and only then"
    assert robot.calls == ["frame instance=True", "frame instance=False"]
    assert world.state().q_rad == READY


def test_bad_input_is_refused_before_the_bridge_sees_it(fake: tuple[FakeRobot, WorldClient]) -> None:
    robot, world = fake

    def raw(payload: object) -> RemoteError:
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        return remote(world.request, "test/py-fake/robot/execute", data)

    e = raw({"v": 3, "targets": []})
    assert (e.code, e.field) == ("unsupported-version", "v")
    e = raw({"v": 2, "targets": [{"q_rad": [None] + READY[1:], "gripper_width_m": 0.08}]})
    assert (e.code, e.field) == ("bad-request", "targets[0].q_rad[0]")
    e = raw({"v": 2, "targets": []})
    assert (e.code, e.field) == ("bad-request", "targets")
    e = raw(b"")
    assert (e.code, e.field) == ("bad-request", "v")
    e = raw(b"{nope")
    assert (e.code, e.field) == ("bad-request", None)
    out = list(READY)
    out[3] = 0.2
    e = remote(
        world.execute,
        [m.ActionTarget(q_rad=READY, gripper_width_m=0.08), m.ActionTarget(q_rad=out, gripper_width_m=0.08)],
    )
    assert (e.code, e.field) == ("safety-rejected", "targets[1].q_rad[3]") and "panda_joint4" in e.message
    fast = list(READY)
    fast[0] += 0.3  # 3 rad/s over 2.175
    e = remote(world.execute, [m.ActionTarget(q_rad=fast, gripper_width_m=0.08)])
    assert (e.code, e.field) == ("safety-rejected", "targets[0].q_rad[0]") and "rad/s" in e.message
    e = remote(world.execute, [m.ActionTarget(q_rad=READY, gripper_width_m=0.09)])
    assert (e.code, e.field) == ("safety-rejected", "targets[0].gripper_width_m")
    assert robot.seq == 0, "nothing reached the bridge"
    # The bridge's own refusal reaches the client with its code and field.
    e = remote(world.execute, [m.ActionTarget(q_rad=READY, gripper_width_m=0.05)])
    assert (e.code, e.field) == ("invalid-state", "targets")
    # At the velocity limit exactly, and the widest gripper: accepted; the world kept serving.
    edge = list(READY)
    edge[0] += 0.2175
    done = world.execute([m.ActionTarget(q_rad=edge, gripper_width_m=0.08)])
    assert done.executed_steps == 1 and done.state.seq == 1 and done.state.q_rad == edge


def test_state_and_frame_are_published_and_requests_run_one_at_a_time(fake: tuple[FakeRobot, WorldClient]) -> None:
    robot, world = fake
    states: list[m.RobotState] = []
    frames: list[m.Frame] = []
    subs = [world.subscribe_state(states.append), world.subscribe_frames(frames.append)]
    try:
        deadline = time.monotonic() + 10
        while not robot._gam_frame_pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.2)  # the state subscriber was declared with the frame one
        results: list[object] = []

        def run() -> None:
            try:
                results.append(world.execute([m.ActionTarget(q_rad=READY, gripper_width_m=0.08)] * 2))
            except Exception as e:  # reported below
                results.append(e)

        threads = [threading.Thread(target=run) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
        deadline = time.monotonic() + 5
        while (len(states) < 3 or len(frames) < 3) and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        for s in subs:
            s.undeclare()
    assert all(isinstance(r, m.ExecuteReply) for r in results), results
    assert sorted(r.state.seq for r in results) == [2, 4, 6]  # type: ignore[union-attr]
    assert robot.max_active == 1, "two executes ran at once"
    assert sorted(s.seq for s in states) == [2, 4, 6]
    assert len(frames) == 3 and all(f.instance is None for f in frames)


def steps_of(run_dir: Path) -> list[tuple[str, str, int, list[dict[str, object]]]]:
    lines = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines() if line.strip()]
    return [(e["task"], e["variant"], e["trial"], e["steps"]) for e in lines]


def eval_args(out: Path) -> list[str]:
    return restore_layout_eval(
        "--planner",
        "oracle",
        "--grounder",
        "sim-truth",
        "--out",
        str(out),
    )


def test_a_python_proxy_world_serves_a_rust_eval_with_the_embedded_results(procs: Procs, tmp_path: Path) -> None:
    upstream_ns, ns = "test/py-upstream", "test/py-proxy"
    upstream = procs.serve_world(upstream_ns)
    port = free_port()
    proxy = procs.python_peer(
        "proxy-world",
        "serve-world",
        "peers.proxy_world:ProxyWorld",
        "--listen",
        endpoint(port),
        "--namespace",
        ns,
        "--set",
        f"upstream={endpoint(upstream)}",
        "--set",
        f"upstream_namespace={upstream_ns}",
    )
    skill = procs.serve_skill(ns, [port], "--grounder", "sim-truth")
    session = open_session(connect=[endpoint(port), endpoint(skill)])
    try:
        wait_alive(session, f"{ns}/alive/world", 60.0)
        wait_alive(session, f"{ns}/alive/skill/gam", 60.0)
    finally:
        session.close()

    out = run_gam(
        eval_args(tmp_path / "proxy")
        + ["--external", "--namespace", ns, "--connect", endpoint(port), "--connect", endpoint(skill)],
        timeout_s=150,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert proxy.running(), "the proxy world died"
    # The eval's scenes reached the Rust world behind the proxy.
    session = open_session(connect=[endpoint(upstream)])
    try:
        ids = [o.id for o in WorldClient(session, upstream_ns).truth().objects]
    finally:
        session.close()
    assert ids[:3] == ["red_block", "blue_cylinder", "green_plate"], ids
    embedded = run_gam(eval_args(tmp_path / "embedded"), timeout_s=60)
    assert embedded.returncode == 0, embedded.stderr[-3000:]

    through_python = steps_of(tmp_path / "proxy")
    direct = steps_of(tmp_path / "embedded")
    assert len(direct) == 2
    assert through_python == direct, "the eval through the Python world differs from the embedded one"
    assert any(s["completed"] for _, _, _, steps in direct for s in steps), "no step completed at all"

    # `gam-peer info` against the Python world prints the upstream world's robot/info.
    import subprocess

    info = subprocess.run(
        [sys.executable, "-m", "gam_peer", "info", "--connect", endpoint(port), "--namespace", ns, "--brief"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert info.returncode == 0, info.stderr
    printed = json.loads(info.stdout)
    assert printed["robot"] == "panda" and printed["serves"] == ["sim/reset", "sim/event", "sim/truth", "sim/info"]
    assert printed["urdf"]["text"].endswith("characters>")
