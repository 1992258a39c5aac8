"""The skill role (PROTOCOL.md "Skill (a long-running action)"): a goal, feedback after
every executed chunk, one result; cancel by goal id; the liveliness token
``<ns>/alive/skill/<name>``.

A goal reaches a skill in one of two forms, with the same messages:

- the **query form**: a query on ``<ns>/skill/<name>/goal`` answered by several replies
  (``accepted``, ``feedback``..., ``result``), or by one error reply when refused;
- the **put form**: a put on ``<ns>/skill/<name>/goals/<client>`` answered by puts on
  ``<ns>/skill/<name>/replies/<client>`` (the same replies, or one ``refused``).

:class:`SkillServer` serves both for any object with ``run(goal, ctx) -> SkillResult``
(and optionally ``validate(goal)``), one goal at a time. :class:`SkillClient` sends
goals as gam's client does: in the put form when the skill subscribes to it, else in the
query form; it reports the skill lost (:class:`SkillLostError`) as soon as its liveliness
token goes away during a goal.
"""

from __future__ import annotations

import itertools
import logging
import math
import queue
import threading
import time
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Optional, Protocol, Union, runtime_checkable

import zenoh

from . import codec
from ._schema import WireMessage, wire
from .bus import error_reply_for
from .codec import PROTOCOL_VERSION
from .errors import ErrorCode, GamPeerError, ProtocolError, RemoteError
from .keys import DEFAULT_NAMESPACE, KeySpace, valid_chunk
from .messages import ActionTarget, ErrorBody, ErrorReply, OrientedBox3, PixelPoint, RobotState
from .session import wait_alive

__all__ = [
    "ROLES",
    "PHASES",
    "Phase",
    "Outcome",
    "FailureCause",
    "DEFAULT_SKILL",
    "Box2",
    "FrameRef",
    "SkillTarget",
    "SkillLimits",
    "SkillGoal",
    "GroundedTarget",
    "PromptPoint",
    "ObjectCloud",
    "SkillFeedback",
    "SkillResult",
    "CancelRequest",
    "Accepted",
    "Refused",
    "SkillReply",
    "encode_reply",
    "decode_reply",
    "validate_common",
    "Skill",
    "GoalContext",
    "SkillServer",
    "SkillLostError",
    "GoalHandle",
    "SkillClient",
]

log = logging.getLogger(__name__)

#: The skill's default name.
DEFAULT_SKILL = "gam"
#: The target roles a goal may use.
ROLES: tuple[str, ...] = ("object", "destination")

Phase = Literal["grounding", "approach", "descend", "grasp", "lift", "transfer", "place", "release", "retreat", "done"]
PHASES: tuple[str, ...] = Phase.__args__  # type: ignore[attr-defined]
Outcome = Literal["succeeded", "failed", "cancelled"]
FailureCause = Literal[
    "target-not-grounded",
    "unreachable",
    "grasp-missed",
    "slipped",
    "dropped",
    "collision",
    "timeout",
    "cancelled",
    "internal",
]

#: What the put form's client waits beyond ``max_duration_s`` for a result (gam's client).
RESULT_GRACE_S = 30.0
#: How long :meth:`SkillClient.send` waits for the skill's token to be known.
PRESENT_TIMEOUT_S = 1.0

_BAD = ErrorCode.BAD_REQUEST.value


# ---------------------------------------------------------------------------------------
# Messages


@dataclass(kw_only=True)
class Box2(WireMessage):
    """An axis-aligned pixel box, ``x0 <= x1``, ``y0 <= y1``."""

    x0_px: float
    y0_px: float
    x1_px: float
    y1_px: float

    def is_valid(self) -> bool:
        v = (self.x0_px, self.y0_px, self.x1_px, self.y1_px)
        return all(math.isfinite(x) for x in v) and self.x0_px <= self.x1_px and self.y0_px <= self.y1_px


@dataclass(kw_only=True)
class FrameRef(WireMessage):
    """Which frame a target's pixels belong to: its camera and, optionally, its seq."""

    DENY_UNKNOWN: ClassVar[bool] = True
    camera: str
    seq: Optional[int] = wire(default=None, uint=64)


@dataclass(kw_only=True)
class SkillTarget(WireMessage):
    """One target of a goal: a role, a label, points or a box in a named frame."""

    DENY_UNKNOWN: ClassVar[bool] = True
    role: str
    label: str = ""
    frame: FrameRef
    points: list[PixelPoint] = wire(default_factory=list)
    box: Optional[Box2] = None


@dataclass(kw_only=True)
class SkillLimits(WireMessage):
    DENY_UNKNOWN: ClassVar[bool] = True
    max_chunks: int = wire(default=40, uint=32)
    max_duration_s: float = 120.0


@dataclass(kw_only=True)
class SkillGoal(WireMessage):
    """``skill/<name>/goal`` (a query) or ``skill/<name>/goals/<client>`` (a put)."""

    DENY_UNKNOWN: ClassVar[bool] = True
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    goal_id: str
    operation: str
    targets: list[SkillTarget]
    limits: SkillLimits = wire(default_factory=SkillLimits)
    preempt: bool = False
    report_clouds: bool = False

    def to_json(self) -> dict[str, Any]:
        out = super().to_json()
        if not self.report_clouds:  # absent when off, as gam writes it
            out.pop("report_clouds", None)
        return out


@dataclass(kw_only=True)
class GroundedTarget(WireMessage):
    role: str
    label: str
    box_2d: Optional[Box2] = None
    box_base: Optional[OrientedBox3] = None
    score: float


@dataclass(kw_only=True)
class PromptPoint(WireMessage):
    role: str
    point: PixelPoint
    visible: bool


@dataclass(kw_only=True)
class ObjectCloud(WireMessage):
    role: str
    points_base: list[list[float]]


@dataclass(kw_only=True)
class SkillFeedback(WireMessage):
    """Sent after every executed chunk; ``state`` is the robot state after it."""

    goal_id: str
    chunk_index: int = wire(uint=32)
    phase: Phase
    grounded: list[GroundedTarget] = wire(default_factory=list)
    prompts: list[PromptPoint] = wire(default_factory=list)
    frame_seq: int = wire(uint=64)
    state: RobotState
    executed: list[ActionTarget] = wire(default_factory=list, omit="empty")
    clouds: list[ObjectCloud] = wire(default_factory=list, omit="empty")


@dataclass(kw_only=True)
class SkillResult(WireMessage):
    """The last message of a goal; ``cause`` is None on success."""

    goal_id: str
    outcome: Outcome
    cause: Optional[FailureCause] = None
    message: str = ""
    chunks: int = wire(default=0, uint=32)
    duration_s: float = 0.0

    @classmethod
    def succeeded(cls, goal_id: str, chunks: int, duration_s: float) -> "SkillResult":
        return cls(goal_id=goal_id, outcome="succeeded", chunks=chunks, duration_s=duration_s)

    @classmethod
    def failed(cls, goal_id: str, cause: FailureCause, message: str, chunks: int, duration_s: float) -> "SkillResult":
        """A failed result (``cancelled`` when the cause is ``cancelled``)."""
        outcome: Outcome = "cancelled" if cause == "cancelled" else "failed"
        return cls(goal_id=goal_id, outcome=outcome, cause=cause, message=message, chunks=chunks, duration_s=duration_s)


@dataclass(kw_only=True)
class CancelRequest(WireMessage):
    """``skill/<name>/cancel`` (a put)."""

    DENY_UNKNOWN: ClassVar[bool] = True
    v: int = wire(default=PROTOCOL_VERSION, uint=32)
    goal_id: str


@dataclass(kw_only=True)
class Accepted(WireMessage):
    goal_id: str


@dataclass(kw_only=True)
class Refused(WireMessage):
    """The put form's refusal (the query form refuses with an error reply)."""

    goal_id: str = ""
    error: ErrorBody


#: One reply of a goal's stream: ``accepted``, ``feedback``, ``result`` or ``refused``.
SkillReply = Union[Accepted, SkillFeedback, SkillResult, Refused]

_REPLY_TYPES: dict[str, type[WireMessage]] = {
    "refused": Refused,
    "accepted": Accepted,
    "feedback": SkillFeedback,
    "result": SkillResult,
}
_TYPE_OF = {cls: name for name, cls in _REPLY_TYPES.items()}


def encode_reply(reply: SkillReply) -> bytes:
    """``{"v": 2, "type": ..., ...fields}`` (feedback and result flattened)."""
    body = {"v": PROTOCOL_VERSION, "type": _TYPE_OF[type(reply)]}
    body.update(reply.to_json())
    return codec.encode_json(body)


def decode_reply(data: Union[bytes, bytearray, memoryview]) -> SkillReply:
    """A reply of the stream (the version checked first; a bad field named)."""
    obj = codec.decode_json(data)
    kind = obj.get("type")
    cls = _REPLY_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        listed = ", ".join(f"`{t}`" for t in _REPLY_TYPES)
        raise ProtocolError(_BAD, f"unknown skill reply type {kind!r}, expected one of {listed}", "type")
    reply = cls.from_json(obj)
    return typing.cast(SkillReply, reply)


def _reply_goal_id(reply: SkillReply) -> str:
    return reply.goal_id


def validate_common(goal: SkillGoal) -> None:
    """The checks every goal gets (gam's ``validate_common``, in its order): an id, an
    operation, targets with known roles (each at most once), points or a box, finite
    points, a valid box, positive limits. Raises ProtocolError (``bad-request``) naming
    the field."""

    def bad(message: str, field: str) -> ProtocolError:
        return ProtocolError(_BAD, message, field)

    if not goal.goal_id:
        raise bad("goal_id is empty", "goal_id")
    if not goal.operation.strip():
        raise bad("operation is empty", "operation")
    if not goal.targets:
        raise bad("the goal has no targets", "targets")
    for i, t in enumerate(goal.targets):
        if t.role not in ROLES:
            raise bad(f"unknown role `{t.role}` (known: {', '.join(ROLES)})", f"targets[{i}].role")
        if not t.points and t.box is None:
            raise bad("a target needs points or a box", f"targets[{i}].points")
        for k, p in enumerate(t.points):
            if not (math.isfinite(p.x_px) and math.isfinite(p.y_px)):
                raise bad("point is not finite", f"targets[{i}].points[{k}]")
        if t.box is not None and not t.box.is_valid():
            raise bad("box must be finite with x0 <= x1, y0 <= y1", f"targets[{i}].box")
        if any(o.role == t.role for o in goal.targets[:i]):
            raise bad(f"role `{t.role}` is given twice", f"targets[{i}].role")
    lim = goal.limits
    if not (math.isfinite(lim.max_duration_s) and lim.max_duration_s > 0.0) or lim.max_chunks == 0:
        raise bad("limits must be positive", "limits")


# ---------------------------------------------------------------------------------------
# Server


@runtime_checkable
class Skill(Protocol):
    """What :class:`SkillServer` serves. Optional: ``validate(goal)`` (raise
    ProtocolError to refuse the goal before it is accepted) and ``defer_accept: bool``
    (True: the goal is accepted only when ``run`` calls ``ctx.accept()`` or sends its
    first feedback, and an error ``run`` raises before that refuses the goal)."""

    def run(self, goal: SkillGoal, ctx: "GoalContext") -> SkillResult: ...


class _Responder:
    """Where one goal's replies go: its query, or puts on the client's reply key."""

    def __init__(
        self, session: zenoh.Session, query: Optional[zenoh.Query] = None, reply_key: Optional[str] = None
    ) -> None:
        self._session = session
        self._query = query
        self._reply_key = reply_key
        self._lock = threading.Lock()
        self._closed = False

    @property
    def form(self) -> str:
        return "query" if self._query is not None else "put"

    def send(self, reply: SkillReply) -> bool:
        data = encode_reply(reply)
        with self._lock:
            if self._closed:
                return False
            try:
                if self._query is not None:
                    self._query.reply(self._query.key_expr, data, express=True)
                else:
                    assert self._reply_key is not None
                    self._session.put(
                        self._reply_key, data, congestion_control=zenoh.CongestionControl.BLOCK, express=True
                    )
                return True
            except Exception as e:
                log.warning("sending a %s reply failed: %s", self.form, e)
                return False

    def refuse(self, goal_id: str, error: ErrorReply) -> None:
        log.warning(
            "goal `%s` refused: %s: %s (field %s)", goal_id, error.error.code, error.error.message, error.error.field
        )
        if self._query is not None:
            with self._lock:
                if not self._closed:
                    try:
                        self._query.reply_err(codec.encode_json(error.to_json()))
                    except Exception as e:
                        log.warning("sending the error reply failed: %s", e)
        else:
            self.send(Refused(goal_id=goal_id, error=error.error))
        self.close()

    def close(self) -> None:
        """Closes the query (its stream ends); nothing for the put form."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._query is not None:
                try:
                    self._query.drop()  # type: ignore[no-untyped-call]
                except Exception as e:
                    log.debug("dropping the query: %s", e)


class GoalContext:
    """What a running goal sees of its server: :meth:`feedback` sends one feedback to the
    goal's client; :attr:`cancelled` tells whether a cancel (or a preempting goal) came."""

    def __init__(self, goal_id: str, responder: _Responder, deferred: bool) -> None:
        self.goal_id = goal_id
        self._responder = responder
        self._cancel = threading.Event()
        self._accepted = not deferred
        self._on_cancel: list[Callable[[], None]] = []
        self._lock = threading.Lock()
        self.feedback_sent = 0

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    @property
    def accepted(self) -> bool:
        return self._accepted

    def wait_cancelled(self, timeout_s: Optional[float] = None) -> bool:
        """Waits up to ``timeout_s`` for a cancel; whether it came."""
        return self._cancel.wait(timeout_s)

    def on_cancel(self, callback: Callable[[], None]) -> None:
        """Calls ``callback`` (on the canceller's thread) when the goal is cancelled, at
        once if it already is."""
        with self._lock:
            if not self._cancel.is_set():
                self._on_cancel.append(callback)
                return
        callback()

    def accept(self) -> None:
        """Sends ``accepted`` (a deferred goal; once)."""
        if not self._accepted:
            self._accepted = True
            self._responder.send(Accepted(goal_id=self.goal_id))

    def feedback(self, feedback: SkillFeedback) -> None:
        """Sends one feedback (accepting the goal first if it was deferred)."""
        if not isinstance(feedback, SkillFeedback):
            raise TypeError(f"feedback must be a SkillFeedback, not {type(feedback).__name__}")
        self.accept()
        self._responder.send(feedback)
        self.feedback_sent += 1

    def _set_cancelled(self) -> None:
        with self._lock:
            if self._cancel.is_set():
                return
            self._cancel.set()
            callbacks, self._on_cancel = self._on_cancel, []
        for cb in callbacks:
            try:
                cb()
            except Exception:
                log.exception("a cancel callback of goal `%s` failed", self.goal_id)


@dataclass
class _Running:
    goal_id: str
    ctx: GoalContext
    done: threading.Event


class SkillServer:
    """Serves ``skill`` as ``<ns>/skill/<name>``: goals as queries on ``goal`` and as
    puts on ``goals/*``, cancels on ``cancel``, and the token ``<ns>/alive/skill/<name>``
    (declared last). One goal runs at a time: another without ``preempt`` is refused
    ``busy`` (field ``preempt``); with ``preempt`` the running goal is cancelled, its
    result sent, then the new one runs. A malformed goal is refused naming the field."""

    def __init__(
        self,
        skill: Any,
        session: zenoh.Session,
        keys: Union[KeySpace, str] = DEFAULT_NAMESPACE,
        name: str = DEFAULT_SKILL,
    ) -> None:
        if not callable(getattr(skill, "run", None)):
            raise TypeError(f"{type(skill).__name__} has no run(goal, ctx) method")
        if not valid_chunk(name):
            raise ValueError(f"`{name}` is not a skill name (one key chunk)")
        self.skill = skill
        self.session = session
        self.keys = keys if isinstance(keys, KeySpace) else KeySpace(keys)
        self.name = name
        self._lock = threading.Lock()
        self._running: Optional[_Running] = None
        self._declared: list[Any] = []
        self._token: Any = None
        self._threads: set[threading.Thread] = set()
        self._stopping = False

    @property
    def alive_key(self) -> str:
        return self.keys.alive(f"skill/{self.name}")

    def start(self) -> "SkillServer":
        if self._token is not None:
            raise RuntimeError("this skill is already serving")
        k, n = self.keys, self.name
        self._stopping = False

        def on_query(q: zenoh.Query) -> None:
            self._spawn(_payload_bytes(q.payload), _Responder(self.session, query=q))

        def on_put(sample: zenoh.Sample) -> None:
            client = str(sample.key_expr).rsplit("/", 1)[-1]
            try:
                reply_key = k.skill_replies(n, client)
            except ValueError:
                log.warning("a goal put on `%s`: no client id to reply to", sample.key_expr)
                return
            self._spawn(sample.payload.to_bytes(), _Responder(self.session, reply_key=reply_key))

        self._declared.append(self.session.declare_queryable(k.skill_goal(n), on_query))
        self._declared.append(self.session.declare_subscriber(k.skill_goal_puts(n), on_put))
        self._declared.append(self.session.declare_subscriber(k.skill_cancel(n), self._on_cancel))
        # Last: a client that sees the token knows the put subscription already.
        self._token = self.session.liveliness().declare_token(self.alive_key)
        log.info("skill `%s` serving under `%s`", n, k.skill_goal(n))
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        """Withdraws the token and the keys, cancels the running goal and waits for it."""
        self._stopping = True
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception as e:
                log.debug("undeclaring the token: %s", e)
            self._token = None
        for d in self._declared:
            try:
                d.undeclare()
            except Exception as e:
                log.debug("undeclaring: %s", e)
        self._declared.clear()
        with self._lock:
            running = self._running
        if running is not None:
            running.ctx._set_cancelled()
        for t in list(self._threads):
            t.join(timeout_s)

    def __enter__(self) -> "SkillServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running_goal(self) -> Optional[str]:
        """The id of the goal running now, if any."""
        with self._lock:
            r = self._running
            return r.goal_id if r is not None and not r.done.is_set() else None

    # --- goals -------------------------------------------------------------------------

    def _spawn(self, data: bytes, to: _Responder) -> None:
        # zenoh's callback threads must not block: each goal gets a thread of its own.
        t = threading.Thread(target=self._serve_goal, args=(data, to), name=f"skill {self.name} goal", daemon=True)
        self._threads.add(t)
        t.start()

    def _on_cancel(self, sample: zenoh.Sample) -> None:
        try:
            req = CancelRequest.from_json(codec.decode_json(sample.payload.to_bytes()))
        except ProtocolError as e:
            log.warning("an undecodable cancel: %s", e)
            return
        with self._lock:
            r = self._running
        if r is not None and r.goal_id == req.goal_id and not r.done.is_set():
            log.info("cancel requested for goal `%s`", req.goal_id)
            r.ctx._set_cancelled()

    def _serve_goal(self, data: bytes, to: _Responder) -> None:
        try:
            self._goal(data, to)
        except Exception:
            log.exception("serving a goal failed")
        finally:
            to.close()
            self._threads.discard(threading.current_thread())

    def _goal(self, data: bytes, to: _Responder) -> None:
        try:
            goal = SkillGoal.from_json(codec.decode_json(data))
        except ProtocolError as e:
            return to.refuse(_goal_id_of(data), error_reply_for(e))
        gid = goal.goal_id
        try:
            validate_common(goal)
            validate = getattr(self.skill, "validate", None)
            if validate is not None:
                validate(goal)
        except Exception as e:
            return to.refuse(gid, error_reply_for(e))
        if self._stopping:
            return to.refuse(gid, ErrorReply.of(ErrorCode.INTERNAL, "the skill is stopping"))
        # One goal at a time: refuse, or preempt the running one and wait for its end.
        with self._lock:
            r = self._running
            previous = r if r is not None and not r.done.is_set() else None
            if previous is not None and not goal.preempt:
                return to.refuse(
                    gid,
                    ErrorReply.of(
                        ErrorCode.BUSY,
                        f"goal `{previous.goal_id}` is running; send with preempt = true to replace it",
                        "preempt",
                    ),
                )
        if previous is not None:
            log.info("goal `%s` preempts goal `%s`", gid, previous.goal_id)
            previous.ctx._set_cancelled()
            previous.done.wait()
        deferred = bool(getattr(self.skill, "defer_accept", False))
        ctx = GoalContext(gid, to, deferred)
        running = _Running(gid, ctx, threading.Event())
        with self._lock:
            r = self._running
            if r is not None and not r.done.is_set():
                return to.refuse(gid, ErrorReply.of(ErrorCode.BUSY, "another goal started first"))
            self._running = running
        if not deferred:
            to.send(Accepted(goal_id=gid))
        log.info("goal `%s` (%s form): %s", gid, to.form, goal.operation)
        started = time.monotonic()
        try:
            result = self.skill.run(goal, ctx)
            if not isinstance(result, SkillResult):
                raise TypeError(f"run() returned {type(result).__name__}, not SkillResult")
        except Exception as e:
            if not ctx.accepted:
                # Nothing went out yet: the error is the goal's refusal.
                running.done.set()
                return to.refuse(gid, error_reply_for(e))
            log.exception("goal `%s` failed inside the skill", gid)
            result = SkillResult.failed(
                gid,
                "internal",
                f"the skill failed: {type(e).__name__}: {e}",
                ctx.feedback_sent,
                time.monotonic() - started,
            )
        ctx.accept()
        if result.goal_id != gid:
            log.warning("run() answered goal `%s` with a result for `%s`", gid, result.goal_id)
            result.goal_id = gid
        log.info("goal `%s` ended: %s (%s), %d chunks", gid, result.outcome, result.cause, result.chunks)
        # Free the server before the result goes out: the client may send its next goal
        # the moment it reads the result.
        running.done.set()
        to.send(result)


def _payload_bytes(p: Any) -> bytes:
    return p.to_bytes() if p is not None else b""


def _goal_id_of(data: bytes) -> str:
    """The goal id of a goal that did not decode, when it can be read that far."""
    try:
        obj = codec.parse_json(data)
    except Exception:
        return ""
    gid = obj.get("goal_id") if isinstance(obj, dict) else None
    return gid if isinstance(gid, str) else ""


# ---------------------------------------------------------------------------------------
# Client


class SkillLostError(GamPeerError):
    """The skill disappeared: its liveliness token went away (or was never there), or
    the reply stream ended without a result."""

    def __init__(self, skill: str, detail: str) -> None:
        super().__init__(f"the skill `{skill}` is lost: {detail}")
        self.skill = skill
        self.detail = detail


_END = object()


class GoalHandle:
    """A goal in flight: iterate it for its feedback (:meth:`feedback` / ``for f in
    handle``), then :meth:`result`; :meth:`cancel` asks the skill to stop it."""

    def __init__(self, client: "SkillClient", goal: SkillGoal, form: str, deadline: float) -> None:
        self.goal_id = goal.goal_id
        self.goal = goal
        self.form = form
        self._client = client
        self._queue: "queue.Queue[Any]" = queue.Queue()
        self._deadline = deadline
        self._result: Optional[SkillResult] = None
        self._pending: list[SkillFeedback] = []

    # Fed by the client's callbacks.
    def _push(self, item: Any) -> None:
        self._queue.put(item)

    def _next_item(self, timeout_s: Optional[float]) -> Any:
        limit = self._deadline - time.monotonic()
        wait = limit if timeout_s is None else min(limit, timeout_s)
        try:
            return self._queue.get(timeout=max(0.0, wait))
        except queue.Empty:
            if time.monotonic() >= self._deadline:
                self._finish()
                raise SkillLostError(self._client.name, f"no result for goal `{self.goal_id}` in time") from None
            raise TimeoutError(f"no reply to goal `{self.goal_id}` within {timeout_s} s") from None

    def _next_reply(self, timeout_s: Optional[float] = None) -> SkillReply:
        item = self._next_item(timeout_s)
        if item is _END:
            self._finish()
            raise SkillLostError(self._client.name, "the reply stream ended without a result")
        if isinstance(item, BaseException):
            self._finish()
            raise item
        return item  # type: ignore[no-any-return]

    def _wait_accepted(self) -> None:
        reply = self._next_reply()
        if isinstance(reply, Accepted):
            return
        self._finish()
        if isinstance(reply, Refused):
            raise RemoteError(reply.error.code, reply.error.message, reply.error.field, self._client.goal_key)
        raise ProtocolError(_BAD, f"expected `accepted` first, got `{_TYPE_OF[type(reply)]}`", "type")

    def next(self, timeout_s: Optional[float] = None) -> Union[SkillFeedback, SkillResult]:
        """The next feedback or the result (then the handle is finished). Raises
        SkillLostError when the skill goes away, TimeoutError after ``timeout_s``."""
        if self._result is not None:
            return self._result
        while True:
            reply = self._next_reply(timeout_s)
            if isinstance(reply, SkillFeedback):
                return reply
            if isinstance(reply, SkillResult):
                self._result = reply
                self._finish()
                return reply
            if isinstance(reply, Refused):
                self._finish()
                raise RemoteError(reply.error.code, reply.error.message, reply.error.field, self._client.goal_key)
            # A repeated `accepted`: skip it.

    def __iter__(self) -> Iterator[SkillFeedback]:
        return self.feedback()

    def feedback(self) -> Iterator[SkillFeedback]:
        """The feedback until the result (which :meth:`result` then returns)."""
        while self._result is None:
            item = self.next()
            if isinstance(item, SkillFeedback):
                yield item

    def result(self, on_feedback: Optional[Callable[[SkillFeedback], None]] = None) -> SkillResult:
        """Waits for the result, handing each feedback to ``on_feedback``."""
        while self._result is None:
            item = self.next()
            if isinstance(item, SkillFeedback) and on_feedback is not None:
                on_feedback(item)
        return self._result

    @property
    def done(self) -> bool:
        return self._result is not None

    def cancel(self) -> None:
        """Asks the skill to cancel this goal; its (cancelled) result still arrives."""
        self._client.cancel(self.goal_id)

    def _finish(self) -> None:
        self._client._forget(self)


class SkillClient:
    """Sends goals to the skill ``name`` under ``keys``: in the put form when the skill
    subscribes to ``goals/*`` (as gam's client does), else as queries (``query_only``
    forces that). Watches ``<ns>/alive/skill/<name>`` from the first goal on; a goal in
    flight when the token goes away raises SkillLostError at once."""

    _counter = itertools.count()

    def __init__(
        self,
        session: zenoh.Session,
        keys: Union[KeySpace, str] = DEFAULT_NAMESPACE,
        name: str = DEFAULT_SKILL,
        *,
        query_only: bool = False,
    ) -> None:
        self.session = session
        self.keys = keys if isinstance(keys, KeySpace) else KeySpace(keys)
        self.name = name
        self.query_only = query_only
        self.client_id = f"{session.info.zid()}-{next(SkillClient._counter)}"
        self.goal_key = self.keys.skill_goal(name)
        self.alive_key = self.keys.alive(f"skill/{name}")
        self._lock = threading.Lock()
        self._in_flight: dict[str, GoalHandle] = {}
        self._alive = threading.Event()
        self._liveliness: Any = None
        self._publisher: Any = None
        self._replies: Any = None

    def wait_alive(self, timeout_s: float = 30.0) -> None:
        """Waits for the skill's liveliness token (NotAliveError)."""
        wait_alive(self.session, self.alive_key, timeout_s)

    def close(self) -> None:
        for d in (self._replies, self._publisher, self._liveliness):
            if d is not None:
                try:
                    d.undeclare()
                except Exception as e:
                    log.debug("undeclaring: %s", e)
        self._replies = self._publisher = self._liveliness = None

    # --- watching --------------------------------------------------------------------

    def _watch(self) -> None:
        if self._liveliness is not None:
            return

        def on_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.set()
                return
            self._alive.clear()
            with self._lock:
                goals = list(self._in_flight.values())
            if goals:
                log.warning("skill `%s` lost: its liveliness token went away", self.name)
            for g in goals:
                g._push(SkillLostError(self.name, "its liveliness token went away"))

        self._liveliness = self.session.liveliness().declare_subscriber(self.alive_key, on_token, history=True)

    def _put_form(self) -> Any:
        if self._publisher is None:

            def on_reply(sample: zenoh.Sample) -> None:
                data = sample.payload.to_bytes()
                try:
                    reply = decode_reply(data)
                except ProtocolError as e:
                    with self._lock:
                        goals = list(self._in_flight.values())
                    for g in goals:  # each hears of it rather than wait
                        g._push(ProtocolError(e.code, f"an undecodable skill reply: {e.message}", e.field))
                    return
                with self._lock:
                    handle = self._in_flight.get(_reply_goal_id(reply))
                if handle is None:
                    log.debug("a reply to no goal in flight (`%s`)", _reply_goal_id(reply))
                    return
                handle._push(reply)

            self._replies = self.session.declare_subscriber(
                self.keys.skill_replies(self.name, self.client_id), on_reply
            )
            self._publisher = self.session.declare_publisher(
                self.keys.skill_goal_put(self.name, self.client_id),
                congestion_control=zenoh.CongestionControl.BLOCK,
                express=True,
                reliability=zenoh.Reliability.RELIABLE,
            )
        return self._publisher

    def _forget(self, handle: GoalHandle) -> None:
        with self._lock:
            if self._in_flight.get(handle.goal_id) is handle:
                del self._in_flight[handle.goal_id]

    # --- goals -----------------------------------------------------------------------

    def send(self, goal: SkillGoal) -> GoalHandle:
        """Sends ``goal`` and waits until it is accepted. A refusal raises RemoteError
        (code, message, field); no skill raises SkillLostError."""
        self._watch()
        if not self._alive.wait(PRESENT_TIMEOUT_S):
            raise SkillLostError(self.name, f"no liveliness token at `{self.alive_key}`")
        payload = codec.encode_json(goal.to_json())
        timeout = min(max(goal.limits.max_duration_s, 1.0), 86_400.0) + RESULT_GRACE_S
        publisher = None if self.query_only else self._put_form()
        use_puts = publisher is not None and bool(publisher.matching_status.matching)
        handle = GoalHandle(self, goal, "put" if use_puts else "query", time.monotonic() + timeout)
        with self._lock:
            if goal.goal_id in self._in_flight:
                raise ValueError(f"goal `{goal.goal_id}` is already in flight on this client")
            self._in_flight[goal.goal_id] = handle
        try:
            if publisher is not None and use_puts:
                publisher.put(payload)
            else:
                self._query(payload, handle, timeout)
            handle._wait_accepted()
        except BaseException:
            self._forget(handle)
            raise
        log.debug("goal `%s` accepted (%s form)", goal.goal_id, handle.form)
        return handle

    def _query(self, payload: bytes, handle: GoalHandle, timeout_s: float) -> None:
        key = self.goal_key

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            if ok is not None:
                try:
                    handle._push(decode_reply(ok.payload.to_bytes()))
                except ProtocolError as e:
                    handle._push(ProtocolError(e.code, f"`{key}` answered an undecodable reply: {e.message}", e.field))
                return
            err = reply.err
            raw = err.payload.to_bytes() if err is not None else b""
            try:
                er = ErrorReply.from_json(codec.decode_json(raw))
                handle._push(RemoteError(er.error.code, er.error.message, er.error.field, key))
            except ProtocolError as e:
                handle._push(
                    ProtocolError(e.code, f"`{key}` answered an undecodable error reply: {e.message}", e.field)
                )

        self.session.get(
            key,
            zenoh.handlers.Callback(on_reply, lambda: handle._push(_END)),
            payload=payload,
            consolidation=zenoh.ConsolidationMode.NONE,
            express=True,
            timeout=timeout_s,
        )

    def run(self, goal: SkillGoal, on_feedback: Optional[Callable[[SkillFeedback], None]] = None) -> SkillResult:
        """Sends ``goal`` and waits for its result, handing each feedback to
        ``on_feedback``."""
        return self.send(goal).result(on_feedback)

    def cancel(self, goal_id: str) -> None:
        """Puts a cancel for ``goal_id``."""
        self.session.put(
            self.keys.skill_cancel(self.name),
            codec.encode_json(CancelRequest(goal_id=goal_id).to_json()),
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )

    def __enter__(self) -> "SkillClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
