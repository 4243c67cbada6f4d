"""The shared inference core: one worker thread, micro-batching across transports,
staleness checks, hot reload.

Transports decode a request, then ``submit`` it with a completion callback. The
worker takes the oldest request, waits up to ``batch_window_ms`` for more (but only
while fewer requests are queued than there are recently active sessions, so a lone
robot is never delayed), takes up to ``max_batch`` requests of distinct sessions,
and runs them through ``PolicyRuntime.act_batch``: one encoder call for all new
frames, one sampler call. A second request of a session already in the batch waits
for the next batch (its history depends on the first).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from clients import layout
from clients.errors import InternalError, InvalidField, NotReady, Overloaded, ServiceError, StaleRequest, Superseded
from clients.protocol import ActRequest, ActResponse

from .metrics import ServiceMetrics, reload_error_kind
from .runtime import ActResult, Observation, PolicyRuntime

log = logging.getLogger(__name__)

Done = Callable[["Job", "ActResult | None", "ServiceError | None"], None]


def release_freed_memory() -> None:
    """Give the heap freed by a closed runtime back to the system (glibc's malloc_trim).
    Without it the old sessions' buffers stay in the allocator's arenas: 12 reloads of the
    default bundle grew the process from 151 to 260 MB, with it to 158 MB
    (benchmarks/reload_memory.py)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to trim this way
        pass


@dataclass
class Job:
    request: ActRequest
    session_id: str
    transport: str
    done: Done
    replace_key: str | None = None
    received: float = field(default_factory=time.perf_counter)  # perf_counter when the body was in hand
    received_wall: float = field(default_factory=time.time)
    enqueued: float = 0.0
    dequeued: float = 0.0
    obs: Observation | None = None
    runtime: PolicyRuntime | None = None
    cancelled: bool = False
    finished: bool = False


class ReloadError(RuntimeError):
    pass


class ReloadInProgress(ReloadError):
    pass


class InferenceCore:
    def __init__(
        self,
        runtime: PolicyRuntime | None,
        runtime_factory: Callable[[Path], PolicyRuntime] | None = None,
        *,
        batch_window_ms: float = 2.0,
        max_batch: int = 8,
        max_queue: int = 64,
        max_age_s: float = 1.0,
        activity_window_s: float = 1.0,
        metrics: ServiceMetrics | None = None,
        live_view: Any = None,
        require_history: bool = False,
    ):
        self._runtime = runtime
        #: refuse requests without `history` (a replica of several: a stored history could be wrong)
        self.require_history = require_history
        #: service.live_view.LiveView of the operator page, or None (page off)
        self.live_view = live_view
        self._factory = runtime_factory
        self.window_s = batch_window_ms / 1e3
        self.max_batch = max_batch
        self.max_queue = max_queue
        self.max_age_s = max_age_s
        self.activity_window_s = activity_window_s
        self.metrics = metrics or ServiceMetrics()
        self._queue: deque[Job] = deque()
        self._cond = threading.Condition()
        self._batch_lock = threading.Lock()
        self._reload_lock = threading.Lock()
        self._last_seen: dict[str, float] = {}
        self._stopping = False
        self._draining = False
        self._running = 0  # jobs taken from the queue and not finished yet
        self._thread: threading.Thread | None = None
        self.last_reload: dict | None = None
        self.batches = 0
        if runtime is not None:
            self._model_metrics(runtime)

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._stopping = False
            self._thread = threading.Thread(target=self._loop, name="focuspool-inference", daemon=True)
            self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        with self._cond:
            self._stopping = True
            left = list(self._queue)
            self._queue.clear()
            self._cond.notify_all()
        for job in left:
            self._finish(job, None, NotReady("server is shutting down"))
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None

    @property
    def runtime(self) -> PolicyRuntime | None:
        return self._runtime

    @property
    def ready(self) -> bool:
        rt = self._runtime
        return (rt is not None and rt.warmed and self._thread is not None and not self._stopping
                and not self._draining)

    @property
    def draining(self) -> bool:
        return self._draining

    def drain(self, timeout: float) -> bool:
        """Stop taking requests (``not_ready``), then wait up to ``timeout`` s for the
        queued and running ones to finish. True if everything finished."""
        with self._cond:
            self._draining = True
            self._cond.notify_all()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._cond:
                if not self._queue and not self._running:
                    return True
            time.sleep(0.01)
        with self._cond:
            return not self._queue and not self._running

    def queue_depth(self) -> int:
        return len(self._queue)

    # -- submission -------------------------------------------------------------------------
    def check_fresh(self, request: ActRequest, now: float | None = None, queued: bool = False) -> None:
        if not self.max_age_s:
            return
        age = (now or time.time()) - request.timestamp
        if age > self.max_age_s:
            where = " after waiting in the queue" if queued else ""
            raise StaleRequest(f"observation is {age:.3f} s old{where} (max_age_s {self.max_age_s}); "
                               "check the client clock (NTP) and the link", "timestamp", age_s=round(age, 4))
        if age < -self.max_age_s:
            raise StaleRequest(f"timestamp is {-age:.3f} s in the future (max_age_s {self.max_age_s}); "
                               "check the client clock (NTP)", "timestamp", age_s=round(age, 4))

    def check_history(self, request: ActRequest, rt: PolicyRuntime) -> None:
        if self.require_history and request.history is None and rt.n_obs_steps > 1:
            raise InvalidField(f"this server is one of several replicas (require_history): send each request with "
                               f"its {rt.n_obs_steps - 1} earlier frame(s) as `history` (docs/protocol.md); the "
                               "Python clients do so by default (--frames tick or request; upgrade a client that "
                               "does not)", "history")

    def submit(self, request: ActRequest, transport: str, done: Done, *, session_id: str | None = None,
               replace_key: str | None = None, received: float | None = None,
               received_wall: float | None = None) -> Job:
        """Validate and enqueue; raises ``ServiceError`` (nothing enqueued) on a bad
        request. ``done`` is called once, later, from the worker thread."""
        sid = session_id or request.session_id
        job = Job(request, sid, transport, done, replace_key)
        if received is not None:
            job.received = received
        if received_wall is not None:
            job.received_wall = received_wall
        rt = self._runtime
        if self._draining:
            raise NotReady("server is shutting down")
        if rt is None or self._thread is None or self._stopping:
            raise NotReady("no model is loaded yet" if rt is None else "server is not running")
        try:
            self.check_fresh(request, job.received_wall)
            self.check_history(request, rt)
            job.obs = rt.prepare_request(sid, request)
        except ServiceError as exc:
            if self.live_view is not None:
                self.live_view.record_error(sid, exc.code, str(exc))
            raise
        job.runtime = rt
        superseded: list[Job] = []
        try:
            with self._cond:
                if replace_key is not None:
                    for old in [j for j in self._queue if j.replace_key == replace_key]:
                        self._queue.remove(old)
                        superseded.append(old)
                if len(self._queue) >= self.max_queue:
                    raise Overloaded(f"{len(self._queue)} requests are queued (max_queue {self.max_queue}); "
                                     "retry later")
                job.enqueued = time.perf_counter()
                self._queue.append(job)
                if self.window_s > 0:  # only the batch window reads (and prunes) it
                    self._last_seen[sid] = job.enqueued
                self._cond.notify()
        finally:
            for old in superseded:
                self._finish(old, None, Superseded("a newer observation of this robot replaced it"))
            self.metrics.queue_depth.set(len(self._queue))
        return job

    def count_error(self, transport: str, exc: ServiceError) -> None:
        """Transports count the errors they raise before ``submit`` (decode, auth, size)."""
        self.metrics.requests.labels(transport, exc.code).inc()

    # -- worker ---------------------------------------------------------------------------
    def _active_sessions(self, now: float) -> int:
        cutoff = now - self.activity_window_s
        stale = [s for s, t in self._last_seen.items() if t < cutoff]
        for s in stale:
            del self._last_seen[s]
        return len(self._last_seen)

    def _take_batch(self) -> list[Job]:
        batch, seen, keep = [], set(), deque()
        while self._queue:
            j = self._queue.popleft()
            if j.cancelled:
                continue
            if j.session_id in seen or len(batch) >= self.max_batch:
                keep.append(j)
            else:
                seen.add(j.session_id)
                batch.append(j)
        self._queue = keep
        return batch

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    return
                if self.window_s > 0:
                    deadline = self._queue[0].enqueued + self.window_s
                    target = min(self.max_batch, self._active_sessions(time.perf_counter()))
                    while not self._stopping:
                        distinct = len({j.session_id for j in self._queue})
                        remaining = deadline - time.perf_counter()
                        if distinct >= target or remaining <= 0:
                            break
                        self._cond.wait(remaining)
                batch = self._take_batch()
                self._running += len(batch)
                self.metrics.queue_depth.set(len(self._queue))
            if batch:
                try:
                    with self._batch_lock:
                        self._run(batch, self._runtime)
                finally:
                    with self._cond:
                        self._running -= len(batch)

    def _run(self, batch: list[Job], rt: PolicyRuntime) -> None:
        now_wall = time.time()
        ready: list[Job] = []
        for job in batch:
            job.dequeued = time.perf_counter()
            if job.cancelled:  # timed out while queued: no inference, the history stays put
                job.finished = True
                continue
            try:
                self.check_fresh(job.request, now_wall, queued=True)
                if job.runtime is not rt:  # a reload happened since submit: validate for the new model
                    self.check_history(job.request, rt)
                    job.obs = rt.prepare_request(job.session_id, job.request)
                    job.runtime = rt
            except ServiceError as exc:
                self._finish(job, None, exc)
                continue
            ready.append(job)
        if not ready:
            return
        try:
            results = rt.act_batch([j.obs for j in ready])  # type: ignore[misc]
        except Exception as exc:  # an onnxruntime failure: every request of the batch fails
            log.exception("inference batch of %d failed", len(ready))
            for job in ready:
                self._finish(job, None, InternalError(f"inference failed: {type(exc).__name__}: {exc}"[:500]))
            return
        self.batches += 1
        m = self.metrics
        m.batch_size.observe(len(ready))
        r0 = results[0]
        if any(r.encoded for r in results):  # a batch of retried frames ran no encoder: no encode time
            m.stage_latency.labels("encode").observe(r0.timing["encode_ms"] / 1e3)
        m.stage_latency.labels("sample").observe(r0.timing["sample_ms"] / 1e3)
        m.sessions.set(rt.session_count())
        m.encoder_frames.set(rt.stats.encoder_frames)
        m.cached_frames.set(rt.stats.cached_frames)
        for job, res in zip(ready, results):
            m.stage_latency.labels("queue").observe(job.dequeued - job.enqueued)
            m.stage_latency.labels("preprocess").observe(res.timing["preprocess_ms"] / 1e3)
            if not (np.isfinite(res.action).all() and (res.action_sim7 is None or np.isfinite(res.action_sim7).all())):
                # never send a robot NaN or infinity; the request is answered `internal`
                log.error("model %s produced non-finite actions for session %s", rt.version, job.session_id)
                rt.reset(job.session_id)  # the frame's features are in its history: start that afresh
                self._finish(job, None, InternalError("the model produced non-finite actions; the session's "
                                                      "history was reset"))
                continue
            self._finish(job, res, None)

    def _finish(self, job: Job, result: ActResult | None, error: ServiceError | None) -> None:
        if job.finished:
            return
        job.finished = True
        if job.cancelled:  # the transport gave up (HTTP 504) and counted it already
            return
        self.metrics.requests.labels(job.transport, "ok" if error is None else error.code).inc()
        self.metrics.request_latency.labels(job.transport).observe(time.perf_counter() - job.received)
        if self.live_view is not None:  # references only: the page encodes off this path
            if error is None and result is not None:
                self.live_view.record(job.session_id, job.request.images, result,
                                      {**result.timing, "queue_ms": (job.dequeued - job.enqueued) * 1e3,
                                       "batch_size": result.batch_size},
                                      0 if job.request.prefix is None else len(job.request.prefix.actions))
            elif error is not None:
                self.live_view.record_error(job.session_id, error.code, str(error))
        try:
            job.done(job, result, error)
        except Exception:
            log.exception("reply callback of %s failed", job.transport)

    # -- responses ----------------------------------------------------------------------------
    def response(self, job: Job, result: ActResult) -> ActResponse:
        rt = job.runtime
        m = rt.manifest  # type: ignore[union-attr]
        t = result.timing
        timing = {
            "received": job.received_wall,
            "queue_ms": (job.dequeued - job.enqueued) * 1e3,
            "preprocess_ms": t["preprocess_ms"],
            "encode_ms": t["encode_ms"],
            "sample_ms": t["sample_ms"],
            "postprocess_ms": t["postprocess_ms"],
            "inference_ms": t["inference_ms"],
            "batch_size": result.batch_size,
            "server_ms": (time.perf_counter() - job.received) * 1e3,
        }
        return ActResponse(
            session_id=result.session_id, frame_id=result.frame_id, timestamp=job.request.timestamp,
            action=result.action,
            action_sim7=result.action_sim7 if job.request.sim7 else None,
            attention=result.attention if job.request.attention else {},
            n_action_steps=m.n_action_steps, action_start=layout.action_start(m.n_obs_steps),
            model={"name": m.name, "version": result.model_version, "trained": m.trained},
            timing=timing, encoded=result.encoded, history_started=result.history_started,
        )

    # -- sessions / reload ------------------------------------------------------------------------
    def reset(self, session_id: str) -> bool:
        rt = self._runtime
        if rt is None:
            raise NotReady("no model is loaded yet")
        return rt.reset(session_id)

    def _model_metrics(self, rt: PolicyRuntime) -> None:
        m = self.metrics
        m.model_info.clear()
        m.model_info.labels(rt.name, rt.version, str(rt.trained).lower()).set(1)
        m.model_loaded_at.set(rt.loaded_at)
        m.ready.set(1 if rt.warmed else 0)

    def install(self, rt: PolicyRuntime) -> PolicyRuntime | None:
        """Swap in a loaded, warmed runtime between batches; returns the old one."""
        with self._batch_lock:
            old, self._runtime = self._runtime, rt
        self._model_metrics(rt)
        return old

    def reload(self, bundle_dir: str | Path | None = None) -> dict:
        """Load + verify + warm a bundle beside the served one, then swap atomically.
        On failure the old model keeps serving and ``ReloadError`` says why."""
        if self._factory is None:
            raise ReloadError("this core has no runtime factory")
        if not self._reload_lock.acquire(blocking=False):
            raise ReloadInProgress("a reload is already in progress")
        try:
            cur = self._runtime
            path = Path(bundle_dir) if bundle_dir else (cur.bundle.path if cur is not None else None)
            if path is None:
                raise ReloadError("no bundle path given and no model loaded")
            t0 = time.perf_counter()
            try:
                new = self._factory(path)
            except Exception as exc:
                msg = f"{type(exc).__name__}: {exc}" if not isinstance(exc, ValueError) else str(exc)
                self.last_reload = {"ok": False, "at": time.time(), "path": str(path), "error": msg,
                                    "serving": None if cur is None else cur.version}
                self.metrics.reloads.labels("failed").inc()
                self.metrics.last_reload_ok.set(0)
                self.metrics.last_reload_error.clear()
                # a fixed kind, never the message: /metrics may be public and the message
                # can quote file contents
                self.metrics.last_reload_error.labels(reload_error_kind(exc)).set(1)
                log.error("reload of %s failed, still serving %s: %s", path, None if cur is None else cur.version, msg)
                raise ReloadError(msg) from None
            old = self.install(new)
            if old is not None and old is not new:
                old.close()
                release_freed_memory()
            self.last_reload = {"ok": True, "at": time.time(), "path": str(path), "error": None,
                                "serving": new.version, "previous": None if old is None else old.version,
                                "seconds": round(time.perf_counter() - t0, 3)}
            self.metrics.reloads.labels("ok").inc()
            self.metrics.last_reload_ok.set(1)
            self.metrics.last_reload_error.clear()
            log.info("reloaded %s: now serving %s %s", path, new.name, new.version)
            return self.last_reload
        finally:
            self._reload_lock.release()
