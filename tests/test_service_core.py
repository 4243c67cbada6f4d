"""The inference core on its own: queue limits, stream superseding, staleness in the
queue, batching of distinct sessions, reload between batches (worker held on purpose)."""

import threading
import time

import numpy as np
import pytest

from clients.errors import Overloaded, StaleRequest
from clients.protocol import ActRequest
from service.core import InferenceCore, ReloadError
from service.runtime import PolicyRuntime
from training.synthetic_bundle import random_images, random_state, write_test_bundle


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("core") / "bundle")


def make_core(tb, **kw):
    rt = PolicyRuntime(tb.path)
    rt.warmed = True
    core = InferenceCore(rt, lambda p: PolicyRuntime(p), **kw)
    core.start()
    return core


class Collector:
    def __init__(self):
        self.done = {}
        self.event = threading.Condition()

    def __call__(self, name):
        def cb(job, result, error):
            with self.event:
                self.done[name] = (result, error)
                self.event.notify_all()
        return cb

    def wait(self, n, timeout=10):
        with self.event:
            assert self.event.wait_for(lambda: len(self.done) >= n, timeout), self.done


def req(tb, sid, rng, **kw):
    return ActRequest(sid, random_images(tb, rng), random_state(tb, rng), **kw)


def test_overload_supersede_and_batching(tb):
    rng = np.random.default_rng(0)
    core = make_core(tb, max_queue=4, batch_window_ms=0, max_batch=8)
    got = Collector()
    try:
        with core._batch_lock:  # the worker cannot run a batch meanwhile
            core.submit(req(tb, "warm", rng), "test", got("warm"))
            deadline = time.monotonic() + 10
            while core._running != 1:  # the worker took "warm" and now waits for the lock
                assert time.monotonic() < deadline, "the worker never took the first job"
                time.sleep(0.01)
            core.submit(req(tb, "robot", rng, frame_id=1), "stream", got("robot-1"), replace_key="robot")
            core.submit(req(tb, "robot", rng, frame_id=2), "stream", got("robot-2"), replace_key="robot")
            assert got.done["robot-1"][1].code == "superseded"  # replaced while waiting
            core.submit(req(tb, "a", rng), "test", got("a"))
            core.submit(req(tb, "a", rng), "test", got("a2"))  # same session: next batch
            core.submit(req(tb, "b", rng), "test", got("b"))
            with pytest.raises(Overloaded):
                core.submit(req(tb, "c", rng), "test", got("c"))
        got.wait(6)
        assert all(err is None for name, (res, err) in got.done.items() if name != "robot-1")
        sizes = {name: res.batch_size for name, (res, err) in got.done.items() if res is not None}
        assert sizes["robot-2"] == sizes["a"] == sizes["b"] == 3 and sizes["a2"] == 1
        assert core.metrics.registry.get_sample_value(
            "focuspool_requests_total", {"transport": "stream", "outcome": "superseded"}) == 1
    finally:
        core.stop()


def test_request_that_went_stale_in_the_queue(tb):
    rng = np.random.default_rng(1)
    core = make_core(tb, max_age_s=0.3, batch_window_ms=0)
    got = Collector()
    try:
        with core._batch_lock:
            core.submit(req(tb, "warm", rng), "test", got("warm"))
            time.sleep(0.1)
            core.submit(req(tb, "late", rng, timestamp=time.time()), "test", got("late"))
            time.sleep(0.4)
        got.wait(2)
        err = got.done["late"][1]
        assert isinstance(err, StaleRequest) and "queue" in err.message and err.field == "timestamp"
        with pytest.raises(StaleRequest):
            core.submit(req(tb, "old", rng, timestamp=time.time() - 1), "test", got("old"))
    finally:
        core.stop()


def test_reload_revalidates_queued_requests(tb, tmp_path):
    """A request queued for the old model is checked against the new one after the swap."""
    rng = np.random.default_rng(2)
    one_cam = write_test_bundle(tmp_path / "one", cameras=(("agentview", (84, 84), (76, 76)),), name="one_cam")
    core = make_core(tb, batch_window_ms=0)
    got = Collector()
    try:
        with core._batch_lock:
            core.submit(req(tb, "warm", rng), "test", got("warm"))
            time.sleep(0.1)
            core.submit(req(tb, "two-cams", rng), "test", got("two-cams"))
            new = PolicyRuntime(one_cam.path)
            new.warmed = True
            core._runtime = new  # what install() does, while the worker waits
        got.wait(2)
        err = got.done["two-cams"][1]
        assert err.code == "invalid_field" and err.field == "images.robot0_eye_in_hand"
        with pytest.raises(ReloadError, match="does not exist"):
            core.reload(tmp_path / "missing")
        assert core.runtime is new and core.last_reload["ok"] is False
    finally:
        core.stop()


@pytest.mark.slow
def test_hot_reloads_give_the_old_models_memory_back():
    """Twelve reloads of the shipped default (30 MB of graphs) through the real reload
    path: without returning the freed heap (malloc_trim) the process grew by ~110 MB and
    kept the pages; with it, by under 10 MB (benchmarks/reload_memory.py)."""
    from service.config import DEFAULT_BUNDLE_DIR

    def rss_mb() -> float:
        with open("/proc/self/status") as f:
            return next(int(ln.split()[1]) for ln in f if ln.startswith("VmRSS")) / 1024

    factory = lambda p: PolicyRuntime(p, warmup_runs=1)  # noqa: E731
    core = InferenceCore(factory(DEFAULT_BUNDLE_DIR), factory)
    rng = np.random.default_rng(0)
    images = {c: rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for c, hw in core.runtime.image_hw.items()}
    core.reload(DEFAULT_BUNDLE_DIR)  # the first reload's one-off allocations are not growth
    start = rss_mb()
    for _ in range(12):
        core.reload(DEFAULT_BUNDLE_DIR)
        core.runtime.act("r", images, np.zeros(core.runtime.state_dim, np.float32), history=[])
    assert rss_mb() - start < 40, (start, rss_mb())
    core.runtime.close()
