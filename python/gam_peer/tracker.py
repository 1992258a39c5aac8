"""The tracker role (PROTOCOL.md "Tracker"): a tracker named ``<name>`` serves
``<ns>/tracker/<name>/reinit`` (``TrackerReinit`` -> ``TrackerAck``),
``<ns>/tracker/<name>/track`` (bulk ``TrackRequest`` -> ``TrackReply``) and
``<ns>/tracker/<name>/info`` (no payload -> ``TrackerInfo``), with the liveliness token
``<ns>/alive/tracker/<name>``. ``gam eval|serve skill --tracker zenoh=<name>`` sends it
every frame; the executor reinitialises it with the planner's points.

Two levels:

- :class:`TrackerServer` serves any object with ``info() -> TrackerInfo``,
  ``reinit(TrackerReinit) -> TrackerAck`` and ``track(TrackRequest) -> TrackReply``
  (the protocol's requests, already decoded). A method raises
  ``ProtocolError(code, message, field)`` to answer that error; anything else is
  answered ``internal``.
- :class:`TrackerService` is such an object built from a :class:`PointTracker` (a
  per-frame tracker: ``reinit(frame, points)``, ``update(frame) -> [TrackedPoint]``,
  ``points()``) and a :class:`~gam_peer.world.WorldClient`, with gam's rules: a reinit
  reads the world's latest frame of the named camera (with instance ids when the tracker
  needs them), which must be the frame ``seq`` names; a track request reinitialises
  first unless ``keep_seq`` names the frame of the last reinit with the same roles, then
  follows the tracks into the frame unless it is the frame of the last reinit.

:class:`TrackerClient` asks a tracker (Rust ``gam serve tracker``, the skill's embedded
tracker, or a :class:`TrackerServer`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Optional, Protocol, Union, runtime_checkable

import numpy as np
import zenoh

from . import codec
from ._schema import WireMessage, decode_object, wire
from .bus import InternalError, RequestLoop, payload_of, query, withdraw
from .codec import PROTOCOL_VERSION
from .errors import ErrorCode, ProtocolError
from .keys import DEFAULT_CAMERA, DEFAULT_NAMESPACE, KeySpace, valid_chunk
from .messages import Frame, FrameHeader, PixelPoint, RobotState, decode, encode
from .session import wait_alive
from .world import WorldClient, _reply

__all__ = [
    "ROLES",
    "FrameRef",
    "LabelledPoint",
    "TrackerReinit",
    "TrackerAck",
    "TrackedPoint",
    "TrackReinit",
    "TrackRequestHeader",
    "TrackRequest",
    "TrackReply",
    "TrackerInfo",
    "Tracker",
    "PointTracker",
    "PointTrackerError",
    "NotInitialisedError",
    "PointOutsideFrameError",
    "BadFrameError",
    "TrackerService",
    "TrackerServer",
    "TrackerClient",
    "roles_of",
    "check_points_inside",
    "DEFAULT_TRACKER_TIMEOUT_S",
]

log = logging.getLogger(__name__)

#: The target roles, in slot order.
ROLES: tuple[str, ...] = ("object", "destination")

#: How long a tracker request waits for its reply (gam's skill waits 10 s).
DEFAULT_TRACKER_TIMEOUT_S = 10.0

_BAD = ErrorCode.BAD_REQUEST.value


# ---------------------------------------------------------------------------------------
# Messages


@dataclass(kw_only=True)
class FrameRef(WireMessage):
    """Which frame pixels belong to: the camera and, when known, the frame's ``seq``."""

    camera: str
    seq: Optional[int] = wire(default=None, uint=64)


@dataclass(kw_only=True)
class LabelledPoint(WireMessage):
    """A point given to a tracker, labelled with its target role (several may share one)."""

    label: str
    point: PixelPoint

    @classmethod
    def at(cls, label: str, x_px: float, y_px: float) -> "LabelledPoint":
        return cls(label=label, point=PixelPoint(x_px=float(x_px), y_px=float(y_px)))


@dataclass(kw_only=True)
class TrackerReinit(WireMessage):
    """``tracker/<name>/reinit``: replace all tracks with ``points`` on the world's latest
    frame of ``frame.camera`` (which must be frame ``frame.seq`` when given)."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    frame: FrameRef
    points: list[LabelledPoint]


@dataclass(kw_only=True)
class TrackerAck(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    tracker: str
    points: int = wire(uint=64)
    frame_seq: int = wire(uint=64)


@dataclass(kw_only=True)
class TrackedPoint(WireMessage):
    """A track on the tracker's latest frame; when not ``visible``, ``point`` is where it
    was last seen. ``error`` is the tracker's residual (finite; its unit is the
    tracker's)."""

    label: str
    point: PixelPoint
    visible: bool
    error: float


@dataclass(kw_only=True)
class TrackReinit(WireMessage):
    """The ``reinit`` of a track request: replace the tracks with ``points`` on the
    request's frame, unless they were initialised on frame ``keep_seq`` with the same
    roles."""

    points: list[LabelledPoint]
    keep_seq: Optional[int] = wire(default=None, uint=64, omit="none")


@dataclass(kw_only=True)
class TrackRequestHeader(WireMessage):
    """The header of a track request (the frame's arrays travel as blobs ``frame.*``)."""

    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    frame: FrameHeader
    state: Optional[RobotState] = wire(default=None, omit="none")
    reinit: Optional[TrackReinit] = wire(default=None, omit="none")


def _frame_from_blobs(arrays: dict[str, np.ndarray], header: FrameHeader, prefix: str) -> Frame:
    h, w = header.intrinsics.height_px, header.intrinsics.width_px
    rgb = codec.require_blob(arrays, f"{prefix}.rgb", "u8", (h, w, 3))
    depth = codec.require_blob(arrays, f"{prefix}.depth", "f32", (h, w))
    inst = codec.require_blob(arrays, f"{prefix}.instance", "u16", (h, w), optional=True)
    assert rgb is not None and depth is not None
    return Frame(header=header, rgb=rgb, depth=depth, instance=inst)


@dataclass
class TrackRequest:
    """A track request with its frame: follow the tracks into ``frame`` (``state``: the
    robot's state on it; ``reinit``: reinitialise on it first)."""

    frame: Frame
    state: Optional[RobotState] = None
    reinit: Optional[TrackReinit] = None
    v: int = PROTOCOL_VERSION

    def header(self) -> TrackRequestHeader:
        return TrackRequestHeader(v=self.v, frame=self.frame.header, state=self.state, reinit=self.reinit)

    def encode(self, *, instance: bool = True) -> bytes:
        """The bulk request: blobs ``frame.rgb``, ``frame.depth`` (and ``frame.instance``
        when ``instance`` and the frame has them)."""
        return codec.encode_bulk(self.header().to_json(), self.frame.blobs("frame", instance=instance))

    @classmethod
    def decode(cls, data: Union[bytes, bytearray, memoryview]) -> "TrackRequest":
        """A track request from its bulk encoding; a bad header field or blob is named
        (``reinit.points[0].point.x_px``, ``blobs.frame.depth``)."""
        header_obj, arrays = codec.decode_bulk(data)
        h = decode_object(TrackRequestHeader, header_obj)
        return cls(frame=_frame_from_blobs(arrays, h.frame, "frame"), state=h.state, reinit=h.reinit, v=h.v)


@dataclass(kw_only=True)
class TrackReply(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    tracker: str
    frame_seq: int = wire(uint=64)
    reinitialised: bool
    points: list[TrackedPoint]

    def visible(self, label: Optional[str] = None) -> list[TrackedPoint]:
        """The visible points (of role ``label`` when given)."""
        return [p for p in self.points if p.visible and (label is None or p.label == label)]


@dataclass(kw_only=True)
class TrackerInfo(WireMessage):
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    tracker: str
    needs_instance_ids: bool = False


# ---------------------------------------------------------------------------------------
# What is served


@runtime_checkable
class Tracker(Protocol):
    """What :class:`TrackerServer` serves: the protocol's three requests."""

    def info(self) -> TrackerInfo: ...

    def reinit(self, request: TrackerReinit) -> TrackerAck: ...

    def track(self, request: TrackRequest) -> TrackReply: ...


class PointTrackerError(Exception):
    """A per-frame tracker's failure; the tracker keeps its previous tracks."""


class NotInitialisedError(PointTrackerError):
    """``update`` before any ``reinit`` (answered ``invalid-state``)."""


class PointOutsideFrameError(PointTrackerError):
    """A reinit point off the frame or not finite (``bad-request``, ``points`` /
    ``reinit.points``)."""


class BadFrameError(PointTrackerError):
    """A frame the tracker cannot use: another size than the tracks' frame, no instance
    ids for a tracker that needs them (``bad-request``, ``frame``)."""


@runtime_checkable
class PointTracker(Protocol):
    """A per-frame tracker (as gam's Rust ``Tracker`` trait). ``name`` and
    ``needs_instance_ids`` are optional attributes (defaults: the served name, False);
    ``set_state(state)`` (optional) is given the robot state of the next frame."""

    def reinit(self, frame: Frame, points: list[LabelledPoint]) -> None: ...

    def update(self, frame: Frame) -> list[TrackedPoint]: ...

    def points(self) -> list[TrackedPoint]: ...


def roles_of(points: Sequence[LabelledPoint]) -> list[str]:
    """The roles among ``points``, in slot order (object, destination)."""
    return [r for r in ROLES if any(p.label == r for p in points)]


def _inside(p: PixelPoint, width_px: int, height_px: int) -> bool:
    x, y = p.x_px, p.y_px
    return -0.5 <= x < width_px - 0.5 and -0.5 <= y < height_px - 0.5


def check_points_inside(points: Sequence[LabelledPoint], width_px: int, height_px: int) -> None:
    """Refuses the first point that is not on a ``width_px`` x ``height_px`` frame
    (pixel-centre convention: x in [-0.5, w - 0.5))."""
    for p in points:
        if not _inside(p.point, width_px, height_px):
            raise PointOutsideFrameError(
                f"point {p.label!r} at ({p.point.x_px}, {p.point.y_px}) px is outside the {width_px}x{height_px} frame"
            )


class TrackerService:
    """The protocol's rules around a :class:`PointTracker` (gam's ``TrackerSlot`` and
    ``SlotBackend``): ``reinit`` reads the world's latest frame, ``track`` works on the
    frame it is sent. Serve it with :class:`TrackerServer`."""

    def __init__(self, tracker: Any, world: Optional[WorldClient], name: Optional[str] = None) -> None:
        for m in ("reinit", "update", "points"):
            if not callable(getattr(tracker, m, None)):
                raise TypeError(f"{type(tracker).__name__} has no {m}() method")
        self.tracker = tracker
        self.world = world
        own = getattr(tracker, "name", None)
        self.name = name if name is not None else (own if isinstance(own, str) and own else type(tracker).__name__)
        #: The frame seq and roles of the last reinit.
        self.last_reinit: Optional[tuple[int, list[str]]] = None

    @property
    def needs_instance_ids(self) -> bool:
        value = getattr(self.tracker, "needs_instance_ids", False)
        return bool(value() if callable(value) else value)

    def info(self) -> TrackerInfo:
        return TrackerInfo(tracker=self.name, needs_instance_ids=self.needs_instance_ids)

    def _set_state(self, state: Optional[RobotState]) -> None:
        setter = getattr(self.tracker, "set_state", None)
        if callable(setter):
            setter(state)

    def _reinit_on(self, frame: Frame, points: list[LabelledPoint], field: str) -> None:
        h, w = frame.header.intrinsics.height_px, frame.header.intrinsics.width_px
        try:
            check_points_inside(points, w, h)
            self.tracker.reinit(frame, list(points))
        except PointOutsideFrameError as e:
            raise ProtocolError(_BAD, f"tracker reinit: {e}", field) from None
        except PointTrackerError as e:
            # As gam's tracker service: on `reinit` any failure is about the points
            # (e.g. the sim-truth tracker without instance ids); in a track request a
            # frame it cannot use is named `frame`.
            raise ProtocolError(_BAD, f"tracker reinit: {e}", field if field == "points" else "frame") from None
        self.last_reinit = (frame.header.seq, roles_of(points))

    def reinit(self, request: TrackerReinit) -> TrackerAck:
        if self.world is None:
            raise InternalError("this tracker has no world to read the latest frame from")
        try:
            frame = self.world.frame(instance=self.needs_instance_ids)
        except Exception as e:
            raise InternalError(f"reading the frame: {e}") from None
        if frame.header.camera != request.frame.camera:
            raise ProtocolError(
                _BAD,
                f"unknown frame: camera `{request.frame.camera}` (this tracker sees `{frame.header.camera}`)",
                "frame.camera",
            )
        if request.frame.seq is not None and request.frame.seq != frame.header.seq:
            raise ProtocolError(
                ErrorCode.INVALID_STATE.value,
                f"frame {request.frame.seq} is not the latest frame ({frame.header.seq})",
                "frame.seq",
            )
        state: Optional[RobotState] = None
        if callable(getattr(self.tracker, "set_state", None)):
            try:
                state = self.world.state()
            except Exception as e:
                raise InternalError(f"reading the robot state: {e}") from None
        self._set_state(state)
        self._reinit_on(frame, request.points, "points")
        return TrackerAck(tracker=self.name, points=len(request.points), frame_seq=frame.header.seq)

    def track(self, request: TrackRequest) -> TrackReply:
        frame = request.frame
        reinitialised = False
        r = request.reinit
        if r is not None:
            roles = roles_of(r.points)
            keep = self.last_reinit is not None and r.keep_seq is not None and self.last_reinit == (r.keep_seq, roles)
            if not keep:
                self._set_state(request.state)
                self._reinit_on(frame, r.points, "reinit.points")
                reinitialised = True
        if self.last_reinit is not None and self.last_reinit[0] == frame.header.seq:
            points = self.tracker.points()
        else:
            self._set_state(request.state)
            try:
                points = self.tracker.update(frame)
            except NotInitialisedError as e:
                raise ProtocolError(ErrorCode.INVALID_STATE.value, f"tracker update: {e}") from None
            except PointTrackerError as e:
                raise ProtocolError(_BAD, f"tracker update: {e}", "frame") from None
        return TrackReply(tracker=self.name, frame_seq=frame.header.seq, reinitialised=reinitialised, points=points)


class TrackerServer:
    """Serves ``tracker`` (a :class:`Tracker`, or a :class:`PointTracker`, which is then
    wrapped in a :class:`TrackerService` without a world: its reinit requests are
    answered ``internal``) under ``<ns>/tracker/<name>`` on ``session``, one request at a
    time, with the token ``<ns>/alive/tracker/<name>``."""

    def __init__(
        self,
        tracker: Any,
        session: zenoh.Session,
        keys: Union[KeySpace, str] = DEFAULT_NAMESPACE,
        name: Optional[str] = None,
    ) -> None:
        if not all(callable(getattr(tracker, m, None)) for m in ("info", "reinit", "track")):
            if all(callable(getattr(tracker, m, None)) for m in ("reinit", "update", "points")):
                tracker = TrackerService(tracker, None, name)
            else:
                raise TypeError(f"{type(tracker).__name__} has neither info/reinit/track nor reinit/update/points")
        self.tracker = tracker
        self.session = session
        self.keys = keys if isinstance(keys, KeySpace) else KeySpace(keys)
        served = name if name is not None else self.tracker.info().tracker
        if not valid_chunk(served):
            raise ValueError(f"`{served}` is not a tracker name (one key chunk: no `/`, wildcards or spaces)")
        self.name = served
        self._loop: Optional[RequestLoop] = None
        self._token: Any = None

    @property
    def alive_key(self) -> str:
        """``<ns>/alive/tracker/<name>``."""
        return self.keys.alive(f"tracker/{self.name}")

    def start(self) -> "TrackerServer":
        if self._loop is not None:
            raise RuntimeError("this tracker is already serving")
        loop = RequestLoop(f"tracker {self.name}", self._handle)
        loop.declare(self.session, "reinit", self.keys.tracker_reinit(self.name))
        loop.declare(self.session, "track", self.keys.tracker_track(self.name))
        loop.declare(self.session, "info", self.keys.tracker_info(self.name))
        loop.start()
        self._loop = loop
        self._token = self.session.liveliness().declare_token(self.alive_key)
        log.info("tracker `%s` served under `%s`", self.name, self.keys.namespace)
        return self

    def stop(self) -> None:
        withdraw(self._token, self._loop)
        self._token = None
        self._loop = None

    def __enter__(self) -> "TrackerServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _handle(self, kind: str, q: zenoh.Query) -> bytes:
        return self.answer(kind, payload_of(q))

    def answer(self, kind: str, payload: bytes) -> bytes:
        """The reply to one request of ``kind`` (``reinit``, ``track``, ``info``)."""
        if kind == "info":
            info = self.tracker.info()
            if not isinstance(info, TrackerInfo):
                raise InternalError(f"info() returned {type(info).__name__}, not TrackerInfo")
            return encode(info)
        if kind == "reinit":
            req = decode(TrackerReinit, payload)
            ack = self.tracker.reinit(req)
            if not isinstance(ack, TrackerAck):
                raise InternalError(f"reinit() returned {type(ack).__name__}, not TrackerAck")
            return encode(ack)
        if kind == "track":
            if not payload:
                raise ProtocolError(_BAD, "an empty payload: expected a bulk TrackRequest", "v")
            request = TrackRequest.decode(payload)
            reply = self.tracker.track(request)
            if not isinstance(reply, TrackReply):
                raise InternalError(f"track() returned {type(reply).__name__}, not TrackReply")
            try:
                return encode(reply)
            except ProtocolError as e:
                raise InternalError(f"track() returned a reply that does not encode: {e}") from None
        raise ProtocolError(_BAD, f"unknown tracker request `{kind}`")


class TrackerClient:
    """Asks the tracker ``name`` under ``keys`` (``gam serve tracker``, the skill's
    embedded tracker, a :class:`TrackerServer`)."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Union[KeySpace, str] = DEFAULT_NAMESPACE,
        name: str = "segment",
        *,
        timeout_s: float = DEFAULT_TRACKER_TIMEOUT_S,
    ) -> None:
        self.session = session
        self.keys = keys if isinstance(keys, KeySpace) else KeySpace(keys)
        self.name = name
        self.timeout_s = timeout_s

    def wait_alive(self, timeout_s: float = 30.0) -> None:
        """Waits for ``<ns>/alive/tracker/<name>``."""
        wait_alive(self.session, self.keys.alive(f"tracker/{self.name}"), timeout_s)

    def info(self) -> TrackerInfo:
        key = self.keys.tracker_info(self.name)
        return _reply(key, query(self.session, key, None, self.timeout_s), lambda b: decode(TrackerInfo, b))

    def reinit(
        self, points: Sequence[LabelledPoint], seq: Optional[int] = None, camera: str = DEFAULT_CAMERA
    ) -> TrackerAck:
        """Replaces the tracks with ``points`` on the world's latest frame of ``camera``
        (which must be frame ``seq`` when given)."""
        key = self.keys.tracker_reinit(self.name)
        req = TrackerReinit(frame=FrameRef(camera=camera, seq=seq), points=list(points))
        return _reply(key, query(self.session, key, encode(req), self.timeout_s), lambda b: decode(TrackerAck, b))

    def track(
        self,
        frame: Frame,
        state: Optional[RobotState] = None,
        reinit: Optional[TrackReinit] = None,
        *,
        instance: bool = True,
    ) -> TrackReply:
        """Follows the tracks into ``frame`` (its instance ids sent when it has them and
        ``instance``); ``reinit`` reinitialises on it first."""
        key = self.keys.tracker_track(self.name)
        payload = TrackRequest(frame=frame, state=state, reinit=reinit).encode(instance=instance)
        return _reply(key, query(self.session, key, payload, self.timeout_s), lambda b: decode(TrackReply, b))
