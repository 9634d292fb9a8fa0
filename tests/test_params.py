"""The device-file loader's errors, through the CLI: every bad-input class exits 2 with one
line on stderr that names the file, the key and what was expected, and no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

POSE = ("model", "show", "--pose", "0,0,0")


def _lines_in(text: str, section: str, line_start: str) -> tuple[list[str], list[int]]:
    """The file's lines, and the indices of those in TOML table ``[section]`` ("" = top level)
    that start with ``line_start``."""
    lines = text.splitlines(keepends=True)
    current, hits = "", []
    for i, ln in enumerate(lines):
        if ln.startswith("["):
            current = ln.strip().strip("[]").strip()
        elif current == section and ln.startswith(line_start):
            hits.append(i)
    assert len(hits) == 1, f"device file has {len(hits)} lines in [{section}] starting with {line_start!r}"
    return lines, hits


def edit(text: str, section: str, line_start: str, old: str, new: str) -> str:
    """Replace ``old`` by ``new`` in the one line of ``[section]`` starting with ``line_start``."""
    lines, (i,) = _lines_in(text, section, line_start)
    assert lines[i].count(old) == 1, f"{old!r} not once in line {lines[i]!r}"
    lines[i] = lines[i].replace(old, new)
    return "".join(lines)


def drop_line(text: str, section: str, line_start: str) -> str:
    lines, (i,) = _lines_in(text, section, line_start)
    del lines[i]
    return "".join(lines)


# (id, edit of the device text, key named in the message, fragment of what was expected)
BAD_FILES = [
    ("missing-key", lambda t: edit(t, "geometry", "leg2 =", ", L2 = 0.1291", ""), "geometry.leg2.L2", "missing"),
    ("missing-top-key", lambda t: drop_line(t, "", "sample_time ="), "sample_time", "missing"),
    ("wrong-type-mass", lambda t: edit(t, "inertia", "leg1_link1 =", "mass = 0.035", 'mass = "0.035"'), "inertia.leg1_link1.mass", "a number"),
    ("negative-mass", lambda t: edit(t, "inertia", "leg2_link2 =", "mass = 0.021", "mass = -0.021"), "inertia.leg2_link2.mass", ">= 0"),
    ("negative-length", lambda t: edit(t, "geometry", "leg3 =", "L1 = 0.1301", "L1 = -0.1301"), "geometry.leg3.L1", "> 0"),
    ("zero-length", lambda t: edit(t, "geometry", "ee_half_length =", "0.01 ", "0.0 "), "geometry.ee_half_length", "> 0"),
    ("elbow-sign-2", lambda t: edit(t, "geometry", "leg4 =", "elbow_sign = -1", "elbow_sign = 2"), "geometry.leg4.elbow_sign", "+1 or -1"),
    ("assembly-sign-1-0", lambda t: edit(t, "geometry", "assembly_sign =", "[-1, 1]", "[1, 0]"), "geometry.assembly_sign", "+1 or -1"),
    (
        "unknown-key",
        lambda t: edit(t, "actuation", "torque_constant =", "torque_constant =", "torque_constnat = 0.0389\ntorque_constant ="),
        "actuation.torque_constnat",
        "unknown key",
    ),
    ("unknown-section", lambda t: t + "\n[frobnicate]\nvalue = 1\n", "frobnicate", "unknown key"),
    (
        # second link of leg 1 shortened to 5 cm (its centre of mass moved onto the shorter link)
        "cannot-assemble",
        lambda t: edit(edit(t, "geometry", "leg1 =", "L2 = 0.1348", "L2 = 0.05"), "inertia", "leg1_link2 =", "com = 0.06740", "com = 0.025"),
        "geometry.leg1",
        "leg 1",
    ),
]


def _check_one_line_error(res, path: Path, *fragments: str) -> str:
    assert res.exit_code == 2, (res.exit_code, res.stderr)
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    line = lines[0]
    assert line.startswith("munin: error: "), line
    assert str(path) in line, line
    for frag in fragments:
        assert frag in line, (frag, line)
    assert res.stdout == ""
    return line


def test_unedited_device_file_loads(tmp_path, device_text, run_cli):
    """Control for the cases below: the same file, copied unchanged, is accepted."""
    good = tmp_path / "munin.toml"
    good.write_text(device_text, encoding="utf-8")
    res = run_cli(*POSE, "--device", good)
    assert res.exit_code == 0, res.stderr
    assert str(good) in res.stdout


@pytest.mark.parametrize("case_id, make_bad, key, expected", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_bad_device_file_exit_2_one_line(tmp_path, device_text, run_cli, case_id, make_bad, key, expected):
    bad = tmp_path / f"{case_id}.toml"
    bad.write_text(make_bad(device_text), encoding="utf-8")
    line = _check_one_line_error(run_cli(*POSE, "--device", bad), bad, f"key '{key}'", "expected", expected)
    if case_id == "cannot-assemble":
        assert "reach" in line and "assembles over the workspace" in line


def test_invalid_toml(tmp_path, device_text, run_cli):
    bad = tmp_path / "broken.toml"
    assert device_text.count("\n[actuation]\n") == 1
    bad.write_text(device_text.replace("\n[actuation]\n", "\n[actuation\n"), encoding="utf-8")
    _check_one_line_error(run_cli(*POSE, "--device", bad), bad, "not valid TOML", "line")


def test_missing_file(tmp_path, run_cli):
    missing = tmp_path / "no-such-device.toml"
    _check_one_line_error(run_cli(*POSE, "--device", missing), missing, "no such file")


def test_model_plot_uses_device_option(tmp_path, device_text, run_cli):
    bad = tmp_path / "neg.toml"
    bad.write_text(edit(device_text, "geometry", "leg3 =", "L1 = 0.1301", "L1 = -0.1301"), encoding="utf-8")
    res = run_cli("--reports-dir", tmp_path / "reports", "model", "plot", "--device", bad)
    _check_one_line_error(res, bad, "key 'geometry.leg3.L1'")
    assert not (tmp_path / "reports").exists()


@pytest.mark.parametrize("case", ["missing-key", "invalid-toml", "missing-file"])
def test_bad_device_file_in_a_real_process(tmp_path, device_text, case):
    """The console entry point in its own process: exit 2, one stderr line, no traceback."""
    path = tmp_path / f"{case}.toml"
    if case == "missing-key":
        path.write_text(BAD_FILES[0][1](device_text), encoding="utf-8")
        want = "key 'geometry.leg2.L2'"
    elif case == "invalid-toml":
        assert device_text.count("\n[sensing]\n") == 1
        path.write_text(device_text.replace("\n[sensing]\n", "\n[sensing\n"), encoding="utf-8")
        want = "not valid TOML"
    else:
        want = "no such file"
    proc = subprocess.run(
        [sys.executable, "-m", "munin_cli", *POSE, "--device", str(path)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0] and want in lines[0], lines[0]
    assert proc.stdout == ""
