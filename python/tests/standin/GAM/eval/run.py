"""Stand-in of upstream's evaluation loop, ``python -m GAM.eval.run``:

    python -m GAM.eval.run --env MODULE:CLASS|FILE.py:CLASS --ckpt CKPT --config CFG
        [--episodes N] [--max-steps N] [--out DIR]

The env is built with the whole config (``CLASS(cfg)``); episodes run: min(--episodes,
else eval.episodes, else the env's n_episodes, else 10; the env's n_episodes). Per
episode: ``instruction = env.reset(ep)``, ``runner.reset(instruction, ep)``, a chunker
from ``eval``; then per step: ``obs = env.observe()``; ``runner.advance(obs["rgb"])``
unless the chunker needs a query; ``a = chunker.act(predict)`` (predict asks
``runner.act`` on that observation); ``done, success = env.step(a)``; until done or
max_steps (--max-steps, else eval.max_steps, else 600). The episode's success is the
last step's flag. ``DIR/results.jsonl`` gets one line per episode: episode,
instruction, steps, success, secs.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import sys
import time
from pathlib import Path
from typing import Any, Optional

import numpy as np

from GAM._standin import check_array
from GAM.eval.chunker import ActionChunker
from GAM.eval.runner import GAMRunner


def load_env_class(spec: str) -> Any:
    mod_name, sep, cls_name = spec.rpartition(":")
    if not sep:
        raise SystemExit(f"--env {spec}: expected replay, MODULE:CLASS or FILE.py:CLASS")
    if mod_name.endswith(".py"):
        s = importlib.util.spec_from_file_location(Path(mod_name).stem, mod_name)
        assert s is not None and s.loader is not None
        module = importlib.util.module_from_spec(s)
        s.loader.exec_module(module)
    else:
        module = importlib.import_module(mod_name)
    return getattr(module, cls_name)


def load_config(path: str) -> dict[str, Any]:
    text = Path(path).read_text(encoding="utf-8")
    if path.endswith((".yaml", ".yml")):
        import yaml  # upstream's configs are yaml

        return dict(yaml.safe_load(text))
    return dict(json.loads(text))


def check_obs(obs: Any) -> None:
    if not isinstance(obs, dict):
        raise TypeError(f"env.observe() must return a dict, got {type(obs).__name__}")
    missing = [k for k in ("rgb", "depth", "K", "E", "state") if k not in obs]
    if missing:
        raise KeyError(f"env.observe() lacks {missing}")
    check_array("env.observe()", "rgb", obs["rgb"], np.uint8, (None, None, 3))


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="GAM.eval.run")
    p.add_argument("--env", required=True)
    p.add_argument("--ckpt", required=True)
    p.add_argument("--config", required=True)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--out", default="eval_out")
    args = p.parse_args(argv)
    cfg = load_config(args.config)
    ev = cfg.get("eval", {})
    env = load_env_class(args.env)(cfg)
    n_env = getattr(env, "n_episodes", None)
    n = args.episodes or ev.get("episodes") or n_env or 10
    if n_env is not None:
        n = min(n, n_env)
    max_steps = args.max_steps or ev.get("max_steps") or 600
    runner = GAMRunner(cfg, args.ckpt)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "results.jsonl", "w", encoding="utf-8") as results:
        for ep in range(n):
            t0 = time.monotonic()
            instruction = env.reset(ep)
            if not isinstance(instruction, str):
                raise TypeError(f"env.reset() must return the instruction (str), got {type(instruction).__name__}")
            runner.reset(instruction, ep)
            chunker = ActionChunker.from_config(ev)
            steps, success = 0, False
            while steps < max_steps:
                obs = env.observe()
                check_obs(obs)
                if not chunker.needs_query():
                    runner.advance(obs["rgb"])

                def predict(prefix: Optional[np.ndarray], obs: dict[str, Any] = obs) -> np.ndarray:
                    chunk, _ = runner.act(obs["rgb"], obs["depth"], obs["K"], obs["E"], obs["state"], prefix=prefix)
                    return chunk

                action = chunker.act(predict)
                res = env.step(action)
                if not (isinstance(res, tuple) and len(res) == 2 and all(isinstance(x, (bool, np.bool_)) for x in res)):
                    raise TypeError(f"env.step() must return (done, success) bools, got {res!r}")
                steps += 1
                done, success = bool(res[0]), bool(res[1])
                if done:
                    break
            line = {
                "episode": ep,
                "instruction": instruction,
                "steps": steps,
                "success": success,
                "secs": round(time.monotonic() - t0, 3),
            }
            results.write(json.dumps(line) + "\n")
            results.flush()
            print(json.dumps(line), flush=True)
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
