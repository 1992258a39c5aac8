"""The remote grounder role (PROTOCOL.md "Grounder (WildDet3D style)"): a grounder
serves one key (``gam eval --grounder remote=<key>``, e.g. ``<ns>/grounder/wd3d/detect``).

Request (bulk): header ``{"v", "intrinsics", "prompts": [{"text", "box", "points"}]}``
with blob ``rgb`` (u8 [h, w, 3]) and, optionally, ``depth`` (f32 [h, w], metres; gam's
skill does not send it). Each prompt may carry a text, a box ``[x0, y0, x1, y1]`` and
points ``[x, y, 1 | 0]`` (1 on the object, 0 background), original pixels.

Reply (bulk): ``{"v", "boxes": [[x0, y0, x1, y1]], "boxes3d": [[cx, cy, cz, w, h, l,
qw, qx, qy, qz]], "scores": [s]}``, one row per prompt in order; ``boxes3d`` in the
**camera** frame (metres, OpenCV axes), sizes the full extents along the box's own x, y,
z; a score <= 0 means not found. Optional blob ``depth`` (f32 [h, w]): the predicted
depth map (without it the skill uses the frame's depth).

A grounder is any object with ``ground(request: GrounderRequest) -> GrounderReply`` (or
a list of :class:`Detection` / None, one per prompt); :class:`GrounderServer` serves it,
:class:`GrounderClient` asks one.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Optional, Union

import numpy as np
import zenoh

from . import codec
from ._schema import WireMessage, decode_object, wire
from .bus import InternalError, RequestLoop, payload_of, query
from .codec import PROTOCOL_VERSION, index_path, join_path
from .errors import ErrorCode, ProtocolError
from .messages import Intrinsics, OrientedBox3, Pose

__all__ = [
    "GrounderPrompt",
    "GrounderRequestHeader",
    "GrounderRequest",
    "GrounderReplyHeader",
    "GrounderReply",
    "Detection",
    "box_base_to_camera",
    "GrounderServer",
    "GrounderClient",
    "DEFAULT_GROUNDER_TIMEOUT_S",
]

log = logging.getLogger(__name__)

#: How long a grounder request waits (gam's remote grounder waits 10 s).
DEFAULT_GROUNDER_TIMEOUT_S = 10.0

_BAD = ErrorCode.BAD_REQUEST.value


def _check_rows(rows: Sequence[Sequence[float]], n: int, path: str) -> None:
    for i, r in enumerate(rows):
        if len(r) != n:
            raise ProtocolError(_BAD, f"invalid length {len(r)}, expected an array of length {n}", index_path(path, i))


@dataclass(kw_only=True)
class GrounderPrompt(WireMessage):
    """One prompt: a text, a box ``[x0, y0, x1, y1]`` and/or points ``[x, y, 1 | 0]``."""

    text: Optional[str] = wire(default=None, omit="none")
    box: Optional[list[float]] = wire(default=None, length=4, omit="none")
    points: list[list[float]] = wire(default_factory=list)

    def positive_points(self) -> list[tuple[float, float]]:
        """The points on the object (label 1)."""
        return [(p[0], p[1]) for p in self.points if p[2] > 0.5]

    def check(self, path: str) -> None:
        _check_rows(self.points, 3, join_path(path, "points"))
        for j, p in enumerate(self.points):
            if p[2] not in (0.0, 1.0):
                raise ProtocolError(
                    _BAD,
                    f"point label {p[2]!r}: expected 1 (on the object) or 0 (background)",
                    index_path(join_path(path, "points"), j) + "[2]",
                )
        if self.box is not None and not (self.box[0] <= self.box[2] and self.box[1] <= self.box[3]):
            raise ProtocolError(_BAD, f"box {self.box}: expected x0 <= x1 and y0 <= y1", join_path(path, "box"))


@dataclass(kw_only=True)
class GrounderRequestHeader(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    intrinsics: Intrinsics
    prompts: list[GrounderPrompt]


@dataclass
class GrounderRequest:
    """A grounder request with its image (``rgb`` u8 [h, w, 3]) and optional ``depth``
    (f32 [h, w], metres)."""

    intrinsics: Intrinsics
    prompts: list[GrounderPrompt]
    rgb: np.ndarray
    depth: Optional[np.ndarray] = None
    v: int = PROTOCOL_VERSION

    def header(self) -> GrounderRequestHeader:
        return GrounderRequestHeader(v=self.v, intrinsics=self.intrinsics, prompts=self.prompts)

    def encode(self) -> bytes:
        blobs: list[tuple[str, np.ndarray]] = [("rgb", self.rgb)]
        if self.depth is not None:
            blobs.append(("depth", self.depth))
        return codec.encode_bulk(self.header().to_json(), blobs)

    @classmethod
    def decode(cls, data: Union[bytes, bytearray, memoryview]) -> "GrounderRequest":
        """A request from its bulk encoding; a bad field or blob is named
        (``prompts[0].points[1]``, ``blobs.rgb``)."""
        header_obj, arrays = codec.decode_bulk(data)
        h = decode_object(GrounderRequestHeader, header_obj)
        for i, p in enumerate(h.prompts):
            p.check(index_path("prompts", i))
        hh, ww = h.intrinsics.height_px, h.intrinsics.width_px
        rgb = codec.require_blob(arrays, "rgb", "u8", (hh, ww, 3))
        depth = codec.require_blob(arrays, "depth", "f32", (hh, ww), optional=True)
        assert rgb is not None
        return cls(intrinsics=h.intrinsics, prompts=h.prompts, rgb=rgb, depth=depth, v=h.v)


@dataclass(kw_only=True)
class GrounderReplyHeader(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    boxes: list[list[float]]
    boxes3d: list[list[float]]
    scores: list[float]


@dataclass
class Detection:
    """What a grounder found for one prompt: the 2D box (pixels, ``[x0, y0, x1, y1]``),
    the 3D box in the **camera** frame and the score (> 0)."""

    box_2d: list[float]
    box_camera: OrientedBox3
    score: float = 1.0


@dataclass
class GrounderReply:
    """One row per prompt (``scores[i] <= 0``: not found) and the optional predicted
    ``depth`` (f32 [h, w])."""

    boxes: list[list[float]]
    boxes3d: list[list[float]]
    scores: list[float]
    depth: Optional[np.ndarray] = None
    v: int = PROTOCOL_VERSION

    @classmethod
    def of(cls, detections: Sequence[Optional[Detection]], depth: Optional[np.ndarray] = None) -> "GrounderReply":
        """The reply for ``detections`` (None: not found, a zero row with score 0)."""
        boxes, boxes3d, scores = [], [], []
        for d in detections:
            if d is None:
                boxes.append([0.0] * 4)
                boxes3d.append([0.0] * 6 + [1.0, 0.0, 0.0, 0.0])
                scores.append(0.0)
            else:
                b = d.box_camera
                boxes.append([float(x) for x in d.box_2d])
                boxes3d.append([*map(float, b.center_m), *map(float, b.extents_m), *map(float, b.rotation_wxyz)])
                scores.append(float(d.score))
        return cls(boxes=boxes, boxes3d=boxes3d, scores=scores, depth=depth)

    def __len__(self) -> int:
        return len(self.scores)

    def detections(self) -> list[Optional[Detection]]:
        """Per prompt, what was found (None where the score is <= 0)."""
        out: list[Optional[Detection]] = []
        for b, b3, s in zip(self.boxes, self.boxes3d, self.scores, strict=True):
            if not s > 0:
                out.append(None)
                continue
            box = OrientedBox3(center_m=list(b3[0:3]), extents_m=list(b3[3:6]), rotation_wxyz=list(b3[6:10]))
            out.append(Detection(box_2d=list(b), box_camera=box, score=s))
        return out

    def header(self) -> GrounderReplyHeader:
        return GrounderReplyHeader(v=self.v, boxes=self.boxes, boxes3d=self.boxes3d, scores=self.scores)

    def check(self, prompts: Optional[int] = None) -> None:
        """Refuses rows of the wrong width, or (with ``prompts``) not one row per prompt."""
        _check_rows(self.boxes, 4, "boxes")
        _check_rows(self.boxes3d, 10, "boxes3d")
        n = len(self.scores)
        if len(self.boxes) != n or len(self.boxes3d) != n or (prompts is not None and n != prompts):
            want = f"{prompts} rows (one per prompt)" if prompts is not None else "as many rows in each"
            raise ProtocolError(
                _BAD,
                f"expected {want}, got boxes {len(self.boxes)}, boxes3d {len(self.boxes3d)}, scores {n}",
                "scores",
            )

    def encode(self) -> bytes:
        self.check()
        blobs = [("depth", self.depth)] if self.depth is not None else []
        return codec.encode_bulk(self.header().to_json(), blobs)

    @classmethod
    def decode(cls, data: Union[bytes, bytearray, memoryview]) -> "GrounderReply":
        header_obj, arrays = codec.decode_bulk(data)
        h = decode_object(GrounderReplyHeader, header_obj)
        depth = arrays.get("depth")
        if depth is not None and (depth.dtype != codec.DTYPES["f32"] or depth.ndim != 2):
            raise ProtocolError(
                _BAD, f"blob `depth`: expected f32 [h, w], got {depth.dtype} {list(depth.shape)}", "blobs.depth"
            )
        reply = cls(boxes=h.boxes, boxes3d=h.boxes3d, scores=h.scores, depth=depth, v=h.v)
        reply.check()
        return reply


def box_base_to_camera(box_base: OrientedBox3, T_base_camera: Pose) -> OrientedBox3:
    """A base-frame box in camera coordinates (what a grounder reply carries)."""
    m = T_base_camera.matrix()
    r = m[:3, :3].T
    center = r @ (np.asarray(box_base.center_m, dtype=float) - m[:3, 3])
    q_bc = _quat_conj(_normalise(T_base_camera.rotation_wxyz))
    q = _quat_mul(q_bc, _normalise(box_base.rotation_wxyz))
    if q[0] < 0:
        q = [-x for x in q]
    return OrientedBox3(center_m=[float(x) for x in center], extents_m=list(box_base.extents_m), rotation_wxyz=q)


def _normalise(q: Sequence[float]) -> list[float]:
    n = math.sqrt(sum(x * x for x in q))
    return [float(x) / n for x in q]


def _quat_conj(q: Sequence[float]) -> list[float]:
    return [q[0], -q[1], -q[2], -q[3]]


def _quat_mul(a: Sequence[float], b: Sequence[float]) -> list[float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


class GrounderServer:
    """Serves ``grounder`` on ``key``, one request at a time; a bad request gets an error
    reply naming the field and the server goes on."""

    def __init__(self, grounder: Any, session: zenoh.Session, key: str) -> None:
        if not callable(getattr(grounder, "ground", None)):
            raise TypeError(f"{type(grounder).__name__} has no ground(request) method")
        if not key or any(c in key for c in "*$?#") or any(not part for part in key.split("/")):
            raise ValueError(f"`{key}` is not a grounder key (no wildcards, no empty chunks)")
        self.grounder = grounder
        self.session = session
        self.key = key
        self._loop: Optional[RequestLoop] = None

    def start(self) -> "GrounderServer":
        if self._loop is not None:
            raise RuntimeError("this grounder is already serving")
        loop = RequestLoop(f"grounder {self.key}", self._handle)
        loop.declare(self.session, "ground", self.key)
        loop.start()
        self._loop = loop
        log.info("grounder served on `%s`", self.key)
        return self

    def stop(self) -> None:
        if self._loop is not None:
            self._loop.stop()
            self._loop = None

    def __enter__(self) -> "GrounderServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _handle(self, kind: str, q: zenoh.Query) -> bytes:
        return self.answer(payload_of(q))

    def answer(self, payload: bytes) -> bytes:
        """The reply to one request (raises what is answered as an error reply)."""
        if not payload:
            raise ProtocolError(_BAD, "an empty payload: expected a bulk GrounderRequest", "v")
        request = GrounderRequest.decode(payload)
        out = self.grounder.ground(request)
        if isinstance(out, (list, tuple)):
            out = GrounderReply.of(out)
        if not isinstance(out, GrounderReply):
            raise InternalError(f"ground() returned {type(out).__name__}, not GrounderReply")
        try:
            out.check(len(request.prompts))
            if out.depth is not None:
                shape = (request.intrinsics.height_px, request.intrinsics.width_px)
                if tuple(np.shape(out.depth)) != shape:
                    raise ProtocolError(_BAD, f"depth {list(np.shape(out.depth))}, expected {list(shape)}", "depth")
            return out.encode()
        except ProtocolError as e:
            raise InternalError(f"ground() returned a reply that does not encode: {e}") from None


class GrounderClient:
    """Asks the grounder served on ``key``."""

    def __init__(self, session: zenoh.Session, key: str, *, timeout_s: float = DEFAULT_GROUNDER_TIMEOUT_S) -> None:
        self.session = session
        self.key = key
        self.timeout_s = timeout_s

    def ground(
        self,
        rgb: np.ndarray,
        intrinsics: Intrinsics,
        prompts: Sequence[GrounderPrompt],
        depth: Optional[np.ndarray] = None,
    ) -> GrounderReply:
        """Grounds ``prompts`` on the image; the reply has one row per prompt."""
        request = GrounderRequest(intrinsics=intrinsics, prompts=list(prompts), rgb=rgb, depth=depth)
        return self.request(request)

    def request(self, request: GrounderRequest) -> GrounderReply:
        data = query(self.session, self.key, request.encode(), self.timeout_s)
        try:
            reply = GrounderReply.decode(data)
            reply.check(len(request.prompts))
        except ProtocolError as e:
            raise ProtocolError(
                e.code, f"`{self.key}` answered with an undecodable reply: {e.message}", e.field
            ) from None
        return reply
