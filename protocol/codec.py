"""Schema-checked msgpack codec for the wire messages.

Every message is a frozen dataclass registered with :func:`message`. Its type
annotations *are* the schema: ``decode`` checks every field against them, so a
message class cannot drift from what the decoder accepts. Supported field
types are deliberately few (``int``, ``float``, ``bool``, ``str``, ``bytes``,
fixed and variable ``tuple[float, ...]``, ``X | None`` and nested messages),
which keeps the validator small enough to read in one sitting.

``decode`` raises :class:`DecodeError` and nothing else, never executes
anything (msgpack only, no pickle), and refuses NaN/inf in float fields.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Callable
from typing import Any, ClassVar, TypeVar

import msgpack

#: Largest payload ``decode`` accepts. A 1280x720 bgr8 frame is 2.7 MiB.
MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
#: Longest variable-length float tuple accepted (e.g. a predicted fan).
MAX_SEQUENCE_LEN = 4096
MAX_STR_LEN = 4096
_INT64_MIN = -(2**63)
_UINT64_MAX = 2**64 - 1


class DecodeError(ValueError):
    """Raised by :func:`decode` for any payload that is not a valid message."""


class MessageError(ValueError):
    """Raised when a message is constructed with invalid field values."""


@dataclasses.dataclass(frozen=True)
class _Field:
    name: str
    check: Callable[[Any, str], Any]


_REGISTRY: dict[str, type[Any]] = {}
_SCHEMAS: dict[type[Any], tuple[_Field, ...]] = {}

M = TypeVar("M")


def _fail(path: str, what: str) -> typing.NoReturn:
    raise DecodeError(f"{path}: {what}")


def _check_int(value: Any, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(path, f"expected int, got {type(value).__name__}")
    if not _INT64_MIN <= value <= _UINT64_MAX:
        _fail(path, "integer out of 64-bit range")
    return value


def _check_float(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(path, f"expected float, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        _fail(path, f"expected a finite number, got {out!r}")
    return out


def _check_bool(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        _fail(path, f"expected bool, got {type(value).__name__}")
    return value


def _check_str(value: Any, path: str) -> str:
    if not isinstance(value, str):
        _fail(path, f"expected str, got {type(value).__name__}")
    if len(value) > MAX_STR_LEN:
        _fail(path, f"string longer than {MAX_STR_LEN}")
    return value


def _check_bytes(value: Any, path: str) -> bytes:
    if not isinstance(value, bytes):
        _fail(path, f"expected bytes, got {type(value).__name__}")
    return value


def _checker_for(annotation: Any) -> Callable[[Any, str], Any]:
    """Build the validating converter for one annotation."""
    if annotation is int:
        return _check_int
    if annotation is float:
        return _check_float
    if annotation is bool:
        return _check_bool
    if annotation is str:
        return _check_str
    if annotation is bytes:
        return _check_bytes
    if annotation in _SCHEMAS:
        cls = annotation
        return lambda value, path: _from_map(cls, value, path, nested=True)
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (types.UnionType, typing.Union) and len(args) == 2 and type(None) in args:
        inner = _checker_for(next(a for a in args if a is not type(None)))

        def check_optional(value: Any, path: str) -> Any:
            return None if value is None else inner(value, path)

        return check_optional
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            item = _checker_for(args[0])

            def check_seq(value: Any, path: str) -> tuple[Any, ...]:
                if not isinstance(value, (list, tuple)):
                    _fail(path, f"expected a list, got {type(value).__name__}")
                if len(value) > MAX_SEQUENCE_LEN:
                    _fail(path, f"list longer than {MAX_SEQUENCE_LEN}")
                return tuple(item(v, f"{path}[{i}]") for i, v in enumerate(value))

            return check_seq
        items = [_checker_for(a) for a in args]

        def check_fixed(value: Any, path: str) -> tuple[Any, ...]:
            if not isinstance(value, (list, tuple)) or len(value) != len(items):
                _fail(path, f"expected a list of {len(items)} items")
            return tuple(chk(v, f"{path}[{i}]") for i, (chk, v) in enumerate(zip(items, value, strict=True)))

        return check_fixed
    raise TypeError(f"unsupported field annotation {annotation!r}")


def message(cls: type[M]) -> type[M]:
    """Register a frozen dataclass as a wire message (class decorator).

    The class must define ``TYPE`` (its wire name) and ``VERSION`` (int).
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls.__name__} must be a dataclass")
    hints = typing.get_type_hints(cls)
    fields = tuple(
        _Field(f.name, _checker_for(hints[f.name])) for f in dataclasses.fields(cls)
    )
    _SCHEMAS[cls] = fields
    type_name = getattr(cls, "TYPE", None)
    if type_name is not None:
        if type_name in _REGISTRY:
            raise TypeError(f"duplicate message type {type_name!r}")
        _REGISTRY[type_name] = cls
    return cls


def _to_plain(value: Any) -> Any:
    if type(value) in _SCHEMAS:
        return {f.name: _to_plain(getattr(value, f.name)) for f in _SCHEMAS[type(value)]}
    if isinstance(value, tuple):
        return [_to_plain(v) for v in value]
    return value


def to_map(msg: Any) -> dict[str, Any]:
    """The msgpack map of a message: ``v`` and ``type`` first, then its fields."""
    cls = type(msg)
    if cls not in _SCHEMAS or getattr(cls, "TYPE", None) is None:
        raise TypeError(f"{cls.__name__} is not a registered top-level message")
    out: dict[str, Any] = {"v": cls.VERSION, "type": cls.TYPE}
    out.update(_to_plain(msg))
    return out


def encode(msg: Any) -> bytes:
    """Serialise a registered message to msgpack bytes."""
    return msgpack.packb(to_map(msg), use_bin_type=True)


def _from_map(cls: type[M], obj: Any, path: str, nested: bool = False) -> M:
    if not isinstance(obj, dict):
        _fail(path, f"expected a map, got {type(obj).__name__}")
    fields = _SCHEMAS[cls]
    expected = {f.name for f in fields}
    if not nested:
        expected |= {"v", "type"}
    keys = set(obj)
    missing = expected - keys
    if missing:
        _fail(path, f"missing field(s) {sorted(missing)}")
    extra = keys - expected
    if extra:
        _fail(path, f"unexpected field(s) {sorted(map(str, extra))}")
    kwargs = {f.name: f.check(obj[f.name], f"{path}.{f.name}") for f in fields}
    try:
        return cls(**kwargs)
    except MessageError as exc:
        raise DecodeError(f"{path}: {exc}") from None


def from_map(obj: Any) -> Any:
    """Validate a decoded msgpack map and build its message."""
    if not isinstance(obj, dict):
        _fail("message", f"expected a map, got {type(obj).__name__}")
    type_name = obj.get("type")
    if not isinstance(type_name, str):
        _fail("message", "missing or non-string 'type'")
    cls = _REGISTRY.get(type_name)
    if cls is None:
        _fail("message", f"unknown message type {type_name!r}")
    version = obj.get("v")
    if isinstance(version, bool) or not isinstance(version, int):
        _fail(type_name, "missing or non-integer schema version 'v'")
    if version != cls.VERSION:
        _fail(type_name, f"unsupported schema version {version} (this build reads {cls.VERSION})")
    return _from_map(cls, obj, type_name)


def decode(data: bytes | bytearray | memoryview) -> Any:
    """Decode bytes into a message; raise :class:`DecodeError` for any bad input."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(
            bytes(data),
            raw=False,
            strict_map_key=True,
            use_list=True,
        )
    except Exception as exc:  # msgpack raises many types for bad input; all mean "not a message"
        raise DecodeError(f"not valid msgpack: {type(exc).__name__}: {exc}") from None
    try:
        return from_map(obj)
    except DecodeError:
        raise
    except Exception as exc:  # a validator bug must still surface as DecodeError
        raise DecodeError(f"invalid message: {type(exc).__name__}: {exc}") from None


def decode_as(cls: type[M], data: bytes | bytearray | memoryview) -> M:
    """Decode and require a specific message class."""
    msg = decode(data)
    if not isinstance(msg, cls):
        raise DecodeError(f"expected {cls.__name__}, got {type(msg).__name__}")
    return msg


def require(condition: bool, what: str) -> None:
    """Field constraint helper for ``__post_init__``: raise MessageError if false."""
    if not condition:
        raise MessageError(what)


class Message:
    """Mixin giving registered messages ``encode()``."""

    TYPE: ClassVar[str]
    VERSION: ClassVar[int] = 1

    def encode(self) -> bytes:
        return encode(self)
