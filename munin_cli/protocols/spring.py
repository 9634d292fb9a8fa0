"""Spring protocol (thesis ch 6-2, table 6-1): static estimation of the external force.

Plan: one run per axis (x, y). Springs (``springs_per_axis`` of ``spring_N_m`` in parallel,
rest length zero) join the handle to an anchor; the controller (eq 5-4, force estimate on)
holds the handle at its start with stiff KPd, KDd; the anchor steps through
``anchor_offsets_m.<axis>`` (relative to the start), one hold of ``settle_s + window_s`` each.

Analysis (logs only): for hold ``h`` the window is its last ``window_s``. Means over the
window: the estimate ``w_ext_hat`` on the axis, the measured pose ``p`` (encoders), and on the
simulator the true external force ``w_ext_true``. The real force of a hold is the spring model
at the measured pose, ``F_h = k_total (a_h - p_h)`` (what the lab can compute: known spring
constant and anchor, measured handle position). Each row is one anchor step ``h-1 -> h``, as
the thesis compares force differences:

- ``real_force_N = F_h - F_{h-1}``, ``estimate_N = W_hat_h - W_hat_{h-1}``,
  ``error_N = estimate - real``, ``error_pct = 100 error / real``;
- ``true_force_N``: the same difference of the simulator's true force (NaN on hardware) and
  ``error_true_pct = 100 (estimate - true) / true``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import pandas as pd

from munin_cli.errors import InputError, warn
from munin_cli.protocols.common import (
    AXES,
    no_run_left,
    POSE_COLUMNS,
    W_HAT_COLUMNS,
    W_TRUE_COLUMNS,
    ProtocolResult,
    Reader,
    read_protocol_file,
    repeats_and_compare,
    segment,
)
from munin_cli.protocols.step import kdd_for
from munin_cli.plan import RunPlan
from munin_cli.protocols.stats import MinDifference, summarize
from munin_cli.protocols.coverage import tick_indices, window_coverage

NAME = "spring"
_KEYS = ("name", "axes", "dither_m", "dither_hz", "spring_N_m", "springs_per_axis", "anchor_offsets_m", "settle_s", "window_s", "md", "kpd", "zeta",
         "repeats", "compare")
COMPARE_DEFAULTS = {"estimate_N": MinDifference(abs=0.05)}
KEYS = ("axis", "step", "anchor_from_m", "anchor_to_m")
QUANTITIES = ("real_force_N", "estimate_N", "error_N", "error_pct", "true_force_N", "error_true_pct")
JSON_FIELDS = ("axis", "real_force_N", "estimate_N", "error_pct", "true_force_N")


@dataclass(frozen=True)
class SpringConfig:
    source: str
    text: str
    axes: tuple[str, ...]
    spring_N_m: float
    springs_per_axis: tuple[int, int]
    anchor_offsets_m: Mapping[str, tuple[float, ...]]
    settle_s: float
    window_s: float
    md: tuple[float, float, float]
    kpd: tuple[float, float, float]
    zeta: float
    dither_m: float = 0.0
    dither_hz: float = 0.0
    repeats: int = 1
    compare: Mapping[str, Any] = field(default_factory=lambda: dict(COMPARE_DEFAULTS))

    @property
    def hold_s(self) -> float:
        return self.settle_s + self.window_s


def parse(data: Mapping, source: str = "<memory>", text: str = "") -> SpringConfig:
    r = Reader(source)
    r.no_unknown(data, _KEYS)
    axes = r.strings(data, "axes", ("x", "y"), default=("x", "y"))
    from munin_cli.limits import PROTOCOL

    spa = data.get("springs_per_axis", [2, 1])
    rng = PROTOCOL["springs_per_axis"]  # (a fuzzed file with 33335481 springs filled the memory planning them)
    if not isinstance(spa, list) or len(spa) != 2 or any(isinstance(n, bool) or not isinstance(n, int) or not rng.ok(n) for n in spa):
        raise r.fail("springs_per_axis", f"2 integers in [{rng.lo:g}, {rng.hi:g}] (x, y)", spa)
    offs = data.get("anchor_offsets_m", {})
    if not isinstance(offs, Mapping):
        raise r.fail("anchor_offsets_m", "a table with lists x and y")
    r.no_unknown(offs, ("x", "y"), "anchor_offsets_m.")
    anchors = {}
    for a in axes:
        v = r.numbers(offs, a, prefix="anchor_offsets_m.")
        if len(v) < 2:
            raise r.fail(f"anchor_offsets_m.{a}", "at least 2 anchor positions", list(v))
        if any(abs(x) > 0.08 for x in v):
            raise r.fail(f"anchor_offsets_m.{a}", "offsets within +-0.08 m", list(v))
        anchors[a] = v
    return SpringConfig(
        source=source,
        text=text,
        axes=axes,
        spring_N_m=r.number(data, "spring_N_m", default=59.0, positive=True),
        springs_per_axis=(int(spa[0]), int(spa[1])),
        anchor_offsets_m=anchors,
        settle_s=r.number(data, "settle_s", default=0.4, positive=True),
        window_s=r.number(data, "window_s", default=0.3, positive=True),
        md=r.vector(data, "md", 3, default=(6.389e-5, 0.2, 0.2), positive=True),
        kpd=r.vector(data, "kpd", 3, default=(0.4, 3158.0, 3158.0), nonneg=True),
        zeta=r.number(data, "zeta", default=1.0, positive=True),
        dither_m=r.number(data, "dither_m", default=0.0, nonneg=True),
        dither_hz=r.number(data, "dither_hz", default=0.0, nonneg=True),
        **dict(zip(("repeats", "compare"), repeats_and_compare(r, data, COMPARE_DEFAULTS))),
    )


def load_config(path: str | Path) -> SpringConfig:
    data, text = read_protocol_file(path, NAME)
    return parse(data, str(path), text)


def config_from_meta(meta: Mapping) -> SpringConfig:
    pf = meta.get("protocol_file") or {}
    return parse(tomllib.loads(pf.get("contents", "")), str(pf.get("path", "<run.toml>")), pf.get("contents", ""))


def plan(cfg: SpringConfig) -> list[RunPlan]:
    specs = []
    kd = kdd_for(cfg.kpd, cfg.md, cfg.zeta)
    for axis in cfg.axes:
        i = AXES.index(axis)
        n = cfg.springs_per_axis[i - 1]
        offs = cfg.anchor_offsets_m[axis]

        def anchor(o):
            return (o, 0.0) if axis == "x" else (0.0, o)

        springs = tuple((cfg.spring_N_m, anchor(offs[0])) for _ in range(n))
        moves = tuple((h * cfg.hold_s, s, anchor(o)) for h, o in enumerate(offs) if h > 0 for s in range(n))
        specs.append(
            segment(
                NAME,
                name=f"spring-{axis}",
                duration_s=len(offs) * cfg.hold_s,
                p0=(0.0, 0.0, 0.0),
                md=cfg.md,
                kd=kd,
                kp=cfg.kpd,
                force_estimate=True,
                references=((0.0, (0.0, 0.0, 0.0)),),
                springs=springs,
                anchor_moves=moves,
                dither=tuple(cfg.dither_m if j == i else 0.0 for j in range(3)),
                dither_hz=cfg.dither_hz,
                labels={"axis": axis, "n_springs": n, "spring_N_m": cfg.spring_N_m, "anchor_offsets_m": list(offs),
                        "hold_s": cfg.hold_s, "window_s": cfg.window_s},
            )
        )
    return specs


def hold_means(df: pd.DataFrame, spec: RunPlan, sample_time_s: float) -> pd.DataFrame:
    """One row per hold: window means of estimate, pose, true force, and the model force.
    Raises :class:`InputError` when the samples do not cover a window (``coverage.RULE``)."""
    lab = spec.labels
    i = AXES.index(lab["axis"])
    t = df["t_s"].to_numpy(dtype=float)
    ks = tick_indices(t, sample_time_s)
    k_total = float(lab["n_springs"]) * float(lab["spring_N_m"])
    rows = []
    for h, off in enumerate(lab["anchor_offsets_m"]):
        t1 = (h + 1) * float(lab["hold_s"])
        k1 = int(round(t1 / sample_time_s))
        cov = window_coverage(ks, k1 - int(round(float(lab["window_s"]) / sample_time_s)), k1, sample_time_s)
        if not cov.ok:
            raise InputError(f"hold {h} (anchor {float(off):+g} m): {cov.problem()}")
        m = (t >= t1 - float(lab["window_s"]) - 1e-9) & (t < t1 - 1e-9)
        p = float(df[POSE_COLUMNS[i]].to_numpy()[m].mean())
        w_hat = float(df[W_HAT_COLUMNS[i]].to_numpy()[m].mean())
        w_true = float(df[W_TRUE_COLUMNS[i]].to_numpy()[m].mean()) if W_TRUE_COLUMNS[i] in df else math.nan
        rows.append({"axis": lab["axis"], "hold": h, "anchor_m": float(off), "p_m": p,
                     "model_force_N": k_total * (float(off) - p), "estimate_N": w_hat, "true_force_N": w_true,
                     "missing_fraction": cov.missing_fraction, "max_gap_s": cov.max_gap_s})
    return pd.DataFrame(rows)


def analyze(runs: Sequence[tuple[dict, pd.DataFrame, RunPlan]], cfg: SpringConfig | None = None) -> ProtocolResult:
    holds = []
    rows = []
    for meta, df, spec in runs:
        try:
            hm = hold_means(df, spec, float(meta.get("sample_time_s", 1e-3)))
        except InputError as exc:
            warn(f"run {meta.get('run_id', '?')}: left out of the static-force table: {exc}")
            continue
        hm["run_id"] = meta.get("run_id", "")
        holds.append(hm)
        for h in range(1, len(hm)):
            a, b = hm.iloc[h - 1], hm.iloc[h]
            real = b.model_force_N - a.model_force_N
            est = b.estimate_N - a.estimate_N
            true = b.true_force_N - a.true_force_N
            rows.append({
                "axis": f"p_{b.axis}",
                "step": h,
                "anchor_from_m": a.anchor_m,
                "anchor_to_m": b.anchor_m,
                "real_force_N": real,
                "estimate_N": est,
                "error_N": est - real,
                "error_pct": 100.0 * (est - real) / real if real != 0 else math.nan,
                "true_force_N": true,
                "error_true_pct": 100.0 * (est - true) / true if true != 0 and math.isfinite(true) else math.nan,
                "repeat": int(spec.labels.get("repeat", 0)),
                "run_id": meta.get("run_id", ""),
            })
    if not rows:
        raise no_run_left(NAME, len(runs), "static-force")
    per_run = pd.DataFrame(rows)
    table = summarize(per_run, KEYS, QUANTITIES)
    return ProtocolResult(NAME, {"static_force": table, "static_force_runs": per_run,
                                 "holds": pd.concat(holds, ignore_index=True) if holds else pd.DataFrame()}, "static_force",
                          notes={"compare": dict(cfg.compare if cfg is not None else COMPARE_DEFAULTS)}, runs_table="static_force_runs")
