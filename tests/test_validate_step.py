"""Step protocol (thesis ch 6-1, fig 6-1, appendix B) on the simulator."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from munin_cli.protocols import step

REPO = Path(__file__).resolve().parents[1]


def short_step_file(tmp: Path) -> Path:
    """The default protocol with the grid cut to its stiffest, least damped cell (to see the
    saturation) and 1.0 s runs; the fig 6-1 comparison unchanged."""
    text = (REPO / "protocols" / "step.toml").read_text()
    text = text.replace("duration_s = 1.5 ", "duration_s = 1.0 ")
    text = text.replace("kpd_scales = [1.0, 0.2, 0.01]", "kpd_scales = [1.0]").replace("zetas = [1.0, 0.5, 0.2]", "zetas = [0.2]")
    p = tmp / "step_short.toml"
    p.write_text(text)
    return p


def test_default_protocol_is_the_thesis_experiment():
    cfg = step.load_config(REPO / "protocols" / "step.toml")
    specs = step.plan(cfg)
    assert len(specs) == 9 * 3 + 3 * 3
    assert all(not s.controller.force_estimate for s in specs)
    assert cfg.md == (6.389e-5, 0.2, 0.2)
    grid = [s for s in specs if s.labels["group"] == "grid"]
    # eqs B-2..B-4: KPd = scale x max, KDd = 2 zeta sqrt(KPd Md)
    kps = sorted({s.controller.kp for s in grid})
    assert (0.4, 3158.0, 3158.0) in kps
    assert any(np.allclose(k, (0.08, 631.6, 631.6)) for k in kps)  # 0.2 x max (thesis prints 0.085, 639.55)
    for s in grid:
        z = s.labels["zeta"]
        assert np.allclose(s.controller.kd, [2 * z * math.sqrt(k * m) for k, m in zip(s.controller.kp, s.controller.md)])
    # steps of 0.5 rad, 5 cm, 5 cm, one coordinate at a time
    for s in specs:
        i = ("theta", "x", "y").index(s.labels["axis"])
        d = np.subtract(s.controller.references[1][1], s.controller.references[0][1])
        assert np.count_nonzero(d) == 1 and d[i] == pytest.approx((0.5, 0.05, 0.05)[i])
    variants = {s.labels["variant"]: s for s in specs if s.labels["group"] == "comparison" and s.labels["axis"] == "x"}
    assert variants["full"].controller.mass_compensation and variants["full"].controller.friction_compensation
    assert not variants["no_mass"].controller.mass_compensation and variants["no_mass"].controller.friction_compensation
    assert not variants["no_mass_no_friction"].controller.mass_compensation and not variants["no_mass_no_friction"].controller.friction_compensation
    assert variants["full"].controller.kp == (0.085, 640.0, 640.0) and variants["full"].controller.kd == (0.0023, 11.3, 11.3)


def test_ideal_response_matches_closed_form():
    t = np.arange(0, 1.0, 0.001)
    md, kp = 0.2, 640.0
    kd = 2 * 0.5 * math.sqrt(kp * md)
    pos, vel = step.ideal_response(t, np.full_like(t, 1.0), 0.0, md, kp, kd)
    wn, z = math.sqrt(kp / md), 0.5
    wd = wn * math.sqrt(1 - z * z)
    exact = 1 - np.exp(-z * wn * t) * (np.cos(wd * t) + z / math.sqrt(1 - z * z) * np.sin(wd * t))
    assert np.max(np.abs(pos - exact)) < 1e-9


@pytest.fixture(scope="module")
def step_result(tmp_path_factory, munin_device):
    from test_validate_mass import identified_friction

    from conftest import run_protocol_plans

    from munin_cli.protocols.common import load_runs

    d = tmp_path_factory.mktemp("step")
    identified_friction(d, munin_device)
    pf = short_step_file(d)
    cfg = step.load_config(pf)
    runs = run_protocol_plans(step.plan(cfg), munin_device, d, protocol_file=pf, safety=cfg.safety)
    return step.analyze(load_runs(runs), cfg)


def test_full_controller_has_less_cross_coupling_than_both_ablations(step_result):
    st = step_result.tables["steps"]
    with pd.option_context("display.width", 250, "display.max_columns", 30):
        print()
        print(st[[c for c in st.columns if not c.endswith(("_std", "_n", "_ci95_lo", "_ci95_hi"))]].round(5).to_string())
        print(step_result.tables["comparison_summary"].round(5).to_string())
    cmp_ = st[st.group == "comparison"]
    total = cmp_.groupby("variant").cross_coupling_peak.sum()
    print("cross-coupling summed over the theta, x and y steps:", total.round(5).to_dict())
    assert total["full"] < total["no_mass"]
    assert total["full"] < total["no_mass_no_friction"]
    # the x step is where the model predicts coupling (M_theta_x != 0): there it holds per step
    x = cmp_[cmp_.axis == "x"].set_index("variant").cross_coupling_peak
    assert x["full"] < x["no_mass"] and x["full"] < x["no_mass_no_friction"]
    assert step_result.notes["friction_table_used"]


def test_stiff_light_damping_saturates_and_overshoots(step_result):
    st = step_result.tables["steps"]
    g = st[st.group == "grid"].set_index("axis")
    # thesis appendix B: the maximum stiffness saturates the motors for 5 cm steps
    assert g.loc["x", "saturated_pct"] > 0 and g.loc["y", "saturated_pct"] > 0
    # zeta 0.2: the ideal overshoot is exp(-pi 0.2 / sqrt(0.96)) = 53 %
    assert g.loc["x", "overshoot_pct"] > 30
    assert np.isfinite(st.rms_from_ideal).all()


def test_step_validation_on_the_hardware_path_against_the_emulator(munin_device, tmp_path):
    """The hardware path end to end on loopback: UDP client paced by the device emulator, a
    lead-in from wherever the handle is to the segment's start, then the step; the analysis
    drops the lead-in and reads the step like a simulator run."""
    import json
    import subprocess
    import sys

    from munin_cli.device.emulator import DeviceEmulator
    from munin_cli.device.homing import HomingRecord, save_homing

    text = (REPO / "protocols" / "step.toml").read_text()
    text = text.replace('axes = ["theta", "x", "y"]', 'axes = ["x"]').replace("duration_s = 1.5 ", "duration_s = 0.6 ")
    text = text.replace("kpd_scales = [1.0, 0.2, 0.01]", "kpd_scales = []").replace(
        'variants = ["full", "no_mass", "no_mass_no_friction"]', 'variants = ["full"]')
    pf = tmp_path / "step_hw.toml"
    pf.write_text(text)
    from test_udp_emulator import relaxed_device_file

    relaxed_device_file(tmp_path)  # <data-dir>/devices/munin.toml: not a test of the 20 ms stop
    emu = DeviceEmulator(munin_device, seed=11, watchdog_s=0.05).start()
    try:
        save_homing(tmp_path, HomingRecord(device=munin_device.name, address=f"{emu.address[0]}:{emu.address[1]}", boot_id=emu.boot_id,
                                           offsets_rad=tuple(float(v) for v in emu.expected_offsets_rad), counts_at_switch=(0, 0, 0, 0),
                                           switch_angle_rad=(0.0, 0.0, 0.0, 0.0), homed_utc="2026-01-01T00:00:00Z"))
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "--reports-dir", str(tmp_path / "reports"), "validate",
               "--protocol", "step", "--device", emu.url, "--protocol-file", str(pf), "--yes", "--json"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=REPO)
    finally:
        emu.stop()
    assert p.returncode == 0, p.stderr
    assert "operator:" in p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    (row,) = out["results"]
    print(f"\nhardware path (emulator): {row}")
    assert row["axis"] == "x" and row["variant"] == "full"
    # the step happened: the handle went from -2.5 cm to about +2.5 cm without running away
    import pandas as pd

    st = pd.read_csv(Path(out["report"]) / "steps.csv")
    assert 0 < st.overshoot_pct.iloc[0] < 60 and abs(st.steady_error.iloc[0]) < 0.005
