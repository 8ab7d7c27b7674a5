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
MAX_FIELD_CHARS = 256  # a MAC is 128 hex characters; rand, client and dest are short: longer is not a grant
MAX_EPOCH_S = 2**40  # about year 36000: anything beyond is not a time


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


def shown(value: str, limit: int = 40) -> str:
    """A client's text as it may appear in a status message: short, and printable ASCII only."""
    text = value if len(value) <= limit else value[:limit] + "..."
    return text.encode("ascii", "backslashreplace").decode("ascii")


def _as_epoch_seconds(value: Any, name: str) -> int:
    """Accept int, float, numeric string or a ROS time dict; rosauth uses only whole seconds."""
    wrong = AuthError(f"auth: '{name}' must be epoch seconds")
    if isinstance(value, dict):
        value = value.get("secs", value.get("sec"))
    if isinstance(value, bool):
        raise wrong
    if isinstance(value, str):
        if len(value) > 32:
            raise wrong
        try:
            value = float(value)
        except ValueError as exc:
            raise wrong from exc
    if isinstance(value, int):
        value = float(value) if abs(value) <= MAX_EPOCH_S else math.inf  # JSON integers may have any length
    if not isinstance(value, float) or not math.isfinite(value) or abs(value) > MAX_EPOCH_S:
        raise wrong
    return int(value)


def _text_field(message: dict[str, Any], name: str) -> str:
    """A string field of the auth op: present, not too long, and valid Unicode (JSON may carry lone
    surrogates, which no hash can take)."""
    value = message.get(name)
    if not isinstance(value, str):
        raise AuthError(f"auth: field '{name}' missing or not a string")
    if len(value) > MAX_FIELD_CHARS:
        raise AuthError(f"auth: field '{name}' is longer than {MAX_FIELD_CHARS} characters")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise AuthError(f"auth: field '{name}' is not valid text (it has an unpaired surrogate)") from exc
    return value


def verify_auth(message: dict[str, Any], secret: str, robot_id: str, now: float, clock_skew_s: float = 30.0) -> Grant:
    """Check an auth op against the shared secret and the session window; return the grant.

    A MAC issued in the past stays valid until ``end`` (browsers reconnect), but one dated more
    than ``clock_skew_s`` in the future is refused. ``client`` is not compared with the socket's
    address because participants usually sit behind proxies.
    """
    fields = {name: _text_field(message, name) for name in ("mac", "client", "dest", "rand", "level")}
    t = _as_epoch_seconds(message.get("t"), "t")
    end = _as_epoch_seconds(message.get("end"), "end")
    if fields["level"] not in LEVELS:
        raise AuthError(f"auth: unknown level '{shown(fields['level'])}' (expected one of {', '.join(LEVELS)})")
    if fields["dest"] != f"robot:{robot_id}":
        raise AuthError(f"auth: MAC is for '{shown(fields['dest'])}', this is robot:{robot_id}")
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
