#!/usr/bin/env python3
"""The baseline of `gam bench skill-rtt`: an openpi-style websocket + msgpack round trip.

A websocket server on a free loopback port answers every msgpack-encoded goal with one
msgpack-encoded feedback message, as a policy server that acknowledges a request would;
a client in the same process sends goals one at a time and times goal -> first reply.
Prints p50 and p99 in milliseconds, in the same shape as `gam bench skill-rtt`.

    python3 -m venv /tmp/wsvenv && /tmp/wsvenv/bin/pip install "websockets>=15" "msgpack>=1.0"
    /tmp/wsvenv/bin/python benchmarks/ws_echo.py --goals 300
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import time

try:
    import msgpack
    import websockets
    from websockets.asyncio.client import connect
    from websockets.asyncio.server import ServerConnection, serve
except ImportError as e:  # pragma: no cover - depends on the environment
    sys.exit(f"ws_echo.py needs websockets>=15 and msgpack>=1.0 ({e}); see the module docstring")

WARMUP = 20


def goal(i: int) -> dict[str, object]:
    """A goal of the size gam's bench sends: one target with one point."""
    return {
        "v": 1,
        "goal_id": f"b{i}",
        "operation": "bench",
        "targets": [{"role": "object", "label": "", "frame": {"camera": "front"}, "points": [[1.0, 1.0]]}],
        "limits": {"max_chunks": 60, "max_duration_s": 120.0},
        "preempt": False,
    }


async def handler(ws: ServerConnection) -> None:
    async for raw in ws:
        if not isinstance(raw, bytes):
            await ws.send(msgpack.packb({"v": 1, "error": {"code": "bad-request", "message": "binary msgpack only"}}))
            continue
        request = msgpack.unpackb(raw)
        reply = {"v": 1, "feedback": {"goal_id": request.get("goal_id"), "chunk_index": 0, "phase": "approach"}}
        await ws.send(msgpack.packb(reply))


def quantile(sorted_ms: list[float], q: float) -> float:
    return sorted_ms[round((len(sorted_ms) - 1) * q)]


async def run(goals: int) -> list[float]:
    async with serve(handler, "127.0.0.1", 0, compression=None) as server:
        port = next(iter(server.sockets)).getsockname()[1]
        async with connect(f"ws://127.0.0.1:{port}", compression=None) as ws:
            ms: list[float] = []
            for i in range(goals + WARMUP):
                t = time.perf_counter()
                await ws.send(msgpack.packb(goal(i)))
                reply = msgpack.unpackb(await ws.recv())
                dt = (time.perf_counter() - t) * 1e3
                if "feedback" not in reply:
                    raise RuntimeError(f"goal {i}: expected a feedback reply, got {reply!r}")
                if i >= WARMUP:
                    ms.append(dt)
            return ms


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--goals", type=int, default=300, help="goals to time (after %d warm-up goals)" % WARMUP)
    args = parser.parse_args()
    if args.goals < 1:
        parser.error("--goals must be at least 1")
    ms = sorted(asyncio.run(run(args.goals)))
    print(
        f"websocket + msgpack goal -> first reply over loopback TCP (websockets {websockets.__version__}, "
        f"one process), {len(ms)} goals: p50 {quantile(ms, 0.5):.3f} ms, p99 {quantile(ms, 0.99):.3f} ms "
        f"(mean {statistics.fmean(ms):.3f} ms)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
