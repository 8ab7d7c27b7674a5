"""rclpy messages <-> the JSON dictionaries of the rosbridge v2 protocol, as rosbridge_server converts them.

- uint8[] and char[] (bounded, unbounded or fixed) travel as base64 strings; a list of integers is
  accepted on the way in too.
- builtin_interfaces/Time and Duration are ``{sec, nanosec}``; ROS 1 spellings ``{secs, nsecs}`` are
  accepted on the way in (our own pages and old roslibjs programs send them), and std_msgs/Header's
  ROS 1 ``seq`` is dropped, since ROS 2's Header has none.
- Nested messages are objects, arrays are lists; missing fields keep their defaults.
- ``from_json`` raises ``ConversionError`` naming the dotted field path of the first value that does
  not fit (wrong type, out of range, unknown field, wrong fixed length).
"""

from __future__ import annotations

import array
import base64
import binascii
import math
import re
from typing import Any

from robot_bridge.ros2.types import UnknownType, message_class

_SEQUENCE = re.compile(r"^sequence<(.+?)(?:, *(\d+))?>$")
_ARRAY = re.compile(r"^(.+)\[(\d*)\]$")
_BOUNDED_STRING = re.compile(r"^(w?string)<=(\d+)$")
_BYTE_TYPES = frozenset({"uint8", "char", "octet", "byte"})
_INT_RANGES = {
    "int8": (-(2**7), 2**7 - 1), "uint8": (0, 2**8 - 1), "char": (0, 2**8 - 1), "octet": (0, 2**8 - 1),
    "byte": (0, 2**8 - 1), "int16": (-(2**15), 2**15 - 1), "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1), "uint32": (0, 2**32 - 1), "int64": (-(2**63), 2**63 - 1), "uint64": (0, 2**64 - 1),
}
_FLOATS = frozenset({"float", "double", "float32", "float64", "long double"})
_TIME_TYPES = frozenset({"builtin_interfaces/Time", "builtin_interfaces/Duration"})
_ROS1_TIME = {"secs": "sec", "nsecs": "nanosec"}


class ConversionError(ValueError):
    """A JSON value that does not fit its ROS 2 field; ``field`` is the dotted path to it."""

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"field '{field}': {problem}" if field else problem)
        self.field = field
        self.problem = problem


# -- ROS 2 -> JSON ------------------------------------------------------------------------------
def to_json(message: Any) -> dict[str, Any]:
    """A message as the dictionary rosbridge_server would put in a ``publish`` op's ``msg``."""
    return {name: _value_to_json(getattr(message, name), kind) for name, kind in message.get_fields_and_field_types().items()}


def _value_to_json(value: Any, kind: str) -> Any:
    element, _length = _container(kind)
    if element is not None:
        if _base_type(element) in _BYTE_TYPES:
            return base64.b64encode(_as_bytes(value)).decode("ascii")
        return [_value_to_json(item, element) for item in value]
    if hasattr(value, "get_fields_and_field_types"):
        return to_json(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN; rosbridge_server sends null too
    if isinstance(value, bytes):  # a single 'byte' field
        return value[0] if len(value) == 1 else list(value)
    if hasattr(value, "item"):  # numpy scalar from a fixed array
        return value.item()
    return value


def _as_bytes(value: Any) -> bytes:
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    if isinstance(value, array.array):
        return value.tobytes()
    if hasattr(value, "tobytes"):  # numpy array of a fixed uint8[N]
        return bytes(value.tobytes())
    return bytes(bytearray(value))


# -- JSON -> ROS 2 ------------------------------------------------------------------------------
def from_json(type_or_class: str | type, data: Any, path: str = "") -> Any:
    """A message of ``type_or_class`` filled from ``data``; ConversionError names the field that does not fit."""
    cls: Any = message_class(type_or_class) if isinstance(type_or_class, str) else type_or_class
    if not isinstance(data, dict):
        raise ConversionError(path, f"expected an object for {_pretty(cls)}, got {_json_kind(data)}")
    fields = cls.get_fields_and_field_types()
    message = cls()
    time_like = _pretty(cls) in _TIME_TYPES
    for key, value in data.items():
        key = str(key)
        name = _ROS1_TIME.get(key, key) if time_like else key
        if name not in fields:
            if _pretty(cls) == "std_msgs/Header" and key == "seq":
                continue  # ROS 1's Header.seq has no ROS 2 counterpart
            raise ConversionError(_join(path, key), f"{_pretty(cls)} has no such field (fields: {', '.join(fields)})")
        if value is None:
            continue  # rosbridge clients send null for "leave the default"
        converted = _value_from_json(value, fields[name], _join(path, key))
        try:
            setattr(message, name, converted)
        except (AssertionError, TypeError, ValueError) as exc:
            raise ConversionError(_join(path, key), f"does not fit {fields[name]}: {exc}") from exc
    return message


def _value_from_json(value: Any, kind: str, path: str) -> Any:
    element, length = _container(kind)
    if element is not None:
        if _base_type(element) in _BYTE_TYPES and isinstance(value, str):
            try:
                raw = base64.b64decode(value, validate=True)
            except (binascii.Error, ValueError) as exc:
                raise ConversionError(path, f"expected base64 for {kind}: {exc}") from exc
            items: list[Any] = list(raw)
        elif isinstance(value, list):
            items = [_value_from_json(item, element, f"{path}[{i}]") for i, item in enumerate(value)]
        else:
            raise ConversionError(path, f"expected a list for {kind}, got {_json_kind(value)}")
        if length is not None and kind.endswith("]") and len(items) != length:
            raise ConversionError(path, f"{kind} needs exactly {length} elements, got {len(items)}")
        if length is not None and not kind.endswith("]") and len(items) > length:
            raise ConversionError(path, f"{kind} holds at most {length} elements, got {len(items)}")
        if _base_type(element) in _BYTE_TYPES:
            return bytes(items) if element in ("byte", "octet") and length is None else items
        return items
    return _scalar_from_json(value, kind, path)


def _scalar_from_json(value: Any, kind: str, path: str) -> Any:
    base = _base_type(kind)
    if base in ("boolean", "bool"):
        if not isinstance(value, bool):
            raise ConversionError(path, f"expected true or false, got {_json_kind(value)}")
        return value
    if base in _INT_RANGES:
        if isinstance(value, str) and base in ("char",) and len(value) == 1:
            value = ord(value)
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConversionError(path, f"expected an integer ({base}), got {_json_kind(value)}")
        low, high = _INT_RANGES[base]
        if not low <= value <= high:
            raise ConversionError(path, f"{value} is out of range for {base} ({low}..{high})")
        if base in ("byte", "octet"):
            return bytes([value])
        return value
    if base in _FLOATS:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConversionError(path, f"expected a number ({base}), got {_json_kind(value)}")
        return float(value)
    if base in ("string", "wstring"):
        if not isinstance(value, str):
            raise ConversionError(path, f"expected a string, got {_json_kind(value)}")
        bound = _BOUNDED_STRING.match(kind)
        if bound and len(value) > int(bound.group(2)):
            raise ConversionError(path, f"string longer than its bound {bound.group(2)}")
        return value
    if "/" in base:
        try:
            cls = message_class(base)
        except UnknownType as exc:
            raise ConversionError(path, str(exc)) from exc
        return from_json(cls, value, path)
    raise ConversionError(path, f"unsupported field type {kind}")


# -- helpers ------------------------------------------------------------------------------------
def _container(kind: str) -> tuple[str | None, int | None]:
    """(element type, length bound or fixed length) of a sequence or array type, (None, None) otherwise."""
    match = _SEQUENCE.match(kind)
    if match:
        return match.group(1), int(match.group(2)) if match.group(2) else None
    match = _ARRAY.match(kind)
    if match and not _BOUNDED_STRING.match(kind):
        return match.group(1), int(match.group(2)) if match.group(2) else None
    return None, None


def _base_type(kind: str) -> str:
    bound = _BOUNDED_STRING.match(kind)
    return bound.group(1) if bound else kind


def _pretty(cls: type) -> str:
    return f"{cls.__module__.split('.')[0]}/{cls.__name__}"


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _json_kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return f"the number {value}"
    if isinstance(value, str):
        return f"the string {value[:40]!r}"
    if isinstance(value, list):
        return "a list"
    return "an object"
