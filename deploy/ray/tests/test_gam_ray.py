"""The Ray driver against a local Ray (2 CPUs): 2 shards of a small suite, merged, give
the bytes of the single run; and the cluster file's errors name the file and table."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

import gam_ray

ROOT = Path(__file__).resolve().parents[3]
SUITE = [str(ROOT / "scenarios/tasks/sort_into_bowls.toml"), "--trials-id", "2", "--trials-ood", "1", "--seed", "2"]
SAME = ["run.json", "episodes.jsonl", "report.json", "report.md", "report.csv"]


def gam_bin() -> str:
    path = os.environ.get("GAM_BIN")
    if not path:
        if os.environ.get("GAM_REQUIRE_RAY") == "1":
            pytest.fail("GAM_BIN is not set (the gam binary to run)")
        pytest.skip("GAM_BIN is not set (the gam binary to run)")
    return path


def test_two_ray_shards_merge_to_the_single_run(tmp_path: Path) -> None:
    gam = gam_bin()
    single = tmp_path / "single"
    subprocess.run([gam, "eval", *SUITE, "--out", str(single)], check=True, capture_output=True,
                   env={**os.environ, "RUST_LOG": "warn"})
    merged = gam_ray.run(gam, 2, tmp_path / "ray", SUITE, num_cpus=2)
    for name in SAME:
        assert (merged / name).read_bytes() == (single / name).read_bytes(), name
    assert sorted(p.name for p in (merged / "episodes").iterdir()) == sorted(p.name for p in (single / "episodes").iterdir())
    assert len((merged / "episodes.jsonl").read_text().splitlines()) == 3
    # Failing shards are reported, each with its command's error.
    with pytest.raises(gam_ray.ShardFailed, match="no-such-planner") as failed:
        gam_ray.run(gam, 2, tmp_path / "bad", [*SUITE, "--planner", "no-such-planner"], num_cpus=2)
    assert "shard 1/2" in str(failed.value) and "shard 2/2" in str(failed.value)


def test_cluster_files_are_checked(tmp_path: Path) -> None:
    f = tmp_path / "cluster.toml"
    f.write_text('[[shard]]\nworkers = [{namespace = "lab/arm1", connect = ["tcp/10.0.0.5:7447"]}]\n'
                 '[[shard]]\nworkers = [{namespace = "lab/arm2"}, {namespace = "lab/arm3", connect = []}]\n')
    hosts = gam_ray.read_cluster(f, 2)
    assert hosts[0].args == ["--external", "--worker", "namespace=lab/arm1,connect=tcp/10.0.0.5:7447"]
    assert hosts[1].args == ["--external", "--worker", "namespace=lab/arm2", "--worker", "namespace=lab/arm3"]
    with pytest.raises(ValueError, match=r"cluster.toml: expected 3 \[\[shard\]\] tables"):
        gam_ray.read_cluster(f, 3)
    f.write_text("[[shard]]\nworkers = [{connect = []}]\n")
    with pytest.raises(ValueError, match=r"\[\[shard\]\] number 1: workers\[0\].namespace is missing"):
        gam_ray.read_cluster(f, 1)
    f.write_text("[[shard]\n")
    with pytest.raises(ValueError, match="cluster.toml"):
        gam_ray.read_cluster(f, 1)
