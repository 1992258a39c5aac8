"""The world's controller lease from Python, against the Rust world (`gam serve world`):
a client executing as controller ``py-a`` holds the arm; ``py-b`` and an anonymous
client are refused ``busy`` naming it and the arm does not move; when ``py-a``'s token
goes away, ``py-b`` drives the arm."""

from __future__ import annotations

import time

import pytest

from gam_peer import messages as m
from gam_peer.errors import RemoteError
from gam_peer.session import open_session
from gam_peer.world import WorldClient

from conftest import Procs, endpoint

NS = "test/py-lease"


def step(q: list[float]) -> list[m.ActionTarget]:
    return [m.ActionTarget(q_rad=q, gripper_width_m=0.08)]


def test_a_second_controller_is_refused_busy_until_the_holder_is_gone(procs: Procs) -> None:
    port = procs.serve_world(NS)
    session = open_session(connect=[endpoint(port)])
    try:
        a = WorldClient(session, NS, controller="py-a")
        b = WorldClient(session, NS, controller="py-b")
        anonymous = WorldClient(session, NS)
        a.wait_alive(60.0)
        q = list(a.state().q_rad)
        token_a = a.declare_controller()
        token_b = b.declare_controller()
        q[0] += 0.02
        a.execute(step(q))
        moved = list(q)
        q[0] += 0.02
        for who, client in (("py-b", b), ("anonymous", anonymous)):
            with pytest.raises(RemoteError) as e:
                client.execute(step(q))
            assert e.value.code == "busy", who
            assert "`py-a`" in e.value.message and e.value.field == "controller", e.value
        assert abs(anonymous.state().q_rad[0] - moved[0]) < 1e-9, "a refused execute moved the arm"
        token_a.undeclare()
        deadline = time.monotonic() + 10.0
        while True:
            try:
                reply = b.execute(step(q))
                break
            except RemoteError as e:
                assert time.monotonic() < deadline, f"the lease did not end with its holder: {e}"
                time.sleep(0.05)
        assert abs(reply.state.q_rad[0] - q[0]) < 1e-6
        token_b.undeclare()
    finally:
        session.close()
