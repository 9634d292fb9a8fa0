"""Shared pieces of the validation protocols (step, spring, mass; thesis ch 6, appendix B).

A protocol's ``plan(config)`` returns :class:`munin_cli.plan.RunPlan` s, plain data and no
I/O: one plan is one logged run (start pose, desired dynamics, ablation switches, a schedule of
references, springs and the times their anchors move), made with :func:`segment`. The command
binds them to a device and the stores (:func:`bind`) and hands them to
:func:`munin_cli.engine.execute`. Every run records its plan in ``run.toml`` (``[plan]``), so
the analysis of a protocol reads the logs only (:func:`load_runs`).

Log columns of an admittance run: docs/logs.md (``p_ref_*`` the reference in force,
``pdot_hat_*`` the observer's velocity, ``w_ext_hat_*`` the force estimate of eq 5-2, logged
also when the controller does not use it, ``saturation_gain`` the common motor saturation gain
of ch 5-2, 1 when nothing saturates).
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from munin_cli.progress import count
from munin_cli.errors import InputError
from munin_cli.plan import AdmittancePlan, AnchorMove, DevicePlan, EnvironmentPlan, RunPlan, Spring, plan_of

AXES = ("theta", "x", "y")
POSE_COLUMNS = ("p_theta_rad", "p_x_m", "p_y_m")
TRUE_POSE_COLUMNS = ("p_true_theta_rad", "p_true_x_m", "p_true_y_m")
REF_COLUMNS = ("p_ref_theta_rad", "p_ref_x_m", "p_ref_y_m")
P_HAT_COLUMNS = ("p_hat_theta_rad", "p_hat_x_m", "p_hat_y_m")
PDOT_HAT_COLUMNS = ("pdot_hat_theta_rad_s", "pdot_hat_x_m_s", "pdot_hat_y_m_s")
W_HAT_COLUMNS = ("w_ext_hat_theta_Nm", "w_ext_hat_x_N", "w_ext_hat_y_N")
W_TRUE_COLUMNS = ("w_ext_true_theta_Nm", "w_ext_true_x_N", "w_ext_true_y_N")
UNITS = ("rad", "m", "m")
REFERENCE_DIR = Path(__file__).resolve().parents[2] / "data" / "reference"
PROTOCOLS_DIR = Path(__file__).resolve().parents[2] / "protocols"


# ----------------------------------------------------------------------------- segments
def segment(
    protocol: str,
    name: str,
    *,
    duration_s: float,
    p0,
    md,
    kd=(0.0, 0.0, 0.0),
    kp=(0.0, 0.0, 0.0),
    force_estimate: bool = True,
    mass_compensation: bool = True,
    friction_compensation: bool = True,
    references=(),
    springs=(),
    anchor_moves=(),
    dither=(0.0, 0.0, 0.0),
    dither_hz: float = 0.0,
    labels: Mapping[str, Any] | None = None,
) -> RunPlan:
    """One run of a validation protocol as an (unbound) :class:`RunPlan`: start at rest at
    ``p0``, desired dynamics ``md``, ``kd``, ``kp`` (theta, x, y), ``references`` =
    ``(t_s, p_ref)`` changes, ``springs`` = ``(stiffness_N_m, (ax, ay))``, ``anchor_moves`` =
    ``(t_s, spring_index, (ax, ay))``, ``labels`` what the analysis groups by."""
    v3 = lambda v: tuple(float(x) for x in v)  # noqa: E731
    env = EnvironmentPlan(
        springs=tuple(Spring(float(k), (float(a[0]), float(a[1]))) for k, a in springs),
        anchor_moves=tuple(AnchorMove(float(t), int(i), (float(a[0]), float(a[1]))) for t, i, a in anchor_moves),
    )
    ctl = AdmittancePlan(
        md=v3(md), kd=v3(kd), kp=v3(kp), force_estimate=bool(force_estimate), mass_compensation=bool(mass_compensation),
        friction_compensation=bool(friction_compensation), p_ref=v3(p0),
        references=tuple((float(t), v3(p), (0.0, 0.0, 0.0)) for t, p in references), dither=v3(dither), dither_hz=float(dither_hz),
    )
    plan = RunPlan(protocol=protocol, name=name, tag=name.replace(".", "p"), device=DevicePlan(start_pose=v3(p0), environment=env),
                   controller=ctl, duration_s=float(duration_s), labels=dict(labels or {}))
    return plan.replace(instructions=operator_instructions(plan))


def operator_instructions(plan: RunPlan) -> str:
    """What the operator sets up before a hardware run of this plan."""
    parts = [f"segment {plan.name}:"]
    springs = plan.device.environment.springs
    if springs:
        parts.append("attach the springs " + ", ".join(f"{s.stiffness_N_m:g} N/m to ({s.anchor_m[0]:.3f}, {s.anchor_m[1]:.3f}) m" for s in springs) + ";")
    else:
        parts.append("no springs attached;")
    parts.append("the handle is moved to its start and the run begins; keep clear of the handle.")
    return " ".join(parts)


def run_seed(seed: int, repeat: int) -> int:
    """The simulator seed of repeat ``repeat`` of a validation with seed ``seed``: repeat 0 runs
    with ``seed`` itself, the others with independent streams of numpy's SeedSequence (so the
    repeats of two validations with different seeds never share a seed)."""
    if repeat == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(repeat)]).generate_state(1)[0])


def bind(plans: Sequence[RunPlan], params, *, backend: str = "sim", address: str = "", profile: str = "realistic", seed: int = 0,
         observer: str = "", friction_table: str = "", safety: Mapping[str, float] | None = None, protocol_file: str | Path = "",
         group: str = "", lead_in_s: float = 2.0, repeats: int = 1) -> list[RunPlan]:
    """The protocol's plans bound to a device (file, backend, profile, seed) and the stores (by
    id), ``repeats`` times (label ``repeat``; simulator seed :func:`run_seed`), numbered as one
    validation ``group`` (labels ``validation``, ``validation_index``). On hardware every run
    starts with a ``lead_in_s`` move to its start pose."""
    from munin_cli.plan import device_plan_fields

    ws = params.workspace
    dev = device_plan_fields(params, backend=backend, address=address)
    for p in plans:
        if not ws.contains(p.device.start_pose):
            raise InputError(f"{protocol_file}: segment {p.name}: start pose {list(p.device.start_pose)} outside the workspace of {params.source}")
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        raise InputError(f"repeats: expected an integer >= 1, got {repeats!r}")
    out = []
    for r in range(repeats):
        for p in plans:
            q = p.with_device(**dev, profile=profile if backend == "sim" else "", seed=run_seed(seed, r))
            if backend != "sim":
                q = q.with_controller(lead_in_s=float(lead_in_s))
            tag = q.tag if repeats == 1 else f"{q.tag}-r{r}"
            out.append(q.replace(observer=observer, friction_table=friction_table, safety=dict(safety or {}), tag=tag,
                                 protocol_file=str(protocol_file),
                                 labels={**p.labels, "repeat": r, "validation": group, "validation_index": len(out)}))
    return out


# ----------------------------------------------------------------------------- protocol files
class Reader:
    """Strict reading of a protocol TOML table: every error names the file and key."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, expected: str, got: Any = None) -> InputError:
        tail = "" if got is None else f", got {got!r}"
        return InputError(f"{self.source}: key '{key}': expected {expected}{tail}")

    def no_unknown(self, tbl: Mapping, allowed: Sequence[str], prefix: str = "") -> None:
        for k in tbl:
            if k not in allowed:
                raise self.fail(f"{prefix}{k}", f"one of {', '.join(allowed)} (unknown key)")

    def number(self, tbl: Mapping, key: str, *, default: float | None = None, positive: bool = False,
               nonneg: bool = False, prefix: str = "") -> float:
        if key not in tbl:
            if default is None:
                raise self.fail(prefix + key, "a number (missing)")
            return float(default)
        v = tbl[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise self.fail(prefix + key, "a finite number", v)
        if positive and not v > 0:
            raise self.fail(prefix + key, "a number > 0", v)
        if nonneg and v < 0:
            raise self.fail(prefix + key, "a number >= 0", v)
        self.bounds(key, v, prefix=prefix)
        return float(v)

    def bounds(self, key: str, v, index: int | None = None, n: int | None = None, prefix: str = "") -> None:
        """The key's physical range (munin_cli/limits.py, docs/limits.md): every protocol file
        is checked completely when it is read, before its first run."""
        from munin_cli.limits import check_protocol_value

        check_protocol_value(lambda k, e, g: self.fail(prefix + k, e, g), key, v, index, n)

    def integer(self, tbl: Mapping, key: str, *, default: int | None = None, lo: int | None = None, hi: int | None = None,
                prefix: str = "") -> int:
        if key not in tbl:
            if default is None:
                raise self.fail(prefix + key, "an integer (missing)")
            return int(default)
        v = tbl[key]
        rng = f" in {lo}..{hi}" if lo is not None and hi is not None else f" >= {lo}" if lo is not None else ""
        if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.fail(prefix + key, f"an integer{rng}", v)
        self.bounds(key, v, prefix=prefix)
        return int(v)

    def vector(self, tbl: Mapping, key: str, n: int, *, default=None, positive: bool = False,
               nonneg: bool = False, prefix: str = "") -> tuple[float, ...]:
        if key not in tbl:
            if default is None:
                raise self.fail(prefix + key, f"a list of {n} numbers (missing)")
            return tuple(float(v) for v in default)
        v = tbl[key]
        if not isinstance(v, list) or len(v) != n or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in v):
            raise self.fail(prefix + key, f"a list of {n} numbers", v)
        if any(not math.isfinite(float(e)) for e in v):
            raise self.fail(prefix + key, "finite numbers", v)
        if positive and any(e <= 0 for e in v):
            raise self.fail(prefix + key, "numbers > 0", v)
        if nonneg and any(e < 0 for e in v):
            raise self.fail(prefix + key, "numbers >= 0", v)
        for i, e in enumerate(v):
            self.bounds(key, e, i, n, prefix=prefix)
        return tuple(float(e) for e in v)

    def numbers(self, tbl: Mapping, key: str, *, default=None, positive: bool = False, prefix: str = "") -> tuple[float, ...]:
        if key not in tbl:
            if default is None:
                raise self.fail(prefix + key, "a non-empty list of numbers (missing)")
            return tuple(float(v) for v in default)
        v = tbl[key]
        if not isinstance(v, list) or not v or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in v):
            raise self.fail(prefix + key, "a non-empty list of numbers", v)
        if positive and any(not (math.isfinite(e) and e > 0) for e in v):
            raise self.fail(prefix + key, "numbers > 0", v)
        if any(not math.isfinite(float(e)) for e in v):
            raise self.fail(prefix + key, "finite numbers", v)
        for e in v:
            self.bounds(key, e, prefix=prefix)
        return tuple(float(e) for e in v)

    def strings(self, tbl: Mapping, key: str, allowed: Sequence[str], *, default=None, prefix: str = "") -> tuple[str, ...]:
        if key not in tbl:
            if default is None:
                raise self.fail(prefix + key, f"a list of {', '.join(allowed)} (missing)")
            return tuple(default)
        v = tbl[key]
        if not isinstance(v, list) or not v or any(e not in allowed for e in v) or len(set(v)) != len(v):
            raise self.fail(prefix + key, f"a non-empty list of distinct values from {', '.join(allowed)}", v)
        return tuple(v)

    def boolean(self, tbl: Mapping, key: str, *, default: bool, prefix: str = "") -> bool:
        v = tbl.get(key, default)
        if not isinstance(v, bool):
            raise self.fail(prefix + key, "true or false", v)
        return v


MAX_REPEATS = 1000


def repeats_and_compare(r: Reader, data: Mapping, defaults: Mapping[str, Any]) -> tuple[int, dict]:
    """A protocol file's ``repeats`` (runs per condition, default 1) and ``[compare]`` (the
    practically relevant difference per quantity, :mod:`munin_cli.protocols.stats`; the
    protocol's defaults for the quantities not given)."""
    from munin_cli.protocols.stats import parse_min_differences

    repeats = r.integer(data, "repeats", default=1, lo=1, hi=MAX_REPEATS)
    tbl = data.get("compare", {})
    if not isinstance(tbl, Mapping):
        raise r.fail("compare", "a table of quantities")
    given = parse_min_differences(tbl, r, "compare.", tuple(defaults))
    return repeats, {**defaults, **given}


def read_protocol_file(path: str | Path, name: str) -> tuple[dict, str]:
    """(table, text) of a protocol file whose ``name`` must be ``name``."""
    from munin_cli.logs import read_text_file

    path = Path(path)
    if not path.exists():
        raise InputError(f"protocol_file: {path}: file not found")
    text = read_text_file(path, "protocol file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    if data.get("name", name) != name:
        raise InputError(f"{path}: key 'name': expected {name!r} for this protocol, got {data.get('name')!r}")
    return data, text


def default_protocol_file(name: str) -> Path:
    """``protocols/<name>.toml`` of the working directory if present, else the checkout's."""
    cand = Path("protocols") / f"{name}.toml"
    if cand.exists():
        return cand
    return PROTOCOLS_DIR / f"{name}.toml"


# ----------------------------------------------------------------------------- logs
@dataclass
class ProtocolResult:
    """Result tables of one protocol (plain DataFrames; ``main`` names the main one) and
    notes for the report."""

    protocol: str
    tables: dict[str, pd.DataFrame]
    main: str
    notes: dict[str, Any] = field(default_factory=dict)
    runs_table: str = ""  # the per-run rows behind the main table's summaries (repeats)

    def rows(self) -> list[dict]:
        return self.tables[self.main].to_dict(orient="records")


def saturated_mask(df: pd.DataFrame) -> np.ndarray:
    m = np.zeros(len(df), dtype=bool)
    if "saturation_gain" in df:
        m |= df["saturation_gain"].to_numpy(dtype=float) < 1.0 - 1e-9
    if "saturated" in df:
        m |= df["saturated"].to_numpy(dtype=bool)
    return m


#: set by :func:`including_unfinished` (``munin report --include-unfinished``, ``munin validate
#: --include-unfinished``)
_INCLUDE_UNFINISHED: contextvars.ContextVar[bool] = contextvars.ContextVar("munin_include_unfinished", default=False)


def no_run_left(protocol: str, n_runs: int, table: str) -> InputError:
    """The error of an analysis whose every run was left out of its table ``table`` (each
    warned about with the reason): with --include-unfinished a run that ended early is read,
    and then found too short. One line, exit 2 (it was a traceback: the empty table has no
    columns to select by)."""
    return InputError(f"{protocol}: no run left to analyse: {'the run was' if n_runs == 1 else f'all {n_runs} runs were'} "
                      f"left out of the {table} table (warned above)")


@contextlib.contextmanager
def including_unfinished(on: bool = True):
    """Within this block :func:`load_runs` keeps unfinished and damaged runs (with a warning)."""
    tok = _INCLUDE_UNFINISHED.set(bool(on))
    try:
        yield
    finally:
        _INCLUDE_UNFINISHED.reset(tok)


class LoadedRuns(list):
    """:func:`load_runs`' answer: a list of ``(meta, samples, plan)``, with ``left_out``: one
    ``{"run_id", "run_dir", "state", "end_reason", "why"}`` per run it did not keep, and
    ``unfinished``: the same for each run it kept although it is not fit for a results table
    (``--include-unfinished``), so a report can say which."""

    left_out: list
    unfinished: list

    def __init__(self, *args):
        super().__init__(*args)
        self.left_out = []
        self.unfinished = []


def left_out_entry(run_id: str, run_dir, state: str, end_reason: str, why: str) -> dict:
    """One entry of :attr:`LoadedRuns.left_out` / ``unfinished`` (and of a report's list)."""
    return {"run_id": str(run_id), "run_dir": str(run_dir), "state": str(state), "end_reason": str(end_reason), "why": str(why)}


def run_verdict(r) -> str:
    """Why a run read by :func:`munin_cli.logs.load_run` is not fit for a results table (""
    if it is): killed or still running, stopped early, or damaged files."""
    reason = str(r.meta.get("end_reason", "running"))
    if r.damaged:
        return "damaged (" + "; ".join(r.problems[:2]) + (f"; {len(r.problems) - 2} more" if len(r.problems) > 2 else "") + ")"
    if reason == "running":
        return "unfinished (killed, or still running)"
    if reason != "completed":
        return f"ended early ({reason})"
    return ""


def _unfit_log(d: Path, protocol: str | None):
    """``(run data, plan, None)`` of a run folder whose ``run.toml`` can be analysed, else
    ``(None or run data, None, (state, why))``: no run.toml, one that cannot be read (not UTF-8,
    not TOML), of another protocol than ``protocol``, without a ``[plan]`` or with a damaged
    one (its error names the file and key)."""
    from munin_cli.logs import RUN_FILE, load_run

    f = Path(d) / RUN_FILE
    if not f.is_file():
        return None, None, ("damaged", f"{f}: missing")
    try:
        r = load_run(d)
    except InputError as exc:
        return None, None, ("damaged", str(exc))
    got = r.meta.get("protocol")
    if protocol is not None and got != protocol:
        return r, None, ("other protocol", f"a run of protocol {got!r}, not {protocol!r}")
    try:
        return r, plan_of(r.meta, str(r.run_dir / RUN_FILE)), None
    except InputError as exc:
        return r, None, ("damaged", str(exc))


def load_runs(run_dirs: Sequence[str | Path], *, include_unfinished: bool | None = None, protocol: str | None = None) -> LoadedRuns:
    """``(meta, samples, plan)`` of each run folder; on hardware the lead-in is cut off and
    times start at the plan's t = 0. Unreadable parts are skipped with one warning naming the
    file. Runs that did not complete (killed, stopped early) or are damaged are left out with a
    warning (listed in ``left_out``) unless ``include_unfinished`` (default: the
    :func:`including_unfinished` block's setting), which keeps them, warned about. A run
    whose ``run.toml`` is missing, cannot be read, has no ``[plan]`` or a damaged one, or is of
    another protocol than ``protocol`` (when given) cannot be analysed at all: it is left out
    with one warning in any case."""
    from munin_cli.errors import warn

    keep_all = _INCLUDE_UNFINISHED.get() if include_unfinished is None else bool(include_unfinished)
    out = LoadedRuns()
    for d in run_dirs:
        r, plan, unfit = _unfit_log(Path(d), protocol)
        if unfit is not None:
            rid = str(r.meta.get("run_id", Path(d).name)) if r is not None else Path(d).name
            warn(f"run {rid}: {unfit[1]}: left out of the results")
            out.left_out.append(left_out_entry(rid, r.run_dir if r is not None else d, unfit[0],
                                               r.meta.get("end_reason", "") if r is not None else "", unfit[1]))
            continue
        meta, df = r.meta, r.samples
        why = run_verdict(r)
        if why:
            rid = str(meta.get("run_id", Path(d).name))
            # killed or stopped early: unfinished (a run whose log is whole may still have stopped early)
            entry = left_out_entry(rid, r.run_dir, "damaged" if r.damaged else "unfinished", meta.get("end_reason", "running"), why)
            if not keep_all:
                warn(f"run {rid}: {why}: left out of the results (--include-unfinished of `munin report` or "
                     "`munin validate` keeps it)")
                out.left_out.append(entry)
                continue
            warn(f"run {rid}: {why}: included as asked (--include-unfinished)")
            out.unfinished.append(entry)
        c = plan.controller
        t0 = float(getattr(c, "lead_in_s", 0.0)) if plan.device.is_hardware else 0.0
        if len(df) and "t_s" in df:
            t = df["t_s"].to_numpy(dtype=float)
            rel = t - t[0]
            if t0 > 0 or t[0] != 0.0:
                keep = rel >= t0 - 1e-9
                df = df[keep].reset_index(drop=True)
                df["t_s"] = rel[keep] - t0
        out.append((meta, df, plan))
    return out


def group_runs(runs_dir: str | Path, group: str) -> list[Path]:
    """The run folders under ``runs_dir`` whose ``[plan.labels] validation`` is ``group``, one
    per ``validation_index``, in order; run folders whose run.toml cannot be read are skipped
    with one warning each. An index with several runs (a validation resumed after a run that
    did not complete, a copied run folder) has the run the validation itself used: the first
    that completed, else the newest; a duplicate that completed too is warned about. One
    warning names the indices missing from the sequence."""
    from munin_cli.errors import warn
    from munin_cli.logs import list_runs, read_meta

    by_index: dict[int, list[tuple[bool, Path]]] = {}
    unreadable = 0
    for r in list_runs(runs_dir):  # (in the order of their ids: of their start)
        try:
            meta = read_meta(r["path"])
        except InputError as exc:
            unreadable += 1
            warn(f"{exc}; run skipped")
            continue
        plan = meta.get("plan", {})
        lab = plan.get("labels", {}) if isinstance(plan, Mapping) else {}
        if not isinstance(lab, Mapping):
            continue
        idx = lab.get("validation_index", 0)
        if group and lab.get("validation") == group:
            i = int(idx) if isinstance(idx, int) and not isinstance(idx, bool) else 0
            by_index.setdefault(i, []).append((meta.get("end_reason") == "completed", Path(r["path"])))
    out = []
    for i in sorted(by_index):
        runs = by_index[i]
        chosen = next((p for done, p in runs if done), runs[-1][1])
        out.append(chosen)
        others = [p.name for _, p in runs if p != chosen]
        if any(done for done, p in runs if p != chosen):  # (a run a resume ran again is no news)
            warn(f"validation {group}: duplicate index {i}: {count(len(runs), 'run')} ({chosen.name}, {', '.join(others)}); "
                 f"the first that completed, {chosen.name}, is read")
    missing = [i for i in range(max(by_index) + 1) if i not in by_index] if by_index else []
    if missing:
        unread = (f"; {count(unreadable, 'run folder')} under {runs_dir} {'has' if unreadable == 1 else 'have'} no readable "
                  "run.toml (warned above)") if unreadable else ""
        warn(f"validation {group}: {count(len(missing), 'run')} missing from the sequence (indices {missing}){unread}")
    return out


def reference_csv(name: str):
    import pandas as pd

    return pd.read_csv(REFERENCE_DIR / name)


def reference_toml() -> dict:
    return tomllib.loads((REFERENCE_DIR / "thesis_reference.toml").read_text(encoding="utf-8"))
