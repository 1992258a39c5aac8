"""Stand-in of the extractor entry that takes clicks: ``PatchTokenExtractor(rgb,
depth_m, K, E, clicks_px, arm_mask, extra_boxes_px, texts)``, built once per frame.

``clicks_px``: None, or one entry per slot, each None (no prompt) or an (x, y) pixel.
``texts``: None, or one entry per slot (str or None). The stand-in detector boxes what
stands under each click (``GAM._standin.ground_click``); a text alone finds nothing
here (the stand-in runner turns texts into clicks first, as text+track does).
Results: ``boxes`` (one dict or None per slot: ``slot``, ``p``, ``extents``, ``R``)
and ``patch_tokens`` (zeros, (G*G, 1024) float32).
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from GAM._standin import check_array, ground_click, record

#: Slot 0 is the pick, slot 1 the place (radius of the stand-in detector's region).
_RADIUS_M = (0.035, 0.09)


class PatchTokenExtractor:
    def __init__(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        K: np.ndarray,
        E: np.ndarray,
        clicks_px: Optional[list[Any]],
        arm_mask: Optional[np.ndarray],
        extra_boxes_px: Optional[list[Any]],
        texts: Optional[list[Optional[str]]],
        grid: int = 6,
    ) -> None:
        where = "PatchTokenExtractor"
        check_array(where, "rgb", rgb, np.uint8, (None, None, 3))
        h, w = rgb.shape[:2]
        check_array(where, "depth_m", depth_m, np.float32, (h, w), finite=True)
        if float(depth_m.min(initial=0.0)) < 0.0:
            raise ValueError(f"{where}: `depth_m` has negative values")
        check_array(where, "K", K, np.float32, (3, 3), finite=True)
        check_array(where, "E", E, np.float32, (3, 4), finite=True)
        if arm_mask is not None:
            check_array(where, "arm_mask", arm_mask, np.bool_, (h, w))
        if extra_boxes_px is not None and not isinstance(extra_boxes_px, list):
            raise TypeError(f"{where}: `extra_boxes_px` must be None or a list")
        if texts is not None:
            if not isinstance(texts, list) or not all(t is None or isinstance(t, str) for t in texts):
                raise TypeError(f"{where}: `texts` must be None or a list of str or None, got {texts!r}")
        self.clicks_px: list[Optional[tuple[float, float]]] = []
        if clicks_px is not None:
            if not isinstance(clicks_px, list):
                raise TypeError(f"{where}: `clicks_px` must be None or a list (one entry per slot)")
            if texts is not None and len(texts) != len(clicks_px):
                raise ValueError(f"{where}: {len(clicks_px)} clicks for {len(texts)} texts (one each per slot)")
            for i, c in enumerate(clicks_px):
                if c is None:
                    self.clicks_px.append(None)
                    continue
                if not isinstance(c, tuple) or len(c) != 2 or not all(isinstance(x, float) for x in c):
                    raise TypeError(f"{where}: `clicks_px[{i}]` must be None or an (x, y) tuple of floats, got {c!r}")
                if not (all(math.isfinite(x) for x in c) and -0.5 <= c[0] < w - 0.5 and -0.5 <= c[1] < h - 0.5):
                    raise ValueError(f"{where}: `clicks_px[{i}]` = {c} is off the {w}x{h} image")
                self.clicks_px.append(c)
        self.texts = texts
        self.boxes: list[Optional[dict[str, Any]]] = []
        for slot, c in enumerate(self.clicks_px):
            box = ground_click(c, depth_m, K, E, _RADIUS_M[min(slot, 1)]) if c is not None else None
            if box is not None:
                box["slot"] = slot
            self.boxes.append(box)
        self.patch_tokens = np.zeros((grid * grid, 1024), dtype=np.float32)
        record({"call": "PatchTokenExtractor", "clicks_px": [list(c) if c else None for c in self.clicks_px]})
