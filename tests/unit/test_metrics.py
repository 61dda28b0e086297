"""The toolkit's pure metrics, on synthetic signals whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleop.toolkit import metrics as m

# ---------------------------------------------------------------------------- synthetic motion


def min_jerk(t: np.ndarray, moves: list[tuple[float, float, np.ndarray]]) -> np.ndarray:
    """Positions (N, 3) of a sequence of minimum-jerk moves ``(start, duration, displacement)``."""
    pos = np.zeros((t.size, 3))
    for start, dur, disp in moves:
        tau = np.clip((t - start) / dur, 0.0, 1.0)
        s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        pos += s[:, None] * disp[None, :]
    return pos


def jab_moves(
    rng: np.random.Generator, n: int, first: float = 0.5
) -> list[tuple[float, float, np.ndarray]]:
    """``n`` reaches of 60-150 mm lasting 0.25-0.5 s, each followed by a 0.5-0.9 s hold."""
    moves = []
    t = first
    for _ in range(n):
        dur = float(rng.uniform(0.25, 0.5))
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        moves.append((t, dur, direction * rng.uniform(60, 150) * rng.choice([-1, 1])))
        t += dur + float(rng.uniform(0.5, 0.9))
    return moves


def sample_times(rng: np.random.Generator, rate: float, span: float, jitter: float) -> np.ndarray:
    """Sorted sample times at ``rate`` Hz over ``span`` s with uniform jitter of ±``jitter`` s."""
    base = np.arange(0.0, span, 1.0 / rate)
    return np.sort(base + rng.uniform(-jitter, jitter, size=base.size))


# ---------------------------------------------------------------------------- statistics


@pytest.mark.parametrize(
    ("df", "expected"),
    [(1, 12.7062), (2, 4.3027), (5, 2.5706), (10, 2.2281), (30, 2.0423), (1000, 1.9623)],
)
def test_t_quantile_matches_tables(df: int, expected: float) -> None:
    """The 97.5 % Student-t quantile matches the published table to 4 decimals."""
    assert m.student_t_quantile(0.975, df) == pytest.approx(expected, abs=1e-4)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.01, 0.99), st.integers(1, 200))
def test_t_quantile_inverts_cdf(p: float, df: int) -> None:
    """student_t_cdf(student_t_quantile(p)) == p for any p and df."""
    assert m.student_t_cdf(m.student_t_quantile(p, df), df) == pytest.approx(p, abs=1e-9)


def test_describe_percentiles_and_ci() -> None:
    """describe() gives numpy's percentiles and a t-based 95 % CI; NaN is ignored."""
    x = np.arange(1.0, 101.0)
    s = m.describe(np.concatenate([x, [np.nan, np.inf]]))
    assert s.n == 100 and s.mean == pytest.approx(50.5)
    assert (s.p50, s.p95, s.p99) == pytest.approx((50.5, 95.05, 99.01))
    assert (s.min, s.max) == (1.0, 100.0)
    half = m.student_t_quantile(0.975, 99) * np.std(x, ddof=1) / 10.0
    assert s.ci95_low == pytest.approx(50.5 - half) and s.ci95_high == pytest.approx(50.5 + half)
    assert m.describe([]).mean is None and m.describe([3.0]).sd is None


def test_ci_contains_true_mean_95_percent_of_the_time() -> None:
    """In a seeded simulation the 95 % CI of n = 8 samples covers the true mean ~95 % of trials."""
    rng = np.random.default_rng(1234)
    trials = 2000
    hits = 0
    for _ in range(trials):
        s = m.describe(rng.normal(5.0, 2.0, size=8))
        assert s.ci95_low is not None and s.ci95_high is not None
        hits += s.ci95_low <= 5.0 <= s.ci95_high
    assert 0.935 <= hits / trials <= 0.965


def test_skew_and_latency_percentiles() -> None:
    """paired_differences joins by frame id; the percentiles of the result are exact."""
    ids_left = np.arange(0, 200)
    ids_right = np.arange(100, 300)  # 100 common ids: 100..199
    sent_left = ids_left * 1e6
    skew = np.arange(100) * 0.01e6  # right later by 0, 0.01, ... 0.99 ms
    sent_right = ids_right * 1e6
    sent_right[:100] += skew
    common, diff = m.paired_differences(ids_left, sent_left, ids_right, sent_right)
    assert common.tolist() == list(range(100, 200))
    s = m.describe(np.abs(diff) / 1e6)
    assert s.n == 100
    assert s.p50 == pytest.approx(0.495) and s.p99 == pytest.approx(0.9801)
    lat = m.describe(np.r_[np.full(98, 0.3), 2.0, 4.0])
    assert lat.p50 == pytest.approx(0.3) and lat.max == 4.0 and lat.p99 == pytest.approx(2.02)


def test_sequence_gaps_and_rates() -> None:
    """Lost ids are those that never arrived, disorder counts steps back; rates come from spans."""
    assert m.sequence_gaps([1, 2, 3, 6, 7, 7, 5, 8]) == (1, 2)  # 4 never came; 5 came late
    assert m.sequence_gaps([10, 11, 13, 14, 2, 3, 5], reset_jump=5) == (2, 0)  # restart at 2
    assert m.rate_hz(np.arange(0, 1.0001, 0.01)) == pytest.approx(100.0)
    assert m.rate_hz([1.0]) is None
    iv = m.interval_stats([0.0, 0.01, 0.02, 0.04])
    assert iv.n == 3 and iv.max == pytest.approx(20.0)


# ---------------------------------------------------------------------------- onsets


def test_step_response_delayed_40ms_is_measured_40ms() -> None:
    """A hand motion followed 40 ms later by a TCP (gain 1.5, other rate) measures 40 ± 3 ms."""
    rng = np.random.default_rng(7)
    moves = jab_moves(rng, 8)
    span = moves[-1][0] + 1.5
    delay, gain = 0.040, 1.5
    th = sample_times(rng, 60.0, span, 0.002)  # receive times with ±2 ms jitter
    hand = min_jerk(th, moves) + rng.normal(0, 0.05, size=(th.size, 3))
    tt = sample_times(rng, 125.0, span, 0.0002) + 0.003
    tcp = gain * min_jerk(tt - delay, moves)
    gh, vh = m.speed_on_grid(th, hand)
    gt, vt = m.speed_on_grid(tt, tcp)
    on_h = m.motion_onsets(gh, vh, threshold=50.0, rest_s=0.2)
    on_t = m.motion_onsets(gt, vt, threshold=50.0 * gain, rest_s=0.1)
    _, delays = m.match_onsets(on_h, on_t, window_s=1.0)
    assert on_h.size == 8 and delays.size == 8
    np.testing.assert_allclose(delays * 1e3, 40.0, atol=3.0)


def test_onset_needs_rest_first() -> None:
    """A speed crossing after less than the rest time at rest is not an onset."""
    g = np.arange(0.0, 2.0, 0.001)
    v = np.where((g > 0.5) & (g < 0.8), 100.0, 0.0) + np.where((g > 0.9) & (g < 1.2), 100.0, 0.0)
    on = m.motion_onsets(g, v, threshold=50.0, rest_s=0.2)
    # the second burst comes only 0.1 s after the first ends
    assert on.size == 1 and on[0] == pytest.approx(0.5005, abs=1e-3)


def test_speed_is_nan_across_gaps() -> None:
    """Speed windows that reach into a sampling gap longer than max_gap are NaN, not zero."""
    t = np.r_[np.arange(0, 1, 0.01), np.arange(1.5, 2.5, 0.01)]
    pos = np.c_[t * 100.0, np.zeros_like(t), np.zeros_like(t)]
    v = m.speed_at(t, pos, np.array([0.5, 1.2, 2.0]), max_gap_s=0.1)
    assert v[0] == pytest.approx(100.0) and math.isnan(v[1]) and v[2] == pytest.approx(100.0)


def test_match_onsets_does_not_steal_the_next_response() -> None:
    """A cause without a response is unmatched rather than paired with the next cause's."""
    when, delays = m.match_onsets([1.0, 2.0, 3.0], [2.05, 3.06], window_s=1.5)
    assert when.tolist() == [2.0, 3.0]
    np.testing.assert_allclose(delays, [0.05, 0.06])


# ---------------------------------------------------------------------------- synchrony


@pytest.mark.parametrize("delay_ms", [15.0, -10.0])
def test_cross_correlation_lag_of_mirrored_arms(delay_ms: float) -> None:
    """The right arm mirroring the left with a delay gives that delay ± 2 ms (+ = right lags)."""
    rng = np.random.default_rng(11)
    moves = jab_moves(rng, 10)
    span = moves[-1][0] + 1.0
    tl = sample_times(rng, 125.0, span, 0.0003)
    tr = sample_times(rng, 125.0, span, 0.0003) + 0.0031
    left = min_jerk(tl, moves) / 1.0
    right = min_jerk(tr - delay_ms / 1e3, moves) * np.array([1.0, -1.0, 1.0])  # mirrored in y
    gl, vl = m.speed_on_grid(tl, left, dt_s=0.002)
    gr, vr = m.speed_on_grid(tr, right, dt_s=0.002)
    lag, corr = m.xcorr_lag(gl, vl, gr, vr, dt_s=0.002, max_lag_s=0.25)
    assert lag is not None and corr is not None
    assert lag * 1e3 == pytest.approx(delay_ms, abs=2.0)
    assert corr > 0.95


def test_cross_correlation_needs_overlap() -> None:
    """Too little common signal gives no lag rather than a number."""
    t = np.linspace(0, 0.1, 20)
    assert m.xcorr_lag(t, np.sin(t), t, np.sin(t)) == (None, None)


# ---------------------------------------------------------------------------- gain, windows, grab


def test_gain_estimate_is_norm_ratio() -> None:
    """The gain estimate recovers k from a rotated, scaled copy of the palm path."""
    rng = np.random.default_rng(3)
    moves = jab_moves(rng, 6)
    t = np.arange(0.0, moves[-1][0] + 1.0, 1 / 60)
    hand = min_jerk(t, moves)
    rot = np.array([[0, 0, -1], [-1, 0, 0], [0, 1, 0]], dtype=float)  # the paper's permutation
    ref = 1.5 * hand @ rot.T + np.array([300.0, 400.0, 200.0])
    assert m.estimate_gain(t, hand, t + 0.004, ref) == pytest.approx(1.5, rel=0.02)
    assert m.estimate_gain(t, np.zeros_like(hand), t, ref) is None


def test_settled_windows_respect_min_duration() -> None:
    """Only runs of True lasting at least the minimum duration are windows."""
    t = np.arange(0.0, 2.0, 0.01)
    ok = ((t > 0.1) & (t < 0.3)) | ((t > 0.5) & (t < 1.0)) | (t > 1.6)
    wins = m.settled_windows(t, ok, min_duration_s=0.3)
    assert [(round(t[a], 2), round(t[b - 1], 2)) for a, b in wins] == [(0.51, 0.99), (1.61, 1.99)]


def test_grab_transitions_use_hysteresis() -> None:
    """Grab crossings count only when they pass 0.8 from open or 0.2 from closed."""
    g = [0.1, 0.5, 0.85, 0.7, 0.9, 0.3, 0.15, 0.5, 0.79, 0.81, float("nan"), 0.1]
    t = list(range(len(g)))
    assert m.grab_transitions(t, g) == [
        (2.0, "close"),
        (6.0, "open"),
        (9.0, "close"),
        (11.0, "open"),
    ]
    assert m.grab_transitions([0, 1], [0.9, 0.1]) == [(1.0, "open")]
