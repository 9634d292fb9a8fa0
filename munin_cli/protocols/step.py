"""Step protocol (thesis ch 6-1, fig 6-1, appendix B): the computed-torque position controller.

Plan: with the force estimate off, one run per (gain set, coordinate): start at rest at
``-step/2`` on that coordinate, the reference jumps to ``+step/2`` at ``step_at_s``. Gain sets:

- the appendix-B grid: KPd = scale x KPd,max for scale in (1, 0.2, 0.01) (eqs B-2..B-4) times
  damping ratio zeta in (1, 0.5, 0.2), KDd = 2 zeta sqrt(KPd Md), full controller;
- the fig 6-1 comparison at eqs 6-5..6-7: the full controller, without mass compensation
  (``M(p) Md^-1`` bypassed) and without mass and friction compensation.

Analysis (from the logs only), per run, in the stepped coordinate ``a`` with the measured pose
``p`` (forward kinematics of the encoders, what the hardware has) and the step ``s``:

- ``overshoot_pct``: ``100 * max(0, max_t (p_a - p_a,start) / s - 1)`` after the jump;
- ``rise_s``: time from 10 % to 90 % of the step (first crossings);
- ``settling_s``: time after the jump until ``p_a`` stays within ``settle_band * s`` of the
  reference (NaN: it never does within the run);
- ``steady_error``: mean of ``p_ref,a - p_a`` over the last ``steady_window_s`` [rad or m];
- ``cross_<b>_peak``: largest ``|p_b - p_b,start|`` in each other coordinate [rad or m], and
  ``cross_coupling_peak``: the largest of them relative to that coordinate's own step size
  (dimensionless, so theta and x/y can be compared);
- ``saturated_pct``: share of ticks after the jump with the motor saturation gain < 1 (or
  currents clipped by the device);
- ``rms_from_ideal``: RMS over the run of ``p_a - p_a,ideal`` [rad or m], the ideal being the
  desired linear dynamics ``Md pddot = KPd (p_ref - p) - KDd pdot`` simulated exactly (ZOH
  of the reference at the sample time) from the same start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from munin_cli.errors import warn
from munin_cli.plan import RunPlan
from munin_cli.protocols.stats import MinDifference, summarize
from munin_cli.protocols.coverage import tick_indices, window_coverage
from munin_cli.protocols.common import (
    AXES,
    no_run_left,
    PDOT_HAT_COLUMNS,
    POSE_COLUMNS,
    REF_COLUMNS,
    ProtocolResult,
    Reader,
    repeats_and_compare,
    segment,
    read_protocol_file,
    saturated_mask,
)

NAME = "step"
VARIANTS = ("full", "no_mass", "no_mass_no_friction")
_KEYS = ("name", "axes", "steps", "md", "step_at_s", "duration_s", "settle_band", "steady_window_s", "grid", "comparison", "safety",
         "repeats", "compare")
#: the practically relevant differences of a campaign comparison (protocol file [compare])
COMPARE_DEFAULTS = {
    "cross_coupling_peak": MinDifference(abs=0.003, rel=0.2),
    "rms_from_ideal": MinDifference(abs=1e-4, rel=0.2),
}
#: the condition of a row and the measured quantities (summaries over the repeats)
KEYS = ("axis", "group", "kpd_scale", "kpd", "kdd", "zeta", "variant", "step")
QUANTITIES = ("overshoot_pct", "rise_s", "settling_s", "steady_error", "cross_theta_peak", "cross_x_peak", "cross_y_peak",
              "cross_coupling_peak", "saturated_pct", "rms_from_ideal", "missing_fraction", "max_gap_s")
_SAFETY_KEYS = ("max_speed_m_s", "max_angular_speed_rad_s", "max_joint_speed_rad_s", "workspace_margin_m", "workspace_margin_rad")


@dataclass(frozen=True)
class StepConfig:
    source: str
    text: str
    axes: tuple[str, ...]
    steps: tuple[float, float, float]
    md: tuple[float, float, float]
    step_at_s: float
    duration_s: float
    settle_band: float
    steady_window_s: float
    kpd_max: tuple[float, float, float]
    kpd_scales: tuple[float, ...]
    zetas: tuple[float, ...]
    cmp_kpd: tuple[float, float, float]
    cmp_kdd: tuple[float, float, float]
    cmp_md: tuple[float, float, float]
    variants: tuple[str, ...]
    safety: Mapping[str, float] = field(default_factory=dict)
    repeats: int = 1
    compare: Mapping[str, Any] = field(default_factory=lambda: dict(COMPARE_DEFAULTS))


def parse(data: Mapping, source: str = "<memory>", text: str = "") -> StepConfig:
    r = Reader(source)
    r.no_unknown(data, _KEYS)
    grid = data.get("grid", {})
    cmp_ = data.get("comparison", {})
    safety = data.get("safety", {})
    for name, tbl in (("grid", grid), ("comparison", cmp_), ("safety", safety)):
        if not isinstance(tbl, Mapping):
            raise r.fail(name, "a table")
    r.no_unknown(grid, ("kpd_max", "kpd_scales", "zetas"), "grid.")
    r.no_unknown(cmp_, ("kpd", "kdd", "md", "variants"), "comparison.")
    r.no_unknown(safety, _SAFETY_KEYS, "safety.")
    cfg = StepConfig(
        source=source,
        text=text,
        axes=r.strings(data, "axes", AXES, default=AXES),
        steps=r.vector(data, "steps", 3, default=(0.5, 0.05, 0.05), positive=True),
        md=r.vector(data, "md", 3, default=(6.389e-5, 0.2, 0.2), positive=True),
        step_at_s=r.number(data, "step_at_s", default=0.05, nonneg=True),
        duration_s=r.number(data, "duration_s", default=1.5, positive=True),
        settle_band=r.number(data, "settle_band", default=0.02, positive=True),
        steady_window_s=r.number(data, "steady_window_s", default=0.2, positive=True),
        kpd_max=r.vector(grid, "kpd_max", 3, default=(0.4, 3158.0, 3158.0), nonneg=True, prefix="grid."),
        kpd_scales=r.numbers(grid, "kpd_scales", default=(1.0, 0.2, 0.01), positive=True, prefix="grid.") if grid.get("kpd_scales", None) != [] else (),
        zetas=r.numbers(grid, "zetas", default=(1.0, 0.5, 0.2), positive=True, prefix="grid.") if grid.get("zetas", None) != [] else (),
        cmp_kpd=r.vector(cmp_, "kpd", 3, default=(0.085, 640.0, 640.0), nonneg=True, prefix="comparison."),
        cmp_kdd=r.vector(cmp_, "kdd", 3, default=(0.0023, 11.3, 11.3), nonneg=True, prefix="comparison."),
        cmp_md=r.vector(cmp_, "md", 3, default=(6.39e-5, 0.2, 0.2), positive=True, prefix="comparison."),
        variants=r.strings(cmp_, "variants", VARIANTS, default=VARIANTS, prefix="comparison.") if cmp_.get("variants", None) != [] else (),
        safety={k: r.number(safety, k, positive=k.startswith("max"), nonneg=True, prefix="safety.") for k in safety},
        **dict(zip(("repeats", "compare"), repeats_and_compare(r, data, COMPARE_DEFAULTS))),
    )
    if cfg.step_at_s + cfg.steady_window_s >= cfg.duration_s:
        raise r.fail("duration_s", f"more than step_at_s + steady_window_s = {cfg.step_at_s + cfg.steady_window_s:g} s", cfg.duration_s)
    if not cfg.settle_band < 1:
        raise r.fail("settle_band", "a share of the step below 1", cfg.settle_band)
    return cfg


def load_config(path: str | Path) -> StepConfig:
    data, text = read_protocol_file(path, NAME)
    return parse(data, str(path), text)


def config_from_meta(meta: Mapping) -> StepConfig:
    pf = meta.get("protocol_file") or {}
    import tomllib

    return parse(tomllib.loads(pf.get("contents", "")), str(pf.get("path", "<run.toml>")), pf.get("contents", ""))


def kdd_for(kpd: Sequence[float], md: Sequence[float], zeta: float) -> tuple[float, float, float]:
    """``KDd = 2 zeta sqrt(KPd Md)`` per coordinate."""
    return tuple(2.0 * zeta * math.sqrt(k * m) for k, m in zip(kpd, md))  # type: ignore[return-value]


def _variant_options(variant: str) -> dict:
    return {
        "full": dict(mass_compensation=True, friction_compensation=True),
        "no_mass": dict(mass_compensation=False, friction_compensation=True),
        "no_mass_no_friction": dict(mass_compensation=False, friction_compensation=False),
    }[variant]


def plan(cfg: StepConfig) -> list[RunPlan]:
    """Grid runs first (scale, zeta, axis), then the comparison (variant, axis)."""
    specs: list[RunPlan] = []

    def one(name, axis, md, kp, kd, variant, labels):
        i = AXES.index(axis)
        p0 = [0.0, 0.0, 0.0]
        p0[i] = -0.5 * cfg.steps[i]
        p1 = list(p0)
        p1[i] = 0.5 * cfg.steps[i]
        specs.append(
            segment(
                NAME,
                name=name,
                duration_s=cfg.duration_s,
                p0=tuple(p0),
                md=tuple(md),
                kd=tuple(kd),
                kp=tuple(kp),
                force_estimate=False,
                references=((0.0, tuple(p0)), (cfg.step_at_s, tuple(p1))),
                labels={"axis": axis, "variant": variant, "step": cfg.steps[i], **labels},
                **_variant_options(variant),
            )
        )

    for scale in cfg.kpd_scales:
        kp = tuple(scale * k for k in cfg.kpd_max)
        for zeta in cfg.zetas:
            kd = kdd_for(kp, cfg.md, zeta)
            for axis in cfg.axes:
                one(f"grid-k{scale:g}-z{zeta:g}-{axis}", axis, cfg.md, kp, kd, "full",
                    {"group": "grid", "kpd_scale": scale, "zeta": zeta})
    for variant in cfg.variants:
        zeta_cmp = [kd / (2 * math.sqrt(k * m)) if k > 0 else math.nan for k, kd, m in zip(cfg.cmp_kpd, cfg.cmp_kdd, cfg.cmp_md)]
        for axis in cfg.axes:
            i = AXES.index(axis)
            one(f"cmp-{variant}-{axis}", axis, cfg.cmp_md, cfg.cmp_kpd, cfg.cmp_kdd, variant,
                {"group": "comparison", "kpd_scale": cfg.cmp_kpd[i] / cfg.kpd_max[i] if cfg.kpd_max[i] else math.nan,
                 "zeta": zeta_cmp[i]})
    return specs


# ----------------------------------------------------------------------------- ideal response
def ideal_response(t: np.ndarray, ref: np.ndarray, p0: float, md: float, kp: float, kd: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity of ``md pdd = kp (ref - p) - kd pd`` from ``(p0, 0)`` at the
    samples ``t`` with the reference ``ref`` held from each sample to the next (exact ZOH).
    The samples need not be uniform (a hardware log misses ticks): each interval uses the
    transition matrix of its own length."""
    from scipy.linalg import expm

    n = len(t)
    pos = np.empty(n)
    vel = np.empty(n)
    if n == 0:
        return pos, vel
    A = np.array([[0.0, 1.0], [-kp / md, -kd / md]])
    B = np.array([0.0, kp / md])
    big = np.zeros((3, 3))
    big[:2, :2] = A
    big[:2, 2] = B
    steps: dict[float, tuple[float, ...]] = {}
    keys = [round(d, 12) for d in np.diff(np.asarray(t, dtype=float)).tolist()]
    r = np.asarray(ref, dtype=float).tolist()
    # plain floats (a 2x2 product per sample; numpy's per-call cost was 8 ms per run)
    x0, x1 = float(p0), 0.0
    P, V = [0.0] * n, [0.0] * n
    for k in range(n):
        P[k], V[k] = x0, x1
        if k == n - 1:
            break
        key = keys[k]
        c = steps.get(key)
        if c is None:
            E = expm(big * key)
            c = steps[key] = (float(E[0, 0]), float(E[0, 1]), float(E[1, 0]), float(E[1, 1]), float(E[0, 2]), float(E[1, 2]))
        a00, a01, a10, a11, b0, b1 = c
        rk = r[k]
        x0, x1 = a00 * x0 + a01 * x1 + b0 * rk, a10 * x0 + a11 * x1 + b1 * rk
    pos[:] = P
    vel[:] = V
    return pos, vel


# ----------------------------------------------------------------------------- analysis
def run_series(df: pd.DataFrame, spec: RunPlan) -> dict[str, Any]:
    """Time, measured pose, velocity estimate, reference, ideal response and saturation of
    one step run (what the metrics and the figures use)."""
    t = df["t_s"].to_numpy(dtype=float)
    p = df[list(POSE_COLUMNS)].to_numpy(dtype=float)
    v = df[list(PDOT_HAT_COLUMNS)].to_numpy(dtype=float)
    ref = df[list(REF_COLUMNS)].to_numpy(dtype=float)
    i = AXES.index(spec.labels["axis"])
    ideal_p, ideal_v = ideal_response(t, ref[:, i], spec.device.start_pose[i], spec.controller.md[i], spec.controller.kp[i], spec.controller.kd[i])
    return {"t": t, "p": p, "v": v, "ref": ref, "axis": i, "ideal_p": ideal_p, "ideal_v": ideal_v, "sat": saturated_mask(df)}


def step_metrics(df: pd.DataFrame, spec: RunPlan, cfg: StepConfig) -> dict[str, Any]:
    s = run_series(df, spec)
    t, p, ref, i = s["t"], s["p"], s["ref"], s["axis"]
    step = float(spec.labels["step"])
    t_step = spec.controller.references[1][0]
    after = t >= t_step - 1e-9
    start = np.array(spec.device.start_pose)
    norm = (p[:, i] - start[i]) / step
    na, ta = norm[after], t[after]
    overshoot = 100.0 * max(0.0, float(np.max(na)) - 1.0) if na.size else math.nan

    def first_cross(level):
        idx = np.nonzero(na >= level)[0]
        return float(ta[idx[0]]) if idx.size else math.nan

    rise = first_cross(0.9) - first_cross(0.1)
    err = np.abs(p[after, i] - ref[after, i])
    outside = np.nonzero(err > cfg.settle_band * step)[0]
    if not outside.size:
        settling = 0.0
    elif outside[-1] == len(err) - 1:
        settling = math.nan
    else:
        settling = float(ta[outside[-1] + 1] - t_step)
    win = t >= t[-1] - cfg.steady_window_s + 1e-12
    steady = float(np.mean(ref[win, i] - p[win, i]))
    cross = {}
    rel = []
    for j, name in enumerate(AXES):
        if j == i:
            cross[f"cross_{name}_peak"] = math.nan
            continue
        pk = float(np.max(np.abs(p[:, j] - start[j])))
        cross[f"cross_{name}_peak"] = pk
        rel.append(pk / cfg.steps[j])
    sat = s["sat"][after]
    rms = float(np.sqrt(np.mean((p[:, i] - s["ideal_p"]) ** 2)))
    lab = spec.labels
    return {
        "axis": lab["axis"],
        "group": lab.get("group", ""),
        "kpd_scale": float(lab.get("kpd_scale", math.nan)),
        "kpd": float(spec.controller.kp[i]),
        "kdd": float(spec.controller.kd[i]),
        "zeta": float(lab.get("zeta", math.nan)),
        "variant": lab["variant"],
        "step": step,
        "overshoot_pct": overshoot,
        "rise_s": rise,
        "settling_s": settling,
        "steady_error": steady,
        **cross,
        "cross_coupling_peak": max(rel) if rel else math.nan,
        "saturated_pct": 100.0 * float(np.mean(sat)) if sat.size else 0.0,
        "rms_from_ideal": rms,
    }


def analyze(runs: Sequence[tuple[dict, pd.DataFrame, RunPlan]], cfg: StepConfig) -> ProtocolResult:
    rows = []
    for meta, df, spec in runs:
        dt = float(meta.get("sample_time_s", 1e-3))
        cov = window_coverage(tick_indices(df["t_s"].to_numpy(dtype=float), dt), 0, int(round(spec.duration_s / dt)), dt)
        if not cov.ok:
            warn(f"run {meta.get('run_id', '?')}: left out of the step table: {cov.problem()}")
            continue
        row = step_metrics(df, spec, cfg)
        # times (rise, settling) are read from the samples present: to within the longest gap
        row["missing_fraction"] = cov.missing_fraction
        row["max_gap_s"] = cov.max_gap_s
        row["repeat"] = int(spec.labels.get("repeat", 0))
        row["run_id"] = meta.get("run_id", "")
        row["friction_compensation_active"] = bool(spec.controller.friction_compensation and meta.get("friction_table"))
        rows.append(row)
    if not rows:
        raise no_run_left(NAME, len(runs), "step")
    per_run = pd.DataFrame(rows)
    steps = summarize(per_run, KEYS, QUANTITIES)
    if len(per_run):
        steps["friction_compensation_active"] = per_run.groupby(list(KEYS), sort=False, dropna=False)["friction_compensation_active"].any().to_numpy()
    cmp_ = steps[steps.group == "comparison"] if len(steps) else steps
    summary = []
    for axis in AXES:
        sub = cmp_[cmp_.axis == axis].set_index("variant")
        if sub.empty:
            continue
        row = {"axis": axis}
        for v in VARIANTS:
            row[f"cross_coupling_{v}"] = float(sub.cross_coupling_peak.get(v, math.nan))
            row[f"rms_from_ideal_{v}"] = float(sub.rms_from_ideal.get(v, math.nan))
        summary.append(row)
    tables = {"steps": steps, "steps_runs": per_run, "comparison_summary": pd.DataFrame(summary)}
    fr_active = bool(steps.friction_compensation_active.any()) if len(steps) else False
    return ProtocolResult(NAME, tables, "steps", notes={"friction_table_used": fr_active, "compare": dict(cfg.compare)},
                          runs_table="steps_runs")


JSON_FIELDS = ("axis", "kpd", "zeta", "variant", "overshoot_pct", "settling_s", "steady_error", "cross_coupling_peak",
               "saturated_pct", "rms_from_ideal")
