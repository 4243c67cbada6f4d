"""The server's Prometheus metrics, on prometheus-client.

Each :class:`ServiceMetrics` has a registry of its own (a process may hold several servers,
as the tests do), exposed by ``GET /metrics``. Every label takes values from a bounded set:
transports, stages and outcomes are fixed vocabularies, error outcomes are the protocol's
error codes, and the reload-error kind is an exception class name folded into a short list
(anything else is ``other``); free text never becomes a label.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

# The *_created series double every counter and histogram and nobody here reads them.
disable_created_metrics()

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.025, 0.05, 0.075, 0.1,
                     0.25, 0.5, 1.0, 2.5, 5.0)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 32, 64)
#: the kinds of reload failure reported by label; any other exception class counts as "other"
RELOAD_ERROR_KINDS = ("BundleError", "FileNotFoundError", "PermissionError", "ValueError", "RuntimeError",
                      "TimeoutError", "OSError")
CONTENT_TYPE = CONTENT_TYPE_LATEST


def reload_error_kind(exc: BaseException) -> str:
    name = type(exc).__name__
    return name if name in RELOAD_ERROR_KINDS else "other"


class ServiceMetrics:
    """The metrics the server exports (names, help and labels in docs/serving.md)."""

    def served_ok(self) -> int:
        """Act requests answered with a chunk, all transports (the counter's own samples)."""
        return int(sum(s.value for metric in self.requests.collect() for s in metric.samples
                       if s.name.endswith("_total") and s.labels.get("outcome") == "ok"))

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("focuspool_requests", "Act requests by transport and outcome (ok or the error code).",
                                ("transport", "outcome"), registry=r)
        self.request_latency = Histogram("focuspool_request_seconds", "Server-side time of an act request, from "
                                         "receipt to reply, by transport.", ("transport",), registry=r,
                                         buckets=LATENCY_BUCKETS_S)
        self.stage_latency = Histogram("focuspool_stage_seconds", "Time per stage: queue, preprocess, encode, sample "
                                       "(encode/sample per batch call).", ("stage",), registry=r,
                                       buckets=LATENCY_BUCKETS_S)
        self.batch_size = Histogram("focuspool_batch_size", "Requests per inference batch.", registry=r,
                                    buckets=BATCH_BUCKETS)
        self.queue_depth = Gauge("focuspool_queue_depth", "Requests waiting for the inference worker.", registry=r)
        self.sessions = Gauge("focuspool_sessions", "Sessions with an observation history.", registry=r)
        self.encoder_frames = Gauge("focuspool_encoder_frames", "Frames encoded by the current model.", registry=r)
        self.cached_frames = Gauge("focuspool_cached_frames", "Frames of requests the current model's frame cache "
                                   "answered without encoding them again.", registry=r)
        self.model_info = Gauge("focuspool_model_info", "The model being served (value 1).",
                                ("name", "version", "trained"), registry=r)
        self.model_loaded_at = Gauge("focuspool_model_loaded_timestamp_seconds", "When the served model loaded.",
                                     registry=r)
        self.reloads = Counter("focuspool_reloads", "Hot reloads by outcome.", ("outcome",), registry=r)
        self.last_reload_ok = Gauge("focuspool_last_reload_success", "1 if the last reload succeeded, 0 if it failed "
                                    "(the old model kept serving).", registry=r)
        self.last_reload_error = Gauge("focuspool_last_reload_error_info", "The kind of the last failed reload's "
                                       "error (value 1), until a reload succeeds; the message itself is in the "
                                       "authenticated /v1/model.", ("kind",), registry=r)
        self.ready = Gauge("focuspool_ready", "1 when a model is loaded and warmed.", registry=r)

    def render(self) -> bytes:
        """The text exposition of every metric."""
        return generate_latest(self.registry)
