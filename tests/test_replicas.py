"""Several server replicas behind one Zenoh router (clients.replicas): robots spread
over the live replicas, each robot's requests go to its own replica, a replica that
leaves (drained or killed with SIGKILL) hands its robots to the others without any
robot stopping, and stream-mode frames are handled by one replica only. Real servers,
a real Zenoh router on loopback, the test bundle."""

import os
import signal
import threading
import time

import numpy as np
import pytest

from clients.errors import InvalidField
from clients.executor import ChunkExecutor, ExecutorConfig
from clients.policy import Observation
from clients.remote import ZenohQueryPolicy, ZenohStreamPolicy
from clients.replicas import rank
from service.testing import RunningServer, free_port, serve_subprocess, zenoh_router
from training.synthetic_bundle import random_images, random_state, write_test_bundle

TOKEN = "fleet-token"


def test_rank_is_stable_spreads_and_moves_only_the_leavers_robots():
    robots = [f"arm-{i}" for i in range(300)]
    three = {r: rank(r, ["a", "b", "c"])[0] for r in robots}
    counts = {s: list(three.values()).count(s) for s in "abc"}
    assert all(70 <= n <= 130 for n in counts.values()), counts
    assert rank("arm-1", ["c", "a", "b"]) == rank("arm-1", ["b", "c", "a"])  # order of discovery is irrelevant
    two = {r: rank(r, ["a", "c"])[0] for r in robots}
    assert all(two[r] == three[r] for r in robots if three[r] != "b")  # only b's robots moved
    four = {r: rank(r, ["a", "b", "c", "d"])[0] for r in robots}
    assert all(four[r] in (three[r], "d") for r in robots)  # a newcomer only takes robots
    assert 40 <= list(four.values()).count("d") <= 110


@pytest.fixture(scope="module")
def tb(tmp_path_factory):
    return write_test_bundle(tmp_path_factory.mktemp("fleet") / "bundle")


@pytest.fixture(scope="module")
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh_router(endpoint)
    yield endpoint
    session.close()


def replica(tb, router, sid, **kw):
    return RunningServer(tb.path, server_id=sid, zenoh_connect=[router], token=TOKEN, max_age_s=30, **kw)


def frames(tb, n, seed=0):
    rng = np.random.default_rng(seed)
    return [Observation(images=random_images(tb, rng), state=random_state(tb, rng), frame_id=i) for i in range(n)]


def wait_for(policy, ids, timeout=10.0):
    assert policy.client.replicas.wait(lambda live: set(ids) <= live, timeout), policy.client.replicas.ids()


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_robots_spread_over_replicas_and_move_when_one_leaves(tb, router):
    obs = frames(tb, 3, seed=1)
    request = Observation(**{**obs[2].__dict__, "history": (obs[1],)})
    noise = np.random.default_rng(3).standard_normal((16, 10)).astype(np.float32)
    robots = [f"arm-{i}" for i in range(8)]
    with replica(tb, router, "rep-a") as a, replica(tb, router, "rep-b") as b:
        policies = [ZenohQueryPolicy([router], session_id=r, namespace="test", token=TOKEN) for r in robots]
        try:
            for p in policies:
                wait_for(p, {"rep-a", "rep-b"})
            chunks = {p.session_id: p.act(request, noise=noise) for p in policies}
            served = {p.session_id: p.client.last_replica for p in policies}
            assert served == {r: rank(r, ["rep-a", "rep-b"])[0] for r in robots}
            assert set(served.values()) == {"rep-a", "rep-b"}, served
            first = next(iter(chunks.values())).actions  # the same request: the same chunk on either replica
            for c in chunks.values():
                np.testing.assert_allclose(c.actions, first, atol=1e-6)
            b.server.drain()  # b withdraws: its robots move to a; the others stay
            for p in policies:
                assert p.client.replicas.wait(lambda live: "rep-b" not in live, 10)
                np.testing.assert_allclose(p.act(request, noise=noise).actions, first, atol=1e-6)
                assert p.client.last_replica == "rep-a"
            assert b.server.core.runtime.sessions() == [] and a.server.core.runtime.sessions() == []
        finally:
            for p in policies:
                p.close()


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_stream_frames_are_handled_by_the_robots_replica_only(tb, router):
    obs = frames(tb, 4, seed=2)
    # robots that all rank str-a first: str-b must leave every one of their frames alone
    robots = [r for r in (f"cam-{i}" for i in range(100)) if rank(r, ["str-a", "str-b"])[0] == "str-a"][:3]
    with replica(tb, router, "str-a") as a, replica(tb, router, "str-b") as b:
        policies = [ZenohStreamPolicy([router], session_id=r, namespace="test", token=TOKEN) for r in robots]
        try:
            for p in policies:
                wait_for(p, {"str-a", "str-b"})
            # the servers see each other too before frames go out
            for srv in (a, b):
                assert srv.server.zenoh.replicas.wait(lambda live: {"str-a", "str-b"} <= live, 10)
            for k in range(1, 4):
                for p in policies:
                    assert p.act(Observation(**{**obs[k].__dict__, "history": (obs[k - 1],)})).actions.shape == (16, 10)
            assert b.server.core.runtime.stats.sampler_items == 0  # not its robots
            assert a.server.core.runtime.stats.sampler_items >= 3 * len(robots)  # (a republished frame: again)
        finally:
            for p in policies:
                p.close()


@pytest.mark.slow  # robots on the wall clock for seven seconds
def test_a_replica_killed_under_load_stops_no_robot(tb, router):
    """Robots run their control loops (10 Hz, wall clock, 3 actions of slack) against two
    replicas; one replica is killed with SIGKILL mid-run. Every robot keeps running (none
    held its last target for max_hold_s) and keeps getting chunks, all from the survivor.
    The length of the pause is measured by benchmarks/scaleout.py, not asserted here."""
    http_port = free_port()
    proc = serve_subprocess(http_port, free_port(), tb.path, TOKEN, "--zenoh-connect", router,
                            "--server-id", "victim", "--max-age-s", "30")
    try:
        with replica(tb, router, "survivor"):
            robots = [f"bot-{i}" for i in range(6)]
            policies = [ZenohQueryPolicy([router], session_id=r, namespace="test", token=TOKEN, timeout=2.0)
                        for r in robots]
            for p in policies:
                wait_for(p, {"victim", "survivor"})
            on_victim = [p for p in policies if rank(p.session_id, ["victim", "survivor"])[0] == "victim"]
            assert on_victim, "no robot ranks the victim first: pick other robot ids"
            seq = frames(tb, 8, seed=5)
            stop, results = threading.Event(), {}

            def drive(policy):
                arrivals = []
                ex = ChunkExecutor(policy, ExecutorConfig(rate_hz=10.0, low_water=3, clock="wall", max_hold_s=2.0))

                class Robot:
                    n = 0

                    def observe(self):
                        self.n += 1
                        o = seq[self.n % len(seq)]
                        return Observation(images=o.images, state=o.state, frame_id=self.n)

                    def apply(self, action):
                        pass

                try:
                    ex.reset()
                    robot, seen = Robot(), 0
                    while not stop.is_set():
                        ex.step(robot)
                        if ex.stats.chunks != seen:
                            seen = ex.stats.chunks
                            arrivals.append(time.monotonic())
                    results[policy.session_id] = ("ran", arrivals, ex.stats)
                except Exception as exc:  # a stopped robot
                    results[policy.session_id] = (f"{type(exc).__name__}: {exc}", arrivals, ex.stats)
                finally:
                    ex.close()

            threads = [threading.Thread(target=drive, args=(p,)) for p in policies]
            for t in threads:
                t.start()
            time.sleep(3.0)
            killed_at = time.monotonic()
            os.killpg(proc.pid, signal.SIGKILL)
            time.sleep(4.0)
            stop.set()
            for t in threads:
                t.join(30)
            for p in policies:
                p.close()
        for robot, (outcome, arrivals, stats) in results.items():
            assert outcome == "ran", (robot, outcome)
            assert stats.failures <= 1, (robot, stats.failures)  # at most the request the kill cut off
            after = [t for t in arrivals if t > killed_at]
            assert len(after) >= 6, (robot, len(after))  # it kept getting chunks (one every 0.5 s) after the kill
        assert {p.session_id for p in on_victim} <= set(results)
        assert all(p.client.last_replica == "survivor" for p in policies)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def test_a_replica_refuses_requests_without_their_frames(tb, router):
    obs = frames(tb, 2, seed=6)
    with replica(tb, router, "strict", require_history=True):
        with ZenohQueryPolicy([router], session_id="old-client", namespace="test", token=TOKEN) as p:
            wait_for(p, {"strict"})
            with pytest.raises(InvalidField) as e:
                p.act(obs[1])  # no history: a client that predates it
            assert e.value.field == "history" and "replicas" in e.value.message
            assert p.act(Observation(**{**obs[1].__dict__, "history": (obs[0],)})).actions.shape == (16, 10)


@pytest.mark.slow  # over 1.5 s: a real server or a long real-time loop
def test_a_joining_replica_takes_its_robots_and_the_fleet_view_lists_every_replica(tb, router):
    import httpx

    obs = frames(tb, 2, seed=7)
    request = Observation(**{**obs[1].__dict__, "history": (obs[0],)})
    robots = [f"join-{i}" for i in range(8)]
    with replica(tb, router, "old") as old:
        policies = [ZenohQueryPolicy([router], session_id=r, namespace="test", token=TOKEN) for r in robots]
        try:
            for p in policies:
                wait_for(p, {"old"})
                p.act(request)
            assert {p.client.last_replica for p in policies} == {"old"}
            with replica(tb, router, "new") as new:
                for p in policies:  # the same robots, never restarted
                    wait_for(p, {"old", "new"})
                    p.act(request)
                    assert p.client.last_replica == rank(p.session_id, ["old", "new"])[0]
                assert {p.client.last_replica for p in policies} == {"old", "new"}
                deadline = time.monotonic() + 10  # the view is as current as Zenoh's routes: a newcomer may lag
                while True:
                    view = httpx.get(f"{old.url}/v1/fleet", headers={"Authorization": f"Bearer {TOKEN}"}).json()
                    if len(view["replicas"]) == 2 or time.monotonic() > deadline:
                        break
                    time.sleep(0.2)
                assert view["this"] == "old" and [r["server_id"] for r in view["replicas"]] == ["new", "old"]
                by_id = {r["server_id"]: r for r in view["replicas"]}
                assert by_id["new"]["http"]["port"] == new.http_port and by_id["new"]["ready"]
                moved = sum(p.client.last_replica == "new" for p in policies)
                assert by_id["new"]["requests_ok"] == moved and by_id["old"]["requests_ok"] == 2 * len(robots) - moved
                assert by_id["old"]["model"]["version"] == by_id["new"]["model"]["version"]
                assert httpx.get(f"{old.url}/v1/fleet").status_code == 401
        finally:
            for p in policies:
                p.close()
