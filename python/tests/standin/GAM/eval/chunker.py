"""Stand-in of ``GAM.eval.chunker.ActionChunker``: ``ActionChunker.from_config(eval)``
(the ``eval`` section of the config), ``needs_query()``, ``act(predict)``.

``predict`` is called with one argument, the prefix for real-time chunking (None here),
and must return the chunk: float32 (H, Da), H >= 2. Only ``replan`` chunking: each
chunk executes n = max(min(exec_steps, H - 1), 1) actions; with ``seam_blend`` the next
chunk's first action is the mean of it and the previous chunk's row n, grippers
(``gripper_dims``) excepted.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable, Optional

import numpy as np

from GAM._standin import check_array, record


class ActionChunker:
    def __init__(self, mode: str, exec_steps: int, seam_blend: bool, gripper_dims: list[int]) -> None:
        self.mode = mode
        self.exec_steps = exec_steps
        self.seam_blend = seam_blend
        self.gripper_dims = gripper_dims
        self._queue: list[np.ndarray] = []
        self._prev: Optional[np.ndarray] = None
        self._prev_n = 0

    @classmethod
    def from_config(cls, eval_cfg: dict[str, Any]) -> "ActionChunker":
        if not isinstance(eval_cfg, Mapping):
            raise TypeError(f"ActionChunker.from_config: expected the `eval` dict, got {type(eval_cfg).__name__}")
        mode = eval_cfg.get("chunking", "replan")
        if mode != "replan":
            raise ValueError(f"ActionChunker (stand-in): chunking `{mode}` is not implemented, only `replan`")
        sec = eval_cfg.get(mode, {})
        if not isinstance(sec, Mapping):
            raise TypeError(f"ActionChunker.from_config: `eval.{mode}` must be a dict")
        exec_steps = sec.get("exec_steps", 15)
        if not isinstance(exec_steps, int) or exec_steps < 1:
            raise ValueError(f"ActionChunker.from_config: `eval.{mode}.exec_steps` must be an int >= 1")
        dims = eval_cfg.get("gripper_dims", [6, 13])
        if not isinstance(dims, list) or not all(isinstance(d, int) for d in dims):
            raise TypeError("ActionChunker.from_config: `eval.gripper_dims` must be a list of ints")
        record({"call": "ActionChunker.from_config", "mode": mode, "exec_steps": exec_steps})
        return cls(mode, exec_steps, bool(sec.get("seam_blend", True)), dims)

    def needs_query(self) -> bool:
        return not self._queue

    def act(self, predict: Callable[[Optional[np.ndarray]], np.ndarray]) -> np.ndarray:
        if not callable(predict):
            raise TypeError("ActionChunker.act: `predict` must be callable")
        if not self._queue:
            chunk = predict(None)
            check_array("ActionChunker.act: predict()", "chunk", chunk, np.float32, (None, None), finite=True)
            if chunk.shape[0] < 2:
                raise ValueError(f"ActionChunker.act: a chunk needs H >= 2 rows, got {chunk.shape}")
            if any(d >= chunk.shape[1] for d in self.gripper_dims):
                raise ValueError(f"ActionChunker: gripper_dims {self.gripper_dims} outside Da = {chunk.shape[1]}")
            chunk = chunk.copy()
            if self.seam_blend and self._prev is not None and self._prev_n < self._prev.shape[0]:
                keep = [d for d in range(chunk.shape[1]) if d not in self.gripper_dims]
                chunk[0, keep] = 0.5 * (self._prev[self._prev_n, keep] + chunk[0, keep])
            n = max(min(self.exec_steps, chunk.shape[0] - 1), 1)
            self._prev, self._prev_n = chunk, n
            self._queue = [chunk[i] for i in range(n)]
        return self._queue.pop(0)
