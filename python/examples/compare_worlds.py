"""Runs gam's four paper tasks on the embedded world and on the pybullet bridge
(``pybullet_world.py``) with the same seeds and prints the step completion side by side.

    python python/examples/compare_worlds.py [--out runs/compare] [--trials-id 5] [--trials-ood 5]
        [--tasks restore_layout,uncover_rgb,sort_into_bowls,clear_the_table]
        [--configs oracle,vision] [--worlds embedded,pybullet] [--gam target/debug/gam]

Both worlds are served the same way, so that only the world differs: a world process
(``gam serve world``, or ``python pybullet_world.py``) and ``gam serve skill`` (the embedded
skill: expert head, ``segment`` tracker, the configuration's grounder) each on a free
loopback port, and ``gam eval --external`` connected to both. Configurations:

- ``oracle``: ``--planner oracle --grounder sim-truth``;
- ``vision``: ``--planner vision --grounder vision``.

Each (world, configuration, task, split) is one ``gam eval`` run (same ``--seed``, so the
same episode seeds on both worlds) into ``OUT/<world>-<config>/<task>-<split>/``; its
``report.json`` gives the steps completed and the failure causes, its wall time divided by
its episodes the wall time per episode (process start included, about 0.1 s). What
``sim/info`` says of each world is written to ``OUT/<world>-<config>/sim_info.json``; the
table goes to stdout and ``OUT/table.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from gam_peer.session import free_port, loopback

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
TASKS = ["restore_layout", "uncover_rgb", "sort_into_bowls", "clear_the_table"]
CONFIGS = {
    "oracle": ("oracle", "sim-truth"),
    "vision": ("vision", "vision"),
}


endpoint = loopback


@dataclass
class Served:
    """A world and a skill process on free ports, stopped by :meth:`stop`."""

    world: str
    grounder: str
    gam: Path
    log_dir: Path
    namespace: str
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    world_port: int = 0
    skill_port: int = 0

    def _start(self, name: str, args: list[str]) -> subprocess.Popen[bytes]:
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "warn")
        log = open(self.log_dir / f"{name}.log", "wb")
        p = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env)
        log.close()
        self.procs.append(p)
        return p

    def start(self) -> None:
        self.world_port = free_port()
        ns = ["--namespace", self.namespace]
        if self.world == "embedded":
            args = [str(self.gam), "serve", "world", "--listen", endpoint(self.world_port), *ns]
        else:
            args = [sys.executable, str(HERE / "pybullet_world.py"), "--listen", endpoint(self.world_port), *ns]
        self._start("world", args)
        self._wait_alive(f"{self.namespace}/alive/world", [self.world_port])
        self.skill_port = free_port()
        skill = [str(self.gam), "serve", "skill", "--listen", endpoint(self.skill_port), *ns]
        skill += ["--connect", endpoint(self.world_port), "--grounder", self.grounder]
        self._start("skill", skill)
        self._wait_alive(f"{self.namespace}/alive/skill/gam", [self.skill_port, self.world_port])

    def _wait_alive(self, token: str, ports: list[int]) -> None:
        from gam_peer.session import open_session, wait_alive

        session = open_session(connect=[endpoint(p) for p in ports])
        try:
            wait_alive(session, token, 90.0)
        finally:
            session.close()  # type: ignore[no-untyped-call]

    def sim_info(self) -> dict[str, Any]:
        from gam_peer.session import open_session
        from gam_peer.world import WorldClient

        session = open_session(connect=[endpoint(self.world_port)])
        try:
            info: dict[str, Any] = WorldClient(session, self.namespace).sim_info().to_json()
            return info
        finally:
            session.close()  # type: ignore[no-untyped-call]

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        self.procs.clear()


@dataclass
class Row:
    task: str
    split: str
    config: str
    world: str
    completed: int
    total: int
    causes: dict[str, int]
    episodes: int
    wall_s: float
    rc: int

    def causes_text(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in sorted(self.causes.items(), key=lambda kv: (-kv[1], kv[0]))) or "-"


def run_eval(
    served: Served, gam: Path, task: str, split: str, n: int, planner: str, grounder: str, out: Path, seed: int
) -> Row:
    scenario = REPO / "scenarios" / "tasks" / f"{task}.toml"
    args = [str(gam), "eval", str(scenario), "--trials-id", str(n if split == "id" else 0)]
    args += ["--trials-ood", str(n if split == "ood" else 0), "--planner", planner, "--grounder", grounder]
    args += ["--seed", str(seed), "--out", str(out), "--external", "--namespace", served.namespace]
    args += ["--connect", endpoint(served.world_port), "--connect", endpoint(served.skill_port)]
    env = dict(os.environ)
    env["RUST_LOG"] = "warn"
    t0 = time.monotonic()
    with open(out.parent / f"{task}-{split}.eval.log", "wb") as log:
        rc = subprocess.run(args, stdout=log, stderr=subprocess.STDOUT, env=env, check=False).returncode
    wall = time.monotonic() - t0
    completed = total = episodes = 0
    causes: dict[str, int] = {}
    report = out / "report.json"
    if report.is_file():
        rep = json.loads(report.read_text())
        for t in rep["tasks"]:
            block = t.get(split)
            if block:
                completed += int(block["steps_completed"])
                total += int(block["steps_total"])
            for k, v in (t.get("causes", {}).get(split) or {}).items():
                causes[k] = causes.get(k, 0) + int(v)
        episodes = sum(1 for e in rep["episodes"] if e["variant"] == split)
    return Row(task, split, "", served.world, completed, total, causes, episodes, wall, rc)


def table(rows: list[Row]) -> str:
    head = "| task | split | config | world | steps completed / total | failure causes (count) | wall s / episode |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in rows:
        rate = f"{r.completed}/{r.total}" + (f" ({100.0 * r.completed / r.total:.0f} %)" if r.total else "")
        per = f"{r.wall_s / r.episodes:.1f}" if r.episodes else "-"
        note = "" if r.rc == 0 else f" (gam eval exit {r.rc})"
        lines.append(f"| {r.task} | {r.split} | {r.config} | {r.world} | {rate}{note} | {r.causes_text()} | {per} |")
    return "\n".join(lines)


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=REPO / "runs" / "compare")
    p.add_argument("--trials-id", type=int, default=5)
    p.add_argument("--trials-ood", type=int, default=5)
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--configs", default=",".join(CONFIGS))
    p.add_argument("--worlds", default="embedded,pybullet")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gam", type=Path, default=Path(os.environ.get("GAM_BIN", str(REPO / "target" / "debug" / "gam"))))
    args = p.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t]
    configs = [c for c in args.configs.split(",") if c]
    worlds = [w for w in args.worlds.split(",") if w]
    for c in configs:
        if c not in CONFIGS:
            p.error(f"--configs: unknown configuration `{c}` (known: {', '.join(CONFIGS)})")
    for w in worlds:
        if w not in ("embedded", "pybullet"):
            p.error(f"--worlds: unknown world `{w}` (known: embedded, pybullet)")
    if not args.gam.is_file():
        p.error(f"--gam: {args.gam} is not a file (build it with `cargo build -p gam-cli --bin gam`)")
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[Row] = []
    engines: dict[str, str] = {}
    t_all = time.monotonic()
    for config in configs:
        planner, grounder = CONFIGS[config]
        for world in worlds:
            run_dir = args.out / f"{world}-{config}"
            run_dir.mkdir(parents=True, exist_ok=True)
            served = Served(world, grounder, args.gam, run_dir, f"compare/{world}-{config}-{os.getpid()}")
            try:
                served.start()
                info = served.sim_info()
                engines[world] = str(info.get("engine"))
                (run_dir / "sim_info.json").write_text(json.dumps(info, indent=2) + "\n")
                for task in tasks:
                    for split, n in (("id", args.trials_id), ("ood", args.trials_ood)):
                        if n <= 0:
                            continue
                        out = run_dir / f"{task}-{split}"
                        row = run_eval(served, args.gam, task, split, n, planner, grounder, out, args.seed)
                        row.config = config
                        rows.append(row)
                        print(
                            f"{world:9s} {config:6s} {task:16s} {split:3s} {row.completed}/{row.total} "
                            f"{row.causes_text()} ({row.wall_s:.1f} s)",
                            flush=True,
                        )
            finally:
                served.stop()
    rows.sort(key=lambda r: (tasks.index(r.task), r.split, configs.index(r.config), worlds.index(r.world)))
    text = table(rows)
    names = ", ".join(f"{w} = {engines.get(w, '?')}" for w in worlds)
    header = (
        f"Worlds: {names}; seed {args.seed}; "
        f"{args.trials_id} ID + {args.trials_ood} OOD trials per task; total {time.monotonic() - t_all:.0f} s"
    )
    (args.out / "table.md").write_text(header + "\n\n" + text + "\n")
    print()
    print(header)
    print()
    print(text)
    return 0 if all(r.rc == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
