"""Stand-in of ``GAM.eval.runner.GAMRunner``: ``GAMRunner(cfg, ckpt)``,
``reset(instruction, seed)``, ``act(rgb, depth, K, E, state, prefix=None) -> (chunk,
boxes)``, ``advance(rgb)``, ``boxes(rgb, depth, K, E, state)``; ``last_ms``,
``last_n_found``.

The checkpoint is a JSON file of the stand-in (``format`` = ``gam-standin-scripted``,
``horizon``, ``action_dim``, ``state_dim``, and ``text_points``: the pixel the stand-in
text detector answers for a prompt text). Prompts per slot are the ``text_points`` texts
in the order the instruction names them. Like upstream's text+track mode, the first
frame's text detections become clicks, which the per-frame ``PatchTokenExtractor`` (a
global of this module) boxes. The policy: at the first query where the pick (slot 0)
and the place (slot 1) are boxed, a pick-and-place plan is made by IK; every query then
returns the plan's next ``horizon`` rows after the row nearest the robot's joints.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from typing import Any, Optional

import numpy as np

from GAM._standin import check_array, pick_and_place_plan, record
from GAM.perception.extractor import PatchTokenExtractor


class GAMRunner:
    def __init__(self, cfg: dict[str, Any], ckpt: str) -> None:
        if not isinstance(cfg, Mapping):
            raise TypeError(f"GAMRunner: `cfg` must be the config dict, got {type(cfg).__name__}")
        if not isinstance(ckpt, str):
            raise TypeError(f"GAMRunner: `ckpt` must be a path or hf:// string, got {type(ckpt).__name__}")
        if ckpt.startswith("hf://"):
            raise ValueError("GAMRunner (stand-in): hf:// checkpoints need the real GAM")
        with open(ckpt, encoding="utf-8") as f:
            meta = json.load(f)
        if meta.get("format") != "gam-standin-scripted":
            raise ValueError(f"GAMRunner: {ckpt} is not a stand-in checkpoint")
        self.horizon = int(meta.get("horizon", 16))
        self.action_dim = int(meta.get("action_dim", 8))
        self.state_dim = int(meta.get("state_dim", 8))
        self.text_points: dict[str, list[float]] = dict(meta.get("text_points", {}))
        slots = cfg.get("data", {}).get("slots", 2)
        self.n_slots = slots if isinstance(slots, int) else len(slots) if isinstance(slots, list) else 2
        self.cfg = cfg
        self.last_ms = 0.0
        self.last_n_found = 0
        self.calls: list[dict[str, Any]] = []
        self._texts: list[Optional[str]] = [None] * self.n_slots
        self._clicks: Optional[list[Optional[tuple[float, float]]]] = None
        self._plan: Optional[np.ndarray] = None
        self._cursor = 0
        self._reset = False

    def _log(self, entry: dict[str, Any]) -> None:
        self.calls.append(entry)
        record(entry)

    def reset(self, instruction: str, seed: int) -> None:
        if not isinstance(instruction, str):
            raise TypeError(f"GAMRunner.reset: `instruction` must be str, got {type(instruction).__name__}")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise TypeError(f"GAMRunner.reset: `seed` must be int, got {type(seed).__name__}")
        found = sorted((instruction.find(t), t) for t in self.text_points if t in instruction)
        texts: list[Optional[str]] = [t for _, t in found][: self.n_slots]
        self._texts = texts + [None] * (self.n_slots - len(texts))
        self._clicks, self._plan, self._cursor, self._reset = None, None, 0, True
        self._log({"call": "reset", "instruction": instruction, "seed": seed})

    def _check_obs(self, where: str, rgb: Any, depth: Any, K: Any, E: Any, state: Any) -> np.ndarray:
        check_array(where, "rgb", rgb, np.uint8, (None, None, 3))
        h, w = rgb.shape[:2]
        check_array(where, "depth", depth, np.float32, (h, w), finite=True)
        check_array(where, "K", K, np.float32, (3, 3), finite=True)
        if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
            raise ValueError(f"{where}: `K` is not an intrinsics matrix: {K.tolist()}")
        check_array(where, "E", E, np.float32, (3, 4), finite=True)
        r = E[:, :3].astype(float)
        if not (np.allclose(r @ r.T, np.eye(3), atol=1e-4) and abs(np.linalg.det(r) - 1.0) < 1e-4):
            raise ValueError(f"{where}: `E`[:, :3] is not a rotation")
        check_array(where, "state", state, np.float32, (self.state_dim,), finite=True)
        if not -0.05 <= float(state[7]) <= 1.05:
            raise ValueError(f"{where}: `state`[7] = {state[7]} is not a finger/0.04 opening")
        d = depth[depth > 0]
        return depth / 1000.0 if d.size and float(np.median(d)) > 50.0 else depth

    def act(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        K: np.ndarray,
        E: np.ndarray,
        state: np.ndarray,
        prefix: Optional[np.ndarray] = None,
    ) -> tuple[np.ndarray, list[dict[str, Any]]]:
        t0 = time.monotonic()
        where = "GAMRunner.act"
        if not self._reset:
            raise RuntimeError(f"{where}: reset(instruction, seed) first")
        depth_m = self._check_obs(where, rgb, depth, K, E, state)
        if prefix is not None:
            check_array(where, "prefix", prefix, np.float32, (None, self.action_dim), finite=True)
        if self._clicks is None:
            self._clicks = [
                tuple(float(x) for x in self.text_points[t]) if t is not None else None  # type: ignore[misc]
                for t in self._texts
            ]
        ext = PatchTokenExtractor(rgb, depth_m, K, E, list(self._clicks), None, None, list(self._texts))
        boxes = [b for b in ext.boxes if b is not None]
        self.last_n_found = len(boxes)
        if self._plan is None and len(ext.boxes) >= 2 and ext.boxes[0] is not None and ext.boxes[1] is not None:
            self._plan = pick_and_place_plan(state[:7].astype(float), ext.boxes[0], ext.boxes[1])
            self._cursor = 0
        if self._plan is None:
            chunk = np.tile(state[: self.action_dim], (self.horizon, 1)).astype(np.float32)
        else:
            tail = self._plan[self._cursor :, :7].astype(float)
            self._cursor += int(np.argmin(np.abs(tail - state[:7].astype(float)).max(axis=1)))
            rows = self._plan[self._cursor + 1 : self._cursor + 1 + self.horizon]
            if rows.shape[0] == 0:
                rows = self._plan[-1:]
            pad = np.repeat(rows[-1:], self.horizon - rows.shape[0], axis=0)
            chunk = np.concatenate([rows, pad]).astype(np.float32)
        self.last_ms = (time.monotonic() - t0) * 1000.0
        self._log(
            {
                "call": "act",
                "clicks_px": [list(c) if c else None for c in ext.clicks_px],
                "state": [float(x) for x in state],
                "cursor": self._cursor,
                "planned": self._plan is not None,
            }
        )
        return chunk, boxes

    def advance(self, rgb: np.ndarray) -> None:
        check_array("GAMRunner.advance", "rgb", rgb, np.uint8, (None, None, 3))
        self._log({"call": "advance"})

    def boxes(
        self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, E: np.ndarray, state: np.ndarray
    ) -> list[dict[str, Any]]:
        depth_m = self._check_obs("GAMRunner.boxes", rgb, depth, K, E, state)
        clicks = list(self._clicks) if self._clicks is not None else [None] * self.n_slots
        ext = PatchTokenExtractor(rgb, depth_m, K, E, clicks, None, None, list(self._texts))
        return [b for b in ext.boxes if b is not None]
