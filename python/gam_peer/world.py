"""The world role (PROTOCOL.md "Key expressions", "Messages", "Timing").

- :class:`WorldClient` asks a world (``gam serve world``, a robot bridge, a
  :class:`WorldServer`) for its info, state and frames, executes action chunks and, on a
  simulator, resets scenes, performs events and reads the truth. Error replies raise
  :class:`~gam_peer.errors.RemoteError` with the peer's code, message and field.
- :class:`WorldServer` is the base class a robot bridge (or a simulator in Python)
  fills in; it serves the world's keys with the protocol's rules.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any, ClassVar, Optional, TypeVar, Union

import zenoh

from . import codec
from .bus import InternalError, RequestLoop, payload_of, query
from .errors import ErrorCode, ProtocolError
from .keys import DEFAULT_CAMERA, DEFAULT_NAMESPACE, KeySpace
from .messages import (
    OPTIONAL_KEYS,
    ActionTarget,
    CoverBlocks,
    EventRequest,
    ExecuteReply,
    ExecuteRequest,
    Frame,
    MoveObjects,
    Predicate,
    ResetRequest,
    RobotInfo,
    RobotState,
    SceneSpec,
    SimEvent,
    SimInfo,
    TruthReply,
    TruthRequest,
    WorldReply,
    decode,
    encode,
)
from .session import wait_alive

__all__ = [
    "WorldClient",
    "WorldServer",
    "check_chunk_limits",
    "event_duration_s",
    "EVENT_S_PER_OBJECT",
    "DEFAULT_TIMEOUT_S",
    "INFO_TIMEOUT_S",
]

log = logging.getLogger(__name__)

T = TypeVar("T")

#: How long a request waits for its reply (``robot/execute`` included, unless
#: ``robot/info.execute_timeout_s`` says longer).
DEFAULT_TIMEOUT_S = 10.0
#: How long gam's clients wait for ``robot/info`` at start.
INFO_TIMEOUT_S = 2.0


def _keys(keys: Union[KeySpace, str]) -> KeySpace:
    return keys if isinstance(keys, KeySpace) else KeySpace(keys)


def _reply(key: str, data: bytes, decoder: Callable[[bytes], T]) -> T:
    try:
        return decoder(data)
    except ProtocolError as e:
        raise ProtocolError(e.code, f"`{key}` answered with an undecodable message: {e.message}", e.field) from None


class WorldClient:
    """A client of the world under ``keys`` on ``session``: each call sends one query and
    waits ``timeout_s`` for its reply (NoReplyError); an error reply raises RemoteError."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Union[KeySpace, str] = DEFAULT_NAMESPACE,
        camera: str = DEFAULT_CAMERA,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        execute_timeout_s: Optional[float] = None,
        controller: Optional[str] = None,
    ) -> None:
        self.session = session
        self.keys = _keys(keys)
        self.camera = camera
        self.timeout_s = timeout_s
        self.execute_timeout_s = execute_timeout_s
        self.controller = controller

    def declare_controller(self) -> zenoh.LivelinessToken:
        """Declares the liveliness token ``<ns>/alive/controller/<controller>/<zid>`` that
        holds the world's lease for this client's executes; undeclare it (or close the
        session) to end the lease."""
        if self.controller is None:
            raise ValueError("an anonymous client (controller=None) holds no lease")
        key = f"{self.keys.alive_controller(self.controller)}/{self.session.info.zid()}"
        return self.session.liveliness().declare_token(key)

    def use_info(self, info: RobotInfo) -> "WorldClient":
        """Looks through the world's first camera and waits for execute replies as long as
        ``info.execute_timeout_s`` says (never less than the default timeout)."""
        self.camera = info.camera_name()
        if info.execute_timeout_s is not None:
            self.execute_timeout_s = max(self.timeout_s, info.execute_timeout_s)
        return self

    def wait_alive(self, timeout_s: float = 30.0) -> None:
        """Waits for the world's liveliness token ``<ns>/alive/world``."""
        wait_alive(self.session, self.keys.alive("world"), timeout_s)

    def request(self, selector: str, payload: Optional[bytes] = None, timeout_s: Optional[float] = None) -> bytes:
        """One raw query: the reply's payload."""
        return query(self.session, selector, payload, self.timeout_s if timeout_s is None else timeout_s)

    def info(self, timeout_s: Optional[float] = None) -> RobotInfo:
        """``robot/info``: what the world is."""
        key = self.keys.robot_info()
        return _reply(key, self.request(key, None, timeout_s), lambda b: decode(RobotInfo, b))

    def state(self) -> RobotState:
        """``robot/state``: the current joint state."""
        key = self.keys.robot_state()
        return _reply(key, self.request(key), lambda b: decode(RobotState, b))

    def frame(self, instance: bool = False) -> Frame:
        """The camera's latest frame; ``instance`` asks a simulator for instance ids too."""
        key = self.keys.camera_frame(self.camera)
        selector = f"{key}?instance=true" if instance else key
        return _reply(key, self.request(selector), Frame.decode)

    def execute(self, targets: Sequence[ActionTarget]) -> ExecuteReply:
        """``robot/execute``: runs a chunk, one target per control period, and returns the
        state after it (``safety-rejected`` when the filter refuses it)."""
        key = self.keys.robot_execute()
        payload = encode(ExecuteRequest(targets=list(targets), controller=self.controller))
        timeout = self.execute_timeout_s if self.execute_timeout_s is not None else self.timeout_s
        return _reply(key, self.request(key, payload, timeout), lambda b: decode(ExecuteReply, b))

    def reset(self, scene: SceneSpec, seed: int = 0) -> WorldReply:
        """``sim/reset``: builds ``scene`` (simulator only)."""
        key = self.keys.sim_reset()
        payload = encode(ResetRequest(scene=scene, seed=seed))
        return _reply(key, self.request(key, payload), lambda b: decode(WorldReply, b))

    def event(self, event: SimEvent) -> WorldReply:
        """``sim/event``: a scripted human event (simulator only)."""
        key = self.keys.sim_event()
        payload = encode(EventRequest(event=event))
        return _reply(key, self.request(key, payload), lambda b: decode(WorldReply, b))

    def truth(self, predicates: Sequence[Predicate] = ()) -> TruthReply:
        """``sim/truth``: every object's pose and the values of ``predicates``."""
        key = self.keys.sim_truth()
        payload = encode(TruthRequest(predicates=list(predicates)))
        return _reply(key, self.request(key, payload), lambda b: decode(TruthReply, b))

    def sim_info(self) -> SimInfo:
        """``sim/info`` (version 2): the simulator's true cameras."""
        key = self.keys.sim_info()
        return _reply(key, self.request(key), lambda b: decode(SimInfo, b))

    def subscribe_state(self, callback: Callable[[RobotState], None]) -> Any:
        """Calls ``callback`` with every state the world publishes (after each chunk);
        returns the zenoh subscriber (undeclare it to stop). Undecodable samples are
        logged and skipped."""
        return self._subscribe(self.keys.robot_state(), lambda b: decode(RobotState, b), callback)

    def subscribe_frames(self, callback: Callable[[Frame], None]) -> Any:
        """Calls ``callback`` with every frame the world publishes (after each chunk)."""
        return self._subscribe(self.keys.camera_frame(self.camera), Frame.decode, callback)

    def _subscribe(self, key: str, decoder: Callable[[bytes], Any], callback: Callable[[Any], None]) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                value = decoder(sample.payload.to_bytes())
            except ProtocolError as e:
                log.warning("`%s`: an undecodable sample: %s", key, e)
                return
            callback(value)

        return self.session.declare_subscriber(key, on_sample)


#: Simulated seconds a person takes per object they put down in a scripted event (a cup
#: over a block, an object moved); shuffling the blocks under cups takes as long again.
EVENT_S_PER_OBJECT = 3.0


def event_duration_s(event: SimEvent) -> float:
    """How far a simulator's clock advances for ``event`` (PROTOCOL.md, EventRequest)."""
    if isinstance(event, CoverBlocks):
        return len(event.covers) * (2 if event.shuffle_blocks else 1) * EVENT_S_PER_OBJECT
    if isinstance(event, MoveObjects):
        return len(event.moves) * EVENT_S_PER_OBJECT
    raise TypeError(f"not a scripted event: {type(event).__name__}")


def check_chunk_limits(targets: Sequence[ActionTarget], current: RobotState, info: RobotInfo) -> None:
    """The joint and gripper rules of the safety filter (PROTOCOL.md "Safety filter"),
    target by target, each in this order: every joint inside its position limits (bounds
    included), every joint's speed from the previous target (the current state for step
    0) at most its velocity limit, the gripper width in [0, ``gripper_max_width_m``]. The
    first violation raises ``safety-rejected`` naming the step, the joint and the value.
    The table-top rule needs the robot's kinematics and is the bridge's own.

    As gam's world does, a speed passes up to the limit x (1 + 1e-6) and a width up to
    the maximum + 1e-9 m (rounding of values computed at the limit)."""
    joints = info.joints
    dt = info.control_period_s
    prev = list(current.q_rad)
    top = info.gripper_max_width_m
    for step, t in enumerate(targets):
        for j, (q, lim) in enumerate(zip(t.q_rad, joints, strict=True)):
            if not lim.lower_rad <= q <= lim.upper_rad:
                raise ProtocolError(
                    ErrorCode.SAFETY_REJECTED.value,
                    f"step {step}, joint {j} (`{lim.name}`): target {q!r} rad is outside "
                    f"[{lim.lower_rad!r}, {lim.upper_rad!r}]",
                    f"targets[{step}].q_rad[{j}]",
                )
        for j, (q, p, lim) in enumerate(zip(t.q_rad, prev, joints, strict=True)):
            speed = abs(q - p) / dt
            if speed > lim.velocity_rad_s * (1.0 + 1e-6):
                raise ProtocolError(
                    ErrorCode.SAFETY_REJECTED.value,
                    f"step {step}, joint {j} (`{lim.name}`): moving {q - p:.4f} rad to {q!r} in {dt!r} s is "
                    f"{speed:.3f} rad/s, over the {lim.velocity_rad_s!r} rad/s limit",
                    f"targets[{step}].q_rad[{j}]",
                )
        if not 0.0 <= t.gripper_width_m <= top + 1e-9:
            raise ProtocolError(
                ErrorCode.SAFETY_REJECTED.value,
                f"step {step}: gripper width {t.gripper_width_m!r} m is outside [0, {top!r}]",
                f"targets[{step}].gripper_width_m",
            )
        prev = list(t.q_rad)


def _matching(publisher: Any) -> bool:
    """Whether a subscriber matches the publisher (zenoh's ``MatchingStatus``)."""
    status: Any = publisher.matching_status
    return bool(status.matching) if hasattr(status, "matching") else bool(status)


class WorldServer:
    """The base of a world a robot bridge (or a Python simulator) fills in. Override:

    - :meth:`info` -> RobotInfo (asked once, at :meth:`start`);
    - :meth:`observe` -> (Frame, RobotState), or :meth:`frame` and :meth:`state`;
    - :meth:`execute` (targets) -> the number of targets really executed;
    - optionally the simulator keys :meth:`reset`, :meth:`event`, :meth:`truth` and
      :meth:`sim_info`: exactly the ones overridden are served, and listed in
      ``robot/info.serves``.

    The server answers every key one request at a time, in arrival order, on one
    thread, so the methods never run concurrently. Bad input is refused before a method
    is called, with an error reply naming the field: a malformed or wrong-version
    request, an empty chunk, a chunk outside the joint, velocity or gripper limits of
    ``info().joints`` (with ``enforce_limits``; see :func:`check_chunk_limits`), a scene
    for another camera. A method may raise ``ProtocolError(code, message, field)`` to
    answer that error (``unknown-object``, ``invalid-state``, ...); any other exception
    is answered ``internal``. After each executed chunk the state is published on
    ``<ns>/robot/state`` and, while a subscriber matches, a frame (no instance ids) on
    ``<ns>/camera/<cam>/frame``, both before the execute reply.
    """

    #: Check chunks against ``info().joints`` and the gripper range before ``execute``.
    enforce_limits: ClassVar[bool] = True

    _gam_loop: Optional[RequestLoop] = None

    # --- to override -------------------------------------------------------------------

    def info(self) -> RobotInfo:
        """What the world is (``robot/info``); ``serves`` is filled in by the server."""
        raise NotImplementedError

    def observe(self) -> tuple[Frame, RobotState]:
        """The current frame and state (when :meth:`frame` and :meth:`state` are not
        overridden)."""
        raise NotImplementedError

    def frame(self, instance: bool = False) -> Frame:
        """The latest frame of the first camera; ``instance`` asks for instance ids (a
        robot has none and ignores it)."""
        return self.observe()[0]

    def state(self) -> RobotState:
        """The current robot state."""
        return self.observe()[1]

    def execute(self, targets: list[ActionTarget]) -> int:
        """Runs the chunk (already checked) and returns how many targets ran."""
        raise NotImplementedError

    def reset(self, scene: SceneSpec, seed: int) -> WorldReply:
        """``sim/reset`` (simulator only: served when overridden)."""
        raise NotImplementedError

    def event(self, event: SimEvent) -> WorldReply:
        """``sim/event`` (simulator only: served when overridden)."""
        raise NotImplementedError

    def truth(self, predicates: list[Predicate]) -> TruthReply:
        """``sim/truth`` (simulator only: served when overridden)."""
        raise NotImplementedError

    def sim_info(self) -> SimInfo:
        """``sim/info`` (simulator only: served when overridden)."""
        raise NotImplementedError

    # --- serving -----------------------------------------------------------------------

    def _overrides(self, name: str) -> bool:
        return getattr(type(self), name) is not getattr(WorldServer, name)

    def implemented_keys(self) -> list[str]:
        """The optional keys this world serves: those of the overridden methods."""
        methods = {"sim/reset": "reset", "sim/event": "event", "sim/truth": "truth", "sim/info": "sim_info"}
        return [k for k in OPTIONAL_KEYS if self._overrides(methods[k])]

    def start(self, session: zenoh.Session, keys: Union[KeySpace, str] = DEFAULT_NAMESPACE) -> None:
        """Declares the keys, the publishers and the liveliness token ``<ns>/alive/world``
        and starts answering. Raises TypeError when a required method is missing and
        ValueError when ``info()`` is not servable."""
        if getattr(self, "_gam_loop", None) is not None:
            raise RuntimeError("this world is already serving")
        missing = [m for m in ("info", "execute") if not self._overrides(m)]
        if not self._overrides("observe") and not (self._overrides("frame") and self._overrides("state")):
            missing.append("observe (or frame and state)")
        if missing:
            raise TypeError(f"{type(self).__name__} must override {', '.join(missing)}")
        keys = _keys(keys)
        info = self.info()
        if not isinstance(info, RobotInfo):
            raise TypeError(f"{type(self).__name__}.info() returned {type(info).__name__}, not RobotInfo")
        served = self.implemented_keys()
        if info.serves and sorted(info.serves) != sorted(served):
            raise ValueError(
                f"info().serves lists {info.serves}, but {type(self).__name__} implements {served or 'none'}"
            )
        if not info.control_period_s > 0:
            raise ValueError(f"info().control_period_s must be > 0, got {info.control_period_s}")
        if self.enforce_limits and info.joints and len(info.joints) != 7:
            raise ValueError(f"info().joints must list the 7 arm joints, got {len(info.joints)}")
        if self.enforce_limits and not info.joints:
            log.warning("robot/info has no joints: no joint limits are checked before execute")
        info = dataclasses.replace(info, v=codec.PROTOCOL_VERSION, serves=served, simulated=bool(served))
        info_bytes = encode(info)  # refuses a malformed info now rather than at each query
        camera = info.camera_name()

        self._gam_info = info
        self._gam_info_bytes = info_bytes
        self._gam_camera = camera
        self._gam_keys = keys
        self._gam_frame_pub = session.declare_publisher(keys.camera_frame(camera))
        self._gam_state_pub = session.declare_publisher(keys.robot_state())
        loop = RequestLoop(f"world {keys.namespace}", self._handle)
        routes = [
            ("frame", keys.camera_frame(camera)),
            ("state", keys.robot_state()),
            ("execute", keys.robot_execute()),
            ("info", keys.robot_info()),
        ]
        routes += [(k, keys.relative(k)) for k in served]
        for kind, key in routes:
            loop.declare(session, kind, key)
        loop.start()
        self._gam_loop = loop
        self._gam_token = session.liveliness().declare_token(keys.alive("world"))
        self._gam_stopped = threading.Event()
        log.info("world serving under `%s` (camera `%s`, optional keys %s)", keys.namespace, camera, served)

    def stop(self) -> None:
        """Withdraws the liveliness token and the keys; the request being answered is
        finished first."""
        loop: Optional[RequestLoop] = getattr(self, "_gam_loop", None)
        if loop is None:
            return
        for name in ("_gam_token", "_gam_frame_pub", "_gam_state_pub"):
            obj = getattr(self, name, None)
            if obj is not None:
                try:
                    obj.undeclare()
                except Exception as e:
                    log.debug("undeclaring %s: %s", name, e)
                setattr(self, name, None)
        loop.stop()
        self._gam_loop = None
        self._gam_stopped.set()

    def __enter__(self) -> "WorldServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def served_info(self) -> RobotInfo:
        """What ``robot/info`` answers (after :meth:`start`)."""
        return self._gam_info

    # --- requests ------------------------------------------------------------------------

    def _handle(self, kind: str, q: zenoh.Query) -> bytes:
        if kind == "frame":
            value = q.parameters.get("instance")
            instance = value is not None and value in ("true", "")
            frame = self.frame(instance)
            return self._own(lambda: self._encode_frame(frame, instance), "frame")
        if kind == "state":
            state = self.state()
            return self._own(lambda: encode(self._expect(state, RobotState, "state")), "state")
        if kind == "info":
            return self._gam_info_bytes
        if kind == "execute":
            return self._execute(decode(ExecuteRequest, payload_of(q)))
        if kind == "sim/reset":
            req = decode(ResetRequest, payload_of(q))
            if req.scene.camera is not None and req.scene.camera.name != self._gam_camera:
                raise ProtocolError(
                    ErrorCode.BAD_REQUEST.value,
                    f"this world serves camera `{self._gam_camera}`, not `{req.scene.camera.name}`",
                    "scene.camera.name",
                )
            reply = self.reset(req.scene, req.seed)
            return self._own(lambda: encode(self._expect(reply, WorldReply, "reset")), "reset")
        if kind == "sim/event":
            ev = decode(EventRequest, payload_of(q))
            reply = self.event(ev.event)
            return self._own(lambda: encode(self._expect(reply, WorldReply, "event")), "event")
        if kind == "sim/truth":
            tr = decode(TruthRequest, payload_of(q))
            truth = self.truth(tr.predicates)

            def encode_truth() -> bytes:
                t = self._expect(truth, TruthReply, "truth")
                if len(t.values) != len(tr.predicates):
                    raise InternalError(f"truth() gave {len(t.values)} values for {len(tr.predicates)} predicates")
                return encode(t)

            return self._own(encode_truth, "truth")
        if kind == "sim/info":
            si = self.sim_info()
            return self._own(lambda: encode(self._expect(si, SimInfo, "sim_info")), "sim_info")
        raise InternalError(f"no handler for `{kind}`")

    def _execute(self, req: ExecuteRequest) -> bytes:
        if not req.targets:
            raise ProtocolError(ErrorCode.BAD_REQUEST.value, "the chunk has no targets", "targets")
        info = self._gam_info
        if self.enforce_limits and info.joints:
            current = self._expect(self.state(), RobotState, "state")
            check_chunk_limits(req.targets, current, info)
        steps = self.execute(req.targets)
        if isinstance(steps, bool) or not isinstance(steps, int) or not 0 <= steps <= len(req.targets):
            raise InternalError(f"execute() returned {steps!r}, not a count of targets in 0..{len(req.targets)}")
        state = self._expect(self.state(), RobotState, "state")
        state_bytes = self._own(lambda: encode(state), "state")
        self._gam_state_pub.put(state_bytes)
        if _matching(self._gam_frame_pub):
            frame = self.frame(False)
            self._gam_frame_pub.put(self._own(lambda: self._encode_frame(frame, False), "frame"))
        reply = ExecuteReply(state=state, executed_steps=steps, control_period_s=info.control_period_s)
        return encode(reply)

    def _encode_frame(self, frame: Frame, instance: bool) -> bytes:
        f = self._expect(frame, Frame, "frame")
        if f.header.camera != self._gam_camera:
            raise InternalError(f"frame() returned a frame of camera `{f.header.camera}`, not `{self._gam_camera}`")
        return f.encode(instance=instance)

    @staticmethod
    def _expect(value: Any, cls: type[T], method: str) -> T:
        if not isinstance(value, cls):
            raise InternalError(f"{method}() returned {type(value).__name__}, not {cls.__name__}")
        return value

    @staticmethod
    def _own(make: Callable[[], bytes], method: str) -> bytes:
        """Encodes what a method returned; a value that does not encode is the world's
        own failure (``internal``), not the client's."""
        try:
            return make()
        except ProtocolError as e:
            raise InternalError(f"{method}() returned a value that does not encode: {e}") from None
