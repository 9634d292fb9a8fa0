"""Bandwidth protocol (issue 14): the force estimate's frequency response against the
simulator's true wrench, beside the design's prediction.

Plan: one run per axis (``axes``): the controller renders the protocol file's admittance
(``md``, ``kd``, ``kp``, reference the start pose 0); for ``rest_s`` nothing pushes (the rms
of ``W_ext_hat`` there, mean removed, after 0.5 s, is the estimate's noise at rest); then a
periodic multisine (:class:`munin_cli.sim.environment.MultisineWrench`, fixed random phases)
with ``rms`` on that axis only, for ``periods + 1`` periods (faded in over the first half
period, which the analysis leaves out with the whole first period).

Analysis (:func:`h1`): the first period settles; for each later period the DFT of the true
wrench ``x`` (``w_ext_true_*``) and of the estimate ``y`` (``w_ext_hat_*``) at the excited
lines; ``H1 = sum Y X* / sum |X|^2``, coherence ``|sum Y X*|^2 / (sum |X|^2 sum |Y|^2)``.
Whole periods on the tick grid: no window, no leakage.

Predicted (:func:`predicted_response`): ``G`` of the run's design
(:func:`munin_cli.control.predict.design_loop` with the model mass at p = 0 and the rendered
admittance), times ``exp(j w Ts / 2)``: the simulator applies the environment's wrench at the
middle of each period (plant.py), while the log samples it at the tick. Reported: the -3 dB
bandwidth (first line below -3 dB, interpolated in log f; ``inf`` when none up to f1), gain
[dB] and phase [deg] errors at 1, 5, 10 Hz and their largest magnitude up to 10 Hz over the
lines with coherence >= ``min_coherence``, the rms noise at rest.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from munin_cli.errors import InputError
from munin_cli.plan import RunPlan, ScriptedWrench
from munin_cli.protocols.common import AXES, ProtocolResult, Reader, W_HAT_COLUMNS, W_TRUE_COLUMNS, read_protocol_file, segment

NAME = "bandwidth"
#: (no ``repeats`` and no ``[compare]``: one run per axis, and no campaign compares bandwidths; a file
#: that sets them is refused rather than having them ignored)
_KEYS = ("name", "axes", "f0_Hz", "f1_Hz", "period_s", "n_lines", "periods", "rms", "rest_s", "md", "kd", "kp", "min_coherence")
CHECK_HZ = (1.0, 5.0, 10.0)
JSON_FIELDS = ("axis", "bandwidth_hz", "predicted_bandwidth_hz", "gain_err_1hz_db", "phase_err_1hz_deg", "gain_err_5hz_db",
               "phase_err_5hz_deg", "gain_err_10hz_db", "phase_err_10hz_deg", "max_gain_err_db", "max_phase_err_deg",
               "rest_noise_rms", "min_coherence_10hz")


@dataclass(frozen=True)
class BandwidthConfig:
    source: str
    text: str
    axes: tuple[str, ...]
    f0_Hz: float
    f1_Hz: float
    period_s: float
    n_lines: int
    periods: int
    rms: tuple[float, float, float]
    rest_s: float
    md: tuple[float, float, float]
    kd: tuple[float, float, float]
    kp: tuple[float, float, float]
    min_coherence: float

    @property
    def duration_s(self) -> float:
        return self.rest_s + (self.periods + 1) * self.period_s


def parse(data: Mapping, source: str = "<memory>", text: str = "") -> BandwidthConfig:
    r = Reader(source)
    r.no_unknown(data, _KEYS)
    cfg = BandwidthConfig(
        source=source, text=text,
        axes=r.strings(data, "axes", AXES, default=("x", "y")),
        f0_Hz=r.number(data, "f0_Hz", default=0.2, positive=True),
        f1_Hz=r.number(data, "f1_Hz", default=50.0, positive=True),
        period_s=r.number(data, "period_s", default=10.0, positive=True),
        n_lines=r.integer(data, "n_lines", default=40, lo=1, hi=400),
        periods=r.integer(data, "periods", default=3, lo=1, hi=100),
        rms=r.vector(data, "rms", 3, default=(0.004, 1.5, 1.5), nonneg=True),  # type: ignore[arg-type]
        rest_s=r.number(data, "rest_s", default=3.0, positive=True),
        md=r.vector(data, "md", 3, default=(6.389e-5, 0.5, 0.5), positive=True),  # type: ignore[arg-type]
        kd=r.vector(data, "kd", 3, default=(0.0023, 10.0, 10.0), nonneg=True),  # type: ignore[arg-type]
        kp=r.vector(data, "kp", 3, default=(0.085, 100.0, 100.0), nonneg=True),  # type: ignore[arg-type]
        min_coherence=r.number(data, "min_coherence", default=0.9, nonneg=True),
    )
    if not cfg.f1_Hz > cfg.f0_Hz:
        raise r.fail("f1_Hz", f"a frequency above f0_Hz = {cfg.f0_Hz:g}", cfg.f1_Hz)
    if cfg.rest_s <= 0.5:
        raise r.fail("rest_s", "a time > 0.5 s (the noise is taken after 0.5 s)", cfg.rest_s)
    return cfg


def load_config(path: str | Path) -> BandwidthConfig:
    data, text = read_protocol_file(path, NAME)
    return parse(data, str(path), text)


def config_from_meta(meta: Mapping) -> BandwidthConfig:
    pf = meta.get("protocol_file") or {}
    return parse(tomllib.loads(pf.get("contents", "")), str(pf.get("path", "<run.toml>")), pf.get("contents", ""))


def plan(cfg: BandwidthConfig) -> list[RunPlan]:
    out = []
    for axis in cfg.axes:
        i = AXES.index(axis)
        rms = [0.0, 0.0, 0.0]
        rms[i] = cfg.rms[i]
        p = segment(NAME, name=f"bandwidth-{axis}", duration_s=cfg.duration_s, p0=(0.0, 0.0, 0.0), md=cfg.md, kd=cfg.kd, kp=cfg.kp,
                    references=((0.0, (0.0, 0.0, 0.0)),), labels={"axis": axis})
        w = ScriptedWrench(kind="multisine", wrench=tuple(rms), t_start_s=cfg.rest_s, t_end_s=cfg.duration_s + 1.0, f0_Hz=cfg.f0_Hz,
                           f1_Hz=cfg.f1_Hz, period_s=cfg.period_s, n_lines=cfg.n_lines,
                           ramp_s=0.5 * cfg.period_s)
        env = p.device.environment
        import dataclasses

        out.append(p.with_device(environment=dataclasses.replace(env, wrenches=(w,))))
    return out


def lines(cfg: BandwidthConfig) -> np.ndarray:
    from munin_cli.sim.environment import multisine_lines

    return np.asarray(multisine_lines(cfg.f0_Hz, cfg.f1_Hz, cfg.period_s, cfg.n_lines)[0])


def h1(x: np.ndarray, y: np.ndarray, dt: float, cfg: BandwidthConfig, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(frequencies [Hz], H1, coherence)`` at the multisine's lines (module docstring)."""
    f = lines(cfg)
    n = int(round(cfg.period_s / dt))
    k = np.rint(f * cfg.period_s).astype(int)
    i0 = int(np.searchsorted(t, cfg.rest_s + cfg.period_s - 0.5 * dt))
    sxy = np.zeros(len(f), dtype=complex)
    sxx = np.zeros(len(f))
    syy = np.zeros(len(f))
    used = 0
    for p in range(cfg.periods):
        a = i0 + p * n
        if a + n > len(x):
            break
        X = np.fft.rfft(x[a:a + n])[k]
        Y = np.fft.rfft(y[a:a + n])[k]
        sxy += Y * np.conj(X)
        sxx += np.abs(X) ** 2
        syy += np.abs(Y) ** 2
        used += 1
    if used == 0:
        raise InputError("bandwidth: the run has no whole multisine period after the settling one")
    H = sxy / sxx
    coh = np.abs(sxy) ** 2 / (sxx * syy)
    return f, H, coh


def predicted_response(design, params, axis: int, f_hz, md: float, kd: float, kp: float) -> np.ndarray:
    from munin_cli.control.predict import axis_masses, design_loop
    from munin_cli.model.dynamics import MuninModel

    m = axis_masses(MuninModel(params), (0.0, 0.0, 0.0))[axis]
    w = 2 * math.pi * np.asarray(f_hz, dtype=float)
    loop = design_loop(design, axis, m=m, md=md, kd=kd, kp=kp)
    return loop.force_estimate_response(w) * np.exp(0.5j * w * design.sample_time_s)


def bandwidth_of(f: np.ndarray, H: np.ndarray) -> float:
    g = np.abs(H)
    below = np.nonzero(g < 1 / math.sqrt(2))[0]
    if not len(below):
        return math.inf
    j = int(below[0])
    if j == 0:
        return float(f[0])
    lf = np.log10(f[j - 1]) + (np.log10(f[j]) - np.log10(f[j - 1])) * (g[j - 1] - 1 / math.sqrt(2)) / (g[j - 1] - g[j])
    return float(10**lf)


def analyze(runs: Sequence[tuple[dict, pd.DataFrame, RunPlan]], cfg: BandwidthConfig | None = None, params=None) -> ProtocolResult:
    from munin_cli.protocols.mass import device_from_meta, observer_from_meta

    rows, curves = [], []
    for meta, df, spec in runs:
        c = cfg or config_from_meta(meta)
        axis = spec.labels["axis"]
        i = AXES.index(axis)
        dt = float(meta.get("sample_time_s", 1e-3))
        t = df["t_s"].to_numpy(dtype=float)
        t = t - t[0]
        x = df[W_TRUE_COLUMNS[i]].to_numpy(dtype=float)
        y = df[W_HAT_COLUMNS[i]].to_numpy(dtype=float)
        f, H, coh = h1(x, y, dt, c, t)
        design = observer_from_meta(meta)
        p = params if params is not None else device_from_meta(meta)
        G = predicted_response(design, p, i, f, c.md[i], c.kd[i], c.kp[i])
        gerr = 20 * np.log10(np.abs(H)) - 20 * np.log10(np.abs(G))
        perr = np.degrees(np.angle(H / G))
        rest = (t >= 0.5) & (t < c.rest_s)
        noise = float(np.std(y[rest])) if rest.any() else math.nan
        ok = (f <= 10.0 + 1e-9) & (coh >= c.min_coherence)
        row = {"axis": axis, "estimator": design.estimator, "law": design.law, "observer": design.name,
               "bandwidth_hz": bandwidth_of(f, H), "predicted_bandwidth_hz": bandwidth_of(f, G)}
        for fc in CHECK_HZ:
            j = int(np.argmin(np.abs(f - fc)))
            tag = f"{fc:g}hz"
            row[f"gain_{tag}_db"] = float(20 * np.log10(abs(H[j])))
            row[f"phase_{tag}_deg"] = float(np.degrees(np.angle(H[j])))
            row[f"gain_err_{tag}_db"] = float(gerr[j])
            row[f"phase_err_{tag}_deg"] = float(perr[j])
            row[f"coherence_{tag}"] = float(coh[j])
        row["max_gain_err_db"] = float(np.max(np.abs(gerr[ok]))) if ok.any() else math.nan
        row["max_phase_err_deg"] = float(np.max(np.abs(perr[ok]))) if ok.any() else math.nan
        row["min_coherence_10hz"] = float(np.min(coh[f <= 10.0 + 1e-9]))
        row["lines_checked"] = int(ok.sum())
        row["rest_noise_rms"] = noise
        row["run_id"] = meta.get("run_id", "")
        rows.append(row)
        for fj, Hj, Gj, cj in zip(f, H, G, coh):
            curves.append({"axis": axis, "frequency_hz": float(fj), "gain_db": float(20 * np.log10(abs(Hj))),
                           "phase_deg": float(np.degrees(np.angle(Hj))), "predicted_gain_db": float(20 * np.log10(abs(Gj))),
                           "predicted_phase_deg": float(np.degrees(np.angle(Gj))), "coherence": float(cj)})
    return ProtocolResult(NAME, {"bandwidth": pd.DataFrame(rows), "response": pd.DataFrame(curves)}, "bandwidth",
                          notes={"estimate": "H1 over whole periods, no window", "check_hz": list(CHECK_HZ)})
