"""Stable ranges of the admittance gains, from the ``[control_limits]`` section of the device file.

The thesis found them by trial on the Munin (ch 6-1, ch 8):

- ``kd_over_md_max``: ``Md^-1 KDd`` up to 156.5 (theta) and 250 1/s (x, y) (eqs 6-1, 6-2);
- ``kp_over_md_max``: ``Md^-1 KPd`` up to 6667.725 and 15790 1/s^2 (eqs 6-3, 6-4);
- ``md_min``: the desired mass down to 0.1 kg in x and y (ch 8); theta has no number in the
  thesis, the device file gives one (assumed: half the rendered inertia of appendix B).

Gains outside these ranges are refused on hardware unless forced, and warned about on the
simulator (:func:`enforce`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from typing import Mapping

from munin_cli.errors import InputError

AXES = ("theta", "x", "y")
_KEYS = ("kd_over_md_max", "kp_over_md_max", "md_min")

# the thesis' values, used when a device file has no [control_limits] section
THESIS_LIMITS = {
    "kd_over_md_max": (156.5, 250.0, 250.0),
    "kp_over_md_max": (6667.725, 15790.0, 15790.0),
    "md_min": (3.2e-5, 0.1, 0.1),
}


@dataclass(frozen=True)
class ControlLimits:
    kd_over_md_max: tuple[float, float, float]
    kp_over_md_max: tuple[float, float, float]
    md_min: tuple[float, float, float]
    source: str = "thesis defaults"


def parse_control_limits(section: Mapping | None, source: str = "<memory>") -> ControlLimits:
    """Validate a ``[control_limits]`` table (None: the thesis' values)."""
    if section is None:
        return ControlLimits(**THESIS_LIMITS)  # type: ignore[arg-type]
    for k in section:
        if k not in _KEYS:
            raise InputError(f"{source}: key 'control_limits.{k}': expected one of {', '.join(_KEYS)} (unknown key)")
    vals = {}
    for k in _KEYS:
        if k not in section:
            raise InputError(f"{source}: key 'control_limits.{k}': expected a list of 3 numbers > 0 (theta, x, y) (missing)")
        v = section[k]
        if (
            not isinstance(v, list)
            or len(v) != 3
            or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in v)
            or any(not (math.isfinite(float(e)) and float(e) > 0) for e in v)
        ):
            raise InputError(f"{source}: key 'control_limits.{k}': expected a list of 3 numbers > 0 (theta, x, y), got {v!r}")
        vals[k] = tuple(float(e) for e in v)
    return ControlLimits(**vals, source=source)  # type: ignore[arg-type]


def limits_of_device(device) -> ControlLimits:
    """The control limits of a loaded :class:`~munin_cli.model.params.Device`."""
    return parse_control_limits(device.extra.get("control_limits"), device.source)


def check_basic(md, kd, kp) -> None:
    """Gains that no device can use: Md <= 0, negative damping or stiffness (always refused)."""
    for i, axis in enumerate(AXES):
        if not (math.isfinite(md[i]) and md[i] > 0):
            raise InputError(f"md: expected a desired mass/inertia > 0 for {axis}, got {md[i]!r}")
        if not (math.isfinite(kd[i]) and kd[i] >= 0):
            raise InputError(f"kd: expected a damping >= 0 for {axis}, got {kd[i]!r}")
        if not (math.isfinite(kp[i]) and kp[i] >= 0):
            raise InputError(f"kp: expected a stiffness >= 0 for {axis}, got {kp[i]!r}")


def violations(limits: ControlLimits, md, kd, kp) -> list[str]:
    """One line per gain outside the stable range (empty list: all inside)."""
    check_basic(md, kd, kp)
    out = []
    for i, axis in enumerate(AXES):
        if md[i] < limits.md_min[i]:
            out.append(f"{axis}: Md = {md[i]:g} below the minimum {limits.md_min[i]:g}")
        r = kd[i] / md[i]
        if r > limits.kd_over_md_max[i]:
            out.append(f"{axis}: Md^-1 KDd = {r:g} above the maximum {limits.kd_over_md_max[i]:g}")
        r = kp[i] / md[i]
        if r > limits.kp_over_md_max[i]:
            out.append(f"{axis}: Md^-1 KPd = {r:g} above the maximum {limits.kp_over_md_max[i]:g}")
    return out


def zwidth_violations(zmap: Mapping, md, kd, kp) -> list[str]:
    """Violations of a measured Z-width map (a limits file of ``munin explore-limits``) on its
    axis: Md outside the measured range, or the gain point outside the allowed radius along
    its ray (linear in log Md between the measured masses, linear in the ray angle)."""
    i = AXES.index(str(zmap["axis"]))
    mds = np.asarray(zmap["md_kg"], dtype=float)
    order = np.argsort(mds)
    mds = mds[order]
    phis = np.radians(np.asarray(zmap["phi_deg"], dtype=float))
    r_allowed = np.asarray(zmap["r_allowed"], dtype=float)[order]
    m, where = float(md[i]), f"{AXES[i]}"
    if not mds[0] - 1e-12 <= m <= mds[-1] + 1e-12:
        return [f"{where}: Md = {m:g} kg outside the mapped range {mds[0]:g}..{mds[-1]:g} kg of the Z-width map"]
    k = kp[i] / (m * float(zmap["kp_ref"]))
    d = kd[i] / (m * float(zmap["kd_ref"]))
    r = math.hypot(k, d)
    if r == 0.0:
        return []
    phi = math.atan2(d, k)
    lm = np.log(mds)
    per_ray = np.array([np.interp(math.log(m), lm, r_allowed[:, j]) for j in range(len(phis))])
    allowed = float(np.interp(phi, phis, per_ray))
    if r > allowed:
        return [f"{where}: (Md^-1 KPd, Md^-1 KDd) = ({kp[i] / m:g}, {kd[i] / m:g}) outside the simulated stable region "
                f"(radius {r:.3g} > {allowed:.3g} x the thesis box along {math.degrees(phi):.0f} deg)"]
    return []


def enforce(limits: ControlLimits, md, kd, kp, *, hardware: bool, force: bool, zmap: Mapping | None = None) -> list[str]:
    """Refuse (hardware, not forced: InputError naming the gain and the range) or return the
    warnings (simulator, or forced) for gains outside the stable ranges: the measured Z-width
    map ``zmap`` (the active limits file) on its axis when there is one, the device file's
    ``[control_limits]`` box otherwise (and on the other axes)."""
    if zmap is None:
        bad = violations(limits, md, kd, kp)
        source = f"{limits.source} ([control_limits])"
    else:
        i = AXES.index(str(zmap["axis"]))
        bad = [v for v in violations(limits, md, kd, kp) if not v.startswith(f"{AXES[i]}:")] + zwidth_violations(zmap, md, kd, kp)
        source = f"the Z-width map {zmap.get('limits_id', '')} on {AXES[i]}, {limits.source} elsewhere"
    if bad and hardware and not force:
        raise InputError(
            f"force: gains outside the stable range of {source}: "
            + "; ".join(bad)
            + " (refused on hardware unless forced)"
        )
    if zmap is not None and hardware:
        # allowed by the map but outside the box the thesis found on the device: the map is a
        # simulation of this device (a coarse one allows what a finer one would not), so say so
        beyond = [v for v in violations(limits, md, kd, kp) if v.startswith(f"{AXES[i]}:")]
        if beyond and not zwidth_violations(zmap, md, kd, kp):
            bad = bad + [f"{'; '.join(beyond)} ({limits.source} [control_limits]), allowed by the simulated Z-width map "
                         f"{zmap.get('limits_id', '')}: a simulation of this device, not a measurement on it (step the range on "
                         "the device first: munin explore-limits --device udp://...)"]
    return bad
