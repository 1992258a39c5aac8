"""Reading the points out of a Molmo2 (or Molmo 1) answer: :func:`parse_answer` turns the
model's text, given the sizes and roles of the prompt's images, into the points on the
current image in its pixels, every other point with the reason it is not used, whether
the answer says "There are none.", and which pointing format it found first. It reads
an answer exactly as gam's Molmo2 planner does (PROTOCOL.md "Planner over HTTP").

Forms read:

- Molmo2: ``<points coords="...">label</points>`` and ``<tracks coords="...">label</tracks>``
  (an ``alt="..."`` attribute is kept). ``coords`` is one group per image: a prefix, then
  ``ID X Y`` triples (object ids from 1, X and Y on a 0-1000 scale, zero-padded to 3 or 4
  digits). Groups are split at a tab (``html-v1``), ``;`` (``html-v2``), ``:`` or ``,``.
  The prefix is the image's 1-based index in the prompt; for ``<tracks>``, and for any
  prefix with a decimal point (video pointing), it is a time in seconds, matched to the
  image whose stamp is nearest within the printed precision. The tag may sit inside a
  sentence ("Counting the <points ...>mugs</points> shows a total of 2.").
- Molmo 1: ``<point x="61.5" y="40.6" alt="...">label</point>`` and ``<points x1=".."
  y1=".." x2=".." y2="..">label</points>`` on a 0-100 scale, closed or self-closing
  (``<point x="50" y="50"/>``). They name no image: with one image in the prompt they
  are read on it; with several they are read on the one current image, marked
  ``image_assumed``; without exactly one current image they are dropped
  (``no_image_index``).
- "There are none." anywhere (any case) sets :attr:`ParsedAnswer.none`; points the
  answer also holds are still read, and the caller decides.

Two layouts without a full prefix-and-triples group:

- A single image without a prefix: ``coords="1 900 400"`` is object 1 at (900, 400)
  when the prompt has one image, the group's length is a multiple of 3, the ids run 1,
  2, ... and every coordinate is padded to 3 or 4 digits; otherwise the first number is
  the prefix (``coords="1 1 900"`` is image 1 with an incomplete triple).
- Image then ``X Y`` pairs with no object id: ``coords="2 313 576"``, a group of
  1 + 2k numbers that is not 1 + 3j (7 numbers are a prefix and two triples) with every
  coordinate padded; the points get the ids 1, 2, ... in order. Any other group of the
  wrong length keeps its prefix and its incomplete last triple is dropped (``malformed``).

Coordinates: a value ``v`` on scale ``S`` is on the image when ``0 <= v <= S`` and spans
the image from the outer edge of its first pixel to that of its last, so with pixel
centres at integers ``x_px = v / S * width_px - 0.5``, clamped onto the centres of the
border pixels. Larger values, and any value on an image of zero size, are dropped as
``outside_image``. Points on an earlier (context) image are dropped as ``context_image``
with their pixel kept, so a caller may still use them (gam's ``map_context_points``).

The parser does not raise on any text and takes time linear in its length; a tag that
is never terminated ends the scan.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Optional, Union

from .messages import PixelPoint

__all__ = [
    "ImageInfo",
    "AnswerPoint",
    "DropReason",
    "DroppedPoint",
    "ParsedAnswer",
    "parse_answer",
    "MALFORMED",
    "RAW_CHARS",
]

#: How many characters of answer text a drop record keeps.
RAW_CHARS = 120


@dataclass
class ImageInfo:
    """One image of the prompt, in prompt order (counted from 1)."""

    width_px: int
    height_px: int
    current: bool
    stamp_s: Optional[float] = None


@dataclass
class AnswerPoint:
    point: PixelPoint
    image: int
    object_id: int
    stamp_s: Optional[float]
    label: str
    alt: Optional[str]
    #: The answer named no image (Molmo 1 in a prompt of several images): the point was
    #: read on the current image.
    image_assumed: bool = False

    def to_json(self) -> dict[str, Any]:
        out = {
            "point": self.point.to_json(),
            "image": self.image,
            "object_id": self.object_id,
            "stamp_s": self.stamp_s,
            "label": self.label,
            "alt": self.alt,
        }
        if self.image_assumed:
            out["image_assumed"] = True
        return out


@dataclass
class DropReason:
    """Why a point is not a target: ``outside_image``, ``context_image`` (``image``),
    ``no_such_image``, ``no_frame_at`` (``stamp_s``), ``no_image_index``, ``malformed``."""

    reason: str
    image: Optional[int] = None
    stamp_s: Optional[float] = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"reason": self.reason}
        if self.reason == "context_image":
            out["image"] = self.image
        if self.reason == "no_frame_at":
            out["stamp_s"] = self.stamp_s
        return out

    def __str__(self) -> str:
        name = "".join(w.capitalize() for w in self.reason.split("_"))
        if self.reason == "context_image":
            return f"{name} {{ image: {self.image} }}"
        if self.reason == "no_frame_at":
            return f"{name} {{ stamp_s: {float(self.stamp_s or 0.0)!r} }}"
        return name


MALFORMED = "malformed"


@dataclass
class DroppedPoint:
    reason: DropReason
    image: Optional[int]
    object_id: Optional[int]
    point: Optional[PixelPoint]
    label: str
    raw: str

    def to_json(self) -> dict[str, Any]:
        return {
            "reason": self.reason.to_json(),
            "image": self.image,
            "object_id": self.object_id,
            "point": self.point.to_json() if self.point is not None else None,
            "label": self.label,
            "raw": self.raw,
        }


@dataclass
class ParsedAnswer:
    """What :func:`parse_answer` read: the points on the current image in answer order,
    everything else pointed at with why it is not used, whether the answer says "There
    are none.", and the format of the first pointing tag (``{"kind": "molmo2", "tag":
    "points", "separator": "semicolon"}``, ``{"kind": "molmo1_point"}``)."""

    points: list[AnswerPoint] = field(default_factory=list)
    dropped: list[DroppedPoint] = field(default_factory=list)
    none: bool = False
    format: Optional[dict[str, Any]] = None

    def to_json(self) -> dict[str, Any]:
        return {
            "points": [p.to_json() for p in self.points],
            "dropped": [d.to_json() for d in self.dropped],
            "none": self.none,
            "format": self.format,
        }

    def drop(self, reason: str, image: Optional[int], label: str, raw: str) -> None:
        self.dropped.append(DroppedPoint(DropReason(reason), image, None, None, label, raw[:RAW_CHARS]))


_SEPARATORS = {"\t": "tab", ";": "semicolon", ":": "colon", ",": "comma"}
_GROUP_SPLIT = re.compile(r"[\t;:,]")


def _ascii_digits(s: str) -> bool:
    return bool(s) and all("0" <= c <= "9" for c in s)


def _digits(s: str) -> Optional[float]:
    """The value of a non-empty run of ASCII digits (infinite when it overflows)."""
    if not _ascii_digits(s):
        return None
    try:
        return float(s)
    except OverflowError:
        return math.inf


def _padded(s: str) -> bool:
    """Written as Molmo2 writes a coordinate: 3 or 4 digits (zero-padded)."""
    return 3 <= len(s) <= 4 and _ascii_digits(s)


def _u32(s: str) -> Optional[int]:
    if not _ascii_digits(s):
        return None
    v = int(s)
    return v if v < 2**32 else None


def _decimal(s: str) -> Optional[float]:
    """A non-negative decimal (``61.5``, ``7``, ``.5``): digits and at most one point."""
    s = s.strip()
    if s.count(".") > 1 or not any("0" <= c <= "9" for c in s) or not all("0" <= c <= "9" or c == "." for c in s):
        return None
    v = float(s)
    return v if math.isfinite(v) else None


def _to_pixel(v: float, scale: float, size_px: int) -> Optional[float]:
    """A value on ``0..=scale`` to a pixel of a side of ``size_px``; None off the image."""
    if size_px == 0 or not math.isfinite(v) or not 0.0 <= v <= scale:
        return None
    return min(max(v / scale * size_px - 0.5, 0.0), size_px - 1.0)


def _tag_name(text: str, at: int) -> Optional[str]:
    for name in ("points", "tracks", "point"):
        if text.startswith(name, at):
            nxt = text[at + len(name) : at + len(name) + 1]
            if not nxt or nxt.isspace() or nxt in ">/":
                return name
    return None


@dataclass
class _Tag:
    attrs: list[tuple[str, str]]
    end: int
    self_closing: bool


def _scan_tag(text: str, i: int) -> Optional[_Tag]:
    """The attributes of a tag whose body starts at ``i``, up to its unquoted ``>``;
    None when the text ends first."""
    attrs: list[tuple[str, str]] = []
    slash = False
    n = len(text)
    while i < n:
        c = text[i]
        i += 1
        if c == ">":
            return _Tag(attrs, i, slash)
        if c == "/":
            slash = True
        elif c.isspace():
            continue
        elif c == '"':  # a stray quoted string: skipped whole
            slash = False
            close = text.find('"', i)
            if close < 0:
                return None
            i = close + 1
        else:
            slash = False
            start = i - 1
            while i < n and not (text[i] in '=>/"' or text[i].isspace()):
                i += 1
            name = text[start:i]
            while i < n and text[i].isspace():
                i += 1
            value = ""
            if i < n and text[i] == "=":
                i += 1
                while i < n and text[i].isspace():
                    i += 1
                if i < n and text[i] == '"':
                    close = text.find('"', i + 1)
                    if close < 0:
                        return None
                    value, i = text[i + 1 : close], close + 1
                else:
                    start = i
                    while i < n and not (text[i] == ">" or text[i].isspace()):
                        i += 1
                    value = text[start:i]
            attrs.append((name, value))
    return None


# Where a point is: (image, timestamp, x, y on the scale), or why it is nowhere.
_Placement = Union[tuple[int, Optional[float], float, float], DropReason]


@dataclass
class _TagContext:
    label: str
    alt: Optional[str]
    images: list[ImageInfo]
    #: The tag named no image; its points are read on the current one.
    image_assumed: bool = False

    def place(self, place: _Placement, scale: float, object_id: int, raw: str, out: ParsedAnswer) -> None:
        dropped = DroppedPoint(DropReason(MALFORMED), None, object_id, None, self.label, raw[:RAW_CHARS])
        if isinstance(place, DropReason):
            dropped.reason = place
        else:
            image, stamp_s, vx, vy = place
            dropped.image = image
            info = self.images[image - 1] if 1 <= image <= len(self.images) else None
            x = _to_pixel(vx, scale, info.width_px) if info is not None else None
            y = _to_pixel(vy, scale, info.height_px) if info is not None else None
            if info is None or x is None or y is None:
                dropped.reason = DropReason("outside_image")
            else:
                point = PixelPoint(x_px=x, y_px=y)
                if info.current:
                    out.points.append(
                        AnswerPoint(point, image, object_id, stamp_s, self.label, self.alt, self.image_assumed)
                    )
                    return
                dropped.reason = DropReason("context_image", image=image)
                dropped.point = point
        out.dropped.append(dropped)


def _resolve_prefix(tag: str, prefix: str, images: list[ImageInfo]) -> tuple[Union[int, DropReason], Optional[float]]:
    """The image a group prefix names (an index, or a timestamp for ``<tracks>`` and a
    prefix with a decimal point), and its timestamp when it is one."""
    if tag == "tracks" or "." in prefix:
        t = _decimal(prefix)
        if t is None:
            return DropReason(MALFORMED), None
        decimals = min(len(prefix.split(".", 1)[1]) if "." in prefix else 0, 9)
        # Half the last printed digit (the prefix is rounded), and a little for binary floats.
        tolerance_s = 0.5 * 10.0**-decimals + 1e-9
        best: Optional[tuple[int, float]] = None
        for k, im in enumerate(images, 1):
            if im.stamp_s is None:
                continue
            d = abs(im.stamp_s - t)
            if d <= tolerance_s and (best is None or d < best[1]):
                best = (k, d)
        return (best[0] if best is not None else DropReason("no_frame_at", stamp_s=t)), t
    if not _ascii_digits(prefix):
        return DropReason(MALFORMED), None
    k = int(prefix)
    return (k if 1 <= k <= len(images) else DropReason("no_such_image")), None


def _read_group(tag: str, group: str, ctx: _TagContext, out: ParsedAnswer) -> None:
    tokens = group.split()
    if not tokens:
        return
    prefixless = (
        len(ctx.images) == 1
        and len(tokens) % 3 == 0
        and all(
            _ascii_digits(tokens[j])
            and int(tokens[j]) == j // 3 + 1
            and _padded(tokens[j + 1])
            and _padded(tokens[j + 2])
            for j in range(0, len(tokens), 3)
        )
    )
    image: Union[int, DropReason]
    if prefixless:
        image, stamp_s, triples = 1, None, tokens
    else:
        image, stamp_s = _resolve_prefix(tag, tokens[0], ctx.images)
        triples = tokens[1:]
        # 2k numbers after the prefix, not 3j: `X Y` pairs without object ids.
        if len(triples) % 2 == 0 and len(triples) % 3 != 0 and all(_padded(t) for t in triples):
            _read_pairs(image, stamp_s, triples, ctx, out)
            return
    known = image if isinstance(image, int) else None
    if not triples:
        out.drop(MALFORMED, known, ctx.label, group)
        return
    for j in range(0, len(triples), 3):
        triple = triples[j : j + 3]
        raw = " ".join(triple)
        if len(triple) != 3:
            out.dropped.append(
                DroppedPoint(DropReason(MALFORMED), known, _u32(triple[0]), None, ctx.label, raw[:RAW_CHARS])
            )
            continue
        object_id = _u32(triple[0])
        if object_id is None:
            out.drop(MALFORMED, known, ctx.label, raw)
            continue
        vx, vy = _digits(triple[1]), _digits(triple[2])
        place: _Placement
        if vx is None or vy is None:
            place = DropReason(MALFORMED)
        else:
            place = image if isinstance(image, DropReason) else (image, stamp_s, vx, vy)
        ctx.place(place, 1000.0, object_id, raw, out)


def _read_pairs(
    image: Union[int, DropReason], stamp_s: Optional[float], tokens: list[str], ctx: _TagContext, out: ParsedAnswer
) -> None:
    """``X Y`` pairs of one image without object ids: the ids 1, 2, ... in order."""
    for j in range(0, len(tokens), 2):
        vx, vy = _digits(tokens[j]), _digits(tokens[j + 1])
        place: _Placement
        if vx is None or vy is None:
            place = DropReason(MALFORMED)
        else:
            place = image if isinstance(image, DropReason) else (image, stamp_s, vx, vy)
        ctx.place(place, 1000.0, j // 2 + 1, f"{tokens[j]} {tokens[j + 1]}", out)


def _assumed_image(images: list[ImageInfo]) -> tuple[Union[int, DropReason], bool]:
    """The image of a point that names none: the only one of the prompt (not assumed),
    else the only current one (assumed)."""
    if len(images) == 1:
        return 1, False
    current = [k for k, im in enumerate(images, 1) if im.current]
    if len(current) == 1:
        return current[0], True
    return DropReason("no_image_index"), False


def _read_tag(
    name: str, attrs: list[tuple[str, str]], label: str, raw: str, images: list[ImageInfo], out: ParsedAnswer
) -> None:
    def attr(key: str) -> Optional[str]:
        return next((v for k, v in attrs if k == key), None)

    ctx = _TagContext(label, attr("alt"), images)
    coords = attr("coords")
    if name != "point" and coords is not None:
        sep = next((_SEPARATORS[c] for c in coords if c in _SEPARATORS), None)
        if out.format is None:
            out.format = {"kind": "molmo2", "tag": name, "separator": sep}
        for group in _GROUP_SPLIT.split(coords):
            _read_group(name, group, ctx, out)
        return
    # Molmo 1: `x`/`y` (id 1) or `x1`/`y1`, `x2`/`y2`, ...
    pairs: dict[int, list[Optional[str]]] = {}
    for k, v in attrs:
        if not k or k[0] not in "xy":
            continue
        index = k[1:]
        oid = _u32(index) if index else 1
        if oid is None:
            continue
        slot = pairs.setdefault(oid, [None, None])
        axis = 0 if k[0] == "x" else 1
        if slot[axis] is None:
            slot[axis] = v
    if name == "tracks" or not pairs:
        out.drop(MALFORMED, None, label, raw)
        return
    if out.format is None:
        out.format = {"kind": "molmo1_point" if name == "point" else "molmo1_points"}
    image, ctx.image_assumed = _assumed_image(images)
    for object_id in sorted(pairs):
        x, y = pairs[object_id]
        vx = _decimal(x) if x is not None else None
        vy = _decimal(y) if y is not None else None
        raw_pair = f'x{object_id}="{x or ""}" y{object_id}="{y or ""}"'
        place: _Placement
        if vx is None or vy is None:
            place = DropReason(MALFORMED)
        else:
            place = image if isinstance(image, DropReason) else (image, None, vx, vy)
        ctx.place(place, 100.0, object_id, raw_pair, out)


def parse_answer(text: str, images: list[ImageInfo]) -> ParsedAnswer:
    """Reads a Molmo2 (or Molmo 1) answer as gam's Molmo2 planner does: the points on the
    current image (pixels of the full-size image, centres at integers), the dropped ones
    with their reasons, "There are none." (any case) and the format. ``images`` lists
    the prompt's images in order. An unterminated tag ends the scan."""
    out = ParsedAnswer(none="there are none" in text.lower())
    unclosed: list[str] = []
    pos = 0
    while True:
        start = text.find("<", pos)
        if start < 0:
            break
        name = _tag_name(text, start + 1)
        if name is None:
            pos = start + 1
            continue
        tag = _scan_tag(text, start + 1 + len(name))
        if tag is None:
            out.drop(MALFORMED, None, "", text[start:])
            break
        raw_tag = text[start : tag.end]
        nxt = tag.end
        label = ""
        if not tag.self_closing and name not in unclosed:
            close = f"</{name}>"
            at = text.find(close, tag.end)
            if at >= 0:
                label = text[tag.end : at].strip()
                nxt = at + len(close)
            else:
                unclosed.append(name)
        _read_tag(name, tag.attrs, label, raw_tag, images, out)
        pos = nxt
    return out
