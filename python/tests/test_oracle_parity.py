"""The Python oracle (tests/peers/oracle_planner.py, a re-implementation of gam's
`oracle` planner from planners/src/lib.rs) answers `gam eval --planner zenoh=py` as the
embedded `--planner oracle` does.

The four paper tasks (one ID and one OOD trial each) are evaluated twice with the
embedded world and skill and the sim-truth grounder: once with `--planner oracle`, once
with `--planner zenoh=py`, the Python oracle served as `py` in the eval's namespace in
its own process (the eval connects to it, and the planner reaches the embedded world's
`sim/truth` through that link). The reports' per-task results, each episode's steps
(id, completed, cause, attempts) and simulated time, and every planner answer (the
selected points per role, to 1e-6 px: the projected places differ from gam's in the
last bits) must be the same; only the fields that name the planner may differ.

The same for gam's `amnesic` planner and the Python oracle without memory
(`--set remembers=false`, served as `py-amnesic`): its wrong answers on the memory
tasks give failed and skipped steps, so the failure causes are compared too.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from gam_peer.session import open_session, wait_alive

from conftest import SCENARIOS, Procs, endpoint, free_port, run_gam

NS = "test/py-oracle-parity"
TASKS = ("sort_into_bowls", "restore_layout", "uncover_rgb", "clear_the_table")
#: Report fields that name what ran (the planner differs on purpose).
NAMING = ("planner",)


def eval_args(planner: str, namespace: str, out: Path) -> list[str]:
    return [
        "eval",
        *(str(SCENARIOS / f"{t}.toml") for t in TASKS),
        "--trials-id",
        "1",
        "--trials-ood",
        "1",
        "--planner",
        planner,
        "--grounder",
        "sim-truth",
        "--namespace",
        namespace,
        "--out",
        str(out),
    ]


def episodes(out: Path) -> dict[str, dict[str, Any]]:
    """The episode lines of a run, by record directory name."""
    lines = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines() if line.strip()]
    return {f"{e['task']}_{e['variant']}_{e['trial']:03d}": e for e in lines}


def steps(line: dict[str, Any]) -> list[dict[str, Any]]:
    return [{k: s.get(k) for k in ("id", "completed", "cause", "attempts")} for s in line["steps"]]


def answers(out: Path, line: dict[str, Any]) -> list[tuple[str, dict[str, tuple[bool, list[tuple[float, float]]]]]]:
    """The planner answers of an episode record: (step, {role: (none, points)})."""
    record = json.loads((out / line["record"] / "episode.json").read_text())
    found = []
    for e in record["entries"]:
        entry = e["entry"]
        if entry["type"] != "planner_answer":
            continue
        roles = {
            s["role"]: (s["none"], [(p["x_px"], p["y_px"]) for p in s["points"]]) for s in entry["answer"]["selections"]
        }
        found.append((entry["step"], roles))
    return found


def same_answers(a: list[Any], b: list[Any], tol_px: float = 1e-6) -> bool:
    if [(s, sorted(r)) for s, r in a] != [(s, sorted(r)) for s, r in b]:
        return False
    for (_, ra), (_, rb) in zip(a, b, strict=True):
        for role, (none_a, pts_a) in ra.items():
            none_b, pts_b = rb[role]
            if none_a != none_b or len(pts_a) != len(pts_b):
                return False
            if any(
                abs(xa - xb) > tol_px or abs(ya - yb) > tol_px for (xa, ya), (xb, yb) in zip(pts_a, pts_b, strict=True)
            ):
                return False
    return True


def without_naming(report: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in report.items() if k not in NAMING}


#: (gam's planner, the served Python planner's name, its `remembers` option).
PLANNERS = {"oracle": ("py", "true"), "amnesic": ("py-amnesic", "false")}


@pytest.fixture(scope="module")
def served(module_procs: Procs) -> dict[str, int]:
    """The Python oracle and amnesic planners, each in its own process on its own port."""
    ports = {}
    for rust_name, (name, remembers) in PLANNERS.items():
        port = free_port()
        module_procs.python_peer(
            f"{name}-planner",
            "serve-planner",
            "peers.oracle_planner:OraclePlanner",
            "--name",
            name,
            "--set",
            f"remembers={remembers}",
            "--listen",
            endpoint(port),
            "--namespace",
            NS,
        )
        ports[rust_name] = port
    session = open_session(connect=[endpoint(p) for p in ports.values()])
    try:
        for name, _ in PLANNERS.values():
            wait_alive(session, f"{NS}/alive/planner/{name}", 60.0)
    finally:
        session.close()
    return ports


@pytest.fixture(scope="module", params=sorted(PLANNERS))
def runs(
    request: pytest.FixtureRequest,
    served: dict[str, int],
    module_procs: Procs,
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[str, Path, Path]:
    """gam's planner and the run directories of it embedded and of its Python twin over
    zenoh."""
    rust_name: str = request.param
    name, _ = PLANNERS[rust_name]
    root = tmp_path_factory.mktemp(f"parity-{rust_name}")

    rust = root / rust_name
    out = run_gam(eval_args(rust_name, f"test/rust-{rust_name}-parity", rust), timeout_s=120)
    assert out.returncode == 0, out.stderr[-3000:]

    py = root / name
    out = run_gam(
        [*eval_args(f"zenoh={name}?timeout_s=20", NS, py), "--connect", endpoint(served[rust_name])],
        timeout_s=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    for p in module_procs.procs:
        assert p.running(), f"{p.name} died:\n{p.log_tail()}"
    return rust_name, rust, py


def test_the_python_oracle_runs_the_same_episodes(runs: tuple[str, Path, Path]) -> None:
    rust_name, rust, py = runs
    name, _ = PLANNERS[rust_name]
    la, lb = f"{rust_name:>10}", f"{'zenoh=' + name:>10}"
    a, b = episodes(rust), episodes(py)
    assert sorted(a) == sorted(b), f"episodes:\n{la} {sorted(a)}\n{lb} {sorted(b)}"
    assert {e["task"] for e in a.values()} == set(TASKS)
    for line in b.values():
        assert line["planner"].startswith(f"zenoh={name}"), line["planner"]
    diffs = []
    for ep in sorted(a):
        sa, sb = steps(a[ep]), steps(b[ep])
        if sa != sb:
            diffs.append(f"{ep} steps:\n{la} {sa}\n{lb} {sb}")
        if a[ep]["sim_time_s"] != b[ep]["sim_time_s"]:
            diffs.append(f"{ep} sim_time_s:\n{la} {a[ep]['sim_time_s']}\n{lb} {b[ep]['sim_time_s']}")
        aa, ab = answers(rust, a[ep]), answers(py, b[ep])
        if not aa or not same_answers(aa, ab):
            diffs.append(f"{ep} planner answers:\n{la} {aa}\n{lb} {ab}")
    assert not diffs, "\n".join(diffs)


def test_the_reports_per_task_results_are_the_same(runs: tuple[str, Path, Path]) -> None:
    rust_name, rust, py = runs
    name, _ = PLANNERS[rust_name]
    la, lb = f"{rust_name:>10}", f"{'zenoh=' + name:>10}"
    ra = json.loads((rust / "report.json").read_text())
    rb = json.loads((py / "report.json").read_text())
    assert ra["planner"] == rust_name and rb["planner"].startswith(f"zenoh={name}"), (ra["planner"], rb["planner"])
    ta = {t["task"]: t for t in ra["tasks"]}
    tb = {t["task"]: t for t in rb["tasks"]}
    assert sorted(ta) == sorted(tb) == sorted(TASKS)
    diffs = [
        f"{task}:\n{la} {json.dumps(ta[task], sort_keys=True)}\n{lb} {json.dumps(tb[task], sort_keys=True)}"
        for task in sorted(ta)
        if ta[task] != tb[task]
    ]
    assert not diffs, "\n".join(diffs)
    assert without_naming(ra) == without_naming(rb), (
        f"report.json outside `tasks`:\n{la} {without_naming(ra)}\n{lb} {without_naming(rb)}"
    )
