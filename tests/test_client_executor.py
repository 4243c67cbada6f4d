"""The chunk executor (clients/executor.py): scheduling, latency compensation,
blending, underruns, failures, both clocks.

The policy here is a scripted one whose every action names the tick it was
predicted for and the request that produced it, so each test can see exactly
which prediction the executor chose for each tick."""

import time

import numpy as np
import pytest

from clients.executor import ChunkExecutor, ExecutorConfig, ExecutorStopped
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
