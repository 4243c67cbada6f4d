"""clients/stats.py's intervals of the ratio of two success rates: values worked by hand,
and their coverage over simulated evaluations with a known ratio."""

import math

import numpy as np
import pytest

from clients.stats import paired_rate_ratio_interval, rate_ratio_interval


def test_the_independent_interval_is_katz_log_interval():
    # 40/50 against 25/50: log(1.6) +- 1.96 sqrt(1/40 - 1/50 + 1/25 - 1/50) = log(1.6) +- 1.96 sqrt(0.025)
    lo, hi = rate_ratio_interval(40, 50, 25, 50)
    assert (lo, hi) == pytest.approx((1.6 * math.exp(-1.96 * 0.025 ** 0.5), 1.6 * math.exp(1.96 * 0.025 ** 0.5)))
    assert lo < 1.6 < hi and lo * hi == pytest.approx(1.6 ** 2)  # symmetric on the log scale
    # swapping the sides inverts the interval
    assert rate_ratio_interval(25, 50, 40, 50) == pytest.approx((1 / hi, 1 / lo))
    # no success on a side: no finite interval; more successes than episodes: refused
    assert rate_ratio_interval(0, 50, 25, 50) is None and rate_ratio_interval(25, 50, 0, 50) is None
    with pytest.raises(ValueError, match="0 <= k <= n"):
        rate_ratio_interval(51, 50, 25, 50)
    # both solved every episode: not an interval of width zero (0.5 added to each count)
    lo, hi = rate_ratio_interval(50, 50, 50, 50)
    assert lo < 1 < hi and lo == pytest.approx(1 / hi)
    assert (lo, hi) == pytest.approx((math.exp(-1.96 * math.sqrt(2 * (1 / 50.5 - 1 / 51))),
                                      math.exp(1.96 * math.sqrt(2 * (1 / 50.5 - 1 / 51)))))


def test_the_paired_interval_narrows_with_agreement():
    # 7 against 3 of 10, 2 solved by both: log(7/3) +- 1.96 sqrt((5 + 1) / (7 * 3))
    lo, hi = paired_rate_ratio_interval(2, 5, 1)
    half = 1.96 * math.sqrt(6 / 21)
    assert (lo, hi) == pytest.approx((7 / 3 * math.exp(-half), 7 / 3 * math.exp(half)))
    # the same rates, 40 and 30 of 50: the more episodes both solve, the narrower it is.
    # Independent methods would share 24; sharing 30 narrows it below the unpaired
    # interval, sharing 20 (the two fail on different scenes) widens it past it
    agree = paired_rate_ratio_interval(30, 10, 0)
    unpaired = rate_ratio_interval(40, 50, 30, 50)
    disagree = paired_rate_ratio_interval(20, 20, 10)
    width = [math.log(hi / lo) for lo, hi in (agree, unpaired, disagree)]
    assert width[0] < width[1] < width[2]
    assert paired_rate_ratio_interval(24, 16, 6) == pytest.approx(unpaired, rel=0.05)
    # identical outcomes: centred on 1, but not claiming it exactly (0.5 added to each count)
    lo, hi = paired_rate_ratio_interval(12, 0, 0)
    assert lo < 1 < hi and lo == pytest.approx(1 / hi)
    assert hi == pytest.approx(math.exp(1.96 * math.sqrt(1 / 13 ** 2)))
    assert paired_rate_ratio_interval(0, 0, 5) is None
    with pytest.raises(ValueError, match="negative"):
        paired_rate_ratio_interval(3, -1, 2)


@pytest.mark.parametrize("paired", [False, True])
def test_the_intervals_cover_the_true_ratio_about_95_percent_of_the_time(paired):
    rng = np.random.default_rng(0)
    p_a, p_b, n, trials = 0.7, 0.5, 50, 4000
    if paired:
        # per episode: both, A only, B only, neither; A's rate 0.7, B's 0.5, correlated
        probs = [0.45, 0.25, 0.05, 0.25]
        counts = rng.multinomial(n, probs, size=trials)
        intervals = [paired_rate_ratio_interval(*c[:3]) for c in counts]
    else:
        k_a, k_b = rng.binomial(n, p_a, trials), rng.binomial(n, p_b, trials)
        intervals = [rate_ratio_interval(a, n, b, n) for a, b in zip(k_a, k_b)]
    truth = p_a / p_b
    covered = np.mean([lo <= truth <= hi for lo, hi in intervals])
    # 4,000 draws: the coverage is known to about +-0.7 points, and the delta method runs a
    # little under 95% at 50 episodes (0.938 here, paired); a wrong variance (no square
    # root, or these correlated pairs taken as independent: 0.984) lands outside the band
    assert 0.92 <= covered <= 0.975, covered
