"""``HttpPolicyClient``: the protocol over keep-alive HTTP/1.1, on the standard library."""

from __future__ import annotations

import http.client
import json

from .errors import BadRequest, InternalError, NotReady, Overloaded, ServiceError, Timeout, Unauthorized
from .protocol import JSON, MSGPACK, ActRequest, ActResponse, decode_response, encode_request, media_type, parse_error

__all__ = ["HttpPolicyClient", "ServiceError"]

# What a status means when its body is not the protocol's error object (a proxy's page,
# uvicorn's own plain-text answers): the codes the executor retries where a retry can help
_STATUS_ERRORS: dict[int, type[ServiceError]] = {401: Unauthorized, 429: Overloaded, 502: NotReady,
                                                 503: NotReady, 504: Timeout}


def http_error(status: int, data: bytes, fmt: str) -> ServiceError:
    """The error a non-200 reply carries: the server's own, or one named by the status."""
    exc = parse_error(data, fmt)
    if exc is not None:
        return exc
    cls = _STATUS_ERRORS.get(status) or (InternalError if status >= 500 else BadRequest)
    return cls(f"HTTP {status} with a body that is not a focuspool error (a proxy in between?): {data[:120]!r}")


class HttpPolicyClient:
    """Keep-alive HTTP client on ``http.client`` (no extra dependency).

    Not thread-safe: use one per thread / robot."""

    def __init__(self, url: str, token: str | None = None, fmt: str = "msgpack", timeout: float = 5.0):
        from urllib.parse import urlsplit

        u = urlsplit(url)
        if u.scheme not in ("http", "https"):
            raise ValueError(f"unsupported URL {url!r}")
        self.scheme, self.host, self.port = u.scheme, u.hostname, u.port or (443 if u.scheme == "https" else 80)
        self.token, self.fmt, self.timeout = token, fmt, timeout
        self._conn = None

    def _connection(self):
        if self._conn is None:
            cls = http.client.HTTPSConnection if self.scheme == "https" else http.client.HTTPConnection
            self._conn = cls(self.host, self.port, timeout=self.timeout)
        return self._conn

    def request(self, method: str, path: str, body: bytes | None = None, content_type: str | None = None,
                retry: bool = True) -> tuple[int, str, bytes]:
        headers = {}
        if content_type:
            headers["Content-Type"] = content_type
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        try:
            conn = self._connection()
            conn.request(method, path, body=body, headers=headers)
            r = conn.getresponse()
            return r.status, r.getheader("Content-Type", ""), r.read()
        except (ConnectionError, OSError) as exc:
            self.close()
            if retry and not isinstance(exc, TimeoutError):
                return self.request(method, path, body, content_type, retry=False)
            raise
        except http.client.HTTPException:
            # a reply http.client could not parse leaves the connection mid-request, where it
            # refuses every later request: drop it, so the next call connects afresh
            self.close()
            raise

    def act(self, req: ActRequest) -> ActResponse:
        ctype = MSGPACK if self.fmt == "msgpack" else JSON
        status, rtype, data = self.request("POST", "/v1/act", encode_request(req, self.fmt), ctype)
        fmt = media_type(rtype) or "json"
        if status != 200:
            raise http_error(status, data, fmt)
        return decode_response(data, fmt)

    def model(self) -> dict:
        status, _, data = self.request("GET", "/v1/model")
        if status != 200:
            raise http_error(status, data, "json")
        return json.loads(data)

    def reset(self, session_id: str) -> dict:
        status, _, data = self.request("POST", f"/v1/sessions/{session_id}/reset")
        if status != 200:
            raise http_error(status, data, "json")
        return json.loads(data)

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
