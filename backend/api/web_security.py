"""What every request and answer passes through for the browser's sake (pure ASGI, no thread, no query).

- ``ClientAddress``: the client's address and scheme from a trusted reverse proxy's X-Forwarded-For and
  X-Forwarded-Proto (``Settings.trusted_proxies``), so rate limits count people, not the proxy.
- ``SameOriginWrites``: a change (POST, PUT, PATCH, DELETE) that the login cookie would authenticate
  must come from the app's own pages (or ``Settings.allowed_origins``): the cookie's SameSite=Lax
  still lets a same-site page (another port, a sibling sub-domain) post with it.
- ``SecurityHeaders``: a Content-Security-Policy fit for the built frontend, no framing, no MIME
  sniffing, a referrer policy, and HSTS on HTTPS.
"""

from __future__ import annotations

import logging
from http.cookies import CookieError, SimpleCookie
from urllib.parse import urlsplit

from fastapi.responses import JSONResponse
from starlette.datastructures import Headers, MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.core.forwarded import TrustedProxies

log = logging.getLogger(__name__)

#: The built frontend's needs: its own scripts only (and WebAssembly compilation, which the teleop
#: page's 64-bit integer helper uses; it allows no JavaScript eval); inline styles (the charts and the
#: 3-D viewers set style attributes); camera frames as data: images and downloads as blob: URLs;
#: WebSockets to the robots' bridges, which live on other hosts and ports (any ws:/wss:), and the API.
APP_CSP = ("default-src 'self'; script-src 'self' 'wasm-unsafe-eval'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; "
           "font-src 'self' data:; connect-src 'self' ws: wss:; worker-src 'self' blob:; object-src 'none'; "
           "base-uri 'self'; form-action 'self'; frame-ancestors 'none'")
#: FastAPI's /docs page loads Swagger UI from jsDelivr and starts it with an inline script.
DOCS_CSP = ("default-src 'self'; script-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; "
            "style-src 'self' 'unsafe-inline' https://cdn.jsdelivr.net; img-src 'self' data: https://fastapi.tiangolo.com; "
            "connect-src 'self'; object-src 'none'; base-uri 'self'; frame-ancestors 'none'")

STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
DEFAULT_PORTS = {"http": 80, "https": 443}


class ClientAddress:
    """Rewrite the scope's client (and scheme) from X-Forwarded-For/-Proto when the peer is a trusted proxy."""

    def __init__(self, app: ASGIApp, trusted: TrustedProxies) -> None:
        self.app, self.trusted = app, trusted

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] in ("http", "websocket") and self.trusted and scope.get("client"):
            peer = scope["client"][0]
            if self.trusted.trusts(peer):
                headers = Headers(scope=scope)
                scope["client"] = (self.trusted.client(peer, headers.getlist("x-forwarded-for")), 0)
                proto = headers.get("x-forwarded-proto", "").split(",")[-1].strip().lower()
                if proto in ("http", "https"):
                    scope["scheme"] = proto if scope["type"] == "http" else proto.replace("http", "ws")
        await self.app(scope, receive, send)


def _origin_of(url: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of an Origin or Referer value; None for ``null`` or anything unparsable."""
    try:
        parts = urlsplit(url.strip())
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in DEFAULT_PORTS or not parts.hostname:
        return None
    return parts.scheme, parts.hostname.lower(), port or DEFAULT_PORTS[parts.scheme]


def _host_of(host_header: str, scheme: str) -> tuple[str, int] | None:
    """(host, port) the request was sent to, from its Host header."""
    try:
        parts = urlsplit(f"//{host_header.strip()}")
        port = parts.port
    except ValueError:
        return None
    if not parts.hostname:
        return None
    return parts.hostname.lower(), port or DEFAULT_PORTS.get(scheme, 80)


def _has_cookie(cookie_header: str, name: str) -> bool:
    try:
        jar = SimpleCookie(cookie_header)
    except CookieError:
        return name in cookie_header  # unparsable: judge it as if the cookie came along
    return bool(name in jar and jar[name].value)


class SameOriginWrites:
    """403 for a change carried by the login cookie from a page that is not the app's own.

    The app's own origin is the one the request was sent to (its Host header, which a browser sets and
    a page cannot). Bearer-token requests (bridges, scripts, API clients) carry no ambient credential
    and pass. A request with neither Origin nor Referer passes too: browsers send Origin with every
    POST, PUT, PATCH and DELETE, so only non-browser clients send none."""

    def __init__(self, app: ASGIApp, cookie_name: str, allowed_origins: list[str]) -> None:
        self.app, self.cookie_name = app, cookie_name
        self.allowed = {o for o in (_origin_of(origin) for origin in allowed_origins) if o is not None}

    def _refusal(self, scope: Scope) -> str | None:
        """Why the request is refused, or None."""
        headers = Headers(scope=scope)
        if headers.get("authorization", "").lower().startswith("bearer "):
            return None
        if not _has_cookie(headers.get("cookie", ""), self.cookie_name):
            return None
        sent = headers.get("origin") or headers.get("referer")
        if sent is None:
            return None
        origin = _origin_of(sent)
        if origin is not None and origin in self.allowed:
            return None
        own = _host_of(headers.get("host", ""), scope.get("scheme", "http"))
        if origin is not None and own is not None and origin[1:] == own:
            return None
        return sent

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] in STATE_CHANGING:
            refused = self._refusal(scope)
            if refused is not None:
                log.warning("refused %s %s with the login cookie from another site (%s)", scope["method"],
                            scope["path"], refused[:200])
                await JSONResponse({"detail": "This change was refused because it was sent from another web site, "
                                              "not from CrowdGrasp's own pages. Open CrowdGrasp directly and try "
                                              "again."}, status_code=403)(scope, receive, send)
                return
        await self.app(scope, receive, send)


class SecurityHeaders:
    """Add the browser-security headers to every answer (a route's own value of a header wins)."""

    def __init__(self, app: ASGIApp, docs_path: str, hsts_seconds: int) -> None:
        self.app, self.docs_path, self.hsts_seconds = app, docs_path, hsts_seconds

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        csp = DOCS_CSP if scope["path"] == self.docs_path else APP_CSP

        async def with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                headers.setdefault("Content-Security-Policy", csp)
                headers.setdefault("X-Frame-Options", "DENY")
                headers.setdefault("X-Content-Type-Options", "nosniff")
                headers.setdefault("Referrer-Policy", "strict-origin-when-cross-origin")
                # read now: ClientAddress, further in, sets the scheme a trusted proxy forwarded
                if scope.get("scheme") == "https" and self.hsts_seconds:
                    headers.setdefault("Strict-Transport-Security", f"max-age={self.hsts_seconds}; includeSubDomains")
            await send(message)

        await self.app(scope, receive, with_headers)
