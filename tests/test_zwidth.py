"""The Z-width explorer: predicted boundary, simulated verdicts, the limits file and the guard."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from munin_cli.protocols import zwidth as zw


@pytest.fixture(scope="module")
def masses(munin_device):
    m = zw.axis_masses(munin_device, 1)
    return [float(m.min()), float(m.max())]


def _designs(munin_device):
    from munin_cli.control.observer import design_observer

    return {"thesis": design_observer(munin_device.sample_time), "fast": design_observer(munin_device.sample_time, xy_hz=40.0, theta_hz=20.0)}


def test_workspace_masses_span_the_known_range(masses):
    # device notes: M_xx over the box 0.18-0.27 kg
    assert 0.17 < masses[0] < 0.20 and 0.25 < masses[1] < 0.28


@pytest.mark.parametrize("name", ["thesis", "fast"])
def test_predicted_verdicts_far_inside_and_outside(munin_device, masses, name):
    d = _designs(munin_device)[name]
    phi = math.radians(60)
    for md in (0.2, 1.0, 6.0):
        r = zw.predicted_radius(d, 1, md, phi, masses, n_scan=80)
        assert 2.0 < r < 20.0, (name, md, r)
        for scale, stable in ((0.3, True), (1.5, False)):
            kp, kd = zw.gains(1, md, phi, scale * r)
            assert zw.predicted_stable(d, 1, md, kp, kd, masses) is stable, (name, md, scale)
    # an undamped spring (KDd = 0) is never predicted stable: the estimate's lag feeds energy in
    kp, kd = zw.gains(1, 1.0, 0.0, 0.5)
    assert not zw.predicted_stable(d, 1, 1.0, kp, kd, masses)


def test_simulated_verdicts_far_inside_and_outside_for_two_designs(munin_device, masses, tmp_path):
    # closed-loop simulations on realistic agree with the prediction far from the boundary,
    # for the thesis design and a faster observer (an observer file)
    from munin_cli.control import observer_store
    from munin_cli.engine import summarize_plans
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields

    obs = tmp_path / "observers"
    observer_store.save(obs, _designs(munin_device)["fast"].__class__(**{**_designs(munin_device)["fast"].__dict__, "name": "fast"}),
                        activate=False, device=munin_device)
    plans, expect = [], []
    phi = math.radians(72)
    for name, obs_name in (("thesis", ""), ("fast", "fast")):
        d = _designs(munin_device)[name]
        base = RunPlan(protocol="zwidth", name="z", device=DevicePlan(**device_plan_fields(munin_device), profile="realistic", seed=1),
                       controller=AdmittancePlan(md=(1.0, 1.0, 1.0)), duration_s=1.0, observer=obs_name)
        r = zw.predicted_radius(d, 1, 1.0, phi, masses, n_scan=80)
        for scale, stable in ((0.3, True), (1.6, False)):
            kp, kd = zw.gains(1, 1.0, phi, scale * r)
            plans.append(zw.point_plan(base, 1, 1.0, kp, kd, ray=0, step=0, r=scale * r, phi_rad=phi))
            expect.append((name, scale, stable))
    out = summarize_plans(plans, tmp_path, zw.verdict)
    got = [(n, s, o["stable"]) for (n, s, _), o in zip(expect, out)]
    print("\n", [(n, s, o["stable"], round(o["growth"], 3), round(o["v_late_rms"], 5)) for (n, s, _), o in zip(expect, out)])
    assert got == expect


def test_explorer_map_limits_file_and_guard(run_cli, tmp_path, monkeypatch):
    """A small map from the command line; the active limits file then refuses on hardware a
    point the thesis box allows (no damping: KDd = 0 at half the box's stiffness), and lets a
    damped point through. Its progress goes to stderr as plain lines when stderr is not a
    terminal (it said nothing there before)."""
    import json

    from munin_cli import progress

    monkeypatch.setattr(progress, "DELAY_S", 0.0)  # a small map is over before the 2 s of a real one
    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "explore-limits", "--md", "0.2,1", "--rays", "4", "--steps", "3",
                "--workers", "1", "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["runs"] == 2 * 4 * 3 and (tmp_path / "r").exists()
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("munin: explore-limits:")]
    assert any("simulating:" in ln and "/24 runs" in ln for ln in lines) and lines[-1].startswith("munin: explore-limits: done in"), r.stderr
    from munin_cli import limits_store

    lim = limits_store.load_active(d / "limits")
    assert lim["axis"] == "x" and lim["md_kg"] == [0.2, 1.0] and len(lim["r_allowed"][0]) == 4
    # --json: the map's id and its file, one key each (as the hardware stepping's output)
    assert out["limits"] == lim["limits_id"] and out["limits_file"] == str(d / "limits" / f"{lim['limits_id']}.toml")
    from munin_cli.control.limits import THESIS_LIMITS, ControlLimits, violations

    box = ControlLimits(**THESIS_LIMITS)
    md, kd, kp = (6.39e-5, 0.5, 0.5), (0.0023, 0.0, 11.3), (0.085, 0.5 * 0.5 * 15790.0, 640.0)
    assert violations(box, md, kd, kp) == []  # inside the thesis' box
    args = ("--data-dir", d, "--reports-dir", tmp_path / "r", "run-admittance", "--md", ",".join(map(str, md)), "--kd",
            ",".join(map(str, kd)), "--kp", ",".join(map(str, kp)), "--duration", "0.05", "--no-report")
    r = run_cli(*args, "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2 and "outside the simulated stable region" in r.stderr and "--force" in r.stderr, r.stderr
    damped = ("--data-dir", d, "--reports-dir", tmp_path / "r", "run-admittance", "--md", "6.39e-5,0.5,0.5", "--kd", "0.0023,60,11.3",
              "--kp", "0.085,2000,640", "--duration", "0.05", "--no-report")
    r = run_cli(*damped)
    assert r.exit_code == 0 and "outside the simulated" not in r.stderr, r.stderr
    # Md outside the measured masses: refused on hardware
    r = run_cli("--data-dir", d, "run-admittance", "--md", "6.39e-5,3,0.5", "--kd", "0.0023,60,11.3", "--kp", "0.085,2000,640",
                "--duration", "0.05", "--no-report", "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2 and "outside the mapped range" in r.stderr


def test_stepping_the_stable_range_on_the_emulator(munin_device, tmp_path):
    """The hardware path on loopback: the active map's points along a ray, from the inside out
    at a reduced current limit, each a short logged session; a point beyond the boundary
    (here a pure-damping ray pushed to 1.6 x the simulated map: a buzz) is stopped by the
    oscillation detector and the ray goes no further."""
    import json
    import subprocess
    import sys

    from munin_cli import limits_store
    from test_udp_emulator import _emulator, _home_record, relaxed_device_file

    from munin_cli.logs import read_meta

    ldir = tmp_path / "limits"
    # a map of one mass and one ray (pure damping, 90 deg): allowed radius 24 (Md^-1 KDd 6000 1/s,
    # beyond the ~1900 1/s boundary) so that its last points must stop
    # beside it a ray with no simulated stable radius (0): its points were all the zero-gain point,
    # stepped 4 times and marked stable; it is not stepped now, one row says so, not judged
    limits_store.save(ldir, {"axis": "x", "md_kg": [1.0], "phi_deg": [0.0, 90.0], "r_allowed": [[0.0, 24.0]], "kp_ref": 15790.0,
                             "kd_ref": 250.0})
    relaxed_device_file(tmp_path)
    emu = _emulator(munin_device, seed=31, profile="realistic")  # its current noise excites an unstable loop
    try:
        _home_record(tmp_path, emu)
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "--reports-dir", str(tmp_path / "r"), "explore-limits",
               "--device", emu.url, "--md", "1", "--yes", "--hold-s", "1.0", "--current-limit", "2.0", "--json"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    finally:
        emu.stop()
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert Path(out["limits_file"]).is_file() and Path(out["limits_file"]).stem == out["limits"]
    import pandas as pd

    pts = pd.read_csv(f"{out['report']}/hardware_points.csv")
    print("\n", pts[["fraction", "r", "kdd", "end_reason"]].to_string())
    zero = pts[pts.ray == 0]
    assert len(zero) == 1 and zero.end_reason.iloc[0] == "not_stepped" and zero.stable.isna().all(), pts
    assert zero.run_id.isna().all() and out["not_stepped"] == ["Md 1 kg ray 0 deg"]
    assert "Not stepped, no simulated stable radius" in Path(out["report"], "report.md").read_text()
    pts = pts[pts.ray == 1]
    assert out["runs"] == len(pts) == len(list((tmp_path / "runs").iterdir()))  # no run of the zero ray
    assert list(pts.fraction) == sorted(pts.fraction)  # from the inside outwards
    assert pts.stable.iloc[0] and pts.end_reason.iloc[0] == "completed"  # 0.25 x 24 = 6 (1500 1/s): inside
    assert (pts.end_reason == "oscillation").any() and pts.end_reason.iloc[-1] == "oscillation"  # stopped, and no further
    from munin_cli.logs import read_run

    for rid in pts.run_id:
        meta = read_meta(tmp_path / "runs" / rid)
        assert meta["plan"]["controller"]["current_limit_A"] == 2.0 and meta["plan"]["device"]["backend"] == "udp"
        # the spring is referenced to where the handle is when the point starts (the first
        # measured pose; the dither is 0 at the start), as in the simulated verdict: no step
        assert list(meta["plan"]["controller"]["p_ref"]) == []
        s = read_run(tmp_path / "runs" / rid)[1]
        for c in ("theta_rad", "x_m", "y_m"):
            assert abs(s[f"p_ref_{c}"].iloc[0] - s[f"p_hat_{c}"].iloc[0]) < 1e-9, (rid, c)


def test_hardware_stepping_refuses_a_device_not_homed_before_any_run(tmp_path, munin_device):
    """explore-limits on hardware checks the homing first, as every hardware run: it asked
    only for the confirmation, and the device client refused the enable inside the first
    point's run, after its run folder was made."""
    import subprocess
    import sys

    from munin_cli import limits_store
    from test_udp_emulator import _emulator, relaxed_device_file

    limits_store.save(tmp_path / "limits", {"axis": "x", "md_kg": [1.0], "phi_deg": [90.0], "r_allowed": [[8.0]],
                                            "kp_ref": 15790.0, "kd_ref": 250.0})
    relaxed_device_file(tmp_path)
    emu = _emulator(munin_device, seed=32)
    try:  # no homing record
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "--reports-dir", str(tmp_path / "r"), "explore-limits",
               "--device", emu.url, "--md", "1", "--yes", "--hold-s", "0.5"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    finally:
        emu.stop()
    last = p.stderr.strip().splitlines()[-1]
    assert p.returncode == 1 and last.startswith(f"munin: error: {emu.url} is not homed"), p.stderr
    assert "nothing was run or logged" in last and "operator:" not in p.stderr, p.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_hardware_stepping_stops_at_an_estop_and_does_not_judge_that_point(tmp_path, munin_device):
    """An e-stop (or a link fault, the watchdog) while a point is stepped says nothing about its
    gains: the stepping ends there (exit 1, one line naming the stop and where the points are),
    the point is not judged (stable empty), no later point is enabled. (It went on to the next
    rays, each refused, exited 0 and reported every such point as unstable.)"""
    import subprocess
    import sys

    import pandas as pd

    from munin_cli import limits_store
    from munin_cli.device.emulator import Faults
    from test_udp_emulator import _emulator, _home_record, relaxed_device_file

    ldir = tmp_path / "limits"
    limits_store.save(ldir, {"axis": "x", "md_kg": [1.0], "phi_deg": [45.0, 90.0], "r_allowed": [[4.0, 4.0]], "kp_ref": 15790.0,
                             "kd_ref": 250.0})
    relaxed_device_file(tmp_path)
    emu = _emulator(munin_device, seed=32, faults=Faults(estop_at_s=0.4))
    try:
        _home_record(tmp_path, emu)
        cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path), "--reports-dir", str(tmp_path / "r"), "explore-limits",
               "--device", emu.url, "--md", "1", "--yes", "--hold-s", "1.0"]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    finally:
        emu.stop()
    assert p.returncode == 1, (p.returncode, p.stderr)
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("munin: error: explore-limits on hardware stopped: estop at Md 1 kg, ray 45 deg"), p.stderr
    (csv,) = (tmp_path / "r").glob("*/hardware_points.csv")
    pts = pd.read_csv(csv)
    assert len(pts) == 1 and pts.end_reason.iloc[0] == "estop" and pd.isna(pts.stable.iloc[0]), pts


@pytest.mark.parametrize("estimator,law", [("thesis", "thesis"), ("kalman", "virtual"), ("momentum", "virtual")])
def test_loop_is_affine_in_the_gains_and_the_fast_radius_equals_the_direct_one(munin_device, masses, estimator, law):
    # predicted_radius evaluates A0 + KPd A_kp + KDd A_kd; it must be the loop built directly
    # at those gains (any design: the prediction follows the design, not the thesis loop), and
    # the boundary found with it the one found with the direct loops
    from munin_cli.control.designs import make_design
    from munin_cli.control.predict import design_loop

    d = make_design(munin_device, estimator=estimator, law=law)
    rng = np.random.default_rng(3)
    for md in (0.2, 1.0, 6.0):
        m = float(masses[0])
        A0, A_kp, A_kd = zw.loop_parts(d, 1, md, m)
        for _ in range(4):
            r, phi = rng.uniform(0.0, zw.R_MAX), rng.uniform(0.0, math.pi / 2)
            kp, kd = zw.gains(1, md, phi, r)
            direct = design_loop(d, 1, m=m, md=md, kp=kp, kd=kd).A
            assert np.max(np.abs(A0 + kp * A_kp + kd * A_kd - direct)) <= 1e-9 * max(1.0, np.max(np.abs(direct)))
    phi = math.radians(60)
    r = zw.predicted_radius(d, 1, 1.0, phi, masses, n_scan=80)

    def direct_ok(rr):
        kp, kd = zw.gains(1, 1.0, phi, rr)
        return zw.predicted_stable(d, 1, 1.0, kp, kd, masses)

    assert 0.0 < r < zw.R_MAX
    assert direct_ok(r * (1 - 1e-4)) and not direct_ok(r * (1 + 1e-4))


def test_hardware_gains_beyond_the_box_but_inside_the_map_are_warned_about():
    """The map is a simulation: on hardware, gains it allows beyond the device file's box (the
    thesis' measured limits) run, with a warning saying so (they ran silently)."""
    from munin_cli.control.limits import THESIS_LIMITS, ControlLimits, enforce

    box = ControlLimits(**THESIS_LIMITS)
    zmap = {"axis": "x", "limits_id": "L1", "md_kg": [1.0, 6.0], "phi_deg": [0.0, 45.0, 90.0], "r_allowed": [[10.0] * 3, [10.0] * 3],
            "kp_ref": 15790.0, "kd_ref": 250.0}
    md, kd, kp = (6.39e-5, 1.0, 0.2), (0.0023, 400.0, 11.3), (0.085, 3 * 15790.0, 640.0)  # x: 3x the box's stiffness
    notes = enforce(box, md, kd, kp, hardware=True, force=False, zmap=zmap)
    assert len(notes) == 1 and "allowed by the simulated Z-width map L1" in notes[0] and "explore-limits --device" in notes[0], notes
    assert enforce(box, md, kd, kp, hardware=False, force=False, zmap=zmap) == []
    inside = (6.39e-5, 1.0, 0.2), (0.0023, 100.0, 11.3), (0.085, 10000.0, 640.0)
    assert enforce(box, *inside, hardware=True, force=False, zmap=zmap) == []


def test_the_guard_does_not_use_a_map_made_with_another_design(run_cli, tmp_path, munin_device):
    """A Z-width map holds for the design it was made with. The guard used the active map
    whatever the session's observer: a thesis-design map let a kalman + virtual session on
    hardware run with Md^-1 KDd = 1200 1/s (4.8 x the box), unforced. Now the map is not used for
    another design (one warning naming both), the device file's box is, and the hardware run is
    refused; the same design under another name keeps the map; stepping another design's map on
    hardware is refused before any point."""
    from munin_cli import limits_store
    from munin_cli.control import designs, observer_store
    from munin_cli.jobs.limits import map_design_mismatch

    d = tmp_path / "d"
    limits_store.save(d / "limits", {"axis": "x", "observer": "thesis-default", "md_kg": [1.0], "phi_deg": [0.0, 90.0],
                                     "r_allowed": [[0.1, 5.0]], "kp_ref": 15790.0, "kd_ref": 250.0})
    observer_store.save(d / "observers", designs.make_design(munin_device, estimator="kalman", law="virtual", name="kv"),
                        device=munin_device)
    gains = ("--md", "6.389e-5,1,1", "--kd", "0.0023,1200,10", "--kp", "0.085,0,100", "--duration", "0.1", "--no-report")
    r = run_cli("--data-dir", d, "run-admittance", *gains, "--device", "udp://127.0.0.1:9")
    assert r.exit_code == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert any(ln.startswith("munin: warning: the active Z-width map") and "'thesis-default'" in ln and "'kv'" in ln
               and "kalman" in ln and "the map is not used" in ln for ln in lines), r.stderr
    assert lines[-1].startswith("munin: error: --force:") and "Md^-1 KDd = 1200 above the maximum 250" in lines[-1], r.stderr
    # the thesis design under another name is the map's design
    observer_store.save(d / "observers", designs.make_design(munin_device, name="plain"), device=munin_device, activate=False)
    zmap = limits_store.load_active(d / "limits")
    assert map_design_mismatch(zmap, "plain", d, munin_device.sample_time) is None
    assert map_design_mismatch(zmap, "", d, munin_device.sample_time) is None
    assert "another design" in map_design_mismatch(zmap, "kv", d, munin_device.sample_time)
    r = run_cli("--data-dir", d, "explore-limits", "--md", "1", "--device", "udp://127.0.0.1:9", "--yes")
    assert r.exit_code == 2 and r.stderr.strip().splitlines()[-1].startswith("munin: error: --design: the active Z-width map"), r.stderr
    assert not (d / "runs").exists()


@pytest.mark.parametrize("edit, key", [
    (lambda t: t.replace('axis = "x"\n', ""), "axis"),
    (lambda t: t.replace("r_allowed = [[0.1, 5.0]]", "r_allowed = [[0.1]]"), "r_allowed"),
    (lambda t: t.replace("md_kg = [1.0]", "md_kg = [-1.0]"), "md_kg"),
    (lambda t: t.replace("phi_deg = [0.0, 90.0]", "phi_deg = [90.0, 0.0]"), "phi_deg"),
    (lambda t: t.replace("kd_ref = 250.0", 'kd_ref = "x"'), "kd_ref"),
])
def test_a_damaged_limits_file_is_one_line_naming_the_file_and_key(run_cli, tmp_path, edit, key):
    """The guard read the active limits file unchecked: a missing key was a KeyError traceback,
    a short r_allowed row an IndexError."""
    from munin_cli import limits_store

    d = tmp_path / "d"
    path = limits_store.save(d / "limits", {"axis": "x", "md_kg": [1.0], "phi_deg": [0.0, 90.0], "r_allowed": [[0.1, 5.0]],
                                            "kp_ref": 15790.0, "kd_ref": 250.0})
    path.write_text(edit(path.read_text()))
    r = run_cli("--data-dir", d, "run-admittance", "--md", "6.389e-5,1,1", "--kd", "0.0023,100,10", "--kp", "0.085,0,100",
                "--duration", "0.05", "--no-report")
    assert r.exit_code == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert r.stderr.startswith(f"munin: error: {path}: key '{key}':"), r.stderr


@pytest.mark.parametrize("args, expected", [
    (("--steps", "0"), "munin: error: --steps: expected 1..20 bisection steps per ray, got 0"),
    (("--rays", "1"), "munin: error: --rays: expected 2..360 rays, got 1"),
    (("--seed", "-1"), "munin: error: --seed: expected an integer >= 0, got -1"),
    (("--seeds", "0"), "munin: error: --seeds: expected an integer 1..50 (simulated runs per point), got 0"),
    (("--seeds", "51"), "munin: error: --seeds: expected an integer 1..50 (simulated runs per point), got 51"),
    (("--md", "1,1"), "munin: error: --md: expected distinct desired masses, got [1.0, 1.0]"),
])
def test_explore_limits_names_the_option_that_is_wrong(run_cli, tmp_path, args, expected):
    """--steps 0 was reported as '--rays: ... got 2 and 0'; --seed -1 as 'seed: ...' after the
    whole prediction; --md 1,1 mapped the mass twice and wrote a limits file with it twice."""
    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "explore-limits", "--md", "1", "--rays", "2", "--steps", "1",
                "--workers", "1", *args)
    assert r.exit_code == 2 and r.stderr.strip().splitlines()[-1] == expected, r.stderr
    assert not (d / "limits").exists() and not (tmp_path / "r").exists()


def test_explore_limits_design_by_name(run_cli, tmp_path):
    """--design names an observer: a missing one is one line naming the option (it named only
    the file, from the store); thesis-default is the thesis' design, as compare-designs takes it."""
    import json

    base = ("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "explore-limits", "--md", "1", "--rays", "2", "--steps", "1")
    r = run_cli(*base, "--design", "nope")
    assert r.exit_code == 2 and r.stderr.startswith("munin: error: --design: no observer 'nope' in "), r.stderr
    r = run_cli(*base, "--design", "thesis-default", "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["observer"].startswith("thesis defaults") and out["runs"] >= 2, out


def test_explore_limits_hardware_options_on_the_simulator(run_cli, tmp_path):
    """--hold-s, --current-limit and --yes step the map on hardware: given on the simulator they
    were ignored in silence (now a warning naming them), and a value no device could use is
    refused wherever it is given."""
    base = ("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "explore-limits", "--md", "1", "--rays", "2", "--steps", "1")
    for args, start in ((("--hold-s", "-1"), "munin: error: --hold-s: expected seconds per point"),
                        (("--current-limit", "0"), "munin: error: --current-limit: expected a current in (0, 2.5] A"),
                        # above the device file's actuation.current_limit: the stepping's "reduced" limit was any value
                        (("--current-limit", "10"), "munin: error: --current-limit: expected a current in (0, 2.5] A")):
        r = run_cli(*base, *args)
        assert r.exit_code == 2 and r.stderr.startswith(start), r.stderr
    r = run_cli(*base, "--hold-s", "1", "--yes")
    assert r.exit_code == 0, r.stderr
    assert "munin: warning: --hold-s, --yes: go with --device udp://HOST:PORT" in r.stderr, r.stderr


def test_predicted_radius_of_a_ray_stable_only_near_the_origin(munin_device, masses):
    """Ray 1 of 24 (3.9 deg) at Md = 6 kg: the loop is stable below r = 0.060 and unstable at
    the linear scan's first point (r = 0.25); the prediction returned 0 there ("unstable from
    the origin"). It is now the first unstable radius, and the dense 4 deg ray, stable at
    every linear scan point but unstable between 0.085 and the first one, is no longer inf."""
    from munin_cli.control.observer import design_observer

    d = design_observer(munin_device.sample_time)

    def ok(md, phi, r):
        return zw.predicted_stable(d, 1, md, *zw.gains(1, md, phi, r), masses)

    for phi, expect in ((zw.ray_angles(24)[1], 0.060), (zw.ray_angles(46)[2], 0.0854)):
        r = zw.predicted_radius(d, 1, 6.0, phi, masses, n_scan=80)
        assert r == pytest.approx(expect, rel=2e-3), (phi, r)
        assert ok(6.0, phi, 0.5 * r) and ok(6.0, phi, r * (1 - 1e-4)) and not ok(6.0, phi, r * (1 + 1e-4))
    assert zw.predicted_radius(d, 1, 6.0, 0.0, masses, n_scan=80) == 0.0  # the undamped spring: unstable at R_MIN
    assert not ok(6.0, 0.0, zw.R_MIN)


def test_first_unstable_scans_from_r_min():
    scan = zw.scan_radii(80)
    assert scan[0] == zw.R_MIN and np.all(np.diff(scan) > 0) and scan[-1] == zw.R_MAX and len(scan) == 80 + 8
    assert zw.first_unstable(lambda r: r < 0.06, n_scan=80) == pytest.approx(0.06, rel=1e-5)
    assert zw.first_unstable(lambda r: not (0.085 < r < 0.2), n_scan=80) == pytest.approx(0.085, rel=1e-5)  # a pocket
    assert zw.first_unstable(lambda r: r < 7.3, n_scan=80) == pytest.approx(7.3, rel=1e-5)
    assert zw.first_unstable(lambda r: False, n_scan=80) == 0.0
    assert zw.first_unstable(lambda r: True, n_scan=80) == math.inf


def test_bracket_ends_are_simulated_or_marked():
    st = zw.RayState(1, 6.0, 0, 0.0, 0.0, *zw.initial_bracket(0.0))
    assert (st.lo, st.hi, st.lo_simulated, st.hi_simulated, st.r_stable) == (0.0, 0.25, False, False, 0.0)
    for r in (0.125, 0.1875, 0.21875):  # all stable: the upper end stays the initial bracket's, never run
        st.update(r, True)
    assert (st.lo, st.lo_simulated, st.hi, st.hi_simulated, st.r_stable) == (0.21875, True, 0.25, False, 0.21875)
    st = zw.RayState(1, 1.0, 5, 0.5, 4.0, *zw.initial_bracket(4.0))
    st.update(5.0, False)
    st.update(3.5, False)  # all unstable: the lower end (2.0) was never run, and is no stable radius
    assert (st.lo, st.lo_simulated, st.r_stable, st.hi, st.hi_simulated) == (2.0, False, 0.0, 3.5, True)


def test_verdict_push_from_friction_and_spring_at_the_start_pose(munin_device):
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields

    fb = zw.breakaway_force(munin_device, "realistic", 1)
    assert fb == pytest.approx(0.4886, abs=1e-3)  # docs/zwidth.md: 0.49 N in x (Coulomb 0.33 N)
    assert zw.push_force(munin_device, "realistic", 1) == pytest.approx(zw.PUSH_BREAKAWAY * fb)
    assert zw.push_force(munin_device, "ideal", 1) == zw.PUSH_N  # no friction: the floor
    base = RunPlan(protocol="zwidth", name="z", device=DevicePlan(**device_plan_fields(munin_device), profile="realistic", seed=0),
                   controller=AdmittancePlan(md=(1.0, 1.0, 1.0)), duration_s=1.0)
    plan = zw.point_plan(base, 1, 1.0, 2000.0, 50.0, ray=3, step=0, r=1.0, phi_rad=0.5)
    assert plan.controller.p_ref == ()  # the first measured pose, not the centre
    # a triangle: two ramps, up to the peak at the middle of PUSH_S and back to 0 at the release
    up, down = plan.device.environment.wrenches
    assert (up.kind, down.kind) == ("ramp", "ramp") and up.t_end_s == down.t_start_s == pytest.approx(zw.T_PUSH + 0.5 * zw.PUSH_S)
    assert up.t_start_s == zw.T_PUSH and down.t_end_s == pytest.approx(zw.T_PUSH + zw.PUSH_S)
    assert up.wrench[1] == pytest.approx(zw.PUSH_BREAKAWAY * fb) == -down.wrench[1] and plan.labels["push"] == pytest.approx(up.wrench[1])


def _run(o: dict, stable: bool, growth: float, end: str = "completed") -> dict:
    return {**o, "end_reason": end, "wall_s": 0.5, "stable": stable, "growth": growth, "v_late_rms": 1e-3}


def test_a_point_is_stable_only_if_every_seed_is():
    """zw.aggregate: one unstable run of three makes the point unstable, its row that run's;
    all stable: the row of the largest growth; one seed: that run's verdict unchanged."""
    o = {"r": 2.0, "ray": 1}
    runs = [_run(o, True, 0.3), _run(o, False, math.inf, "oscillation"), _run(o, False, 1.5)]
    a = zw.aggregate(runs, [0, 11, 22])
    assert a["stable"] is False and a["n_runs"] == 3 and a["n_unstable"] == 2 and a["seed"] == 11
    assert a["end_reason"] == "oscillation" and a["growth"] == math.inf and a["wall_s"] == 1.5
    assert a["run_seeds"] == "0;11;22" and a["run_stable"] == "True;False;False"
    assert a["run_end_reasons"] == "completed;oscillation;completed" and a["run_growths"] == "0.3;inf;1.5"
    a = zw.aggregate([_run(o, True, 0.3), _run(o, True, math.nan), _run(o, True, 0.7)], [0, 11, 22])
    assert a["stable"] is True and a["n_unstable"] == 0 and a["seed"] == 22 and a["growth"] == 0.7
    one = _run(o, False, 1.2)
    a = zw.aggregate([one], [5])
    assert {k: a[k] for k in one} == one and list(a)[:len(one)] == list(one) and (a["n_runs"], a["n_unstable"], a["seed"]) == (1, 1, 5)
    with pytest.raises(ValueError):
        zw.aggregate(runs, [0, 1])


def test_a_map_with_one_seed_is_the_map_of_one_run_per_point_and_with_three_seeds_every_run_must_be_stable(munin_device, tmp_path):
    """--seeds 1 (the default): every point is the verdict of today's plan with the map's seed,
    and the bisection follows those verdicts. --seeds 3: every point has three runs with the
    seeds repeated validations use (the first the map's), each the verdict of its own plan, and
    a point is stable only if all three are; on this map a point whose seed-0 run is stable is
    unstable with three seeds, and the limits file follows the aggregated verdicts."""
    from munin_cli import limits_store
    from munin_cli.commands.common import resolve_device
    from munin_cli.context import Context
    from munin_cli.engine import summarize_plans
    from munin_cli.jobs.limits import explore_limits
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields
    from munin_cli.protocols.common import run_seed

    kw = dict(md_kg=[0.2], axis="x", rays=3, steps=2, seed=0)
    maps = {}
    for n in (1, 3):
        ctx = Context(tmp_path / f"s{n}" / "d", tmp_path / f"s{n}" / "r")
        maps[n] = (explore_limits(ctx, resolve_device("sim", None, ctx), seeds=n, **kw), ctx)
    base = RunPlan(protocol="zwidth", name="zwidth", device=DevicePlan(**device_plan_fields(munin_device), profile="realistic", seed=0),
                   controller=AdmittancePlan(md=(1.0, 1.0, 1.0)), duration_s=1.0, observer="")
    one, three = maps[1][0]["points"], maps[3][0]["points"]
    assert len(one) == len(three) == 3 * 2 and maps[1][0]["runs"] == 6 and maps[3][0]["runs"] == 18

    def plan(row, k=None):
        b = base if k is None else base.with_device(seed=run_seed(0, k))
        return zw.point_plan(b, 1, row.md_kg, row.kpd, row.kdd, ray=int(row.ray), step=int(row.step), r=row.r, phi_rad=row.phi_rad,
                             push=maps[1][0]["push"], repeat=k)

    # one seed: the points are today's single runs, exactly
    ref = summarize_plans([plan(row) for row in one.itertuples()], tmp_path, zw.verdict)
    import pandas as pd

    cols = [k for k in ref[0] if k != "wall_s"]
    pd.testing.assert_frame_equal(one[cols], pd.DataFrame(ref)[cols], check_exact=True)
    assert (one.n_runs == 1).all() and (one.n_unstable == (~one.stable).astype(int)).all() and (one.seed == 0).all()
    assert (one.run_seeds == "0").all()
    # ... and the bisection follows them (step 1 halves the bracket the step-0 verdict left)
    for p0, p1 in zip(one[one.step == 0].itertuples(), one[one.step == 1].itertuples()):
        st = zw.RayState(1, 0.2, p0.ray, p0.phi_rad, p0.r_pred, *zw.initial_bracket(p0.r_pred))
        st.update(p0.r, bool(p0.stable))
        assert p1.r == 0.5 * (st.lo + st.hi)
    # three seeds: distinct seeds, the first the map's; stable only if every run is
    seeds = [run_seed(0, k) for k in range(3)]
    assert len(set(seeds)) == 3 and seeds[0] == 0
    assert (three.n_runs == 3).all() and (three.run_seeds == ";".join(map(str, seeds))).all()
    runs_stable = three.run_stable.str.split(";").map(lambda v: [s == "True" for s in v])
    assert (three.stable == runs_stable.map(all)).all() and (three.n_unstable == runs_stable.map(lambda v: v.count(False))).all()
    # step 0 has the same points with either: its first run is the one-seed map's run
    assert list(three[three.step == 0].r) == list(one[one.step == 0].r)
    assert list(runs_stable[three.step == 0].map(lambda v: v[0])) == list(one[one.step == 0].stable)
    mixed = three[(three.n_unstable > 0) & (three.n_unstable < 3)]
    assert len(mixed) > 0 and not mixed.stable.any()
    assert any(v[0] for v in runs_stable[mixed.index]), "a point stable with seed 0 alone, unstable with three seeds"
    row = mixed.iloc[0]  # each run is the verdict of its own seed's plan
    got = summarize_plans([plan(row, k) for k in range(3)], tmp_path, zw.verdict)
    assert ";".join(str(o["stable"]) for o in got) == row.run_stable and ";".join(o["end_reason"] for o in got) == row.run_end_reasons
    lim = limits_store.load_active(maps[3][1].data_dir / "limits")
    b = maps[3][0]["boundary"]
    assert lim["r_allowed"] == [[zw.SAFETY * (r if ok else 0.0) for r, ok in zip(b.r_sim_stable, b.stable_end_simulated)]]
    for ray, sel in three.groupby("ray"):
        best = max([r for r, s in zip(sel.r, sel.stable) if s], default=0.0)
        assert lim["r_allowed"][0][ray] == pytest.approx(zw.SAFETY * best, rel=0, abs=0)
