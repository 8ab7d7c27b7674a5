"""Who the client is behind reverse proxies: X-Forwarded-For, believed only from configured proxies.

Anyone can send ``X-Forwarded-For``. Each proxy appends the address it received the request from, so
only the part written by our own proxies is true: walking the list from the right, the first address
that is not one of our proxies is the client (a client-sent prefix on the left is ignored). From a peer
that is not a trusted proxy the header means nothing and the peer is the client.
"""

from __future__ import annotations

import ipaddress
from collections.abc import Iterable

IPNetwork = ipaddress.IPv4Network | ipaddress.IPv6Network
IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address

#: LoginAttempt.ip holds at most this much.
MAX_ADDRESS_LENGTH = 64


def _address(text: str) -> IPAddress | None:
    """An address as proxies write it: bare, ``1.2.3.4:5678`` or ``[::1]:80``; None when not one."""
    text = text.strip()
    if text.startswith("[") and "]" in text:
        text = text[1:text.index("]")]
    elif text.count(":") == 1:
        text = text.split(":", 1)[0]
    try:
        return ipaddress.ip_address(text)
    except ValueError:
        return None


class TrustedProxies:
    """The configured proxies (``Settings.trusted_proxies``: addresses or networks)."""

    def __init__(self, entries: Iterable[str]) -> None:
        self.networks: tuple[IPNetwork, ...] = tuple(ipaddress.ip_network(e, strict=False) for e in entries)

    def __bool__(self) -> bool:
        return bool(self.networks)

    def trusts(self, host: str) -> bool:
        address = _address(host)
        return address is not None and any(address in network for network in self.networks)

    def client(self, peer: str, forwarded_for: Iterable[str]) -> str:
        """The client's address: the peer, or from a trusted peer the rightmost untrusted hop."""
        if not self.trusts(peer):
            return peer
        hops = [hop.strip() for value in forwarded_for for hop in value.split(",") if hop.strip()]
        for hop in reversed(hops):
            if not self.trusts(hop):
                address = _address(hop)
                return str(address) if address is not None else hop[:MAX_ADDRESS_LENGTH]
        # every hop is one of ours (a request from a proxy's own host): the leftmost is the furthest
        return str(_address(hops[0])) if hops else peer
