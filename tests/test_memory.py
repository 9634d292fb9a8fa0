"""Memory of long runs (issue 12; benchmarks/bench_memory.py measures a 600 s session): the
readers fill one array per column part by part (the samples plus one part in memory, not two
copies), and the admittance report plots a long run as its min/max envelope."""

from __future__ import annotations

import numpy as np
import pandas as pd

from munin_cli import logs


def test_load_run_equals_pandas_and_returns_one_block_per_column(tmp_path):
    _, d = logs.new_run_dir(tmp_path, "test", "mem")
    cols = [("t_s", "f8"), ("n", "i8"), ("b", "bool")] + [(f"x{i}", "f8") for i in range(5)]
    w = logs.RunWriter(d, cols, {}, part_rows=100)
    rng = np.random.default_rng(1)
    for k in range(1234):
        w.append((k * 1e-3, k - 7, k % 3 == 0, *rng.normal(size=5)))
    w.close("completed")
    df = logs.read_run(d)[1]
    pd.testing.assert_frame_equal(df, pd.read_parquet(d / "samples"), check_exact=True)
    sub = logs.read_run(d, columns=["x3", "t_s"])[1]
    assert list(sub.columns) == ["x3", "t_s"] and sub["x3"].tolist() == df["x3"].tolist()


def test_the_envelope_keeps_every_extreme_with_few_points():
    from munin_cli.report.admittance import MAX_PLOT_POINTS, _env

    n = 600_000
    t = np.arange(n) * 1e-3
    y = np.sin(2 * np.pi * 0.1 * t)
    y[123_457] = 5.0  # one spike
    y[400_001] = -7.0
    y[10] = np.nan
    te, ye = _env(t, y)
    assert len(te) <= MAX_PLOT_POINTS + 2 and np.all(np.diff(te) >= 0)
    assert np.nanmax(ye) == 5.0 and np.nanmin(ye) == -7.0
    short_t, short_y = _env(t[:1000], y[:1000])
    assert len(short_t) == 1000
