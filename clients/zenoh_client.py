"""``ZenohPolicyClient``: the protocol over Zenoh, request/reply and streaming.

``zenoh_client_config`` is the robot-side session configuration (peer mode,
connecting to the server's endpoint, no multicast scouting).

Replicas (``clients.replicas``): where servers announce themselves as replicas, a
request goes to this robot's first-ranked live replica on that replica's own key.
If the replica's token goes (it died or is shutting down), or it answers
``not_ready`` or ``overloaded``, the request is sent to the next one within the same
timeout. Where no replica is announced (a single server that predates them), the
request goes to the shared ``focuspool/<ns>/act``."""

from __future__ import annotations

import dataclasses
import json
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .errors import NotReady, Overloaded, ServiceError, Timeout, error_from_dict
from .protocol import (
    MSGPACK,
    ActRequest,
    ActResponse,
    act_key,
    action_key,
    auth_attachment,
    decode_response,
    encode_request,
    error_key,
    model_key,
    obs_key,
    replica_act_key,
)
from .replicas import LiveReplicas, rank

#: how often a request waiting on a replica checks that the replica is still there (s)
_LIVENESS_POLL_S = 0.02


@dataclass(frozen=True)
class ZenohTls:
    """The TLS files (PEM paths) of a Zenoh session with ``tls/`` endpoints: the CA the
    other side's certificate must chain to, and this side's own certificate and key
    (presented when listening, and when connecting with ``mutual``). One home for the
    keys of Zenoh's config, used by robots, servers and the router."""

    root_ca: str | None = None
    certificate: str | None = None
    private_key: str | None = None
    #: listeners ask connecting peers for a certificate chaining to ``root_ca``
    mutual: bool = False

    def apply(self, cfg: Any) -> None:
        for what, path in (("root CA", self.root_ca), ("certificate", self.certificate),
                           ("private key", self.private_key)):
            if path is not None and not Path(path).is_file():
                raise ValueError(f"TLS {what} file {str(path)!r} does not exist")
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("a TLS certificate needs its private key, and the key its certificate")
        if self.mutual and (self.root_ca is None or self.certificate is None):
            raise ValueError("mutual TLS needs a root CA and this side's certificate and key")
        link = "transport/link/tls"
        if self.root_ca is not None:
            cfg.insert_json5(f"{link}/root_ca_certificate", json.dumps(str(self.root_ca)))
        if self.certificate is not None:
            for side in ("listen", "connect"):
                cfg.insert_json5(f"{link}/{side}_certificate", json.dumps(str(self.certificate)))
                cfg.insert_json5(f"{link}/{side}_private_key", json.dumps(str(self.private_key)))
        if self.mutual:
            cfg.insert_json5(f"{link}/enable_mtls", "true")


def zenoh_client_config(connect: list[str], mode: str = "peer", multicast_scouting: bool = False,
                        listen: list[str] | None = None, tls: ZenohTls | None = None):
    """A Zenoh config for a robot: peer mode, connecting to the server's endpoint(s),
    listening nowhere, no multicast scouting. Peers reconnect by themselves when the
    server restarts; the retry period here (0.2 s growing to 1 s) brings them back
    within about a second of the server (Zenoh's default backoff took ~1.5 s longer).
    ``tls``: the files for ``tls/`` endpoints (at least the server's or router's CA)."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("connect/retry", "{period_init_ms: 200, period_max_ms: 1000, period_increase_factor: 1.5}")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if tls is not None:
        tls.apply(cfg)
    elif any(str(e).startswith("tls/") for e in connect):
        raise ValueError("a tls/ endpoint needs the CA of the server's or router's certificate: set "
                         "$FOCUSPOOL_TLS_ROOT_CA (or pass tls_root_ca to clients.remote.connect_policy)")
    return cfg


class ZenohPolicyClient:
    """Request/reply (``act``) and streaming (``publish`` + ``on_action``) over Zenoh."""

    def __init__(self, connect: list[str] | None = None, namespace: str = "default", token: str | None = None,
                 session=None, timeout: float = 5.0, config=None, replicas: bool = True,
                 tls: ZenohTls | None = None):
        import zenoh

        self._zenoh = zenoh
        self.ns, self.token, self.timeout = namespace, token, timeout
        self._own = session is None
        self.session = session or zenoh.open(config or zenoh_client_config(connect or ["tcp/127.0.0.1:7447"], tls=tls))
        self._att = auth_attachment(token)
        # A declared querier, no reply consolidation: the reply is handed over on arrival.
        self._querier = self.session.declare_querier(
            act_key(self.ns), timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE,
            priority=zenoh.Priority.REAL_TIME, express=True)
        self._publishers: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._lock = threading.Lock()
        self.replicas = LiveReplicas(self.session, namespace) if replicas else None
        #: the replica that answered the last request, and how many requests moved on
        self.last_replica: str | None = None
        self.moved = 0

    def act(self, req: ActRequest, timeout: float | None = None) -> ActResponse:
        body = encode_request(req, "msgpack")
        if self.replicas is not None and self.replicas.ids():
            return self._act_replicas(req.session_id or "", body, self.timeout if timeout is None else timeout)
        if timeout is None or timeout == self.timeout:
            replies = self._querier.get(payload=body, encoding=MSGPACK, attachment=self._att)
        else:
            z = self._zenoh
            replies = self.session.get(act_key(self.ns), payload=body, encoding=MSGPACK, attachment=self._att,
                                       timeout=timeout, consolidation=z.ConsolidationMode.NONE,
                                       priority=z.Priority.REAL_TIME, express=True)
        last_err: ServiceError | None = None
        for reply in replies:
            if reply.ok is not None:
                return decode_response(reply.ok.payload.to_bytes(), "msgpack")
            last_err = decode_error_zenoh(reply.err.payload.to_bytes())
        raise last_err or Timeout(f"no reply within {timeout or self.timeout} s (is a policy server running on "
                                  f"namespace {self.ns!r}?)")

    def _act_replicas(self, robot_id: str, body: bytes, timeout: float) -> ActResponse:
        deadline = time.monotonic() + timeout
        tried: set[str] = set()
        last_err: ServiceError | None = None
        while time.monotonic() < deadline:
            order = [s for s in rank(robot_id, self.replicas.ids()) if s not in tried]
            if not order:
                break
            sid = order[0]
            tried.add(sid)
            out = self._ask(sid, body, deadline)
            if isinstance(out, ActResponse):
                self.last_replica = sid
                return out
            if isinstance(out, (NotReady, Overloaded)) or out is None:
                last_err = out or last_err
                self.moved += 1
                continue  # gone, going, or full: the next replica
            raise out
        raise last_err or Timeout(f"no reply within {timeout} s from replica(s) {sorted(tried)} of namespace "
                                  f"{self.ns!r}")

    def _ask(self, sid: str, body: bytes, deadline: float) -> ActResponse | ServiceError | None:
        """One query to one replica: its response, its error, or None when it left (or
        the query ended unanswered) before replying."""
        z = self._zenoh
        inbox: queue.Queue = queue.Queue()
        self.session.get(replica_act_key(self.ns, sid), z.handlers.Callback(inbox.put, lambda: inbox.put(None)),
                         payload=body, encoding=MSGPACK, attachment=self._att,
                         timeout=max(0.001, deadline - time.monotonic()), consolidation=z.ConsolidationMode.NONE,
                         priority=z.Priority.REAL_TIME, express=True)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return Timeout(f"replica {sid!r} did not reply in time")
            try:
                reply = inbox.get(timeout=min(left, _LIVENESS_POLL_S))
            except queue.Empty:
                if sid not in self.replicas:
                    return None
                continue
            if reply is None:
                return None
            if reply.ok is not None:
                try:
                    return decode_response(reply.ok.payload.to_bytes(), "msgpack")
                except ServiceError as exc:
                    return exc
            return decode_error_zenoh(reply.err.payload.to_bytes())

    def model(self, timeout: float | None = None) -> dict:
        for reply in self.session.get(model_key(self.ns), attachment=self._att, timeout=timeout or self.timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            raise decode_error_zenoh(reply.err.payload.to_bytes())
        raise ServiceError("no reply")

    def publish(self, robot_id: str, req: ActRequest) -> None:
        """Stream mode: publish an observation; the chunk arrives on ``on_action``."""
        with self._lock:
            pub = self._publishers.get(robot_id)
            if pub is None:
                z = self._zenoh
                pub = self.session.declare_publisher(obs_key(self.ns, robot_id), encoding=MSGPACK,
                                                     congestion_control=z.CongestionControl.DROP,
                                                     priority=z.Priority.REAL_TIME, express=True)
                self._publishers[robot_id] = pub
        pub.put(encode_request(dataclasses.replace(req, session_id=None), "msgpack"), attachment=self._att)

    def on_action(self, robot_id: str, callback: Callable[[ActResponse | None, ServiceError | None], None]) -> None:
        """Subscribe to a robot's chunks and errors: ``callback(response, None)`` or
        ``callback(None, error)``, on a Zenoh thread."""

        def on_chunk(sample):
            try:
                callback(decode_response(sample.payload.to_bytes(), "msgpack"), None)
            except ServiceError as exc:
                callback(None, exc)

        def on_error(sample):
            callback(None, decode_error_zenoh(sample.payload.to_bytes()))

        self._subs.append(self.session.declare_subscriber(action_key(self.ns, robot_id), on_chunk))
        self._subs.append(self.session.declare_subscriber(error_key(self.ns, robot_id), on_error))

    def close(self) -> None:
        if self.replicas is not None:
            self.replicas.close()
        for s in self._subs:
            s.undeclare()
        self._querier.undeclare()
        for p in self._publishers.values():
            p.undeclare()
        self._subs, self._publishers = [], {}
        if self._own:
            self.session.close()


def decode_error_zenoh(payload: bytes) -> ServiceError:
    """Zenoh error replies / stream errors carry the JSON error object. An error reply
    that is not one came from Zenoh itself (its query timeout, for one)."""
    try:
        obj = json.loads(payload)
    except ValueError:
        obj = None
    if isinstance(obj, dict) and isinstance(obj.get("error"), dict):
        return error_from_dict(obj["error"])
    text = bytes(payload[:300]).decode("utf-8", "replace")
    if "timeout" in text.lower():
        return Timeout(f"no reply in time (Zenoh: {text})")
    return ServiceError(f"Zenoh error reply: {text}")
