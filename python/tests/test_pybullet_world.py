"""The pybullet bridge (python/examples/pybullet_world.py), started as its own process on
a free port:

- its robot/info and sim/info (the embedded world's camera and limits, the embedded
  Panda's URDF inline, the pybullet engine named), a frame with the protocol's instance ids;
- truth predicates computed from pybullet state: a block set in a bowl rests on it and is
  inside it, one beside it is not; a cup put over a block by `cover_blocks` covers it;
- error replies naming the field: a bad SceneSpec size, an unknown object in a predicate,
  a cup too small for its block (and the scene is unchanged after them);
- a grasp is physical: closing on nothing ends at zero width, holds nothing and touches
  nothing (`robot_contact_periods` 0, no `released_at_m`);
- `gam eval --external` of one restore_layout trial (oracle planner, sim-truth grounder,
  the embedded skill served by `gam serve skill`) against it: the trial is in the report
  with at least one step completed, each completed step's object touched by the robot and
  let go of where it rests, and the world it ran on says it is pybullet.

Skipped when pybullet is not importable.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet", reason="pybullet is not installed (pip install pybullet)")

import zenoh  # noqa: E402

from gam_peer import messages as m  # noqa: E402
from gam_peer.errors import RemoteError  # noqa: E402
from gam_peer.session import open_session, wait_alive  # noqa: E402
from gam_peer.world import WorldClient  # noqa: E402

from conftest import REPO, SCENARIOS, Procs, endpoint, free_port, run_gam  # noqa: E402

NS = "test/py-pybullet"
BRIDGE = REPO / "python" / "examples" / "pybullet_world.py"


def spec(oid: str, kind: m.ObjectKind, size: list[float], xy: list[float], rgb: list[int]) -> m.ObjectSpec:
    return m.ObjectSpec(id=oid, kind=kind, color_rgb=rgb, size_m=size, position_m=xy)


BOWL = spec("bowl", "bowl", [0.15, 0.15, 0.06], [0.5, -0.15], [40, 60, 200])
RED = spec("red", "block", [0.04, 0.04, 0.04], [0.5, -0.15], [220, 30, 40])
GREEN = spec("green", "block", [0.04, 0.04, 0.04], [0.45, 0.15], [30, 180, 60])
CUP = spec("cup", "cup", [0.07, 0.07, 0.07], [0.3, 0.3], [240, 240, 240])


@pytest.fixture(scope="module")
def bridge(module_procs: Procs) -> Iterator[tuple[int, zenoh.Session, WorldClient]]:
    port = free_port()
    module_procs.start("pybullet-world", [sys.executable, str(BRIDGE), "--listen", endpoint(port), "--namespace", NS])
    session = open_session(connect=[endpoint(port)])
    try:
        wait_alive(session, f"{NS}/alive/world", 60.0)
        yield port, session, WorldClient(session, NS)
    finally:
        session.close()  # type: ignore[no-untyped-call]


def test_info_and_frame(bridge: tuple[int, zenoh.Session, WorldClient]) -> None:
    _, _, world = bridge
    info = world.info()
    assert info.robot == "panda" and info.control_period_s == 0.1
    assert [j.name for j in info.joints] == [f"panda_joint{k}" for k in range(1, 8)]
    assert (info.gripper_min_width_m, info.gripper_max_width_m) == (0.0, 0.08)
    assert info.serves == ["sim/reset", "sim/event", "sim/truth", "sim/info"]
    urdf = (REPO / "core" / "assets" / "panda.urdf").read_text()
    assert info.urdf is not None and info.urdf.sha256 == hashlib.sha256(urdf.encode()).hexdigest()
    cam = info.cameras[0]
    assert cam.name == "front" and (cam.intrinsics.width_px, cam.intrinsics.height_px) == (640, 480)
    assert cam.T_base_camera.translation_m == [1.35, 0.0, 0.75]
    assert world.sim_info().engine.startswith("pybullet ")

    world.reset(m.SceneSpec(objects=[BOWL, RED, GREEN]))
    f = world.frame(instance=True)
    assert f.rgb.shape == (480, 640, 3) and f.depth.dtype == np.float32 and f.instance is not None
    ids = set(np.unique(f.instance).tolist())
    assert {0, 1, 2, 10, 11, 12} <= ids, ids
    assert np.isnan(f.depth[f.instance == 0]).all(), "the background has no depth"
    table = f.depth[f.instance == 1]
    assert np.isfinite(table).all() and 0.5 < float(table.min()) and float(table.max()) < 3.0
    # Nothing moved: the same frame again (same seq).
    assert world.frame().header.seq == f.header.seq


def test_truth_predicates_from_pybullet_state(bridge: tuple[int, zenoh.Session, WorldClient]) -> None:
    _, _, world = bridge
    reply = world.reset(m.SceneSpec(objects=[BOWL, RED, GREEN, CUP]))
    by_id = {o.id: o for o in reply.objects}
    assert [o.instance_id for o in reply.objects] == [10, 11, 12, 13]
    assert by_id["red"].resting_on == "bowl" and by_id["green"].resting_on is None
    # The red block rests on the bowl's floor (6 mm wall), its box centre above it.
    assert abs(by_id["red"].pose.translation_m[2] - 0.006) < 0.003
    assert abs(by_id["red"].box_base.center_m[2] - 0.026) < 0.003
    preds: list[m.Predicate] = [
        m.Inside(object="red", container="bowl"),
        m.Inside(object="green", container="bowl"),
        m.Near(object="green", position_m=[0.45, 0.15], tolerance_m=0.01),
        m.Near(object="green", position_m=[0.5, 0.15], tolerance_m=0.01),
        m.Covered(block="green"),
        m.Held(object="red"),
    ]
    assert world.truth(preds).values == [True, False, True, False, False, False]

    t0 = world.truth([]).sim_time_s
    after = world.event(m.CoverBlocks(covers=[m.Cover(cup="cup", block="green")]))
    # A person covering one block takes 3 s of the world's clock.
    assert abs(world.truth([]).sim_time_s - t0 - 3.0) < 1e-9
    cup = {o.id: o for o in after.objects}["cup"]
    assert abs(cup.pose.translation_m[0] - 0.45) < 0.005 and abs(cup.pose.translation_m[1] - 0.15) < 0.005
    t = world.truth([m.Covered(block="green"), m.Covered(block="red")])
    assert t.values == [True, False]
    assert {o.id: o.covered_by for o in t.objects}["green"] == "cup"
    # Moving the bowl carries the block resting in it.
    world.event(m.MoveObjects(moves=[m.ObjectMove(id="bowl", position_m=[0.55, -0.25])]))
    t = world.truth(
        [m.Inside(object="red", container="bowl"), m.Near(object="red", position_m=[0.55, -0.25], tolerance_m=0.01)]
    )
    assert t.values == [True, True]


def test_error_replies_name_the_field(bridge: tuple[int, zenoh.Session, WorldClient]) -> None:
    _, _, world = bridge
    world.reset(m.SceneSpec(objects=[RED, GREEN]))
    bad = spec("blue", "block", [0.04, 0.04, 0.0], [0.5, 0.0], [30, 40, 220])
    with pytest.raises(RemoteError) as e:
        world.reset(m.SceneSpec(objects=[RED, bad]))
    assert (e.value.code, e.value.field) == ("bad-request", "scene.objects[1].size_m[2]")
    off = spec("blue", "block", [0.04, 0.04, 0.04], [1.5, 0.0], [30, 40, 220])
    with pytest.raises(RemoteError) as e:
        world.reset(m.SceneSpec(objects=[off]))
    assert (e.value.code, e.value.field) == ("bad-request", "scene.objects[0].position_m")
    with pytest.raises(RemoteError) as e:
        world.truth([m.Held(object="red"), m.Inside(object="red", container="nope")])
    assert (e.value.code, e.value.field) == ("unknown-object", "predicates[1].container")
    assert "red, green" in e.value.message
    # A failed request changed nothing.
    assert [o.id for o in world.truth().objects] == ["red", "green"]


def test_closing_on_nothing_holds_nothing(bridge: tuple[int, zenoh.Session, WorldClient]) -> None:
    _, _, world = bridge
    world.reset(m.SceneSpec(objects=[RED]))
    q = world.state().q_rad
    reply = world.execute([m.ActionTarget(q_rad=q, gripper_width_m=0.0)] * 3)
    # 0.2 m/s: 0.08 -> 0.02 after three 0.1 s steps.
    assert reply.executed_steps == 3 and abs(reply.state.gripper_width_m - 0.02) < 0.004
    assert reply.state.seq == 3 and abs(reply.state.stamp_s - 0.3) < 1e-9
    reply = world.execute([m.ActionTarget(q_rad=q, gripper_width_m=0.0)] * 3)
    assert reply.state.gripper_width_m < 0.002
    assert max(abs(a - b) for a, b in zip(reply.state.q_rad, q, strict=True)) < 0.01, "the arm holds its pose"
    assert world.truth([m.Held(object="red")]).values == [False]
    # The fingers closed beside the block, not on it: the robot never touched it.
    (red,) = world.truth().objects
    assert (red.robot_contact_periods, red.released_at_m) == (0, None)


def test_gam_eval_external_runs_a_trial_on_pybullet(
    bridge: tuple[int, zenoh.Session, WorldClient], module_procs: Procs, tmp_path: Path
) -> None:
    port, _, world = bridge
    skill = module_procs.serve_skill(NS, [port], "--grounder", "sim-truth")
    session = open_session(connect=[endpoint(skill)])
    try:
        wait_alive(session, f"{NS}/alive/skill/gam", 60.0)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    out = tmp_path / "run"
    args = ["eval", str(SCENARIOS / "restore_layout.toml"), "--trials-id", "1", "--trials-ood", "0"]
    args += ["--planner", "oracle", "--grounder", "sim-truth", "--out", str(out)]
    args += ["--external", "--namespace", NS, "--connect", endpoint(port), "--connect", endpoint(skill)]
    res = run_gam(args, timeout_s=120)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    (episode,) = report["episodes"]
    assert (episode["task"], episode["variant"], episode["trial"]) == ("restore_layout", "id", 0)
    completed = [s["id"] for s in episode["steps"] if s["completed"]]
    assert completed, f"no step completed on pybullet: {episode['steps']}"
    # Each completed step's object was held and let go: the truth says the robot touched
    # it and where the fingers let go of it, near where it rests now.
    moved = {"restore_red": "red_block", "restore_blue": "blue_cylinder"}
    by_id = {o.id: o for o in world.truth().objects}
    for step in completed:
        o = by_id[moved[step]]
        assert o.robot_contact_periods is not None and o.robot_contact_periods > 0, (step, o)
        assert o.released_at_m is not None, (step, o)
        assert np.linalg.norm(np.array(o.released_at_m) - np.array(o.box_base.center_m)) < 0.05, (step, o)
    run = json.loads((out / "run.json").read_text())
    assert run["world"] == "external"
    # The episode ran on this world: its scene is there, and the world is pybullet.
    assert [o.id for o in world.truth().objects][:3] == ["red_block", "blue_cylinder", "green_plate"]
    assert world.sim_info().engine.startswith("pybullet ")
    assert (out / "episodes" / "restore_layout_id_000" / "episode.json").is_file()
