"""Physical ranges (issue 12, docs/limits.md): every bad value the issue lists is exit 2 with one
line naming the key (or option) and the range, before anything runs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from munin_cli import limits
from munin_cli.errors import InputError
from munin_cli.model.params import load_device

REPO = Path(__file__).resolve().parents[1]
DEVICE = REPO / "data" / "devices" / "munin.toml"


def _device_with(tmp_path: Path, old: str, new: str, extra: str = "") -> Path:
    text = DEVICE.read_text(encoding="utf-8")
    assert old in text, old
    p = tmp_path / "dev.toml"
    p.write_text(text.replace(old, new, 1) + extra, encoding="utf-8")
    return p


@pytest.mark.parametrize(
    "old,new,key",
    [
        ("encoder_cpr = 500", "encoder_cpr = 9000000000000000000", "sensing.encoder_cpr"),
        ("gear_ratio = 5.89", "gear_ratio = 1e308", "actuation.gear_ratio"),
        ("sample_time = 0.001", "sample_time = 1e-300", "sample_time"),
        ("current_limit = 2.5 ", "current_limit = 1e308 ", "actuation.current_limit"),
        ("torque_constant = 0.0389", "torque_constant = 1e9", "actuation.torque_constant"),
        ("quadrature = 4", "quadrature = 1000", "sensing.quadrature"),
        ("theta = [-0.8, 0.8]", "theta = [-80.0, 0.8]", "workspace.theta"),
    ],
)
def test_device_file_values_out_of_range(tmp_path, old, new, key):
    p = _device_with(tmp_path, old, new)
    with pytest.raises(InputError) as ei:
        load_device(p)
    msg = str(ei.value)
    assert msg.startswith(f"{p}: key '{key}': expected a value in ") and "docs/limits.md" in msg, msg


@pytest.mark.parametrize(
    "old,new,key,value",
    [
        # [homing]: a typo in a switch angle, a homing current above the device's, a zero or
        # runaway approach speed, a back-off of a turn, a timeout that never fires
        ("switch_angle = 1.7628", "switch_angle = 176.28", "homing.leg2.switch_angle", "176.28"),
        ("current_limit = 0.35 ", "current_limit = 1e308 ", "homing.current_limit", "1e+308"),
        ("current_limit = 0.35 ", "current_limit = 3.0 ", "homing.current_limit", "3.0"),
        ("speed = 0.3 ", "speed = 0.0 ", "homing.speed", "0.0"),
        ("slow_speed = 0.05 ", "slow_speed = 500.0 ", "homing.slow_speed", "500.0"),
        ("backoff = 0.03 ", "backoff = 6.28 ", "homing.backoff", "6.28"),
        ("leg_timeout = 20.0 ", "leg_timeout = 1e9 ", "homing.leg_timeout", "1000000000.0"),
        # [control_limits]: per axis
        ("kd_over_md_max = [156.5, 250.0, 250.0]", "kd_over_md_max = [156.5, 2.5e9, 250.0]", "control_limits.kd_over_md_max", "2500000000.0"),
        ("kp_over_md_max = [6667.725, 15790.0, 15790.0]", "kp_over_md_max = [6667.725, 15790.0, -1.0]",
         "control_limits.kp_over_md_max", "-1.0"),
        ("md_min = [3.2e-5, 0.1, 0.1]", "md_min = [0.0, 0.1, 0.1]", "control_limits.md_min", "0.0"),
        # [profiles.*]: friction levels, variation, body factors (in a profile the run need not use)
        ("coulomb_pos_Nm = [0.0150, 0.0125, 0.0180, 0.0135]", "coulomb_pos_Nm = [0.0150, 0.0125, 1e300, 0.0135]",
         "profiles.realistic.coulomb_pos_Nm", "1e+300"),
        ("stribeck_ratio = [1.5, 1.5, 1.5, 1.5]", "stribeck_ratio = [1.5, 0.5, 1.5, 1.5]", "profiles.realistic.stribeck_ratio", "0.5"),
        ("viscous_Nms_rad = [0.004, 0.004, 0.004, 0.004]", "viscous_Nms_rad = [0.004, 0.004, 0.004, -0.004]",
         "profiles.realistic.viscous_Nms_rad", "-0.004"),
        ("current_noise_A = 0.003 ", "current_noise_A = 3.0 ", "profiles.realistic.current_noise_A", "3.0"),
        ("start_pose_std = [0.002, 0.0002, 0.0002]", "start_pose_std = [0.002, 0.2, 0.0002]", "profiles.realistic.start_pose_std", "0.2"),
        ("ee_mass = 1.025", "ee_mass = 0.0", "profiles.realistic.body_scale.ee_mass", "0.0"),
        ("coulomb_scale = [1.0, 1.5, 1.0, 1.0]", "coulomb_scale = [1.0, 1500.0, 1.0, 1.0]", "profiles.cable-replaced.coulomb_scale",
         "1500.0"),
    ],
)
def test_device_file_sections_out_of_range(tmp_path, old, new, key, value):
    """[homing], [control_limits] and every [profiles.<name>] table are checked when the device
    file is loaded: one line naming the file, the key, the range and the value."""
    p = _device_with(tmp_path, old, new)
    with pytest.raises(InputError) as ei:
        load_device(p)
    msg = str(ei.value)
    assert msg.startswith(f"{p}: key '{key}': expected ") and "docs/limits.md" in msg and value in msg, msg


def test_a_bad_profile_value_is_exit_2_on_the_command_line(tmp_path, run_cli):
    p = _device_with(tmp_path, "current_noise_A = 0.003 ", "current_noise_A = 1e308 ")
    res = run_cli("--data-dir", str(tmp_path), "simulate", "--device", str(p), "--profile", "ideal", "--pose", "0,0,0",
                  "--currents", "0,0,0,0", "--duration", "0.01")
    assert res.exit_code == 2 and "profiles.realistic.current_noise_A" in res.stderr and "[0, 0.25] A" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr and res.stderr.count("\n") == 1


def test_safety_speed_window_is_bounded(tmp_path, run_cli):
    p = _device_with(tmp_path, "name = \"munin\"", "name = \"munin\"", "\n[safety]\nspeed_window = 100000000000\n")
    res = run_cli("--data-dir", str(tmp_path), "simulate", "--device", str(p), "--pose", "0,0,0", "--currents", "0,0,0,0",
                  "--duration", "0.01")
    assert res.exit_code == 2 and "safety.speed_window" in res.stderr and "[1, 1000]" in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_the_munin_device_file_is_inside_every_range():
    load_device(DEVICE)


@pytest.mark.parametrize(
    "args,option,word",
    [
        (["--duration", "1e300"], "--duration", "86400"),
        (["--md", "1e308,1e308,1e308"], "--md", "md"),
        (["--ref", "10,10,10"], "--ref", "reference pose"),
        (["--ref", "0,0.5,0"], "--ref", "workspace"),
        (["--seed", "-1"], "--seed", ""),
    ],
)
def test_run_admittance_options_out_of_range(tmp_path, run_cli, args, option, word):
    base = {"--duration": "0.01", "--md": "0.0001,0.5,0.5"}
    for a, v in zip(args[::2], args[1::2]):
        base[a] = v
    argv = [x for kv in base.items() for x in kv] + [a for a in args if a not in base and a not in base.values()]
    res = run_cli("--data-dir", str(tmp_path), "run-admittance", "--profile", "ideal", *argv)
    assert res.exit_code == 2, (argv, res.stderr, res.stdout)
    assert res.stderr.startswith(f"munin: error: {option}") and word in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())  # nothing ran


def test_a_protocol_is_checked_completely_before_its_first_run(tmp_path, run_cli):
    m = (REPO / "protocols" / "mass.toml").read_text()
    m = m.replace("md_kg = [0.2, 1.0, 6.0]", "md_kg = [0.2, 1.0, 1e12]")
    pf = tmp_path / "mass.toml"
    pf.write_text(m)
    res = run_cli("--data-dir", str(tmp_path), "validate", "--protocol", "mass", "--protocol-file", str(pf), "--profile", "ideal")
    assert res.exit_code == 2, res.stderr
    assert f"{pf}: key 'md_kg': expected a value in [0.001, 100] kg" in res.stderr, res.stderr
    assert "--tag" not in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "runs").exists() or not list((tmp_path / "runs").iterdir())


def test_scenario_values_out_of_range(tmp_path):
    from munin_cli.protocols.scenario import load_scenario

    src = (REPO / "protocols" / "scenarios" / "push-x.toml").read_text()
    p = tmp_path / "s.toml"
    p.write_text(src + "\n[[spring]]\nstiffness_N_m = 1e30\nanchor_m = [0.0, 0.0]\n")
    with pytest.raises(InputError, match=r"key 'stiffness_N_m': expected a value in \[0, 100000\] N/m"):
        load_scenario(str(p))
    p.write_text("duration_s = 1e9\n")
    with pytest.raises(InputError, match=r"key 'duration_s': expected a value in \[0, 3600\] s"):
        load_scenario(str(p))
    p.write_text("wrench = 3\n")
    with pytest.raises(InputError, match=r"key 'wrench': expected an array of tables"):
        load_scenario(str(p))


@pytest.mark.parametrize("wrench, expected", [
    # the simulator's own check said 'step wrench: expected t_off_s > t_on_s, got 0.5, 0.2' (no file, no wrench)
    ('type = "step"\nwrench = [0.0, 1.0, 0.0]\nt_on_s = 0.5\nt_off_s = 0.2', "key 't_off_s': expected a time > t_on_s (0.5 s), got 0.2"),
    ('type = "ramp"\nwrench = [0.0, 1.0, 0.0]\nt_start_s = 1.0\nt_end_s = 1.0', "key 't_end_s': expected a time > t_start_s (1 s), got 1.0"),
    ('type = "chirp"\namplitude = [0.0, 1.0, 0.0]\nf0_Hz = 1.0\nf1_Hz = 2.0\nduration_s = 0.0',
     "key 'duration_s': expected a duration > 0 s, got 0.0"),
])
def test_scenario_wrench_times_name_the_file_and_the_wrench(run_cli, tmp_path, wrench, expected):
    p = tmp_path / "s6.toml"
    p.write_text(f"duration_s = 1.0\n[gains]\nmd = [1e-4, 1.0, 1.0]\n[[wrench]]\n{wrench}\n")
    r = run_cli("--data-dir", tmp_path / "d", "run-admittance", "--scenario", p, "--duration", "0.3", "--no-report")
    assert r.exit_code == 2, r.stderr
    assert r.stderr.strip() == f"munin: error: {p} [[wrench]] #1: {expected}", r.stderr


def test_observer_frequency_beyond_nyquist(tmp_path):
    from munin_cli.control import observer_store
    from munin_cli.control.observer import design_observer

    path = observer_store.save(tmp_path, design_observer(0.001, name="ok"))
    text = path.read_text()
    bad = re.sub(r"natural_frequency_hz = \[[^\]]*\]", "natural_frequency_hz = [10.0, 20.0, 1e308]", text)
    path.write_text(bad)
    with pytest.raises(InputError, match=r"natural_frequency_hz': expected a value in \(0, 500\] Hz"):
        observer_store.load(path)


def test_place_observer_theta_hz_1e308_is_exit_2(tmp_path, run_cli):
    res = run_cli("--data-dir", str(tmp_path), "place-observer", "--theta-hz", "1e308")
    assert res.exit_code == 2 and "--theta-hz" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_a_300_character_tag_is_exit_2(tmp_path, run_cli):
    res = run_cli("--data-dir", str(tmp_path), "simulate", "--profile", "ideal", "--pose", "0,0,0", "--currents", "0,0,0,0",
                  "--duration", "0.01", "--tag", "a" * 300)
    assert res.exit_code == 2 and "--tag" in res.stderr and "64" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_docs_list_every_range():
    doc = (REPO / "docs" / "limits.md").read_text(encoding="utf-8")
    assert doc == limits.docs_page()  # regenerate with limits.docs_page() after changing a range
    for table in (limits.DEVICE, limits.SAFETY, limits.HOMING, limits.CONTROL_LIMITS, limits.PROFILE, limits.PROTOCOL):
        for key, text in limits.as_table(table):
            assert f"| `{key}` | {text} |" in doc, key
