"""Spring protocol (thesis ch 6-2, table 6-1) on the simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from munin_cli.protocols import spring

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def setup_dir(tmp_path_factory, munin_device):
    from test_validate_mass import identified_friction

    d = tmp_path_factory.mktemp("spring")
    identified_friction(d, munin_device)
    return d


def _run(d, params, protocol_file: Path):
    from conftest import run_protocol_plans

    from munin_cli.engine import active_friction_table
    from munin_cli.protocols.common import load_runs

    cfg = spring.load_config(protocol_file)
    assert active_friction_table(d)
    runs = run_protocol_plans(spring.plan(cfg), params, d, protocol_file=protocol_file)
    return spring.analyze(load_runs(runs), cfg), runs


def _show(title, res):
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(f"\n{title}")
        print(res.tables["static_force_runs"].drop(columns=["run_id"]).round(4).to_string())


def test_default_protocol_is_the_thesis_experiment():
    cfg = spring.load_config(REPO / "protocols" / "spring.toml")
    assert cfg.spring_N_m == 59.0 and cfg.springs_per_axis == (2, 1)
    specs = spring.plan(cfg)
    x, y = specs
    assert len(x.device.environment.springs) == 2 and len(y.device.environment.springs) == 1
    steps = np.diff(cfg.anchor_offsets_m["x"])
    assert np.allclose(np.abs(steps), 0.03)
    assert len(cfg.anchor_offsets_m["x"]) - 1 == 4 and len(cfg.anchor_offsets_m["y"]) - 1 == 8  # rows of table 6-1
    assert cfg.dither_m == 0.0  # as the thesis
    assert all(s.controller.force_estimate for s in specs)


def test_thesis_protocol_realistic(setup_dir, munin_device):
    """The thesis' experiment as printed (no dither): the real force from the spring model at
    the measured pose matches the simulator's true force; the estimate error comes from the
    stiction that holds part of the spring force when the handle stops (thesis: up to 28 %)."""
    res, _ = _run(setup_dir, munin_device, REPO / "protocols" / "spring.toml")
    _show("thesis protocol (no dither), realistic profile", res)
    t = res.tables["static_force"]
    assert len(t) == 12
    assert np.allclose(t.real_force_N, t.true_force_N, rtol=0.01, atol=0.005)
    assert (np.abs(t.real_force_N[t.axis == "p_x"]) > 3.0).all() and (np.abs(t.real_force_N[t.axis == "p_y"]) > 1.5).all()
    # the estimate itself: right sign, and within the thesis' error range (up to 28 %)
    rel = (t.estimate_N - t.true_force_N) / t.true_force_N
    assert (np.sign(t.estimate_N) == np.sign(t.true_force_N)).all()
    assert (rel.abs() < 0.30).all(), rel.round(4).tolist()
    # and within what static friction can hold: at each hold the joints' stiction holds a
    # handle force of at most S(p) = sum_i |Jinv_i,axis(p)| tau_static_i (the simulator's
    # break-away torques, +3 sigma of the run-to-run friction spread), so the error of a step
    # (the change between two holds) is at most S(p_from) + S(p_to) (about 1 N at the centre;
    # measured over seeds 0-3: up to 1.06 S of one hold)
    from munin_cli.model.kinematics import inverse_jacobian
    from munin_cli.sim.profiles import load_profile

    prof = load_profile(munin_device, "realistic")
    tau_s = np.maximum(np.abs(prof.static_pos_Nm), np.abs(prof.static_neg_Nm)) * (1 + 3 * prof.friction_spread)
    holds = res.tables["holds"]

    def held(axis, hold):
        i = 1 if axis == "x" else 2
        pose = np.zeros(3)
        pose[i] = holds[(holds.axis == axis) & (holds.hold == hold)].p_m.iloc[0]
        return float(np.sum(np.abs(inverse_jacobian(munin_device.geometry, pose)[:, i]) * tau_s))

    bound = np.array([held(r.axis[2:], r.step - 1) + held(r.axis[2:], r.step) for r in t.itertuples()])
    err = (t.estimate_N - t.true_force_N).abs().to_numpy()
    print(f"stiction bound: largest error {err.max():.3f} N, largest error / one hold's S {np.max(2 * err / bound):.3f}")
    assert (err <= bound).all(), (err / bound).round(3).tolist()


def test_estimates_within_10pct_of_true_force_with_dither(setup_dir, munin_device, tmp_path):
    """With a 0.5 mm, 20 Hz reference dither on the tested axis the joints keep slipping, the
    stiction averages out over the window and every estimate is within 10 % of the true force."""
    text = (REPO / "protocols" / "spring.toml").read_text()
    text = text.replace("dither_m = 0.0 ", "dither_m = 0.0005 ").replace("dither_hz = 0.0 ", "dither_hz = 20.0 ")
    pf = tmp_path / "spring_dither.toml"
    pf.write_text(text)
    res, _ = _run(setup_dir, munin_device, pf)
    _show("with 0.5 mm / 20 Hz dither, realistic profile", res)
    t = res.tables["static_force"]
    assert len(t) == 12
    rel = (t.estimate_N - t.true_force_N).abs() / t.true_force_N.abs()
    assert (rel < 0.10).all(), rel.round(4).tolist()


@pytest.mark.parametrize("value", ["[33335481, 1]", "[0, 1]", "[2, 11]", "[2]", "[2.0, 1]"])
def test_springs_per_axis_outside_its_range_is_one_line(tmp_path, value):
    # a fuzzed file with 33335481 springs in x once filled the memory while its plan was made
    from munin_cli.errors import InputError

    src = (Path(__file__).resolve().parents[1] / "protocols" / "spring.toml").read_text()
    bad = tmp_path / "spring.toml"
    lines = [ln if not ln.startswith("springs_per_axis") else f"springs_per_axis = {value}" for ln in src.splitlines()]
    assert any(ln.startswith("springs_per_axis") for ln in src.splitlines())
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as e:
        spring.load_config(bad)
    assert "springs_per_axis" in str(e.value) and "[1, 10]" in str(e.value), str(e.value)
