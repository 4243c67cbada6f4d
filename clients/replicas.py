"""Several policy servers behind one Zenoh key space: which live replica answers
which robot (docs/serving.md, "Fleet").

Every server declares a liveliness token ``focuspool/<ns>/replicas/<server_id>`` and
answers on ``focuspool/<ns>/replicas/<server_id>/act`` besides the shared
``focuspool/<ns>/act``. Zenoh sends a query on a key that several queryables serve
to one of them, the same one each time, so replicas on the shared key get no
balancing; robots therefore address a replica's own key, chosen here:

- :class:`LiveReplicas` follows the tokens (a liveliness subscriber, plus a
  liveliness query for the ones already there);
- :func:`rank` orders the live replicas for one robot by rendezvous hashing: each
  robot goes to its first replica, the robots spread evenly, and when a replica
  leaves only its own robots move (each to its next one), while a new replica takes
  its share from all the others without any robot restarting.

Servers apply the same ranking to stream-mode frames: a replica handles a robot's
frames only while it ranks first for that robot. A request that carries its history
(docs/protocol.md) gives the same chunk on any replica, so moving a robot loses
nothing; a request without it starts a new history on the replica it moves to.
"""

from __future__ import annotations

import hashlib
import threading
from typing import Any, Callable, Iterable

from .protocol import replica_id_from_key, replica_token_key


def _score(robot_id: str, server_id: str) -> int:
    digest = hashlib.blake2b(f"{robot_id}\x00{server_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def rank(robot_id: str, server_ids: Iterable[str]) -> list[str]:
    """The replicas in the order ``robot_id`` should try them (rendezvous hashing)."""
    return sorted(set(server_ids), key=lambda s: (_score(robot_id, s), s), reverse=True)


class LiveReplicas:
    """The ids of the replicas whose liveliness tokens are up, kept current by a Zenoh
    liveliness subscriber on ``session``. ``on_change(ids)`` is called (on a Zenoh
    thread) after each change."""

    def __init__(self, session: Any, namespace: str, *, on_change: Callable[[frozenset], None] | None = None,
                 snapshot_timeout: float = 1.0):
        self.ns = namespace
        self._ids: set[str] = set()
        self._cond = threading.Condition()
        self._on_change = on_change
        pattern = replica_token_key(namespace, "*")
        self._sub = session.liveliness().declare_subscriber(pattern, self._on_sample, history=True)
        # the tokens already declared, before the first request needs them
        for reply in session.liveliness().get(pattern, timeout=snapshot_timeout):
            if reply.ok is not None:
                self._update(str(reply.ok.key_expr), True)

    def _on_sample(self, sample: Any) -> None:
        import zenoh

        self._update(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _update(self, key: str, alive: bool) -> None:
        sid = replica_id_from_key(key, self.ns)
        if sid is None:
            return
        with self._cond:
            before = set(self._ids)
            (self._ids.add if alive else self._ids.discard)(sid)
            changed = self._ids != before
            ids = frozenset(self._ids)
            self._cond.notify_all()
        if changed and self._on_change is not None:
            self._on_change(ids)

    def ids(self) -> frozenset:
        with self._cond:
            return frozenset(self._ids)

    def __contains__(self, server_id: str) -> bool:
        with self._cond:
            return server_id in self._ids

    def wait(self, predicate: Callable[[frozenset], bool], timeout: float) -> bool:
        """Wait until ``predicate(ids)`` holds (True) or ``timeout`` seconds pass (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(frozenset(self._ids)), timeout)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # the session may be closed already
            pass
