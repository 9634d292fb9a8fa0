"""Friction protocol: validation (exit 2, one line), plan, analysis and compare on synthetic logs."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import REPO_ROOT
from munin_cli.errors import InputError
from munin_cli.protocols import friction as pf

DEFAULT = REPO_ROOT / "protocols" / "friction.toml"

SHORT = """
name = "friction"
joints = [1, 2, 3, 4]
runs = 3
speeds_rad_s = [0.015, 0.03, 0.075, 0.13, 0.22, 0.35, 0.6, 1.0, 1.6]
constant_velocity_s = 0.5
discard_s = 0.2
hold_s = 0.05
settle_s = 0.2
range_margin_rad = 0.05
run_shift_rad = 0.05

[gains]
kp_Nm_per_rad = 6.0
kd_Nm_s_per_rad = 0.075
velocity_filter_hz = 40.0
"""


def _write(tmp_path: Path, text: str, name: str = "friction.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_default_protocol_loads_and_plans(munin_device):
    proto = pf.load_protocol(DEFAULT, munin_device)
    assert proto.runs == 3 and proto.joints == (1, 2, 3, 4)
    assert proto.discard_s == 0.2
    assert proto.speeds_rad_s == tuple(sorted(proto.speeds_rad_s))
    assert sum(v < 0.3 for v in proto.speeds_rad_s) >= 6  # the Stribeck region is sampled
    plan = pf.plan(proto, seed=0)
    assert len(plan.sessions) == 3  # together: one session per run
    n_seg = 2 * len(proto.speeds_rad_s)
    for s in plan.sessions:
        assert len(s.segments) == 4 * n_seg
        q_ref, qd_ref = s.reference.sample(proto.sample_time_s, s.n_samples)
        for j in range(4):
            lo, hi = proto.joint_range_rad[j]
            assert q_ref[:, j].min() >= lo + proto.range_margin_rad - 1e-12
            assert q_ref[:, j].max() <= hi - proto.range_margin_rad + 1e-12
            assert q_ref[-1, j] == pytest.approx(q_ref[0, j])  # back and forth: back at the start
        for seg in s.segments:
            w = qd_ref[seg.k_start : seg.k_end, seg.joint - 1]
            assert np.all(w == pytest.approx(seg.velocity_rad_s))
            assert seg.k_window - seg.k_start == round(0.2 / proto.sample_time_s)
    # seeded start shifts: reproducible, different per run, inside [0, run_shift_rad)
    again = pf.plan(proto, seed=0)
    assert [s.q0_rad for s in again.sessions] == [s.q0_rad for s in plan.sessions]
    q0 = np.array([s.q0_rad for s in plan.sessions])
    base = pf.start_positions(proto)
    assert np.all(q0 - base >= 0) and np.all(q0 - base < proto.run_shift_rad)
    assert len({tuple(r) for r in q0}) == 3


def test_sequential_mode_one_session_per_joint(tmp_path, munin_device):
    proto = pf.load_protocol(_write(tmp_path, SHORT.replace("runs = 3", "runs = 2\ntogether = false")), munin_device)
    plan = pf.plan(proto)
    assert [(s.run, s.joints) for s in plan.sessions] == [(r, (j,)) for r in (1, 2) for j in (1, 2, 3, 4)]
    s = plan.sessions[1]
    q_ref, _ = s.reference.sample(proto.sample_time_s, s.n_samples)
    assert np.ptp(q_ref[:, 0]) == 0 and np.ptp(q_ref[:, 1]) > 0.5  # only joint 2 moves


BAD = [
    ("unknown top-level key", lambda t: "speed = 3\n" + t, "'speed'"),
    ("unknown gains key", lambda t: t.replace("velocity_filter_hz = 40.0", "velocity_filter_hz = 40.0\nki = 1.0"), "'gains.ki'"),
    ("zero runs", lambda t: t.replace("runs = 3", "runs = 0"), "'runs'"),
    ("one run", lambda t: t.replace("runs = 3", "runs = 1"), "'runs'"),
    ("too fast for the range", lambda t: t.replace("1.0, 1.6]", "1.0, 1.6, 4.0]"), "'speeds_rad_s'"),
    ("zero duration", lambda t: t.replace("constant_velocity_s = 0.5", "constant_velocity_s = 0"), "'constant_velocity_s'"),
    ("negative duration", lambda t: t.replace("constant_velocity_s = 0.5", "constant_velocity_s = -1.0"), "'constant_velocity_s'"),
    ("discard eats the window", lambda t: t.replace("discard_s = 0.2", "discard_s = 0.5"), "'constant_velocity_s'"),
    ("negative speed", lambda t: t.replace("[0.015,", "[-0.015,"), "'speeds_rad_s'"),
    ("unsorted speeds", lambda t: t.replace("[0.015, 0.03,", "[0.03, 0.015,"), "'speeds_rad_s'"),
    ("joint 5", lambda t: t.replace("joints = [1, 2, 3, 4]", "joints = [1, 5]"), "'joints'"),
    ("negative gain", lambda t: t.replace("kp_Nm_per_rad = 6.0", "kp_Nm_per_rad = -6.0"), "'gains.kp_Nm_per_rad'"),
    ("filter above Nyquist", lambda t: t.replace("velocity_filter_hz = 40.0", "velocity_filter_hz = 600.0"), "'gains.velocity_filter_hz'"),
    ("range too short", lambda t: t + "\n[joint_range_rad]\njoint1 = [1.5, 2.0]\njoint2 = [0.2, 1.7]\njoint3 = [0.2, 1.6]\njoint4 = [1.5, 2.9]\n", "'speeds_rad_s'"),
    ("range missing a joint", lambda t: t + "\n[joint_range_rad]\njoint1 = [1.5, 2.9]\n", "'joint_range_rad.joint2'"),
    ("not TOML", lambda t: t + "\nthis is = = not toml\n", "not valid TOML"),
]


@pytest.mark.parametrize("name, edit, key", BAD, ids=[b[0] for b in BAD])
def test_bad_protocol_refused_exit_2_one_line(tmp_path, run_cli, name, edit, key):
    path = _write(tmp_path, edit(SHORT))
    data = tmp_path / "data"
    res = run_cli("--data-dir", data, "--reports-dir", tmp_path / "rep", "identify-friction", "--protocol", path, "--yes")
    assert res.exit_code == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert str(path) in lines[0] and key in lines[0], lines[0]
    assert "Traceback" not in res.stderr
    assert not (data / "runs").exists()  # refused before anything ran


def test_missing_protocol_file(tmp_path, run_cli):
    res = run_cli("--data-dir", tmp_path, "identify-friction", "--protocol", tmp_path / "nope.toml")
    assert res.exit_code == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "nope.toml" in res.stderr


def test_default_protocol_ranges_come_from_the_workspace(munin_device):
    proto = pf.load_protocol(DEFAULT, munin_device)
    assert proto.range_source == "device workspace"
    rng = pf.workspace_joint_ranges(munin_device)
    # the IK over the workspace box: joints 1 and 4 around 85..170 deg, 2 and 3 around 10..98 deg
    assert np.degrees(rng[0]) == pytest.approx([84.6, 169.6], abs=1.0)
    assert np.degrees(rng[1]) == pytest.approx([8.2, 98.1], abs=1.0)


# ------------------------------------------------------------------------ synthetic analysis
def _friction(j, v):
    """A synthetic truth: torque to overcome (sign of v), per joint."""
    Fc = 0.012 + 0.002 * j
    Fc = Fc if v > 0 else 0.95 * Fc
    return math.copysign(Fc * (1 + 0.5 * math.exp(-((v / 0.15) ** 2))), v) + 0.004 * v


def _synthetic_logs(proto, plan, noise_Nm=0.0, seed=0):
    """Logs with perfect tracking: q = reference, i = friction(qdot_ref) / (gear kt) + noise."""
    rng = np.random.default_rng(seed)
    out = []
    ts = proto.sample_time_s
    for s in plan.sessions:
        q_ref, qd_ref = s.reference.sample(ts, s.n_samples)
        cols = {"t_s": np.arange(s.n_samples) * ts}
        for j in range(1, 5):
            tau = np.array([_friction(j, v) if v != 0 else 0.0 for v in qd_ref[:, j - 1]])
            tau = tau + rng.normal(0.0, noise_Nm, tau.size)
            cols[f"q{j}_rad"] = q_ref[:, j - 1]
            cols[f"i{j}_A"] = tau / proto.torque_per_amp
            cols[f"tau_fric_true{j}_Nm"] = -tau
        out.append((s, pd.DataFrame(cols)))
    return out


def test_analysis_recovers_synthetic_friction_and_drops_by_the_criterion(tmp_path, munin_device):
    proto = pf.load_protocol(_write(tmp_path, SHORT), munin_device)
    plan = pf.plan(proto, seed=4)
    res = pf.analyze(_synthetic_logs(proto, plan, noise_Nm=2e-3, seed=1), proto)
    t = res.table
    assert len(t) == 4 * 2 * len(proto.speeds_rad_s)
    J = pf.decoupled_joint_inertia(munin_device)
    ts = munin_device.sample_time
    window = round((proto.constant_velocity_s - proto.discard_s) / ts)
    for _, r in t.iterrows():
        j, v = int(r.joint), float(r.velocity_rad_s)
        # white noise 2 mN m per sample: the mean over 3 runs x 300 samples is within 5 sigma
        assert r.torque_Nm == pytest.approx(_friction(j, v), abs=5 * 2e-3 / math.sqrt(3 * window))
        assert r.spread_Nm > 0 and r.n_runs == 3
        assert r.true_torque_Nm == pytest.approx(r.torque_Nm, abs=1e-12)  # truth sign convention
    # the criterion, computed independently from the synthetic truth
    for j in range(1, 5):
        for sign in (1, -1):
            level = max(abs(_friction(j, sign * v)) for v in proto.speeds_rad_s)
            thr = level * ts / J[j - 1]
            expect = {sign * v for v in proto.speeds_rad_s if v < thr}
            got = set(t[(t.joint == j) & (np.sign(t.velocity_rad_s) == sign) & ~t.kept].velocity_rad_s)
            assert got == expect, (j, sign, thr)
            # the level is a measured mean, so it carries the mean's noise bound
            tol = 5 * 2e-3 / math.sqrt(3 * window) * ts / J[j - 1]
            assert res.criterion[f"joint{j}"]["pos" if sign > 0 else "neg"]["threshold_rad_s"] == pytest.approx(thr, abs=tol)
    # the lookup holds the kept means
    kept = t[t.kept]
    for _, r in kept.iterrows():
        assert res.lookup.torque_joint(int(r.joint) - 1, r.velocity_rad_s) == pytest.approx(r.torque_Nm, abs=1e-15)
    # the fit lands near the synthetic parameters (its CI calibration is tested below)
    f = res.fits[3]["+"]
    assert f["ok"]
    for name, true in (("coulomb_Nm", 0.018), ("static_Nm", 0.027), ("stribeck_speed_rad_s", 0.15), ("viscous_Nm_s_per_rad", 0.004)):
        lo, hi = f[name + "_ci95"]
        assert abs(f[name] - true) <= 1.5 * (hi - lo), (name, lo, true, hi)
        assert hi - lo < 0.5 * true  # and the interval is informative


def test_fit_confidence_intervals_cover_the_truth_about_95_percent():
    rng = np.random.default_rng(11)
    speeds = np.repeat([0.075, 0.1, 0.13, 0.17, 0.22, 0.28, 0.35, 0.45, 0.6, 0.8, 1.05, 1.4, 1.8], 3)
    true = {"coulomb_Nm": 0.015, "static_Nm": 0.0225, "stribeck_speed_rad_s": 0.15, "viscous_Nm_s_per_rad": 0.004}
    clean = pf.stribeck_magnitude(speeds, *true.values())
    hits = {k: 0 for k in true}
    n = 200
    for _ in range(n):
        f = pf.fit_direction(speeds, clean + rng.normal(0, 1e-4, speeds.size))
        assert f["ok"]
        for k, v in true.items():
            lo, hi = f[k + "_ci95"]
            hits[k] += lo <= v <= hi
    for k, h in hits.items():
        # binomial(200, 0.95): 0.90..0.99 holds with probability > 0.999
        assert 0.90 <= h / n <= 0.99, (k, h / n)


def test_a_fit_without_a_stribeck_peak_does_not_claim_its_speed():
    """Coulomb + viscous only (static = Coulomb, as on a profile without a Stribeck peak): the
    Stribeck speed moves nothing, so it has no interval (it was [-13.2, 13.4] rad/s on the
    ideal profile's fit), and every interval stays inside the parameters' bounds."""
    rng = np.random.default_rng(3)
    speeds = np.repeat([0.075, 0.1, 0.13, 0.17, 0.22, 0.28, 0.35, 0.45, 0.6, 0.8, 1.05, 1.4, 1.8], 3)
    f = pf.fit_direction(speeds, 0.015 + 0.004 * speeds + rng.normal(0, 1e-4, speeds.size))
    assert f["ok"] and "not identified" in f["note"], f
    assert all(math.isnan(v) for v in f["stribeck_speed_rad_s_ci95"]), f
    for name, lo_b, hi_b in zip(pf.FIT_PARAMS, pf.FIT_LOWER, pf.FIT_UPPER):
        lo, hi = f[name + "_ci95"]
        assert math.isnan(lo) or lo_b <= lo <= f[name] <= hi <= hi_b, (name, lo, f[name], hi)
    lo, hi = f["coulomb_Nm_ci95"]
    assert lo <= 0.015 <= hi + 1e-4  # the Coulomb level is still measured


def test_analysis_refuses_a_short_log(tmp_path, munin_device):
    proto = pf.load_protocol(_write(tmp_path, SHORT), munin_device)
    plan = pf.plan(proto)
    logs = _synthetic_logs(proto, plan)
    s, df = logs[1]
    logs[1] = (s, df.iloc[: len(df) // 2])
    with pytest.raises(InputError, match="run ended early"):
        pf.analyze(logs, proto)


def test_analysis_tolerates_missing_ticks_like_a_hardware_log(tmp_path, munin_device):
    # a UDP log misses ticks (lost or stale states, late releases under load): the window means
    # come from the samples present as long as they cover the window (coverage.RULE); the
    # table records the missing fraction and the longest gap per window
    proto = pf.load_protocol(_write(tmp_path, SHORT), munin_device)
    plan = pf.plan(proto)
    logs = _synthetic_logs(proto, plan)
    full = pf.analyze(logs, proto)
    assert (full.table["missing_fraction"] == 0).all() and (full.table["max_gap_s"] == 0).all()
    rng = np.random.default_rng(3)
    gappy = []
    for s, df in logs:
        # 20 % of the ticks lost at random: far beyond the old 5 % limit, still an unbiased mean
        drop = rng.choice(np.arange(1, len(df) - 1), size=len(df) // 5, replace=False)
        gappy.append((s, df.drop(df.index[drop])))
    res = pf.analyze(gappy, proto)
    a, b = full.table.set_index(["joint", "velocity_rad_s"]), res.table.set_index(["joint", "velocity_rad_s"])
    np.testing.assert_allclose(b["torque_Nm"], a["torque_Nm"], rtol=0.02, atol=2e-4)
    assert ((b["missing_fraction"] > 0.1) & (b["missing_fraction"] < 0.3)).all()
    assert (b["max_gap_s"] > 0).all()

    # a stall: one contiguous stretch of more than a quarter of a window missing is refused
    seg = plan.sessions[0].segments[0]
    s, df = logs[0]
    k = np.rint((df["t_s"].to_numpy() - df["t_s"].iloc[0]) / proto.sample_time_s)
    width = seg.k_end - seg.k_window
    stall = (k >= seg.k_window + 10) & (k < seg.k_window + 10 + width // 4 + 1)
    bad = list(logs)
    bad[0] = (s, df[~stall])
    with pytest.raises(InputError, match=r"consecutive ticks .* missing, at most"):
        pf.analyze(bad, proto)
    # exactly a quarter missing in one stretch is still accepted (the boundary of the rule)
    stall = (k >= seg.k_window + 10) & (k < seg.k_window + 10 + width // 4)
    ok = list(logs)
    ok[0] = (s, df[~stall])
    pf.analyze(ok, proto)

    # too few samples, however spread: 60 % of the ticks lost at random
    s, df = logs[0]
    drop = rng.choice(np.arange(1, len(df) - 1), size=int(0.6 * len(df)), replace=False)
    bad = list(logs)
    bad[0] = (s, df.drop(df.index[drop]))
    with pytest.raises(InputError, match="samples, at least"):
        pf.analyze(bad, proto)


def _stored(offsets_Nm, noise_Nm=1e-4, runs=3, seed=0):
    """Rows and per-run points of a 4-joint table: the friction law plus per-run noise."""
    rng = np.random.default_rng(seed)
    rows, pts = [], []
    for j in range(1, 5):
        for v in (-1.5, -0.6, -0.2, -0.1, -0.02, 0.02, 0.1, 0.2, 0.6, 1.5):
            tau = _friction(j, v) + math.copysign(offsets_Nm.get(j, 0.0), v)
            runs_tau = tau + noise_Nm * rng.standard_normal(runs)
            rows.append({"joint": j, "velocity_rad_s": v, "torque_Nm": float(runs_tau.mean()), "spread_Nm": float(runs_tau.std(ddof=1)),
                         "kept": abs(v) > 0.05})
            pts += [{"run": r + 1, "joint": j, "velocity_rad_s": v, "torque_Nm": float(x)} for r, x in enumerate(runs_tau)]
    return pd.DataFrame(rows), pd.DataFrame(pts)


def test_compare_flags_exactly_the_changed_joint():
    a = _stored({}, seed=1)
    b = _stored({3: 0.004}, seed=2)
    cmp = pf.compare(*a, *b)
    assert [c["changed"] for c in cmp["joints"]] == [False, False, True, False]
    c3 = cmp["joints"][2]
    assert abs(c3["max_difference_Nm"]) == pytest.approx(0.004, abs=5e-4)
    lo, hi = c3["ci95_at_max_Nm"]
    assert lo <= c3["max_difference_Nm"] <= hi  # signed like its confidence interval
    assert c3["n_flagged"] == c3["n_velocities"] == 8  # the dropped near-zero rows are not compared


def test_compare_needs_both_significance_and_the_floor():
    # 1.5 mN m with a tiny spread: significant, below the 2 mN m floor
    assert not any(c["changed"] for c in pf.compare(*_stored({}, seed=1), *_stored({2: 0.0015}, seed=2))["joints"])
    # 3 mN m above the floor but lost in a 4 mN m run-to-run spread (3 runs): not significant
    assert not any(c["changed"] for c in pf.compare(*_stored({}, 4e-3, seed=1), *_stored({2: 0.003}, 4e-3, seed=2))["joints"])
    # the same 3 mN m with a small spread is a change
    assert [c["changed"] for c in pf.compare(*_stored({}, seed=1), *_stored({2: 0.003}, seed=2))["joints"]] == [False, True, False, False]



def test_compare_says_which_way_the_friction_changed():
    # joint 3 gets 4 mN m MORE friction in both directions: at the negative velocities the signed
    # B - A is negative, which read as a decrease where the summary printed only B - A
    cmp = pf.compare(*_stored({}, seed=1), *_stored({3: 0.004}, seed=2))
    for c in cmp["joints"]:
        assert c["compared"]
        d, v, mag = c["max_difference_Nm"], c["max_difference_at_rad_s"], c["magnitude_change_at_max_Nm"]
        assert mag == pytest.approx(d if v > 0 else -d)
    c3 = cmp["joints"][2]
    assert c3["magnitude_change_at_max_Nm"] == pytest.approx(0.004, abs=5e-4)
    # less friction in B: negative, whatever the velocity's sign
    c3 = pf.compare(*_stored({3: 0.004}, seed=1), *_stored({}, seed=2))["joints"][2]
    assert c3["magnitude_change_at_max_Nm"] == pytest.approx(-0.004, abs=5e-4)


def _save(friction_dir, offsets_Nm, seed, tag, joints=(1, 2, 3, 4), speed_scale=1.0, negative_extra_Nm=None):
    from munin_cli import friction_store

    rows, pts = _stored(offsets_Nm, seed=seed)
    for j, extra in (negative_extra_Nm or {}).items():  # more friction at the negative velocities: a more negative torque
        for df in (rows, pts):
            df.loc[(df.joint == j) & (df.velocity_rad_s < 0), "torque_Nm"] -= extra
    rows, pts = rows[rows.joint.isin(joints)].copy(), pts[pts.joint.isin(joints)].copy()
    rows["velocity_rad_s"] *= speed_scale
    pts["velocity_rad_s"] *= speed_scale
    return friction_store.save_table(friction_dir, rows, {"joints": list(joints), "n_runs": 3}, points=pts, tag=tag)


def test_compare_cli_says_more_friction_at_negative_velocities(tmp_path, run_cli):
    a = _save(tmp_path / "d" / "friction", {}, 1, "a")
    # joint 3: 4 mN m more friction, 7 mN m at the negative velocities, where B - A is -7 mN m
    b = _save(tmp_path / "d" / "friction", {3: 0.004}, 2, "b", negative_extra_Nm={3: 0.003})
    base = ("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r")
    r = run_cli(*base, "friction", "compare", a.id, b.id)
    assert r.exit_code == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith("joint 3:"))
    assert "CHANGED" in line and "largest B-A -7." in line and "friction 7." in line and "mN m higher in B" in line, line
    assert "lower in B" not in r.stdout  # (said of changed joints only)
    report = Path(next(ln for ln in r.stdout.splitlines() if ln.startswith("report: "))[len("report: "):]).read_text()
    assert "| friction in B |" in report and "(higher)" in report
    r = run_cli(*base, "friction", "compare", a.id, b.id, "--json")
    j3 = json.loads(r.stdout)["joints"][2]
    assert j3["compared"] and j3["max_difference_Nm"] == pytest.approx(-0.007, abs=5e-4)
    assert j3["magnitude_change_at_max_Nm"] == pytest.approx(0.007, abs=5e-4)


def test_compare_refuses_tables_without_a_common_velocity(tmp_path, run_cli):
    # other speeds in B: no velocity both kept; this printed 'unchanged' with nan for every joint, exit 0
    a = _save(tmp_path / "d" / "friction", {}, 1, "a")
    b = _save(tmp_path / "d" / "friction", {}, 2, "b", speed_scale=1.1)
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "friction", "compare", a.id, b.id)
    assert r.exit_code == 2, r.stdout
    assert r.stderr.startswith("munin: error: ") and len(r.stderr.strip().splitlines()) == 1
    assert a.id in r.stderr and b.id in r.stderr and "speeds_rad_s" in r.stderr
    assert "unchanged" not in r.stdout and "Traceback" not in r.stderr


def test_activating_a_table_of_some_joints_warns_which_lose_compensation(tmp_path, run_cli):
    fdir = tmp_path / "d" / "friction"
    part = _save(fdir, {}, 1, "j2", joints=(2,))
    full = _save(fdir, {}, 1, "all")
    r = run_cli("--data-dir", tmp_path / "d", "friction", "activate", part.id)
    assert r.exit_code == 0
    assert r.stderr.startswith("munin: warning: ") and len(r.stderr.strip().splitlines()) == 1
    assert "joints 1, 3, 4 no friction compensation" in r.stderr, r.stderr
    r = run_cli("--data-dir", tmp_path / "d", "friction", "activate", full.id)
    assert r.exit_code == 0 and r.stderr == ""


def test_too_slow_speeds_name_the_protocol_file_and_key(tmp_path, munin_device):
    # every speed below the near-zero threshold (about 0.04 rad/s): the error said only 'the
    # protocol needs faster speeds', naming neither the file nor the key
    path = _write(tmp_path, SHORT.replace("speeds_rad_s = [0.015, 0.03, 0.075, 0.13, 0.22, 0.35, 0.6, 1.0, 1.6]",
                                          "speeds_rad_s = [0.01, 0.02, 0.03]"))
    proto = pf.load_protocol(path, munin_device)
    plan = pf.plan(proto, seed=0)
    with pytest.raises(InputError) as exc:
        pf.analyze(_synthetic_logs(proto, plan), proto)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: key 'speeds_rad_s': joint 1 ") and "threshold" in msg and "[0.01, 0.02, 0.03]" in msg


def test_docs_describe_the_compare_rule_the_code_uses():
    # docs/friction.md described a 3-sigma rule, |B - A| > 3 sqrt(sA^2 + sB^2); the code uses
    # Welch's t-test with Holm's correction and the floor
    text = (REPO_ROOT / "docs" / "friction.md").read_text(encoding="utf-8")
    assert "3 sqrt" not in text
    assert "Welch" in text and "Holm" in text and f"{pf.COMPARE_FLOOR_NM * 1e3:g} mN m" in text


def test_campaign_report_does_not_count_a_joint_without_common_velocities_as_unchanged(tmp_path):
    from munin_cli.report.campaign import _friction_compare

    fdir = tmp_path / "friction"
    a = _save(fdir, {}, 1, "a")
    b = _save(fdir, {}, 2, "b", speed_scale=1.1)
    df, note = _friction_compare(fdir, b.id, a.id)
    assert df.empty and "not compared" in note  # (it gave four 'changed = False' rows: counted as compared, unchanged)
    c = _save(fdir, {}, 2, "c")
    df, _ = _friction_compare(fdir, c.id, a.id)
    assert list(df.joint) == [1, 2, 3, 4] and not df.changed.any()
