"""Shared fixtures: the checkout's device file and a runner for the ``munin`` entry point."""

from __future__ import annotations

import os
from dataclasses import dataclass
import re
from pathlib import Path

import pytest
from hypothesis import settings

REPO_ROOT = Path(__file__).resolve().parents[1]

# The property-based tests (tests/test_fuzz.py) draw the same inputs on every run by default, so
# that a run of the suite does not depend on a random draw (CI must not fail one run in N on a
# new input). MUNIN_FUZZ=explore draws new inputs every run, to look for new failures; a failure
# found so is kept as an @example in the test, where every run then checks it.
settings.register_profile("fixed", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False, database=None)
settings.load_profile("explore" if os.environ.get("MUNIN_FUZZ") == "explore" else "fixed")
DEVICE_FILE = REPO_ROOT / "data" / "devices" / "munin.toml"


@dataclass
class CliResult:
    exit_code: int
    stdout: str
    stderr: str


@pytest.fixture(scope="session")
def device_file() -> Path:
    """The Munin's device file in the checkout."""
    return DEVICE_FILE


@pytest.fixture(scope="session")
def device_text() -> str:
    """The text of the Munin's device file (edit it to make bad device files)."""
    return DEVICE_FILE.read_text(encoding="utf-8")


@pytest.fixture(scope="session")
def munin_device():
    """The Munin's parameters, loaded once."""
    from munin_cli.model.params import load_device

    return load_device(DEVICE_FILE)


@pytest.fixture
def run_cli(capsys):
    """``run_cli(*args)`` runs ``munin_cli.cli.main([...])`` in-process, as the console
    script does, and returns a :class:`CliResult` (exit code, stdout, stderr)."""
    from munin_cli.cli import main

    def _run(*args: str) -> CliResult:
        capsys.readouterr()
        with pytest.raises(SystemExit) as exc_info:
            main([str(a) for a in args])
        out, err = capsys.readouterr()
        code = exc_info.value.code
        return CliResult(exit_code=0 if code is None else int(code), stdout=out, stderr=err)

    return _run


def short_mass_protocol(tmp: Path, md_kg=(0.5, 1.0), duration_s: float = 2.0, name: str = "mass_short.toml") -> Path:
    """protocols/mass.toml with fewer masses (``md_kg``) and shorter runs (``duration_s`` of
    each run), written to ``tmp / name``: the tests' short mass protocol. Both changes are
    checked to apply (a substitution that stops matching the protocol file would leave the
    test running the whole protocol without a word)."""
    text = (REPO_ROOT / "protocols" / "mass.toml").read_text(encoding="utf-8")
    text, n = re.subn(r"^md_kg = \[[^\]]*\]", f"md_kg = [{', '.join(f'{m:g}' for m in md_kg)}]", text, count=1, flags=re.M)
    text, k = re.subn(r"^duration_s = [0-9.]+ ", f"duration_s = {duration_s:g} ", text, count=1, flags=re.M)
    assert n == 1 and k == 1, "protocols/mass.toml: no 'md_kg = [...]' or 'duration_s = ...' line to shorten"
    p = Path(tmp) / name
    p.write_text(text, encoding="utf-8")
    return p


def short_friction_protocol(tmp: Path, speeds_rad_s=None, runs: int = 2, name: str = "friction_short.toml") -> Path:
    """protocols/friction.toml with fewer runs (and other speeds, unless ``speeds_rad_s`` is
    None), written to ``tmp / name``: the tests' short friction protocol (each change checked
    to apply, as in :func:`short_mass_protocol`)."""
    text = (REPO_ROOT / "protocols" / "friction.toml").read_text(encoding="utf-8")
    text, n = re.subn(r"^runs = [0-9]+ ", f"runs = {runs} ", text, count=1, flags=re.M)
    k = 1
    if speeds_rad_s is not None:
        text, k = re.subn(r"^speeds_rad_s = \[[^\]]*\]", f"speeds_rad_s = [{', '.join(f'{v:g}' for v in speeds_rad_s)}]",
                          text, count=1, flags=re.M)
    assert n == 1 and k == 1, "protocols/friction.toml: no 'runs = ...' or 'speeds_rad_s = [...]' line to shorten"
    p = Path(tmp) / name
    p.write_text(text, encoding="utf-8")
    return p


def stored_friction_table(friction_dir: Path, tag: str = "test", *, activate: bool = False) -> str:
    """A small friction table (4 joints, 4 velocities, 10 mN m s/rad) stored in
    ``friction_dir`` (made active if ``activate``); returns its id."""
    import pandas as pd

    from munin_cli import friction_store

    rows = pd.DataFrame([{"joint": j, "velocity_rad_s": v, "torque_Nm": 0.01 * v, "spread_Nm": 1e-4, "kept": True}
                         for j in (1, 2, 3, 4) for v in (-1.0, -0.1, 0.1, 1.0)])
    tid = friction_store.save_table(friction_dir, rows, {"device": {"name": "munin"}}, tag=tag).id
    if activate:
        friction_store.activate(friction_dir, tid)
    return tid


def run_protocol_plans(plans, params, data_dir, *, profile: str = "realistic", protocol_file="", safety=None, seed: int = 0):
    """Bind a protocol's plans to the simulator and the active stores of ``data_dir`` (as
    ``munin validate`` does), execute them, and return the run folders (a run that does not
    complete fails the test)."""
    from munin_cli.engine import active_friction_table, active_observer, execute
    from munin_cli.protocols.common import bind

    bound = bind(plans, params, profile=profile, seed=seed, observer=active_observer(data_dir),
                 friction_table=active_friction_table(data_dir), safety=safety, protocol_file=protocol_file, group="test")
    results = execute(bound, data_dir)
    assert [r.end_reason for r in results] == ["completed"] * len(bound)
    return [r.run_dir for r in results]
