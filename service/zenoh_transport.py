"""The Zenoh side of the server (docs/protocol.md, "Zenoh").

- queryable ``focuspool/<ns>/act``: request/reply, msgpack body in the query payload;
  the reply is the msgpack response, or ``reply_err`` with the JSON error object;
- queryable ``focuspool/<ns>/model``: the manifest and model info as JSON;
- subscriber ``focuspool/<ns>/robots/*/obs``: stream mode; each chunk is published on
  ``focuspool/<ns>/robots/<robot_id>/action``, each error (JSON) on ``.../error``;
  a robot's newer observation replaces one still waiting in the queue;
- liveliness token ``focuspool/<ns>/servers/<server_id>``;
- as a replica (clients.replicas, docs/serving.md "Fleet"): queryable
  ``focuspool/<ns>/replicas/<server_id>/act``, announced by the liveliness token
  ``focuspool/<ns>/replicas/<server_id>`` once it is declared; stream-mode frames of
  a robot are handled only while this server ranks first for it among the live
  replicas (the others drop them unread).

The token, when configured, travels in the attachment (msgpack ``{"token": ...}``).
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
import time
from collections import OrderedDict
from typing import Any, Callable

from clients import protocol as P
from clients.errors import BadRequest, InvalidField, PayloadTooLarge, ServiceError, Superseded, Unauthorized
from clients.replicas import LiveReplicas, rank
from clients.zenoh_client import ZenohTls

from .core import InferenceCore, Job

log = logging.getLogger(__name__)

MAX_PUBLISHERS = 1024


def make_zenoh_config(settings):
    import zenoh

    cfg = zenoh.Config.from_file(str(settings.zenoh_config_file)) if settings.zenoh_config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(settings.zenoh_mode))
    cfg.insert_json5("listen/endpoints", json.dumps(list(settings.zenoh_listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(settings.zenoh_connect)))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(settings.zenoh_multicast_scouting)))
    files = (settings.zenoh_tls_root_ca, settings.zenoh_tls_certificate, settings.zenoh_tls_private_key)
    if any(f is not None for f in files):
        ZenohTls(*(None if f is None else str(f) for f in files), mutual=settings.zenoh_tls_mutual).apply(cfg)
    return cfg


class ZenohTransport:
    def __init__(self, core: InferenceCore, settings, model_info: Callable[[], dict],
                 status: Callable[[], dict] | None = None):
        self.core = core
        self.status = status
        self.settings = settings
        self.ns = settings.namespace
        self.token = settings.token_value
        self.max_payload = settings.max_payload_bytes
        self.model_info = model_info
        self.session = None
        self._entities: list[Any] = []
        self._publishers: OrderedDict[str, tuple[Any, Any]] = OrderedDict()
        self._pub_lock = threading.Lock()
        self._liveliness = None
        self._replica_token = None
        self.replicas: LiveReplicas | None = None

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        import zenoh

        self._z = zenoh
        self.session = zenoh.open(make_zenoh_config(self.settings))
        s = self.session
        self._entities.append(s.declare_queryable(P.act_key(self.ns), self._on_act_query, complete=True))
        self._entities.append(s.declare_queryable(P.model_key(self.ns), self._on_model_query, complete=True))
        self._entities.append(s.declare_subscriber(f"focuspool/{self.ns}/robots/*/obs", self._on_obs))
        self._liveliness = s.liveliness().declare_token(P.server_token_key(self.ns, self.settings.server_id))
        sid = self.settings.server_id
        self._entities.append(s.declare_queryable(P.replica_act_key(self.ns, sid), self._on_act_query, complete=True))
        if self.status is not None:
            self._entities.append(s.declare_queryable(P.replica_status_key(self.ns, sid), self._on_status_query,
                                                      complete=True))
        self.replicas = LiveReplicas(s, self.ns)
        # announced last: a robot that sees the token finds the queryable there
        self._replica_token = s.liveliness().declare_token(P.replica_token_key(self.ns, sid))
        log.info("zenoh: serving %s on %s (mode %s)", P.act_key(self.ns), self.settings.zenoh_listen,
                 self.settings.zenoh_mode)

    def withdraw(self) -> None:
        """Stop announcing this server as a replica (robots move to the others) while it
        still answers what is under way: the first step of a drain."""
        token, self._replica_token = self._replica_token, None
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass

    def owns(self, robot_id: str) -> bool:
        """Whether this server handles the robot's stream-mode frames: it ranks first for
        the robot among the live replicas (itself included)."""
        if self.replicas is None:
            return True
        sid = self.settings.server_id
        return rank(robot_id, self.replicas.ids() | {sid})[0] == sid

    def stop(self) -> None:
        if self.session is None:
            return
        self.withdraw()
        if self.replicas is not None:
            self.replicas.close()
            self.replicas = None
        for e in [self._liveliness, *self._entities]:
            try:
                if e is not None:
                    e.undeclare()
            except Exception:
                pass
        with self._pub_lock:
            for pub, epub in self._publishers.values():
                for p in (pub, epub):
                    try:
                        p.undeclare()
                    except Exception:
                        pass
            self._publishers.clear()
        self._entities, self._liveliness = [], None
        try:
            self.session.close()
        finally:
            self.session = None

    # -- helpers ----------------------------------------------------------------------------
    def _authorize(self, attachment) -> None:
        if self.token is None:
            return
        tok = P.token_from_attachment(attachment.to_bytes() if attachment is not None else None)
        if tok is None:
            raise Unauthorized("a token is required: attachment msgpack {\"token\": ...}")
        if not hmac.compare_digest(tok.encode(), self.token.encode()):
            raise Unauthorized("invalid token")

    def _payload(self, zbytes) -> bytes:
        if zbytes is None:
            raise BadRequest("the query carries no payload")
        n = len(zbytes)
        if n > self.max_payload:
            raise PayloadTooLarge(f"payload is {n} bytes (max_payload_bytes {self.max_payload})", "payload",
                                  limit=self.max_payload)
        return zbytes.to_bytes()

    def _image_hw(self) -> dict | None:
        rt = self.core.runtime
        return None if rt is None else rt.image_hw

    @staticmethod
    def _err_bytes(exc: ServiceError) -> bytes:
        return P.encode_error(exc, "json")

    # -- request / reply ---------------------------------------------------------------------
    def _on_act_query(self, query) -> None:
        t_recv, t_wall = time.perf_counter(), time.time()
        try:
            self._authorize(query.attachment)
            body = self._payload(query.payload)
            req = P.decode_request(body, "msgpack", image_hw=self._image_hw())
            self.core.submit(req, "zenoh_query", self._reply_query(query), received=t_recv, received_wall=t_wall)
        except ServiceError as exc:
            self.core.count_error("zenoh_query", exc)
            self._reply_err(query, exc)
        except Exception as exc:  # never let a callback die silently
            log.exception("zenoh act query failed")
            self._reply_err(query, ServiceError(f"internal error: {type(exc).__name__}"))

    def _reply_query(self, query) -> Callable[[Job, Any, ServiceError | None], None]:
        key = str(query.key_expr)  # the shared key or this replica's own: a reply must match its query

        def done(job: Job, result, error: ServiceError | None) -> None:
            if error is not None:
                self._reply_err(query, error)
                return
            try:
                resp = self.core.response(job, result)
                # express: sent at once, not held for batching (the robot is waiting on it)
                query.reply(key, P.encode_response(resp, "msgpack"), encoding=P.MSGPACK, express=True)
            except Exception:
                log.exception("zenoh reply failed")
            finally:
                self._drop(query)

        return done

    def _reply_err(self, query, exc: ServiceError) -> None:
        try:
            query.reply_err(self._err_bytes(exc), encoding=P.JSON)
        except Exception:
            log.exception("zenoh reply_err failed")
        finally:
            self._drop(query)

    @staticmethod
    def _drop(query) -> None:
        try:
            query.drop()
        except Exception:
            pass

    def _reply_json(self, query, what: str, info: Callable[[], dict]) -> None:
        """A token-checked query answered with ``info()`` as JSON (the model, a status)."""
        try:
            self._authorize(query.attachment)
            query.reply(str(query.key_expr), json.dumps(info()).encode(), encoding=P.JSON)
        except ServiceError as exc:
            query.reply_err(self._err_bytes(exc), encoding=P.JSON)
        except Exception as exc:
            log.exception("zenoh %s query failed", what)
            query.reply_err(self._err_bytes(ServiceError(f"internal error: {type(exc).__name__}")), encoding=P.JSON)
        finally:
            self._drop(query)

    def _on_model_query(self, query) -> None:
        self._reply_json(query, "model", self.model_info)

    def _on_status_query(self, query) -> None:
        self._reply_json(query, "status", self.status)

    def gather_status(self, timeout: float) -> list[dict]:
        """The status of every replica that answers within ``timeout`` (this one too)."""
        session = self.session
        if session is None:
            return []
        out = []
        z = self._z
        replies = session.get(P.replica_status_key(self.ns, "*"), attachment=P.auth_attachment(self.token),
                              timeout=timeout, target=z.QueryTarget.ALL, consolidation=z.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is not None:
                try:
                    out.append(json.loads(reply.ok.payload.to_bytes()))
                except ValueError:
                    log.warning("a replica's status is not JSON: %s", reply.ok.key_expr)
        return out

    # -- streaming ------------------------------------------------------------------------------
    def _publishers_for(self, robot_id: str):
        with self._pub_lock:
            pair = self._publishers.get(robot_id)
            if pair is None:
                z = self._z
                pub = self.session.declare_publisher(
                    P.action_key(self.ns, robot_id), encoding=P.MSGPACK,
                    congestion_control=z.CongestionControl.DROP, priority=z.Priority.REAL_TIME, express=True)
                epub = self.session.declare_publisher(P.error_key(self.ns, robot_id), encoding=P.JSON)
                pair = self._publishers[robot_id] = (pub, epub)
                while len(self._publishers) > MAX_PUBLISHERS:
                    _, (a, b) = self._publishers.popitem(last=False)
                    a.undeclare()
                    b.undeclare()
            else:
                self._publishers.move_to_end(robot_id)
            return pair

    def _publish_error(self, robot_id: str, exc: ServiceError) -> None:
        try:
            with self._pub_lock:
                pair = self._publishers.get(robot_id)
            session = self.session
            if pair is not None:
                pair[1].put(self._err_bytes(exc))
            elif session is not None:  # None: stopped, with queued jobs failing after it
                # no publisher declared for a sender that has had no chunk: a stream of refused
                # messages (a peer without the token, on many ids) must not evict the robots' ones
                session.put(P.error_key(self.ns, robot_id), self._err_bytes(exc), encoding=P.JSON)
        except Exception:
            log.exception("zenoh error publication failed")

    def _on_obs(self, sample) -> None:
        t_recv, t_wall = time.perf_counter(), time.time()
        robot_id = P.robot_id_from_key(str(sample.key_expr))
        if robot_id is None or not P.SESSION_ID_RE.fullmatch(robot_id):
            # no error key to answer on (the id is what is wrong): counted and logged only
            self.core.count_error("zenoh_stream", InvalidField("invalid robot id in the key expression", "key"))
            log.warning("ignoring observation on %s (robot id must match %s)", sample.key_expr,
                        P.SESSION_ID_RE.pattern)
            return
        if not self.owns(robot_id):
            return  # another replica's robot
        try:
            self._authorize(sample.attachment)
            body = self._payload(sample.payload)
            req = P.decode_request(body, "msgpack", require_session=False, image_hw=self._image_hw())
            if req.session_id is not None and req.session_id != robot_id:
                raise InvalidField(f"session_id {req.session_id!r} differs from the robot id {robot_id!r} of the "
                                   "key expression (leave it out in stream mode)", "session_id")
            req.session_id = robot_id
            self.core.submit(req, "zenoh_stream", self._publish_result(robot_id), session_id=robot_id,
                             replace_key=robot_id, received=t_recv, received_wall=t_wall)
        except ServiceError as exc:
            self.core.count_error("zenoh_stream", exc)
            self._publish_error(robot_id, exc)
        except Exception as exc:
            log.exception("zenoh observation failed")
            self._publish_error(robot_id, ServiceError(f"internal error: {type(exc).__name__}"))

    def _publish_result(self, robot_id: str):
        def done(job: Job, result, error: ServiceError | None) -> None:
            if error is not None:
                if not isinstance(error, Superseded):
                    self._publish_error(robot_id, error)
                return
            try:
                resp = self.core.response(job, result)
                self._publishers_for(robot_id)[0].put(P.encode_response(resp, "msgpack"))
            except Exception:
                log.exception("zenoh action publication failed")

        return done
