"""A small Prometheus registry (text exposition format 0.0.4), thread-safe, no dependency."""

from __future__ import annotations

import bisect
import math
import threading
from typing import Callable, Iterable, Sequence

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.025, 0.05, 0.075, 0.1,
                     0.25, 0.5, 1.0, 2.5, 5.0)
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 32, 64)


def _escape(v: str) -> str:
    return str(v).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(names: Sequence[str], values: Sequence[str], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _num(v: float) -> str:
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    if float(v).is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


class _Metric:
    kind = ""

    def __init__(self, name: str, help: str, labelnames: Sequence[str] = ()):
        self.name, self.help, self.labelnames = name, help, tuple(labelnames)
        self._lock = threading.Lock()

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]


class Counter(_Metric):
    kind = "counter"

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self._values: dict[tuple, float] = {}

    def inc(self, *labels: str, amount: float = 1.0) -> None:
        with self._lock:
            self._values[labels] = self._values.get(labels, 0.0) + amount

    def get(self, *labels: str) -> float:
        return self._values.get(labels, 0.0)

    def render(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        return self.header() + [f"{self.name}{_labels(self.labelnames, k)} {_num(v)}" for k, v in items]


class Gauge(_Metric):
    kind = "gauge"

    def __init__(self, name, help, labelnames=(), fn: Callable[[], Iterable[tuple[tuple, float]]] | None = None):
        super().__init__(name, help, labelnames)
        self._values: dict[tuple, float] = {}
        self._fn = fn

    def set(self, value: float, *labels: str) -> None:
        with self._lock:
            self._values[labels] = float(value)

    def clear(self) -> None:
        with self._lock:
            self._values.clear()

    def render(self) -> list[str]:
        with self._lock:
            items = dict(self._values)
        if self._fn is not None:
            items.update(dict(self._fn()))
        return self.header() + [f"{self.name}{_labels(self.labelnames, k)} {_num(v)}" for k, v in sorted(items.items())]


class Histogram(_Metric):
    kind = "histogram"

    def __init__(self, name, help, labelnames=(), buckets: Sequence[float] = LATENCY_BUCKETS_S):
        super().__init__(name, help, labelnames)
        self.buckets = tuple(sorted(buckets))
        self._data: dict[tuple, list] = {}  # labels -> [bucket counts..., sum, count]

    def observe(self, value: float, *labels: str) -> None:
        i = bisect.bisect_left(self.buckets, value)
        with self._lock:
            d = self._data.get(labels)
            if d is None:
                d = self._data[labels] = [0] * len(self.buckets) + [0.0, 0]
            if i < len(self.buckets):
                d[i] += 1
            d[-2] += value
            d[-1] += 1

    def count(self, *labels: str) -> int:
        d = self._data.get(labels)
        return 0 if d is None else d[-1]

    def render(self) -> list[str]:
        with self._lock:
            items = sorted((k, list(v)) for k, v in self._data.items())
        out = self.header()
        for k, d in items:
            acc = 0
            for b, c in zip(self.buckets, d):
                acc += c
                le = 'le="' + _num(b) + '"'
                out.append(f"{self.name}_bucket{_labels(self.labelnames, k, le)} {acc}")
            inf = 'le="+Inf"'
            out.append(f"{self.name}_bucket{_labels(self.labelnames, k, inf)} {d[-1]}")
            out.append(f"{self.name}_sum{_labels(self.labelnames, k)} {_num(d[-2])}")
            out.append(f"{self.name}_count{_labels(self.labelnames, k)} {d[-1]}")
        return out


class Registry:
    def __init__(self):
        self._metrics: list[_Metric] = []

    def add(self, metric: _Metric) -> _Metric:
        self._metrics.append(metric)
        return metric

    def counter(self, name, help, labelnames=()) -> Counter:
        return self.add(Counter(name, help, labelnames))  # type: ignore[return-value]

    def gauge(self, name, help, labelnames=(), fn=None) -> Gauge:
        return self.add(Gauge(name, help, labelnames, fn))  # type: ignore[return-value]

    def histogram(self, name, help, labelnames=(), buckets=LATENCY_BUCKETS_S) -> Histogram:
        return self.add(Histogram(name, help, labelnames, buckets))  # type: ignore[return-value]

    def render(self) -> str:
        lines: list[str] = []
        for m in self._metrics:
            lines += m.render()
        return "\n".join(lines) + "\n"


class ServiceMetrics:
    """The metrics the server exports."""

    def __init__(self):
        r = self.registry = Registry()
        self.requests = r.counter("focuspool_requests_total", "Act requests by transport and outcome "
                                  "(ok or the error code).", ("transport", "outcome"))
        self.request_latency = r.histogram("focuspool_request_seconds", "Server-side time of an act request, "
                                           "from receipt to reply, by transport.", ("transport",))
        self.stage_latency = r.histogram("focuspool_stage_seconds", "Time per stage: queue, preprocess, "
                                         "encode, sample (encode/sample per batch call).", ("stage",))
        self.batch_size = r.histogram("focuspool_batch_size", "Requests per inference batch.", (), BATCH_BUCKETS)
        self.queue_depth = r.gauge("focuspool_queue_depth", "Requests waiting for the inference worker.")
        self.sessions = r.gauge("focuspool_sessions", "Sessions with an observation history.")
        self.encoder_frames = r.gauge("focuspool_encoder_frames", "Frames encoded by the current model.")
        self.model_info = r.gauge("focuspool_model_info", "The model being served (value 1).",
                                  ("name", "version", "trained"))
        self.model_loaded_at = r.gauge("focuspool_model_loaded_timestamp_seconds", "When the served model loaded.")
        self.reloads = r.counter("focuspool_reloads_total", "Hot reloads by outcome.", ("outcome",))
        self.last_reload_ok = r.gauge("focuspool_last_reload_success", "1 if the last reload succeeded, "
                                      "0 if it failed (the old model kept serving).")
        self.last_reload_error = r.gauge("focuspool_last_reload_error_info", "The kind of the last failed "
                                         "reload's error (value 1), until a reload succeeds; the message itself "
                                         "is in the authenticated /v1/model.", ("kind",))
        self.ready = r.gauge("focuspool_ready", "1 when a model is loaded and warmed.")
