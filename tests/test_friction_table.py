"""FrictionTable (lookup interpolation) and the identification PD, on synthetic data."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from munin_cli.control.joint_pd import JointPD, JointReference
from munin_cli.model.friction import FrictionTable

V = [-1.0, -0.5, -0.1, 0.1, 0.5, 1.0]
T = [-0.020, -0.016, -0.018, 0.019, 0.015, 0.021]


def _table(v=V, t=T):
    return FrictionTable([v] * 4, [t] * 4)


def test_interpolation_between_points_and_through_zero():
    ft = _table()
    # at the points
    for v, t in zip(V, T):
        assert ft.torque_joint(0, v) == pytest.approx(t, abs=1e-15)
    # linear between neighbours
    assert ft.torque_joint(1, 0.3) == pytest.approx(0.019 + (0.015 - 0.019) * (0.3 - 0.1) / 0.4)
    assert ft.torque_joint(2, -0.75) == pytest.approx(-0.016 + (-0.020 + 0.016) * 0.5)
    # through (0, 0) inside the near-zero gap
    assert ft.torque_joint(0, 0.0) == 0.0
    assert ft.torque_joint(0, 0.05) == pytest.approx(0.019 * 0.5)
    assert ft.torque_joint(0, -0.025) == pytest.approx(-0.018 * 0.25)


def test_extrapolation_uses_outer_slope_clipped_at_zero():
    ft = _table()
    # positive end: slope (0.021 - 0.015) / 0.5 = 0.012
    assert ft.torque_joint(0, 2.0) == pytest.approx(0.021 + 0.012 * 1.0)
    # negative end: slope between -1 and -0.5 is (-0.016 + 0.020) / 0.5 = 0.008 > 0
    assert ft.torque_joint(0, -3.0) == pytest.approx(-0.020 - 0.008 * 2.0)
    # a falling last interval is held flat instead of extrapolated downwards
    ft2 = FrictionTable([V] * 4, [[-0.020, -0.021, -0.018, 0.019, 0.022, 0.021]] * 4)
    assert ft2.torque_joint(0, 5.0) == pytest.approx(0.021)
    assert ft2.torque_joint(0, -5.0) == pytest.approx(-0.020)


def test_vector_paths_agree_and_out_is_reused():
    rng = np.random.default_rng(3)
    vel = [np.sort(np.concatenate([-rng.uniform(0.05, 2, 5), rng.uniform(0.05, 2, 6)])) for _ in range(4)]
    tor = [np.sign(v) * (0.015 + 0.004 * np.abs(v)) + rng.normal(0, 1e-3, v.size) for v in vel]
    ft = FrictionTable(vel, tor)
    xs = np.linspace(-3, 3, 301)
    out = np.empty(4)
    for x in xs:
        qd = np.array([x, -x, 0.5 * x, x + 0.01])
        res = ft.torque(qd, out=out)
        assert res is out
        for j in range(4):
            assert res[j] == pytest.approx(float(ft.evaluate(j, qd[j])), abs=1e-15)
    # evaluate against numpy's interp inside the knots
    kv, kt = ft.knots(2)
    inside = xs[(xs >= kv[0]) & (xs <= kv[-1])]
    np.testing.assert_allclose(ft.evaluate(2, inside), np.interp(inside, kv, kt), atol=1e-15)


@pytest.mark.parametrize(
    "vel, tor, what",
    [
        ([[0.1, 0.2, -0.1]] * 4, [[1, 2, 3]] * 4, "two points on each side"),
        ([[-0.2, -0.1, 0.0, 0.1, 0.2]] * 4, [[1, 1, 0, 1, 1]] * 4, "zero velocity"),
        ([[-0.2, -0.1, 0.1, 0.2]] * 4, [[1, 1, 1]] * 4, "as many torques"),
        ([[-0.2, -0.1, 0.1, 0.2]] * 3, [[1, 1, 1, 1]] * 3, "4 joints"),
        ([[-0.2, -0.1, 0.1, math.nan]] * 4, [[1, 1, 1, 1]] * 4, "finite"),
    ],
)
def test_bad_tables_refused(vel, tor, what):
    with pytest.raises(ValueError, match=what):
        FrictionTable(vel, tor)


def test_from_frame_ignores_dropped_rows():
    rows = []
    for j in range(1, 5):
        for v, t in zip(V, T):
            rows.append({"joint": j, "velocity_rad_s": v, "torque_Nm": t * j, "kept": True})
        rows.append({"joint": j, "velocity_rad_s": 0.01, "torque_Nm": 99.0, "kept": False})
    ft = FrictionTable.from_frame(pd.DataFrame(rows))
    assert ft.torque_joint(3, 0.5) == pytest.approx(0.015 * 4)
    assert ft.torque_joint(3, 0.01) == pytest.approx(0.019 * 4 * 0.1)


def test_reference_sampling_and_pd_tracks_a_ramp():
    ts = 0.001
    ref = JointReference(
        times_s=((0.0, 0.1, 0.6, 0.7, 1.2),) * 4,
        positions_rad=((1.0, 1.0, 1.5, 1.5, 1.0),) * 4,
    )
    q_ref, qd_ref = ref.sample(ts, 1300)
    assert qd_ref[50, 0] == 0.0
    assert qd_ref[100, 0] == pytest.approx(1.0)  # the segment's first sample has its velocity
    assert qd_ref[599, 0] == pytest.approx(1.0)
    assert qd_ref[600, 0] == 0.0
    assert qd_ref[700, 0] == pytest.approx(-1.0)
    assert q_ref[1299, 0] == pytest.approx(1.0)
    # PD against a frictionless rigid joint (J = 5.5e-4) with 1-count quantization: the
    # velocity over the second half of the ramp is the reference's
    J, kp, kd, tpa = 5.5e-4, 6.0, 0.075, 5.89 * 0.0389
    pd_ = JointPD(ref, kp=kp, kd=kd, torque_per_amp=tpa, current_limit=2.5, sample_time_s=ts, velocity_filter_hz=40.0, n_samples=1300)
    cpr = 11780 / (2 * math.pi)
    q = np.full(4, 1.0)
    qd = np.zeros(4)
    hist = []
    for k in range(1300):
        i = pd_.step_k(k, np.round(q * cpr) / cpr)
        tau = tpa * i
        qd = qd + tau / J * ts
        q = q + qd * ts
        hist.append(q[0])
    hist = np.array(hist)
    v_mean = (hist[599] - hist[350]) / (249 * ts)
    assert v_mean == pytest.approx(1.0, rel=0.01)
    assert abs(hist[-1] - 1.0) < 5e-3


def test_a_joint_without_points_has_zero_friction_and_a_partial_one_is_refused():
    import numpy as np
    import pytest

    from munin_cli.model.friction import FrictionTable

    v = [np.array([-1.0, -0.5, 0.5, 1.0]), np.array([]), np.array([-1.0, -0.5, 0.5, 1.0]), np.array([])]
    t = [np.array([-0.02, -0.015, 0.015, 0.02]), np.array([]), np.array([-0.01, -0.008, 0.008, 0.01]), np.array([])]
    tab = FrictionTable(v, t)
    assert tab.joints == (1, 3)
    for x in (-3.0, -0.1, 0.0, 0.2, 5.0):
        assert tab.torque_joint(1, x) == 0.0 and tab.torque_joint(3, x) == 0.0
    assert np.all(tab.evaluate(1, np.linspace(-2, 2, 9)) == 0.0)
    assert tab.torque_joint(0, 0.75) == pytest.approx(0.0175)
    with pytest.raises(ValueError, match="joint 2: expected at least two points on each side"):
        FrictionTable([v[0], np.array([0.5, 1.0]), v[2], v[3]], [t[0], np.array([0.01, 0.02]), t[2], t[3]])
