"""Which ``Host`` headers the HTTP server answers: a guard against DNS rebinding.

A server bound to loopback without a token trusts whoever can reach 127.0.0.1. A web
page the operator happens to open elsewhere can reach it too: its attacker-controlled
name is made to resolve to 127.0.0.1, and the browser then treats the server as that
page's own origin, able to read ``/ui/events`` (the camera frames) and to post requests.
Such a request always carries the attacker's name in ``Host``, so a loopback-bound
server answers only loopback names. A server bound to the network is meant to be
reached by any name and is protected by its token instead (``allowed_hosts`` narrows it).
"""

from __future__ import annotations

import ipaddress
import logging
import socket
from collections.abc import Sequence
from typing import Any

from starlette.responses import JSONResponse

from clients import protocol as P
from clients.errors import BadRequest

log = logging.getLogger(__name__)


def _normal(name: str) -> str:
    """Lower case, no trailing dot (``localhost.`` is ``localhost``), addresses in their
    canonical text form."""
    n = name.strip().lower().rstrip(".")
    try:
        return str(ipaddress.ip_address(n))
    except ValueError:
        return n


def is_loopback_name(name: str) -> bool:
    """``localhost``, ``*.localhost`` (browsers resolve these to loopback themselves) or a
    loopback address, IPv4-mapped IPv6 included."""
    n = _normal(name)
    if n == "localhost" or n.endswith(".localhost"):
        return True
    try:
        ip = ipaddress.ip_address(n)
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


def binds_loopback_only(http_host: str) -> bool:
    """Whether every address the bind name stands for is a loopback one (a bind to a name
    such as Debian's ``myhost`` -> 127.0.1.1 is a loopback bind too)."""
    if is_loopback_name(http_host):
        return True
    try:
        ipaddress.ip_address(http_host)
        return False  # an address literal that is not loopback (0.0.0.0, ::, a LAN address)
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(http_host, None)
    except OSError:
        return False  # the bind itself will fail and say so
    return bool(infos) and all(is_loopback_name(str(i[4][0]).split("%")[0]) for i in infos)


def host_name(header: str) -> str | None:
    """The name part of a ``Host`` header, or None when it is malformed:
    ``[::1]:8000`` -> ``::1``, ``a.b:80`` -> ``a.b``, ``[::1]x`` -> None."""
    h = header.strip()
    if h.startswith("["):
        end = h.find("]")
        rest = h[end + 1:] if end > 0 else None
        if rest is None or not (rest == "" or (rest[0] == ":" and rest[1:].isdigit())):
            return None
        return h[1:end]
    if h.count(":") == 1:
        name, port = h.split(":", 1)
        return name if port.isdigit() else None
    return h  # no port, or a bare IPv6 literal


class HostPolicy:
    """``allowed`` None: any host; otherwise exact names or ``*.suffix`` patterns, and always
    any loopback name or address (a rebinding attack cannot bring a loopback name)."""

    def __init__(self, allowed: Sequence[str] | None) -> None:
        self.allowed = None if allowed is None else [_normal(a) for a in allowed]

    @classmethod
    def from_settings(cls, allowed_hosts: Sequence[str], http_host: str) -> HostPolicy:
        if "*" in allowed_hosts or (not allowed_hosts and not binds_loopback_only(http_host)):
            return cls(None)
        return cls(allowed_hosts)

    @property
    def open(self) -> bool:
        return self.allowed is None

    def accepts(self, header: str | None) -> bool:
        if self.allowed is None:
            return True
        name = host_name(header) if header else None
        if not name:
            return False
        if is_loopback_name(name):
            return True
        name = _normal(name)
        return any(name == a or (a.startswith("*.") and name.endswith(a[1:])) for a in self.allowed)

    def describe(self) -> str:
        if self.allowed is None:
            return "any"
        return ", ".join(["loopback names", *self.allowed])


class HostGuard:
    """Pure ASGI middleware: refuses HTTP requests whose ``Host`` the policy does not
    accept with the protocol's error object (400 ``bad_request``, field ``host``)."""

    def __init__(self, app: Any, policy: HostPolicy) -> None:
        self.app, self.policy = app, policy
        self._logged: set[str] = set()

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket") or self.policy.open:
            await self.app(scope, receive, send)
            return
        header = next((v.decode("latin-1") for k, v in scope.get("headers", []) if k == b"host"), None)
        if self.policy.accepts(header):
            await self.app(scope, receive, send)
            return
        if len(self._logged) < 32 and header not in self._logged:
            # the names this server answers go to its log, not into the reply, which the
            # rebinding page could read
            self._logged.add(str(header))
            log.warning("refused Host %r (this server answers %s; allowed_hosts adds names)", header,
                        self.policy.describe())
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})  # refused before the handshake
            return
        exc = BadRequest(f"Host {header!r} is not a name this server answers: a server bound to loopback "
                         "answers loopback names only, against DNS rebinding; if the name is yours, add it "
                         "to allowed_hosts (FOCUSPOOL_ALLOWED_HOSTS)", "host")
        await JSONResponse(P.error_dict(exc), status_code=exc.http_status)(scope, receive, send)
