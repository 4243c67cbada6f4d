"""Slow and idle clients on the direct HTTP port, bounded without a proxy in front.

uvicorn's HTTP/1.1 protocol closes a keep-alive connection that stays idle after a
response (``timeout_keep_alive``), but sets no deadline before the first request, nor
on a request whose headers or body trickle in: a client that opens a connection and
sends half a request holds it forever, and a few hundred such clients hold the
server's file descriptors. A lab may bind the server to its network without nginx
(docs/serving.md), so :class:`GuardedH11Protocol` adds that deadline: from the moment
a connection opens, or a new request's first bytes arrive, the whole request, headers
and body, must be in within ``http_request_deadline_s``, or the connection is closed.
``http_max_connections`` (uvicorn's own ``limit_concurrency``) bounds how many are open
at once: beyond it uvicorn answers 503 and closes.
"""

from __future__ import annotations

import asyncio

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol


class GuardedH11Protocol(H11Protocol):
    #: seconds a client has to send one whole request (set per server by :func:`guarded_protocol`)
    request_deadline_s: float = 10.0
    #: connections closed by the deadline, for the metrics (a class attribute: one per server)
    timed_out = 0

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._deadline: asyncio.TimerHandle | None = None
        self._arm()

    def _arm(self) -> None:
        if self._deadline is None:
            self._deadline = self.loop.call_later(self.request_deadline_s, self._too_slow)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _too_slow(self) -> None:
        self._deadline = None
        if self.conn.their_state is not h11.DONE and not self.transport.is_closing():
            type(self).timed_out += 1
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:  # the first bytes of a new request (after a keep-alive wait)
            self._arm()
        super().data_received(data)
        if self.conn.their_state is h11.DONE:  # the whole request is in: the deadline is met
            self._disarm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)


def guarded_protocol(deadline_s: float) -> type[GuardedH11Protocol]:
    """The protocol class for one server, with its deadline."""
    return type("GuardedH11Protocol", (GuardedH11Protocol,), {"request_deadline_s": float(deadline_s),
                                                                "timed_out": 0})
