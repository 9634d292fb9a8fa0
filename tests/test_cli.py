"""The ``munin`` command line: help of every command, ``model show`` (text and JSON),
``model plot`` and the README's set-up commands."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer

from munin_cli.cli import app
from munin_cli.model import kinematics
from munin_cli.model.dynamics import MuninModel

REPO_ROOT = Path(__file__).resolve().parents[1]


def _command_paths(cmd, path=()):
    """Every (path, command) of the click tree below ``cmd``, the root included."""
    yield path, cmd
    for name, sub in sorted(getattr(cmd, "commands", {}).items()):
        yield from _command_paths(sub, path + (name,))


ALL_COMMANDS = list(_command_paths(typer.main.get_command(app)))


def test_command_tree_has_the_model_commands():
    paths = {p for p, _ in ALL_COMMANDS}
    assert {("model",), ("model", "show"), ("model", "plot")} <= paths


@pytest.mark.parametrize("path, cmd", ALL_COMMANDS, ids=[" ".join(p) or "munin" for p, _ in ALL_COMMANDS])
def test_help_of_every_command(run_cli, path, cmd):
    assert (cmd.help or "").strip(), f"'munin {' '.join(path)}' has no help text"
    res = run_cli(*path, "--help")
    assert res.exit_code == 0, res.stderr
    assert "Usage: munin" in res.stdout
    for sub in getattr(cmd, "commands", {}):
        assert sub in res.stdout


def test_python_dash_m_help():
    proc = subprocess.run(
        [sys.executable, "-m", "munin_cli", "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "Usage:" in proc.stdout and "model" in proc.stdout
    assert "--data-dir" in proc.stdout and "--reports-dir" in proc.stdout


def test_unknown_option_is_a_usage_error(run_cli):
    res = run_cli("model", "show", "--pose", "0,0,0", "--no-such-option")
    assert res.exit_code == 2
    assert "No such option" in res.stderr and "Traceback" not in res.stderr


# ------------------------------------------------------------------------- model show
def test_model_show_json_keys_shapes_and_values(run_cli, munin_device):
    p = np.array([0.3, 0.02, -0.015])
    pdot = np.array([0.5, -0.1, 0.2])
    res = run_cli("model", "show", "--pose", "0.3,0.02,-0.015", "--pdot", "0.5,-0.1,0.2", "--json")
    assert res.exit_code == 0, res.stderr
    assert res.stderr == ""
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 1
    out = json.loads(lines[0])
    shapes = {
        "p": (3,),
        "q_rad": (4,),
        "q_all_rad": (4, 3),
        "inverse_jacobian": (4, 3),
        "forward_jacobian": (3, 4),
        "mass_matrix": (3, 3),
        "coriolis_complete": (3,),
        "coriolis_thesis": (3,),
    }
    for key, shape in shapes.items():
        assert np.asarray(out[key], dtype=float).shape == shape, key
    # the numbers are the model's, at this pose
    geom = munin_device.geometry
    model = MuninModel(munin_device)
    np.testing.assert_allclose(out["p"], p, rtol=0, atol=0)
    np.testing.assert_allclose(out["q_rad"], kinematics.ik(geom, p), rtol=1e-12)
    np.testing.assert_allclose(out["q_all_rad"], kinematics.ik_all(geom, p), rtol=1e-12)
    np.testing.assert_allclose(out["q_all_rad"][0][0], out["q_rad"][0], rtol=1e-12)
    np.testing.assert_allclose(out["inverse_jacobian"], kinematics.inverse_jacobian(geom, p), rtol=1e-9)
    np.testing.assert_allclose(
        np.asarray(out["forward_jacobian"]) @ np.asarray(out["inverse_jacobian"]), np.eye(3), atol=1e-9
    )
    np.testing.assert_allclose(out["mass_matrix"], model.mass_matrix(p), rtol=1e-12)
    np.testing.assert_allclose(out["coriolis_complete"], model.coriolis_complete(p, pdot), rtol=1e-12)
    np.testing.assert_allclose(
        out["coriolis_thesis"], model.coriolis_thesis(p, pdot, munin_device.sample_time), rtol=1e-12
    )
    assert not np.allclose(out["coriolis_complete"], out["coriolis_thesis"], rtol=1e-3)
    assert out["in_workspace"] is True


def test_model_show_without_pdot_has_no_coriolis(run_cli):
    res = run_cli("model", "show", "--pose", "0,0,0", "--json")
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout)
    assert "coriolis_complete" not in out and "coriolis_thesis" not in out


def test_q_at_zero_matches_the_device_file_documentation(run_cli):
    """device-munin.md: at p = 0, q = (126.25, 48.16, 53.75, 131.84) degrees (2 decimals)."""
    res = run_cli("model", "show", "--pose", "0,0,0", "--json")
    assert res.exit_code == 0, res.stderr
    q_deg = np.degrees(json.loads(res.stdout)["q_rad"])
    np.testing.assert_allclose(q_deg, [126.25, 48.16, 53.75, 131.84], rtol=0, atol=0.005)


def test_model_show_text_from_the_readme(run_cli):
    res = run_cli("model", "show", "--pose", "0,0,0")
    assert res.exit_code == 0, res.stderr
    assert res.stderr == ""
    text = res.stdout
    for label in ("actuated joint angles", "all joint angles", "inverse Jacobian", "forward Jacobian", "mass matrix"):
        assert label in text
    # the actuated angles in degrees, labelled
    for deg in ("126.252 deg", "48.163 deg", "53.748 deg", "131.837 deg"):
        assert deg in text
    assert "Coriolis" not in text


def test_model_show_text_with_pdot(run_cli):
    res = run_cli("model", "show", "--pose", "0,0,0", "--pdot", "1,0,0")
    assert res.exit_code == 0, res.stderr
    assert "complete (Euler-Lagrange)" in res.stdout and "thesis (dM/dt pdot, dt = 0.001 s)" in res.stdout


@pytest.mark.parametrize(
    "args, option",
    [
        (("--pose", "0,0"), "--pose"),
        (("--pose", "a,b,c"), "--pose"),
        (("--pose", "0,0,nan"), "--pose"),
        (("--pose", "0,0.3,0"), "--pose"),  # out of reach: does not assemble
        (("--pose", "0,0,0", "--pdot", "1,2"), "--pdot"),
    ],
    ids=["two-numbers", "not-numbers", "nan", "cannot-assemble", "bad-pdot"],
)
def test_model_show_bad_input_exit_2_one_line(run_cli, args, option):
    res = run_cli("model", "show", *args)
    assert res.exit_code == 2, res.stderr
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"munin: error: {option}:"), lines[0]
    assert res.stdout == ""


def test_model_show_outside_workspace_warns(run_cli):
    res = run_cli("model", "show", "--pose", "0,0.07,0", "--json")
    assert res.exit_code == 0, res.stderr
    assert "warning" in res.stderr and "outside the workspace" in res.stderr
    assert json.loads(res.stdout)["in_workspace"] is False


# ------------------------------------------------------------------------- model plot
def test_model_plot_writes_three_pngs(run_cli, tmp_path):
    reports = tmp_path / "reports"
    res = run_cli("--reports-dir", reports, "model", "plot", "--points", "5")
    assert res.exit_code == 0, res.stderr
    printed = res.stdout.strip().splitlines()
    expected = [reports / "model" / f"mass_matrix_theta_{t}.png" for t in ("-0.8", "0", "0.8")]
    assert printed == [str(p) for p in expected]
    for p in expected:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert p.stat().st_size > 20_000


def test_model_plot_bad_points(run_cli, tmp_path):
    res = run_cli("--reports-dir", tmp_path, "model", "plot", "--points", "1")
    assert res.exit_code == 2
    assert res.stderr.strip().splitlines() == ["munin: error: --points: expected an integer 2..200, got 1"]


def test_appendix_a_figures_have_nine_titled_axes(munin_device):
    from munin_cli.report import model_plots

    figs = model_plots.mass_matrix_figures(munin_device, points=3)
    assert list(figs) == [-0.8, 0.0, 0.8]
    names = ["θθ", "θx", "θy", "xθ", "xx", "xy", "yθ", "yx", "yy"]
    for th, fig in figs.items():
        axes = fig.get_axes()
        assert len(axes) == 9
        assert [ax.get_title().split(" ")[0] for ax in axes] == [f"M_{n}" for n in names]
        assert f"θ = {th:g} rad" in fig._suptitle.get_text()


def test_appendix_a_grid_is_the_mass_matrix(munin_device):
    from munin_cli.report import model_plots

    model = MuninModel(munin_device)
    X, Y, M = model_plots.mass_matrix_grid(model, 0.8, 5)
    ws = munin_device.workspace
    assert X[0, 0] == ws.x[0] and X[0, -1] == ws.x[1] and Y[0, 0] == ws.y[0] and Y[-1, 0] == ws.y[1]
    for r, c in ((0, 0), (2, 2), (4, 1), (1, 3)):
        np.testing.assert_allclose(M[r, c], model.mass_matrix([0.8, X[r, c], Y[r, c]]), rtol=1e-12)


# ------------------------------------------------------------------------- README
def _readme_block(marker: str) -> list[str]:
    text = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    assert text.count(marker) == 1, marker
    m = re.search(re.escape(marker) + r"\n```[a-z]*\n(.*?)\n```", text, re.S)
    assert m, f"no fenced block right after {marker}"
    return m.group(1).splitlines()


def test_readme_test_command_is_one_line():
    lines = _readme_block("<!-- ci:test-command -->")
    assert len(lines) == 1
    cmd = lines[0]
    assert "python3 -m venv .venv" in cmd and "pip install -e '.[test]'" in cmd and "-m pytest" in cmd


def test_readme_main_command_runs_a_registered_command():
    lines = _readme_block("<!-- ci:main-command -->")
    assert len(lines) == 1
    cmd = lines[0]
    assert "python3 -m venv .venv" in cmd and ".venv/bin/pip install -e ." in cmd
    args = cmd.split(".venv/bin/munin ", 1)[1].split()
    # the words before the first option name a registered command
    path = tuple(a for a in args[: next((i for i, a in enumerate(args) if a.startswith("-")), len(args))])
    assert path in {p for p, _ in ALL_COMMANDS}, path


def test_model_show_takes_the_device_file_its_help_names(run_cli, tmp_path):
    """`model show --help` said a udp:// device's file comes from --device-file, which the
    command did not have (exit 2, 'No such option'); model show and plot take it now."""
    src = (REPO_ROOT / "data" / "devices" / "munin.toml").read_text()
    lab = tmp_path / "lab.toml"
    lab.write_text(src.replace('name = "munin"', 'name = "lab-munin"', 1))
    r = run_cli("model", "show", "--pose", "0,0,0", "--device-file", lab)
    assert r.exit_code == 0 and r.stdout.startswith(f"device: lab-munin ({lab})"), r.stdout + r.stderr
    r = run_cli("model", "show", "--pose", "0,0,0", "--device-file", tmp_path / "nope.toml")
    assert r.exit_code == 2 and "--device-file" in r.stderr
