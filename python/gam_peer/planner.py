"""The planner role (PROTOCOL.md "Planner"): a planner named ``<name>`` serves
``<ns>/planner/<name>/begin`` (``PlannerBeginRequest`` -> ``PlannerInfo``) and
``<ns>/planner/<name>/select`` (bulk ``PlannerSelectRequest`` -> ``PlannerSelectReply``)
with the liveliness token ``<ns>/alive/planner/<name>``; ``gam eval --planner
zenoh=<name>`` asks it.

A planner is any object with

- ``select(request: SelectRequest) -> SelectAnswer`` (one selection per query role,
  points in pixels of ``request.frame``);
- optionally ``begin(episode: str) -> None`` (once per episode, before any event),
  ``name: str`` (what the begin reply says; the served name by default) and
  ``needs_instance_ids: bool`` (default False; when False the server strips instance
  ids before ``select`` sees the frames).

A planner method may raise ``ProtocolError(code, message, field)`` to answer that
error; anything else it raises is answered ``internal`` with its message.
"""

from __future__ import annotations

import logging
from typing import Any, Optional, Protocol, Union, runtime_checkable

import zenoh

from .bus import InternalError, RequestLoop, payload_of, query, withdraw
from .errors import ErrorCode, ProtocolError
from .keys import DEFAULT_NAMESPACE, KeySpace, valid_chunk
from .messages import (
    PlannerBeginRequest,
    PlannerInfo,
    PlannerSelectReply,
    SelectAnswer,
    SelectRequest,
    decode,
    encode,
)
from .session import wait_alive
from .world import _reply

__all__ = ["Planner", "PlannerServer", "PlannerClient", "planner_prefix", "DEFAULT_PLANNER_TIMEOUT_S"]

log = logging.getLogger(__name__)

#: How long a planner request waits for its reply (gam's ``zenoh=KEY`` default).
DEFAULT_PLANNER_TIMEOUT_S = 60.0


@runtime_checkable
class Planner(Protocol):
    """What :class:`PlannerServer` serves (``begin``, ``name`` and ``needs_instance_ids``
    are optional)."""

    def select(self, request: SelectRequest) -> SelectAnswer: ...


def _valid_prefix(key: str) -> bool:
    return bool(key) and all(valid_chunk(c) for c in key.split("/"))


def planner_prefix(keys: Union[KeySpace, str], key: str) -> str:
    """The key prefix ``--planner zenoh=KEY`` asks: ``<ns>/planner/KEY`` for a bare name,
    KEY itself when it holds a ``/`` (a trailing ``/select`` dropped)."""
    ks = keys if isinstance(keys, KeySpace) else KeySpace(keys)
    if "/" in key:
        prefix = key[: -len("/select")] if key.endswith("/select") else key
    else:
        prefix = f"{ks.namespace}/planner/{key}"
    if not _valid_prefix(prefix):
        raise ValueError(f"`{prefix}` is not a planner key: a planner name or a key prefix without wildcards")
    return prefix


class PlannerServer:
    """Serves ``planner`` under ``<ns>/planner/<name>`` on ``session``, one request at a
    time; a bad request gets an error reply naming the field and the server goes on."""

    def __init__(
        self,
        planner: Any,
        session: zenoh.Session,
        keys: Union[KeySpace, str] = DEFAULT_NAMESPACE,
        name: Optional[str] = None,
    ) -> None:
        if not callable(getattr(planner, "select", None)):
            raise TypeError(f"{type(planner).__name__} has no select(request) method")
        self.planner = planner
        self.session = session
        self.keys = keys if isinstance(keys, KeySpace) else KeySpace(keys)
        own = getattr(planner, "name", None)
        served = name if name is not None else (own if isinstance(own, str) and own else type(planner).__name__.lower())
        if not valid_chunk(served):
            raise ValueError(f"`{served}` is not a planner name (one key chunk: no `/`, wildcards or spaces)")
        self.name = served
        self.prefix = self.keys.planner_prefix(served)
        self._loop: Optional[RequestLoop] = None
        self._token: Any = None

    @property
    def alive_key(self) -> str:
        """``<ns>/alive/planner/<name>``."""
        return self.keys.alive(f"planner/{self.name}")

    def planner_name(self) -> str:
        own = getattr(self.planner, "name", None)
        return own if isinstance(own, str) and own else self.name

    def needs_instance_ids(self) -> bool:
        value = getattr(self.planner, "needs_instance_ids", False)
        if callable(value):
            value = value()
        if not isinstance(value, bool):
            raise InternalError(f"needs_instance_ids is {value!r}, not a bool")
        return value

    def start(self) -> "PlannerServer":
        """Declares ``<prefix>/**`` and the liveliness token, and starts answering."""
        if self._loop is not None:
            raise RuntimeError("this planner is already serving")
        loop = RequestLoop(f"planner {self.name}", self._handle)
        loop.declare(self.session, "planner", f"{self.prefix}/**")
        loop.start()
        self._loop = loop
        self._token = self.session.liveliness().declare_token(self.alive_key)
        log.info("planner `%s` served under `%s`", self.planner_name(), self.prefix)
        return self

    def stop(self) -> None:
        withdraw(self._token, self._loop)
        self._token = None
        self._loop = None

    def __enter__(self) -> "PlannerServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _handle(self, kind: str, q: zenoh.Query) -> bytes:
        key = str(q.key_expr)
        op = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else key
        return self.answer(op, payload_of(q))

    def answer(self, op: str, payload: bytes) -> bytes:
        """The reply to one request on ``<prefix>/<op>`` (raises what is answered as an
        error reply)."""
        if op == "begin":
            req = decode(PlannerBeginRequest, payload)
            begin = getattr(self.planner, "begin", None)
            if begin is not None:
                begin(req.episode)
            info = PlannerInfo(name=self.planner_name(), needs_instance_ids=self.needs_instance_ids())
            return encode(info)
        if op == "select":
            request = SelectRequest.decode(payload)
            if not self.needs_instance_ids():
                request.frame = request.frame.without_instance()
                for c in request.context:
                    c.frame = c.frame.without_instance()
            answer = self.planner.select(request)
            if not isinstance(answer, SelectAnswer):
                raise InternalError(f"select() returned {type(answer).__name__}, not SelectAnswer")
            roles = {s.role for s in answer.selections}
            for qy in request.queries:
                if qy.role not in roles:
                    raise InternalError(f"select() answered no selection for role `{qy.role}`")
            reply = PlannerSelectReply(selections=answer.selections, raw=answer.raw, transcript=answer.transcript)
            try:
                return encode(reply)
            except ProtocolError as e:
                raise InternalError(f"select() returned an answer that does not encode: {e}") from None
        raise ProtocolError(ErrorCode.BAD_REQUEST.value, f"unknown planner request `{op}` (known: begin, select)")


class PlannerClient:
    """Asks the planner at ``key`` (a name under the namespace, or a key prefix with a
    ``/``) as ``gam eval --planner zenoh=KEY`` does."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Union[KeySpace, str] = DEFAULT_NAMESPACE,
        key: str = "py",
        *,
        timeout_s: float = DEFAULT_PLANNER_TIMEOUT_S,
    ) -> None:
        self.session = session
        self.keys = keys if isinstance(keys, KeySpace) else KeySpace(keys)
        self.key = key
        self.prefix = planner_prefix(self.keys, key)
        self.timeout_s = timeout_s
        self.info: Optional[PlannerInfo] = None

    @property
    def needs_instance_ids(self) -> bool:
        """What the served planner said at the last begin (False before the first)."""
        return self.info is not None and self.info.needs_instance_ids

    def wait_alive(self, timeout_s: float = 30.0) -> None:
        """Waits for ``<ns>/alive/planner/<name>`` (for a planner named under the
        namespace)."""
        if "/" in self.key:
            raise ValueError("a planner given by key prefix has no known liveliness token")
        wait_alive(self.session, self.keys.alive(f"planner/{self.key}"), timeout_s)

    def begin(self, episode: str) -> PlannerInfo:
        key = f"{self.prefix}/begin"
        data = query(self.session, key, encode(PlannerBeginRequest(episode=episode)), self.timeout_s)
        self.info = _reply(key, data, lambda b: decode(PlannerInfo, b))
        return self.info

    def select(self, request: SelectRequest) -> PlannerSelectReply:
        """Sends the request with its frames (instance ids whenever the frames have
        them) and checks that every query role got a selection."""
        key = f"{self.prefix}/select"
        data = query(self.session, key, request.encode(instance=True), self.timeout_s)
        reply: PlannerSelectReply = _reply(key, data, lambda b: decode(PlannerSelectReply, b))
        roles = {s.role for s in reply.selections}
        for qy in request.queries:
            if qy.role not in roles:
                raise ProtocolError(
                    ErrorCode.BAD_REQUEST.value, f"`{key}` answered no selection for role `{qy.role}`", "selections"
                )
        return reply
