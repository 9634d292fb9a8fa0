"""The one window-coverage rule of every analysis of (hardware) logs: munin_cli/protocols/coverage.py."""

import math

import numpy as np
import pytest

from munin_cli.protocols import coverage as cv


def test_full_window_has_no_gap():
    c = cv.window_coverage(np.arange(0, 300), 100, 200, 1e-3)
    assert (c.n, c.expected, c.max_gap_ticks, c.missing_fraction) == (100, 100, 0, 0.0)
    assert c.ok and c.problem() == ""


def test_gaps_are_counted_at_both_edges_and_inside():
    k = np.array([103, 104, 150, 190])  # 3 missing before, 45 inside, 9 after
    c = cv.window_coverage(k, 100, 200, 1e-3)
    assert c.n == 4 and c.max_gap_ticks == 45
    assert c.missing_fraction == pytest.approx(0.96)
    c = cv.window_coverage(np.arange(100, 170), 100, 200, 1e-3)  # a run that ended at 170
    assert c.max_gap_ticks == 30 and c.max_gap_s == pytest.approx(0.030)
    assert not c.ok and "30 consecutive ticks (30 ms) missing, at most 25 (25 ms)" in c.problem()


def test_the_quarter_window_gap_is_the_boundary():
    full = np.arange(0, 200)
    keep25 = full[(full < 120) | (full >= 145)]  # 25 of 100 missing in one stretch
    keep26 = full[(full < 120) | (full >= 146)]
    assert cv.window_coverage(keep25, 100, 200, 1e-3).ok
    assert not cv.window_coverage(keep26, 100, 200, 1e-3).ok


def test_minimum_count_and_half_of_the_ticks():
    every_other = np.arange(100, 200, 2)  # 50 of 100, no gap longer than 1
    assert cv.window_coverage(every_other, 100, 200, 1e-3).ok
    every_third = np.arange(100, 200, 3)  # 34 of 100
    c = cv.window_coverage(every_third, 100, 200, 1e-3)
    assert not c.ok and c.problem() == "34 of 100 samples, at least 50 needed"
    c = cv.window_coverage(np.arange(0, 19), 0, 19, 1e-3)  # complete but shorter than 20
    assert not c.ok and "at least 20" in c.problem()
    assert not cv.window_coverage(np.array([], dtype=np.int64), 0, 100, 1e-3).ok


def test_an_analysis_can_ask_for_a_shorter_gap_limit():
    full = np.arange(0, 1000)
    k = full[(full < 500) | (full >= 520)]  # a 20 ms stall in a 1 s window
    assert cv.window_coverage(k, 0, 1000, 1e-3).ok
    c = cv.window_coverage(k, 0, 1000, 1e-3, max_gap_s=0.015)
    assert c.allowed_gap_ticks == 15 and not c.ok


def test_mass_measurement_fills_short_gaps_and_refuses_a_cut_short_run():
    # a synthetic mass run with a known answer: a decaying 7 rad/s oscillation, 8 s at 1 kHz;
    # 10 % of the ticks lost at random must not move the dominant frequency or the fitted
    # decay; a run that stopped at half its duration is refused
    from munin_cli.protocols import mass

    dt, T, w, s = 1e-3, 8.0, 7.0, 0.05
    t = np.arange(int(T / dt)) * dt
    x = 0.01 * np.exp(-s * t) * np.cos(w * t)
    full, cf = mass.measure(t, x, dt, T, expected_rad_s=w)
    assert cf.missing_fraction == 0.0
    assert full["dominant_rad_s"] == pytest.approx(w, rel=2e-3)
    assert full["fit"]["w_rad_s"] == pytest.approx(w, rel=1e-6) and full["fit"]["decay_1_s"] == pytest.approx(s, rel=1e-4)
    rng = np.random.default_rng(1)
    keep = np.ones(t.size, bool)
    keep[rng.choice(np.arange(1, t.size - 1), size=t.size // 10, replace=False)] = False
    gappy, cg = mass.measure(t[keep], x[keep], dt, T, expected_rad_s=w)
    assert cg.missing_fraction == pytest.approx(0.1, abs=1e-3)
    assert gappy["dominant_rad_s"] == pytest.approx(full["dominant_rad_s"], rel=1e-4)
    assert gappy["fit"]["decay_1_s"] == pytest.approx(s, rel=1e-3)
    short, cs = mass.measure(t[t < T / 2], x[t < T / 2], dt, T, expected_rad_s=w)
    assert short is None and "consecutive ticks" in cs.problem()
    # a stall longer than 1/20 of the period (45 ms at 7 rad/s) is refused as well
    stall = (t < 2.0) | (t >= 2.05)
    assert mass.measure(t[stall], x[stall], dt, T, expected_rad_s=w)[0] is None


def test_ideal_step_response_on_a_gappy_time_base_matches_the_uniform_one():
    # the ideal response sampled at the ticks a hardware log kept equals the uniform-grid
    # response at those ticks (an exact ZOH transition per interval)
    from munin_cli.protocols.step import ideal_response

    dt = 1e-3
    t = np.arange(600) * dt
    ref = np.where(t >= 0.05, 0.01, -0.01)
    p_full, v_full = ideal_response(t, ref, -0.01, 0.5, 200.0, 10.0)
    keep = np.ones(t.size, bool)
    keep[np.random.default_rng(4).choice(np.arange(1, 599), 120, replace=False)] = False
    keep[(t >= 0.048) & (t <= 0.052)] = True  # the reference switches between two kept ticks
    p_gap, v_gap = ideal_response(t[keep], ref[keep], -0.01, 0.5, 200.0, 10.0)
    np.testing.assert_allclose(p_gap, p_full[keep], rtol=0, atol=1e-12)
    np.testing.assert_allclose(v_gap, v_full[keep], rtol=0, atol=1e-10)
    # and the closed form of the underdamped step at t = 0.3 s
    wn, z = math.sqrt(200.0 / 0.5), 10.0 / (2 * math.sqrt(200.0 * 0.5))
    wd, tau = wn * math.sqrt(1 - z * z), 0.301 - 0.05
    closed = 0.01 - 0.02 * math.exp(-z * wn * tau) * (math.cos(wd * tau) + z / math.sqrt(1 - z * z) * math.sin(wd * tau))
    assert p_full[301] == pytest.approx(closed, abs=1e-9)
