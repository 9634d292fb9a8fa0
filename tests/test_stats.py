"""Repeated-run statistics (munin_cli/protocols/stats.py) against independent answers (scipy)."""

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sps

from munin_cli.protocols import stats


def test_summary_mean_std_and_t_interval():
    x = np.array([1.0, 1.2, 0.9, 1.1, 1.05])
    df = pd.DataFrame({"axis": ["x"] * 5 + ["y"] * 2, "q": list(x) + [3.0, float("nan")]})
    s = stats.summarize(df, ["axis"], ["q"]).set_index("axis")
    lo, hi = sps.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=sps.sem(x))
    assert s.loc["x", "q"] == pytest.approx(x.mean()) and s.loc["x", "q_std"] == pytest.approx(x.std(ddof=1))
    assert s.loc["x", "q_n"] == 5 and s.loc["x", "q_ci95_lo"] == pytest.approx(lo) and s.loc["x", "q_ci95_hi"] == pytest.approx(hi)
    # one finite value: its mean, no spread, no interval
    assert s.loc["y", "q"] == 3.0 and s.loc["y", "q_n"] == 1 and math.isnan(s.loc["y", "q_std"]) and math.isnan(s.loc["y", "q_ci95_lo"])


def test_holm_by_hand():
    p = [0.01, 0.04, 0.03, float("nan"), 0.5]
    # sorted 0.01, 0.03, 0.04, 0.5 with m = 4: 0.04, 0.09, 0.09 (monotone), 0.5
    np.testing.assert_allclose(stats.holm(p), [0.04, 0.09, 0.09, np.nan, 0.5])


def _runs(shift_b=0.0, n=5, seed=0, sd=0.01):
    rng = np.random.default_rng(seed)
    rows = []
    for cond in ("a", "b", "c"):
        for r in range(n):
            rows.append({"cond": cond, "q": 1.0 + (shift_b if cond == "b" else 0.0) + sd * rng.standard_normal(), "repeat": r})
    return pd.DataFrame(rows)


def test_compare_flags_the_shifted_condition_with_welch_holm_and_the_practical_difference():
    base, ours = _runs(seed=1), _runs(shift_b=0.1, seed=2)
    th = {"q": stats.MinDifference(abs=0.05)}
    out = stats.compare(ours, base, ["cond"], th).set_index("cond")
    assert list(out.changed) == [False, True, False] and out.tested.all()
    b = ours[ours.cond == "b"].q.to_numpy()
    a = base[base.cond == "b"].q.to_numpy()
    p = sps.ttest_ind(b, a, equal_var=False).pvalue
    assert out.loc["b", "q_p"] == pytest.approx(p, rel=1e-9)
    assert out.loc["b", "q_difference"] == pytest.approx(b.mean() - a.mean())
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    half = sps.t.ppf(0.975, dof) * math.sqrt(va + vb)
    assert out.loc["b", "q_difference_ci95_lo"] == pytest.approx(b.mean() - a.mean() - half, rel=1e-9)
    assert out.loc["b", "q_difference_ci95_hi"] == pytest.approx(b.mean() - a.mean() + half, rel=1e-9)
    # the same shift below the practical difference is significant but not a change
    out2 = stats.compare(ours, base, ["cond"], {"q": stats.MinDifference(abs=0.2)})
    assert not out2.changed.any() and out2.set_index("cond").loc["b", "q_p_holm"] < 0.05
    # relative practical difference: 0.1 on a mean of 1.0 is 10 %
    assert stats.compare(ours, base, ["cond"], {"q": stats.MinDifference(rel=0.05)}).changed.tolist() == [False, True, False]
    assert not stats.compare(ours, base, ["cond"], {"q": stats.MinDifference(rel=0.2)}).changed.any()


def test_identical_conditions_flag_nothing_over_many_comparisons():
    # family-wise error: with nothing changed, Holm keeps false alarms at <= 5 % per comparison;
    # 200 comparisons of 3 conditions x 5 repeats: expect ~0-10 comparisons with any flag
    th = {"q": stats.MinDifference(abs=0.0)}
    fired = sum(bool(stats.compare(_runs(seed=2 * k + 1), _runs(seed=2 * k + 2), ["cond"], th).changed.any()) for k in range(200))
    assert fired <= 20  # binomial(200, 0.05): mean 10, P(> 20) < 0.002


def test_single_runs_are_not_tested():
    out = stats.compare(_runs(shift_b=1.0, n=1), _runs(n=1), ["cond"], {"q": stats.MinDifference(abs=0.0)})
    assert not out.changed.any() and not out.tested.any()


def test_t_quantile_and_welch_p_are_scipy_stats_numbers():
    # computed through scipy.special (a light import); the same numbers as scipy.stats' t
    from scipy import stats as sst

    from munin_cli.protocols.stats import t_quantile, welch

    rng = np.random.default_rng(5)
    for df in [1, 2, 3.5, 7, 19.25, 100, 1e6]:
        assert t_quantile(df) == float(sst.t.ppf(0.975, df))
        assert t_quantile(df, 0.9) == float(sst.t.ppf(0.95, df))
    for _ in range(20):
        a, b = rng.normal(0, 1, 5), rng.normal(0.5, 2, 7)
        w = welch(a, b)
        assert w["p"] == float(2 * sst.t.sf(abs(w["t"]), w["df"]))
        ref = sst.ttest_ind(b, a, equal_var=False)
        assert abs(w["t"] - ref.statistic) < 1e-12 and abs(w["p"] - ref.pvalue) < 1e-12
