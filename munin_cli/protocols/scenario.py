"""Simulator scenarios for admittance runs: ``protocols/scenarios/<name>.toml`` -> a run plan.

A scenario sets the start pose, default gains and the environment:

- ``[[wrench]]`` scripted wrenches: ``type = "step"`` (``wrench``, ``t_on_s``, ``t_off_s``),
  ``"ramp"`` (``wrench``, ``t_start_s``, ``t_end_s``), ``"chirp"`` (``amplitude``, ``f0_Hz``,
  ``f1_Hz``, ``duration_s``, ``t_start_s``);
- ``[[spring]]`` ``stiffness_N_m``, ``anchor_m`` = [x, y], ``rest_length_m`` (0);
- ``[[anchor_move]]`` ``t_s``, ``spring`` (index), ``anchor_m``;
- ``[[hand]]`` ``stiffness``, ``damping`` (theta, x, y) and ``path`` = waypoints
  ``[t_s, theta, x, y]`` (linear in between, held after the last);
- ``[[reference]]`` ``t_s``, ``p_ref`` (and optional ``pdot_ref``): reference changes;
- ``[safety]``: supervisor speed limits for this simulated scenario (``max_speed_m_s``,
  ``max_angular_speed_rad_s``, ``max_joint_speed_rad_s``), e.g. for the 5 cm reference step of
  fig 6-1, whose ideal response exceeds the default 1 m/s;
- top level ``description``, ``duration_s``, ``start_pose``, ``[gains]`` md/kd/kp.
"""

from __future__ import annotations

import math
from pathlib import Path

from munin_cli.errors import InputError
from munin_cli.plan import AdmittancePlan, AnchorMove, DevicePlan, EnvironmentPlan, Hand, RunPlan, ScriptedWrench, Spring
from munin_cli.protocols.common import PROTOCOLS_DIR

SCENARIO_KEYS = ("description", "duration_s", "start_pose", "gains", "wrench", "spring", "anchor_move", "hand", "reference", "safety")
SAFETY_OVERRIDES = ("max_speed_m_s", "max_angular_speed_rad_s", "max_joint_speed_rad_s")


def scenarios_dir() -> Path:
    local = Path("protocols/scenarios")
    return local if local.is_dir() else PROTOCOLS_DIR / "scenarios"


def list_scenarios() -> list[str]:
    d = scenarios_dir()
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def _vec(tbl, key, n, where, default=None):
    if key not in tbl:
        if default is not None:
            return tuple(default)
        raise InputError(f"{where}: key '{key}': expected a list of {n} numbers (missing)")
    v = tbl[key]
    if not isinstance(v, list) or len(v) != n or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in v):
        raise InputError(f"{where}: key '{key}': expected a list of {n} numbers, got {v!r}")
    if not all(math.isfinite(float(e)) for e in v):
        raise InputError(f"{where}: key '{key}': expected finite numbers, got {v!r}")
    for i, e in enumerate(v):
        _bounds(key, e, where, i, n)
    return tuple(float(e) for e in v)


def _bounds(key, v, where, index=None, n=None):
    """The key's physical range (munin_cli/limits.py, docs/limits.md)."""
    from munin_cli.limits import check_protocol_value

    check_protocol_value(lambda k, e, g: InputError(f"{where}: key '{k}': expected {e}, got {g!r}"), key, v, index, n)


def _num(tbl, key, where, default=None, *, nonneg=False):
    if key not in tbl:
        if default is not None:
            return float(default)
        raise InputError(f"{where}: key '{key}': expected a number (missing)")
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or (nonneg and v < 0):
        raise InputError(f"{where}: key '{key}': expected a finite number{' >= 0' if nonneg else ''}, got {v!r}")
    _bounds(key, v, where)
    return float(v)


def _tables(data, key, where):
    """``[[key]]``: a list of tables (empty if absent)."""
    v = data.get(key, [])
    if not isinstance(v, list) or any(not isinstance(e, dict) for e in v):
        raise InputError(f"{where}: key '{key}': expected an array of tables [[{key}]], got {str(v)[:80]}")
    return v


def _table(data, key, where):
    v = data.get(key, {})
    if not isinstance(v, dict):
        raise InputError(f"{where}: key '{key}': expected a table [{key}], got {str(v)[:80]}")
    return v


def _only(tbl, allowed, where):
    for k in tbl:
        if k not in allowed:
            raise InputError(f"{where}: key '{k}': expected one of {', '.join(allowed)} (unknown key)")


def _later(t: float, key: str, t_before: float, key_before: str, where: str) -> None:
    """A wrench's end time after its start (the simulator's check said neither file nor wrench)."""
    if not t > t_before:
        raise InputError(f"{where}: key '{key}': expected a time > {key_before} ({t_before:g} s), got {t!r}")


def load_scenario(name_or_path: str) -> RunPlan:
    """A scenario by name (``protocols/scenarios/<name>.toml``) or path, validated, as the
    plan of an admittance run on the simulator (see the module docstring). Without
    ``duration_s`` the plan's duration is 0 and without ``[gains] md`` its ``md`` is ``()``:
    the caller supplies them."""
    from munin_cli.logs import read_toml_file

    text = str(name_or_path)
    p = Path(text) if text and "\x00" not in text else Path("-")
    if not (p.suffix == ".toml" and p.exists()):
        ok_name = text and len(text) <= 200 and "/" not in text and "\x00" not in text
        p = scenarios_dir() / f"{text}.toml" if ok_name else Path("/nonexistent")
    if not p.exists():
        raise InputError(f"scenario: expected one of {', '.join(list_scenarios())} or a scenario file, got {text[:200]!r}")
    data = read_toml_file(p, "scenario file")
    src = str(p)
    _only(data, SCENARIO_KEYS, src)
    duration = 0.0
    if "duration_s" in data:
        duration = _num(data, "duration_s", src)
        if duration <= 0:
            raise InputError(f"{src}: key 'duration_s': expected a duration > 0 s, got {duration!r}")
    start_pose = _vec(data, "start_pose", 3, src, default=(0.0, 0.0, 0.0))
    g = _table(data, "gains", src)
    _only(g, ("md", "kd", "kp"), f"{src} [gains]")
    gains = {k: _vec(g, k, 3, f"{src} [gains]") for k in g}
    wrenches = []
    for i, w in enumerate(_tables(data, "wrench", src)):
        where = f"{src} [[wrench]] #{i + 1}"
        kind = w.get("type")
        if kind == "step":
            _only(w, ("type", "wrench", "t_on_s", "t_off_s"), where)
            t_on, t_off = _num(w, "t_on_s", where, 0.0), _num(w, "t_off_s", where, math.inf)
            _later(t_off, "t_off_s", t_on, "t_on_s", where)
            wrenches.append(ScriptedWrench("step", _vec(w, "wrench", 3, where), t_on, t_off))
        elif kind == "ramp":
            _only(w, ("type", "wrench", "t_start_s", "t_end_s"), where)
            t_start, t_end = _num(w, "t_start_s", where), _num(w, "t_end_s", where)
            _later(t_end, "t_end_s", t_start, "t_start_s", where)
            wrenches.append(ScriptedWrench("ramp", _vec(w, "wrench", 3, where), t_start, t_end))
        elif kind == "chirp":
            _only(w, ("type", "amplitude", "f0_Hz", "f1_Hz", "duration_s", "t_start_s"), where)
            t0 = _num(w, "t_start_s", where, 0.0)
            length = _num(w, "duration_s", where)
            if not length > 0:
                raise InputError(f"{where}: key 'duration_s': expected a duration > 0 s, got {length!r}")
            wrenches.append(ScriptedWrench("chirp", _vec(w, "amplitude", 3, where), t0, t0 + length,
                                           _num(w, "f0_Hz", where, nonneg=True), _num(w, "f1_Hz", where, nonneg=True)))
        else:
            raise InputError(f"{where}: key 'type': expected one of step, ramp, chirp, got {kind!r}")
    springs = []
    for i, s in enumerate(_tables(data, "spring", src)):
        where = f"{src} [[spring]] #{i + 1}"
        _only(s, ("stiffness_N_m", "anchor_m", "rest_length_m"), where)
        springs.append(Spring(_num(s, "stiffness_N_m", where, nonneg=True), _vec(s, "anchor_m", 2, where),
                              _num(s, "rest_length_m", where, 0.0, nonneg=True)))
    moves = []
    for i, a in enumerate(_tables(data, "anchor_move", src)):
        where = f"{src} [[anchor_move]] #{i + 1}"
        _only(a, ("t_s", "spring", "anchor_m"), where)
        idx = a.get("spring")
        if isinstance(idx, bool) or not isinstance(idx, int) or not 0 <= idx < len(springs):
            raise InputError(f"{where}: key 'spring': expected a spring index 0..{len(springs) - 1}, got {idx!r}")
        moves.append(AnchorMove(_num(a, "t_s", where, nonneg=True), idx, _vec(a, "anchor_m", 2, where)))
    hands = []
    for i, h in enumerate(_tables(data, "hand", src)):
        where = f"{src} [[hand]] #{i + 1}"
        _only(h, ("stiffness", "damping", "path"), where)
        path = h.get("path")
        if not isinstance(path, list) or len(path) < 1 or any(not isinstance(r, list) or len(r) != 4 for r in path):
            raise InputError(f"{where}: key 'path': expected waypoints [t_s, theta, x, y], got {path!r}")
        try:
            arr = [tuple(float(v) for v in r) for r in path]
        except (TypeError, ValueError):
            raise InputError(f"{where}: key 'path': expected numbers in the waypoints, got {path!r}") from None
        if not all(math.isfinite(v) for r in arr for v in r) or any(b[0] <= a[0] for a, b in zip(arr, arr[1:])):
            raise InputError(f"{where}: key 'path': expected finite waypoints with increasing times")
        for r in arr:
            _bounds("t_s", r[0], f"{where} path")
            for j in range(3):
                _bounds("pose", r[1 + j], f"{where} path", j, 3)
        hands.append(Hand(_vec(h, "stiffness", 3, where), _vec(h, "damping", 3, where), tuple(arr)))
    refs = []
    for i, r in enumerate(_tables(data, "reference", src)):
        where = f"{src} [[reference]] #{i + 1}"
        _only(r, ("t_s", "p_ref", "pdot_ref"), where)
        refs.append((_num(r, "t_s", where, nonneg=True), _vec(r, "p_ref", 3, where), _vec(r, "pdot_ref", 3, where, default=(0.0, 0.0, 0.0))))
    refs.sort(key=lambda e: e[0])
    sf = _table(data, "safety", src)
    _only(sf, SAFETY_OVERRIDES, f"{src} [safety]")
    safety = {}
    for k in sf:
        v = _num(sf, k, f"{src} [safety]")
        if v <= 0:
            raise InputError(f"{src} [safety]: key '{k}': expected a speed > 0, got {v!r}")
        safety[k] = v
    return RunPlan(
        protocol="admittance",
        name=p.stem,
        device=DevicePlan(start_pose=start_pose, environment=EnvironmentPlan(tuple(springs), tuple(wrenches), tuple(hands), tuple(moves))),
        controller=AdmittancePlan(md=gains.get("md", ()), kd=gains.get("kd", (0.0, 0.0, 0.0)), kp=gains.get("kp", (0.0, 0.0, 0.0)),
                                  references=tuple(refs)),
        duration_s=duration,
        safety=safety,
        labels={"scenario": p.stem, "scenario_description": str(data.get("description", ""))},
        protocol_file=str(p),
    )
