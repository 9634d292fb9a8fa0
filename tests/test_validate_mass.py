"""Mass protocol (thesis ch 6-3, table 6-2) on the simulator, and its frequency estimator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from munin_cli.protocols import mass

REPO = Path(__file__).resolve().parents[1]


def identified_friction(data_dir: Path, params, profile: str = "realistic") -> str:
    """Identify the friction table with a shortened friction protocol: 2 runs, the protocol's
    speeds (the replacement of the speeds by 8 of them had stopped matching the file long ago;
    the tests' figures are those of all its speeds)."""
    from munin_cli.commands.common import DeviceSpec
    from munin_cli.jobs.friction import identify_friction
    from munin_cli.context import Context

    from conftest import short_friction_protocol

    pf = short_friction_protocol(data_dir)
    ctx = Context(data_dir=data_dir, reports_dir=data_dir / "reports")
    r = identify_friction(ctx, DeviceSpec(backend="sim", params=params), pf, profile=profile, progress=False, write_report=False)
    return r["table_id"]


# ----------------------------------------------------------------------------- estimator
@pytest.mark.parametrize("w, decay", [(4.43, 0.03), (4.02, 0.3), (10.86, 0.1), (24.29, 0.0), (23.26, 0.5)])
def test_dominant_frequency_of_a_damped_sine(w, decay):
    """Hann + zero padding + parabolic log interpolation on an 8 s record: within 0.3 % of
    the true frequency (the bin is 2 pi / 8 s = 0.79 rad/s, so that is sub-bin accuracy)."""
    dt = 0.001
    t = np.arange(0, 8.0, dt)
    x = 0.02 * np.exp(-decay * t) * np.cos(w * t + 0.3) + 1e-4
    est = mass.dominant_frequency(x, dt, zero_pad=8)
    print(f"w {w} decay {decay}: estimate {est:.5f} ({100 * (est - w) / w:+.4f} %)")
    assert abs(est - w) / w < 0.003
    fit = mass.fit_damped_sine(t, x, est)
    assert abs(fit["w_rad_s"] - w) / w < 1e-3
    assert abs(fit["decay_1_s"] - decay) < 1e-3
    assert -math.pi <= fit["phase"] <= math.pi and abs(math.remainder(fit["phase"] - 0.3, 2 * math.pi)) < 1e-3
    assert abs(fit["amplitude"] - 0.02) < 1e-5 and abs(fit["offset"] - 1e-4) < 1e-6


def test_damped_sine_fit_is_the_least_squares_optimum():
    """The fit's reported parameters reproduce its own RMS residual (the phase belongs to the
    reported w >= 0, also from a start at -w0), and no nearby parameter set fits better (a
    cross-check of the variable projection against the full five-parameter problem, scipy's
    least_squares on all of A, s, w, phi, c started from the fit)."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(3)
    t = np.arange(0, 6.0, 0.001)
    x = 0.013 * np.exp(-0.2 * t) * np.cos(7.3 * t - 2.4) + 3e-4 + rng.normal(0.0, 2e-4, t.size)
    x = np.round(x / 32e-6) * 32e-6  # encoder steps
    for w0 in (7.0, -7.0):
        fit = mass.fit_damped_sine(t, x, w0)
        A, s, w, phi, c = (fit[k] for k in ("amplitude", "decay_1_s", "w_rad_s", "phase", "offset"))
        assert w > 0 and A > 0 and -math.pi <= phi <= math.pi
        model = A * np.exp(-s * t) * np.cos(w * t + phi) + c
        assert abs(np.sqrt(np.mean((model - x) ** 2)) - fit["rms"]) < 1e-12
        full = least_squares(lambda q: q[0] * np.exp(-q[1] * t) * np.cos(q[2] * t + q[3]) + q[4] - x, [A, s, w, phi, c],
                             x_scale=[A, 1.0, w, 1.0, A])
        assert np.sqrt(np.mean(full.fun**2)) >= fit["rms"] * (1 - 1e-9)
        assert abs(full.x[2] - w) / w < 1e-6 and abs(w - 7.3) / 7.3 < 2e-3 and abs(s - 0.2) < 0.02


def test_quantized_sine_still_sub_bin():
    dt = 0.001
    t = np.arange(0, 8.0, dt)
    x = np.round(0.02 * np.exp(-0.05 * t) * np.sin(4.1 * t) / 32e-6) * 32e-6  # encoder-like steps
    est = mass.dominant_frequency(x, dt)
    assert abs(est - 4.1) / 4.1 < 0.003


# ----------------------------------------------------------------------------- protocol
@pytest.fixture(scope="module")
def mass_result(tmp_path_factory, munin_device):
    from munin_cli import friction_store
    from conftest import run_protocol_plans

    from munin_cli.protocols.common import load_runs

    d = tmp_path_factory.mktemp("mass")
    tid = identified_friction(d, munin_device)
    assert friction_store.active_id(d / "friction") == tid
    cfg = mass.load_config(REPO / "protocols" / "mass.toml")
    runs = run_protocol_plans(mass.plan(cfg), munin_device, d, protocol_file=REPO / "protocols" / "mass.toml")
    return mass.analyze(load_runs(runs), cfg, params=munin_device)


def test_default_protocol_is_the_thesis_experiment():
    cfg = mass.load_config(REPO / "protocols" / "mass.toml")
    assert cfg.md_kg == (0.2, 1.0, 6.0) and cfg.k_total_N_m == 118.0 and cfg.axes == ("x", "y")
    specs = mass.plan(cfg)
    assert len(specs) == 6
    for s in specs:
        assert s.controller.kp[1:] == (0.0, 0.0) and s.controller.kd[1:] == (0.0, 0.0) and s.controller.force_estimate
    # several periods of the 6 kg case
    assert cfg.duration_s * math.sqrt(118.0 / 6.0) / (2 * math.pi) > 5


def test_realistic_dominant_within_3pct_of_predicted(mass_result):
    t = mass_result.tables["desired_mass"]
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print()
        print(t[[c for c in t.columns if not c.endswith(("_std", "_n", "_ci95_lo", "_ci95_hi"))]].round(4).to_string())
        print(mass_result.tables["table_6_2"].round(3).to_string())
    assert len(t) == 6
    dev = (t.dominant_rad_s - t.predicted_rad_s).abs() / t.predicted_rad_s
    assert (dev < 0.03).all(), dev.tolist()
    # error against sqrt(k/Md) reported as the thesis does (it measured 4-14 % below)
    assert np.allclose(t.error_pct, 100 * (t.dominant_rad_s - t.expected_rad_s) / t.expected_rad_s)
    assert (t.error_pct < 0).all()
    assert np.isfinite(t.decay_1_s).all()
