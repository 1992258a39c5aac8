"""A Python re-implementation of gam's `oracle` planner (planners/src/lib.rs,
`OraclePlanner`), for `gam eval --planner zenoh=py`: it answers from the world's
`sim/truth` and the frame's instance ids, as the Rust oracle does, so that an eval
against it gives the same step results as `--planner oracle`.

- `object`: the visible pixel of the referent's instance nearest to its mask's centroid
  in the current frame (`visible_point`); `none` when the referent is not in the scene
  or has no visible pixel.
- `covering_cup`: the cups now in the scene and not held; with memory, the one whose
  centre (base x, y) is nearest to where the referent block stood at the episode's
  begin, among those closer than half the cup's first size; without memory (or no start
  pose of the block), the visible cup with the smallest id. Its visible pixel.
- `start_position`: the referent's pose (base x, y, at z = 0) at the episode's begin
  (now, without memory), projected into the current frame; `none` off the image.
- `any_remaining`: the first candidate (in the query's order) that is in the scene now,
  not held and not in a container (transitively, as scenarios/src/meaning.rs's
  `in_container`), and has a visible pixel.
- `free_spot`: the query's `position_m` (z = 0) projected into the current frame.

A query of the `object`, `covering_cup` or `start_position` form without a referent,
and a frame without instance ids, fail the selection (an `internal` error reply), as
the Rust oracle's errors do.

    python -m gam_peer serve-planner peers.oracle_planner:OraclePlanner --name py \
        --listen tcp/127.0.0.1:PORT [--set remembers=false]

`--set remembers=false` makes it the `amnesic` planner (no memory of the start).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import Optional

import numpy as np

from gam_peer import messages as m
from gam_peer.cli import PeerEnv
from gam_peer.world import WorldClient

__all__ = ["OraclePlanner", "visible_point", "in_container", "is_remaining", "project_xy"]

log = logging.getLogger(__name__)

#: Object kinds that are containers (`ObjectKind::is_container`).
CONTAINERS = frozenset({"bowl", "bin"})


class OracleError(RuntimeError):
    """A selection the oracle cannot make (answered `internal` with the message)."""


def visible_point(frame: m.Frame, instance_id: int) -> Optional[m.PixelPoint]:
    """The visible pixel of an instance nearest to its mask's centroid (the first in
    row-major order among equally near ones), or None when it has no pixel or the frame
    has no instance ids (`InstanceImage::visible_pixel`)."""
    if frame.instance is None:
        return None
    rows, cols = np.nonzero(np.asarray(frame.instance) == instance_id)
    n = int(rows.size)
    if n == 0:
        return None
    # Integer sums are exact, as gam's f64 sums of pixel coordinates are.
    cx = float(int(cols.astype(np.int64).sum())) / float(n)
    cy = float(int(rows.astype(np.int64).sum())) / float(n)
    d = np.hypot(cols.astype(np.float64) - cx, rows.astype(np.float64) - cy)
    best = int(np.argmin(d))  # the first minimum, as gam's strict `<` keeps
    return m.PixelPoint(x_px=float(cols[best]), y_px=float(rows[best]))


def project_xy(frame: m.Frame, xy: Sequence[float]) -> Optional[m.PixelPoint]:
    """The pixel of the table point (x, y, 0) in the frame, or None behind the camera or
    off the image (`PixelPoint::is_inside`)."""
    header = frame.header
    px = m.project(header.intrinsics, header.T_base_camera, [float(xy[0]), float(xy[1]), 0.0])
    if px is None:
        return None
    w, h = header.intrinsics.width_px, header.intrinsics.height_px
    inside = (
        math.isfinite(px.x_px)
        and math.isfinite(px.y_px)
        and px.x_px >= -0.5
        and px.y_px >= -0.5
        and px.x_px < w - 0.5
        and px.y_px < h - 0.5
    )
    return px if inside else None


def _find(objects: Sequence[m.ObjectTruth], object_id: Optional[str]) -> Optional[m.ObjectTruth]:
    if object_id is None:
        return None
    return next((o for o in objects if o.id == object_id), None)


def _xy(o: m.ObjectTruth) -> tuple[float, float]:
    return (o.pose.translation_m[0], o.pose.translation_m[1])


def in_container(objects: Sequence[m.ObjectTruth], o: m.ObjectTruth) -> bool:
    """Whether ``o`` rests in a container, directly or on something that does (a cycle in
    the truth ends the chain: at most as many links as objects)."""
    cur = o.resting_on
    for _ in range(len(objects)):
        support = _find(objects, cur)
        if support is None:
            return False
        if support.kind in CONTAINERS:
            return True
        cur = support.resting_on
    return False


def is_remaining(objects: Sequence[m.ObjectTruth], o: m.ObjectTruth) -> bool:
    """Whether ``o`` is still to be done by an `any_remaining` query."""
    return not o.held and not in_container(objects, o)


class OraclePlanner:
    """gam's `oracle` (``remembers``) or `amnesic` planner, from ``sim/truth``."""

    needs_instance_ids = True

    def __init__(self, env: Optional[PeerEnv] = None, *, world: Optional[WorldClient] = None) -> None:
        if world is None:
            if env is None:
                raise ValueError("OraclePlanner needs a PeerEnv or a world client")
            world = env.world()
        self.world = world
        option = (env.options.get("remembers", "true") if env is not None else "true").strip().lower()
        if option not in ("true", "false"):
            raise ValueError(f"remembers={option!r}: expected true or false")
        self.remembers = option == "true"
        self.name = "oracle" if self.remembers else "amnesic"
        self.episode: Optional[str] = None
        self.start: list[m.ObjectTruth] = []

    def begin(self, episode: str) -> None:
        """Remembers every object's truth at the episode's begin (after the start
        keyframe, before any event)."""
        self.episode = episode
        self.start = list(self.world.truth().objects)
        log.info("%s: episode %s begins with %d objects", self.name, episode, len(self.start))

    def _referent(self, q: m.TargetQuery) -> str:
        if q.referent is None:
            raise OracleError(f"planner `{self.name}`: query `{q.text}` has no referent")
        return q.referent

    def _covering_cup(self, q: m.TargetQuery, now: list[m.ObjectTruth], frame: m.Frame) -> Optional[m.PixelPoint]:
        block = self._referent(q)
        start = _find(self.start, block) if self.remembers else None
        cups = [o for o in now if o.kind == "cup" and not o.held]
        cup: Optional[m.ObjectTruth] = None
        if start is not None:
            px, py = _xy(start)
            near = []
            for c in cups:
                cx, cy = _xy(c)
                d = math.hypot(cx - px, cy - py)
                if d < 0.5 * c.size_m[0]:
                    near.append((d, c))
            if near:
                cup = min(near, key=lambda dc: dc[0])[1]  # the first of equally near ones
        else:
            visible = [c for c in cups if visible_point(frame, c.instance_id) is not None]
            if visible:
                cup = min(visible, key=lambda c: c.id)
        return visible_point(frame, cup.instance_id) if cup is not None else None

    def _point(self, q: m.TargetQuery, now: list[m.ObjectTruth], frame: m.Frame) -> Optional[m.PixelPoint]:
        if q.form == "object":
            o = _find(now, self._referent(q))
            return visible_point(frame, o.instance_id) if o is not None else None
        if q.form == "covering_cup":
            return self._covering_cup(q, now, frame)
        if q.form == "start_position":
            object_id = self._referent(q)
            o = _find(self.start if self.remembers else now, object_id)
            return project_xy(frame, _xy(o)) if o is not None else None
        if q.form == "any_remaining":
            for object_id in q.candidates:
                o = _find(now, object_id)
                if o is None or not is_remaining(now, o):
                    continue
                p = visible_point(frame, o.instance_id)
                if p is not None:
                    return p
            return None
        if q.form == "free_spot":
            return project_xy(frame, q.position_m) if q.position_m is not None else None
        raise OracleError(f"planner `{self.name}`: unknown query form `{q.form}`")

    def select(self, request: m.SelectRequest) -> m.SelectAnswer:
        frame = request.frame
        if frame.instance is None:
            raise OracleError(f"planner `{self.name}`: the frame has no instance ids")
        now = list(self.world.truth().objects)
        selections: list[m.Selection] = []
        raw: list[str] = []
        for q in request.queries:
            p = self._point(q, now, frame)
            if p is None:
                raw.append(f"{q.role}: none")
                selections.append(m.Selection(role=q.role, points=[], none=True))
            else:
                raw.append(f"{q.role}: ({p.x_px:.0f}, {p.y_px:.0f})")
                selections.append(m.Selection(role=q.role, points=[p], none=False))
        log.debug("%s %s frame %d: %s", self.name, self.episode, frame.header.seq, "; ".join(raw))
        return m.SelectAnswer(selections=selections, raw="; ".join(raw))
