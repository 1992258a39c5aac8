"""The `gam-peer` command's argument handling, and the planner server's answers without
a bus (instance ids stripped for planners that do not need them, planner failures
answered `internal`, a planner's own ProtocolError passed on)."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from gam_peer import messages as m
from gam_peer.bus import InternalError
from gam_peer.cli import PeerEnv, build, load_factory, main
from gam_peer.errors import ErrorCode, ProtocolError
from gam_peer.keys import KeySpace
from gam_peer.planner import PlannerServer
from gam_peer.session import open_session

import golden_values as gv

TESTS = Path(__file__).parent


@pytest.fixture
def session() -> Iterator[zenoh.Session]:
    s = open_session()
    try:
        yield s
    finally:
        s.close()  # type: ignore[no-untyped-call]


def test_the_console_script_and_module_print_help() -> None:
    script = Path(sys.executable).parent / "gam-peer"
    assert script.exists(), "pip install -e ./python installs the gam-peer script"
    for cmd in ([str(script), "--help"], [sys.executable, "-m", "gam_peer", "serve-planner", "--help"]):
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=False)
        assert out.returncode == 0, out.stderr
        assert "serve-world" in out.stdout or "--name" in out.stdout


def test_bad_targets_are_refused_with_a_message(capsys: pytest.CaptureFixture[str]) -> None:
    listen = ["--listen", "tcp/127.0.0.1:0"]
    assert main(["serve-world", "no_colon", *listen]) == 1
    assert "expected MODULE:CLASS" in capsys.readouterr().err
    assert main(["serve-world", "peers.fake_robot:READY", *listen]) == 1
    assert "not a class or function" in capsys.readouterr().err
    assert main(["serve-world", "peers.fake_robot:Nope", *listen]) == 1
    assert "has no `Nope`" in capsys.readouterr().err
    assert main(["serve-planner", "peers.fake_robot:FakeRobot", *listen]) == 1
    assert "no select(request) method" in capsys.readouterr().err
    assert main(["serve-world", "peers.truth_planner:TruthPlanner", *listen]) == 1
    assert "not a gam_peer.world.WorldServer" in capsys.readouterr().err
    assert main(["info", "--connect", "tcp/127.0.0.1:1", "--namespace", "test/nobody", "--timeout-s", "0.3"]) == 1
    assert "is not alive" in capsys.readouterr().err


def test_factories_get_the_env_when_they_take_an_argument(session: zenoh.Session) -> None:
    env = PeerEnv(session=session, keys=KeySpace("test/cli"), options={"a": "1"})

    class NoArgs:
        pass

    class WithEnv:
        def __init__(self, env: PeerEnv) -> None:
            self.env = env

    def two(a: Any, b: Any) -> None:
        pass

    assert isinstance(build(NoArgs, env), NoArgs)
    assert build(WithEnv, env).env is env
    with pytest.raises(ValueError, match="takes 2 arguments"):
        build(two, env)
    planner_cls = load_factory(f"{TESTS / 'peers' / 'truth_planner.py'}:TruthPlanner")
    assert planner_cls.__name__ == "TruthPlanner"


class Echo:
    """Says what it was given; fails on request."""

    name = "echo"

    def __init__(self, needs_instance_ids: bool) -> None:
        self.needs_instance_ids = needs_instance_ids
        self.episode = ""

    def begin(self, episode: str) -> None:
        if episode == "refuse":
            raise ProtocolError(ErrorCode.INVALID_STATE, "no episodes today", "episode")
        self.episode = episode

    def select(self, request: m.SelectRequest) -> Any:
        if request.step == "fail":
            raise RuntimeError("asked to fail")
        if request.step == "wrong":
            return "not an answer"
        inst = [request.frame.instance is not None] + [c.frame.instance is not None for c in request.context]
        roles = request.queries if request.step != "short" else request.queries[:1]
        return m.SelectAnswer(
            selections=[m.Selection(role=q.role, points=[m.PixelPoint(x_px=1.0, y_px=2.0)], none=False) for q in roles],
            raw=f"{self.episode} {request.step} {inst}",
            transcript=[{"asked": request.step}],
        )


def select_bytes(step: str) -> bytes:
    r = gv.python_select_request()
    r.step = step
    return r.encode()


def test_the_planner_server_answers_and_refuses(session: zenoh.Session) -> None:
    plain = PlannerServer(Echo(needs_instance_ids=False), session, "test/cli")
    assert plain.prefix == "test/cli/planner/echo" and plain.alive_key == "test/cli/alive/planner/echo"
    info = m.decode(m.PlannerInfo, plain.answer("begin", m.encode(m.PlannerBeginRequest(episode="t_id_001"))))
    assert (info.name, info.needs_instance_ids) == ("echo", False)
    reply = m.decode(m.PlannerSelectReply, plain.answer("select", select_bytes("s")))
    assert reply.raw == "t_id_001 s [False, False, False]", "instance ids are stripped"
    assert reply.transcript == [{"asked": "s"}]
    oracle_like = PlannerServer(Echo(needs_instance_ids=True), session, "test/cli", name="o")
    reply = m.decode(m.PlannerSelectReply, oracle_like.answer("select", select_bytes("s")))
    assert reply.raw == " s [True, False, True]", "kept for a planner that needs them"

    with pytest.raises(RuntimeError, match="asked to fail"):
        plain.answer("select", select_bytes("fail"))  # the request loop answers it `internal`
    with pytest.raises(InternalError, match="not SelectAnswer"):
        plain.answer("select", select_bytes("wrong"))
    with pytest.raises(InternalError, match="no selection for role `object`"):
        plain.answer("select", select_bytes("short"))
    with pytest.raises(ProtocolError) as e:
        plain.answer("begin", m.encode(m.PlannerBeginRequest(episode="refuse")))
    assert (e.value.code, e.value.field) == ("invalid-state", "episode")
    with pytest.raises(ProtocolError) as e:
        plain.answer("reinit", b"{}")
    assert e.value.code == "bad-request"
    with pytest.raises(ValueError):
        PlannerServer(Echo(False), session, "test/cli", name="a/b")
