"""Typed JSON for dataclasses: each message class declares its fields with type hints
(and :func:`wire` for what a hint cannot say: an unsigned integer's width, a fixed array
length, when a field is left out), and gets ``to_json`` / ``from_json`` that name the
path of a bad field the way PROTOCOL.md does (``targets[0].q_rad[3]``).

Hints understood: ``float`` (a JSON number; ``null`` is refused naming the number),
``int`` (an unsigned integer of ``uint`` bits, 64 by default), ``bool``, ``str``,
``Literal["a", "b"]`` (one of those strings), ``list[T]`` (with ``length`` when fixed),
``Optional[T]`` (``null`` allowed), ``dict[str, Any]`` / ``Any`` (any JSON value), a
dataclass (a nested object), and a ``Union`` of :class:`Tagged` dataclasses (an object
told apart by its tag field, ``"type"`` or ``"model"``).

A field with a default may be absent on the wire. Classes with ``DENY_UNKNOWN = True``
refuse fields they do not know; the others ignore them.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Callable, ClassVar, Literal, Optional, TypeVar, Union

from .codec import _kind, index_path, join_path
from .errors import ErrorCode, ProtocolError

_BAD = ErrorCode.BAD_REQUEST.value

T = TypeVar("T")

Decoder = Callable[[Any, str], Any]
Encoder = Callable[[Any, str], Any]

_UINT = "gam_uint"
_LEN = "gam_len"
_OMIT = "gam_omit"


def wire(
    *,
    default: Any = dataclasses.MISSING,
    default_factory: Any = dataclasses.MISSING,
    uint: Optional[int] = None,
    length: Optional[int] = None,
    omit: Optional[Literal["none", "empty"]] = None,
) -> Any:
    """A dataclass field with wire details: ``uint`` (bits of an unsigned integer, or of
    each item of a list of them), ``length`` (a fixed list length), ``omit`` (leave the
    field out when it is ``None`` / empty, instead of writing ``null`` / ``[]``)."""
    md: dict[str, Any] = {}
    if uint is not None:
        md[_UINT] = uint
    if length is not None:
        md[_LEN] = length
    if omit is not None:
        md[_OMIT] = omit
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=md)
    return dataclasses.field(default=default, metadata=md)


class Tagged:
    """A variant of a tagged union: ``TAG_KEY`` is the field that names the variant,
    ``TAG`` this variant's name (written first, as serde does)."""

    TAG_KEY: ClassVar[str] = "type"
    TAG: ClassVar[str] = ""


def _bad(path: str, message: str) -> ProtocolError:
    return ProtocolError(_BAD, message, path or None)


# ---------------------------------------------------------------------------------------
# Scalars


def _dec_f64(v: Any, path: str) -> float:
    if isinstance(v, float):
        if not math.isfinite(v):
            raise _bad(path, f"{v!r} is not a finite number")
        return v
    if isinstance(v, int) and not isinstance(v, bool):
        try:
            return float(v)
        except OverflowError:
            raise _bad(path, f"number {v} is out of range") from None
    raise _bad(path, f"invalid type: {_kind(v)}, expected a number")


def _enc_f64(v: Any, path: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        import numpy as np

        if isinstance(v, (np.floating, np.integer)) and not isinstance(v, np.bool_):
            v = float(v)
        else:
            raise _bad(path, f"invalid type: {type(v).__name__}, expected a number")
    f = float(v)
    if not math.isfinite(f):
        raise _bad(path, f"{f!r} is not a finite number: JSON cannot carry it")
    return f


def _uint_codec(bits: int) -> tuple[Decoder, Encoder]:
    top = (1 << bits) - 1

    def check(v: Any, path: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            import numpy as np

            if isinstance(v, np.integer):
                v = int(v)
            else:
                raise _bad(path, f"invalid type: {_kind(v)}, expected an unsigned integer (u{bits})")
        if not 0 <= v <= top:
            raise _bad(path, f"invalid value: {v}, expected an unsigned integer of at most {bits} bits")
        return int(v)

    return check, check


def _dec_bool(v: Any, path: str) -> bool:
    if not isinstance(v, bool):
        raise _bad(path, f"invalid type: {_kind(v)}, expected a boolean")
    return v


def _enc_bool(v: Any, path: str) -> bool:
    if isinstance(v, bool):
        return v
    import numpy as np

    if isinstance(v, np.bool_):
        return bool(v)
    raise _bad(path, f"invalid type: {type(v).__name__}, expected a boolean")


def _dec_str(v: Any, path: str) -> str:
    if not isinstance(v, str):
        raise _bad(path, f"invalid type: {_kind(v)}, expected a string")
    return v


def _any(v: Any, path: str) -> Any:
    return v


# ---------------------------------------------------------------------------------------
# Building codecs from hints


def _codec(tp: Any, md: dict[str, Any]) -> tuple[Decoder, Encoder]:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is float:
        return _dec_f64, _enc_f64
    if tp is bool:
        return _dec_bool, _enc_bool
    if tp is int:
        return _uint_codec(md.get(_UINT, 64))
    if tp is str:
        return _dec_str, _dec_str
    if tp is Any:
        return _any, _any
    if origin is Literal:
        choices = tuple(args)
        listed = ", ".join(f"`{c}`" for c in choices)

        def dec_choice(v: Any, path: str) -> str:
            if not isinstance(v, str):
                raise _bad(path, f"invalid type: {_kind(v)}, expected one of {listed}")
            if v not in choices:
                raise _bad(path, f"unknown variant `{v}`, expected one of {listed}")
            return v

        return dec_choice, dec_choice
    if origin is Union or origin is types.UnionType:
        members = [a for a in args if a is not type(None)]
        if len(members) < len(args):
            inner = members[0] if len(members) == 1 else Union[tuple(members)]
            dec_inner, enc_inner = _codec(inner, md)

            def dec_opt(v: Any, path: str) -> Any:
                return None if v is None else dec_inner(v, path)

            def enc_opt(v: Any, path: str) -> Any:
                return None if v is None else enc_inner(v, path)

            return dec_opt, enc_opt
        return _tagged_codec(members)
    if origin is list:
        (item_tp,) = args
        item_md = {_UINT: md[_UINT]} if _UINT in md else {}
        dec_item, enc_item = _codec(item_tp, item_md)
        length = md.get(_LEN)

        def check_len(v: list[Any], path: str) -> None:
            if length is not None and len(v) != length:
                raise _bad(path, f"invalid length {len(v)}, expected an array of length {length}")

        def dec_list(v: Any, path: str) -> list[Any]:
            if not isinstance(v, list):
                raise _bad(path, f"invalid type: {_kind(v)}, expected an array")
            check_len(v, path)
            return [dec_item(x, index_path(path, i)) for i, x in enumerate(v)]

        def enc_list(v: Any, path: str) -> list[Any]:
            if isinstance(v, (str, bytes, dict)) or not hasattr(v, "__iter__"):
                raise _bad(path, f"invalid type: {type(v).__name__}, expected a list")
            items = list(v)
            check_len(items, path)
            return [enc_item(x, index_path(path, i)) for i, x in enumerate(items)]

        return dec_list, enc_list
    if origin is dict:

        def dec_obj(v: Any, path: str) -> dict[str, Any]:
            if not isinstance(v, dict):
                raise _bad(path, f"invalid type: {_kind(v)}, expected an object")
            return v

        return dec_obj, dec_obj
    if dataclasses.is_dataclass(tp):
        cls = typing.cast(type, tp)
        return (lambda v, path: decode_object(cls, v, path)), (lambda v, path: encode_object(cls, v, path))
    raise TypeError(f"no wire codec for type {tp!r}")


def _tagged_codec(members: list[Any]) -> tuple[Decoder, Encoder]:
    key = members[0].TAG_KEY
    by_tag: dict[str, type] = {}
    for m in members:
        if not (isinstance(m, type) and issubclass(m, Tagged) and dataclasses.is_dataclass(m)):
            raise TypeError(f"{m!r} is not a Tagged dataclass")
        if m.TAG_KEY != key:
            raise TypeError(f"{m.__name__} is tagged by `{m.TAG_KEY}`, not `{key}`")
        by_tag[m.TAG] = m
    listed = ", ".join(f"`{t}`" for t in by_tag)

    def dec(v: Any, path: str) -> Any:
        if not isinstance(v, dict):
            raise _bad(path, f"invalid type: {_kind(v)}, expected an object tagged by `{key}`")
        if key not in v:
            raise _bad(join_path(path, key), f"missing field `{key}` (one of {listed})")
        tag = v[key]
        cls = by_tag.get(tag) if isinstance(tag, str) else None
        if cls is None:
            raise _bad(join_path(path, key), f"unknown variant {_kind(tag)}, expected one of {listed}")
        return decode_object(cls, v, path)

    def enc(v: Any, path: str) -> Any:
        cls = type(v)
        if cls not in by_tag.values():
            raise _bad(path, f"invalid type: {cls.__name__}, expected one of {', '.join(m.__name__ for m in members)}")
        return encode_object(cls, v, path)

    return dec, enc


@dataclasses.dataclass
class _FieldPlan:
    name: str
    decode: Decoder
    encode: Encoder
    required: bool
    omit: Optional[str]


@dataclasses.dataclass
class _Plan:
    fields: list[_FieldPlan]
    names: frozenset[str]
    deny_unknown: bool
    tag_key: Optional[str]
    tag: Optional[str]


_PLANS: dict[type, _Plan] = {}


def _plan(cls: type) -> _Plan:
    plan = _PLANS.get(cls)
    if plan is not None:
        return plan
    hints = typing.get_type_hints(cls)
    fields: list[_FieldPlan] = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        dec, enc = _codec(hints[f.name], dict(f.metadata))
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        fields.append(_FieldPlan(f.name, dec, enc, required, f.metadata.get(_OMIT)))
    tagged = issubclass(cls, Tagged)
    plan = _Plan(
        fields=fields,
        names=frozenset(f.name for f in fields),
        deny_unknown=bool(getattr(cls, "DENY_UNKNOWN", False)),
        tag_key=cls.TAG_KEY if tagged else None,  # type: ignore[attr-defined]
        tag=cls.TAG if tagged else None,  # type: ignore[attr-defined]
    )
    _PLANS[cls] = plan
    return plan


def decode_object(cls: type[T], v: Any, path: str = "") -> T:
    """An instance of dataclass ``cls`` from the JSON object ``v`` found at ``path``."""
    if not isinstance(v, dict):
        raise _bad(path, f"invalid type: {_kind(v)}, expected an object ({cls.__name__})")
    plan = _plan(cls)
    if plan.deny_unknown:
        # First, as serde does: a misspelt field is named, not the one it stands for.
        for k in v:
            if k not in plan.names and k != plan.tag_key:
                known = ([plan.tag_key] if plan.tag_key else []) + [f.name for f in plan.fields]
                listed = ", ".join(f"`{n}`" for n in known)
                raise _bad(join_path(path, k), f"unknown field `{k}`, expected one of {listed}")
    kwargs: dict[str, Any] = {}
    for fp in plan.fields:
        if fp.name in v:
            kwargs[fp.name] = fp.decode(v[fp.name], join_path(path, fp.name))
        elif fp.required:
            raise _bad(join_path(path, fp.name), f"missing field `{fp.name}`")
    return cls(**kwargs)


def encode_object(cls: type, v: Any, path: str = "") -> dict[str, Any]:
    """The JSON object of dataclass instance ``v`` (fields in declaration order, a tag
    first)."""
    if not isinstance(v, cls):
        raise _bad(path, f"invalid type: {type(v).__name__}, expected {cls.__name__}")
    plan = _plan(cls)
    out: dict[str, Any] = {}
    if plan.tag_key is not None:
        out[plan.tag_key] = plan.tag
    for fp in plan.fields:
        value = getattr(v, fp.name)
        if fp.omit == "none" and value is None:
            continue
        if fp.omit == "empty" and (value is None or len(value) == 0):
            continue
        out[fp.name] = fp.encode(value, join_path(path, fp.name))
    return out


class WireMessage:
    """Mixin of the message dataclasses: ``to_json()`` and ``from_json(obj)``."""

    DENY_UNKNOWN: ClassVar[bool] = False

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this message (fields in the Rust struct's order)."""
        return encode_object(type(self), self)

    @classmethod
    def from_json(cls: type[T], obj: Any, path: str = "") -> T:
        """The message from a decoded JSON object; a bad field raises ProtocolError
        naming its path."""
        return decode_object(cls, obj, path)
