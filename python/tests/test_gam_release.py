"""The adapters for the released GAM (gam_peer.gam_release), against the stand-in
``GAM`` package in tests/standin (upstream's module paths, class names, signatures and
return shapes; strict about its arguments; a scripted pick-and-place policy behind it).

1. The conventions (E, K, depth, state, actions), the trial format, the success
   criteria (uncover order, placed_near), the config's and upstream's returns read
   strictly, and the stand-in's strictness, without a world.
2. Upstream's evaluation loop (the stand-in ``python -m GAM.eval.run``) over
   ``GamWorldEnv`` and ``gam serve world``: a pick and place succeeds through the
   adapter's ``step``; an episode whose criterion the policy does not meet ends at the
   budget, failed; trials from ``gam scenario trials`` with events, a refused action, and
   a block uncovered out of the trial's order end episodes as gam's evaluator would.
3. ``RunnerSkill`` in this process: a goal succeeds, a cancel between chunks is
   honoured, an argument of the wrong dtype fails the goal loudly.
4. ``gam eval --external`` against ``gam serve world``, ``gam serve tracker`` and
   ``gam-peer serve-skill gam_peer.gam_release:RunnerSkill``: the goal's points reach
   the stand-in runner as clicks and the step is completed.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gam_peer import messages as m
from gam_peer.gam_release import (
    ActionMapper,
    EnvConfig,
    EpisodeCheck,
    GamWorldEnv,
    GripperWatch,
    RunnerSkill,
    UpstreamMismatchError,
    boxes_by_slot,
    extrinsics_matrix,
    gam_scenario_trials,
    intrinsics_matrix,
    n_slots,
    parse_trial,
    read_trials,
    upstream_depth,
    upstream_state,
)
from gam_peer.session import open_session, wait_alive
from gam_peer.skill import FrameRef, SkillClient, SkillFeedback, SkillGoal, SkillLimits, SkillServer, SkillTarget
from gam_peer.world import WorldClient

from conftest import TESTS, Procs, endpoint, free_port, require_gam, run_gam

STANDIN = TESTS / "standin"
OPERATION = "pick up the red block and place it in the red bowl"
RED = [200, 40, 40]


@pytest.fixture
def standin() -> Iterator[Path]:
    """The stand-in GAM importable in this process (and forgotten afterwards)."""
    sys.path.insert(0, str(STANDIN))
    try:
        yield STANDIN
    finally:
        sys.path.remove(str(STANDIN))
        for name in [n for n in sys.modules if n == "GAM" or n.startswith("GAM.")]:
            del sys.modules[name]


def scene() -> dict[str, Any]:
    def o(id: str, kind: str, rgb: list[int], size: list[float], xy: list[float], yaw: float = 0.0) -> dict[str, Any]:
        return {"id": id, "kind": kind, "color_rgb": rgb, "size_m": size, "position_m": xy, "yaw_rad": yaw}

    return {
        "objects": [
            o("red_bowl", "bowl", [180, 60, 60], [0.15, 0.15, 0.06], [0.60, -0.20]),
            o("green_bowl", "bowl", [60, 150, 80], [0.15, 0.15, 0.06], [0.62, 0.16]),
            o("red_block", "block", RED, [0.04, 0.04, 0.04], [0.44, 0.05], 0.3),
        ]
    }


def trial(index: int, container: str = "red_bowl") -> dict[str, Any]:
    """A trial in the form `gam scenario trials` prints (scenarios/src/lib.rs `Trial`)."""
    query = {"role": "object", "text": "the red block", "form": "object", "referent": "red_block", "candidates": []}
    dest = {"role": "destination", "text": "the red bowl", "form": "object", "referent": container, "candidates": []}
    return {
        "task": "sort_into_bowls",
        "variant": "id",
        "trial": index,
        "seed": 11 + index,
        "instruction": OPERATION,
        "scene": scene(),
        "objects": [],
        "events": [],
        "steps": [
            {
                "id": "red_block",
                "operation": OPERATION,
                "targets": [query, dest],
                "context": "none",
                "depends_on": [],
                "attempts": 1,
                "time_limit_s": 120.0,
                "on_failure": "continue",
                "repeat_max": None,
                "success": [{"type": "inside", "object": "red_block", "container": container}],
            }
        ],
        "uncover_order": [],
    }


def eval_cfg(exec_steps: int) -> dict[str, Any]:
    return {
        "eval": {"chunking": "replan", "replan": {"exec_steps": exec_steps, "seam_blend": True}, "gripper_dims": [7]},
        "perception": {"grounding": "text+track"},
        "data": {"slots": 2},
    }


def write_ckpt(path: Path, text_points: dict[str, list[float]]) -> Path:
    path.write_text(
        json.dumps(
            {
                "format": "gam-standin-scripted",
                "horizon": 16,
                "action_dim": 8,
                "state_dim": 8,
                "text_points": text_points,
            }
        )
    )
    return path


def targets_px(world: WorldClient) -> tuple[m.Frame, list[float], list[float]]:
    """The frame after a reset of scene(), and the pixels of the block's top and the red
    bowl's floor (from the truth, projected with the frame's calibration)."""
    world.reset(m.SceneSpec.from_json(scene()), 3)
    frame = world.frame()
    truth = world.truth()
    block, bowl = truth.object("red_block"), truth.object("red_bowl")
    top = [*block.box_base.center_m[:2], block.box_base.center_m[2] + 0.5 * block.box_base.extents_m[2]]
    floor = [bowl.pose.translation_m[0], bowl.pose.translation_m[1], 0.006]
    a, b = frame.camera().project(top), frame.camera().project(floor)
    assert a is not None and b is not None
    return frame, [a.x_px, a.y_px], [b.x_px, b.y_px]


def panda_info() -> m.RobotInfo:
    limits = [(-2.8973, 2.8973, 2.175), (-1.7628, 1.7628, 2.175), (-2.8973, 2.8973, 2.175), (-3.0718, -0.0698, 2.175)]
    limits += [(-2.8973, 2.8973, 2.61), (-0.0175, 3.7525, 2.61), (-2.8973, 2.8973, 2.61)]
    joints = [
        m.JointLimit(name=f"panda_joint{i + 1}", lower_rad=lo, upper_rad=hi, velocity_rad_s=v)
        for i, (lo, hi, v) in enumerate(limits)
    ]
    return m.RobotInfo(control_period_s=0.1, cameras=[], joints=joints, gripper_max_width_m=0.08, simulated=True)


# ---------------------------------------------------------------------------------------
# 1. Without a world


def test_the_conventions_match_the_protocol() -> None:
    # The embedded camera (PROTOCOL "Frame"): at (1.35, 0, 0.75) looking at (0.45, 0, 0).
    pose = m.Pose(translation_m=[1.35, 0.0, 0.75], rotation_wxyz=[-0.2999, 0.6403, 0.6403, -0.2999])
    intr = m.Intrinsics(fx_px=554.26, fy_px=554.26, cx_px=319.5, cy_px=239.5, width_px=640, height_px=480)
    E, K = extrinsics_matrix(pose), intrinsics_matrix(intr)
    assert E.dtype == np.float32 and E.shape == (3, 4) and K.dtype == np.float32 and K.shape == (3, 3)
    for p in ([0.45, 0.0, 0.0], [0.5, 0.2, 0.04], [0.3, -0.25, 0.1]):
        cam = E[:, :3].astype(float) @ p + E[:, 3]
        assert cam[2] > 0, "the table is in front of the camera (OpenCV z forward)"
        uv = (K.astype(float) @ cam)[:2] / cam[2]
        want = m.project(intr, pose, p)
        assert want is not None and np.allclose(uv, [want.x_px, want.y_px], atol=0.05), (uv, want)
    centre = K.astype(float) @ (E[:, :3].astype(float) @ [0.45, 0.0, 0.0] + E[:, 3])
    assert np.allclose(centre[:2] / centre[2], [319.5, 239.5], atol=1.0), "the look-at point is the image centre"
    up = E[:, :3].astype(float) @ [0.0, 0.0, 1.0]
    assert up[1] < -0.5, "base +z is up in the image (OpenCV y down)"

    depth = np.array([[np.nan, 0.5], [np.inf, -1.0]], dtype=np.float32)
    assert upstream_depth(depth).tolist() == [[0.0, 0.5], [0.0, 0.0]] and upstream_depth(depth).dtype == np.float32
    s = upstream_state(m.RobotState(seq=0, stamp_s=0.0, q_rad=[0.1] * 7, gripper_width_m=0.08))
    assert s.dtype == np.float32 and s.shape == (8,) and s[7] == 1.0, "open: each finger at 0.04 m"
    s = upstream_state(m.RobotState(seq=0, stamp_s=0.0, q_rad=[0.1] * 7, gripper_width_m=0.04))
    assert math.isclose(float(s[7]), 0.5)

    mapper = ActionMapper(panda_info())
    q0 = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
    t, clamped = mapper.target(np.array([*q0, 0.5]), q0)
    assert not clamped and t.q_rad == q0 and math.isclose(t.gripper_width_m, 0.04)
    assert mapper.target(np.array([*q0, 1.4]), q0)[0].gripper_width_m == 0.08
    assert mapper.target(np.array([*q0, -0.3]), q0)[0].gripper_width_m == 0.0
    fast = [q0[0] + 1.0, *q0[1:3], 0.5, *q0[4:]]
    t, clamped = mapper.target(np.array([*fast, 1.0]), q0)
    assert clamped and 0.2 < t.q_rad[0] - q0[0] < 0.2175, "a step within the velocity limit"
    assert t.q_rad[3] <= -0.0698, "inside the position limit"

    watch = GripperWatch(0.2, 0.1)
    assert watch.update(0.08, [0.0, 0.0, 0.0], 0.04) == "grasped", "stopped at 40 mm while commanded 0"
    assert watch.update(0.04, [0.0] * 3, 0.04) == "holding"
    assert watch.update(0.04, [0.08] * 3, 0.08) == "released"
    assert watch.update(0.08, [0.0] * 5, 0.0) == "closed_empty"
    assert watch.update(0.08, [0.0] * 2, 0.04) == "free", "still closing: nothing in the way yet"


def test_trials_are_read_strictly_naming_the_line_and_field(tmp_path: Path) -> None:
    good = trial(0)
    t = parse_trial(good)
    assert t.name == "sort_into_bowls_id_000" and t.steps[0].success[0].TAG == "inside"
    bad_pred = json.loads(json.dumps(good))
    bad_pred["steps"][0]["success"][0] = {"type": "inside", "object": "red_block", "contianer": "red_bowl"}
    bad_when = json.loads(json.dumps(good))
    bad_when["events"] = [{"when": {"before_step": "blue"}, "event": {"type": "move_objects", "moves": []}}]
    bad_scene = json.loads(json.dumps(good))
    bad_scene["scene"]["objects"][0]["colour"] = [1, 2, 3]
    path = tmp_path / "trials.jsonl"
    for obj, field in [
        (bad_pred, "`steps[0].success[0].contianer`"),
        (bad_when, "`events[0].when.before_step`"),
        (bad_scene, "`scene.objects[0].colour`"),
    ]:
        path.write_text(json.dumps(good) + "\n\n" + json.dumps(obj) + "\n")
        with pytest.raises(ValueError) as e:
            read_trials(path)
        assert f"{path}: line 3: {field}" in str(e.value), str(e.value)
    with pytest.raises(ValueError, match="gam_peer.stpe: unknown key"):
        EnvConfig.from_cfg({"gam_peer": {"trials_file": str(path), "stpe": "x"}})
    with pytest.raises(ValueError, match="task, seed choose what `gam scenario trials` prints"):
        EnvConfig.from_cfg({"gam_peer": {"trials_file": str(path), "task": "x", "seed": 1}})
    with pytest.raises(ValueError, match="gam_peer.trials_id: expected a non-negative integer"):
        EnvConfig.from_cfg({"gam_peer": {"trials_id": "2"}})


def test_success_criteria_configs_and_upstream_returns_are_read_strictly() -> None:
    # The uncover order: uncovering green before red is a wrong order for red's step.
    t = trial(0)
    t["uncover_order"] = ["red_block", "green_block"]
    t["steps"] = [
        {"id": f"uncover_{b}", "operation": f"uncover the {b}", "success": [{"type": "uncovered", "block": b}]}
        for b in ("red_block", "green_block")
    ]
    tr = parse_trial(t)
    check = EpisodeCheck(tr, tr.steps, [])
    assert [p.TAG for p in check.predicates] == ["covered"] * 4
    assert check.predicates[2] == m.Covered(block="red_block")
    assert check.achieved([True] * 4) == ["no", "no"]
    assert check.achieved([False, True, False, True]) == ["yes", "no"], "red first: in order"
    assert check.achieved([True, False, True, False]) == ["wrong-order", "yes"], "green first"
    with pytest.raises(ValueError, match="`values` has 3 entries for 4 predicates"):
        check.achieved([True] * 3)
    # placed_near: the object target's referent near the free spot, the step's tolerance.
    t = trial(0)
    spot = {"role": "destination", "text": "a free spot", "form": "free_spot", "candidates": []}
    step = t["steps"][0]
    step["targets"] = [step["targets"][0], {**spot, "position_m": [0.5, 0.1]}]
    step["success"] = [{"type": "placed_near", "tolerance_m": 0.02}]
    tr = parse_trial(t)
    check = EpisodeCheck(tr, tr.steps, [])
    assert check.predicates == [m.Near(object="red_block", position_m=[0.5, 0.1], tolerance_m=0.02)]
    step["targets"] = step["targets"][:1]
    tr = parse_trial(t)
    with pytest.raises(ValueError, match=r"step `red_block`: success\[0\]: placed_near needs"):
        EpisodeCheck(tr, tr.steps, [])
    # The gam_peer section's values.
    for sec, text in [
        ({"connect": {"a": 1}}, "gam_peer.connect: expected an endpoint"),
        ({"connect": []}, "gam_peer.connect: expected an endpoint"),
        ({"task": 3}, "gam_peer.task: expected a task name"),
        ({"max_steps": 0}, "gam_peer.max_steps: expected an integer >= 1"),
        ({"namespace": ""}, "gam_peer.namespace: expected a non-empty string"),
    ]:
        with pytest.raises(ValueError, match=text):
            EnvConfig.from_cfg({"gam_peer": {"task": "x", **sec}})
    # data.slots and the boxes GAMRunner.act returns.
    assert n_slots({}) == 2 and n_slots({"data": {"slots": ["pick", "place", "extra"]}}) == 3
    with pytest.raises(ValueError, match="`data.slots`: expected an int >= 1 or a non-empty list, got 'auto'"):
        n_slots({"data": {"slots": "auto"}})
    box = {"slot": 1, "p": [0.5, 0.0, 0.02], "extents": [0.04, 0.04, 0.04], "R": [1, 0, 0, 0, 1, 0, 0, 0, 1]}
    got = boxes_by_slot([box])
    assert list(got) == [1] and got[1].rotation_wxyz == [1.0, 0.0, 0.0, 0.0] and got[1].center_m == box["p"]
    for bad, text in [
        ({k: v for k, v in box.items() if k != "R"}, r"boxes\[0\]: no `R`"),
        ({**box, "slot": "1"}, r"boxes\[0\].slot: expected an int"),
        ({**box, "extents": [0.04, 0.04]}, r"boxes\[0\].extents: expected 3 finite numbers"),
        ({**box, "R": [2, 0, 0, 0, 1, 0, 0, 0, 1]}, r"boxes\[0\].R: not a rotation"),
    ]:
        with pytest.raises(UpstreamMismatchError, match=text):
            boxes_by_slot([bad])


def test_trials_come_from_gam_scenario_trials(tmp_path: Path) -> None:
    gam = str(require_gam())
    cfg = EnvConfig.from_cfg(
        {"gam_peer": {"task": "sort_into_bowls", "split": "ood", "trials_ood": 2, "seed": 5, "gam_bin": gam}}
    )
    trials = cfg.load_trials()
    assert [t.name for t in trials] == ["sort_into_bowls_ood_000", "sort_into_bowls_ood_001"]
    assert [s.id for s in trials[0].steps] == ["red_block", "green_block", "blue_block", "red_cylinder"]
    assert trials[0].steps[0].success[0] == m.Inside(object="red_block", container="red_bowl")
    again = gam_scenario_trials(gam, tasks=["sort_into_bowls"], split="ood", trials_ood=2, seed=5)
    assert [t.seed for t in again] == [t.seed for t in trials], "the same seed gives the same trials"
    # The JSONL file it writes reads the same.
    out = subprocess.run(
        [gam, "scenario", "trials", "--task", "uncover_rgb", "--split", "id", "--trials-id", "1"],
        capture_output=True,
        text=True,
        check=True,
    )
    (tmp_path / "t.jsonl").write_text(out.stdout)
    (t,) = read_trials(tmp_path / "t.jsonl")
    assert t.events[0].before_step() is None and t.steps[1].depends_on == ["uncover_red"]
    with pytest.raises(ValueError) as e:
        gam_scenario_trials(gam, tasks=["no_such_task"])
    assert f"`{gam} scenario trials --task no_such_task` failed (exit" in str(e.value), str(e.value)


def test_the_standin_refuses_wrong_arguments(standin: Path, tmp_path: Path) -> None:
    from GAM.eval.chunker import ActionChunker
    from GAM.eval.runner import GAMRunner

    runner = GAMRunner(eval_cfg(8), str(write_ckpt(tmp_path / "ckpt.json", {})))
    rgb = np.zeros((48, 64, 3), np.uint8)
    depth = np.ones((48, 64), np.float32)
    K = np.array([[50, 0, 32], [0, 50, 24], [0, 0, 1]], np.float32)
    E = np.hstack([np.eye(3), np.zeros((3, 1))]).astype(np.float32)
    state = np.zeros(8, np.float32)
    with pytest.raises(RuntimeError, match="reset"):
        runner.act(rgb, depth, K, E, state)
    with pytest.raises(TypeError, match="`seed` must be int"):
        runner.reset(OPERATION, "0")  # type: ignore[arg-type]
    runner.reset(OPERATION, 0)
    cases: list[tuple[dict[str, Any], type[Exception], str]] = [
        ({"depth": depth.astype(np.float64)}, TypeError, "`depth` must be float32, got float64"),
        ({"depth": np.full((48, 64), np.nan, np.float32)}, ValueError, "`depth` has non-finite values"),
        ({"rgb": rgb[..., ::-1].astype(np.float32)}, TypeError, "`rgb` must be uint8"),
        ({"E": np.eye(4, dtype=np.float32)}, ValueError, "`E` must have shape (3, 4)"),
        ({"K": K.astype(np.float64)}, TypeError, "`K` must be float32"),
        ({"state": state[:7]}, ValueError, "`state` must have shape (8,)"),
        ({"state": np.full(8, 2.0, np.float32)}, ValueError, "not a finger/0.04 opening"),
    ]
    for change, exc, text in cases:
        args = {"rgb": rgb, "depth": depth, "K": K, "E": E, "state": state, **change}
        with pytest.raises(exc) as e:
            runner.act(**args)
        assert text in str(e.value), (text, str(e.value))
    chunk, boxes = runner.act(rgb, depth, K, E, state)
    assert chunk.dtype == np.float32 and chunk.shape == (16, 8) and boxes == []
    chunker = ActionChunker.from_config(eval_cfg(8)["eval"])
    with pytest.raises(TypeError, match="`chunk` must be float32"):
        chunker.act(lambda prefix: chunk.astype(np.float64))
    with pytest.raises(TypeError):
        chunker.act(lambda: chunk)  # type: ignore[call-arg,arg-type,misc]
    with pytest.raises(ValueError, match="`eval.replan.exec_steps`"):
        ActionChunker.from_config({"replan": {"exec_steps": 0}})


# ---------------------------------------------------------------------------------------
# 2. Upstream's evaluation loop over GamWorldEnv


def test_upstreams_eval_loop_over_gam_world_env_completes_a_pick_and_place(procs: Procs, tmp_path: Path) -> None:
    ns = "test/gam-release-env"
    port = procs.serve_world(ns)
    session = open_session(connect=endpoint(port))
    try:
        world = WorldClient(session, ns)
        world.wait_alive(60.0)
        _, block_px, bowl_px = targets_px(world)
        ckpt = write_ckpt(tmp_path / "ckpt.json", {"red block": block_px, "red bowl": bowl_px})
        trials = tmp_path / "trials.jsonl"
        # Episode 1 is judged by another criterion (the green bowl) that the policy does
        # not meet: it must end at the budget, failed.
        trials.write_text(json.dumps(trial(0)) + "\n" + json.dumps(trial(1, "green_bowl")) + "\n")
        cfg = eval_cfg(8)
        cfg["gam_peer"] = {"connect": endpoint(port), "namespace": ns, "trials_file": str(trials), "max_steps": 110}
        (tmp_path / "cfg.json").write_text(json.dumps(cfg))
        log_path = tmp_path / "standin.jsonl"
        env = dict(os.environ, PYTHONPATH=str(STANDIN), GAM_STANDIN_LOG=str(log_path))
        args = [sys.executable, "-m", "GAM.eval.run", "--env", "gam_peer.gam_release:GamWorldEnv"]
        args += ["--ckpt", str(ckpt), "--config", str(tmp_path / "cfg.json"), "--episodes", "5"]
        args += ["--max-steps", "400", "--out", str(tmp_path / "out")]
        t0 = time.monotonic()
        out = subprocess.run(args, capture_output=True, text=True, timeout=120, env=env, check=False)
        sys.stderr.write(f"GAM.eval.run: {time.monotonic() - t0:.1f} s\n{out.stdout}\n{out.stderr[-3000:]}\n")
        assert out.returncode == 0, out.stderr[-3000:]
        results = [json.loads(line) for line in (tmp_path / "out" / "results.jsonl").read_text().splitlines()]
        assert [r["episode"] for r in results] == [0, 1], "min(--episodes, the env's n_episodes)"
        first, second = results
        assert first["instruction"] == OPERATION and first["success"] is True, first
        assert first["steps"] < 110
        assert second["success"] is False and second["steps"] == 110, "ended by gam_peer.max_steps, failed"
        # One action per step, all through GamWorldEnv.step: the world counted them.
        assert world.state().seq == second["steps"]
        truth = world.truth([m.Inside(object="red_block", container="red_bowl")])
        assert truth.values == [True], "the policy did place the block, in the bowl episode 1 did not ask for"
    finally:
        session.close()
    calls = [json.loads(line) for line in log_path.read_text().splitlines()]
    resets = [c for c in calls if c["call"] == "reset"]
    assert [(c["instruction"], c["seed"]) for c in resets] == [(OPERATION, 0), (OPERATION, 1)]
    acts = [c for c in calls if c["call"] == "act"]
    advances = [c for c in calls if c["call"] == "advance"]
    total = first["steps"] + second["steps"]
    assert len(acts) + len(advances) == total, "every step was an act or an advance (upstream's loop shape)"
    assert len(acts) == math.ceil(first["steps"] / 8) + math.ceil(second["steps"] / 8), "one query per 8 steps"
    assert acts[0]["clicks_px"] == [block_px, bowl_px] and acts[0]["planned"]


def test_gam_world_env_episodes_from_gam_trials_with_events_budget_and_refusals(procs: Procs) -> None:
    ns = "test/gam-release-env2"
    port = procs.serve_world(ns)
    gp = {"connect": endpoint(port), "namespace": ns, "task": "restore_layout", "split": "id", "trials_id": 1}
    gp.update({"gam_bin": str(require_gam()), "step": "restore_red", "max_steps": 3, "clamp": False})
    env = GamWorldEnv({"gam_peer": gp})
    try:
        assert env.n_episodes == 1
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(8))
        trial = env.trials[0]
        start = {o.id: o.position_m for o in trial.scene.objects}
        assert env.reset(0) == "put the red block back where it was", "the step's operation"
        truth = env.world.truth()
        moved = truth.object("red_block").pose.translation_m[:2]
        assert math.dist(moved, start["red_block"]) > 0.05, "the after_start event (move_away) was performed"
        obs = env.observe()
        frame = env.world.frame()
        assert obs["rgb"].dtype == np.uint8 and obs["rgb"].shape == (480, 640, 3)
        assert obs["depth"].dtype == np.float32 and np.all(np.isfinite(obs["depth"])) and obs["depth"].max() > 0.5
        assert np.allclose(obs["E"], extrinsics_matrix(frame.header.T_base_camera)) and obs["state"][7] == 1.0
        q = [float(x) for x in obs["state"][:7]]
        with pytest.raises(ValueError, match=r"shape \(8,\)"):
            env.step(np.zeros(7))
        assert env.step(np.array([*q, 1.0])) == (False, False)
        # Put the block back where it stood at the reset (before the event): achieved.
        env.world.event(m.MoveObjects(moves=[m.ObjectMove(id="red_block", position_m=start["red_block"])]))
        assert env.step(np.array([*q, 1.0])) == (True, True)
        with pytest.raises(RuntimeError, match="done"):
            env.step(np.array([*q, 1.0]))
        env.reset(0)
        assert [env.step(np.array([*q, 1.0])) for _ in range(3)] == [(False, False)] * 2 + [(True, False)]
        env.reset(0)
        jump = [q[0] + 1.0, *q[1:]]
        assert env.step(np.array([*jump, 1.0])) == (True, False), "the world refused it: the episode failed"
        assert "targets[0].q_rad[0]" in env.episode["error"] and env.world.state().seq == 0
    finally:
        env.close()


def test_a_before_step_event_comes_once_the_steps_before_it_are_achieved(procs: Procs, tmp_path: Path) -> None:
    ns = "test/gam-release-env3"
    port = procs.serve_world(ns)
    t = trial(0)
    near = {"type": "near_start", "object": "red_block", "tolerance_m": 0.03}
    t["steps"][0]["success"] = [near]  # holds at the start: the block has not moved
    t["steps"].append({"id": "put_back", "operation": "put it back", "success": [near]})
    away = {"type": "move_objects", "moves": [{"id": "red_block", "position_m": [0.40, -0.25], "yaw_rad": 0.0}]}
    t["events"] = [{"when": {"before_step": "put_back"}, "event": away}]
    (tmp_path / "t.jsonl").write_text(json.dumps(t) + "\n")
    env = GamWorldEnv(
        {"gam_peer": {"connect": endpoint(port), "namespace": ns, "trials_file": str(tmp_path / "t.jsonl")}}
    )
    try:
        assert env.reset(0) == OPERATION, "the trial's instruction"
        xy = env.world.truth().object("red_block").pose.translation_m[:2]
        assert math.dist(xy, [0.40, -0.25]) < 1e-6, "the first step held at the reset: the event came"
        assert env.episode["achieved"] == {"red_block": False, "put_back": False}
        q = [float(x) for x in env.observe()["state"][:7]]
        assert env.step(np.array([*q, 1.0])) == (False, False)
        assert env.episode["budget"] == 2 * 1200, "the steps' time limits / control period"
        env.world.event(m.MoveObjects(moves=[m.ObjectMove(id="red_block", position_m=[0.44, 0.05], yaw_rad=0.3)]))
        assert env.step(np.array([*q, 1.0])) == (True, True)
    finally:
        env.close()


def test_a_block_uncovered_out_of_the_trials_order_ends_the_episode_failed(procs: Procs) -> None:
    ns = "test/gam-release-env4"
    port = procs.serve_world(ns)
    gp = {"connect": endpoint(port), "namespace": ns, "task": "uncover_rgb", "split": "id", "trials_id": 1}
    env = GamWorldEnv({"gam_peer": {**gp, "gam_bin": str(require_gam()), "max_steps": 5}})
    try:
        assert env.trials[0].uncover_order == ["red_block", "green_block", "blue_block"]

        def lift_cup(cup: str) -> None:
            env.world.event(m.MoveObjects(moves=[m.ObjectMove(id=cup, position_m=[0.36, 0.32])]))

        env.reset(0)
        q = [float(x) for x in env.observe()["state"][:7]]
        assert env.world.truth([m.Covered(block="red_block")]).values == [True], "the after_start event covered it"
        lift_cup("cup_a")  # over the red block: the first in the order
        assert env.step(np.array([*q, 1.0])) == (False, False)
        assert env.episode["achieved"] == {"uncover_red": True, "uncover_green": False, "uncover_blue": False}
        env.reset(0)
        lift_cup("cup_b")  # over the green block, while the red one is still covered
        assert env.step(np.array([*q, 1.0])) == (True, False)
        assert env.episode["wrong_order"] == ["uncover_red"] and "wrong order" in env.episode["error"]
        assert env.episode["steps"] == 1
    finally:
        env.close()


# ---------------------------------------------------------------------------------------
# 3. RunnerSkill in this process


def goal_for(frame: m.Frame, block_px: list[float], bowl_px: list[float], gid: str) -> SkillGoal:
    ref = FrameRef(camera="front", seq=frame.header.seq)
    return SkillGoal(
        goal_id=gid,
        operation=OPERATION,
        targets=[
            SkillTarget(
                role="object",
                label="the red block",
                frame=ref,
                points=[m.PixelPoint(x_px=block_px[0], y_px=block_px[1])],
            ),
            SkillTarget(
                role="destination",
                label="the red bowl",
                frame=ref,
                points=[m.PixelPoint(x_px=bowl_px[0], y_px=bowl_px[1])],
            ),
        ],
        limits=SkillLimits(max_chunks=40, max_duration_s=60.0),
    )


class Float64Depth(RunnerSkill):
    """Gives the runner depth as float64: the stand-in must refuse it, and the goal fail."""

    def observation(self, frame: m.Frame, state: m.RobotState) -> dict[str, np.ndarray]:
        obs = super().observation(frame, state)
        obs["depth"] = obs["depth"].astype(np.float64)
        return obs


def test_runner_skill_runs_a_goal_honours_a_cancel_and_fails_loudly(
    procs: Procs, tmp_path: Path, standin: Path
) -> None:
    ns = "test/gam-release-skill"
    wport = procs.serve_world(ns)
    sport = free_port()
    server_session = open_session(listen=endpoint(sport), connect=endpoint(wport))
    client_session = open_session(connect=endpoint(sport))
    servers: list[SkillServer] = []
    try:
        world = WorldClient(server_session, ns)
        world.wait_alive(60.0)
        ckpt = str(write_ckpt(tmp_path / "ckpt.json", {}))
        skill = RunnerSkill(world=world, cfg=eval_cfg(15), ckpt=ckpt, tracker="none")
        servers.append(SkillServer(skill, server_session, ns).start())
        bad = Float64Depth(world=world, cfg=eval_cfg(15), ckpt=ckpt, tracker="none")
        servers.append(SkillServer(bad, server_session, ns, name="bad").start())
        wait_alive(client_session, f"{ns}/alive/skill/gam", 20.0)
        wait_alive(client_session, f"{ns}/alive/skill/bad", 20.0)
        client = SkillClient(client_session, ns)

        frame, block_px, bowl_px = targets_px(world)
        handle = client.send(goal_for(frame, block_px, bowl_px, "rs-1"))
        feedback = list(handle)
        result = handle.result()
        assert result.outcome == "succeeded", result
        assert len(feedback) == result.chunks and [f.phase for f in feedback][-1] == "retreat"
        assert all(len(f.executed) == 15 for f in feedback), "the chunker's exec_steps per chunk"
        assert feedback[0].grounded[0].box_base is not None and feedback[0].grounded[1].box_base is not None
        assert world.truth([m.Inside(object="red_block", container="red_bowl")]).values == [True]
        calls = skill.runner.calls
        assert calls[0] == {"call": "reset", "instruction": OPERATION, "seed": 0}
        assert calls[1]["clicks_px"] == [block_px, bowl_px], "the goal's points are the runner's clicks"

        frame, block_px, bowl_px = targets_px(world)
        handle = client.send(goal_for(frame, block_px, bowl_px, "rs-2"))
        first = handle.next()
        assert isinstance(first, SkillFeedback)
        seq_at_cancel = first.state.seq
        handle.cancel()
        result = handle.result()
        assert (result.outcome, result.cause) == ("cancelled", "cancelled"), result
        assert world.state().seq - seq_at_cancel <= 15, "at most the chunk in flight after the cancel"
        assert skill.runner.calls[-1]["call"] == "act" and skill.runner.calls[-1]["cursor"] < 40

        bad_client = SkillClient(client_session, ns, "bad")
        frame, block_px, bowl_px = targets_px(world)
        result = bad_client.run(goal_for(frame, block_px, bowl_px, "rs-3"))
        assert (result.outcome, result.cause) == ("failed", "internal"), result
        assert "`depth` must be float32, got float64" in result.message, result.message
        assert world.state().seq == 0, "nothing moved"
        bad_client.close()
        client.close()
    finally:
        for s in servers:
            s.stop()
        client_session.close()
        server_session.close()


# ---------------------------------------------------------------------------------------
# 4. gam eval --external with the Python RunnerSkill


SCENARIO = """
name = "gam_release_pick_place"
title = "One pick and place for the released GAM"
kind = "long-horizon"
instruction = "Put the red block in the red bowl."
trials = { id = 1, ood = 0 }
layout = { x_m = [0.34, 0.66], y_m = [-0.34, 0.34], spacing_m = 0.03 }

[[objects]]
id = "red_bowl"
kind = "bowl"
color = "red"
size_m = [0.15, 0.15, 0.06]
position_m = [0.60, -0.20]

[[objects]]
id = "red_block"
kind = "block"
color = "red"
size_m = [0.04, 0.04, 0.04]
position_m = [0.44, 0.05]

[[steps]]
id = "red_block"
operation = "pick up the red block and place it in the red bowl"
time_limit_s = 60.0
targets.object = { text = "the red block", form = "object", ref = "red_block" }
targets.destination = { text = "the red bowl", form = "object", ref = "red_bowl" }
success = [{ inside = { object = "red_block", container = "red_bowl" } }]
"""


def test_gam_eval_external_drives_the_runner_skill(procs: Procs, tmp_path: Path) -> None:
    ns = "test/gam-release-eval"
    wport = procs.serve_world(ns)
    tport = free_port()
    procs.gam(
        "tracker",
        "serve",
        "tracker",
        "--listen",
        endpoint(tport),
        "--connect",
        endpoint(wport),
        "--namespace",
        ns,
    )
    (tmp_path / "cfg.json").write_text(json.dumps(eval_cfg(15)))
    ckpt = write_ckpt(tmp_path / "ckpt.json", {})
    log_path = tmp_path / "standin.jsonl"
    sport = free_port()
    skill = procs.start(
        "runner-skill",
        [
            sys.executable,
            "-m",
            "gam_peer",
            "serve-skill",
            "gam_peer.gam_release:RunnerSkill",
            "--listen",
            endpoint(sport),
            "--connect",
            endpoint(wport),
            "--connect",
            endpoint(tport),
            "--namespace",
            ns,
            "--set",
            f"cfg={tmp_path / 'cfg.json'}",
            "--set",
            f"ckpt={ckpt}",
            "--set",
            "tracker=segment",
        ],
        env={"PYTHONPATH": os.pathsep.join([str(STANDIN), str(TESTS)]), "GAM_STANDIN_LOG": str(log_path)},
    )
    session = open_session(connect=[endpoint(sport), endpoint(tport)])
    try:
        wait_alive(session, f"{ns}/alive/skill/gam", 60.0)
        wait_alive(session, f"{ns}/alive/tracker/segment", 60.0)
    finally:
        session.close()
    (tmp_path / "scenario.toml").write_text(SCENARIO)
    out_dir = tmp_path / "run"
    out = run_gam(
        [
            "eval",
            str(tmp_path / "scenario.toml"),
            "--trials-id",
            "1",
            "--trials-ood",
            "0",
            "--planner",
            "oracle",
            "--external",
            "--namespace",
            ns,
            "--connect",
            endpoint(wport),
            "--connect",
            endpoint(sport),
            "--connect",
            endpoint(tport),
            "--out",
            str(out_dir),
        ],
        timeout_s=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert skill.running(), "the Python skill died"
    (episode,) = [json.loads(line) for line in (out_dir / "episodes.jsonl").read_text().splitlines() if line.strip()]
    (step,) = episode["steps"]
    assert (step["id"], step["completed"], step["cause"], step["attempts"]) == ("red_block", True, None, 1), step
    calls = [json.loads(line) for line in log_path.read_text().splitlines()]
    resets = [c for c in calls if c["call"] == "reset"]
    assert [c["instruction"] for c in resets] == ["pick up the red block and place it in the red bowl"]
    acts = [c for c in calls if c["call"] == "act"]
    assert acts and acts[0]["planned"], "the runner was driven, and planned from its first query"
    record = json.loads((out_dir / "episodes" / "gam_release_pick_place_id_000" / "episode.json").read_text())
    goal_points = goal_points_of(record)
    assert acts[0]["clicks_px"] == goal_points, "the goal's points are the runner's clicks (slot 0 pick, 1 place)"
    extracted = [c for c in calls if c["call"] == "PatchTokenExtractor"]
    assert len(extracted) == len(acts) and extracted[0]["clicks_px"] == goal_points, "and they reached the extractor"
    assert len(acts) <= 40, "at most the goal's max_chunks queries"


def goal_points_of(record: Any) -> list[list[float]]:
    """The planner's points of the episode's goal (its `planner_answer` entry): the
    object's, then the destination's."""
    (answer,) = [e["entry"]["answer"] for e in record["entries"] if e["entry"]["type"] == "planner_answer"]
    by_role = {sel["role"]: sel["points"][0] for sel in answer["selections"]}
    return [[by_role[r]["x_px"], by_role[r]["y_px"]] for r in ("object", "destination")]
