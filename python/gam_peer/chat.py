"""An OpenAI-compatible chat-completions client for vision-language models (vLLM serving
Molmo2, or any server of ``POST /v1/chat/completions``), with gam's retry policy, and
the encoding of frames as image data URLs.

- :class:`ChatClient` posts one request body and returns the :class:`Completion` (the
  text of ``choices[0].message.content``, ``finish_reason``, ``usage``) or the last
  :class:`ChatError`, with a record of every attempt. Timeouts, refused connections,
  429 and 5xx are retried up to ``retries`` times, waiting
  ``min(backoff_max_s, backoff_initial_s * 2^(n-1))`` with equal jitter, or a
  ``Retry-After`` of at most 60 s when longer; other statuses are not retried. An API
  key goes out as a bearer token and is scrubbed from every message. After
  ``breaker_failures`` calls in a row fail on the transport (those retried errors, after
  their retries), the client takes the server as down: calls fail at once
  (``unavailable``, no attempt) until a background probe of ``GET <base>/v1/models``,
  every ``breaker_probe_s``, gets an answer below 500 (gam's circuit breaker).
- :func:`read_api_key` reads the key from a file or an environment variable.
- :func:`encode_image` writes a u8 [h, w, 3] frame as a PNG (written here, with zlib) or
  JPEG (needs Pillow) data URL, scaled down with a triangle filter so its longer side is
  at most ``max_side_px``.

Only the standard library and numpy.
"""

from __future__ import annotations

import base64
import http.client
import io
import json
import logging
import math
import os
import random
import socket
import ssl
import struct
import threading
import time
import urllib.parse
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

__all__ = [
    "ChatClient",
    "ChatError",
    "Completion",
    "HttpConfig",
    "ImageConfig",
    "Encoded",
    "encode_image",
    "encode_png",
    "encode_jpeg",
    "resize",
    "read_api_key",
    "parse_completion",
    "chat_completions_url",
    "ellipsize",
    "DEFAULT_API_KEY_ENV",
]

log = logging.getLogger("gam_peer.chat")

#: The variable the API key is read from unless configured otherwise (gam's default).
DEFAULT_API_KEY_ENV = "GAM_MOLMO2_API_KEY"
CHAT_COMPLETIONS = "/v1/chat/completions"
#: At most this much of an error body goes into messages.
BODY_CLIP = 300
#: A `Retry-After` longer than this is not waited for (the backoff is used instead).
RETRY_AFTER_MAX_S = 60.0


def ellipsize(text: str, max_chars: int) -> str:
    """``text`` cut to at most ``max_chars`` characters, with ``...`` when cut."""
    return text if len(text) <= max_chars else text[:max_chars] + "..."


def _num(x: float) -> str:
    """A number as Rust's ``{}`` writes an f64 (``60`` for 60.0, ``0.5``)."""
    return f"{x:.0f}" if float(x).is_integer() else repr(float(x))


def chat_completions_url(url: str) -> str:
    """The chat-completions URL of a server: ``url`` when it ends in ``/chat/completions``,
    ``url/chat/completions`` when it ends in ``/v1``, else ``url/v1/chat/completions``."""
    base = url.rstrip("/")
    if base.endswith("/chat/completions"):
        return base
    if base.endswith("/v1"):
        return base + "/chat/completions"
    return base + CHAT_COMPLETIONS


@dataclass
class HttpConfig:
    """How :class:`ChatClient` talks to the server (the ``[http]`` table of gam's Molmo2
    configuration)."""

    connect_timeout_s: float = 5.0
    #: Per attempt: the limit of every socket operation (connect excepted) of the request.
    request_timeout_s: float = 60.0
    retries: int = 3
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 8.0
    #: Extra root certificates (PEM) for an https:// server.
    ca_file: Optional[str] = None
    #: Calls in a row failing on the transport before the server is taken as down; 0: never.
    breaker_failures: int = 3
    #: While the server is taken as down, how often ``GET <base>/v1/models`` is probed.
    breaker_probe_s: float = 5.0


@dataclass
class ImageConfig:
    """How frames are sent (the ``[image]`` table): ``png`` or ``jpeg``, the JPEG quality
    (1-100), and the longest side sent."""

    encoding: str = "png"
    jpeg_quality: int = 90
    max_side_px: int = 1024


# ---------------------------------------------------------------------------------------
# Images


def encode_png(rgb: np.ndarray) -> bytes:
    """An 8-bit RGB PNG of a u8 [h, w, 3] array (no filtering, zlib level 6)."""
    a = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w, _ = a.shape
    rows = np.zeros((h, 1 + 3 * w), np.uint8)  # filter byte 0 (none) per row
    rows[:, 1:] = a.reshape(h, 3 * w)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
        + chunk(b"IEND", b"")
    )


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """A JPEG of a u8 [h, w, 3] array (needs Pillow)."""
    try:
        from PIL import Image  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        raise ValueError("image.encoding=jpeg needs Pillow (pip install pillow); png needs nothing") from None
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), "RGB").save(buf, "JPEG", quality=quality)
    return buf.getvalue()


def _triangle_weights(n_in: int, n_out: int) -> np.ndarray:
    """The [n_out, n_in] weights of a triangle (linear) filter that maps a side of
    ``n_in`` pixels onto ``n_out``, widened by the ratio when shrinking."""
    ratio = n_in / n_out
    support = max(1.0, ratio)
    centres = (np.arange(n_out) + 0.5) * ratio - 0.5
    src = np.arange(n_in)
    w = np.clip(1.0 - np.abs(src[None, :] - centres[:, None]) / support, 0.0, None)
    total = w.sum(axis=1, keepdims=True)
    out: np.ndarray = w / np.where(total > 0, total, 1.0)
    return out


def resize(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """``rgb`` scaled to ``width`` x ``height`` with a triangle filter."""
    h, w, _ = rgb.shape
    a = rgb.astype(np.float64)
    a = np.einsum("oh,hwc->owc", _triangle_weights(h, height), a)
    a = np.einsum("ow,hwc->hoc", _triangle_weights(w, width), a)
    out: np.ndarray = np.clip(np.rint(a), 0, 255).astype(np.uint8)
    return out


@dataclass
class Encoded:
    data_url: str
    width_px: int
    height_px: int
    bytes: int
    mime: str


def encode_image(rgb: np.ndarray, config: ImageConfig) -> Encoded:
    """The configured PNG or JPEG data URL of a frame, scaled so its longer side is at
    most ``max_side_px``."""
    a = np.asarray(rgb)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"expected a u8 [h, w, 3] image, got {a.dtype} {list(a.shape)}")
    h, w, _ = a.shape
    longer = max(w, h)
    if longer > config.max_side_px:
        scale = config.max_side_px / longer
        a = resize(a, max(1, round(w * scale)), max(1, round(h * scale)))
    if config.encoding == "jpeg":
        data, mime = encode_jpeg(a, config.jpeg_quality), "image/jpeg"
    else:
        data, mime = encode_png(a), "image/png"
    url = f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"
    return Encoded(data_url=url, width_px=a.shape[1], height_px=a.shape[0], bytes=len(data), mime=mime)


# ---------------------------------------------------------------------------------------
# The client


@dataclass
class ChatError(Exception):
    """Why one attempt failed: ``timeout``, ``connect``, ``status``, ``bad_answer`` or
    ``other``; ``unavailable`` when the circuit breaker kept the call from going out."""

    kind: str
    message: str
    status: Optional[int] = None

    def __str__(self) -> str:
        return self.message

    @property
    def retryable(self) -> bool:
        if self.kind in ("timeout", "connect"):
            return True
        return self.kind == "status" and self.status is not None and (self.status == 429 or self.status >= 500)


@dataclass
class Completion:
    text: str
    finish_reason: Optional[str]
    usage: Optional[Any]
    model: Optional[str]


def _error_message(body: str) -> str:
    """The message of an OpenAI-style error body (``{"error": {"message": ..}}``,
    vLLM's ``{"message": ..}``), or the body itself, clipped."""
    try:
        v = json.loads(body)
    except ValueError:
        v = None
    msg: Any = None
    if isinstance(v, dict):
        err = v.get("error")
        if isinstance(err, dict) and isinstance(err.get("message"), str):
            msg = err["message"]
        elif isinstance(v.get("message"), str):
            msg = v["message"]
        elif isinstance(err, str):
            msg = err
    return ellipsize((msg if isinstance(msg, str) else body).strip(), BODY_CLIP)


def parse_completion(body: str) -> Completion:
    """``choices[0].message.content`` (a string, or text parts) of a chat completion."""

    def bad(message: str) -> ChatError:
        return ChatError("bad_answer", f"the answer is not a chat completion: {message}")

    try:
        r = json.loads(body)
    except ValueError as e:
        raise bad(f"{e}: {ellipsize(body.strip(), BODY_CLIP)}") from None
    if not isinstance(r, dict) or not isinstance(r.get("choices"), list):
        raise bad(f"no `choices` list: {ellipsize(body.strip(), BODY_CLIP)}")
    if not r["choices"]:
        raise bad("`choices` is empty")
    choice = r["choices"][0]
    message = choice.get("message") if isinstance(choice, dict) else None
    if not isinstance(message, dict):
        raise bad("`choices[0].message` is missing")
    content = message.get("content")
    if content is None:
        raise bad("`choices[0].message.content` is null")
    if isinstance(content, str):
        text = content
    elif isinstance(content, list):
        text = "".join(
            p["text"]
            for p in content
            if isinstance(p, dict) and p.get("type") == "text" and isinstance(p.get("text"), str)
        )
    else:
        raise bad("`choices[0].message.content` is neither text nor a list of parts")
    finish = choice.get("finish_reason")
    model = r.get("model")
    return Completion(
        text=text,
        finish_reason=finish if isinstance(finish, str) else None,
        usage=r.get("usage"),
        model=model if isinstance(model, str) else None,
    )


def read_api_key(env: str = DEFAULT_API_KEY_ENV, file: Optional[str] = None) -> Optional[str]:
    """The API key: from ``file`` when given (it must exist and not be empty), else the
    variable ``env`` when set and not empty, else none. The errors name the file, never
    the key."""
    if file:
        try:
            key = Path(file).read_text().strip()
        except OSError as e:
            raise ValueError(f"`auth.api_key_file` {file}: cannot read: {e}") from None
        if not key:
            raise ValueError(f"`auth.api_key_file` {file}: the file is empty")
        return key
    value = os.environ.get(env, "").strip()
    return value or None


class ChatClient:
    """POSTs chat-completions requests to one endpoint with gam's retry policy; the API
    key is sent as a bearer token and never appears in messages or records."""

    def __init__(self, endpoint: str, config: HttpConfig, key: Optional[str]) -> None:
        self.endpoint = endpoint
        self.config = config
        self._key = key
        parts = urllib.parse.urlsplit(endpoint)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"`url`: `{endpoint}` is not an http:// or https:// URL")
        self._https = parts.scheme == "https"
        self._host = parts.hostname
        self._port = parts.port or (443 if self._https else 80)
        self._path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
        self._ssl: Optional[ssl.SSLContext] = None
        # The circuit breaker: failures in a row, when it opened, state changes not yet
        # handed to a record.
        self._breaker = threading.Lock()
        self._failures = 0
        self._open_since: Optional[float] = None
        self._transitions: list[str] = []
        if self._https:
            self._ssl = ssl.create_default_context()
            if config.ca_file:
                try:
                    self._ssl.load_verify_locations(config.ca_file)
                except (OSError, ssl.SSLError) as e:
                    raise ValueError(f"`http.ca_file` {config.ca_file}: {e}") from None

    @property
    def has_key(self) -> bool:
        return self._key is not None

    def _redact(self, text: str) -> str:
        return text.replace(self._key, "<api key>") if self._key else text

    def _connection(self, timeout_s: float) -> http.client.HTTPConnection:
        """A connection to the endpoint's host (TLS for https://), not yet opened."""
        if self._https:
            return http.client.HTTPSConnection(self._host, self._port, timeout=timeout_s, context=self._ssl)
        return http.client.HTTPConnection(self._host, self._port, timeout=timeout_s)

    def _attempt(self, body: bytes) -> tuple[Optional[int], Optional[float], Union[Completion, ChatError]]:
        """One POST: (status, Retry-After seconds, the completion or the error)."""
        headers = {"Content-Type": "application/json", "Accept": "application/json"}
        if self._key:
            headers["Authorization"] = f"Bearer {self._key}"
        conn = self._connection(self.config.connect_timeout_s)
        try:
            try:
                conn.connect()
            except (TimeoutError, socket.timeout):
                return (
                    None,
                    None,
                    ChatError(
                        "connect", f"cannot connect: no connection within {_num(self.config.connect_timeout_s)} s"
                    ),
                )
            except OSError as e:
                return None, None, ChatError("connect", self._redact(f"cannot connect: {e}"))
            if conn.sock is not None:
                conn.sock.settimeout(self.config.request_timeout_s)
            try:
                conn.request("POST", self._path, body=body, headers=headers)
                response = conn.getresponse()
                status = response.status
                retry_after = response.getheader("Retry-After")
                text = response.read().decode("utf-8", errors="replace")
            except (TimeoutError, socket.timeout):
                timeout = _num(self.config.request_timeout_s)
                return None, None, ChatError("timeout", f"no answer within {timeout} s (timeout)")
            except (OSError, http.client.HTTPException) as e:
                return None, None, ChatError("other", self._redact(f"request failed: {type(e).__name__}: {e}"))
        finally:
            conn.close()
        retry_after_s: Optional[float] = None
        try:
            retry_after_s = float(retry_after.strip()) if retry_after else None
        except ValueError:
            retry_after_s = None
        if retry_after_s is not None and not (math.isfinite(retry_after_s) and retry_after_s >= 0):
            retry_after_s = None
        if not 200 <= status < 300:
            return (
                status,
                retry_after_s,
                ChatError("status", f"HTTP {status}: {self._redact(_error_message(text))}", status),
            )
        try:
            return status, None, parse_completion(text)
        except ChatError as e:
            return status, None, ChatError(e.kind, self._redact(e.message))

    def backoff_s(self, retry: int, retry_after_s: Optional[float]) -> float:
        """The wait before retry ``retry`` (1-based): ``initial * 2^(retry-1)`` capped at
        ``backoff_max_s``, half fixed and half random; a ``Retry-After`` of at most a
        minute is honoured when longer."""
        exp = self.config.backoff_initial_s * 2.0 ** min(max(retry - 1, 0), 30)
        capped = min(exp, self.config.backoff_max_s)
        jittered = capped * (0.5 + 0.5 * random.random())
        if retry_after_s is not None and retry_after_s <= RETRY_AFTER_MAX_S:
            return max(jittered, retry_after_s)
        return jittered

    def take_breaker_transitions(self) -> list[str]:
        """The circuit breaker's state changes since the last call, each once: "opened
        after N calls in a row failed on the transport (last: ...)" or "closed: ..."."""
        with self._breaker:
            out, self._transitions = self._transitions, []
        return out

    def _record(self, error: Optional[ChatError]) -> None:
        with self._breaker:
            if self._open_since is not None:
                return
            if error is None or not error.retryable:
                self._failures = 0
                return
            self._failures += 1
            if self.config.breaker_failures == 0 or self._failures < self.config.breaker_failures:
                return
            self._open_since = time.monotonic()
            t = f"opened after {self._failures} calls in a row failed on the transport (last: {error})"
            self._transitions.append(t)
        log.warning("%s: circuit breaker %s", self.endpoint, t)
        threading.Thread(target=self._probe, name="gam-chat-probe", daemon=True).start()

    def _probe(self) -> None:
        """While the breaker is open: ``GET <base>/v1/models`` every ``breaker_probe_s``;
        the first answer below 500 closes it."""
        path = self._path.split("?")[0]
        suffix = "/chat/completions"
        models = (path[: -len(suffix)] if path.endswith(suffix) else path.rstrip("/")) + "/models"
        timeout = max(self.config.connect_timeout_s, self.config.breaker_probe_s)
        while True:
            time.sleep(self.config.breaker_probe_s)
            conn = self._connection(timeout)
            try:
                conn.request("GET", models, headers={"Authorization": f"Bearer {self._key}"} if self._key else {})
                status = conn.getresponse().status
            except (OSError, http.client.HTTPException):
                status = None
            finally:
                conn.close()
            if status is not None and status < 500:
                with self._breaker:
                    since = self._open_since if self._open_since is not None else time.monotonic()
                    self._open_since, self._failures = None, 0
                    t = f"closed: the server answered a probe after {time.monotonic() - since:.1f} s"
                    self._transitions.append(t)
                log.info("%s: circuit breaker %s", self.endpoint, t)
                return

    def complete(self, request: dict[str, Any]) -> tuple[Union[Completion, ChatError], list[dict[str, Any]]]:
        """Posts ``request`` with the retry policy: the completion or the last error, and
        every attempt (``attempt``, ``status``, ``latency_ms``, ``error``, ``retry_in_s``).
        While the circuit breaker is open: an ``unavailable`` error and no attempt."""
        with self._breaker:
            since = self._open_since
        if since is not None:
            message = (
                f"the server is taken as down: {self.config.breaker_failures} calls in a row failed on the "
                f"transport {time.monotonic() - since:.1f} s ago; failing at once until it answers a probe "
                "(`http.breaker_failures`, `http.breaker_probe_s`)"
            )
            return ChatError("unavailable", message), []
        result, attempts = self._complete_with_retries(request)
        self._record(result if isinstance(result, ChatError) else None)
        return result, attempts

    def _complete_with_retries(
        self, request: dict[str, Any]
    ) -> tuple[Union[Completion, ChatError], list[dict[str, Any]]]:
        body = json.dumps(request).encode("utf-8")
        attempts: list[dict[str, Any]] = []
        n = 0
        while True:
            n += 1
            t = time.perf_counter()
            status, retry_after_s, result = self._attempt(body)
            latency_ms = (time.perf_counter() - t) * 1e3
            error = result if isinstance(result, ChatError) else None
            again = error is not None and error.retryable and n <= self.config.retries
            retry_in_s = self.backoff_s(n, retry_after_s) if again else None
            if error is not None:
                log.warning("%s: attempt %d failed (retry in %s s): %s", self.endpoint, n, retry_in_s, error)
            attempts.append(
                {
                    "attempt": n,
                    "status": status,
                    "latency_ms": latency_ms,
                    "error": str(error) if error is not None else None,
                    "retry_in_s": retry_in_s,
                }
            )
            if retry_in_s is None:
                return result, attempts
            time.sleep(retry_in_s)
