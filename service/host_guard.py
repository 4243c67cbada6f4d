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
from collections.abc import Sequence
from typing import Any

from starlette.responses import JSONResponse

from clients import protocol as P
from clients.errors import BadRequest

LOOPBACK_NAMES = ("localhost",)


def _is_loopback(name: str) -> bool:
    if name.lower() in LOOPBACK_NAMES or name.lower().endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def host_name(header: str) -> str:
    """The name part of a ``Host`` header: ``[::1]:8000`` -> ``::1``, ``a.b:80`` -> ``a.b``."""
    h = header.strip()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    if h.count(":") == 1:
        return h.split(":", 1)[0]
    return h  # no port, or a bare IPv6 literal


class HostPolicy:
    """``allowed`` None: any host; otherwise exact names or ``*.suffix`` patterns, and always
    any loopback name or address (a rebinding attack cannot bring a loopback name)."""

    def __init__(self, allowed: Sequence[str] | None) -> None:
        self.allowed = None if allowed is None else [a.lower() for a in allowed]

    @classmethod
    def from_settings(cls, allowed_hosts: Sequence[str], http_host: str) -> HostPolicy:
        if "*" in allowed_hosts or (not allowed_hosts and not _is_loopback(http_host)):
            return cls(None)
        return cls(allowed_hosts)

    @property
    def open(self) -> bool:
        return self.allowed is None

    def accepts(self, header: str | None) -> bool:
        if self.allowed is None:
            return True
        if not header:
            return False
        name = host_name(header).lower()
        if _is_loopback(name):
            return True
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

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket") or self.policy.open:
            await self.app(scope, receive, send)
            return
        header = next((v.decode("latin-1") for k, v in scope.get("headers", []) if k == b"host"), None)
        if self.policy.accepts(header):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008})  # refused before the handshake
            return

        exc = BadRequest(f"Host {header!r} is not one this server answers ({self.policy.describe()}); a server "
                         "bound to loopback answers only loopback names, against DNS rebinding: add the name "
                         "to allowed_hosts (FOCUSPOOL_ALLOWED_HOSTS) if it is yours", "host")
        await JSONResponse(P.error_dict(exc), status_code=exc.http_status)(scope, receive, send)
