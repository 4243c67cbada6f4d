"""Errors the service reports to clients: one code, the offending field, a message.

Every error a client can cause maps to one of these; both transports turn it into
the same JSON error object (docs/protocol.md, "Errors"):

    {"v": 1, "error": {"code": "invalid_field", "field": "images.agentview", "message": "..."}}
"""

from __future__ import annotations

from typing import Any


class ServiceError(Exception):
    """Base class: ``code`` is stable and machine-readable, ``field`` names the part
    of the request at fault (dotted path) or is None."""

    code = "internal"
    http_status = 500

    def __init__(self, message: str, field: str | None = None, **details: Any):
        super().__init__(message)
        self.message = message
        self.field = field
        self.details = details

    def to_dict(self) -> dict:
        err: dict[str, Any] = {"code": self.code, "message": self.message, "field": self.field}
        if self.details:
            err["details"] = self.details
        return err

    def __str__(self) -> str:
        return f"{self.field}: {self.message}" if self.field else self.message


class BadRequest(ServiceError):
    """The body cannot be decoded (not msgpack/JSON, not a map, wrong types)."""

    code = "bad_request"
    http_status = 400


class InvalidField(ServiceError):
    """A field decodes but does not fit the model (camera set, shape, dtype, NaN, dims)."""

    code = "invalid_field"
    http_status = 422


class StaleRequest(ServiceError):
    code = "stale"
    http_status = 422


class UnsupportedVersion(ServiceError):
    code = "unsupported_version"
    http_status = 400


class Unauthorized(ServiceError):
    code = "unauthorized"
    http_status = 401


class Forbidden(ServiceError):
    """Authenticated, but this token may not do this (the admin API with a robot token),
    or the admin API is off."""

    code = "forbidden"
    http_status = 403


class NotFound(ServiceError):
    code = "not_found"
    http_status = 404


class MethodNotAllowed(ServiceError):
    code = "method_not_allowed"
    http_status = 405


class PayloadTooLarge(ServiceError):
    code = "payload_too_large"
    http_status = 413


class UnsupportedMediaType(ServiceError):
    code = "unsupported_media_type"
    http_status = 415


class Overloaded(ServiceError):
    code = "overloaded"
    http_status = 503


class NotReady(ServiceError):
    code = "not_ready"
    http_status = 503


class Superseded(ServiceError):
    """Stream mode: a newer observation of the same robot replaced this one in the queue."""

    code = "superseded"
    http_status = 409


class Timeout(ServiceError):
    code = "timeout"
    http_status = 504


class InternalError(ServiceError):
    code = "internal"
    http_status = 500


ERROR_CLASSES = {
    cls.code: cls
    for cls in (
        BadRequest,
        InvalidField,
        StaleRequest,
        UnsupportedVersion,
        Unauthorized,
        Forbidden,
        NotFound,
        MethodNotAllowed,
        PayloadTooLarge,
        UnsupportedMediaType,
        Overloaded,
        NotReady,
        Superseded,
        Timeout,
        InternalError,
    )
}


def error_from_dict(err: dict) -> ServiceError:
    """Rebuild the exception a server sent (used by the client helpers)."""
    cls = ERROR_CLASSES.get(str(err.get("code")), ServiceError)
    exc = cls(str(err.get("message", "")), err.get("field"), **(err.get("details") or {}))
    if cls is ServiceError:
        exc.code = str(err.get("code"))
    return exc
