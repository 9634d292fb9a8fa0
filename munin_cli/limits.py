"""Physical ranges of every value munin reads (docs/limits.md is the table for users).

A device file, protocol file, scenario, observer file or command-line value outside its range
is bad input (exit 2) with one line naming the key (or the value's field, which the CLI turns
into its option) and the range. The ranges are wide: they keep out typos and values no device
of this kind has (a 1e308 current limit removes the software current limit; a 1e-300 s sample
time never ends a run; 1e11 ticks of speed window exhaust the memory), not unusual settings.

Pure data and small functions: no I/O, no imports from above ``munin_cli.errors``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from munin_cli.errors import InputError


@dataclass(frozen=True)
class Range:
    """``lo <= v <= hi`` (``lo_open``: ``lo < v``), in ``unit``."""

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False

    def ok(self, v: float) -> bool:
        return math.isfinite(v) and (v > self.lo if self.lo_open else v >= self.lo) and v <= self.hi

    def text(self) -> str:
        u = f" {self.unit}" if self.unit else ""
        return f"a value in {'(' if self.lo_open else '['}{_g(self.lo)}, {_g(self.hi)}]{u}"


def _g(v: float) -> str:
    if float(v).is_integer() and abs(v) < 1e9:
        return str(int(v))
    return f"{v:g}"


# ----------------------------------------------------------------------------- device file
#: device-file keys (dotted path with ``legN`` / ``legN_linkM`` written as ``leg*`` / ``leg*_link*``)
DEVICE: dict[str, Range] = {
    "sample_time": Range(1e-4, 0.02, "s"),
    "geometry.ee_half_length": Range(0.0, 0.5, "m", lo_open=True),
    "geometry.leg*.base": Range(-2.0, 2.0, "m"),
    "geometry.leg*.L1": Range(1e-3, 2.0, "m"),
    "geometry.leg*.L2": Range(1e-3, 2.0, "m"),
    "inertia.*.mass": Range(0.0, 50.0, "kg"),
    "inertia.*.com": Range(0.0, 2.0, "m"),
    "inertia.*.Izz": Range(0.0, 10.0, "kg m^2"),
    "inertia.joint2_mass": Range(0.0, 50.0, "kg"),
    "inertia.joint3_mass": Range(0.0, 50.0, "kg"),
    "actuation.gear_ratio": Range(0.01, 1000.0, ""),
    "actuation.torque_constant": Range(1e-4, 10.0, "N m/A", lo_open=False),
    "actuation.current_limit": Range(0.0, 100.0, "A", lo_open=True),
    "actuation.joint_inertia": Range(0.0, 1.0, "kg m^2"),
    "sensing.encoder_cpr": Range(1, 1 << 24, "counts per motor revolution"),
    "sensing.quadrature": Range(1, 16, ""),
    "workspace.theta": Range(-math.pi, math.pi, "rad"),
    "workspace.x": Range(-2.0, 2.0, "m"),
    "workspace.y": Range(-2.0, 2.0, "m"),
}

#: the device file's ``[safety]`` section (munin_cli/session.py reads it)
SAFETY: dict[str, Range] = {
    "workspace_margin_m": Range(0.0, 1.0, "m"),
    "workspace_margin_rad": Range(0.0, math.pi, "rad"),
    "max_speed_m_s": Range(0.0, 100.0, "m/s", lo_open=True),
    "max_angular_speed_rad_s": Range(0.0, 1000.0, "rad/s", lo_open=True),
    "max_joint_speed_rad_s": Range(0.0, 1000.0, "rad/s", lo_open=True),
    "speed_window": Range(1, 1000, "ticks"),
    "reply_timeout_s": Range(0.0, 1.0, "s", lo_open=True),
}


#: the device file's ``[homing]`` section (limit switches and the homing moves; docs/hardware.md);
#: ``leg*.side`` is +1 or -1, and ``current_limit`` must not exceed ``actuation.current_limit``
HOMING: dict[str, Range] = {
    "leg*.switch_angle": Range(-2 * math.pi, 2 * math.pi, "rad"),
    "current_limit": Range(0.0, 100.0, "A", lo_open=True),
    "speed": Range(0.0, 30.0, "rad/s", lo_open=True),
    "slow_speed": Range(0.0, 30.0, "rad/s", lo_open=True),
    "backoff": Range(0.0, 0.5, "rad"),
    "leg_timeout": Range(0.0, 3600.0, "s", lo_open=True),
}

#: the device file's ``[control_limits]`` section (stable ranges of the admittance gains per
#: axis theta, x, y; munin_cli/control/limits.py)
CONTROL_LIMITS: dict[str, tuple[Range, Range, Range]] = {
    "kd_over_md_max": (Range(0.0, 1e5, "1/(rad s)", lo_open=True), Range(0.0, 1e5, "1/s", lo_open=True),
                       Range(0.0, 1e5, "1/s", lo_open=True)),
    "kp_over_md_max": (Range(0.0, 1e8, "1/(rad s^2)", lo_open=True), Range(0.0, 1e8, "1/s^2", lo_open=True),
                       Range(0.0, 1e8, "1/s^2", lo_open=True)),
    "md_min": (Range(0.0, 10.0, "kg m^2", lo_open=True), Range(0.0, 100.0, "kg", lo_open=True), Range(0.0, 100.0, "kg", lo_open=True)),
}

#: the device file's ``[profiles.<name>]`` tables (the simulator's truth; munin_cli/sim/profiles.py
#: documents every key); lists of four are per actuated joint, each element in the range
PROFILE: dict[str, Range | tuple[Range, Range, Range]] = {
    "coulomb_pos_Nm": Range(0.0, 10.0, "N m"),
    "coulomb_neg_Nm": Range(0.0, 10.0, "N m"),
    "stribeck_ratio": Range(1.0, 100.0, ""),
    "stribeck_velocity_rad_s": Range(0.0, 100.0, "rad/s"),
    "viscous_Nms_rad": Range(0.0, 10.0, "N m s/rad"),
    "coulomb_scale": Range(0.0, 100.0, ""),
    "viscous_scale": Range(0.0, 100.0, ""),
    "encoder_phase_counts": Range(0.0, 1.0, "counts"),
    "current_noise_A": Range(0.0, 0.25, "A"),
    "friction_spread": Range(0.0, 0.2, ""),
    "start_pose_std": (Range(0.0, 0.1, "rad"), Range(0.0, 0.01, "m"), Range(0.0, 0.01, "m")),
    "start_joint_std_rad": Range(0.0, 0.1, "rad"),
    "body_scale.*": Range(0.0, 10.0, "", lo_open=True),
}


def _section_value(source: str, key: str, v: Any, r: Range | tuple) -> None:
    """One value of a device-file section (a number, or a list of numbers element by element;
    other types are left to the layer that reads the section) within ``r``."""
    vals = v if isinstance(v, list) else [v]
    for i, x in enumerate(vals):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            continue
        if isinstance(r, tuple):
            if len(vals) != 3:
                continue  # the layer refuses a vector of another length
            rng, axis = r[i], f" for {('theta', 'x', 'y')[i]}"
        else:
            rng, axis = r, ""
        if not rng.ok(float(x)):
            raise InputError(f"{source}: key '{key}': expected {rng.text()}{axis} (physical range, docs/limits.md), got {v!r}")


def check_device_sections(extra: Mapping[str, Any], source: str, current_limit_A: float | None = None) -> None:
    """The numbers of a device file's ``[homing]``, ``[control_limits]`` and every
    ``[profiles.<name>]`` table within their physical ranges (:data:`HOMING`,
    :data:`CONTROL_LIMITS`, :data:`PROFILE`), when the device file is loaded: an
    :class:`InputError` naming the file, the key and the value (exit 2). Unknown keys and
    types are left to the layer that reads the section."""
    import re

    homing = extra.get("homing")
    if isinstance(homing, Mapping):
        for k, v in homing.items():
            if isinstance(v, Mapping) and re.fullmatch(r"leg\d", str(k)):
                for kk, vv in v.items():
                    r = HOMING.get(f"leg*.{kk}")
                    if r is not None:
                        _section_value(source, f"homing.{k}.{kk}", vv, r)
            elif k in HOMING:
                _section_value(source, f"homing.{k}", v, HOMING[k])
        cl = homing.get("current_limit")
        if (current_limit_A is not None and isinstance(cl, (int, float)) and not isinstance(cl, bool)
                and math.isfinite(cl) and cl > current_limit_A):
            raise InputError(f"{source}: key 'homing.current_limit': expected at most actuation.current_limit "
                             f"({_g(current_limit_A)} A) (docs/limits.md), got {cl!r}")
    cls = extra.get("control_limits")
    if isinstance(cls, Mapping):
        for k, v in cls.items():
            if k in CONTROL_LIMITS:
                _section_value(source, f"control_limits.{k}", v, CONTROL_LIMITS[k])
    profiles = extra.get("profiles")
    if isinstance(profiles, Mapping):
        for name, tbl in profiles.items():
            if not isinstance(tbl, Mapping):
                continue
            for k, v in tbl.items():
                if k == "body_scale" and isinstance(v, Mapping):
                    for kk, vv in v.items():
                        _section_value(source, f"profiles.{name}.body_scale.{kk}", vv, PROFILE["body_scale.*"])
                elif k in PROFILE:
                    _section_value(source, f"profiles.{name}.{k}", v, PROFILE[k])


def device_range(path: str) -> Range | None:
    """The range of a device-file key path (``geometry.leg2.L1`` -> ``geometry.leg*.L1``)."""
    import re

    key = re.sub(r"leg\d", "leg*", path)
    if key.startswith("inertia.") and key.count(".") == 2:
        key = "inertia.*." + key.rsplit(".", 1)[1]
    return DEVICE.get(key)


# ----------------------------------------------------------------------------- protocol files
_TH, _XY = "theta", "x, y"

#: protocol and scenario keys by name: one Range for every element, or one per axis
#: (theta, x, y) for the workspace vectors
PROTOCOL: dict[str, Range | tuple[Range, Range, Range]] = {
    # durations and times
    **{k: Range(0.0, 3600.0, "s") for k in (
        "duration_s", "settle_s", "window_s", "rest_s", "period_s", "constant_velocity_s", "discard_s", "hold_s",
        "step_at_s", "steady_window_s", "lead_in_s", "t_s", "t_start_s", "t_end_s", "t_on_s", "t_off_s", "leg_timeout",
    )},
    # frequencies (the sample time's Nyquist frequency is checked where the sample time is known)
    **{k: Range(0.0, 500.0, "Hz") for k in (
        "f0_Hz", "f1_Hz", "dither_hz", "theta_hz", "xy_hz", "filter_hz", "velocity_filter_hz", "f_Hz",
    )},
    "md": (Range(1e-7, 10.0, "kg m^2"), Range(1e-3, 100.0, "kg"), Range(1e-3, 100.0, "kg")),
    "md_kg": Range(1e-3, 100.0, "kg"),
    "md_theta": Range(1e-7, 10.0, "kg m^2"),
    "kd": (Range(0.0, 100.0, "N m s/rad"), Range(0.0, 1e4, "N s/m"), Range(0.0, 1e4, "N s/m")),
    "kdd": (Range(0.0, 100.0, "N m s/rad"), Range(0.0, 1e4, "N s/m"), Range(0.0, 1e4, "N s/m")),
    "kdd_theta": Range(0.0, 100.0, "N m s/rad"),
    "kp": (Range(0.0, 1e3, "N m/rad"), Range(0.0, 1e6, "N/m"), Range(0.0, 1e6, "N/m")),
    "kpd": (Range(0.0, 1e3, "N m/rad"), Range(0.0, 1e6, "N/m"), Range(0.0, 1e6, "N/m")),
    "kpd_max": (Range(0.0, 1e3, "N m/rad"), Range(0.0, 1e6, "N/m"), Range(0.0, 1e6, "N/m")),
    "kpd_theta": Range(0.0, 1e3, "N m/rad"),
    "kpd_scales": Range(0.0, 100.0, ""),
    "zetas": Range(0.0, 10.0, ""),
    "zeta": Range(0.0, 10.0, ""),
    "filter_zeta": Range(0.0, 10.0, "", lo_open=True),
    "steps": (Range(0.0, 1.6, "rad"), Range(0.0, 0.2, "m"), Range(0.0, 0.2, "m")),
    "rms": (Range(0.0, 1.0, "N m"), Range(0.0, 50.0, "N"), Range(0.0, 50.0, "N")),
    "wrench": (Range(-10.0, 10.0, "N m"), Range(-200.0, 200.0, "N"), Range(-200.0, 200.0, "N")),
    "amplitude": (Range(-10.0, 10.0, "N m"), Range(-200.0, 200.0, "N"), Range(-200.0, 200.0, "N")),
    "pdot_ref": (Range(-30.0, 30.0, "rad/s"), Range(-5.0, 5.0, "m/s"), Range(-5.0, 5.0, "m/s")),
    "dither": (Range(0.0, 0.5, "rad"), Range(0.0, 0.05, "m"), Range(0.0, 0.05, "m")),
    "start_pose": (Range(-math.pi, math.pi, "rad"), Range(-2.0, 2.0, "m"), Range(-2.0, 2.0, "m")),
    "pose": (Range(-math.pi, math.pi, "rad"), Range(-2.0, 2.0, "m"), Range(-2.0, 2.0, "m")),
    "p_ref": (Range(-math.pi, math.pi, "rad"), Range(-2.0, 2.0, "m"), Range(-2.0, 2.0, "m")),
    "stiffness": (Range(0.0, 1e3, "N m/rad"), Range(0.0, 1e6, "N/m"), Range(0.0, 1e6, "N/m")),
    "damping": (Range(0.0, 100.0, "N m s/rad"), Range(0.0, 1e4, "N s/m"), Range(0.0, 1e4, "N s/m")),
    "spring_N_m": Range(0.0, 1e5, "N/m"),
    "stiffness_N_m": Range(0.0, 1e5, "N/m"),
    "anchor_distance_m": Range(0.0, 2.0, "m"),
    "springs_per_axis": Range(1, 10, "springs in parallel"),
    "release_m": Range(0.0, 0.5, "m"),
    "rest_length_m": Range(0.0, 2.0, "m"),
    "anchor_m": Range(-2.0, 2.0, "m"),
    "anchor": Range(-2.0, 2.0, "m"),
    "dither_m": Range(0.0, 0.05, "m"),
    "speeds_rad_s": Range(0.0, 30.0, "rad/s", lo_open=True),
    "range_margin_rad": Range(0.0, 1.0, "rad"),
    "run_shift_rad": Range(0.0, 1.0, "rad"),
    "kp_Nm_per_rad": Range(0.0, 1e3, "N m/rad"),
    "kd_Nm_s_per_rad": Range(0.0, 100.0, "N m s/rad"),
    "settle_band": Range(0.0, 1.0, "", lo_open=True),
    "min_coherence": Range(0.0, 1.0, ""),
    "max_speed_m_s": Range(0.0, 100.0, "m/s", lo_open=True),
    "max_angular_speed_rad_s": Range(0.0, 1000.0, "rad/s", lo_open=True),
    "max_joint_speed_rad_s": Range(0.0, 1000.0, "rad/s", lo_open=True),
    "workspace_margin_m": Range(0.0, 1.0, "m"),
    "workspace_margin_rad": Range(0.0, math.pi, "rad"),
    "n_lines": Range(1, 1000, ""),
    "periods": Range(1, 1000, ""),
    "zero_pad": Range(1, 64, ""),
    "runs": Range(1, 1000, ""),
}


def protocol_range(key: str, index: int | None = None, n: int | None = None) -> Range | None:
    """The range of a protocol or scenario key (element ``index`` of a vector of ``n``)."""
    r = PROTOCOL.get(key)
    if isinstance(r, tuple):
        if index is None or n != 3:
            return None
        return r[index]
    return r


def check_protocol_value(fail, key: str, v: float, index: int | None = None, n: int | None = None) -> None:
    """Raise ``fail(key, expected, got)`` if ``v`` is outside the key's range."""
    r = protocol_range(key, index, n)
    if r is not None and not r.ok(float(v)):
        what = r.text() + (f" for {('theta', 'x', 'y')[index]}" if index is not None and n == 3 else "")
        raise fail(key, what + " (docs/limits.md)", v)


# ----------------------------------------------------------------------------- runs (plans)
MAX_DURATION_S = 24 * 3600.0
MAX_SEED = 2**63 - 1


def _vec3(field: str, values: Sequence[float], ranges: tuple[Range, Range, Range], what: str) -> None:
    for i, (v, r) in enumerate(zip(values, ranges)):
        if not r.ok(float(v)):
            raise InputError(f"{field}: expected {what}: {('theta', 'x', 'y')[i]} {r.text()} (docs/limits.md), got {list(values)}",
                             field=field)


def check_plan(plan, params=None) -> None:
    """A plan's values within their physical ranges (the engine checks every plan of a batch
    before the first run): duration, seed, the admittance gains and references, and with the
    device's ``params`` the start pose and the references inside its workspace. Errors name
    the value's field."""
    d = float(plan.duration_s)
    if not (math.isfinite(d) and 0 < d <= MAX_DURATION_S):
        raise InputError(f"duration_s: expected a duration in (0, {MAX_DURATION_S:g}] s (docs/limits.md), got {plan.duration_s!r}",
                         field="duration_s")
    if params is not None and d < float(params.sample_time):
        raise InputError(f"duration_s: expected at least one sample time ({params.sample_time} s), got {plan.duration_s!r}",
                         field="duration_s")
    seed = plan.device.seed
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED):
        raise InputError(f"seed: expected an integer in [0, 2**63 - 1], got {seed!r}", field="seed")
    c = plan.controller
    if params is not None and _starts_at_its_pose(plan):
        check_in_workspace(params, plan.device.start_pose, "start_pose", "a start pose")
    if getattr(c, "kind", "") == "admittance":
        if c.md:
            _vec3("md", c.md, PROTOCOL["md"], "a desired mass/inertia")  # type: ignore[arg-type]
        if c.kd:
            _vec3("kd", c.kd, PROTOCOL["kd"], "a desired damping")  # type: ignore[arg-type]
        if c.kp:
            _vec3("kp", c.kp, PROTOCOL["kp"], "a desired stiffness")  # type: ignore[arg-type]
        refs = [tuple(c.p_ref)] if c.p_ref else []
        refs += [tuple(r[1]) for r in c.references]
        for p in refs:
            _vec3("p_ref", p, PROTOCOL["p_ref"], "a reference pose")  # type: ignore[arg-type]
            if params is not None:
                check_in_workspace(params, p, "p_ref", "a reference pose")
    if params is not None:
        fs = 0.5 / float(params.sample_time)
        for name in ("dither_hz", "velocity_filter_hz"):
            v = getattr(c, name, None)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v >= fs:
                raise InputError(f"{name}: expected a frequency below the Nyquist frequency {fs:g} Hz, got {v!r}", field=name)


def _starts_at_its_pose(plan) -> bool:
    """Whether the handle starts at the plan's ``start_pose`` (the simulator's initial pose)
    or is moved there first (a hardware lead-in); not in decoupled mode (joint angles) nor
    before homing (no pose)."""
    d = plan.device
    if d.decoupled or not d.homed:
        return False
    return not d.is_hardware or float(getattr(plan.controller, "lead_in_s", 0.0) or 0.0) > 0


def check_seed(seed: Any, field: str = "seed") -> int:
    """A seed of the simulator's randomness: an integer >= 0 (a bool is not one), else the one
    InputError every caller gives (``field``: a CLI option or a file's key)."""
    import numbers

    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise InputError(f"{field}: expected an integer >= 0, got {seed!r}", field=field)
    return int(seed)


def check_in_workspace(params, pose, field: str, what: str = "a pose") -> None:
    """``pose`` (theta, x, y) inside ``params``' workspace, else the one InputError every
    caller gives (``field`` names what the user set: a CLI option or a file's key)."""
    ws = params.workspace
    if not ws.contains(pose):
        raise InputError(f"{field}: expected {what} inside the workspace of {params.source} (theta {list(ws.theta)} rad, "
                         f"x {list(ws.x)} m, y {list(ws.y)} m), got {[float(v) for v in pose]}", field=field)


def check_number(field: str, v: Any, r: Range) -> float:
    """``v`` as a float within ``r`` or an :class:`InputError` naming ``field``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not r.ok(float(v)):
        raise InputError(f"{field}: expected {r.text()} (docs/limits.md), got {v!r}", field=field)
    return float(v)


def as_table(ranges: Mapping[str, Any]) -> list[tuple[str, str]]:
    """``(key, range text)`` rows (docs/limits.md is written from these and tested against them)."""
    out = []
    for k, r in ranges.items():
        if isinstance(r, tuple):
            out.append((k, "; ".join(f"{ax} {x.text()}" for ax, x in zip(("theta", "x", "y"), r))))
        else:
            out.append((k, r.text()))
    return out


# ----------------------------------------------------------------------------- docs/limits.md
_DOC_INTRO = "# Physical ranges\n\nEvery value munin reads has a physical range: device files, protocol and scenario files,\nobserver files, and the values of command-line options (which reach the engine as a run's\nplan). A value outside its range is bad input: exit 2, one line naming the file and key (or\nthe option) and the range, before anything runs; a protocol is checked completely when it is\nread, before its first run. The ranges are wide on purpose: they keep out typos and values no\ndevice of this kind has, not unusual settings (a `current_limit = 1e308` would remove the\nsoftware current limit; a `sample_time = 1e-300` would never end a run; a `speed_window =\n1e11` would exhaust the memory). The table is `munin_cli/limits.py`; tests/test_bounds.py\nchecks that this page lists every key there.\n\nNon-finite numbers (`nan`, `inf`) are refused everywhere. Files that are not UTF-8 text\n(binary files, other encodings, a folder) are exit 2 naming the file.\n"
_DOC_TAIL = "## Observer files\n\n| key | range |\n| --- | --- |\n| `sample_time_s` | as the device file's `sample_time` |\n| `natural_frequency_hz`, `filter_hz` | (0, Nyquist] Hz: below half the sampling frequency (500 Hz at 1 kHz) |\n| `damping_ratio` | [0, 10]; `filter_zeta` (0, 10] |\n| `L_pdot`, `L_pddot` | (0, 1e9] 1/s and (0, 1e12] 1/s^2 |\n| `filter_b`, `filter_a` | [-1e6, 1e6] (`filter_a[0] = 1`) |\n| `[estimator_params]`, `[law_params]` | finite, |v| <= 1e12 |\n\n## Runs (command-line options, plans)\n\nEvery plan of a batch is checked by the engine before the first run of the batch\n(`munin_cli.limits.check_plan`), whichever command made it:\n\n| value | option | range |\n| --- | --- | --- |\n| `duration_s` | `--duration` | (0, 86400] s, at least one sample time |\n| `seed` | `--seed` | an integer in [0, 2**63 - 1] |\n| `md`, `kd`, `kp` | `--md`, `--kd`, `--kp` | as `md`, `kd`, `kp` above (per axis theta, x, y) |\n| `p_ref` (and every reference of a schedule) | `--ref` | inside the device file's workspace |\n| `start_pose` (simulator; hardware: the lead-in's end) | `--pose` | inside the device file's workspace |\n| `dither_hz`, `velocity_filter_hz` | | below the Nyquist frequency of the device's sample time |\n\nA plan read back from a run's `run.toml` (`munin runs rerun`, the reports) has each key checked\nagainst the range of the protocol key of the same name above (`start_pose`, `kd`,\n`stiffness_N_m`, `wrench`, ...; `[plan.safety]` as the device file's `[safety]`), and a rerun\nchecks it as above with its device file: an error names the run.toml, the table and the key.\n\n"
_DOC_NOTES = {
    "device": "`leg*` is each of `leg1` .. `leg4`; `inertia.*` each body (`leg1_link1` .. `leg4_link2`, `ee`). A body's "
              "`com` must also lie within its link (0 .. link length). The workspace's corners and centre must assemble.",
    "safety": "Also the `[safety]` overrides of a protocol or scenario (`max_speed_m_s`, ...), and the `oscillation_*` "
              "keys (each in (0, 1e6)).",
    "homing": "`leg*` is each of `leg1` .. `leg4` (its `side` is +1 or -1). The homing `current_limit` must not exceed "
              "`actuation.current_limit`.",
    "control_limits": "Per axis (theta, x, y).",
    "profiles": "Every `[profiles.<name>]` table, whether or not the run uses it; lists of four (per actuated joint) "
                "element by element; `body_scale.*` is each factor of `[profiles.<name>.body_scale]`.",
    "protocol": "By key name, wherever the key appears (a protocol's top level or its tables, a scenario's `[[wrench]]`, "
                "`[[spring]]`, `[[hand]]` path waypoints, `[[reference]]`). Vectors of three are (theta, x, y). Integers "
                "such as `repeats` (1 .. 1000) keep their own ranges.",
}


def docs_page() -> str:
    """docs/limits.md (written from these tables: ``python -c "from munin_cli import limits;
    print(limits.docs_page(), end='')" > docs/limits.md``; tests/test_bounds.py checks it)."""
    out = [_DOC_INTRO]
    for title, table, note in (("Device file", DEVICE, "device"), ("Device file `[safety]`", SAFETY, "safety"),
                               ("Device file `[homing]`", HOMING, "homing"),
                               ("Device file `[control_limits]`", CONTROL_LIMITS, "control_limits"),
                               ("Device file `[profiles.<name>]`", PROFILE, "profiles"),
                               ("Protocol and scenario files", PROTOCOL, "protocol")):
        out += ["", f"## {title}", "", _DOC_NOTES[note], "", "| key | range |", "| --- | --- |"]
        out += [f"| `{k}` | {t} |" for k, t in as_table(table)]
    out += ["", _DOC_TAIL.rstrip("\n"), ""]
    return "\n".join(out)
