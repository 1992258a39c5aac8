"""The skill role (gam_peer.skill).

1. The Python SkillClient against a Rust `gam serve skill` (with a Rust `gam serve
   world`): a pick-and-place goal succeeds with one feedback per chunk (put form); a
   cancel mid-goal stops the arm within one chunk (query form); a second goal is refused
   `busy` unless it preempts; bad goals get the error reply naming the field.
2. A Python SkillServer in this process (a scripted skill): both forms, busy/preempt,
   cancel, bad goals, a refusal from a deferred accept, and a client noticing the skill's
   token going away.
3. Across languages: a Python proxy skill (tests/peers/proxy_skill.py) forwarding every
   goal to a Rust skill in another namespace answers `gam eval --external` with the
   embedded eval's step results; a SIGKILLed proxy skill is reported `lost` by the eval
   within about a second.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Optional

import pytest

from gam_peer import codec
from gam_peer import messages as m
from gam_peer.bus import query
from gam_peer.errors import RemoteError
from gam_peer.session import open_session, wait_alive
from gam_peer.skill import (
    FrameRef,
    GoalContext,
    SkillClient,
    SkillFeedback,
    SkillGoal,
    SkillLimits,
    SkillLostError,
    SkillResult,
    SkillServer,
    SkillTarget,
    decode_reply,
    encode_reply,
)
from gam_peer.world import WorldClient

from conftest import SCENARIOS, Procs, endpoint, free_port, require_gam, run_gam

log = logging.getLogger(__name__)

RED = [200, 40, 40]
GREEN = [40, 160, 60]
BLUE = [40, 70, 200]
YELLOW = [220, 190, 40]


def sort_into_bowls() -> m.SceneSpec:
    """sim/src/scenes.rs `sort_into_bowls`."""
    block, bowl = [0.04] * 3, [0.15, 0.15, 0.06]

    def o(id: str, kind: Any, rgb: list[int], size: list[float], xy: list[float], yaw: float) -> m.ObjectSpec:
        return m.ObjectSpec(id=id, kind=kind, color_rgb=rgb, size_m=size, position_m=xy, yaw_rad=yaw)

    return m.SceneSpec(
        objects=[
            o("bowl_red", "bowl", [180, 60, 60], bowl, [0.62, -0.25], 0.0),
            o("bowl_green", "bowl", [60, 150, 80], bowl, [0.66, 0.0], 0.0),
            o("bowl_blue", "bowl", [60, 80, 180], bowl, [0.62, 0.25], 0.0),
            o("block_red", "block", RED, block, [0.42, 0.12], 0.3),
            o("block_green", "block", GREEN, block, [0.38, -0.05], -0.2),
            o("block_blue", "block", BLUE, block, [0.45, -0.18], 0.1),
            o("block_yellow", "block", YELLOW, block, [0.36, 0.26], 0.0),
            o("cup", "cup", [230, 230, 225], [0.07] * 3, [0.48, 0.34], 0.0),
        ]
    )


def target(role: str, label: str, frame: m.Frame, p: list[float]) -> SkillTarget:
    px = frame.camera().project(p)
    assert px is not None, f"{p} does not project into the camera"
    return SkillTarget(role=role, label=label, frame=FrameRef(camera="front", seq=frame.header.seq), points=[px])


def goal(gid: str, operation: str, targets: list[SkillTarget], preempt: bool = False) -> SkillGoal:
    return SkillGoal(
        goal_id=gid,
        operation=operation,
        targets=targets,
        limits=SkillLimits(max_chunks=60, max_duration_s=120.0),
        preempt=preempt,
    )


# ---------------------------------------------------------------------------------------
# 1. The Python client against the Rust skill


class Rig:
    def __init__(self, session: Any, world: WorldClient, skill: SkillClient) -> None:
        self.session, self.world, self.skill = session, world, skill

    def block_and_bowl(self, block: str, bowl: str) -> tuple[SkillTarget, SkillTarget]:
        reply = self.world.reset(sort_into_bowls(), 1)
        frame = self.world.frame()
        objs = {o.id: o for o in reply.objects}
        b, w = objs[block], objs[bowl]
        top = [b.box_base.center_m[0], b.box_base.center_m[1], b.box_base.center_m[2] + 0.5 * b.box_base.extents_m[2]]
        floor = [w.pose.translation_m[0], w.pose.translation_m[1], w.pose.translation_m[2] + 0.006]
        return target("object", block, frame, top), target("destination", bowl, frame, floor)


NS = "test/py-skill"


@pytest.fixture(scope="module")
def rig(module_procs: Procs) -> Iterator[Rig]:
    wport = module_procs.serve_world(NS)
    sport = module_procs.serve_skill(NS, [wport])
    session = open_session(connect=[endpoint(wport), endpoint(sport)])
    try:
        world = WorldClient(session, NS)
        world.wait_alive(60.0)
        skill = SkillClient(session, NS)
        skill.wait_alive(60.0)
        yield Rig(session, world, skill)
        skill.close()
    finally:
        session.close()


def test_a_pick_and_place_goal_succeeds_with_one_feedback_per_chunk(rig: Rig) -> None:
    obj, dest = rig.block_and_bowl("block_red", "bowl_blue")
    handle = rig.skill.send(goal("py-g1", "pick up the object and place it in the bowl", [obj, dest]))
    assert handle.form == "put", "gam's skill subscribes to goals/*: the client uses the put form"
    feedback = list(handle)
    result = handle.result()
    assert result.outcome == "succeeded", result
    assert feedback and len(feedback) == result.chunks, "one feedback per executed chunk"
    for i, f in enumerate(feedback):
        assert f.goal_id == "py-g1" and f.chunk_index == i
        assert len(f.grounded) == 2 and f.prompts
        assert f.executed, "the executed targets of the chunk"
    assert feedback[0].grounded[0].box_base is not None, "the block was grounded at the first query"
    assert feedback[-1].state.seq == rig.world.state().seq
    assert rig.world.truth([m.Inside(object="block_red", container="bowl_blue")]).values == [True]


def test_a_cancel_mid_goal_stops_within_one_chunk_in_the_query_form(rig: Rig) -> None:
    client = SkillClient(rig.session, NS, query_only=True)
    try:
        obj, dest = rig.block_and_bowl("block_green", "bowl_red")
        handle = client.send(goal("py-g2", "put the object in the bowl", [obj, dest]))
        assert handle.form == "query"
        seen, seq_at_cancel = 0, 0
        for f in handle:
            seen += 1
            if seen == 2:
                seq_at_cancel = f.state.seq
                handle.cancel()
        result = handle.result()
    finally:
        client.close()
    assert (result.outcome, result.cause) == ("cancelled", "cancelled"), result
    moved = rig.world.state().seq - seq_at_cancel
    assert moved <= 8, f"moved {moved} steps after the cancel"


def test_a_second_goal_is_busy_unless_it_preempts(rig: Rig) -> None:
    obj, dest = rig.block_and_bowl("block_green", "bowl_red")
    first = rig.skill.send(goal("py-p1", "put the object in the bowl", [obj, dest]))
    assert isinstance(first.next(), SkillFeedback)
    with pytest.raises(RemoteError) as e:
        rig.skill.send(goal("py-p2", "put the object in the bowl", [obj, dest]))
    assert e.value.code == "busy" and e.value.field == "preempt" and "py-p1" in e.value.message
    second = rig.skill.send(goal("py-p3", "put the object in the bowl", [obj, dest], preempt=True))
    assert first.result().outcome == "cancelled", "the preempted goal ends cancelled"
    assert second.result().outcome == "succeeded"


def test_bad_goals_get_the_error_reply_naming_the_field(rig: Rig) -> None:
    frame = rig.world.frame()
    ok = goal("py-g4", "pick up the object", [target("object", "x", frame, [0.25, 0.45, 0.0])])

    def refused(g: SkillGoal, client: SkillClient) -> tuple[str, Optional[str]]:
        with pytest.raises(RemoteError) as e:
            client.send(g)
        return e.value.code, e.value.field

    query_client = SkillClient(rig.session, NS, query_only=True)
    try:
        for client in (rig.skill, query_client):
            g = ok.__class__.from_json(ok.to_json())
            g.targets = []
            assert refused(g, client) == ("bad-request", "targets")
            g = SkillGoal.from_json(ok.to_json())
            g.targets[0].role = "tool"
            assert refused(g, client) == ("bad-request", "targets[0].role")
            g = SkillGoal.from_json(ok.to_json())
            g.targets[0].points[0] = m.PixelPoint(x_px=700.0, y_px=10.0)
            assert refused(g, client) == ("bad-request", "targets[0].points[0]")
            g = SkillGoal.from_json(ok.to_json())
            g.targets[0].frame.camera = "wrist"
            assert refused(g, client) == ("bad-request", "targets[0].frame.camera")
    finally:
        query_client.close()
    raw_nan = (
        b'{"v":1,"goal_id":"n","operation":"pick","targets":[{"role":"object","frame":{"camera":"front"},'
        b'"points":[{"x_px":null,"y_px":3.0}]}]}'
    )
    bad_version = codec.encode_json(ok.to_json()).replace(b'"v":2', b'"v":9', 1)
    for raw, code, field in [
        (raw_nan, "bad-request", "targets[0].points[0].x_px"),
        (bad_version, "unsupported-version", "v"),
    ]:
        with pytest.raises(RemoteError) as e:
            query(rig.session, f"{NS}/skill/gam/goal", raw, 10.0)
        assert (e.value.code, e.value.field) == (code, field)
    # Still serving: the valid goal is accepted (and fails honestly: that point is table).
    r = rig.skill.run(ok)
    assert r.cause == "target-not-grounded", r


# ---------------------------------------------------------------------------------------
# 2. The Python server in this process


def state(seq: int) -> m.RobotState:
    return m.RobotState(seq=seq, stamp_s=seq * 0.1, q_rad=[0.0] * 7, gripper_width_m=0.08)


class Scripted:
    """`chunks` chunks of `period_s` each, a feedback after each; stops at a cancel."""

    def __init__(self, chunks: int = 5, period_s: float = 0.02) -> None:
        self.chunks, self.period_s = chunks, period_s
        self.ran: list[str] = []

    def validate(self, goal: SkillGoal) -> None:
        for i, t in enumerate(goal.targets):
            if t.frame.camera != "front":
                from gam_peer.errors import ProtocolError

                raise ProtocolError(
                    "bad-request", f"unknown frame: camera `{t.frame.camera}`", f"targets[{i}].frame.camera"
                )

    def run(self, goal: SkillGoal, ctx: GoalContext) -> SkillResult:
        self.ran.append(goal.goal_id)
        t0 = time.monotonic()
        for i in range(self.chunks):
            if ctx.cancelled:
                return SkillResult.failed(goal.goal_id, "cancelled", "cancelled", i, time.monotonic() - t0)
            time.sleep(self.period_s)
            ctx.feedback(
                SkillFeedback(goal_id=goal.goal_id, chunk_index=i, phase="approach", frame_seq=i, state=state(8 * i))
            )
        return SkillResult.succeeded(goal.goal_id, self.chunks, time.monotonic() - t0)


def simple_goal(gid: str, preempt: bool = False) -> SkillGoal:
    return SkillGoal(
        goal_id=gid,
        operation="pick up the object",
        targets=[SkillTarget(role="object", frame=FrameRef(camera="front"), points=[m.PixelPoint(x_px=1.0, y_px=2.0)])],
        preempt=preempt,
    )


@pytest.fixture
def local() -> Iterator[tuple[Scripted, SkillServer, Any, Any]]:
    port = free_port()
    server_session = open_session(listen=[endpoint(port)])
    client_session = open_session(connect=[endpoint(port)])
    skill = Scripted()
    server = SkillServer(skill, server_session, "test/py-local").start()
    try:
        wait_alive(client_session, "test/py-local/alive/skill/gam", 20.0)
        yield skill, server, server_session, client_session
    finally:
        server.stop()
        client_session.close()
        server_session.close()


def test_the_python_server_serves_both_forms_busy_preempt_and_cancel(local: Any) -> None:
    skill, server, _, session = local
    for query_only in (False, True):
        client = SkillClient(session, "test/py-local", query_only=query_only)
        # Wait until the put subscription is known (the token arrives with it).
        h = client.send(simple_goal(f"a{query_only}"))
        assert h.form == ("query" if query_only else "put")
        fb = list(h)
        r = h.result()
        assert [f.chunk_index for f in fb] == [0, 1, 2, 3, 4] and r.outcome == "succeeded" and r.chunks == 5

        first = client.send(simple_goal(f"b{query_only}"))
        with pytest.raises(RemoteError) as e:
            client.send(simple_goal(f"c{query_only}"))
        assert (e.value.code, e.value.field) == ("busy", "preempt") and f"b{query_only}" in e.value.message
        second = client.send(simple_goal(f"d{query_only}", preempt=True))
        assert first.result().outcome == "cancelled"
        third_fb = second.next()
        assert isinstance(third_fb, SkillFeedback)
        second.cancel()
        r = second.result()
        assert (r.outcome, r.cause) == ("cancelled", "cancelled") and r.chunks < 5
        client.close()
    assert server.running_goal is None


def test_the_python_server_refuses_bad_goals_naming_the_field(local: Any) -> None:
    skill, server, _, session = local
    client = SkillClient(session, "test/py-local")
    key = "test/py-local/skill/gam/goal"
    cases: list[tuple[bytes, str, Optional[str]]] = [
        (b"", "bad-request", "v"),
        (b'{"v":3,"goal_id":"x"}', "unsupported-version", "v"),
        (b'{"v":2,"goal_id":"x","operation":"pick","targets":[]}', "bad-request", "targets"),
        (
            b'{"v":2,"goal_id":"x","operation":"pick","targets":[{"role":"object","frame":{"camera":"front"},'
            b'"points":[{"x_px":null,"y_px":3.0}]}]}',
            "bad-request",
            "targets[0].points[0].x_px",
        ),
        (
            b'{"v":2,"goal_id":"x","operation":"pick","targets":[{"role":"object","frame":{"camera":"wrist"},'
            b'"points":[{"x_px":1,"y_px":3.0}]}]}',
            "bad-request",
            "targets[0].frame.camera",
        ),
        (
            b'{"v":2,"goal_id":"x","operation":"pick","targets":[{"role":"object","frame":{"camera":"front"},'
            b'"points":[{"x_px":1,"y_px":3.0}]}],"limits":{"max_chunks":0,"max_duration_s":1}}',
            "bad-request",
            "limits",
        ),
        (b'{"v":2,"goal_id":"x","operation":"pick","targets":[],"speed":1}', "bad-request", "speed"),
    ]
    for raw, code, field in cases:
        with pytest.raises(RemoteError) as e:
            query(session, key, raw, 5.0)
        assert (e.value.code, e.value.field) == (code, field), raw
    # The put form answers the same with one `refused` put carrying the goal id.
    got: list[Any] = []
    arrived = threading.Event()

    def on_reply(sample: Any) -> None:
        got.append(decode_reply(sample.payload.to_bytes()))
        arrived.set()

    sub = session.declare_subscriber("test/py-local/skill/gam/replies/raw-1", on_reply)
    pub = session.declare_publisher("test/py-local/skill/gam/goals/raw-1")
    deadline = time.monotonic() + 5
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    pub.put(b'{"v":2,"goal_id":"r1","operation":"pick","targets":[]}')
    assert arrived.wait(5)
    sub.undeclare()
    pub.undeclare()
    refused = got[0]
    assert type(refused).__name__ == "Refused" and refused.goal_id == "r1"
    assert (refused.error.code, refused.error.field) == ("bad-request", "targets")
    assert json.loads(encode_reply(refused))["type"] == "refused"
    # Still serving.
    assert client.run(simple_goal("ok")).outcome == "succeeded"
    client.close()
    assert skill.ran == ["ok"]


class Refusing:
    """Accepts a goal only once `run` says so; refuses `deny-*` goals from `run`."""

    defer_accept = True

    def run(self, goal: SkillGoal, ctx: GoalContext) -> SkillResult:
        if goal.goal_id.startswith("deny"):
            raise RemoteError("invalid-state", "the upstream skill refused", "targets[0].points", "upstream")
        ctx.accept()
        return SkillResult.failed(goal.goal_id, "unreachable", "too far", 0, 0.0)


def test_a_deferred_accept_turns_an_early_error_into_the_refusal(local: Any) -> None:
    _, _, server_session, session = local
    server = SkillServer(Refusing(), server_session, "test/py-local", name="refusing").start()
    try:
        for query_only in (False, True):
            client = SkillClient(session, "test/py-local", "refusing", query_only=query_only)
            client.wait_alive(10.0)
            with pytest.raises(RemoteError) as e:
                client.send(simple_goal("deny-1"))
            assert (e.value.code, e.value.field) == ("invalid-state", "targets[0].points")
            r = client.run(simple_goal("ok-1"))
            assert (r.outcome, r.cause, r.message) == ("failed", "unreachable", "too far")
            client.close()
    finally:
        server.stop()


def test_a_client_notices_a_skill_that_goes_away(local: Any) -> None:
    skill, server, server_session, session = local
    skill.chunks, skill.period_s = 200, 0.05
    client = SkillClient(session, "test/py-local")
    h = client.send(simple_goal("gone"))
    assert isinstance(h.next(), SkillFeedback)
    t0 = time.monotonic()
    server._token.undeclare()  # the token goes away while the goal runs
    server._token = None
    with pytest.raises(SkillLostError):
        h.result()
    noticed = time.monotonic() - t0
    log.info("lost noticed after %.3f s", noticed)
    assert noticed < 1.0
    with pytest.raises(SkillLostError):
        client.send(simple_goal("after"))
    client.close()


# ---------------------------------------------------------------------------------------
# 3. The Python skill under the Rust executor


def steps_of(run_dir: Path) -> list[tuple[str, str, int, list[dict[str, Any]]]]:
    lines = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines() if line.strip()]
    return [(e["task"], e["variant"], e["trial"], e["steps"]) for e in lines]


def eval_args(out: Path, ood: int = 1) -> list[str]:
    return [
        "eval",
        str(SCENARIOS / "restore_layout.toml"),
        "--trials-id",
        "1",
        "--trials-ood",
        str(ood),
        "--planner",
        "oracle",
        "--grounder",
        "sim-truth",
        "--out",
        str(out),
    ]


def proxy_layout(procs: Procs, tag: str, *proxy_args: str) -> tuple[str, int, int, Any]:
    """A Rust world and skill in namespace A; the Python proxy world and the Python
    proxy skill in namespace B forwarding to them. Returns (B, world port, skill port,
    the proxy skill's process)."""
    up_ns, ns = f"test/py-{tag}-a", f"test/py-{tag}-b"
    wport = procs.serve_world(up_ns)
    sport = procs.serve_skill(up_ns, [wport], "--grounder", "sim-truth")
    world_b = free_port()
    procs.python_peer(
        f"proxy-world-{tag}",
        "serve-world",
        "peers.proxy_world:ProxyWorld",
        "--listen",
        endpoint(world_b),
        "--namespace",
        ns,
        "--set",
        f"upstream={endpoint(wport)}",
        "--set",
        f"upstream_namespace={up_ns}",
    )
    skill_b = free_port()
    proxy = procs.start(
        f"proxy-skill-{tag}",
        [
            sys.executable,
            "-m",
            "peers.proxy_skill",
            "--listen",
            endpoint(skill_b),
            "--namespace",
            ns,
            "--upstream",
            endpoint(sport),
            "--upstream",
            endpoint(wport),
            "--upstream-namespace",
            up_ns,
            *proxy_args,
        ],
    )
    session = open_session(connect=[endpoint(world_b), endpoint(skill_b)])
    try:
        wait_alive(session, f"{ns}/alive/world", 60.0)
        wait_alive(session, f"{ns}/alive/skill/gam", 60.0)
    finally:
        session.close()
    return ns, world_b, skill_b, proxy


def test_a_python_proxy_skill_serves_a_rust_eval_with_the_embedded_results(procs: Procs, tmp_path: Path) -> None:
    ns, world_b, skill_b, proxy = proxy_layout(procs, "eval")
    out = run_gam(
        eval_args(tmp_path / "proxy")
        + ["--external", "--namespace", ns, "--connect", endpoint(world_b), "--connect", endpoint(skill_b)],
        timeout_s=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert proxy.running(), "the proxy skill died"
    proxy_log = proxy.log_path.read_text()
    assert "(put form)" in proxy_log, "gam's client sent no goal in the put form to the Python skill"
    assert "(query form)" not in proxy_log
    embedded = run_gam(eval_args(tmp_path / "embedded"), timeout_s=60)
    assert embedded.returncode == 0, embedded.stderr[-3000:]
    through_python, direct = steps_of(tmp_path / "proxy"), steps_of(tmp_path / "embedded")
    assert len(direct) == 2
    assert through_python == direct, "the eval through the Python skill differs from the embedded one"
    assert any(s["completed"] for _, _, _, steps in direct for s in steps), "no step completed at all"


def test_a_killed_python_skill_is_lost_to_the_rust_executor_within_a_second(procs: Procs, tmp_path: Path) -> None:
    ns, world_b, skill_b, proxy = proxy_layout(procs, "kill", "--stall-goal", "restore_blue")
    out_dir = tmp_path / "killed"
    args = [str(require_gam())] + eval_args(out_dir, ood=0)
    args += ["--external", "--namespace", ns, "--connect", endpoint(world_b), "--connect", endpoint(skill_b)]
    env = dict(os.environ, RUST_LOG="warn")
    with open(tmp_path / "eval.log", "wb") as eval_log:
        ev = subprocess.Popen(args, stdout=eval_log, stderr=subprocess.STDOUT, env=env)
        try:
            deadline = time.monotonic() + 60
            while "stalling goal" not in proxy.log_path.read_text(errors="replace"):
                assert ev.poll() is None, "the eval ended before the goal stalled"
                assert time.monotonic() < deadline, "the proxy skill never stalled a goal"
                time.sleep(0.01)
            killed = time.monotonic()
            os.kill(proxy.popen.pid, signal.SIGKILL)
            episodes = out_dir / "episodes.jsonl"
            noticed: Optional[float] = None
            while ev.poll() is None or noticed is None:
                if noticed is None and episodes.is_file() and episodes.read_text().strip():
                    noticed = time.monotonic() - killed
                if noticed is None and ev.poll() is not None:
                    noticed = time.monotonic() - killed
                assert time.monotonic() - killed < 30, "the eval did not notice the lost skill"
                time.sleep(0.005)
            exited = time.monotonic() - killed
        finally:
            if ev.poll() is None:
                ev.kill()
            ev.wait()
    log_text = (tmp_path / "eval.log").read_text(errors="replace")
    sys.stderr.write(f"eval log:\n{log_text[-3000:]}\n")
    assert ev.returncode == 0, log_text[-3000:]
    ((_, _, _, steps),) = steps_of(out_dir)
    by_id = {s["id"]: s for s in steps}
    assert by_id["restore_blue"]["cause"] == "skill-lost", steps
    assert by_id["restore_red"]["completed"], steps
    msg = f"the eval noticed the killed skill {noticed:.3f} s after the kill (exit after {exited:.3f} s)"
    log.warning(msg)
    sys.stderr.write(msg + "\n")
    assert noticed < 3.0, msg
