"""Errors of the gam protocol (PROTOCOL.md "Errors").

- :class:`ProtocolError`: a message that cannot be decoded (or encoded), with the
  protocol's error code and the path of the field it is about; a server answers it as the
  protocol's error reply.
- :class:`RemoteError`: a peer answered a request with an error reply.
- :class:`NoReplyError`: no reply within the timeout.
"""

from __future__ import annotations

import enum
from typing import Optional

__all__ = ["ErrorCode", "GamPeerError", "ProtocolError", "RemoteError", "NoReplyError", "NotAliveError"]


class ErrorCode(str, enum.Enum):
    """The error codes of an error reply (PROTOCOL.md "Errors")."""

    BAD_REQUEST = "bad-request"
    UNSUPPORTED_VERSION = "unsupported-version"
    UNKNOWN_OBJECT = "unknown-object"
    SAFETY_REJECTED = "safety-rejected"
    INVALID_STATE = "invalid-state"
    BUSY = "busy"
    INTERNAL = "internal"

    def __str__(self) -> str:
        return self.value


KNOWN_CODES = frozenset(c.value for c in ErrorCode)


class GamPeerError(Exception):
    """The base of every error this package raises on purpose."""


class ProtocolError(GamPeerError, ValueError):
    """A message that breaks the protocol: its code, what is wrong, and the field's path
    (``targets[0].q_rad[3]``, ``v``, ``blobs.frame.rgb``) when it is about one field."""

    def __init__(self, code: str, message: str, field: Optional[str] = None) -> None:
        super().__init__(message)
        self.code: str = str(code)
        self.message: str = message
        self.field: Optional[str] = field

    def __str__(self) -> str:
        where = f" (field `{self.field}`)" if self.field is not None else ""
        return f"{self.code}: {self.message}{where}"

    def __repr__(self) -> str:
        return f"ProtocolError({self.code!r}, {self.message!r}, field={self.field!r})"


class RemoteError(GamPeerError):
    """An error reply from a peer: ``code``, ``message`` and ``field`` as it sent them, and
    the ``key`` that was asked."""

    def __init__(self, code: str, message: str, field: Optional[str] = None, key: str = "") -> None:
        super().__init__(message)
        self.code: str = str(code)
        self.message: str = message
        self.field: Optional[str] = field
        self.key: str = key

    def __str__(self) -> str:
        where = f" (field `{self.field}`)" if self.field is not None else ""
        on = f"`{self.key}` answered " if self.key else ""
        return f"{on}{self.code}: {self.message}{where}"

    def __repr__(self) -> str:
        return f"RemoteError({self.code!r}, {self.message!r}, field={self.field!r}, key={self.key!r})"


class NoReplyError(GamPeerError, TimeoutError):
    """No reply to a request on ``key`` within ``timeout_s``."""

    def __init__(self, key: str, timeout_s: float) -> None:
        super().__init__(f"no reply from `{key}` within {timeout_s:g} s (is the component running and connected?)")
        self.key: str = key
        self.timeout_s: float = timeout_s


class NotAliveError(GamPeerError, TimeoutError):
    """No liveliness token matching ``key`` appeared within ``timeout_s``."""

    def __init__(self, key: str, timeout_s: float) -> None:
        super().__init__(f"`{key}` is not alive within {timeout_s:g} s")
        self.key: str = key
        self.timeout_s: float = timeout_s
