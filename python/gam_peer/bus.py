"""Requests and replies over zenoh: a query that expects one reply (error replies
raised as :class:`~gam_peer.errors.RemoteError`), and the request loop of a server that
answers the queries of several keys one at a time, in arrival order, on one thread
(PROTOCOL.md "Errors": a request that cannot be served gets an error reply and the
server keeps serving)."""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Any, Optional, Union

import zenoh

from . import codec
from .errors import ErrorCode, GamPeerError, NoReplyError, ProtocolError, RemoteError
from .messages import ErrorReply

__all__ = ["query", "error_reply_for", "InternalError", "RequestLoop"]

log = logging.getLogger(__name__)


class InternalError(GamPeerError):
    """A failure inside a server (answered as ``internal``)."""


def _remote_error(key: str, payload: bytes) -> Exception:
    try:
        reply = ErrorReply.from_json(codec.decode_json(payload))
    except ProtocolError as e:
        return ProtocolError(e.code, f"`{key}` answered with an undecodable error reply: {e.message}", e.field)
    return RemoteError(reply.error.code, reply.error.message, reply.error.field, key)


def query(
    session: zenoh.Session,
    selector: str,
    payload: Optional[bytes] = None,
    timeout_s: float = 10.0,
) -> bytes:
    """Sends a query (``ConsolidationMode.NONE``) and returns the first reply's payload.
    An error reply raises RemoteError (or ProtocolError when it does not decode); no reply
    within ``timeout_s`` raises NoReplyError."""
    key = selector.split("?", 1)[0]
    replies = session.get(
        selector,
        payload=payload,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    for reply in replies:
        ok = reply.ok
        if ok is not None:
            return ok.payload.to_bytes()
        err = reply.err
        raise _remote_error(key, err.payload.to_bytes() if err is not None else b"")
    raise NoReplyError(key, timeout_s)


def error_reply_for(exc: BaseException) -> ErrorReply:
    """The error reply that answers ``exc``: a ProtocolError or a RemoteError (a peer's
    error, passed on) with its own code, message and field; anything else ``internal``."""
    if isinstance(exc, (ProtocolError, RemoteError)):
        return ErrorReply.of(exc.code, exc.message, exc.field)
    if isinstance(exc, NoReplyError):
        return ErrorReply.of(ErrorCode.INTERNAL, str(exc))
    return ErrorReply.of(ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)


Handler = Callable[[str, zenoh.Query], Union[bytes, bytearray]]


class RequestLoop:
    """Answers the queries of several queryables on one thread, one at a time, in
    arrival order. ``handler(kind, query)`` returns the reply's payload or raises; what
    it raises is answered as an error reply (:func:`error_reply_for`)."""

    def __init__(self, name: str, handler: Handler) -> None:
        self._name = name
        self._handler = handler
        self._queue: "queue.Queue[Optional[tuple[str, zenoh.Query]]]" = queue.Queue()
        self._thread: Optional[threading.Thread] = None
        self._queryables: list[Any] = []
        self._stopping = False

    def declare(self, session: zenoh.Session, kind: str, key: str) -> None:
        """Serves ``key``; its queries reach the handler as ``kind``."""

        def on_query(q: zenoh.Query) -> None:
            # Runs on a zenoh thread: never block here.
            self._queue.put((kind, q))

        self._queryables.append(session.declare_queryable(key, on_query))

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stops serving: no new queries; the one being answered is finished."""
        self._stopping = True
        for q in self._queryables:
            try:
                q.undeclare()
            except Exception as e:  # the session may be closed already
                log.debug("undeclaring a queryable: %s", e)
        self._queryables.clear()
        self._queue.put(None)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._thread = None

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                break
            kind, q = item
            try:
                if self._stopping:
                    continue
                self._answer(kind, q)
            finally:
                try:
                    q.drop()  # type: ignore[no-untyped-call]
                except Exception as e:
                    log.debug("dropping a query: %s", e)
        # Queries that arrived while stopping are finalised without a reply.
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                try:
                    item[1].drop()  # type: ignore[no-untyped-call]
                except Exception:
                    pass
        log.debug("%s: request loop stopped", self._name)

    def _answer(self, kind: str, q: zenoh.Query) -> None:
        key = str(q.key_expr)
        try:
            payload = self._handler(kind, q)
        except Exception as e:
            reply = error_reply_for(e)
            if reply.error.code == ErrorCode.INTERNAL.value and not isinstance(e, (RemoteError, InternalError)):
                log.exception("%s: request on `%s` failed", self._name, key)
            else:
                log.warning("%s: request on `%s` refused: %s", self._name, key, e)
            try:
                q.reply_err(codec.encode_json(reply.to_json()))
            except Exception as send:
                log.warning("%s: sending the error reply on `%s` failed: %s", self._name, key, send)
            return
        try:
            q.reply(q.key_expr, bytes(payload))
        except Exception as send:
            log.warning("%s: sending the reply on `%s` failed: %s", self._name, key, send)


def payload_of(q: zenoh.Query) -> bytes:
    """The query's payload (empty when it has none)."""
    p = q.payload
    return p.to_bytes() if p is not None else b""


def withdraw(token: Any, loop: Optional[RequestLoop]) -> None:
    """Stops a server: undeclares its liveliness token first (so clients see it gone),
    then stops its request loop. Either may be ``None`` (never started)."""
    if token is not None:
        try:
            token.undeclare()
        except Exception as e:  # noqa: BLE001 - a closing session may refuse; nothing to do
            log.debug("undeclaring the token: %s", e)
    if loop is not None:
        loop.stop()
