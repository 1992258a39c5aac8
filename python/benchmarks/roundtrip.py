"""Time per call over loopback TCP: a planner ``select`` and a world ``execute``, from a
Python client (gam_peer) and from gam's Rust client (``gam bench peer-rtt``), against a
Python peer and against a Rust peer.

    /tmp/gam-peer-venv/bin/python python/benchmarks/roundtrip.py [--n 200] [--json OUT]

Every server runs in its own process on a free loopback port (the Rust in-process rows
excepted: ``gam bench peer-rtt`` without ``--connect`` serves its Rust peer in its own
process, on its own session):

- planner ``select`` of a 640x480 frame (rgb + depth) with one context frame and two
  queries (object, destination), as ``gam bench peer-rtt --role planner`` sends (there
  the first step of a restore_layout trial; here a frame of ``gam serve world`` after a
  reset, the same frame as the context frame);

  - Python client (:class:`gam_peer.PlannerClient`) and Rust client -> a Python planner
    served by ``gam-peer serve-planner`` that answers the image centre at once
    (:class:`CentrePlanner`, as the Rust benchmark's in-process planner does);
  - Rust client -> the Rust planner server with that centre planner, in-process;
  - Python client -> ``gam serve planner --planner vision`` (no built-in planner of
    ``gam serve planner`` answers without work and without sim truth: the vision planner
    segments every frame, so this row includes its segmentation);

- world ``execute`` of a chunk of 8 targets holding the current pose (the state is read
  before each call, untimed, as the Rust benchmark does):

  - Python client (:class:`gam_peer.WorldClient`) and Rust client -> a Python
    WorldServer whose robot runs every chunk at once (:class:`InstantRobot`);
  - Rust client -> the embedded world in-process; Python client -> ``gam serve world``.

Each row: ``--warmup`` unmeasured calls (20, as gam's), then ``--n`` timed ones
(``time.perf_counter_ns`` around the call); p50 and p99 by numpy's percentiles (linear
interpolation; gam's are the nearest rank). ``--json OUT`` writes every row with its
mean and max as well.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from gam_peer import messages as m
from gam_peer import panda
from gam_peer.planner import PlannerClient
from gam_peer.session import free_port, loopback, open_session, wait_alive
from gam_peer.world import WorldClient, WorldServer

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve()
WARMUP = 20
CHUNK = 8

# --- the Python peers (served by `gam-peer serve-planner|serve-world HERE:CLASS`) -------


class CentrePlanner:
    """Answers the centre of the current frame for every query, at once."""

    name = "centre"
    needs_instance_ids = False

    def select(self, request: m.SelectRequest) -> m.SelectAnswer:
        i = request.frame.header.intrinsics
        point = m.PixelPoint(x_px=i.width_px / 2.0, y_px=i.height_px / 2.0)
        return m.SelectAnswer(
            selections=[m.Selection(role=q.role, points=[point], none=False) for q in request.queries]
        )


READY = list(panda.READY_Q_RAD)
INTRINSICS = panda.DEFAULT_INTRINSICS
POSE = panda.DEFAULT_T_BASE_CAMERA


class InstantRobot(WorldServer):
    """A robot that runs every chunk at once (the state follows the targets), with a
    flat grey 640x480 camera; no simulator keys."""

    def __init__(self) -> None:
        self.seq = 0
        self.stamp_s = 0.0
        self.q = list(READY)
        self.gripper = 0.08
        self.frames = 0

    def info(self) -> m.RobotInfo:
        return panda.robot_info("instant")

    def state(self) -> m.RobotState:
        return m.RobotState(seq=self.seq, stamp_s=self.stamp_s, q_rad=list(self.q), gripper_width_m=self.gripper)

    def frame(self, instance: bool = False) -> m.Frame:
        h, w = INTRINSICS.height_px, INTRINSICS.width_px
        header = m.FrameHeader(
            camera="front", seq=self.frames, stamp_s=self.stamp_s, intrinsics=INTRINSICS, T_base_camera=POSE
        )
        return m.Frame(header=header, rgb=np.full((h, w, 3), 128, np.uint8), depth=np.full((h, w), 1.5, np.float32))

    def execute(self, targets: list[m.ActionTarget]) -> int:
        for t in targets:
            self.q = list(t.q_rad)
            self.gripper = t.gripper_width_m
            self.seq += 1
            self.stamp_s += 0.1
        self.frames += 1
        return len(targets)


# --- measuring --------------------------------------------------------------------------


@dataclass
class Row:
    call: str
    client: str
    server: str
    n: int = 0
    p50_ms: Optional[float] = None
    p99_ms: Optional[float] = None
    mean_ms: Optional[float] = None
    max_ms: Optional[float] = None
    #: Why there are no figures (a missing command, a failure).
    note: Optional[str] = None


def figures(row: Row, samples_ns: Sequence[int]) -> Row:
    ms = np.asarray(samples_ns, dtype=np.float64) / 1e6
    row.n = int(ms.size)
    row.p50_ms, row.p99_ms = (float(v) for v in np.percentile(ms, [50, 99]))
    row.mean_ms, row.max_ms = float(ms.mean()), float(ms.max())
    return row


def timed(call: Callable[[], object], n: int, warmup: int, before: Optional[Callable[[], object]] = None) -> list[int]:
    """``n`` timings (ns) of ``call`` after ``warmup`` untimed ones; ``before`` runs
    untimed before each."""
    out: list[int] = []
    for i in range(warmup + n):
        if before is not None:
            before()
        t = time.perf_counter_ns()
        call()
        dt = time.perf_counter_ns() - t
        if i >= warmup:
            out.append(dt)
    return out


endpoint = loopback


def default_gam() -> Path:
    if os.environ.get("GAM_BIN"):
        return Path(os.environ["GAM_BIN"])
    release = REPO / "target" / "release" / "gam"
    return release if release.is_file() else REPO / "target" / "debug" / "gam"


class Servers:
    """The server processes, logging to files in ``log_dir``; all stopped at the end."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen[bytes], Any]] = []

    def start(self, name: str, args: Sequence[str]) -> None:
        log = open(self.log_dir / f"{name}.log", "wb")
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "warn")
        env.setdefault("GAM_PEER_LOG", "warning")
        p = subprocess.Popen(list(args), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env)
        self.procs.append((name, p, log))

    def check(self) -> None:
        for name, p, _ in self.procs:
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited ({p.returncode}): {self.tail(name)}")

    def tail(self, name: str) -> str:
        try:
            return "\n".join((self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()[-15:])
        except OSError:
            return ""

    def stop(self) -> None:
        for _, p, log in reversed(self.procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
            log.close()
        self.procs.clear()


@contextmanager
def servers() -> Iterator[Servers]:
    with tempfile.TemporaryDirectory(prefix="gam-roundtrip-") as d:
        s = Servers(Path(d))
        try:
            yield s
        finally:
            s.stop()


def rust_rtt(
    gam: Path, role: str, n: int, out_dir: Path, connect: Optional[str] = None, namespace: str = "", name: str = ""
) -> dict[str, Any]:
    """``gam bench peer-rtt`` (Rust client): its JSON figures."""
    out = out_dir / f"peer-rtt-{role}-{'connect' if connect else 'inproc'}-{namespace.replace('/', '_')}.json"
    args = [str(gam), "bench", "peer-rtt", "--role", role, "--n", str(n), "--json", str(out)]
    if connect:
        args += ["--connect", connect, "--namespace", namespace]
        if name:
            args += ["--name", name]
    env = dict(os.environ)
    env.setdefault("RUST_LOG", "warn")
    done = subprocess.run(args, capture_output=True, text=True, env=env, timeout=600, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: exit {done.returncode}: {done.stderr.strip()[-1500:]}")
    data: dict[str, Any] = json.loads(out.read_text())
    return data


def has_peer_rtt(gam: Path) -> bool:
    try:
        done = subprocess.run(
            [str(gam), "bench", "peer-rtt", "--help"], capture_output=True, text=True, timeout=60, check=False
        )
    except OSError:
        return False
    return done.returncode == 0


def from_rust(row: Row, data: dict[str, Any]) -> Row:
    row.n = int(data["n"])
    row.p50_ms, row.p99_ms = float(data["p50_ms"]), float(data["p99_ms"])
    row.mean_ms, row.max_ms = float(data["mean_ms"]), float(data["max_ms"])
    return row


SCENE = m.SceneSpec(
    objects=[
        m.ObjectSpec(id="red_block", kind="block", color_rgb=[220, 30, 40], size_m=[0.04] * 3, position_m=[0.45, 0.1]),
        m.ObjectSpec(
            id="blue_cylinder",
            kind="cylinder",
            color_rgb=[40, 60, 210],
            size_m=[0.04, 0.04, 0.05],
            position_m=[0.5, -0.1],
        ),
        m.ObjectSpec(
            id="green_plate", kind="plate", color_rgb=[40, 170, 60], size_m=[0.12, 0.12, 0.012], position_m=[0.55, 0.2]
        ),
    ]
)


def select_request(frame: m.Frame) -> m.SelectRequest:
    """The first restore_layout step's request on ``frame`` (also its context frame)."""
    return m.SelectRequest(
        step="restore_red",
        instruction="Put the objects back where they were at the start.",
        queries=[
            m.TargetQuery(role="object", text="the red block", form="object", referent="red_block", candidates=[]),
            m.TargetQuery(
                role="destination",
                text="where the red block was at the start",
                form="start_position",
                referent="red_block",
                candidates=[],
            ),
        ],
        objects=[
            m.ObjectDescription(id="red_block", kind="block", color="red", size_m=[0.04, 0.04, 0.04]),
            m.ObjectDescription(id="blue_cylinder", kind="cylinder", color="blue", size_m=[0.04, 0.04, 0.05]),
            m.ObjectDescription(id="green_plate", kind="plate", color="green", size_m=[0.12, 0.12, 0.012]),
        ],
        frame=frame,
        context=[m.ContextFrame(label="start", stamp_s=frame.header.stamp_s, frame=frame)],
    )


def run(gam: Path, n: int, warmup: int, log: Callable[[str], None]) -> list[Row]:
    rows = [
        Row("select", "python", "python (centre point)"),
        Row("select", "rust", "python (centre point)"),
        Row("select", "rust", "rust (centre point, in-process)"),
        Row("select", "python", "rust (gam serve planner --planner vision)"),
        Row("execute", "python", "python (instant robot)"),
        Row("execute", "rust", "python (instant robot)"),
        Row("execute", "rust", "rust (embedded world, in-process)"),
        Row("execute", "python", "rust (gam serve world)"),
    ]
    if not gam.is_file():
        raise SystemExit(f"roundtrip: the gam binary {gam} is missing (cargo build -p gam-cli --bin gam, or --gam)")
    rust_client = has_peer_rtt(gam)
    missing = f"`{gam} bench peer-rtt` is missing (an older gam)"
    py = [sys.executable, "-m", "gam_peer"]
    ns_py_planner, ns_py_world, ns_rust_planner, ns_rust_world = (
        "bench/py-planner",
        "bench/py-world",
        "bench/rust-planner",
        "bench/rust-world",
    )
    ports = {k: free_port() for k in ("py_planner", "py_world", "rust_planner", "rust_world")}
    with servers() as procs:
        procs.start(
            "python-planner",
            [*py, "serve-planner", f"{HERE}:CentrePlanner", "--name", "py", "--listen", endpoint(ports["py_planner"])]
            + ["--namespace", ns_py_planner],
        )
        procs.start(
            "python-world",
            [*py, "serve-world", f"{HERE}:InstantRobot", "--listen", endpoint(ports["py_world"])]
            + ["--namespace", ns_py_world],
        )
        procs.start(
            "rust-planner",
            [str(gam), "serve", "planner", "--planner", "vision", "--listen", endpoint(ports["rust_planner"])]
            + ["--namespace", ns_rust_planner],
        )
        procs.start(
            "rust-world",
            [str(gam), "serve", "world", "--listen", endpoint(ports["rust_world"]), "--namespace", ns_rust_world],
        )
        session = open_session(connect=[endpoint(p) for p in ports.values()])
        try:
            for token in (
                f"{ns_py_planner}/alive/planner/py",
                f"{ns_py_world}/alive/world",
                f"{ns_rust_planner}/alive/planner/vision",
                f"{ns_rust_world}/alive/world",
            ):
                try:
                    wait_alive(session, token, 60.0)
                except Exception:
                    procs.check()
                    raise
            rust_world = WorldClient(session, ns_rust_world)
            rust_world.reset(SCENE, 0)
            request = select_request(rust_world.frame())

            def select_rows(client: PlannerClient, row: Row) -> None:
                log(f"{row.call}: {row.client} -> {row.server} ...")
                client.begin("bench_roundtrip")
                figures(row, timed(lambda: client.select(request), n, warmup))

            select_rows(PlannerClient(session, ns_py_planner, "py", timeout_s=30), rows[0])
            select_rows(PlannerClient(session, ns_rust_planner, "vision", timeout_s=30), rows[3])

            def execute_rows(world: WorldClient, row: Row) -> None:
                log(f"{row.call}: {row.client} -> {row.server} ...")
                hold: list[m.ActionTarget] = []

                def before() -> None:
                    s = world.state()
                    hold[:] = [m.ActionTarget(q_rad=s.q_rad, gripper_width_m=s.gripper_width_m)] * CHUNK

                figures(row, timed(lambda: world.execute(hold), n, warmup, before))

            execute_rows(WorldClient(session, ns_py_world), rows[4])
            execute_rows(rust_world, rows[7])
        finally:
            session.close()  # type: ignore[no-untyped-call]

        with tempfile.TemporaryDirectory(prefix="gam-peer-rtt-") as d:
            out = Path(d)
            rust_runs: list[tuple[Row, str, Optional[str], str, str]] = [
                (rows[1], "planner", endpoint(ports["py_planner"]), ns_py_planner, "py"),
                (rows[2], "planner", None, "", ""),
                (rows[5], "world", endpoint(ports["py_world"]), ns_py_world, ""),
                (rows[6], "world", None, "", ""),
            ]
            for row, role, connect, ns, name in rust_runs:
                if not rust_client:
                    row.note = missing
                    continue
                log(f"{row.call}: {row.client} -> {row.server} ...")
                from_rust(row, rust_rtt(gam, role, n, out, connect, ns, name))
        procs.check()
    return rows


def table(rows: Sequence[Row]) -> str:
    head = ("call", "client", "server", "n", "p50 ms", "p99 ms")
    body = [
        (
            r.call,
            r.client,
            r.server,
            str(r.n) if r.note is None else "-",
            f"{r.p50_ms:.3f}" if r.p50_ms is not None else "n/a",
            f"{r.p99_ms:.3f}" if r.p99_ms is not None else "n/a",
        )
        for r in rows
    ]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head))]
    right = {3, 4, 5}

    def line(cells: Sequence[str]) -> str:
        return "  ".join(
            c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()

    out = [line(head), line(["-" * w for w in widths])] + [line(b) for b in body]
    out += [f"  ({r.call}, {r.client} -> {r.server}: {r.note})" for r in rows if r.note]
    return "\n".join(out)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description="Planner select and world execute round trips over loopback (p50, p99).")
    p.add_argument("--n", type=int, default=200, help="timed calls per row (default 200)")
    p.add_argument("--warmup", type=int, default=WARMUP, help=f"untimed calls before them (default {WARMUP})")
    p.add_argument("--json", type=Path, metavar="OUT", help="also write the rows (with mean and max) as JSON")
    p.add_argument(
        "--gam",
        type=Path,
        default=None,
        help="the gam binary (default $GAM_BIN, else target/release/gam or target/debug/gam)",
    )
    args = p.parse_args(argv)
    if args.n < 1 or args.warmup < 0:
        p.error("--n must be at least 1 and --warmup at least 0")
    gam = args.gam or default_gam()

    def log(msg: str) -> None:
        sys.stderr.write(msg + "\n")

    log(f"gam: {gam}; {args.n} calls per row after {args.warmup} unmeasured; {os.cpu_count()} CPUs")
    rows = run(gam, args.n, args.warmup, log)
    print(table(rows))
    if args.json:
        doc = {
            "gam": str(gam),
            "n": args.n,
            "warmup": args.warmup,
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "rows": [asdict(r) for r in rows],
        }
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
