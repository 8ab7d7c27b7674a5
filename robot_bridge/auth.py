"""rosauth-style MAC verification for the bridge's ``auth`` op.

The backend issues ``{mac, client, dest, rand, t, level, end}`` when a participant's session begins;
the MAC is ``sha512(secret + client + dest + rand + str(t) + level + str(end))`` in lowercase hex.
"""

from __future__ import annotations

import hashlib
import hmac
import math
from dataclasses import dataclass
from typing import Any

LEVELS = ("control", "watch")


class AuthError(Exception):
    """The auth op was refused; the message says why, for the client's status op."""


@dataclass(frozen=True)
class Grant:
    """What a verified auth op allows: a level until ``end`` (epoch seconds)."""

    client: str
    dest: str
    rand: str
    level: str
    t: int
    end: int

    @property
    def can_control(self) -> bool:
        return self.level == "control"


def compute_mac(secret: str, client: str, dest: str, rand: str, t: int, level: str, end: int) -> str:
    """The rosauth MAC: plain concatenation, integer seconds, 128 lowercase hex characters."""
    text = f"{secret}{client}{dest}{rand}{int(t)}{level}{int(end)}"
    return hashlib.sha512(text.encode("utf-8")).hexdigest()


def _as_epoch_seconds(value: Any, name: str) -> int:
    """Accept int, float, numeric string or a ROS time dict; rosauth uses only whole seconds."""
    if isinstance(value, dict):
        value = value.get("secs", value.get("sec"))
    if isinstance(value, bool):
        raise AuthError(f"auth: '{name}' must be epoch seconds")
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError as exc:
            raise AuthError(f"auth: '{name}' must be epoch seconds") from exc
    if not isinstance(value, (int, float)) or not math.isfinite(value):
        raise AuthError(f"auth: '{name}' must be epoch seconds")
    return int(value)


def verify_auth(message: dict[str, Any], secret: str, robot_id: str, now: float, clock_skew_s: float = 30.0) -> Grant:
    """Check an auth op against the shared secret and the session window; return the grant.

    A MAC issued in the past stays valid until ``end`` (browsers reconnect), but one dated more
    than ``clock_skew_s`` in the future is refused. ``client`` is not compared with the socket's
    address because participants usually sit behind proxies.
    """
    fields: dict[str, str] = {}
    for name in ("mac", "client", "dest", "rand", "level"):
        value = message.get(name)
        if not isinstance(value, str):
            raise AuthError(f"auth: field '{name}' missing or not a string")
        fields[name] = value
    t = _as_epoch_seconds(message.get("t"), "t")
    end = _as_epoch_seconds(message.get("end"), "end")
    if fields["level"] not in LEVELS:
        raise AuthError(f"auth: unknown level '{fields['level']}' (expected one of {', '.join(LEVELS)})")
    if fields["dest"] != f"robot:{robot_id}":
        raise AuthError(f"auth: MAC is for '{fields['dest']}', this is robot:{robot_id}")
    if now >= end:
        raise AuthError("auth: session has ended")
    if t > now + clock_skew_s:
        raise AuthError("auth: MAC issued in the future (clock skew)")
    expected = compute_mac(secret, fields["client"], fields["dest"], fields["rand"], t, fields["level"], end)
    supplied = fields["mac"].lower().encode("ascii", "replace")
    # compare_digest runs in time independent of where the strings differ, over all 128 characters
    if not hmac.compare_digest(expected.encode("ascii"), supplied):
        raise AuthError("auth: MAC does not verify")
    return Grant(client=fields["client"], dest=fields["dest"], rand=fields["rand"], level=fields["level"], t=t, end=end)
