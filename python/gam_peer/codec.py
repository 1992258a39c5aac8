"""The gam codec (PROTOCOL.md "Encoding").

Two encodings, told apart by their first bytes:

1. **Control messages**: one JSON object (UTF-8) that always carries ``"v"``.
2. **Bulk messages**: ``b"GAMB"`` | u32 little-endian header length N | N bytes of header
   JSON (the control fields plus ``"blobs"``: ``name``, ``dtype``, ``shape``, ``offset``,
   ``nbytes``) | the arrays, raw little-endian, back to back.

This module works on plain JSON values (``dict``, ``list``, ``str``, ``int``, ``float``,
``bool``, ``None``) and numpy arrays; :mod:`gam_peer.messages` builds the typed messages on
top of it. Decoding refuses what the protocol refuses, with the protocol's error code and
the path of the field (:class:`~gam_peer.errors.ProtocolError`):

- not UTF-8, not JSON, or the tokens ``NaN`` / ``Infinity`` or an out-of-range number
  (``1e999``): ``bad-request`` without a field;
- no ``v``, or a ``v`` that is not an unsigned integer: ``bad-request``, field ``v``;
- a ``v`` other than 1 or 2: ``unsupported-version``, field ``v``;
- a bulk frame whose header length runs past the message: ``bad-request``; a blob whose
  size does not match its dtype and shape, or that runs past the array section:
  ``bad-request``, field ``blobs.<name>``.

The writer produces the bytes gam's Rust codec (serde_json) produces for the same values:
no whitespace, non-ASCII characters as UTF-8, floats in their shortest round-trip form
(``0.1``, ``1e-7``, ``1e+16``, ``-0.0``), control messages with their fields in the order
given, and bulk headers with every object's keys sorted (serde_json's map order).
"""

from __future__ import annotations

import json
import json.encoder
import math
import struct
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Optional, Protocol, Union

import numpy as np

from .errors import ErrorCode, ProtocolError

__all__ = [
    "PROTOCOL_VERSION",
    "MIN_PROTOCOL_VERSION",
    "BULK_MAGIC",
    "DTYPES",
    "SupportsToJson",
    "format_f64",
    "dumps",
    "parse_json",
    "check_version",
    "encode_json",
    "decode_json",
    "is_bulk",
    "encode_bulk",
    "decode_bulk",
    "split_bulk",
]

#: The protocol version every message this peer writes carries as ``"v"``.
PROTOCOL_VERSION = 2
#: The oldest version this peer reads (version 2 only added optional fields and keys).
MIN_PROTOCOL_VERSION = 1
#: The magic bytes of a bulk message.
BULK_MAGIC = b"GAMB"

#: The bulk dtypes and their numpy forms (always little-endian).
DTYPES: dict[str, np.dtype[Any]] = {
    "u8": np.dtype("<u1"),
    "u16": np.dtype("<u2"),
    "f32": np.dtype("<f4"),
    "f64": np.dtype("<f8"),
}

_BAD = ErrorCode.BAD_REQUEST.value


class SupportsToJson(Protocol):
    """A typed message: anything with ``to_json() -> dict``."""

    def to_json(self) -> dict[str, Any]: ...


# ---------------------------------------------------------------------------------------
# Paths


def join_path(path: str, name: str) -> str:
    """``path.name`` (or ``name`` at the top)."""
    return f"{path}.{name}" if path else name


def index_path(path: str, i: int) -> str:
    """``path[i]``."""
    return f"{path}[{i}]"


# ---------------------------------------------------------------------------------------
# Writing JSON


def format_f64(x: float) -> str:
    """A finite float in the shortest form that reads back as the same double, written as
    serde_json writes it: fixed notation for decimal exponents -5..15 (``0.00001``,
    ``1000000000000000.0``, always with a fraction), otherwise ``d.ddde±X`` (``1e-7``,
    ``1.5e+300``)."""
    if not math.isfinite(x):
        raise ValueError(f"{x!r} is not finite")
    if x == 0.0:
        return "-0.0" if math.copysign(1.0, x) < 0 else "0.0"
    text = repr(float(x))
    sign = ""
    if text[0] == "-":
        sign, text = "-", text[1:]
    mantissa, _, exp_text = text.partition("e")
    exponent = int(exp_text) if exp_text else 0
    whole, _, frac = mantissa.partition(".")
    digits = whole + frac
    point = len(whole) + exponent  # the decimal point sits after `point` digits
    stripped = digits.lstrip("0")
    point -= len(digits) - len(stripped)
    digits = stripped.rstrip("0") or "0"
    sci = point - 1  # value = d.ddd x 10^sci
    n = len(digits)
    if -5 <= sci <= 15:
        if n - 1 <= sci:
            return f"{sign}{digits}{'0' * (sci - n + 1)}.0"
        if sci >= 0:
            return f"{sign}{digits[: sci + 1]}.{digits[sci + 1 :]}"
        return f"{sign}0.{'0' * (-sci - 1)}{digits}"
    head = digits[0] + ("." + digits[1:] if n > 1 else "")
    return f"{sign}{head}e{'+' if sci >= 0 else '-'}{abs(sci)}"


# The `ensure_ascii=False` string encoder of the standard library (C-accelerated): it
# escapes exactly what serde_json escapes (`"`, `\`, control characters, `\u00XX` in
# lower-case hex) and keeps every other character as is.
_encode_str = json.encoder.encode_basestring


def _dump(value: Any, out: list[str], path: str, sort_keys: bool) -> None:
    if value is None:
        out.append("null")
    elif value is True:
        out.append("true")
    elif value is False:
        out.append("false")
    elif isinstance(value, str):
        out.append(_encode_str(value))
    elif isinstance(value, int):
        out.append(int.__repr__(value))
    elif isinstance(value, float):
        if not math.isfinite(value):
            raise ProtocolError(_BAD, f"{value!r} is not a finite number: JSON cannot carry it", path or None)
        out.append(format_f64(value))
    elif isinstance(value, Mapping):
        keys = list(value.keys())
        for k in keys:
            if not isinstance(k, str):
                raise ProtocolError(_BAD, f"object keys must be strings, got {k!r}", path or None)
        if sort_keys:
            keys.sort()
        out.append("{")
        for i, k in enumerate(keys):
            if i:
                out.append(",")
            out.append(_encode_str(k))
            out.append(":")
            _dump(value[k], out, join_path(path, k), sort_keys)
        out.append("}")
    elif isinstance(value, (list, tuple)):
        out.append("[")
        for i, item in enumerate(value):
            if i:
                out.append(",")
            _dump(item, out, index_path(path, i), sort_keys)
        out.append("]")
    elif isinstance(value, np.bool_):
        out.append("true" if bool(value) else "false")
    elif isinstance(value, np.integer):
        out.append(int.__repr__(int(value)))
    elif isinstance(value, np.floating):
        _dump(float(value), out, path, sort_keys)
    else:
        raise ProtocolError(_BAD, f"{type(value).__name__} is not a JSON value", path or None)


def dumps(value: Any, *, sort_keys: bool = False) -> str:
    """The JSON text of a JSON value as gam's Rust codec writes it (see the module docs);
    a non-finite float is refused naming its path."""
    out: list[str] = []
    _dump(value, out, "", sort_keys)
    return "".join(out)


def _as_dict(message: Union[Mapping[str, Any], SupportsToJson]) -> Mapping[str, Any]:
    if isinstance(message, Mapping):
        return message
    to_json = getattr(message, "to_json", None)
    if to_json is None:
        raise TypeError(f"{type(message).__name__} is neither a mapping nor a message with to_json()")
    result = to_json()
    if not isinstance(result, Mapping):
        raise TypeError(f"{type(message).__name__}.to_json() returned {type(result).__name__}, not a mapping")
    return result


def encode_json(message: Union[Mapping[str, Any], SupportsToJson]) -> bytes:
    """A control message as UTF-8 JSON; it must carry ``"v"``."""
    obj = _as_dict(message)
    if "v" not in obj:
        raise ProtocolError(_BAD, "a control message must carry the protocol version `v`", "v")
    return dumps(obj).encode("utf-8")


# ---------------------------------------------------------------------------------------
# Reading JSON


def _refuse_constant(token: str) -> Any:
    raise ProtocolError(_BAD, f"message is not valid JSON: `{token}` is not a JSON number")


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ProtocolError(_BAD, f"message is not valid JSON: number `{text}` is out of range")
    return value


def _parse_int(text: str) -> Union[int, float]:
    # serde_json reads `-0` as the double -0.0 (so an integer field refuses it).
    if text == "-0":
        return -0.0
    try:
        return int(text)
    except ValueError:  # more digits than Python converts
        raise ProtocolError(_BAD, f"message is not valid JSON: number `{text[:20]}...` is out of range") from None


def parse_json(data: Union[bytes, bytearray, memoryview, str]) -> Any:
    """Parses JSON strictly: UTF-8, no ``NaN`` / ``Infinity`` tokens, no numbers out of a
    double's range; any failure is ``bad-request`` without a field."""
    if isinstance(data, str):
        text = data
    else:
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as e:
            raise ProtocolError(_BAD, f"message is not valid UTF-8: {e}") from None
    try:
        return json.loads(text, parse_constant=_refuse_constant, parse_float=_parse_float, parse_int=_parse_int)
    except ProtocolError:
        raise
    except (ValueError, RecursionError) as e:
        raise ProtocolError(_BAD, f"message is not valid JSON: {e}") from None


def check_version(message: Any) -> int:
    """Checks ``message["v"]``: 1 or 2. Returns it."""
    if not isinstance(message, dict):
        raise ProtocolError(_BAD, f"a message must be a JSON object, got {_kind(message)}")
    if "v" not in message:
        raise ProtocolError(_BAD, "message has no protocol version field `v`", "v")
    v = message["v"]
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ProtocolError(_BAD, f"`v` must be an unsigned integer, got {_kind(v)}", "v")
    if not MIN_PROTOCOL_VERSION <= v <= PROTOCOL_VERSION:
        raise ProtocolError(
            ErrorCode.UNSUPPORTED_VERSION.value,
            f"unsupported protocol version {v} (this peer speaks {MIN_PROTOCOL_VERSION} to {PROTOCOL_VERSION})",
            "v",
        )
    return v


def decode_json(data: Union[bytes, bytearray, memoryview]) -> dict[str, Any]:
    """A control message (version checked) as a JSON object. The header of a bulk
    message is accepted too (its blobs are not read)."""
    if is_bulk(data):
        header, _ = split_bulk(data)
        check_version(header)
        return header
    if len(data) == 0:
        raise ProtocolError(_BAD, "message has no protocol version field `v` (the payload is empty)", "v")
    value = parse_json(data)
    check_version(value)
    return typing.cast(dict[str, Any], value)


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"boolean `{'true' if value else 'false'}`"
    if isinstance(value, (int, float)):
        return f"number {value!r}"
    if isinstance(value, str):
        return f"string {json.dumps(value[:40], ensure_ascii=False)}"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


# ---------------------------------------------------------------------------------------
# Bulk messages


def is_bulk(data: Union[bytes, bytearray, memoryview]) -> bool:
    """Whether ``data`` starts with the bulk magic ``GAMB``."""
    return bytes(data[:4]) == BULK_MAGIC


def _dtype_name(arr: np.ndarray) -> str:
    kind, size = arr.dtype.kind, arr.dtype.itemsize
    for name, dt in DTYPES.items():
        if dt.kind == kind and dt.itemsize == size:
            return name
    raise ProtocolError(_BAD, f"arrays of dtype {arr.dtype} cannot travel (u8, u16, f32 or f64 only)")


def encode_bulk(
    header: Union[Mapping[str, Any], SupportsToJson],
    blobs: Union[Sequence[tuple[str, np.ndarray]], Mapping[str, np.ndarray]],
) -> bytes:
    """A bulk message: ``header`` (which must carry ``"v"`` and no ``"blobs"``) plus the
    arrays, in the order given, each as ``{"name", "dtype", "shape", "offset", "nbytes"}``
    and its raw little-endian bytes (row-major)."""
    fields = dict(_as_dict(header))
    if "v" not in fields:
        raise ProtocolError(_BAD, "a bulk header must carry the protocol version `v`", "v")
    if "blobs" in fields:
        raise ProtocolError(_BAD, "the header already has a `blobs` field", "blobs")
    items = list(blobs.items()) if isinstance(blobs, Mapping) else list(blobs)
    descs: list[dict[str, Any]] = []
    chunks: list[bytes] = []
    offset = 0
    seen: set[str] = set()
    for name, arr in items:
        if not isinstance(name, str) or not name:
            raise ProtocolError(_BAD, f"a blob name must be a non-empty string, got {name!r}")
        if name in seen:
            raise ProtocolError(_BAD, f"blob `{name}` is given twice", f"blobs.{name}")
        seen.add(name)
        a = np.asarray(arr)
        dtype = _dtype_name(a)
        raw = np.ascontiguousarray(a, dtype=DTYPES[dtype]).tobytes()
        descs.append(
            {"name": name, "dtype": dtype, "shape": [int(s) for s in a.shape], "offset": offset, "nbytes": len(raw)}
        )
        chunks.append(raw)
        offset += len(raw)
    fields["blobs"] = descs
    head = dumps(fields, sort_keys=True).encode("utf-8")
    return b"".join([BULK_MAGIC, struct.pack("<I", len(head)), head, *chunks])


def split_bulk(data: Union[bytes, bytearray, memoryview]) -> tuple[dict[str, Any], memoryview]:
    """The header JSON object of a bulk message (not version-checked) and its array
    section."""
    view = memoryview(data).cast("B")
    if len(view) < 8 or bytes(view[:4]) != BULK_MAGIC:
        raise ProtocolError(_BAD, "framed message: missing GAMB magic and header length")
    (n,) = struct.unpack("<I", view[4:8])
    end = 8 + n
    if end > len(view):
        raise ProtocolError(_BAD, f"framed message: header length {n} runs past the message ({len(view)} bytes)")
    header = parse_json(view[8:end])
    if not isinstance(header, dict):
        raise ProtocolError(_BAD, f"framed message: the header must be a JSON object, got {_kind(header)}")
    return header, view[end:]


def _desc_field(desc: dict[str, Any], key: str, path: str) -> Any:
    if key not in desc:
        raise ProtocolError(_BAD, f"missing field `{key}`", join_path(path, key))
    return desc[key]


def _uint(value: Any, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ProtocolError(_BAD, f"invalid type: {_kind(value)}, expected an unsigned integer", path)
    return value


def decode_bulk(
    data: Union[bytes, bytearray, memoryview], *, copy: bool = True
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A bulk message: its header (version checked, ``blobs`` removed) and its arrays by
    name, in header order, each checked against its dtype, shape and extent. With
    ``copy=False`` the arrays are read-only views of ``data``."""
    header, payload = split_bulk(data)
    check_version(header)
    raw_descs = header.pop("blobs", [])
    if not isinstance(raw_descs, list):
        raise ProtocolError(_BAD, f"invalid type: {_kind(raw_descs)}, expected a list of blobs", "blobs")
    arrays: dict[str, np.ndarray] = {}
    for i, desc in enumerate(raw_descs):
        path = index_path("blobs", i)
        if not isinstance(desc, dict):
            raise ProtocolError(_BAD, f"invalid type: {_kind(desc)}, expected a blob description", path)
        name = _desc_field(desc, "name", path)
        if not isinstance(name, str):
            raise ProtocolError(_BAD, f"invalid type: {_kind(name)}, expected a string", join_path(path, "name"))
        dtype_name = _desc_field(desc, "dtype", path)
        if dtype_name not in DTYPES:
            raise ProtocolError(
                _BAD,
                f"unknown variant {_kind(dtype_name)}, expected one of `u8`, `u16`, `f32`, `f64`",
                join_path(path, "dtype"),
            )
        shape_value = _desc_field(desc, "shape", path)
        if not isinstance(shape_value, list):
            raise ProtocolError(_BAD, f"invalid type: {_kind(shape_value)}, expected a list", join_path(path, "shape"))
        shape = tuple(_uint(s, index_path(join_path(path, "shape"), k)) for k, s in enumerate(shape_value))
        offset = _uint(_desc_field(desc, "offset", path), join_path(path, "offset"))
        nbytes = _uint(_desc_field(desc, "nbytes", path), join_path(path, "nbytes"))
        dtype = DTYPES[dtype_name]
        count = math.prod(shape)
        if count * dtype.itemsize != nbytes:
            raise ProtocolError(
                _BAD,
                f"blob `{name}`: shape {list(shape)} of {dtype_name} needs {count * dtype.itemsize} bytes, "
                f"header says {nbytes}",
                f"blobs.{name}",
            )
        if offset + nbytes > len(payload):
            raise ProtocolError(
                _BAD,
                f"blob `{name}`: bytes {offset}..{offset + nbytes} run past the array section ({len(payload)} bytes)",
                f"blobs.{name}",
            )
        if name in arrays:
            raise ProtocolError(_BAD, f"blob `{name}` appears twice", f"blobs.{name}")
        if count == 0:
            arr = np.zeros(shape, dtype=dtype)
        else:
            arr = np.frombuffer(payload, dtype=dtype, count=count, offset=offset).reshape(shape)
            if copy:
                arr = arr.copy()
        arrays[name] = arr
    return header, arrays


def require_blob(
    arrays: Mapping[str, np.ndarray], name: str, dtype: str, shape: tuple[int, ...], *, optional: bool = False
) -> Optional[np.ndarray]:
    """The blob ``name`` with exactly ``dtype`` and ``shape``; a missing (unless
    ``optional``) or misshapen one is ``bad-request`` with field ``blobs.<name>``."""
    arr = arrays.get(name)
    if arr is None:
        if optional:
            return None
        raise ProtocolError(_BAD, f"blob `{name}`: missing", f"blobs.{name}")
    want = DTYPES[dtype]
    if arr.dtype != want or tuple(arr.shape) != tuple(shape):
        raise ProtocolError(
            _BAD,
            f"blob `{name}`: expected {dtype} {list(shape)}, got {_dtype_name(arr)} {list(arr.shape)}",
            f"blobs.{name}",
        )
    return arr
