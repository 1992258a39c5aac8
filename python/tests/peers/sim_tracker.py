"""A Python port of gam's `sim-truth` tracker (skills/src/tracker/sim_truth.rs): it
follows the simulator's instance ids in the frames it is sent, so its TrackerInfo says
`needs_instance_ids: true`.

- A point given on an object (id >= 10) keeps its offset from the instance's pixel
  centroid; when centroid + offset is not on the instance it takes the nearest instance
  pixel (first in raster order on ties) and `error` is the distance in pixels. It is not
  visible while the instance has no pixels (keeping its last position).
- Any other point is a fixed pixel, visible exactly while it was given on the table and
  the table is still what the pixel shows.

Served with `TrackerService(SimTruthTracker(), world)` and `TrackerServer`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from gam_peer.messages import Frame, PixelPoint
from gam_peer.tracker import BadFrameError, LabelledPoint, NotInitialisedError, TrackedPoint

TABLE = 1
FIRST_OBJECT = 10


def _pixel(p: PixelPoint, w: int, h: int) -> Optional[tuple[int, int]]:
    """(col, row) of the pixel holding ``p``, None off the image."""
    if not (math.isfinite(p.x_px) and math.isfinite(p.y_px)):
        return None
    if not (-0.5 <= p.x_px < w - 0.5 and -0.5 <= p.y_px < h - 0.5):
        return None
    return int(math.floor(p.x_px + 0.5)), int(math.floor(p.y_px + 0.5))


def _id_at(inst: np.ndarray, p: PixelPoint) -> Optional[int]:
    px = _pixel(p, inst.shape[1], inst.shape[0])
    return None if px is None else int(inst[px[1], px[0]])


def _centroid(inst: np.ndarray, id_: int) -> Optional[tuple[float, float]]:
    rows, cols = np.nonzero(inst == id_)
    if rows.size == 0:
        return None
    return float(cols.sum(dtype=np.float64)) / rows.size, float(rows.sum(dtype=np.float64)) / rows.size


@dataclass
class _Track:
    out: TrackedPoint
    object_id: Optional[int]  # an object anchor, else a fixed pixel
    given_on: int
    offset: tuple[float, float] = (0.0, 0.0)


class SimTruthTracker:
    """The `sim-truth` rules over numpy instance images."""

    name = "py-sim-truth"
    needs_instance_ids = True

    def __init__(self) -> None:
        self.size: Optional[tuple[int, int]] = None
        self.tracks: list[_Track] = []

    def _instance(self, frame: Frame) -> np.ndarray:
        if frame.instance is None:
            raise BadFrameError(
                f"tracker {self.name!r} needs instance ids in the frame and frame {frame.header.seq} has none"
            )
        return frame.instance

    def reinit(self, frame: Frame, points: list[LabelledPoint]) -> None:
        inst = self._instance(frame)
        tracks = []
        for p in points:
            id_ = _id_at(inst, p.point) or 0
            c = _centroid(inst, id_) if id_ >= FIRST_OBJECT else None
            point = PixelPoint(x_px=p.point.x_px, y_px=p.point.y_px)
            if c is not None:
                out = TrackedPoint(label=p.label, point=point, visible=True, error=0.0)
                tracks.append(_Track(out, id_, id_, (p.point.x_px - c[0], p.point.y_px - c[1])))
            else:
                out = TrackedPoint(label=p.label, point=point, visible=id_ == TABLE, error=0.0)
                tracks.append(_Track(out, None, id_))
        self.size = (inst.shape[1], inst.shape[0])
        self.tracks = tracks

    def update(self, frame: Frame) -> list[TrackedPoint]:
        if self.size is None:
            raise NotInitialisedError(f"tracker {self.name!r} is not initialised: call reinit first")
        inst = self._instance(frame)
        if (inst.shape[1], inst.shape[0]) != self.size:
            raise BadFrameError(
                f"frame size changed from {self.size[0]}x{self.size[1]} to {inst.shape[1]}x{inst.shape[0]}; reinit"
            )
        for t in self.tracks:
            if t.object_id is None:
                t.out.visible = t.given_on == TABLE and _id_at(inst, t.out.point) == TABLE
                continue
            c = _centroid(inst, t.object_id)
            if c is None:
                t.out.visible = False
                continue
            target = PixelPoint(x_px=c[0] + t.offset[0], y_px=c[1] + t.offset[1])
            t.out.visible = True
            if _id_at(inst, target) == t.object_id:
                t.out.point = target
                t.out.error = 0.0
                continue
            rows, cols = np.nonzero(inst == t.object_id)  # raster order
            d2 = (cols - target.x_px) ** 2 + (rows - target.y_px) ** 2
            k = int(np.argmin(d2))
            t.out.point = PixelPoint(x_px=float(cols[k]), y_px=float(rows[k]))
            t.out.error = float(math.sqrt(float(d2[k])))
        return self.points()

    def points(self) -> list[TrackedPoint]:
        return [
            TrackedPoint(
                label=t.out.label,
                point=PixelPoint(x_px=t.out.point.x_px, y_px=t.out.point.y_px),
                visible=t.out.visible,
                error=t.out.error,
            )
            for t in self.tracks
        ]
