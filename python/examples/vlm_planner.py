"""A planner around any OpenAI-compatible vision-language model endpoint (Molmo2 behind
vLLM, or anything that answers chat completions with images), in Python: a template for
planner logic of one's own. It asks what gam's `--planner molmo2=URL` asks, with the same
prompts, and reads the answer the same way (PROTOCOL.md "Planner over HTTP"). The HTTP
client and image encoding are `gam_peer.chat`, the answer parser `gam_peer.pointing`;
what is here is the planner: its configuration, its prompts and what it makes of an
answer.

Per target query of a step, one chat-completions request whose user message holds the
step's context frames (oldest first) and then the current frame, each after a caption
line ("Image 2 is the current image, taken at t = 3.2 s."), then the query form's prompt
("Point to the red block in image 2.\\nPlease say 'There are none.' if it is not in the
image."). The points of the first object on the current image are the selection;
"There are none." is a `none` selection. For a `start_position` query an answer that
points only on an earlier image taken from the current view (same camera, intrinsics and
pose) has those points used on the current image (`map_context_points`). An answer
without a usable point (none on the current image, nothing readable, cut at
`max_tokens`, or a first point whose depth puts it more than 3 cm below the table) is
asked again up to `retries_unusable` times with a follow-up quoting it; then the
selection fails, as an HTTP error and an unreachable endpoint do (the protocol's
`internal` error reply). Every request and answer (images described, never their bytes)
goes back in the reply's `transcript`, which gam records as `planner_exchange` entries.

    gam-peer serve-planner python/examples/vlm_planner.py:VlmPlanner --name py \\
        --set url=http://gpu-server:8000 [--set model=allenai/Molmo2-8B] [--set config=molmo2.toml]
    python python/examples/vlm_planner.py --url http://gpu-server:8000 --name py    # the same
    gam eval --planner zenoh=py --connect tcp/127.0.0.1:7447

Both listen on `tcp/127.0.0.1:7447` unless `--listen` says otherwise (and take
`--connect`, `--namespace`).

Options (`--set KEY=VALUE`): `config` (a TOML file in the format of gam's
`planners/molmo2.example.toml`, read first; Python 3.11+), then `url`, `model`,
`max_tokens`, `temperature`, `retries_unusable`, `map_context_points` (`true`, `false`),
`image.encoding` (`png`, `jpeg`; jpeg needs Pillow), `image.jpeg_quality`,
`image.max_side_px`, `http.connect_timeout_s`, `http.request_timeout_s`, `http.retries`,
`http.backoff_initial_s`, `http.backoff_max_s`, `http.ca_file`, `http.breaker_failures`,
`http.breaker_probe_s` (the circuit breaker: after that many calls in a row fail on the
transport, selections fail at once until `GET /v1/models` answers), `auth.api_key_env`
(default `GAM_MOLMO2_API_KEY`), `auth.api_key_file`, `prompts.<form>` (templates with
`{query}`, `{current}`, `{in_current}`, `{instruction}`, `{images}`, `{one_of}`,
`{spot}`). The API key is sent as a bearer token and never logged or recorded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Optional, Union

import numpy as np

from gam_peer import messages as m
from gam_peer.chat import (
    DEFAULT_API_KEY_ENV,
    ChatClient,
    ChatError,
    Encoded,
    HttpConfig,
    ImageConfig,
    chat_completions_url,
    ellipsize,
    encode_image,
    encode_jpeg,
    read_api_key,
)
from gam_peer.cli import PeerEnv
from gam_peer.errors import ErrorCode, ProtocolError
from gam_peer.planner import PlannerServer
from gam_peer.pointing import ImageInfo, ParsedAnswer, parse_answer
from gam_peer.session import DEFAULT_PORT, loopback, open_session

__all__ = ["VlmConfig", "VlmPlanner", "VlmError", "PromptWords", "render", "one_of", "spot", "same_view"]

log = logging.getLogger("vlm_planner")

#: The model the vLLM recipe serves (`vllm serve allenai/Molmo2-8B`).
DEFAULT_MODEL = "allenai/Molmo2-8B"
TEMPLATE_VARIABLES = ("query", "current", "in_current", "instruction", "images", "one_of", "spot")
FORMS = ("object", "covering_cup", "start_position", "any_remaining", "free_spot")

_NONE_LINE = "\nPlease say 'There are none.' if it is not in the image."
#: The prompt template of each query form (gam's Molmo2 planner's defaults).
DEFAULT_PROMPTS: dict[str, str] = {
    "object": "Point to {query}{in_current}." + _NONE_LINE,
    "covering_cup": "Point to {query}{in_current}. The earlier images show where everything was before." + _NONE_LINE,
    "start_position": (
        "Point to the spot on the table in image {current} that is {query}; the earlier images show it there."
        + _NONE_LINE
    ),
    # A VLM reads "an object that is not in the bin" literally: {one_of} names the candidates.
    "any_remaining": "Point to {query}{in_current}{one_of}." + _NONE_LINE,
    # A scenario's "front right of the table" is the robot's frame: {spot} says where it is in the image.
    "free_spot": "Point to {spot}." + _NONE_LINE,
}


def _num(x: float) -> str:
    """A number as Rust's ``{}`` writes an f64 (``60`` for 60.0, ``0.5``)."""
    return f"{x:.0f}" if float(x).is_integer() else repr(float(x))


class VlmError(ProtocolError):
    """A selection the planner cannot make: answered as the protocol's ``internal``
    error with this message."""

    def __init__(self, message: str) -> None:
        super().__init__(ErrorCode.INTERNAL.value, message)


# ---------------------------------------------------------------------------------------
# Configuration


@dataclass
class AuthConfig:
    api_key_env: str = DEFAULT_API_KEY_ENV
    api_key_file: Optional[str] = None


@dataclass
class VlmConfig:
    """What gam's Molmo2 planner is configured by (its TOML file's keys)."""

    url: str = ""
    model: str = DEFAULT_MODEL
    max_tokens: int = 256
    temperature: float = 0.0
    #: How many times a query is asked again, with a follow-up saying what was wrong, when
    #: the answer has no usable point.
    retries_unusable: int = 2
    #: For `start_position` queries: an answer pointing only on an earlier image taken
    #: from the current view has its points used on the current image (a place has the
    #: same pixel under a fixed camera).
    map_context_points: bool = True
    image: ImageConfig = field(default_factory=ImageConfig)
    http: HttpConfig = field(default_factory=HttpConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    prompts: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_PROMPTS))

    def endpoint(self) -> str:
        """The chat-completions URL of ``url`` (see :func:`gam_peer.chat.chat_completions_url`)."""
        return chat_completions_url(self.url)

    # --- loading -----------------------------------------------------------------------

    def set(self, key: str, value: Any, source: str) -> None:
        """Sets one dotted key (``image.encoding``) from a string (``--set``) or a TOML
        value; the error names ``source`` and the key."""
        section, _, name = key.rpartition(".")
        if section == "prompts":
            if name not in FORMS:
                raise ValueError(f"{source}: `{key}`: unknown query form (known: {', '.join(FORMS)})")
            self.prompts[name] = _typed(value, str, source, key)
            return
        target: Any = {"": self, "image": self.image, "http": self.http, "auth": self.auth}.get(section)
        fields = {f.name: f for f in dataclasses.fields(target)} if target is not None else {}
        if name not in fields or (target is self and name in ("image", "http", "auth", "prompts")):
            raise ValueError(f"{source}: unknown key `{key}` (known: {', '.join(option_keys())})")
        default = getattr(type(target)(), name)
        kind: type = type(default) if default is not None else str
        setattr(target, name, _typed(value, kind, source, key))

    @classmethod
    def from_options(cls, options: dict[str, str], source: str = "--set") -> "VlmConfig":
        """A configuration from ``--set`` options: ``config=FILE.toml`` first, then the
        other keys over it; checked."""
        config = cls.load(Path(options["config"])) if options.get("config") else cls()
        for key, value in options.items():
            if key != "config":
                config.set(key, value, source)
        config.check(source)
        return config

    @classmethod
    def load(cls, path: Path) -> "VlmConfig":
        """Reads a TOML file in the format of gam's ``molmo2.example.toml``."""
        try:
            import tomllib
        except ImportError:  # Python 3.10
            raise ValueError(f"{path}: reading a TOML configuration needs Python 3.11 (tomllib)") from None
        try:
            data = tomllib.loads(path.read_text())
        except OSError as e:
            raise ValueError(f"{path}: cannot read: {e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{path}: {e}") from None
        config = cls()
        for key, value in data.items():
            if isinstance(value, dict):
                if key not in ("image", "http", "auth", "prompts"):
                    raise ValueError(f"{path}: unknown table `[{key}]` (known: image, http, auth, prompts)")
                for sub, v in value.items():
                    config.set(f"{key}.{sub}", v, str(path))
            else:
                config.set(key, value, str(path))
        config.check(str(path))
        return config

    def check(self, source: str) -> None:
        """Refuses a value gam's planner refuses, naming ``source`` and the key."""

        def bad(key: str, message: str) -> ValueError:
            return ValueError(f"{source}: `{key}`: {message}")

        if not self.url.strip():
            raise bad("url", "give the server's URL (`http://host:8000`)")
        if not self.url.startswith(("http://", "https://")):
            raise bad("url", f"`{self.url}` is not an http:// or https:// URL")
        if not self.model.strip():
            raise bad("model", "must not be empty")
        if self.max_tokens < 1:
            raise bad("max_tokens", "must be at least 1")
        if not (math.isfinite(self.temperature) and self.temperature >= 0):
            raise bad("temperature", f"expected a number >= 0, got {_num(self.temperature)}")
        if self.image.encoding not in ("png", "jpeg"):
            raise bad("image.encoding", f"expected png or jpeg, got `{self.image.encoding}`")
        if not 1 <= self.image.jpeg_quality <= 100:
            raise bad("image.jpeg_quality", f"expected 1-100, got {self.image.jpeg_quality}")
        if self.image.max_side_px < 16:
            raise bad("image.max_side_px", f"expected at least 16, got {self.image.max_side_px}")
        h = self.http
        for key in ("connect_timeout_s", "request_timeout_s", "backoff_max_s"):
            key, v = f"http.{key}", getattr(h, key)
            if not (math.isfinite(v) and v > 0):
                raise bad(key, f"expected seconds > 0, got {_num(v)}")
        if not (math.isfinite(h.backoff_initial_s) and h.backoff_initial_s >= 0):
            raise bad("http.backoff_initial_s", f"expected seconds >= 0, got {_num(h.backoff_initial_s)}")
        if not 0 <= self.retries_unusable <= 10:
            raise bad("retries_unusable", f"0 to 10, got {self.retries_unusable}")
        if not 0 <= h.retries <= 20:
            raise bad("http.retries", f"0 to 20, got {h.retries}")
        if h.breaker_failures < 0:
            raise bad("http.breaker_failures", f"expected 0 or more, got {h.breaker_failures}")
        if not (math.isfinite(h.breaker_probe_s) and h.breaker_probe_s > 0):
            raise bad("http.breaker_probe_s", f"expected seconds > 0, got {_num(h.breaker_probe_s)}")
        for form in FORMS:
            unknown = unknown_variables(self.prompts[form])
            if unknown:
                raise bad(
                    f"prompts.{form}",
                    f"unknown variable `{{{unknown[0]}}}` (known: {', '.join(TEMPLATE_VARIABLES)})",
                )


def option_keys() -> list[str]:
    """Every key ``--set`` takes."""
    c = VlmConfig()
    keys = ["config", "url", "model", "max_tokens", "temperature", "retries_unusable", "map_context_points"]
    for section in ("image", "http", "auth"):
        keys += [f"{section}.{f.name}" for f in dataclasses.fields(getattr(c, section))]
    return keys + [f"prompts.{form}" for form in FORMS]


def _typed(value: Any, kind: type, source: str, key: str) -> Any:
    """``value`` (a string from ``--set`` or a TOML value) as ``kind``."""
    if isinstance(value, str) and kind is bool:
        word = value.strip().lower()
        if word not in ("true", "false"):
            raise ValueError(f"{source}: `{key}`: expected true or false, got `{value}`")
        return word == "true"
    if isinstance(value, str) and kind is not str:
        try:
            return kind(value.strip())
        except ValueError:
            raise ValueError(f"{source}: `{key}`: expected {kind.__name__}, got `{value}`") from None
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ValueError(f"{source}: `{key}`: expected {kind.__name__}, got {value!r}")
    return value


@dataclass
class PromptWords:
    """What a query's prompt says besides its text: the ``{instruction}``, ``{one_of}``
    and ``{spot}`` template variables, already phrased."""

    instruction: str = ""
    one_of: str = ""
    spot: str = ""


def render(template: str, *, query: str, current: int, images: int, words: Optional[PromptWords] = None) -> str:
    """Fills a template; ``{{`` and ``}}`` write a literal brace, an unknown variable
    stays as written. ``{in_current}`` is `` in image N`` when there are several images,
    else empty; an empty ``{spot}`` is ``{query}{in_current}``."""
    words = words or PromptWords()
    in_current = f" in image {current}" if images > 1 else ""
    values = {
        "query": query,
        "current": str(current),
        "images": str(images),
        "instruction": words.instruction,
        "in_current": in_current,
        "one_of": words.one_of,
        "spot": words.spot or query + in_current,
    }
    return _VARIABLE.sub(lambda v: values[v[1]] if v[1] else v[0][0], template)


#: ``{{``, ``}}`` (a literal brace) or a known variable.
_VARIABLE = re.compile(r"\{\{|\}\}|\{(" + "|".join(TEMPLATE_VARIABLES) + r")\}")


def unknown_variables(template: str) -> list[str]:
    """The variables a template names that are not known, in order."""
    return [
        v[1] for v in re.finditer(r"\{\{|\{([^}]*)\}", template) if v[1] is not None and v[1] not in TEMPLATE_VARIABLES
    ]


# ---------------------------------------------------------------------------------------
# The planner


@dataclass
class PromptImage:
    rgb: np.ndarray
    #: What it is (``start``, ``step:red_block:end``, ``current``).
    label: str
    stamp_s: Optional[float]
    current: bool
    #: Taken by the same camera from the same pose as the current frame: its pixels are
    #: the current image's.
    same_view: bool = False


def caption(index: int, image: PromptImage, current_stamp_s: Optional[float]) -> str:
    """The text line before image ``index`` (1-based)."""
    when = ""
    if image.stamp_s is not None:
        when = f", taken at t = {image.stamp_s:.1f} s"
        if current_stamp_s is not None and not image.current:
            when += f" ({max(current_stamp_s - image.stamp_s, 0.0):.1f} s before the current image)"
    if image.current:
        return f"Image {index} is the current image{when}."
    return f"Image {index} is an earlier image (`{image.label}`){when}."


def one_of(query: m.TargetQuery, objects: list[m.ObjectDescription]) -> str:
    """``{one_of}``: an ``any_remaining`` query's candidates in words from the object
    descriptions (``the yellow block``; an id not described is its words, ``the purple
    block``); empty without candidates or for another form."""
    if query.form != "any_remaining" or not query.candidates:
        return ""
    described = {o.id: o for o in objects}
    names = [
        f"the {described[c].color} {described[c].kind}" if c in described else f"the {c.replace('_', ' ')}"
        for c in query.candidates
    ]
    return f" (one of: {', '.join(names)}; no other object counts)"


def table_extent_px(frame: m.Frame) -> Optional[tuple[float, float, float, float]]:
    """The table's extent in the image: the 2nd and 98th percentile columns and rows of the
    pixels (every 4th each way) whose depth back-projects within 1 cm of z = 0; None with
    fewer than 50 such pixels."""
    i = frame.header.intrinsics
    depth = np.asarray(frame.depth, dtype=np.float64)[::4, ::4]
    rows, cols = np.mgrid[0 : frame.depth.shape[0] : 4, 0 : frame.depth.shape[1] : 4]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
    d, r, c = depth[valid], rows[valid].astype(np.float64), cols[valid].astype(np.float64)
    T = frame.header.T_base_camera.matrix()
    cam = np.stack([(c - i.cx_px) / i.fx_px * d, (r - i.cy_px) / i.fy_px * d, d])
    z = T[2, :3] @ cam + T[2, 3]
    on = np.abs(z) < 0.01
    if int(on.sum()) < 50:
        return None

    def pct(v: np.ndarray, q: float) -> float:
        v = np.sort(v)
        return float(v[int(math.floor((len(v) - 1) * q + 0.5))])

    return (pct(c[on], 0.02), pct(c[on], 0.98), pct(r[on], 0.02), pct(r[on], 0.98))


def spot(query: m.TargetQuery, frame: m.Frame, current: int, images: int) -> str:
    """``{spot}``: a ``free_spot`` query's ``position_m`` on the table (z = 0) in image
    terms by the frame's camera, within the table's extent in the image
    (:func:`table_extent_px`; the whole image without table pixels): a third across and
    a half down (``the free spot in the upper left part of the table in image 2``, or
    ``the free spot on the table in the upper left of image 2`` without table pixels;
    ``the image`` with one image); empty when it has no position or does not project into
    the image."""
    if query.form != "free_spot" or query.position_m is None:
        return ""
    intrinsics = frame.header.intrinsics
    w, h = intrinsics.width_px, intrinsics.height_px
    p = m.project(intrinsics, frame.header.T_base_camera, [query.position_m[0], query.position_m[1], 0.0])
    if p is None or not (-0.5 <= p.x_px < w - 0.5 and -0.5 <= p.y_px < h - 0.5):
        return ""
    table = table_extent_px(frame)
    x0, x1, y0, y1 = table if table is not None else (-0.5, w - 0.5, -0.5, h - 0.5)

    def fraction(v: float, lo: float, hi: float) -> float:
        return (v - lo) / (hi - lo) if hi > lo else 0.5

    fx = fraction(p.x_px, x0, x1)
    across = "left" if fx < 1 / 3 else "centre" if fx < 2 / 3 else "right"
    down = "upper" if fraction(p.y_px, y0, y1) < 0.5 else "lower"
    where = f"image {current}" if images > 1 else "the image"
    if table is not None:
        return f"the free spot in the {down} {across} part of the table in {where}"
    return f"the free spot on the table in the {down} {across} of {where}"


def same_view(a: m.FrameHeader, b: m.FrameHeader) -> bool:
    """Whether two frames are from the same camera and pose: the same camera name and
    intrinsics, ``T_base_camera`` within 1 mm and 1e-4 per quaternion component (or its
    negation, the same rotation)."""

    def close(x: list[float], y: list[float], tol: float) -> bool:
        return all(abs(p - q) <= tol for p, q in zip(x, y, strict=True))

    qa, qb = a.T_base_camera.rotation_wxyz, b.T_base_camera.rotation_wxyz
    rotation = close(qa, qb, 1e-4) or close(qa, [-v for v in qb], 1e-4)
    translation = close(a.T_base_camera.translation_m, b.T_base_camera.translation_m, 1e-3)
    return a.camera == b.camera and a.intrinsics == b.intrinsics and translation and rotation


class VlmPlanner:
    """Points at each target query's answer by asking a VLM (see the module docs). Built
    by ``gam-peer serve-planner`` from a :class:`PeerEnv` (its ``--set`` options), or
    from a :class:`VlmConfig`."""

    name = "vlm"
    needs_instance_ids = False

    def __init__(self, env: Optional[PeerEnv] = None, *, config: Optional[VlmConfig] = None) -> None:
        if config is None:
            config = VlmConfig.from_options(env.options if env is not None else {})
        else:
            config.check("the planner configuration")
        self.config = config
        self.client = ChatClient(
            config.endpoint(), config.http, read_api_key(config.auth.api_key_env, config.auth.api_key_file)
        )
        if config.image.encoding == "jpeg":
            encode_jpeg(np.zeros((1, 1, 3), np.uint8), config.image.jpeg_quality)  # Pillow is there
        self.episode: Optional[str] = None
        log.info("%s: asking %s (model %s)", self.name, self.client.endpoint, config.model)

    def begin(self, episode: str) -> None:
        self.episode = episode

    def _encode_all(self, images: list[PromptImage]) -> Union[list[Encoded], str]:
        """Every image encoded, or the error naming the first that fails."""
        out = []
        for i, image in enumerate(images, 1):
            try:
                out.append(encode_image(image.rgb, self.config.image))
            except ValueError as e:
                return f"image {i}: {e}"
        return out

    def ask(
        self,
        images: list[PromptImage],
        encoded: Union[list[Encoded], str],
        query: m.TargetQuery,
        words: PromptWords,
        follow_up: Optional[str] = None,
    ) -> dict[str, Any]:
        """Asks for one target (with ``follow_up`` as a last text part when asking again)
        and reads the answer: the exchange, as gam's Molmo2 planner records it."""
        current = next((i for i, im in enumerate(images, 1) if im.current), len(images))
        current_stamp_s = next((im.stamp_s for im in images if im.current), None)
        prompt = render(
            self.config.prompts[query.form],
            query=query.text,
            current=current,
            images=len(images),
            words=words,
        )
        # The exchange, as gam's Molmo2 planner records it (PROTOCOL.md "Planner over HTTP").
        ex: dict[str, Any] = dict.fromkeys(("request", "answer", "finish_reason", "usage", "parsed", "error"))
        ex.update(planner=self.name, role=query.role, form=query.form, query=query.text, model=self.config.model)
        ex.update(endpoint=self.client.endpoint, bearer_token=self.client.has_key, outcome="failed", attempt=1)
        ex.update(prompt="", images=[], attempts=[], latency_ms=0.0, used=[], unused=[])
        if follow_up is not None:
            ex["follow_up"] = follow_up
        if isinstance(encoded, str):
            ex["error"] = encoded
            return ex
        captions = [caption(i, image, current_stamp_s) for i, image in enumerate(images, 1)]
        texts = [prompt] if follow_up is None else [prompt, follow_up]
        ex["prompt"] = "\n".join(captions + texts)
        for i, (image, enc, text) in enumerate(zip(images, encoded, captions, strict=True), 1):
            h, w = image.rgb.shape[:2]
            ex["images"].append(
                dict(index=i, label=image.label, stamp_s=image.stamp_s, current=image.current, caption=text)
                | dict(width_px=w, height_px=h, sent_width_px=enc.width_px, sent_height_px=enc.height_px)
                | dict(mime=enc.mime, bytes=enc.bytes)
            )

        def body(urls: list[str]) -> dict[str, Any]:
            """The request, with these image URLs: caption and image per image, then the texts."""
            content: list[dict[str, Any]] = []
            for text, url in zip(captions, urls, strict=True):
                content += [{"type": "text", "text": text}, {"type": "image_url", "image_url": {"url": url}}]
            content += [{"type": "text", "text": text} for text in texts]
            return {
                "model": self.config.model,
                "messages": [{"role": "user", "content": content}],
                "temperature": self.config.temperature,
                "max_tokens": self.config.max_tokens,
            }

        # The record's request shows each data URL as `<image N>`.
        ex["request"] = body([f"<image {i}>" for i in range(1, len(images) + 1)])
        t = time.perf_counter()
        result, attempts = self.client.complete(body([enc.data_url for enc in encoded]))
        ex["latency_ms"] = (time.perf_counter() - t) * 1e3
        ex["attempts"] = attempts
        transitions = self.client.take_breaker_transitions()
        if transitions:
            ex["breaker"] = "; ".join(transitions)
        if isinstance(result, ChatError) and result.kind == "unavailable":
            ex["outcome"], ex["error"] = "unavailable", str(result)
            return ex
        if isinstance(result, ChatError):
            n = len(attempts)
            ex["error"] = f"{result} (after {n} attempt{'' if n == 1 else 's'})"
            return ex
        # Points in the full-size frame's pixels: the 0-1000 scale is the same on a
        # scaled image.
        infos = [ImageInfo(im.rgb.shape[1], im.rgb.shape[0], im.current, im.stamp_s) for im in images]
        parsed = parse_answer(result.text, infos)
        if parsed.points:
            first = parsed.points[0]
            same = [p for p in parsed.points if p.object_id == first.object_id and p.image == first.image]
            other = [p for p in parsed.points if not (p.object_id == first.object_id and p.image == first.image)]
            ex["used"] = [p.point.to_json() for p in same]
            ex["unused"] = [p.point.to_json() for p in other]
            ex["outcome"] = "points"
        elif parsed.none:
            ex["outcome"] = "none"
        elif (mapped := self.context_points(parsed, images, query.form)) is not None:
            ex["mapped_from_image"], points = mapped
            ex["used"] = [p.to_json() for p in points]
            ex["outcome"] = "points"
        else:
            ex["outcome"] = "no_usable_point"
            if result.finish_reason == "length":
                ex["error"] = (
                    f"the answer was cut at max_tokens = {self.config.max_tokens}: "
                    "raise `max_tokens` in the planner's configuration"
                )
            elif parsed.dropped:
                reasons = ", ".join(str(d.reason) for d in parsed.dropped)
                ex["error"] = f"no point on the current image ({len(parsed.dropped)} dropped: {reasons})"
            else:
                ex["error"] = "no point"
        ex["answer"] = result.text
        ex["finish_reason"] = result.finish_reason
        ex["usage"] = result.usage
        ex["parsed"] = parsed.to_json()
        return ex

    def context_points(
        self, parsed: ParsedAnswer, images: list[PromptImage], form: str
    ) -> Optional[tuple[int, list[m.PixelPoint]]]:
        """For a ``start_position`` query (a place, which an earlier image of the current
        view shows at the same pixel) with ``map_context_points`` on: the first object's
        points on the first earlier image of the current view the answer points on."""
        if not self.config.map_context_points or form != "start_position":
            return None
        on_view = [
            (d.reason.image, d.object_id, d.point)
            for d in parsed.dropped
            if d.reason.reason == "context_image"
            and d.reason.image is not None
            and d.point is not None
            and 1 <= d.reason.image <= len(images)
            and images[d.reason.image - 1].same_view
        ]
        if not on_view:
            return None
        image, object_id, _ = on_view[0]
        return image, [p for i, o, p in on_view if i == image and o == object_id and p is not None]

    def select(self, request: m.SelectRequest) -> m.SelectAnswer:
        """One request per query, all on the same encoded images; an answer without a
        usable point is asked again up to ``retries_unusable`` times with a follow-up; the
        first query that cannot be answered fails the whole selection."""
        images = [
            PromptImage(c.frame.rgb, c.label, c.stamp_s, False, same_view(c.frame.header, request.frame.header))
            for c in request.context
        ]
        images.append(PromptImage(request.frame.rgb, "current", request.frame.header.stamp_s, True, True))
        encoded = self._encode_all(images)
        current = len(images)
        selections: list[m.Selection] = []
        raw: list[str] = []
        transcript: list[dict[str, Any]] = []
        for q in request.queries:
            follow_up: Optional[str] = None
            attempt = 1
            words = PromptWords(
                request.instruction, one_of(q, request.objects), spot(q, request.frame, current, len(images))
            )
            while True:
                ex = self.ask(images, encoded, q, words, follow_up)
                ex["attempt"] = attempt
                if ex["outcome"] == "points":
                    why = off_the_table(request.frame, ex["used"][0])
                    if why is not None:
                        ex["outcome"], ex["error"] = "no_usable_point", why
                log.debug("%s: %s ask %d -> %s in %.0f ms", self.name, q.role, attempt, ex["outcome"], ex["latency_ms"])
                if ex["outcome"] != "no_usable_point" or attempt > self.config.retries_unusable:
                    break
                follow_up = follow_up_text(ex, current)
                transcript.append(ex)
                attempt += 1
            transcript.append(ex)
            answer = ex["answer"] or ""
            raw.append(f"{q.role}: {answer}")
            failure: Optional[str] = None
            if ex["outcome"] == "points":
                points = [m.PixelPoint(x_px=p["x_px"], y_px=p["y_px"]) for p in ex["used"]]
                selections.append(m.Selection(role=q.role, points=points, none=False))
            elif ex["outcome"] == "none":
                selections.append(m.Selection(role=q.role, points=[], none=True))
            elif ex["outcome"] == "no_usable_point":
                asks = "" if attempt == 1 else f" (after {attempt} asks)"
                why = ex["error"] or "no usable point"
                failure = f"no usable answer: {q.role}: {why}{asks}: `{ellipsize(answer, 200)}`"
            else:
                failure = f"{q.role}: {self.client.endpoint}: {ex['error'] or 'failed'}"
            if failure is not None:
                # As gam's served planner: a failed selection's transcript stays here.
                log.warning(
                    "%s failed; its transcript does not reach the client: %s", self.name, json.dumps(transcript)
                )
                raise VlmError(f"planner `{self.name}`: {failure}")
        return m.SelectAnswer(selections=selections, raw="\n".join(raw), transcript=transcript)


def off_the_table(frame: m.Frame, point: dict[str, float]) -> Optional[str]:
    """Why a point cannot be the target, from the frame's depth: its back-projection lies
    more than 3 cm below the table top (z = 0 in the base frame), on the floor beyond the
    table. Unknown depth tells nothing."""
    x, y = point["x_px"], point["y_px"]
    h, w = np.asarray(frame.depth).shape[:2]
    if not (math.isfinite(x) and math.isfinite(y) and -0.5 <= x < w - 0.5 and -0.5 <= y < h - 0.5):
        return None
    col, row = min(math.floor(x + 0.5), w - 1), min(math.floor(y + 0.5), h - 1)
    depth_m = float(frame.depth[row, col])
    if not math.isfinite(depth_m) or depth_m <= 0:
        return None
    i = frame.header.intrinsics
    p_cam = np.array([(x - i.cx_px) / i.fx_px * depth_m, (y - i.cy_px) / i.fy_px * depth_m, depth_m])
    t = frame.header.T_base_camera.matrix()
    z_m = float((t[:3, :3] @ p_cam + t[:3, 3])[2])
    if z_m < -0.03:
        return f"the point ({x:.0f}, {y:.0f}) is off the table ({-z_m:.2f} m below it)"
    return None


def follow_up_text(exchange: dict[str, Any], current: int) -> str:
    """The follow-up of an ask again: the answer quoted, what was wrong, what to answer."""
    answer = ellipsize((exchange["answer"] or "").strip(), 200)
    why = exchange["error"] or "it has no usable point"
    return (
        f"Your previous answer was: `{answer}`. It cannot be used: {why}. Answer again with a point on image "
        f"{current} (the current image), or say 'There are none.' if it is not there."
    )


# ---------------------------------------------------------------------------------------
# As a script


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description="Serve a VLM (OpenAI chat completions) as a gam planner.")
    parser.add_argument("--url", help="the server (http://host:8000, .../v1, or the full chat-completions URL)")
    parser.add_argument("--config", help="a TOML file in the format of gam's planners/molmo2.example.toml")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a configuration key")
    parser.add_argument("--name", default="py", help="the key name: <ns>/planner/<name> (default py)")
    parser.add_argument("--namespace", default="gam/panda", help="the robot's key namespace (default gam/panda)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="default tcp/127.0.0.1:7447")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    options: dict[str, str] = {}
    if args.config:
        options["config"] = args.config
    if args.url:
        options["url"] = args.url
    for pair in args.set:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            parser.error(f"--set `{pair}`: expected KEY=VALUE")
        options[key] = value
    try:
        planner = VlmPlanner(config=VlmConfig.from_options(options))
    except ValueError as e:
        sys.stderr.write(f"vlm_planner: {e}\n")
        return 1
    stop = threading.Event()

    def on_signal(signum: int, frame: Optional[FrameType]) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    session = open_session(listen=args.listen or [loopback(DEFAULT_PORT)], connect=args.connect)
    try:
        with PlannerServer(planner, session, args.namespace, args.name):
            while not stop.wait(0.5):
                pass
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return 0


if __name__ == "__main__":
    sys.exit(main())
