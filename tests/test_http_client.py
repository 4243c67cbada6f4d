"""``HttpPolicyClient`` against replies that are not the server's own: a line http.client
cannot parse, a proxy's HTML error page. A real TCP server on loopback plays the broken
peer; it answers each connection with the next canned reply and closes it."""

import http.client
import socket
import threading

import pytest

from clients.errors import BadRequest, NotReady, Timeout
from clients.executor import TRANSIENT_CODES
from clients.http_client import HttpPolicyClient


class CannedPeer:
    def __init__(self, replies: list[bytes]):
        self.replies = list(replies)
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        for reply in self.replies:
            conn, _ = self.sock.accept()
            with conn:
                buf = b""
                while b"\r\n\r\n" not in buf:  # the request's head (GETs carry no body)
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    buf += chunk
                conn.sendall(reply)

    def close(self) -> None:
        self.sock.close()


def reply(status: str, ctype: str, body: bytes) -> bytes:
    return (f"HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n"
            "Connection: close\r\n\r\n").encode() + body


@pytest.fixture
def peer(request):
    p = CannedPeer(request.param)
    yield p
    p.close()


GOOD = reply("200 OK", "application/json", b'{"name": "m"}')
PAGE = b"<html><body>bad gateway</body></html>"


@pytest.mark.parametrize("peer", [[b"garbage\r\n\r\n", GOOD]], indirect=True)
def test_an_unparsable_reply_does_not_wedge_the_connection(peer):
    c = HttpPolicyClient(f"http://127.0.0.1:{peer.port}", timeout=5)
    with pytest.raises(http.client.HTTPException):
        c.model()
    assert c.model() == {"name": "m"}  # a fresh connection, not CannotSendRequest forever
    c.close()


@pytest.mark.parametrize("peer", [[reply("502 Bad Gateway", "text/html", PAGE),
                                   reply("504 Gateway Time-out", "text/html", PAGE),
                                   reply("404 Not Found", "text/plain", b"no such route"),
                                   reply("404 Not Found", "application/json", b'{"detail": "Not Found"}'), GOOD]],
                         indirect=True)
def test_a_proxys_error_page_maps_to_the_status_and_502_504_are_retried(peer):
    c = HttpPolicyClient(f"http://127.0.0.1:{peer.port}", timeout=5)
    for cls in (NotReady, Timeout, BadRequest, BadRequest):  # the last: JSON, but not the protocol's
        with pytest.raises(cls) as exc:
            c.model()
        assert "not a focuspool error" in str(exc.value)
        # a gateway error during a restart is what the executor retries; a 404 would repeat
        assert (exc.value.code in TRANSIENT_CODES) == (cls is not BadRequest)
    assert c.model() == {"name": "m"}
    c.close()
