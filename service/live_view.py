"""What the operator page (``/ui``, docs/serving.md) shows, collected off the inference path.

The inference worker only hands over references: when a request finishes,
``record`` keeps the request's decoded frames, the chunk, the attention and the
timing of that session's latest request, and the time (an assignment and a deque
append; nothing is copied or encoded). Everything else (JPEG encoding of the frames,
reading the Prometheus histograms, JSON) happens in ``snapshot``, which the page's
event stream calls a few times a second from its own thread, and only while a page
is open. The cost with one viewer is measured by ``benchmarks/ui_cost.py``.
"""

from __future__ import annotations

import base64
import io
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clients import layout

#: requests per session kept for the request rate (seconds)
RATE_WINDOW_S = 5.0


@dataclass
class _Session:
    images: dict[str, Any] = field(default_factory=dict)
    action: np.ndarray | None = None
    attention: dict[str, np.ndarray] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)
    prefix_rows: int = 0
    frame_id: int | None = None
    updated: float = 0.0
    times: deque = field(default_factory=lambda: deque(maxlen=256))
    last_error: tuple[float, str, str] | None = None


class LiveView:
    """The latest request of the most recent ``max_sessions`` sessions, and their errors."""

    def __init__(self, max_sessions: int = 8) -> None:
        self.max_sessions = max_sessions
        self._sessions: OrderedDict[str, _Session] = OrderedDict()
        self._lock = threading.Lock()
        self.viewers = 0

    # -- the inference side: references only ----------------------------------------------------
    def _session(self, sid: str) -> _Session:
        s = self._sessions.get(sid)
        if s is None:
            s = self._sessions[sid] = _Session()
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        else:
            self._sessions.move_to_end(sid)
        return s

    def record(self, session_id: str, images: dict, result: Any, timing: dict, prefix_rows: int = 0) -> None:
        now = time.time()
        with self._lock:
            s = self._session(session_id)
            s.images, s.action, s.attention, s.timing = images, result.action, result.attention, timing
            s.frame_id, s.updated, s.prefix_rows = result.frame_id, now, prefix_rows
            s.times.append(now)

    def record_error(self, session_id: str | None, code: str, message: str) -> None:
        if not session_id:
            return
        with self._lock:
            s = self._session(session_id)
            s.last_error = (time.time(), code, message[:300])
            s.times.append(time.time())

    # -- the page side ----------------------------------------------------------------------------
    def snapshot(self, runtime: Any, metrics: Any, queue_depth: int) -> dict:
        """Everything the page draws, as JSON-ready data (frames as JPEG data URLs)."""
        with self._lock:
            sessions = [(sid, s, list(s.times)) for sid, s in reversed(self._sessions.items())]
        now = time.time()
        crop = {}
        start = n_steps = 0
        model: dict[str, Any] = {}
        if runtime is not None:
            m = runtime.manifest
            crop = {c.name: {"image_hw": list(c.image_hw), "crop_hw": list(c.crop_hw)} for c in m.cameras}
            start, n_steps = layout.action_start(m.n_obs_steps), m.n_action_steps
            prov = m.provenance or {}
            model = {"name": m.name, "version": runtime.version, "trained": m.trained, "created": m.created,
                     "sampler": m.sampler.model_dump() if m.sampler else None,
                     "pooling": m.model.pooling, "stage": m.model.stage,
                     "precision": getattr(m, "precision", None),
                     "provenance": {k: prov.get(k) for k in ("checkpoint", "training_commit", "step", "dataset")},
                     "evaluation": _evaluation(prov)}
        out = []
        for sid, s, times in sessions:
            if s.action is None and s.last_error is None:
                continue
            recent = [t for t in times if now - t <= RATE_WINDOW_S]
            item: dict[str, Any] = {
                "id": sid, "age_s": round(now - s.updated, 2) if s.updated else None, "frame_id": s.frame_id,
                "rate_hz": round(len(recent) / RATE_WINDOW_S, 2), "timing": s.timing,
                "last_error": None if s.last_error is None else
                {"age_s": round(now - s.last_error[0], 1), "code": s.last_error[1], "message": s.last_error[2]},
                "cameras": {},
            }
            if s.action is not None:
                item["chunk"] = {"pos": np.round(s.action[:, :3], 5).tolist(),
                                 "gripper": np.round(s.action[:, -1], 4).tolist(),
                                 "start": start, "n_steps": n_steps, "prefix_rows": s.prefix_rows}
            for cam, img in s.images.items():
                if not isinstance(img, np.ndarray):
                    continue
                att = s.attention.get(cam)
                item["cameras"][cam] = {
                    "jpeg": _jpeg(img), **crop.get(cam, {}),
                    "attention": None if att is None else np.round(np.asarray(att, np.float64), 5).tolist(),
                }
            out.append(item)
        return {"time": now, "model": model, "sessions": out, "server": _server(metrics, queue_depth, runtime),
                "viewers": self.viewers}


def _jpeg(image: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image[..., :3])).save(buf, format="JPEG", quality=85)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _evaluation(prov: dict) -> dict | None:
    """The manifest's closed-loop record as short lines: "successes/episodes" per way."""
    closed = prov.get("closed_loop")
    if not isinstance(closed, dict):
        return None
    summary: dict[str, Any] = {"task": f"{closed.get('task')}/{closed.get('robot')}"}

    def rate(r: Any) -> str | None:
        if isinstance(r, dict) and "successes" in r and "episodes" in r:
            return f"{r['successes']}/{r['episodes']}"
        return None

    if rate(closed):
        summary["success"] = rate(closed)
    for key in ("like_for_like", "free_noise"):
        part = closed.get(key)
        if isinstance(part, dict):
            summary[key] = ", ".join(f"{way} {rate(r)}" for way, r in part.items() if rate(r))
    return summary


def _histogram(metric: Any, label: tuple[str, str] | None = None) -> dict:
    """Bucket upper bounds and per-bucket counts (not cumulative) of a histogram,
    summed over its series (or of the series with ``label``)."""
    cum: dict[str, float] = {}
    for fam in metric.collect():
        for s in fam.samples:
            if s.name.endswith("_bucket") and (label is None or s.labels.get(label[0]) == label[1]):
                cum[s.labels["le"]] = cum.get(s.labels["le"], 0.0) + s.value
    bounds = sorted(cum, key=float)
    values = [cum[b] for b in bounds]
    counts = [c - p for c, p in zip(values, [0.0, *values[:-1]])]
    return {"le": bounds, "counts": counts, "total": values[-1] if values else 0}


def _counter(metric: Any, label: str) -> dict:
    out: dict[str, float] = {}
    for fam in metric.collect():
        for s in fam.samples:
            if s.name.endswith("_total"):
                out[s.labels.get(label, "")] = out.get(s.labels.get(label, ""), 0) + s.value
    return out


def _server(metrics: Any, queue_depth: int, runtime: Any) -> dict:
    stages = {st: _histogram(metrics.stage_latency, ("stage", st))
              for st in ("queue", "preprocess", "encode", "sample")}
    stages["request"] = _histogram(metrics.request_latency)
    return {"stages_s": stages, "batch_size": _histogram(metrics.batch_size), "queue_depth": queue_depth,
            "sessions": runtime.session_count() if runtime is not None else 0,
            "reloads": _counter(metrics.reloads, "outcome"), "requests": _counter(metrics.requests, "outcome")}
