"""A Python skill that forwards every goal to another skill (a Rust `gam serve skill` in
another namespace) through the Python SkillClient, relaying its feedback and result and
forwarding cancels; what gam's executor sees of it is what the Python SkillServer makes
of the upstream skill's answers. The upstream skill's tracker is forwarded too
(``<ns>/tracker/**`` queries, raw), since the executor reinitialises the tracker in its
own namespace before each goal.

    python -m peers.proxy_skill --listen tcp/127.0.0.1:PORT --namespace test/b \
        --upstream tcp/127.0.0.1:UPSTREAM_PORT --upstream-namespace test/a [--stall-goal restore_blue]

(the tests give it free ports the OS picked)

``--stall-goal TEXT``: a goal whose id holds TEXT stops being relayed after its first
feedback (the process logs ``stalling goal <id>``), so that a test can kill the process
while the goal runs.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from types import FrameType
from typing import Optional

import zenoh

from gam_peer import codec
from gam_peer.bus import error_reply_for
from gam_peer.keys import KeySpace
from gam_peer.messages import ErrorReply
from gam_peer.session import open_session
from gam_peer.skill import GoalContext, SkillClient, SkillFeedback, SkillGoal, SkillResult, SkillServer

log = logging.getLogger("proxy_skill")


class ProxySkill:
    """Runs each goal on the upstream skill; an upstream refusal is this skill's
    refusal (the goal is accepted only once the upstream accepted it)."""

    defer_accept = True

    def __init__(self, upstream: SkillClient, stall_goal: Optional[str] = None) -> None:
        self.up = upstream
        self.stall_goal = stall_goal

    def run(self, goal: SkillGoal, ctx: GoalContext) -> SkillResult:
        handle = self.up.send(goal)  # RemoteError: refused upstream, refused here
        ctx.accept()
        ctx.on_cancel(handle.cancel)
        stall = self.stall_goal is not None and self.stall_goal in goal.goal_id
        while True:
            item = handle.next()
            if isinstance(item, SkillFeedback):
                ctx.feedback(item)
                if stall:
                    log.warning("stalling goal %s", goal.goal_id)
                    ctx.wait_cancelled(120.0)
                    stall = False
                continue
            return item


class TrackerForward:
    """Answers ``<ns>/tracker/**`` by asking ``<upstream ns>/tracker/**`` (payload,
    parameters and replies passed on as they are)."""

    def __init__(self, session: zenoh.Session, upstream: zenoh.Session, ns: KeySpace, upstream_ns: KeySpace) -> None:
        self.up_session = upstream
        self.prefix = ns.relative("tracker")
        self.upstream = upstream_ns.relative("tracker")
        self.queryable = session.declare_queryable(f"{self.prefix}/**", self._on_query)

    def _on_query(self, q: zenoh.Query) -> None:
        threading.Thread(target=self._forward, args=(q,), daemon=True).start()

    def _forward(self, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        target = self.upstream + key[len(self.prefix) :]
        params = str(q.parameters)
        selector = f"{target}?{params}" if params else target
        payload = q.payload.to_bytes() if q.payload is not None else None
        try:
            replies = self.up_session.get(
                selector, payload=payload, consolidation=zenoh.ConsolidationMode.NONE, timeout=10.0
            )
            for reply in replies:
                if reply.ok is not None:
                    q.reply(q.key_expr, reply.ok.payload.to_bytes())
                elif reply.err is not None:
                    q.reply_err(reply.err.payload.to_bytes())
                break
            else:
                q.reply_err(codec.encode_json(ErrorReply.of("internal", f"no reply from `{target}`").to_json()))
        except Exception as e:
            q.reply_err(codec.encode_json(error_reply_for(e).to_json()))
        finally:
            q.drop()  # type: ignore[no-untyped-call]


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="proxy_skill")
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--namespace", required=True)
    p.add_argument("--upstream", action="append", required=True)
    p.add_argument("--upstream-namespace", required=True)
    p.add_argument("--stall-goal", default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    stop = threading.Event()

    def on_signal(signum: int, frame: Optional[FrameType]) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    up_session = open_session(connect=args.upstream)
    upstream = SkillClient(up_session, args.upstream_namespace)
    upstream.wait_alive(60.0)
    session = open_session(listen=args.listen or None)
    tracker = TrackerForward(session, up_session, KeySpace(args.namespace), KeySpace(args.upstream_namespace))
    server = SkillServer(ProxySkill(upstream, args.stall_goal), session, args.namespace).start()
    log.info("proxy skill serving `%s`, forwarding to `%s`", args.namespace, args.upstream_namespace)
    stop.wait()
    server.stop()
    tracker.queryable.undeclare()
    upstream.close()
    session.close()
    up_session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
