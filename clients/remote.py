"""The policy interface over a running policy server.

    policy = connect_policy("tcp/127.0.0.1:7447", session_id="arm-1", token=TOKEN)      # Zenoh query
    policy = connect_policy("tcp/127.0.0.1:7447", stream=True, session_id="arm-1")      # Zenoh stream
    policy = connect_policy("http://127.0.0.1:8000", session_id="arm-1")                # HTTP

Address forms: ``http://HOST:PORT`` or ``https://HOST:PORT`` for HTTP; a Zenoh
locator ``PROTO/HOST:PORT`` (``tcp/``, ``udp/``, ``tls/``, ``quic/``, ``ws/``, or
``unixsock-stream/PATH``) for Zenoh, where ``stream=True`` picks stream mode (the
robot publishes its frames on ``focuspool/<ns>/robots/<id>/obs`` and the chunk comes
back on ``.../action``) over request/reply. Several Zenoh locators may be given,
comma-separated.
"""

from __future__ import annotations

import os
import queue
import time
from typing import Any

import numpy as np

from .errors import InvalidField, ServiceError, Timeout
from .http_client import HttpPolicyClient
from .policy import Chunk, Observation, PolicySpec, Prefix
from .protocol import SESSION_ID_RE, ActRequest, ActResponse, HistoryFrame

ZENOH_SCHEMES = ("tcp/", "udp/", "tls/", "quic/", "ws/", "unixsock-stream/")


def chunk_from_response(resp: ActResponse, round_trip_ms: float) -> Chunk:
    timing = {k: float(v) for k, v in (resp.timing or {}).items() if isinstance(v, (int, float))}
    timing["round_trip_ms"] = float(round_trip_ms)
    return Chunk(actions=resp.action, start=int(resp.action_start), n_steps=int(resp.n_action_steps),
                 attention=dict(resp.attention), model=dict(resp.model or {}), timing=timing,
                 frame_id=resp.frame_id, actions_sim7=resp.action_sim7)


def explain_refusal(exc: InvalidField, req: ActRequest) -> InvalidField:
    """A server that predates the request's ``history`` field refuses it as unknown:
    say what to do about it instead."""
    if req.history is not None and exc.field == "history" and "unknown field" in exc.message:
        return InvalidField("the server does not take a request's earlier frames (the `history` field, "
                            "docs/protocol.md): upgrade the server, or run the client with --frames server "
                            "(ExecutorConfig(frames='server')), where the server keeps the history", "history")
    return exc


def check_session_id(session_id: Any) -> None:
    """Refuse an id the server would refuse, before any connection is opened for it."""
    if not isinstance(session_id, str) or not SESSION_ID_RE.fullmatch(session_id):
        raise ValueError(f"session id {session_id!r} must be 1-128 characters of A-Z a-z 0-9 _ . : -")


class _RemotePolicy:
    """What the three transports share: the session id, reset-on-next-request, frame
    ids for observations that carry none, the model spec fetched once, and
    request/reply ``act`` over a client with ``act(request)``, ``model()`` and
    ``close()`` (``HttpPolicyClient``, ``ZenohPolicyClient``)."""

    def __init__(self, client: Any, session_id: str, attention: bool = True):
        check_session_id(session_id)
        self.client = client
        self.session_id = session_id
        self.attention = bool(attention)
        self._reset_next = True
        self._next_frame = 0
        self._spec: PolicySpec | None = None

    def reset(self) -> None:
        # The next request carries `reset: true`: the server restarts this session's
        # history with that frame, in the same round trip.
        self._reset_next = True

    def _request(self, obs: Observation, noise: np.ndarray | None, session_id: str | None,
                 prefix: Prefix | None = None) -> ActRequest:
        fid = obs.frame_id
        if fid is None:
            fid = self._next_frame
        self._next_frame = int(fid) + 1
        history = None if obs.history is None else [
            HistoryFrame(images=f.images, state=f.state, frame_id=f.frame_id) for f in obs.history]
        return ActRequest(session_id=session_id, images=obs.images, state=obs.state, timestamp=float(obs.timestamp),
                          frame_id=int(fid), reset=self._reset_next, noise=noise, attention=self.attention,
                          prefix=prefix, history=history)

    def act(self, observation: Observation, noise: np.ndarray | None = None, prefix: Prefix | None = None) -> Chunk:
        req = self._request(observation, noise, self.session_id, prefix)
        t0 = time.perf_counter()
        try:
            resp = self.client.act(req)
        except InvalidField as exc:
            raise explain_refusal(exc, req) from None
        rtt = (time.perf_counter() - t0) * 1e3
        self._reset_next = False
        return chunk_from_response(resp, rtt)

    @property
    def spec(self) -> PolicySpec:
        if self._spec is None:
            self._spec = PolicySpec.from_model_info(self.client.model())
        return self._spec

    def close(self) -> None:
        self.client.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class HttpPolicy(_RemotePolicy):
    """``POST /v1/act`` on a keep-alive connection (msgpack by default)."""

    def __init__(self, url: str, session_id: str = "robot", token: str | None = None, fmt: str = "msgpack",
                 timeout: float = 5.0, attention: bool = True):
        super().__init__(HttpPolicyClient(url, token=token, fmt=fmt, timeout=timeout), session_id, attention)


class ZenohQueryPolicy(_RemotePolicy):
    """A Zenoh query on ``focuspool/<ns>/act`` per chunk."""

    def __init__(self, connect: list[str], session_id: str = "robot", namespace: str = "default",
                 token: str | None = None, timeout: float = 5.0, attention: bool = True, session: Any = None,
                 tls: Any = None):
        from .zenoh_client import ZenohPolicyClient

        check_session_id(session_id)  # before a Zenoh session is opened that nothing would close
        client = ZenohPolicyClient(connect, namespace=namespace, token=token, timeout=timeout, session=session,
                                   tls=tls)
        super().__init__(client, session_id, attention)


class ZenohStreamPolicy(_RemotePolicy):
    """Stream mode: publish the observation on ``.../robots/<id>/obs`` and wait for the
    chunk of that frame on ``.../action`` (or its error on ``.../error``).

    The robot id is the session id. Chunks of other frames (a late reply to an
    earlier, timed-out observation) are discarded."""

    #: seconds without a chunk before the frame is published again (at most timeout / 3);
    #: under the server's default max_age_s (1 s), so the repeat is not refused as stale
    REPUBLISH_S = 0.4

    def __init__(self, connect: list[str], session_id: str = "robot", namespace: str = "default",
                 token: str | None = None, timeout: float = 5.0, attention: bool = True, session: Any = None,
                 tls: Any = None):
        from .zenoh_client import ZenohPolicyClient

        check_session_id(session_id)
        client = ZenohPolicyClient(connect, namespace=namespace, token=token, timeout=timeout, session=session,
                                   tls=tls)
        try:
            super().__init__(client, session_id, attention)
            self.timeout = float(timeout)
            self.republished = 0
            self._inbox: queue.Queue = queue.Queue()
            self.client.on_action(self.session_id, lambda resp, err: self._inbox.put((resp, err)))
            # The model query is a round trip through the server: once its reply is here,
            # the subscriber declarations made before it have reached the server too, so
            # the first chunk cannot be published before anyone listens for it.
            _ = self.spec
        except BaseException:
            client.close()
            raise

    def act(self, observation: Observation, noise: np.ndarray | None = None, prefix: Prefix | None = None) -> Chunk:
        req = self._request(observation, noise, None, prefix)
        while True:  # drop anything left over from an earlier observation
            try:
                self._inbox.get_nowait()
            except queue.Empty:
                break
        t0 = time.perf_counter()
        self.client.publish(self.session_id, req)
        deadline = t0 + self.timeout
        # Stream puts are best effort (congestion control DROP): a frame with no chunk
        # after a while is published again. The server takes the same frame id as a
        # retry (not re-encoded, the history does not advance), so this is safe.
        republish = min(self.REPUBLISH_S, self.timeout / 3)
        next_publish = t0 + republish
        while True:
            now = time.perf_counter()
            if now >= deadline:
                raise Timeout(f"no chunk for frame {req.frame_id} of robot {self.session_id!r} within "
                              f"{self.timeout} s (is a policy server running on this namespace?)")
            if now >= next_publish:
                self.client.publish(self.session_id, req)
                self.republished += 1
                next_publish = now + republish
            try:
                resp, err = self._inbox.get(timeout=max(0.0, min(deadline, next_publish) - now))
            except queue.Empty:
                continue
            if err is not None:  # errors name no frame: one arriving now is taken as this frame's
                raise explain_refusal(err, req) if isinstance(err, InvalidField) else err
            # the frame id restarts with each episode; the echoed timestamp tells this
            # observation's chunk from a late one of an earlier frame with the same id
            if resp.frame_id == req.frame_id and resp.timestamp == req.timestamp:
                break
        rtt = (time.perf_counter() - t0) * 1e3
        self._reset_next = False
        return chunk_from_response(resp, rtt)


def is_http_address(address: str) -> bool:
    return address.startswith(("http://", "https://"))


def zenoh_endpoints(address: str) -> list[str]:
    """The Zenoh locators of ``address`` (comma-separated), each checked for its form."""
    eps = [a.strip() for a in address.split(",") if a.strip()]
    for ep in eps:
        if not ep.startswith(ZENOH_SCHEMES) or ep.split("/", 1)[1] == "":
            raise ValueError(f"{ep!r} is neither an http(s):// URL nor a Zenoh locator "
                             f"({', '.join(s + 'HOST:PORT' for s in ZENOH_SCHEMES[:-1])} or unixsock-stream/PATH)")
    if not eps:
        raise ValueError("empty server address")
    return eps


def check_address(address: str, stream: bool = False) -> None:
    """Refuse a server address of no known form (or HTTP in stream mode), naming it."""
    if is_http_address(address):
        if stream:
            raise ValueError("stream mode is a Zenoh mode; give a Zenoh locator such as tcp/HOST:7447")
    else:
        zenoh_endpoints(address)


def connect_policy(address: str, *, session_id: str = "robot", stream: bool = False, namespace: str = "default",
                   token: str | None = None, timeout: float = 5.0, attention: bool = True,
                   fmt: str = "msgpack", tls_root_ca: str | None = None
                   ) -> HttpPolicy | ZenohQueryPolicy | ZenohStreamPolicy:
    """A remote policy for ``address`` (see the module docstring for the forms).
    ``tls_root_ca``: for ``tls/`` Zenoh endpoints, the CA of the router's or server's
    certificate (default ``$FOCUSPOOL_TLS_ROOT_CA``)."""
    check_address(address, stream)
    if is_http_address(address):
        return HttpPolicy(address, session_id=session_id, token=token, fmt=fmt, timeout=timeout, attention=attention)
    eps = zenoh_endpoints(address)
    ca = tls_root_ca or os.environ.get("FOCUSPOOL_TLS_ROOT_CA") or None
    tls = None
    if ca is not None:
        from .zenoh_client import ZenohTls

        tls = ZenohTls(root_ca=ca)
    cls = ZenohStreamPolicy if stream else ZenohQueryPolicy
    return cls(eps, session_id=session_id, namespace=namespace, token=token, timeout=timeout, attention=attention,
               tls=tls)


__all__ = ["HttpPolicy", "ZenohQueryPolicy", "ZenohStreamPolicy", "connect_policy", "chunk_from_response",
           "ServiceError"]
