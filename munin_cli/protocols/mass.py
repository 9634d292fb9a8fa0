"""Mass protocol (thesis ch 6-3, fig 6-3, table 6-2): the rendered desired mass on springs.

Plan: one run per (axis, Md): KPd = KDd = 0 on x and y (theta held, see protocols/mass.toml),
force estimate on, two springs of ``spring_N_m`` anchored at ``-+anchor_distance_m`` on the
axis under test (rest length zero: 2k in x and in y), start at rest ``release_m`` off the
equilibrium on that axis, released at t = 0.

Dominant frequency (:func:`dominant_frequency`): the measured position on the axis minus its
mean, times a Hann window, FFT zero-padded to ``zero_pad`` x the run length (next power of 2);
the peak bin of the magnitude (below one period per record excluded) and its two neighbours, parabola through their log
magnitudes (Gaussian interpolation: exact for a Gaussian-shaped peak, a fraction of a bin off
for a Hann-windowed sinusoid, far less after zero padding). The thesis reports the dominant
FFT frequency without saying how it was read; its resolution with 30 s of data is 0.2 rad/s.

Decay (:func:`fit_damped_sine`): least-squares fit of ``A exp(-s t) cos(w t + phi) + c``
(variable projection: only ``s`` and ``w`` iterated) started from the FFT frequency;
``decay_1_s = s`` (envelope ``exp(-s t)``), and the fitted ``w`` as a second frequency
estimate.

Predicted (:func:`predicted`): the dominant mode of the discrete closed loop of one axis
(:func:`munin_cli.control.predict.spring_mode`) with the run's observer gains and filter,
the model's mass ``M(0)_ii`` and the springs' stiffness: what the estimator's design alone
makes of ``sqrt(k / Md)``. What remains between the measured and the predicted frequency is
what the device adds (friction, quantization, mass mismatch, coupling).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from munin_cli.errors import warn
from munin_cli.protocols.common import AXES, POSE_COLUMNS, ProtocolResult, Reader, no_run_left, read_protocol_file, repeats_and_compare, segment
from munin_cli.plan import RunPlan
from munin_cli.protocols.stats import MinDifference, summarize
from munin_cli.protocols.coverage import tick_indices, window_coverage

NAME = "mass"
_KEYS = ("name", "axes", "md_kg", "spring_N_m", "anchor_distance_m", "release_m", "duration_s", "md_theta", "kpd_theta",
         "kdd_theta", "zero_pad", "repeats", "compare")
COMPARE_DEFAULTS = {"dominant_rad_s": MinDifference(rel=0.01)}
KEYS = ("md_kg", "axis", "k_N_m")
QUANTITIES = ("expected_rad_s", "predicted_rad_s", "dominant_rad_s", "error_pct", "predicted_error_pct", "dominant_vs_predicted_pct",
              "fit_rad_s", "decay_1_s", "predicted_decay_1_s", "m_model_kg", "missing_fraction", "max_gap_s")
JSON_FIELDS = ("md_kg", "axis", "expected_rad_s", "predicted_rad_s", "dominant_rad_s", "error_pct")
WINDOW = "Hann"
INTERPOLATION = "parabolic on the log magnitude of the peak bin and its two neighbours"


@dataclass(frozen=True)
class MassConfig:
    source: str
    text: str
    axes: tuple[str, ...]
    md_kg: tuple[float, ...]
    spring_N_m: float
    anchor_distance_m: float
    release_m: float
    duration_s: float
    md_theta: float
    kpd_theta: float
    kdd_theta: float
    zero_pad: int
    repeats: int = 1
    compare: Mapping[str, Any] = field(default_factory=lambda: dict(COMPARE_DEFAULTS))

    @property
    def k_total_N_m(self) -> float:
        return 2.0 * self.spring_N_m


def parse(data: Mapping, source: str = "<memory>", text: str = "") -> MassConfig:
    r = Reader(source)
    r.no_unknown(data, _KEYS)
    zp = data.get("zero_pad", 8)
    if isinstance(zp, bool) or not isinstance(zp, int) or not 1 <= zp <= 64:
        raise r.fail("zero_pad", "an integer in 1..64", zp)
    cfg = MassConfig(
        source=source,
        text=text,
        axes=r.strings(data, "axes", ("x", "y"), default=("x", "y")),
        md_kg=r.numbers(data, "md_kg", default=(0.2, 1.0, 6.0), positive=True),
        spring_N_m=r.number(data, "spring_N_m", default=59.0, positive=True),
        anchor_distance_m=r.number(data, "anchor_distance_m", default=0.1, positive=True),
        release_m=r.number(data, "release_m", default=0.02),
        duration_s=r.number(data, "duration_s", default=8.0, positive=True),
        md_theta=r.number(data, "md_theta", default=6.389e-5, positive=True),
        kpd_theta=r.number(data, "kpd_theta", default=0.085, nonneg=True),
        kdd_theta=r.number(data, "kdd_theta", default=0.0023, nonneg=True),
        zero_pad=zp,
        **dict(zip(("repeats", "compare"), repeats_and_compare(r, data, COMPARE_DEFAULTS))),
    )
    if not 0 < abs(cfg.release_m) <= 0.05:
        raise r.fail("release_m", "an offset with 0 < |offset| <= 0.05 m", cfg.release_m)
    return cfg


def load_config(path: str | Path) -> MassConfig:
    data, text = read_protocol_file(path, NAME)
    return parse(data, str(path), text)


def config_from_meta(meta: Mapping) -> MassConfig:
    pf = meta.get("protocol_file") or {}
    return parse(tomllib.loads(pf.get("contents", "")), str(pf.get("path", "<run.toml>")), pf.get("contents", ""))


def plan(cfg: MassConfig) -> list[RunPlan]:
    specs = []
    for axis in cfg.axes:
        i = AXES.index(axis)
        for md in cfg.md_kg:
            p0 = [0.0, 0.0, 0.0]
            p0[i] = cfg.release_m
            d = cfg.anchor_distance_m
            anchors = ((-d, 0.0), (d, 0.0)) if axis == "x" else ((0.0, -d), (0.0, d))
            specs.append(
                segment(
                NAME,
                    name=f"mass-{axis}-md{md:g}",
                    duration_s=cfg.duration_s,
                    p0=tuple(p0),
                    md=(cfg.md_theta, md, md),
                    kd=(cfg.kdd_theta, 0.0, 0.0),
                    kp=(cfg.kpd_theta, 0.0, 0.0),
                    force_estimate=True,
                    references=((0.0, (0.0, 0.0, 0.0)),),
                    springs=tuple((cfg.spring_N_m, a) for a in anchors),
                    labels={"axis": axis, "md_kg": md, "k_total_N_m": cfg.k_total_N_m, "zero_pad": cfg.zero_pad},
                )
            )
    return specs


# ----------------------------------------------------------------------------- estimators
def spectrum(x: np.ndarray, dt: float, zero_pad: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(angular frequencies [rad/s], magnitude) of the Hann-windowed, mean-removed ``x``,
    zero-padded to the next power of two >= ``zero_pad * len(x)``."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    nfft = 1 << max(0, int(math.ceil(math.log2(max(zero_pad * n, 2)))))
    w = np.hanning(n)
    X = np.fft.rfft((x - x.mean()) * w, nfft)
    freqs = 2.0 * math.pi * np.fft.rfftfreq(nfft, dt)
    return freqs, np.abs(X) * 2.0 / w.sum()


def dominant_frequency(x: np.ndarray, dt: float, zero_pad: int = 8) -> float:
    """Dominant angular frequency [rad/s] of ``x`` sampled at ``dt`` (see the module
    docstring: Hann window, zero padding, parabolic interpolation on the log magnitude)."""
    freqs, mag = spectrum(x, dt, zero_pad)
    # below one period per record the spectrum is the window's own leakage of the mean/drift
    kmin = max(1, int(math.ceil((len(freqs) - 1) * 2 / max(len(x), 1))))
    k = int(np.argmax(mag[kmin:])) + kmin
    if k <= 0 or k >= len(mag) - 1:
        return float(freqs[k])
    a, b, c = np.log(mag[k - 1] + 1e-300), np.log(mag[k] + 1e-300), np.log(mag[k + 1] + 1e-300)
    den = a - 2.0 * b + c
    delta = 0.5 * (a - c) / den if den != 0 else 0.0
    return float(freqs[k] + delta * (freqs[1] - freqs[0]))


def fit_damped_sine(t: np.ndarray, x: np.ndarray, w0: float) -> dict:
    """Least-squares ``A exp(-s t) cos(w t + phi) + c``; returns w, decay (s), A, phi, c and the
    RMS residual (NaN values if the fit fails).

    Variable projection (Golub and Pereyra): the model is ``exp(-s t) (a cos w t + b sin w t)
    + c``, linear in ``(a, b, c)``; for each ``(s, w)`` those come from a linear least-squares
    solve, and only ``(s, w)`` are iterated (from ``(0.1, w0)``, the FFT frequency). The phase
    is no longer a nonlinear unknown, so no set of phase starts is needed: the four starts of
    the former full five-parameter fit reached the same optimum (frequency within 2e-9, RMS
    within 2e-12 on a campaign's 30 mass runs) in 10x the time. ``A = hypot(a, b)``, ``phi =
    atan2(-b, a)`` in [-pi, pi], always for the reported ``w >= 0``."""
    from scipy.optimize import least_squares

    t = np.asarray(t, dtype=float) - float(t[0])
    x = np.asarray(x, dtype=float)
    ones = np.ones_like(t)

    def basis(q):
        s, w = q
        e = np.exp(-s * t)
        wt = w * t
        return np.column_stack([e * np.cos(wt), e * np.sin(wt), ones])

    def res(q):
        B = basis(q)
        beta = np.linalg.lstsq(B, x, rcond=None)[0]
        return B @ beta - x

    nan = {"w_rad_s": math.nan, "decay_1_s": math.nan, "amplitude": math.nan, "phase": math.nan, "offset": math.nan, "rms": math.nan}
    try:
        sol = least_squares(res, [0.1, w0], x_scale=[1.0, max(abs(w0), 1e-3)])
        s, w = float(sol.x[0]), abs(float(sol.x[1]))  # cos and sin of -w t: the same fit, b's sign flipped
        B = basis((s, w))
        a, b, c = np.linalg.lstsq(B, x, rcond=None)[0]
    except (ValueError, np.linalg.LinAlgError):
        return nan
    if not (math.isfinite(s) and math.isfinite(w) and np.isfinite([a, b, c]).all()):
        return nan
    r = B @ np.array([a, b, c]) - x
    return {"w_rad_s": w, "decay_1_s": s, "amplitude": float(math.hypot(a, b)), "phase": float(math.atan2(-b, a)), "offset": float(c),
            "rms": float(np.sqrt(np.mean(r**2)))}


def observer_from_meta(meta: Mapping):
    """The :class:`ObserverDesign` a run used (``[observer_gains]`` of its run.toml), with its
    estimator and law (issue 14; older runs: the thesis' structure)."""
    from munin_cli.control.observer import ObserverDesign

    return ObserverDesign.from_dict(meta["observer_gains"])


def predicted(design, params, axis: int, md: float, k: float):
    """Dominant closed-loop mode (predict.spring_mode) for the model mass at p = 0."""
    from munin_cli.control.predict import axis_masses, spring_mode
    from munin_cli.model.dynamics import MuninModel

    m = axis_masses(MuninModel(params), (0.0, 0.0, 0.0))[axis]
    return spring_mode(design, axis, m=m, md=md, k_spring=k), m


def device_from_meta(meta: Mapping):
    """The device file a run used (for the predicted frequency). A warning says when its
    contents are no longer the ones the run recorded (sha256 in run.toml), or when it has
    moved and the checkout's device file stands in: the prediction may then be of another
    device."""
    import sys

    from munin_cli.errors import InputError
    from munin_cli.model.params import load_device

    dev = meta.get("device", {})
    path, sha = dev.get("file", ""), dev.get("sha256", "")
    run = meta.get("run_id", "?")
    try:
        params = load_device(path)
    except InputError:
        fallback = Path(__file__).resolve().parents[2] / "data" / "devices" / "munin.toml"
        print(f"munin: warning: run {run}: device file {path!r} is not readable; predicted frequencies use {fallback}", file=sys.stderr)
        return load_device(fallback)
    if sha and params.sha256 != sha:
        print(f"munin: warning: run {run}: {path} changed since the run (sha256 {sha[:12]} then, {params.sha256[:12]} now); "
              "predicted frequencies use its current contents", file=sys.stderr)
    return params


def measure(t: np.ndarray, x: np.ndarray, dt: float, duration_s: float, expected_rad_s: float, zero_pad: int = 8):
    """Dominant frequency and damped-sine fit of one run's position ``x`` at times ``t``:
    ``({"dominant_rad_s", "fit"}, coverage)``, or ``(None, coverage)`` when the samples do not
    cover the run (``coverage.RULE`` over ``[0, duration_s)``, gaps at most 1/20 of the period
    ``2 pi / expected_rad_s``). The spectrum needs the tick grid: gaps are filled by linear
    interpolation."""
    ks = tick_indices(t, dt)
    n_ticks = int(round(duration_s / dt))
    cov = window_coverage(ks, 0, n_ticks, dt, max_gap_s=2.0 * math.pi / expected_rad_s / 20.0)
    if not cov.ok:
        return None, cov
    inside = (ks >= 0) & (ks < n_ticks)
    t, x, ks = t[inside], x[inside], ks[inside]
    if cov.n < n_ticks:
        t, x = np.arange(n_ticks) * dt, np.interp(np.arange(n_ticks), ks, x)
    dom = dominant_frequency(x, dt, zero_pad)
    return {"dominant_rad_s": dom, "fit": fit_damped_sine(t, x, dom)}, cov


def analyze(runs: Sequence[tuple[dict, pd.DataFrame, RunPlan]], cfg: MassConfig | None = None, params=None) -> ProtocolResult:
    rows = []
    dev_cache: dict = {}
    for meta, df, spec in runs:
        lab = spec.labels
        i = AXES.index(lab["axis"])
        md, k = float(lab["md_kg"]), float(lab["k_total_N_m"])
        dt = float(meta.get("sample_time_s", 1e-3))
        expected = math.sqrt(k / md)
        meas, cov = measure(df["t_s"].to_numpy(dtype=float), df[POSE_COLUMNS[i]].to_numpy(dtype=float), dt,
                            spec.duration_s, expected, int(lab.get("zero_pad", 8)))
        if meas is None:
            warn(f"run {meta.get('run_id', '?')}: left out of the mass table: {cov.problem()}")
            continue
        dom, fit = meas["dominant_rad_s"], meas["fit"]
        p = params
        if p is None:
            key = meta.get("device", {}).get("file", "")
            if key not in dev_cache:
                dev_cache[key] = device_from_meta(meta)
            p = dev_cache[key]
        mode, m = predicted(observer_from_meta(meta), p, i, md, k)
        pred = mode.damped_frequency_rad_s
        rows.append({
            "md_kg": md,
            "axis": lab["axis"],
            "k_N_m": k,
            "expected_rad_s": expected,
            "predicted_rad_s": pred,
            "dominant_rad_s": dom,
            "error_pct": 100.0 * (dom - expected) / expected,
            "predicted_error_pct": 100.0 * (pred - expected) / expected,
            "dominant_vs_predicted_pct": 100.0 * (dom - pred) / pred if pred > 0 else math.nan,
            "fit_rad_s": fit["w_rad_s"],
            "decay_1_s": fit["decay_1_s"],
            "predicted_decay_1_s": mode.decay_rate_1_s,
            "m_model_kg": m,
            "missing_fraction": cov.missing_fraction,
            "max_gap_s": cov.max_gap_s,
            "repeat": int(lab.get("repeat", 0)),
            "run_id": meta.get("run_id", ""),
        })
    if not rows:
        raise no_run_left(NAME, len(runs), "mass")
    per_run = pd.DataFrame(rows)
    table = summarize(per_run, KEYS, QUANTITIES)
    # the thesis' layout: one row per Md, x and y side by side
    wide = []
    for md in sorted(table.md_kg.unique()) if len(table) else []:
        sub = table[table.md_kg == md].set_index("axis")
        row = {"md_kg": md, "expected_rad_s": float(sub.expected_rad_s.iloc[0])}
        for a in ("x", "y"):
            if a in sub.index:
                row[f"dominant_{a}_rad_s"] = float(sub.loc[a, "dominant_rad_s"])
                row[f"error_{a}_pct"] = float(sub.loc[a, "error_pct"])
                row[f"predicted_{a}_rad_s"] = float(sub.loc[a, "predicted_rad_s"])
        wide.append(row)
    return ProtocolResult(NAME, {"desired_mass": table, "desired_mass_runs": per_run, "table_6_2": pd.DataFrame(wide)}, "desired_mass",
                          notes={"window": WINDOW, "interpolation": INTERPOLATION,
                                 "compare": dict(cfg.compare if cfg is not None else COMPARE_DEFAULTS)}, runs_table="desired_mass_runs")
