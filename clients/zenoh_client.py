"""``ZenohPolicyClient``: the protocol over Zenoh, request/reply and streaming.

``zenoh_client_config`` is the robot-side session configuration (peer mode,
connecting to the server's endpoint, no multicast scouting)."""

from __future__ import annotations

import dataclasses
import json
import threading
from typing import Any, Callable

from .errors import ServiceError, Timeout, error_from_dict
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
)


def zenoh_client_config(connect: list[str], mode: str = "peer", multicast_scouting: bool = False,
                        listen: list[str] | None = None):
    """A Zenoh config for a robot: peer mode, connecting to the server's endpoint(s),
    listening nowhere, no multicast scouting. Peers reconnect by themselves when the
    server restarts; the retry period here (0.2 s growing to 1 s) brings them back
    within about a second of the server (Zenoh's default backoff took ~1.5 s longer)."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("connect/retry", "{period_init_ms: 200, period_max_ms: 1000, period_increase_factor: 1.5}")
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    return cfg


class ZenohPolicyClient:
    """Request/reply (``act``) and streaming (``publish`` + ``on_action``) over Zenoh."""

    def __init__(self, connect: list[str] | None = None, namespace: str = "default", token: str | None = None,
                 session=None, timeout: float = 5.0, config=None):
        import zenoh

        self._zenoh = zenoh
        self.ns, self.token, self.timeout = namespace, token, timeout
        self._own = session is None
        self.session = session or zenoh.open(config or zenoh_client_config(connect or ["tcp/127.0.0.1:7447"]))
        self._att = auth_attachment(token)
        # A declared querier, no reply consolidation: the reply is handed over on arrival.
        self._querier = self.session.declare_querier(
            act_key(self.ns), timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE,
            priority=zenoh.Priority.REAL_TIME, express=True)
        self._publishers: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._lock = threading.Lock()

    def act(self, req: ActRequest, timeout: float | None = None) -> ActResponse:
        body = encode_request(req, "msgpack")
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
