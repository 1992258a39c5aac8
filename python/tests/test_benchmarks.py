"""A smoke test of python/benchmarks/roundtrip.py: with 5 calls per row it prints the
table with every row (call, client, server) and positive figures, and writes them as
JSON. The Rust-client rows need `gam bench peer-rtt`: with an older gam they must say it
is missing instead. No time thresholds."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

from conftest import REPO, require_gam

SCRIPT = REPO / "python" / "benchmarks" / "roundtrip.py"

ROWS = [
    ("select", "python", "python (centre point)"),
    ("select", "rust", "python (centre point)"),
    ("select", "rust", "rust (centre point, in-process)"),
    ("select", "python", "rust (gam serve planner --planner vision)"),
    ("execute", "python", "python (instant robot)"),
    ("execute", "rust", "python (instant robot)"),
    ("execute", "rust", "rust (embedded world, in-process)"),
    ("execute", "python", "rust (gam serve world)"),
]


def test_the_roundtrip_table_has_every_row(tmp_path: Path) -> None:
    gam = require_gam()
    peer_rtt = (
        subprocess.run(
            [str(gam), "bench", "peer-rtt", "--help"], capture_output=True, timeout=60, check=False
        ).returncode
        == 0
    )
    out_json = tmp_path / "rt.json"
    env = dict(os.environ, GAM_BIN=str(gam), RUST_LOG="warn")
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--n", "5", "--warmup", "2", "--json", str(out_json)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        check=False,
    )
    sys.stderr.write(done.stderr[-3000:])
    assert done.returncode == 0, done.stderr[-3000:]
    # Columns are separated by at least two spaces (a server's name has single ones).
    lines = [re.split(r"\s{2,}", ln.strip()) for ln in done.stdout.splitlines()]
    assert lines[0] == ["call", "client", "server", "n", "p50 ms", "p99 ms"], lines[0]
    table = {tuple(cells[:3]): cells[3:] for cells in lines[2:] if len(cells) == 6}
    assert sorted(table) == sorted(ROWS), done.stdout
    for call, client, server in ROWS:
        n, p50, p99 = table[(call, client, server)]
        if client == "rust" and not peer_rtt:
            assert [n, p50, p99] == ["-", "n/a", "n/a"], (call, client, server, n, p50, p99)
            continue
        assert int(n) == 5 and 0 < float(p50) <= float(p99), (call, client, server, n, p50, p99)

    doc = json.loads(out_json.read_text())
    rows = {(r["call"], r["client"], r["server"]): r for r in doc["rows"]}
    assert sorted(rows) == sorted(ROWS)
    for key, r in rows.items():
        if key[1] == "rust" and not peer_rtt:
            assert r["p50_ms"] is None and "peer-rtt" in r["note"], r
            continue
        assert r["n"] == 5 and 0 < r["p50_ms"] <= r["p99_ms"] <= r["max_ms"] and r["mean_ms"] > 0, r
