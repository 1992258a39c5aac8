"""The planner role across languages.

- `gam eval --planner zenoh=py` against a Python planner (tests/peers/truth_planner.py,
  served by `python -m gam_peer serve-planner` in its own process) with a Rust world and
  skill: the eval completes and each episode records the Python planner's answers.
- The Python PlannerClient against the Python planner (begin, select with a world frame
  and a context frame) and bad select requests answered with error replies naming the
  field; the same bad requests to a Rust `gam serve planner --planner oracle` name the
  same fields, and the Python client gets the Rust oracle's answer.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gam_peer import codec
from gam_peer import messages as m
from gam_peer.bus import query
from gam_peer.errors import RemoteError
from gam_peer.planner import PlannerClient
from gam_peer.session import open_session, wait_alive
from gam_peer.world import WorldClient

from conftest import SCENARIOS, Procs, endpoint, free_port, run_gam

NS = "test/py-planner"


def test_gam_eval_with_the_python_planner(procs: Procs, tmp_path: Path) -> None:
    world = procs.serve_world(NS)
    skill = procs.serve_skill(NS, [world], "--grounder", "sim-truth")
    pport = free_port()
    planner = procs.python_peer(
        "truth-planner",
        "serve-planner",
        "peers.truth_planner:TruthPlanner",
        "--name",
        "py",
        "--listen",
        endpoint(pport),
        "--connect",
        endpoint(world),
        "--namespace",
        NS,
    )
    session = open_session(connect=[endpoint(p) for p in (world, skill, pport)])
    try:
        for key in ("world", "skill/gam", "planner/py"):
            wait_alive(session, f"{NS}/alive/{key}", 60.0)
    finally:
        session.close()

    out_dir = tmp_path / "run"
    args = [
        "eval",
        str(SCENARIOS / "restore_layout.toml"),
        "--trials-id",
        "1",
        "--trials-ood",
        "1",
        "--planner",
        "zenoh=py?timeout_s=20",
        "--grounder",
        "sim-truth",
        "--external",
        "--namespace",
        NS,
        "--out",
        str(out_dir),
    ]
    for p in (world, skill, pport):
        args += ["--connect", endpoint(p)]
    out = run_gam(args, timeout_s=150)
    assert out.returncode == 0, out.stderr[-3000:]
    assert planner.running(), "the Python planner died"

    lines = [json.loads(line) for line in (out_dir / "episodes.jsonl").read_text().splitlines() if line.strip()]
    assert len(lines) == 2
    completed = 0
    for line in lines:
        assert line["planner"] == "zenoh=py"
        steps = line["steps"]
        assert [s["id"] for s in steps] == ["restore_red", "restore_blue"]
        completed += sum(1 for s in steps if s["completed"])
        record = json.loads((out_dir / line["record"] / "episode.json").read_text())
        answers = [e["entry"] for e in record["entries"] if e["entry"]["type"] == "planner_answer"]
        assert len(answers) >= 2, "a planner answer per step"
        episode = f"{line['task']}_{line['variant']}_{line['trial']:03d}"
        for a in answers:
            raw = a["answer"]["raw"]
            assert raw.startswith(f"truth-planner {episode} frame "), raw
            roles = {s["role"]: s for s in a["answer"]["selections"]}
            assert set(roles) == {"object", "destination"}
            assert not roles["object"]["none"] and len(roles["object"]["points"]) == 1
    assert completed == 4, f"the truth planner's points completed {completed} of 4 steps"


@pytest.fixture(scope="module")
def planners(module_procs: Procs):  # type: ignore[no-untyped-def]
    """A Rust world with a scene, the Python planner and the Rust oracle served over it,
    and a client session reaching all three."""
    ns = "test/py-planner-unit"
    world = module_procs.serve_world(ns)
    py = free_port()
    module_procs.python_peer(
        "truth-planner-unit",
        "serve-planner",
        "peers.truth_planner:TruthPlanner",
        "--name",
        "py",
        "--listen",
        endpoint(py),
        "--connect",
        endpoint(world),
        "--namespace",
        ns,
    )
    oracle = free_port()
    module_procs.gam(
        "oracle",
        "serve",
        "planner",
        "--planner",
        "oracle",
        "--listen",
        endpoint(oracle),
        "--connect",
        endpoint(world),
        "--namespace",
        ns,
    )
    session = open_session(connect=[endpoint(p) for p in (world, py, oracle)])
    try:
        for key in ("world", "planner/py", "planner/oracle"):
            wait_alive(session, f"{ns}/alive/{key}", 60.0)
        client = WorldClient(session, ns)
        scene = m.SceneSpec(
            objects=[
                m.ObjectSpec(
                    id="red_block",
                    kind="block",
                    color_rgb=[220, 30, 40],
                    size_m=[0.04, 0.04, 0.04],
                    position_m=[0.5, 0.1],
                )
            ]
        )
        client.reset(scene, 0)
        yield ns, session, client
    finally:
        session.close()


def select_request(world: WorldClient) -> m.SelectRequest:
    frame = world.frame(instance=True)
    return m.SelectRequest(
        step="red_block",
        instruction="pick up the red block",
        queries=[
            m.TargetQuery(role="object", text="the red block", form="object", referent="red_block", candidates=[])
        ],
        objects=[m.ObjectDescription(id="red_block", kind="block", color="red", size_m=[0.04, 0.04, 0.04])],
        frame=frame,
        context=[m.ContextFrame(label="start", stamp_s=0.0, frame=frame.without_instance())],
    )


def test_the_python_client_asks_the_python_and_the_rust_planner(planners) -> None:  # type: ignore[no-untyped-def]
    ns, session, world = planners
    py = PlannerClient(session, ns, "py", timeout_s=20)
    info = py.begin("restore_layout_id_007")
    assert (info.name, info.needs_instance_ids) == ("truth-planner", False)
    request = select_request(world)
    reply = py.select(request)
    assert reply.raw.startswith("truth-planner restore_layout_id_007 frame ")
    point = reply.selections[0].points[0]
    truth = world.truth().object("red_block")
    assert request.frame.instance is not None
    assert request.frame.instance[round(point.y_px), round(point.x_px)] == truth.instance_id

    oracle = PlannerClient(session, ns, "oracle", timeout_s=20)
    assert oracle.begin("restore_layout_id_007").needs_instance_ids is True
    answer = oracle.select(request)
    assert answer.selections[0].role == "object" and not answer.selections[0].none
    p = answer.selections[0].points[0]
    assert request.frame.instance[round(p.y_px), round(p.x_px)] == truth.instance_id


@pytest.mark.parametrize("name", ["py", "oracle"])
def test_bad_select_requests_get_error_replies_naming_the_field(planners, name: str) -> None:  # type: ignore[no-untyped-def]
    ns, session, world = planners
    key = f"{ns}/planner/{name}/select"
    request = select_request(world)

    def refused(payload: bytes, at: str = key) -> RemoteError:
        with pytest.raises(RemoteError) as e:
            query(session, at, payload, 10.0)
        return e.value

    header = request.header().to_json()
    no_rgb = [(n, a) for n, a in request.frame.blobs("frame") if n != "frame.rgb"]
    e = refused(codec.encode_bulk(header, no_rgb))
    assert (e.code, e.field) == ("bad-request", "blobs.frame.rgb")
    data = request.encode()
    e = refused(data[: len(data) - 100])
    assert (e.code, e.field) == ("bad-request", "blobs.context[0].depth")
    bad_form = json.loads(json.dumps(header))
    bad_form["queries"][0]["form"] = "sideways"
    e = refused(codec.encode_bulk(bad_form, request.frame.blobs("frame")))
    assert (e.code, e.field) == ("bad-request", "queries[0].form")
    e = refused(codec.encode_bulk({**header, "v": 9}, []))
    assert (e.code, e.field) == ("unsupported-version", "v")
    e = refused(b"not a frame")
    assert e.code == "bad-request"
    e = refused(codec.encode_json({"v": 2, "episode": 3}), f"{ns}/planner/{name}/begin")
    assert (e.code, e.field) == ("bad-request", "episode")
    # The planner keeps serving.
    assert PlannerClient(session, ns, name, timeout_s=20).select(request).selections[0].role == "object"


def test_a_request_on_another_key_under_the_prefix_is_a_bad_request(planners) -> None:  # type: ignore[no-untyped-def]
    ns, session, _ = planners
    with pytest.raises(RemoteError) as e:
        query(session, f"{ns}/planner/py/nope", b"{}", 10.0)
    assert e.value.code == "bad-request" and "nope" in e.value.message
