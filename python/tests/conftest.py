"""Helpers of the cross-language tests: the `gam` binary (``$GAM_BIN``, else
``<repo>/target/debug/gam``), free loopback ports, and processes that are stopped when
the test (or module) ends, also when it fails; their logs are printed then (pytest shows
them for a failed test)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Optional

import pytest

from gam_peer.session import free_port, loopback

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent.parent
SCENARIOS = REPO / "scenarios" / "tasks"


def restore_layout_eval(*args: str) -> list[str]:
    """`gam eval` of restore_layout.toml with 1 ID and 1 OOD trial, then `args`."""
    return ["eval", str(SCENARIOS / "restore_layout.toml"), "--trials-id", "1", "--trials-ood", "1", *args]


def gam_bin() -> Path:
    """The `gam` binary the cross-language tests run."""
    return Path(os.environ.get("GAM_BIN", str(REPO / "target" / "debug" / "gam")))


def require_gam() -> Path:
    path = gam_bin()
    if not path.is_file() or not os.access(path, os.X_OK):
        pytest.fail(
            f"the gam binary {path} is missing: build it with `cargo build -p gam-cli --bin gam` "
            "or point GAM_BIN at one",
            pytrace=False,
        )
    return path


endpoint = loopback


# The gam processes these tests start run the kinematic world (the fast reference) unless
# a test says otherwise: the tests check the peers and the protocol, not contact.
os.environ.setdefault("GAM_WORLD", "kinematic")


class Proc:
    """A child process whose output goes to a log file; :meth:`stop` ends it (SIGTERM,
    then SIGKILL after a grace period)."""

    def __init__(self, name: str, args: Sequence[str], log_dir: Path, env: Optional[dict[str, str]] = None) -> None:
        self.name = name
        self.args = list(args)
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "wb")
        full_env = dict(os.environ)
        full_env.setdefault("RUST_LOG", "warn")
        full_env["PYTHONPATH"] = os.pathsep.join([str(TESTS), full_env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        if env:
            full_env.update(env)
        self.popen = subprocess.Popen(
            self.args, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT, env=full_env
        )

    def running(self) -> bool:
        return self.popen.poll() is None

    def stop(self, grace_s: float = 5.0) -> Optional[int]:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        self._log.close()
        return self.popen.returncode

    def log_tail(self, lines: int = 40) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])


class Procs:
    """The processes of one test or module; all stopped at its end."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[Proc] = []

    def start(self, name: str, args: Sequence[str], env: Optional[dict[str, str]] = None) -> Proc:
        p = Proc(name, args, self.log_dir, env)
        self.procs.append(p)
        return p

    def gam(self, name: str, *args: str) -> Proc:
        return self.start(name, [str(require_gam()), *args])

    def serve_world(self, namespace: str, *extra: str) -> int:
        """`gam serve world` on a free port; returns the port."""
        port = free_port()
        self.gam(
            f"world-{namespace.replace('/', '_')}",
            "serve",
            "world",
            "--listen",
            endpoint(port),
            "--namespace",
            namespace,
            *extra,
        )
        return port

    def serve_skill(self, namespace: str, connect: Sequence[int], *extra: str) -> int:
        """`gam serve skill` on a free port, connected to ``connect``; returns the port."""
        port = free_port()
        args = ["serve", "skill", "--listen", endpoint(port), "--namespace", namespace]
        for c in connect:
            args += ["--connect", endpoint(c)]
        self.gam(f"skill-{namespace.replace('/', '_')}", *args, *extra)
        return port

    def python_peer(self, name: str, *args: str) -> Proc:
        """`python -m gam_peer ARGS` (the tests' `peers` package importable)."""
        return self.start(name, [sys.executable, "-m", "gam_peer", *args])

    def stop_all(self) -> None:
        for p in reversed(self.procs):
            rc = p.stop()
            sys.stderr.write(f"--- {p.name} (exit {rc}): {' '.join(p.args)}\n{p.log_tail()}\n")
        self.procs.clear()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    group = Procs(tmp_path)
    try:
        yield group
    finally:
        group.stop_all()


@pytest.fixture(scope="module")
def module_procs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Procs]:
    group = Procs(tmp_path_factory.mktemp("procs"))
    try:
        yield group
    finally:
        group.stop_all()


def run_gam(args: Sequence[str], timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """Runs `gam ARGS` to the end (warnings-only logs)."""
    env = dict(os.environ)
    env["RUST_LOG"] = "warn"
    t = time.monotonic()
    out = subprocess.run(
        [str(require_gam()), *args], capture_output=True, text=True, timeout=timeout_s, env=env, check=False
    )
    sys.stderr.write(
        f"gam {' '.join(args)}: {time.monotonic() - t:.1f} s, exit {out.returncode}\n{out.stderr[-4000:]}\n"
    )
    return out
