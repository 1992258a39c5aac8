"""A WildDet3D-style grounder answering from the simulator (the Python counterpart of
gam's `sim-truth` grounder, for `--grounder remote=KEY`): it reads the world's latest
frame with instance ids (the frame the skill is grounding: the world only moves on
`robot/execute`) and `sim/truth`, and answers per prompt

- the object most prompt points land on (a box prompt without points votes with its
  pixels): its instance's 2D box and its true 3D box in camera coordinates, score 1;
- else, when the first point lies on the bare table, a place: a flat 5 cm box at the
  back-projected pixel (what gam's grounder gives a destination prompt on the table);
- else not found (score 0).
"""

from __future__ import annotations

import logging
import math
from typing import Optional

import numpy as np

from gam_peer.grounder import Detection, GrounderPrompt, GrounderReply, GrounderRequest, box_base_to_camera
from gam_peer.messages import Frame, OrientedBox3, TruthReply
from gam_peer.world import WorldClient

log = logging.getLogger(__name__)

TABLE = 1
FIRST_OBJECT = 10


def _pixel(x: float, y: float, w: int, h: int) -> Optional[tuple[int, int]]:
    if not (math.isfinite(x) and math.isfinite(y) and -0.5 <= x < w - 0.5 and -0.5 <= y < h - 0.5):
        return None
    return int(math.floor(x + 0.5)), int(math.floor(y + 0.5))


def prompted_instance(inst: np.ndarray, prompt: GrounderPrompt) -> Optional[int]:
    """The object instance most prompt pixels land on (ties: the smallest id)."""
    h, w = inst.shape
    votes: dict[int, int] = {}
    points = prompt.positive_points()
    for x, y in points:
        px = _pixel(x, y, w, h)
        if px is not None and inst[px[1], px[0]] >= FIRST_OBJECT:
            i = int(inst[px[1], px[0]])
            votes[i] = votes.get(i, 0) + 1
    if not points and prompt.box is not None:
        x0, y0, x1, y1 = prompt.box
        c0, r0 = max(0, math.floor(x0 + 0.5)), max(0, math.floor(y0 + 0.5))
        c1, r1 = min(max(0, math.ceil(x1 - 0.5)), w - 1), min(max(0, math.ceil(y1 - 0.5)), h - 1)
        ids, counts = np.unique(inst[r0 : r1 + 1, c0 : c1 + 1], return_counts=True)
        votes = {int(i): int(n) for i, n in zip(ids, counts, strict=True) if i >= FIRST_OBJECT}
    if not votes:
        return None
    return min(votes, key=lambda i: (-votes[i], i))


def instance_box(inst: np.ndarray, id_: int) -> Optional[list[float]]:
    rows, cols = np.nonzero(inst == id_)
    if rows.size == 0:
        return None
    return [float(cols.min()) - 0.5, float(rows.min()) - 0.5, float(cols.max()) + 0.5, float(rows.max()) + 0.5]


class TruthGrounder:
    """Grounds prompts from the world's instance ids and truth."""

    def __init__(self, world: WorldClient) -> None:
        self.world = world
        self.requests = 0

    def _table_spot(self, frame: Frame, prompt: GrounderPrompt) -> Optional[Detection]:
        assert frame.instance is not None
        points = prompt.positive_points()
        if not points:
            return None
        x, y = points[0]
        h, w = frame.instance.shape
        px = _pixel(x, y, w, h)
        if px is None or frame.instance[px[1], px[0]] != TABLE:
            return None
        d = float(frame.depth[px[1], px[0]])
        if not math.isfinite(d):
            return None
        k = frame.header.intrinsics
        p_cam = np.array([(x - k.cx_px) / k.fx_px * d, (y - k.cy_px) / k.fy_px * d, d])
        m = frame.header.T_base_camera.matrix()
        at = m[:3, :3] @ p_cam + m[:3, 3]
        spot = OrientedBox3(
            center_m=[float(v) for v in at], extents_m=[0.05, 0.05, 0.001], rotation_wxyz=[1.0, 0.0, 0.0, 0.0]
        )
        return Detection(
            box_2d=[x - 8.0, y - 8.0, x + 8.0, y + 8.0],
            box_camera=box_base_to_camera(spot, frame.header.T_base_camera),
            score=1.0,
        )

    def _object(self, frame: Frame, truth: TruthReply, prompt: GrounderPrompt) -> Optional[Detection]:
        assert frame.instance is not None
        id_ = prompted_instance(frame.instance, prompt)
        if id_ is None:
            return None
        obj = next((o for o in truth.objects if o.instance_id == id_), None)
        box = instance_box(frame.instance, id_)
        if obj is None or box is None:
            return None
        return Detection(box_2d=box, box_camera=box_base_to_camera(obj.box_base, frame.header.T_base_camera))

    def ground(self, request: GrounderRequest) -> GrounderReply:
        self.requests += 1
        frame = self.world.frame(instance=True)
        truth = self.world.truth()
        if frame.rgb.shape != request.rgb.shape or not np.array_equal(frame.rgb, request.rgb):
            log.warning("the image sent is not the world's latest frame %d", frame.header.seq)
        found = []
        for prompt in request.prompts:
            d = self._object(frame, truth, prompt)
            found.append(d if d is not None else self._table_spot(frame, prompt))
        return GrounderReply.of(found)
