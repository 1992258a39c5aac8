"""zenoh sessions with the protocol's defaults (PROTOCOL.md "Transport"): peer mode,
listening on loopback only (an ephemeral port unless told), multicast scouting off; or a
standard zenoh JSON5 config file, with ``listen`` / ``connect`` added to it."""

from __future__ import annotations

import json
import logging
import socket
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Union

import zenoh

from .errors import NotAliveError

__all__ = ["DEFAULT_PORT", "DEFAULT_LISTEN", "SessionConfig", "open_session", "wait_alive", "loopback", "free_port"]

log = logging.getLogger(__name__)

#: The TCP port a serving component listens on unless told otherwise.
DEFAULT_PORT = 7447
#: What a session listens on by default: loopback, an ephemeral port.
DEFAULT_LISTEN = "tcp/127.0.0.1:0"

Mode = Literal["peer", "client", "router"]


def loopback(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{port}"


def free_port() -> int:
    """A loopback TCP port that was free a moment ago (the OS picks it), for a component
    to listen on."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class SessionConfig:
    """How to open a session. With ``config_file`` the file is the whole zenoh config and
    ``listen`` / ``connect`` are added to it when given."""

    mode: Mode = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: Optional[Path] = None

    def to_zenoh(self) -> zenoh.Config:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"zenoh mode `{self.mode}`: expected peer, client or router")
        if self.config_file is not None:
            try:
                config = zenoh.Config.from_file(str(self.config_file))
            except Exception as e:  # zenoh raises ZError with the parser's message
                raise ValueError(f"zenoh config file {self.config_file}: {e}") from None
            if self.listen:
                config.insert_json5("listen/endpoints", json.dumps(self.listen))
        else:
            config = zenoh.Config()
            config.insert_json5("scouting/multicast/enabled", "false")
            config.insert_json5("mode", json.dumps(self.mode))
            # The default peer listens on every interface: always say where.
            config.insert_json5("listen/endpoints", json.dumps(self.listen or [DEFAULT_LISTEN]))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(self.connect))
        return config


def open_session(
    *,
    listen: Union[str, Sequence[str], None] = None,
    connect: Union[str, Sequence[str], None] = None,
    mode: Mode = "peer",
    config_file: Union[str, Path, None] = None,
) -> zenoh.Session:
    """Opens a zenoh session: peer mode on loopback (``tcp/127.0.0.1:0`` unless
    ``listen`` says), multicast scouting off, connecting to ``connect``."""

    def as_list(v: Union[str, Sequence[str], None]) -> list[str]:
        if v is None:
            return []
        return [v] if isinstance(v, str) else list(v)

    cfg = SessionConfig(
        mode=mode,
        listen=as_list(listen),
        connect=as_list(connect),
        config_file=Path(config_file) if config_file is not None else None,
    )
    session = zenoh.open(cfg.to_zenoh())
    log.debug("zenoh session %s open (listen %s, connect %s)", session.info.zid(), cfg.listen, cfg.connect)
    return session


def wait_alive(session: zenoh.Session, key: str, timeout_s: float) -> None:
    """Waits until a liveliness token matching ``key`` exists (NotAliveError after
    ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while True:
        for reply in session.liveliness().get(key, timeout=0.5):
            if reply.ok is not None:
                return
        if time.monotonic() >= deadline:
            raise NotAliveError(key, timeout_s)
        time.sleep(0.05)
