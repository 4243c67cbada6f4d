"""The chunk executor (clients/executor.py): scheduling, latency compensation,
blending, underruns, failures, both clocks.

The policy here is a scripted one whose every action names the tick it was
predicted for and the request that produced it, so each test can see exactly
which prediction the executor chose for each tick."""

import time

import numpy as np
import pytest

from clients import executor as executor_module
from clients.executor import ChunkExecutor, ExecutorConfig, ExecutorStopped, delay_ticks
from clients.policy import Chunk, Observation, Policy, PolicySpec, PolicyUnavailable


class ScriptedPolicy:
    """Chunk of request r made at tick k: executable row i = [k + i, r, value(r)] + zeros.
    ``start``/``n_steps`` as the server's (action_start 1 of a 16-row horizon)."""

    def __init__(self, n_steps=8, sleep_s=0.0, fail=()):
        self.n_steps, self.sleep_s, self.fail = n_steps, sleep_s, set(fail)
        self.requests: list[int] = []  # tick of each request
        self.resets = 0

    @property
    def spec(self):
        return PolicySpec("scripted", (), {}, {}, (("state", 10),), 16, self.n_steps)

    def reset(self):
        self.resets += 1

    def close(self):
        pass

    def act(self, observation, noise=None):
        r = len(self.requests)
        self.requests.append(observation.frame_id)
        if self.sleep_s:
            time.sleep(self.sleep_s)
        if r in self.fail:
            raise ConnectionError(f"request {r} refused")
        k = observation.frame_id
        actions = np.zeros((16, 10), np.float32)
        for i in range(self.n_steps):
            actions[1 + i, :3] = [k + i, r, 10.0 * (r + 1)]
        return Chunk(actions=actions, start=1, n_steps=self.n_steps, timing={"round_trip_ms": 1.0})


class TickRobot:
    """Observations carry the executor's tick as frame id; applied actions are kept
    with the tick they were applied at and whether that tick was an underrun."""

    def __init__(self, ex):
        self.ex, self.applied, self.ticks, self.held = ex, [], [], []
        self._underruns = 0

    def observe(self):
        return Observation(images={}, state=np.zeros(10, np.float32), frame_id=self.ex.tick)

    def apply(self, action):
        self.applied.append(np.asarray(action).copy())
        self.ticks.append(self.ex.tick - 1)  # act_tick has moved on to the next tick
        self.held.append(self.ex.stats.underruns > self._underruns)
        self._underruns = self.ex.stats.underruns


def run(policy, ticks, robot_out=None, **cfg):
    ex = ChunkExecutor(policy, ExecutorConfig(clock=cfg.pop("clock", "stepped"), rate_hz=cfg.pop("rate_hz", 20.0),
                                              **cfg))
    ex.reset()
    robot = TickRobot(ex)
    if robot_out is not None:
        robot_out.append(robot)
    try:
        for _ in range(ticks):
            ex.step(robot)
    finally:
        ex.close()
    return ex, np.array(robot.applied)


def test_scripted_policy_fits_the_interface():
    assert isinstance(ScriptedPolicy(), Policy)


def test_stepped_low_water_zero_replans_when_the_chunk_is_used_up():
    policy = ScriptedPolicy()
    ex, applied = run(policy, 20)
    assert policy.requests == [0, 8, 16] and policy.resets == 1
    assert applied[:, 0].tolist() == list(range(20))  # every tick ran the action meant for it
    assert applied[:, 1].tolist() == [0] * 8 + [1] * 8 + [2] * 4
    s = ex.stats
    assert (s.ticks, s.chunks, s.dropped_steps, s.underruns, s.blended_steps) == (20, 3, 0, 0, 0)
    assert s.delay_ticks == [0, 0, 0]


def test_low_water_requests_early_and_a_new_chunk_replaces_the_queue():
    policy = ScriptedPolicy()
    ex, applied = run(policy, 12, low_water=3)
    # queue of 8 from tick 0: at tick 5 three actions (5, 6, 7) remain -> request at tick 5
    assert policy.requests[:2] == [0, 5]
    assert applied[:, 0].tolist() == list(range(12))
    assert applied[5:10, 1].tolist() == [1] * 5  # the newer chunk replaced the rest of the older one
    assert policy.requests[2] == 10 and applied[10, 1] == 2
    assert ex.stats.blended_steps == 0


def test_late_chunk_steps_whose_time_has_passed_are_dropped():
    policy = ScriptedPolicy()
    ex, applied = run(policy, 14, low_water=4, delay_ticks=3)
    # request at tick 4 (4 left: 4..7), delivered at tick 7: rows for ticks 4, 5, 6 are stale
    assert policy.requests[:2] == [0, 4]
    assert ex.stats.delay_ticks[:2] == [0, 3]
    assert ex.stats.dropped_steps >= 3
    assert applied[:7, 1].tolist() == [0] * 7
    assert applied[7:11, 1].tolist() == [1] * 4 and applied[7:11, 0].tolist() == [7, 8, 9, 10]
    assert applied[11, 1] == 2 and applied[11, 0] == 11  # the next chunk, late by 3 again
    assert ex.stats.dropped_steps == 6 and ex.stats.underruns == 0


def test_blending_weights_each_prediction_of_a_tick():
    policy = ScriptedPolicy()
    _, uniform = run(policy, 8, low_water=3, blend=0.0)
    # ticks 5..7 hold predictions of request 0 (value 10) and request 1 (value 20)
    assert uniform[:5, 2].tolist() == [10.0] * 5
    assert uniform[5:8, 2] == pytest.approx([15.0] * 3)
    assert uniform[:, 0].tolist() == list(range(8))  # both predicted the same tick numbers
    ex, older = run(ScriptedPolicy(), 8, low_water=3, blend=1.0)
    w = np.exp(-1.0)
    assert older[5:8, 2] == pytest.approx([(10 + 20 * w) / (1 + w)] * 3)
    assert ex.stats.blended_steps == 3
    _, newer = run(ScriptedPolicy(), 8, low_water=3, blend=-1.0)
    assert newer[5, 2] > 15.0


def test_underrun_holds_the_last_action_and_is_counted():
    policy = ScriptedPolicy(n_steps=4)
    ex, applied = run(policy, 8, low_water=0, delay_ticks=2)
    # chunk 0 covers ticks 0..3; request at tick 4 arrives at tick 6: ticks 4, 5 hold action 3
    assert ex.stats.underruns == 2
    assert applied[4, 0] == 3 and applied[5, 0] == 3
    assert applied[6, 0] == 6 and applied[6, 1] == 1  # row for tick 6 of the late chunk
    assert ex.stats.dropped_steps == 2


def test_underrun_stop_raises():
    policy = ScriptedPolicy(n_steps=4)
    ex = ChunkExecutor(policy, ExecutorConfig(clock="stepped", underrun="stop", delay_ticks=1))
    ex.reset()
    robot = TickRobot(ex)
    for _ in range(4):
        ex.step(robot)
    with pytest.raises(ExecutorStopped, match="underrun"):
        ex.step(robot)
    assert ex.stats.underruns == 1


def test_a_failed_request_is_retried_and_repeated_failures_stop_the_executor():
    policy = ScriptedPolicy(fail={1})
    ex, applied = run(policy, 12)
    assert ex.stats.failures == 1 and "refused" in ex.stats.last_error
    assert policy.requests[:3] == [0, 8, 9]  # retried at the next tick; tick 8 held the last action
    assert ex.stats.underruns == 1 and applied[8, 0] == 7
    dead = ScriptedPolicy(fail=set(range(1, 100)))
    with pytest.raises(PolicyUnavailable, match="3 chunk requests failed"):
        run(dead, 30, max_failures=3, max_hold_s=None)


def test_startup_applies_nothing_until_the_first_chunk_and_observes_afresh():
    policy = ScriptedPolicy(fail={0, 1})
    robots = []
    ex, applied = run(policy, 6, robot_out=robots)
    # two failed first requests: nothing applied, the tick did not advance; the third works
    assert ex.stats.startup_ticks == 2 and ex.stats.failures == 2
    assert len(applied) == 4 and robots[0].ticks == [0, 1, 2, 3] and applied[:, 0].tolist() == [0, 1, 2, 3]
    with pytest.raises(PolicyUnavailable):
        run(ScriptedPolicy(fail={0, 1, 2}), 5)


def test_a_refusal_that_would_repeat_stops_at_once_and_bugs_propagate():
    from clients.errors import Unauthorized

    class Refusing(ScriptedPolicy):
        def act(self, observation, noise=None):
            if self.requests:
                self.requests.append(observation.frame_id)
                raise Unauthorized("invalid token")
            return super().act(observation, noise)

    with pytest.raises(PolicyUnavailable, match="refused the request \\(unauthorized\\)"):
        run(Refusing(), 20)

    class Buggy(ScriptedPolicy):
        def act(self, observation, noise=None):
            raise KeyError("agentview")

    with pytest.raises(KeyError):
        run(Buggy(), 3)


def test_holding_the_last_target_is_bounded():
    # chunks of 4, every request after the first lost in transit: the robot holds, then stops
    policy = ScriptedPolicy(n_steps=4, fail=set(range(1, 1000)))
    with pytest.raises(ExecutorStopped, match="held the last target for 11 ticks"):
        run(policy, 100, max_hold_s=0.5, max_failures=1000)  # 0.5 s at 20 Hz = 10 ticks


def test_reset_starts_a_new_episode():
    policy = ScriptedPolicy()
    ex = ChunkExecutor(policy, ExecutorConfig(clock="stepped"))
    ex.reset()
    robot = TickRobot(ex)
    for _ in range(5):
        ex.step(robot)
    ex.reset()
    assert ex.tick == 0 and ex.queued == 0 and ex.stats.ticks == 0 and policy.resets == 2
    ex.step(robot)
    assert policy.requests == [0, 0]


def test_wall_clock_requests_in_the_background_and_compensates_latency():
    # 50 Hz and a policy that takes 3 ticks to answer: the robot keeps executing the queue
    policy = ScriptedPolicy(sleep_s=0.06)
    robots = []
    ex, applied = run(policy, 40, robot_out=robots, clock="wall", rate_hz=50.0, low_water=5, max_hold_s=None)
    s = ex.stats
    assert s.chunks >= 3
    assert s.dropped_steps >= 2 * (s.chunks - 1)  # late rows of every chunk after the first
    assert min(s.delay_ticks[1:]) >= 2
    # every action that was not a hold was the one predicted for the tick it ran at
    robot = robots[0]
    fresh = [i for i, h in enumerate(robot.held) if not h]
    assert len(fresh) >= 25  # of 40; a late background thread costs a tick or two
    assert applied[fresh, 0].tolist() == [robot.ticks[i] for i in fresh]
    assert s.ticks == len(applied)


def test_close_waits_for_the_request_in_flight():
    policy = ScriptedPolicy(sleep_s=0.3)
    ex = ChunkExecutor(policy, ExecutorConfig(clock="wall", rate_hz=50.0, low_water=7))
    ex.reset()
    robot = TickRobot(ex)
    ex.step(robot)
    ex.step(robot)  # 7 left: a request goes out on the worker thread
    assert ex.in_flight
    ex.close()
    assert not ex.in_flight and len(policy.requests) == 2


def test_config_is_checked():
    for bad in ({"rate_hz": 0}, {"low_water": -1}, {"underrun": "coast"}, {"clock": "sundial"},
                {"clock": "wall", "delay_ticks": 2}, {"max_failures": 0}, {"max_hold_s": 0}):
        with pytest.raises(ValueError):
            ExecutorConfig(**bad)


class PrefixPolicy(ScriptedPolicy):
    """A scripted policy that says it takes a prefix and records what it was sent."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.prefixes: list = []

    @property
    def spec(self):
        return PolicySpec("scripted", (), {}, {}, (("state", 10),), 16, self.n_steps,
                          prefix_conditioning="ddim_inpaint")

    def act(self, observation, noise=None, prefix=None):
        self.prefixes.append(prefix)
        return super().act(observation, noise)


def test_the_executor_sends_the_queued_actions_and_the_expected_delay_as_a_prefix():
    policy = PrefixPolicy()
    ex, applied = run(policy, 16, low_water=3, delay_ticks=2, prefix="soft")
    # chunk 0 (tick 0) covers ticks 0-7; with 3 left (ticks 5, 6, 7) the request goes at tick 5
    assert policy.requests[:2] == [0, 5]
    assert policy.prefixes[0] is None  # the first chunk has nothing to continue
    sent = policy.prefixes[1]
    assert sent.schedule == "soft" and sent.steps == 2  # the configured delay (no chunk has come late yet)
    np.testing.assert_array_equal(sent.actions[:, 0], [5, 6, 7])  # the actions queued for ticks 5, 6, 7
    np.testing.assert_array_equal(sent.actions[:, 1], [0, 0, 0])  # ... from chunk 0
    assert applied[:, 0].tolist() == list(range(16))
    assert ex.stats.prefix_requests == sum(p is not None for p in policy.prefixes) >= 2
    assert not ex.prefix_fallback


def test_a_policy_without_prefix_conditioning_gets_plain_requests():
    policy = ScriptedPolicy()  # its act() takes no prefix: a prefix would raise TypeError
    ex, applied = run(policy, 16, low_water=3, delay_ticks=2, prefix="hard")
    assert len(policy.requests) >= 3 and ex.stats.prefix_requests == 0
    assert ex.prefix_fallback
    assert applied[:, 0].tolist() == list(range(16))  # plain latency compensation still runs


def test_injected_delay_jitter_repeats_for_a_seed():
    def delays(seed):
        ex, _ = run(ScriptedPolicy(), 60, low_water=4, delay_ms=100.0, delay_jitter_ms=60.0, delay_seed=seed)
        return ex.stats.delay_ticks

    a, b, c = delays(5), delays(5), delays(6)
    assert a == b
    assert a != c
    assert len(set(a[1:])) > 1  # jitter actually varies the delay (the first chunk is waited for)


def test_synchronous_execution_pauses_instead_of_spending_ticks():
    ex, applied = run(ScriptedPolicy(), 24, delay_ms=150.0, synchronous=True)
    assert ex.stats.delay_ticks == [0, 0, 0]  # every chunk joins at its own tick
    assert applied[:, 0].tolist() == list(range(24))
    assert ex.stats.paused_s == pytest.approx(0.15 * 2)  # the two chunks after the first (waited for anyway)


def test_boundary_jumps_and_jerk_are_measured_where_chunks_switch():
    ex, applied = run(ScriptedPolicy(), 20)  # chunks switch at ticks 8 and 16
    # position x = tick, y = request index: a switch moves y by 1 on top of x's 1
    assert ex.stats.boundary_jump_m == pytest.approx([np.sqrt(1 + 1 + 100), np.sqrt(1 + 1 + 100)])
    assert len(ex.stats.jerk) == 20 - 3 and max(ex.stats.jerk) > 0


def test_delay_options_are_checked():
    with pytest.raises(ValueError, match="stepped clock"):
        ExecutorConfig(clock="wall", delay_ms=100)
    with pytest.raises(ValueError, match="exclude"):
        ExecutorConfig(clock="stepped", prefix="soft", blend=0.1)
    with pytest.raises(ValueError, match="prefix"):
        ExecutorConfig(clock="stepped", prefix="sometimes")


def test_a_slow_first_chunk_does_not_count_as_a_delay_on_the_stepped_clock():
    policy = PrefixPolicy(sleep_s=0.12)  # 2.4 ticks of compute at 20 Hz: not a delay in stepped time
    run(policy, 8, low_water=3, delay_ticks=0, prefix="hard")
    sent = [p for p in policy.prefixes if p is not None]
    assert sent and all(p.steps == 0 for p in sent)
    sync = PrefixPolicy()
    run(sync, 16, low_water=3, delay_ms=150.0, synchronous=True, prefix="hard")
    assert all(p.steps == 0 for p in sync.prefixes if p is not None)  # a paused robot executes nothing meanwhile


def test_a_server_that_stops_taking_prefixes_gets_plain_requests_instead_of_a_stop():
    from clients.errors import InvalidField

    class Reloaded(PrefixPolicy):  # e.g. hot-reloaded to a bundle exported with --no-prefix
        def act(self, observation, noise=None, prefix=None):
            if prefix is not None:
                self.prefixes.append(prefix)
                raise InvalidField("model 'x' does not take a prefix", "prefix")
            return ScriptedPolicy.act(self, observation, noise)

    policy = Reloaded()
    ex, applied = run(policy, 24, low_water=3, delay_ticks=1, prefix="soft")
    assert len(policy.prefixes) == 1 and ex.prefix_fallback
    assert ex.stats.failures == 1 and ex.stats.chunks >= 3
    assert applied[:, 0].tolist() == list(range(24))


def test_prefix_needs_a_queue_and_jitter_needs_a_delay():
    with pytest.raises(ValueError, match="low_water"):
        ExecutorConfig(clock="stepped", prefix="soft")
    with pytest.raises(ValueError, match="delay_ms too"):
        ExecutorConfig(clock="stepped", delay_jitter_ms=10.0)


# -- the gaps a mutation run found (docs/mutation.md) ------------------------------------------


class FakeClock:
    """Stands in for the executor's ``time`` module: a clock that moves only when the
    loop sleeps or the test says so."""

    def __init__(self, now=1000.0):
        self.now, self.sleeps = now, []

    def monotonic(self):
        return self.now

    perf_counter = monotonic

    def sleep(self, s):
        self.sleeps.append(s)
        self.now += s


def test_a_late_wall_clock_loop_skips_forward_to_the_tick_whose_time_it_is(monkeypatch):
    clock = FakeClock()
    monkeypatch.setattr(executor_module, "time", clock)
    policy = ScriptedPolicy()  # chunks of 8 and low_water 0: no request before tick 8
    ex = ChunkExecutor(policy, ExecutorConfig(clock="wall", rate_hz=10.0, max_hold_s=None))
    ex.reset()
    robot = TickRobot(ex)
    try:
        ex.step(robot)  # tick 0: the first chunk, waited for; the clock starts here
        t0 = clock.now
        ex.step(robot)  # tick 1 is due 0.1 s later: the loop sleeps exactly until then
        assert clock.sleeps == [pytest.approx(0.1)] and clock.now == pytest.approx(t0 + 0.1)
        clock.now = t0 + 0.45  # the loop ran late: the times of ticks 2 and 3 have passed
        ex.step(robot)
        assert ex.stats.overrun_ticks == 2 and ex.tick == 5  # skipped forward, never back
        ex.step(robot)  # back on time: tick 5 is due at 0.5 s
        assert clock.sleeps[-1] == pytest.approx(0.05) and ex.stats.overrun_ticks == 2
    finally:
        ex.close()
    assert robot.ticks == [0, 1, 4, 5]
    assert [a[0] for a in robot.applied] == [0, 1, 4, 5]  # each tick ran the action meant for it
    assert ex.stats.underruns == 0 and ex.stats.ticks == 4


def test_three_or_more_overlapping_predictions_are_weighted_by_their_age():
    # chunks of 8 with low_water 6: request r goes out at tick 2r and predicts ticks 2r..2r+7
    # (value 10 (r + 1)), so ticks 4, 5 hold three predictions and ticks 6..9 four; the i-th
    # oldest weighs exp(-m i) (with two, several weightings would agree)
    for m in (1.0, -0.5, 0.0):
        policy = ScriptedPolicy()
        ex, applied = run(policy, 10, low_water=6, blend=m)
        assert policy.requests == [0, 2, 4, 6, 8]
        expected, counts = [], []
        for t in range(10):
            values = [10.0 * (r + 1) for r in range(5) if 2 * r <= t <= 2 * r + 7]  # oldest first
            w = np.exp(-m * np.arange(len(values)))
            expected.append(float(np.dot(w, values) / w.sum()))
            counts.append(len(values))
        assert counts == [1, 1, 2, 2, 3, 3, 4, 4, 4, 4]
        assert applied[:, 2] == pytest.approx(expected, rel=1e-6)
        assert applied[:, 0] == pytest.approx(list(range(10)))  # all predicted the same tick numbers
        assert ex.stats.blended_steps == 6 * 4  # requests 1-4 each overlap 6 queued ticks


@pytest.mark.parametrize("ms,rate_hz,ticks", [
    (0, 20, 0),
    (1, 20, 1),  # a chunk 1 ms after a tick joins the next one
    (50, 20, 1),  # exactly one tick
    (50.01, 20, 2),  # just past it
    (51, 20, 2),
    (100, 10, 1),
    (0.1 * 3 * 1e3, 10, 3),  # 300.00000000000006 ms: float noise does not cost a tick
    (-20, 20, 0),
])
def test_delay_ticks_rounds_a_delay_up_to_whole_ticks(ms, rate_hz, ticks):
    assert delay_ticks(ms, rate_hz) == ticks


def test_an_injected_delay_is_converted_to_ticks():
    for ms, ticks in ((50.0, 1), (51.0, 2), (0.0, 0)):
        ex, applied = run(ScriptedPolicy(), 12, low_water=4, delay_ms=ms)
        assert ex.stats.delay_ticks[1:] and set(ex.stats.delay_ticks[1:]) == {ticks}
        assert applied[:, 0].tolist() == list(range(12))


@pytest.mark.parametrize("hold_s,rate_hz,ticks", [
    (0.5, 20.0, 10),
    (0.51, 20.0, 11),
    (0.3, 10.0, 3),  # 0.3 * 10 is 3.0000000000000004
    (1e-12, 20.0, 1),  # at least one tick
    (None, 20.0, None),
])
def test_max_hold_ticks(hold_s, rate_hz, ticks):
    assert ExecutorConfig(rate_hz=rate_hz, max_hold_s=hold_s).max_hold_ticks == ticks


def test_the_hold_limit_allows_exactly_max_hold_s_of_held_ticks():
    policy = ScriptedPolicy(n_steps=4, fail=set(range(1, 1000)))
    robots = []
    with pytest.raises(ExecutorStopped, match="held the last target for 11 ticks"):
        run(policy, 100, robot_out=robots, max_hold_s=0.5, max_failures=1000)  # 10 ticks at 20 Hz
    held = robots[0].held
    assert held == [False] * 4 + [True] * 10  # ticks 0-3 fresh, 4-13 held, tick 14 stops


@pytest.mark.parametrize("bad,field", [
    ({"blend": float("nan")}, "blend"),
    ({"blend": float("inf")}, "blend"),
    ({"rows": 0}, "rows"),
    ({"rows": -3}, "rows"),
    ({"clock": "stepped", "delay_ticks": -1}, "delay_ticks"),
    ({"clock": "wall", "delay_ticks": 1}, "delay_ticks"),
    ({"rate_hz": 0}, "rate_hz"),
    ({"rate_hz": -5.0}, "rate_hz"),
    ({"rate_hz": float("inf")}, "rate_hz"),
    ({"rate_hz": float("nan")}, "rate_hz"),
    ({"low_water": -1}, "low_water"),
    ({"underrun": "coast"}, "underrun"),
    ({"clock": "sundial"}, "clock"),
    ({"clock": "stepped", "delay_ms": -1.0}, "delay_ms"),
    ({"clock": "stepped", "delay_ms": float("inf")}, "delay_ms"),
    ({"clock": "stepped", "delay_ms": 10.0, "delay_jitter_ms": -1.0}, "delay_jitter_ms"),
    ({"clock": "stepped", "delay_ms": 10.0, "delay_jitter_ms": float("nan")}, "delay_jitter_ms"),
    ({"clock": "wall", "delay_ms": 10.0}, "delay_ms"),
    ({"clock": "wall", "delay_measured": True}, "delay_measured"),
    ({"clock": "wall", "synchronous": True}, "synchronous"),
    ({"clock": "stepped", "delay_measured": True, "delay_ms": 5.0}, "exclude"),
    ({"clock": "stepped", "delay_jitter_ms": 5.0}, "delay_jitter_ms"),
    ({"clock": "stepped", "prefix": "soft", "low_water": 0}, "low_water"),
    ({"clock": "stepped", "prefix": "soft", "low_water": 2, "blend": 0.5}, "exclude"),
    ({"clock": "stepped", "prefix": "sometimes", "low_water": 2}, "must be 'off', 'hard' or 'soft'"),
    ({"delay_seed": -1}, "delay_seed"),
    ({"max_failures": 0}, "max_failures"),
    ({"max_hold_s": 0}, "max_hold_s"),
    ({"max_hold_s": -1.0}, "max_hold_s"),
    ({"max_hold_s": float("nan")}, "max_hold_s"),
])
def test_a_bad_config_is_refused_naming_the_field(bad, field):
    with pytest.raises(ValueError, match=field):
        ExecutorConfig(**bad)


@pytest.mark.parametrize("good", [
    {"rows": 1},
    {"clock": "stepped", "delay_ticks": 0},
    {"clock": "stepped", "delay_ticks": 3},
    {"low_water": 0},
    {"max_failures": 1},
    {"blend": 0.0},
    {"blend": -2.0},
    {"delay_seed": 0},
    {"rate_hz": 0.5},
    {"clock": "stepped", "delay_ms": 0.0},
    {"clock": "stepped", "delay_ms": 10.0, "delay_jitter_ms": 0.0},
    {"clock": "stepped", "delay_ms": 10.0, "delay_jitter_ms": 2.0},
    {"clock": "stepped", "delay_measured": True},
    {"clock": "stepped", "synchronous": True},
    {"clock": "stepped", "prefix": "hard", "low_water": 1},
    {"max_hold_s": None},
    {"max_hold_s": 1e-3},
])
def test_boundary_configs_are_accepted(good):
    cfg = ExecutorConfig(**good)
    for k, v in good.items():
        assert getattr(cfg, k) == v


def test_rows_sets_how_many_rows_of_each_chunk_are_queued():
    short = ScriptedPolicy()
    ex, applied = run(short, 9, rows=3)
    assert short.requests == [0, 3, 6]
    assert applied[:, 0].tolist() == list(range(9)) and ex.stats.underruns == 0
    long = ScriptedPolicy()  # 12 rows: beyond n_steps (8), into the rest of the horizon
    ex, applied = run(long, 14, rows=12)
    assert long.requests == [0, 12] and ex.stats.underruns == 0
    assert applied[:8, 0].tolist() == list(range(8)) and applied[8:12, 0].tolist() == [0] * 4  # rows 9-12


class TimedPolicy(ScriptedPolicy):
    """A scripted policy whose requests take ``seconds[r]`` (default ``default_s``) of a
    fake clock, and whose chunks carry ``timing``."""

    def __init__(self, clock, seconds=None, default_s=0.0, timing=None, **kw):
        super().__init__(**kw)
        self.clock, self.seconds, self.default_s = clock, dict(seconds or {}), default_s
        self.timing = {"round_trip_ms": 1.0} if timing is None else timing

    def act(self, observation, noise=None):
        self.clock.now += self.seconds.get(len(self.requests), self.default_s)
        chunk = super().act(observation, noise)
        return Chunk(actions=chunk.actions, start=chunk.start, n_steps=chunk.n_steps, timing=dict(self.timing))


class TimedPrefixPolicy(TimedPolicy):
    @property
    def spec(self):
        return PolicySpec("scripted", (), {}, {}, (("state", 10),), 16, self.n_steps,
                          prefix_conditioning="ddim_inpaint")

    def __init__(self, clock, seconds=None, **kw):
        super().__init__(clock, seconds, **kw)
        self.prefixes: list = []

    def act(self, observation, noise=None, prefix=None):
        self.prefixes.append(prefix)
        return super().act(observation, noise)


def test_a_measured_delay_is_the_round_trip_in_whole_ticks(monkeypatch):
    clock = FakeClock(0.0)
    monkeypatch.setattr(executor_module, "time", clock)
    policy = TimedPolicy(clock, default_s=0.1, timing={})  # 100 ms: exactly two ticks at 20 Hz
    ex, applied = run(policy, 20, low_water=3, delay_measured=True)
    s = ex.stats
    assert s.chunks >= 3 and s.delay_ticks == [0] + [2] * (s.chunks - 1)  # the first chunk is waited for
    assert s.delay_ms == pytest.approx([100.0] * s.chunks)
    assert s.round_trip_ms == pytest.approx([100.0] * s.chunks)  # no server timing: the measured one
    assert applied[:, 0].tolist() == list(range(20))
    timed = TimedPolicy(clock, default_s=0.1)  # with server timing, that is reported
    ex, _ = run(timed, 12, low_water=3, delay_measured=True)
    assert ex.stats.round_trip_ms == [1.0] * ex.stats.chunks


def test_a_synchronous_simulation_pauses_for_each_measured_round_trip(monkeypatch):
    clock = FakeClock(0.0)
    monkeypatch.setattr(executor_module, "time", clock)
    ex, applied = run(TimedPolicy(clock, default_s=0.1), 24, synchronous=True)
    assert ex.stats.delay_ticks == [0, 0, 0] and applied[:, 0].tolist() == list(range(24))
    assert ex.stats.paused_s == pytest.approx(0.1 * 2)  # the chunks after the first, waited for anyway


def test_injected_jitter_is_one_draw_per_request_and_never_negative():
    seed = 3
    ex, applied = run(ScriptedPolicy(), 80, low_water=4, delay_ms=10.0, delay_jitter_ms=100.0, delay_seed=seed)
    rng = np.random.default_rng(seed)
    draws = [max(0.0, 10.0 + 100.0 * float(rng.standard_normal())) for _ in ex.stats.delay_ticks[1:]]
    assert ex.stats.delay_ticks[1:] == [delay_ticks(d, 20.0) for d in draws]
    assert min(draws) == 0.0 and max(draws) > 100.0  # the draws go both ways; a delay is never negative


def test_the_expected_delay_is_the_largest_of_the_last_five_chunks(monkeypatch):
    clock = FakeClock(0.0)
    monkeypatch.setattr(executor_module, "time", clock)
    # requests take 50 ms (one tick at 20 Hz), request 1 takes 300 ms (six); 15 rows queued per
    # chunk and low_water 14: each request goes out as soon as the one before has arrived
    policy = TimedPrefixPolicy(clock, {1: 0.3}, default_s=0.05)
    ex, applied = run(policy, 16, low_water=14, rows=15, delay_measured=True, prefix="hard")
    steps = [p.steps for p in policy.prefixes[1:]]
    # request 1: only the first chunk's round trip is known (1 tick); requests 2-6 have the
    # 6-tick delay among the last five chunks; from request 7 on it has left the window
    assert steps[:9] == [1, 6, 6, 6, 6, 6, 1, 1, 1]
    assert ex.stats.delay_ticks[:4] == [0, 6, 1, 1]


def test_the_wall_clock_expects_the_startup_round_trip_before_any_late_chunk(monkeypatch):
    clock = FakeClock(0.0)
    monkeypatch.setattr(executor_module, "time", clock)
    policy = TimedPrefixPolicy(clock, {0: 0.25})  # the first request takes 250 ms: 3 ticks at 10 Hz
    ex = ChunkExecutor(policy, ExecutorConfig(clock="wall", rate_hz=10.0, low_water=7, prefix="soft"))
    ex.reset()
    robot = TickRobot(ex)
    try:
        ex.step(robot)
        ex.step(robot)  # tick 1: 7 actions queued, a request goes out with them as its prefix
    finally:
        ex.close()
    assert len(policy.prefixes) == 2 and policy.prefixes[1].steps == 3
    assert policy.prefixes[1].actions.shape == (7, 10)


def test_a_prefix_holds_every_queued_row_and_none_when_prefix_is_off():
    policy = PrefixPolicy()
    run(policy, 6, rows=12, low_water=11, prefix="soft")
    sent = policy.prefixes[1]  # tick 1: the 11 rows queued for ticks 1..11 (beyond n_steps: rows=12)
    assert sent.actions.shape == (11, 10) and sent.actions[:7, 0].tolist() == list(range(1, 8))
    off = PrefixPolicy()
    ex, _ = run(off, 20, low_water=3)  # a policy that takes a prefix, but prefix="off"
    assert len(off.prefixes) >= 3 and all(p is None for p in off.prefixes) and ex.stats.prefix_requests == 0
    assert not ex.prefix_fallback


def test_noise_fn_supplies_each_requests_initial_noise():
    class NoisePolicy(ScriptedPolicy):
        def act(self, observation, **kw):
            self.kwargs = [*getattr(self, "kwargs", []), kw]
            return super().act(observation, kw.get("noise"))

    policy = NoisePolicy()
    ex = ChunkExecutor(policy, ExecutorConfig(clock="stepped"),
                       noise_fn=lambda tick: np.full((16, 10), tick, np.float32) if tick else None)
    ex.reset()
    robot = TickRobot(ex)
    for _ in range(20):
        ex.step(robot)
    ex.close()
    assert policy.requests == [0, 8, 16] and ex.stats.requests == 3
    assert [sorted(kw) for kw in policy.kwargs] == [[], ["noise"], ["noise"]]  # None: no noise argument
    assert [float(kw["noise"][0, 0]) for kw in policy.kwargs[1:]] == [8.0, 16.0]


def test_a_new_executor_needs_no_reset_and_counts_failures_from_zero():
    policy = ScriptedPolicy(fail={0, 1, 3, 4})
    ex = ChunkExecutor(policy, ExecutorConfig(clock="stepped", max_failures=3))
    assert ex.tick == 0 and ex.queued == 0 and not ex.started and not ex.in_flight
    robot = TickRobot(ex)
    out = [ex.step(robot) for _ in range(24)]
    ex.close()
    # two failed first requests (nothing applied), then ticks from 0; two failures in a row
    # twice, each under max_failures: the count starts at zero and restarts with every chunk
    assert [a is None for a in out[:3]] == [True, True, False] and robot.ticks == list(range(22))
    assert ex.stats.failures == 4 and ex.stats.startup_ticks == 2 and policy.resets == 0
    assert ex.stats.requests == len(policy.requests)


def test_smoothness_figures_are_those_of_the_commanded_position():
    class Cubic(ScriptedPolicy):  # x = (tick / 10)^3 for every prediction; rot6d and gripper vary
        def act(self, observation, noise=None):
            chunk = super().act(observation, noise)
            k = observation.frame_id
            for i in range(self.n_steps):
                chunk.actions[1 + i, :3] = [((k + i) / 10) ** 3, 0.0, 0.0]
                chunk.actions[1 + i, 3:] = 5.0 * (len(self.requests) + i)
            return chunk

    ex, applied = run(Cubic(), 20)  # 20 Hz; chunks switch at ticks 8 and 16
    x = (np.arange(20) / 10) ** 3
    s = ex.stats
    assert s.step_m == pytest.approx(np.diff(x).tolist(), rel=1e-5)
    assert s.boundary_jump_m == pytest.approx([x[8] - x[7], x[16] - x[15]], rel=1e-5)
    assert s.jerk == pytest.approx([6 / 1000 * 20.0 ** 3] * 17, rel=1e-3)  # third difference of t^3 is 6


def test_close_and_reset_wait_for_the_request_in_flight():
    class Slow(ScriptedPolicy):
        def act(self, observation, noise=None):
            chunk = super().act(observation, noise)
            self.done = getattr(self, "done", 0) + 1
            return chunk

    for end in ("close", "reset"):
        policy = Slow(sleep_s=0.2)
        ex = ChunkExecutor(policy, ExecutorConfig(clock="wall", rate_hz=50.0, low_water=7))
        ex.reset()
        robot = TickRobot(ex)
        ex.step(robot)
        ex.step(robot)  # a request goes out on the worker thread
        assert ex.in_flight
        getattr(ex, end)()
        assert policy.done == 2 and not ex.in_flight  # it has come back, not just gone out
        ex.close()


def test_the_defaults_are_the_documented_ones():
    c = ExecutorConfig()
    assert (c.rate_hz, c.low_water, c.blend, c.underrun, c.clock) == (10.0, 0, None, "hold", "wall")
    assert (c.delay_ticks, c.delay_ms, c.delay_jitter_ms, c.delay_seed) == (0, None, 0.0, 0)
    assert (c.rows, c.prefix, c.max_failures, c.max_hold_s) == (None, "off", 3, 2.0)
    assert c.dt == pytest.approx(0.1) and c.max_hold_ticks == 20
    assert ExecutorConfig(rate_hz=25.0).dt == pytest.approx(0.04)


class HistoryPolicy(ScriptedPolicy):
    """Keeps, per request, the frame ids of the earlier frames it was sent (None: none)."""

    def __init__(self, n_obs_steps=3, **kw):
        super().__init__(**kw)
        self.n_obs_steps, self.histories = n_obs_steps, []

    @property
    def spec(self):
        return PolicySpec("scripted", (), {}, {}, (("state", 10),), 16, self.n_steps, n_obs_steps=self.n_obs_steps)

    def act(self, observation, noise=None):
        h = observation.history
        self.histories.append(None if h is None else [o.frame_id for o in h])
        return super().act(observation, noise)


def test_tick_frames_send_the_last_ticks_with_each_request():
    policy = HistoryPolicy(n_obs_steps=3)
    run(policy, 20, frames="tick")  # requests at ticks 0, 8, 16 (low water 0)
    assert policy.requests == [0, 8, 16]
    # the two ticks before each request, oldest first; an episode's first tick has none
    assert policy.histories == [[], [6, 7], [14, 15]]


def test_request_frames_send_the_last_requests_frames_by_default():
    policy = HistoryPolicy(n_obs_steps=3)
    run(policy, 30)  # requests at ticks 0, 8, 16, 24
    assert policy.histories == [[], [0], [0, 8], [8, 16]]


def test_server_frames_leave_the_history_to_the_policy():
    policy = HistoryPolicy(n_obs_steps=3)
    run(policy, 20, frames="server")
    assert policy.histories == [None, None, None]


def test_tick_frames_restart_with_each_episode_and_need_to_above_one():
    policy = HistoryPolicy(n_obs_steps=2)
    ex = ChunkExecutor(policy, ExecutorConfig(clock="stepped", rate_hz=20.0, frames="tick"))
    robot = TickRobot(ex)
    for _ in range(2):
        ex.reset()
        for _ in range(10):
            ex.step(robot)
    assert policy.histories == [[], [7], [], [7]]  # nothing of episode 1 reaches episode 2
    single = HistoryPolicy(n_obs_steps=1)
    run(single, 10, frames="tick")
    assert single.histories == [[], []]  # To = 1: the request is whole without earlier frames


def test_an_observation_that_carries_its_history_is_sent_as_it_is():
    policy = HistoryPolicy(n_obs_steps=2)
    ex = ChunkExecutor(policy, ExecutorConfig(clock="stepped", rate_hz=20.0))
    ex.reset()
    earlier = Observation(images={}, state=np.zeros(10, np.float32), frame_id=-5)
    ex.act_tick(Observation(images={}, state=np.zeros(10, np.float32), frame_id=0, history=(earlier,)))
    assert policy.histories == [[-5]]


def test_frames_setting_is_checked():
    with pytest.raises(ValueError, match="frames"):
        ExecutorConfig(frames="every")
