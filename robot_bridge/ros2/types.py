"""ROS 2 message and service classes from their names (``pkg/msg/Type``, ``pkg/srv/Type`` or ``pkg/Type``).

A type whose Python package is missing raises ``UnknownType`` naming the pip wheel that would provide
it (``ros-<pkg>`` with dashes, as the PyPI ROS 2 wheels are named), or saying that none exists here.
"""

from __future__ import annotations

import functools
import importlib
import re
from typing import Any

_NAME = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(?:(msg|srv|action)/)?([A-Za-z][A-Za-z0-9_]*)$")
# Packages the issue found without a wheel on PyPI for Python 3.11 (the PR2's own and tf2's).
NO_WHEEL = frozenset({"tf2_msgs", "control_msgs", "pr2_controllers_msgs", "pr2_msgs", "rosapi", "rosapi_msgs"})


class UnknownType(Exception):
    """A type name that does not parse or whose package cannot be imported; the message says what to do."""


def pip_package(package: str) -> str:
    """The PyPI wheel name of a ROS 2 interface package: ``sensor_msgs`` -> ``ros-sensor-msgs``."""
    return "ros-" + package.replace("_", "-")


def split_type(type_name: str, kind: str) -> tuple[str, str]:
    """``(package, Type)`` of a ``pkg/<kind>/Type`` or ``pkg/Type`` name; UnknownType if malformed."""
    match = _NAME.match(type_name.strip()) if isinstance(type_name, str) else None
    if match is None:
        raise UnknownType(f"'{type_name}' is not a ROS type name (expected pkg/{kind}/Type or pkg/Type)")
    package, given_kind, name = match.groups()
    if given_kind is not None and given_kind != kind:
        raise UnknownType(f"'{type_name}' names a {given_kind} type where a {kind} type is needed")
    return package, name


def ros2_name(type_name: str, kind: str = "msg") -> str:
    """The canonical ROS 2 spelling, ``pkg/msg/Type``."""
    package, name = split_type(type_name, kind)
    return f"{package}/{kind}/{name}"


def message_class(type_name: str) -> type:
    """The rclpy message class of ``type_name``, e.g. ``sensor_msgs/msg/JointState``."""
    return _load(type_name, "msg")


def service_class(type_name: str) -> type:
    """The rclpy service class of ``type_name``, e.g. ``std_srvs/srv/Trigger``."""
    return _load(type_name, "srv")


def type_name_of(cls: Any) -> str:
    """``pkg/msg/Type`` of a message class or instance (from its module path)."""
    cls = cls if isinstance(cls, type) else type(cls)
    parts = cls.__module__.split(".")
    return f"{parts[0]}/{parts[1]}/{cls.__name__}"


@functools.lru_cache(maxsize=512)
def _load(type_name: str, kind: str) -> type:
    package, name = split_type(type_name, kind)
    try:
        module = importlib.import_module(f"{package}.{kind}")
    except ImportError as exc:
        if package in NO_WHEEL:
            hint = f"there is no PyPI wheel for {package}; build it from source into this environment"
        else:
            hint = f"install it with: pip install {pip_package(package)}"
        raise UnknownType(f"type {type_name}: the ROS 2 package '{package}' is not installed ({hint})") from exc
    cls = getattr(module, name, None)
    if not isinstance(cls, type) or (kind == "msg" and not hasattr(cls, "get_fields_and_field_types")):
        raise UnknownType(f"type {type_name}: package '{package}' has no {kind} named {name}")
    if kind == "srv" and not (hasattr(cls, "Request") and hasattr(cls, "Response")):
        raise UnknownType(f"type {type_name}: {package}/{kind}/{name} is not a service type")
    return cls
