"""Observer gains (eq 5-1), filter B (eq 5-3), the discrete observer and force estimator,
observer files, and the stable-range guard."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from munin_cli.control import observer_store
from munin_cli.control.filters import Biquad, design_filter
from munin_cli.control.limits import THESIS_LIMITS, enforce, limits_of_device, parse_control_limits, violations
from munin_cli.control.observer import Observer, _discrete_error_matrix, design_observer, place_axis
from munin_cli.errors import InputError

REF = tomllib.loads((Path(__file__).resolve().parents[1] / "data" / "reference" / "thesis_reference.toml").read_text())


def test_gains_match_eq_5_1_within_0_1_percent(capsys):
    d = design_observer(0.001)
    thesis_l_pdot = REF["observer"]["gain_2zeta_w_1_s"]  # printed as the lower block of eq 5-1
    thesis_l_pddot = REF["observer"]["gain_w2_1_s2"]  # printed as the upper block
    with capsys.disabled():
        print()
        for name, ours, theirs in (("L_pdot", d.L_pdot, thesis_l_pdot), ("L_pddot", d.L_pddot, thesis_l_pddot)):
            for axis, a, b in zip("theta x y".split(), ours, theirs):
                print(f"  {name} {axis}: ours {a:.4f}, eq 5-1 {b:.4f}, difference {100 * (a - b) / b:+.4f} %")
    for ours, theirs in ((d.L_pdot, thesis_l_pdot), (d.L_pddot, thesis_l_pddot)):
        np.testing.assert_allclose(ours, theirs, rtol=1e-3)
    # the closed forms 2 zeta w and w^2
    w = 2 * math.pi * np.array([10.0, 20.0, 20.0])
    np.testing.assert_allclose(d.L_pdot, w, rtol=1e-12)
    np.testing.assert_allclose(d.L_pddot, w**2, rtol=1e-12)


def test_place_poles_puts_the_error_poles_where_asked():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    for hz, zeta in ((10.0, 0.5), (20.0, 0.5), (3.0, 0.9), (5.0, 1.0), (7.0, 1.8)):
        l1, l2 = place_axis(hz, zeta)
        L = np.array([[l1], [l2]])
        got = np.sort_complex(np.linalg.eigvals(A - L @ C))
        w = 2 * math.pi * hz
        want = np.sort_complex(np.roots([1.0, 2 * zeta * w, w * w]).astype(complex))
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6 * w)


def test_correction_sign_pushes_toward_the_measurement():
    """With e = p - p_hat the correction +L e is stable (placed poles); the sign printed in
    eqs 2-50/2-51 (-L e with the same e) is not."""
    l1, l2 = place_axis(20.0, 0.5)
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    L = np.array([[l1], [l2]])
    assert max(np.linalg.eigvals(A - L @ C).real) < 0
    assert max(np.linalg.eigvals(A + L @ C).real) > 0
    # the discrete implementation at Ts = 1 ms is stable
    assert max(abs(np.linalg.eigvals(_discrete_error_matrix(l1, l2, 0.001)))) < 1


def test_filter_matches_eq_5_3_within_1_percent(capsys):
    f = design_filter(10.0, 0.8, 0.001)
    num, den = REF["force_filter"]["num"], REF["force_filter"]["den"]
    assert f.b[0] == 0.0
    with capsys.disabled():
        print(f"\n  filter B: b = {f.b[1]:.6f}, {f.b[2]:.6f} (eq 5-3 {num}); a = {f.a[1]:.6f}, {f.a[2]:.6f} (eq 5-3 {den[1:]})")
    np.testing.assert_allclose(f.b[1:], num, rtol=0.01)
    np.testing.assert_allclose(f.a, den, rtol=0.01)
    assert f.dc_gain == pytest.approx(1.0, rel=1e-9)
    # an independent ZOH check: the discrete step response equals the continuous one at the samples
    w = 2 * math.pi * 10.0
    t = np.arange(200) * 0.001
    _, yc = signal.step(([w * w], [1, 1.6 * w, w * w]), T=t)
    filt = Biquad(f.b, f.a)
    yd = np.array([filt.step(1.0) for _ in t])
    np.testing.assert_allclose(yd, yc, atol=1e-9)


def test_biquad_equals_lfilter():
    f = design_filter(15.0, 0.6, 0.001)
    u = np.random.default_rng(3).normal(size=500)
    q = Biquad(f.b, f.a)
    y = np.array([q.step(v) for v in u])
    np.testing.assert_allclose(y, signal.lfilter(f.b, f.a, u), rtol=1e-12, atol=1e-14)
    q.reset(2.0)
    assert q.step(2.0) == pytest.approx(2.0)


def _run_linear_axis(obs: Observer, masses, force, n, wc=None):
    """Double integrator per axis (diagonal M), exact ZOH; a constant external force."""
    Ts = obs.Ts
    p = np.zeros(3)
    v = np.zeros(3)
    M = np.diag(masses)
    Minv = np.diag(1.0 / np.asarray(masses))
    obs.reset(p)
    W = []
    for k in range(n):
        obs.estimate(p)
        w = list(obs.wrench(M))
        W.append(w)
        u = np.zeros(3) if wc is None else np.asarray(wc(k, w))
        obs.update(u, Minv)
        a = (u + force) / masses
        p = p + Ts * v + 0.5 * Ts * Ts * a
        v = v + Ts * a
    return np.array(W)


@pytest.mark.parametrize("mode", ["derivative", "whole"])
def test_force_estimate_of_a_constant_force_is_exact_in_steady_state(mode):
    d = design_observer(0.001, filter_mode=mode)
    obs = Observer(d)
    masses = np.array([6.4e-5, 0.2, 0.21])
    F = np.array([1e-3, 1.0, -2.0])
    # with a control wrench that cancels the force (the handle stays in place, as in ch 6-2)
    W = _run_linear_axis(obs, masses, F, 1500, wc=lambda k, w: [-v for v in F])
    np.testing.assert_allclose(W[-1], F, rtol=1e-6)
    # without control the handle accelerates away; the estimate still converges to F
    W = _run_linear_axis(Observer(d), masses, F, 1500)
    np.testing.assert_allclose(W[-1], F, rtol=1e-4)


def test_observer_velocity_tracks_a_ramp():
    d = design_observer(0.001)
    obs = Observer(d)
    obs.reset([0, 0, 0])
    vel = np.array([0.1, 0.05, -0.02])
    M = np.eye(3)
    for k in range(1, 1000):
        obs.estimate(vel * k * 0.001)
        obs.wrench(M)
        obs.update([0, 0, 0], M)
    np.testing.assert_allclose(obs.state.pdot_hat, vel, rtol=1e-6)


def test_observer_store_round_trip_and_active(tmp_path):
    d = design_observer(0.001, theta_hz=8.0, xy_hz=15.0, zeta=0.7, filter_hz=12.0, name="lab-a")
    path = observer_store.save(tmp_path, d)
    assert path == tmp_path / "lab-a.toml"
    assert observer_store.active_name(tmp_path) == "lab-a"
    back = observer_store.load(path)
    assert back.L_pdot == pytest.approx(d.L_pdot, rel=1e-15)
    assert back.L_pddot == pytest.approx(d.L_pddot, rel=1e-15)
    assert back.filter.b == pytest.approx(d.filter.b, rel=1e-15)
    assert back.filter.a == pytest.approx(d.filter.a, rel=1e-15)
    observer_store.save(tmp_path, design_observer(0.001, name="lab-b"), activate=False)
    assert observer_store.active_name(tmp_path) == "lab-a"
    got, src = observer_store.load_active(tmp_path, 0.001)
    assert got.name == "lab-a" and src.endswith("lab-a.toml")
    assert observer_store.list_names(tmp_path) == ["lab-a", "lab-b"]
    with pytest.raises(InputError, match="^name: expected"):
        observer_store.check_name("../evil")
    bad = tmp_path / "bad.toml"
    bad.write_text(path.read_text().replace("filter_mode = \"derivative\"", "filter_mode = \"both\""))
    with pytest.raises(InputError, match="filter_mode"):
        observer_store.load(bad)
    # no observer yet: the thesis design
    got, src = observer_store.load_active(tmp_path / "none", 0.001)
    assert got.L_pdot == pytest.approx(design_observer(0.001).L_pdot)
    assert "thesis" in src


def test_an_active_marker_naming_a_missing_observer_says_it_is_the_active_one(run_cli, tmp_path):
    # it said only 'DATA/observers/nosuch.toml: observer file not found' (which observer, why it was read, what to do)
    odir = tmp_path / "d" / "observers"
    odir.mkdir(parents=True)
    (odir / "ACTIVE").write_text("nosuch\n")
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x",
                "--duration", "0.2", "--no-report")
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip() == (f"munin: error: {odir / 'ACTIVE'}: names the active observer 'nosuch', which has no file "
                                f"{odir / 'nosuch.toml'}; place one with `munin place-observer` (it becomes the active one), or "
                                f"write the name of another observer of {odir} in {odir / 'ACTIVE'}"), r.stderr
    with pytest.raises(InputError, match="names the active observer 'nosuch'"):
        observer_store.load_active(odir, 0.001)
    assert not (tmp_path / "d" / "runs").exists()


def test_place_observer_without_filter_b_says_so(run_cli, tmp_path):
    # --filter-mode none was undocumented and printed 'filter B (0 Hz, zeta 0, ZOH): (0 z + 0) / (z^2 +0 z +0)   applied to
    # the none term', with the predicted rows labelled derivative and whole (the same numbers twice)
    r = run_cli("place-observer", "--help")
    assert "'none' (no filter B" in " ".join(r.stdout.replace("│", " ").split()), r.stdout
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "place-observer", "--filter-mode", "none", "--no-activate")
    assert r.exit_code == 0, r.stderr
    assert "no filter B (filter mode none): the force estimate is unfiltered" in r.stdout and "ZOH" not in r.stdout, r.stdout
    rows = [ln.split() for ln in r.stdout.splitlines() if ln.startswith("  ") and ln.split()[:1] and ln.split()[1:2] in (["x"], ["y"])]
    assert len(rows) == 6 and {row[0] for row in rows} == {"none"}, r.stdout


def test_place_observer_command(run_cli, tmp_path):
    import json

    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "place-observer", "--name", "t1", "--json")
    assert r.exit_code == 0, r.stderr
    obj = json.loads(r.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(obj["L_pdot"], REF["observer"]["gain_2zeta_w_1_s"], rtol=1e-3)
    np.testing.assert_allclose(obj["L_pddot"], REF["observer"]["gain_w2_1_s2"], rtol=1e-3)
    assert len(obj["filter_b"]) == 3 and len(obj["filter_a"]) == 3
    np.testing.assert_allclose(obj["filter_a"], REF["force_filter"]["den"], rtol=0.01)
    rows = obj["predicted"]["mass_test"]
    assert {(r_["filter_mode"], r_["axis"], r_["md_kg"]) for r_ in rows} == {
        (m, a, md) for m in ("derivative", "whole") for a in ("x", "y") for md in (0.2, 1.0, 6.0)
    }
    assert (tmp_path / "d" / "observers" / "t1.toml").exists()
    assert (tmp_path / "d" / "observers" / "ACTIVE").read_text().strip() == "t1"
    r = run_cli("--data-dir", tmp_path / "d", "place-observer", "--zeta", "-1")
    assert r.exit_code == 2 and "damping ratio" in r.stderr
    r = run_cli("--data-dir", tmp_path / "d", "place-observer", "--xy-hz", "900")
    assert r.exit_code == 2 and "sample time" in r.stderr


def test_control_limits_from_the_device_file(munin_device):
    lim = limits_of_device(munin_device)
    assert lim.kd_over_md_max == (156.5, 250.0, 250.0)
    assert lim.kp_over_md_max == (6667.725, 15790.0, 15790.0)
    assert lim.md_min[1:] == (0.1, 0.1)
    assert parse_control_limits(None).kd_over_md_max == THESIS_LIMITS["kd_over_md_max"]
    with pytest.raises(InputError, match="control_limits.md_min"):
        parse_control_limits({"kd_over_md_max": [1, 2, 3], "kp_over_md_max": [1, 2, 3], "md_min": [1, 0, 2]}, "f.toml")
    with pytest.raises(InputError, match="unknown key"):
        parse_control_limits({"kd_max": [1, 2, 3]}, "f.toml")


def test_stable_range_guard_refuses_on_hardware_and_warns_on_the_simulator(munin_device):
    lim = limits_of_device(munin_device)
    md, kp = (6.389e-5, 0.2, 0.2), (0.085, 640.0, 640.0)
    assert violations(lim, md, (0.0023, 11.3, 11.3), kp) == []
    kd = (0.0023, 60.0, 11.3)  # 300 1/s in x > 250
    bad = violations(lim, md, kd, kp)
    assert len(bad) == 1 and bad[0].startswith("x: Md^-1 KDd = 300")
    with pytest.raises(InputError, match="^force: gains outside"):
        enforce(lim, md, kd, kp, hardware=True, force=False)
    assert enforce(lim, md, kd, kp, hardware=True, force=True) == bad
    assert enforce(lim, md, kd, kp, hardware=False, force=False) == bad
    assert len(violations(lim, (6.389e-5, 0.05, 0.2), (0, 0, 0), (0, 0, 0))) == 1  # Md below 0.1 kg
    assert len(violations(lim, md, (0, 0, 0), (0, 3200.0, 0))) == 1  # 16000 1/s^2 > 15790
    with pytest.raises(InputError, match="^md: expected"):
        violations(lim, (0.0, 0.2, 0.2), (0, 0, 0), (0, 0, 0))
