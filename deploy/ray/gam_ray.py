"""Run the shards of a gam evaluation as Ray tasks and merge them.

Each of the N shards is one Ray task that runs ``gam eval ... --shard K/N`` in a
directory of its own, on whatever node Ray places it (with the embedded world and skill,
or, when a cluster file names them, against that shard's robot or simulator hosts via
``--external --worker ...``). The task sends its run directory back as a tar archive, the
driver unpacks each into ``OUT/shards/K-of-N`` and runs ``gam report --merge OUT ...``:
OUT then holds the files the unsharded eval writes.

    python gam_ray.py --gam target/release/gam --shards 4 --out runs/ray -- --trials-id 5

Everything after ``--`` is passed to every ``gam eval`` (scenario paths must exist on
every node). ``--address`` joins a running cluster (``ray start --head`` on one node);
without it Ray starts a local one.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import subprocess
import sys
import tarfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import ray


class ShardFailed(RuntimeError):
    """A shard's ``gam eval`` exited with an error."""


@dataclass(frozen=True)
class ShardHosts:
    """What one shard runs against: extra ``gam eval`` arguments (``--external --worker ...``)."""

    args: list[str] = field(default_factory=list)


def read_cluster(path: Path, shards: int) -> list[ShardHosts]:
    """Reads a cluster file: ``[[shard]]`` tables, one per shard, each with ``workers``,
    a list of ``{namespace = "...", connect = ["tcp/HOST:7447", ...]}``.

    Raises ``ValueError`` naming the file and the table when it does not fit.
    """
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: {e}") from e
    tables = data.get("shard")
    if not isinstance(tables, list) or len(tables) != shards:
        got = len(tables) if isinstance(tables, list) else 0
        raise ValueError(f"{path}: expected {shards} [[shard]] tables (one per shard), found {got}")
    out: list[ShardHosts] = []
    for k, table in enumerate(tables, start=1):
        workers = table.get("workers")
        if not isinstance(workers, list) or not workers:
            raise ValueError(f"{path}: [[shard]] number {k}: `workers` must be a non-empty list")
        args = ["--external"]
        for j, w in enumerate(workers):
            ns, connect = w.get("namespace"), w.get("connect", [])
            if not isinstance(ns, str) or not ns:
                raise ValueError(f"{path}: [[shard]] number {k}: workers[{j}].namespace is missing")
            if not isinstance(connect, list) or not all(isinstance(c, str) for c in connect):
                raise ValueError(f"{path}: [[shard]] number {k}: workers[{j}].connect must be a list of endpoints")
            args += ["--worker", ",".join([f"namespace={ns}", *(f"connect={c}" for c in connect)])]
        out.append(ShardHosts(args))
    return out


def _pack(directory: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        tar.add(directory, arcname=".")
    return buf.getvalue()


def _unpack(data: bytes, directory: Path) -> None:
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        tar.extractall(directory, filter="data")


@ray.remote(num_cpus=1)
def run_shard(gam: str, k: int, n: int, eval_args: list[str], extra: list[str]) -> bytes:
    """Runs shard K/N in a temporary directory on this node; returns it as a tar.gz."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix=f"gam-shard-{k}-of-{n}-") as tmp:
        out = Path(tmp) / "run"
        cmd = [gam, "eval", *eval_args, *extra, "--shard", f"{k}/{n}", "--out", str(out)]
        env = {**os.environ, "RUST_LOG": "warn", "RUST_BACKTRACE": "0", "RUST_LIB_BACKTRACE": "0"}
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
        if proc.returncode != 0:
            raise ShardFailed(f"shard {k}/{n}: `{' '.join(cmd)}` exited with {proc.returncode}:\n{proc.stderr[-4000:]}")
        return _pack(out)


def run(
    gam: str,
    shards: int,
    out: Path,
    eval_args: Sequence[str],
    cluster: list[ShardHosts] | None = None,
    address: str | None = None,
    num_cpus: int | None = None,
) -> Path:
    """Runs the N shards as Ray tasks, gathers them under ``OUT/shards/`` and merges them
    into OUT with ``gam report --merge``; returns OUT. Raises ``ShardFailed`` (the first
    shard that failed, with its stderr) or ``subprocess.CalledProcessError`` (the merge).
    """
    if shards < 1:
        raise ValueError(f"--shards must be at least 1, got {shards}")
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            kwargs["address"] = address
        elif num_cpus:
            kwargs["num_cpus"] = num_cpus
        ray.init(**kwargs)
    gam = str(Path(gam).resolve())
    hosts = cluster or [ShardHosts() for _ in range(shards)]
    refs = [run_shard.remote(gam, k, shards, list(eval_args), hosts[k - 1].args) for k in range(1, shards + 1)]
    dirs, failures = [], []
    for k, ref in enumerate(refs, start=1):
        try:
            data = ray.get(ref)
        except ray.exceptions.RayTaskError as e:
            failures.append(str(e.cause) if isinstance(e.cause, ShardFailed) else f"shard {k}/{shards}: {e}")
            continue
        except ray.exceptions.RayError as e:  # the task's worker or node died
            failures.append(f"shard {k}/{shards}: {e}")
            continue
        d = out / "shards" / f"{k}-of-{shards}"
        _unpack(data, d)
        dirs.append(d)
    if failures:
        raise ShardFailed("\n".join(failures))
    subprocess.run([gam, "report", "--merge", str(out), *map(str, dirs)], check=True, capture_output=True, text=True)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    eval_args: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, eval_args = argv[:i], argv[i + 1 :]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--gam", default="gam", help="the gam binary (on every node)")
    p.add_argument("--shards", type=int, required=True, help="N: shards (Ray tasks)")
    p.add_argument("--out", type=Path, required=True, help="the merged run directory")
    p.add_argument("--address", help="a running Ray cluster (default: start a local one)")
    p.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default: all)")
    p.add_argument("--cluster", type=Path, help="a TOML file naming each shard's world/skill hosts")
    a = p.parse_args(argv)
    try:
        cluster = read_cluster(a.cluster, a.shards) if a.cluster else None
        out = run(a.gam, a.shards, a.out, eval_args, cluster, a.address, a.num_cpus)
    except (ValueError, ShardFailed) as e:
        print(f"gam_ray: {e}", file=sys.stderr)
        return 1
    except subprocess.CalledProcessError as e:
        print(f"gam_ray: the merge failed ({e.returncode}):\n{e.stderr}", file=sys.stderr)
        return 1
    print(f"gam_ray: {a.shards} shards merged into {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
