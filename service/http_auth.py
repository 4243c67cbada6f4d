"""The bearer tokens of the HTTP API and the bundle roots an admin reload may read from:
one check for every route (the policy routes, the admin API, the operator page's
event stream)."""

from __future__ import annotations

import hmac
import os
from pathlib import Path

from fastapi import Request

from clients.errors import Forbidden, InvalidField, Unauthorized

from .config import ServeSettings


class Auth:
    """The bearer tokens of the HTTP API: the robot token on the policy routes (none set:
    open), the admin token alone on the admin API (none set: the admin API is off), and
    the bundle roots a reload may read from."""

    def __init__(self, settings: ServeSettings) -> None:
        self.token = settings.token_value
        self.admin_token = settings.admin_token_value
        self.reload_roots = settings.reload_roots

    @staticmethod
    def _bearer(request: Request) -> tuple[str, bytes] | None:
        h = request.headers.get("authorization", "")
        if not h:
            return None
        scheme, _, value = h.partition(" ")
        return scheme.lower(), value.strip().encode()

    def robot(self, request: Request) -> None:
        if self.token is None:
            return
        given = self._bearer(request)
        if given is None:
            raise Unauthorized("a bearer token is required (Authorization: Bearer <token>)")
        if given[0] != "bearer" or not hmac.compare_digest(given[1], self.token.encode()):
            raise Unauthorized("invalid token")

    def admin(self, request: Request) -> None:
        """The admin API takes the admin token only; without one configured it is off."""
        if self.admin_token is None:
            raise Forbidden("the admin API is off (no admin_token configured); SIGHUP reloads the bundle from disk")
        given = self._bearer(request)
        if given is None:
            raise Unauthorized("the admin token is required (Authorization: Bearer <admin token>)")
        scheme, value = given
        if scheme != "bearer" or not hmac.compare_digest(value, self.admin_token.encode()):
            if self.token is not None and scheme == "bearer" and hmac.compare_digest(value, self.token.encode()):
                raise Forbidden("this token may not use the admin API")
            raise Unauthorized("invalid admin token")

    def reload_path(self, raw: str) -> Path:
        """A reload target under the configured bundle roots, decided on the path alone,
        so the answer says nothing about what exists elsewhere on disk."""
        path = Path(raw)
        if not path.is_absolute():
            raise InvalidField("bundle must be an absolute path", "bundle")
        resolved = Path(os.path.normpath(path))
        # and where it really leads: a symbolic link under a root may point anywhere (the
        # answer is the same, so it says no more than the path check about the disk)
        for candidate in (resolved, resolved.resolve()):
            if not any(candidate == r or r in candidate.parents for r in self.reload_roots):
                raise Forbidden("bundle is not under a configured bundle root (bundle_roots)", "bundle")
        return resolved
