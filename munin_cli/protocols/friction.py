"""Friction identification protocol (thesis ch 4-2-2): load, plan, analyse, compare.

- :func:`load_protocol` reads and validates ``protocols/friction.toml`` against a device.
- :func:`plan` turns a protocol into sessions of constant-velocity segments (fig 4-2), no I/O.
- :func:`analyze` turns the run logs (DataFrames) of a plan into the identified points,
  the lookup table, the dropped near-zero velocities and a Coulomb + viscous + Stribeck fit.
- :func:`compare` says per joint whether two identified tables differ beyond their spread.

Near-zero criterion (ch 4-2-2: "the points too close to zero velocity cause oscillations
because the friction torque will cause the system to change the velocity direction within
one sample time"): in one sample Ts a friction torque tau_f alone changes the velocity of
the decoupled joint (inertia J) by tau_f * Ts / J. A point at velocity v is dropped when the
joint's friction in that direction could reverse v within one sample::

    drop  <=>  |v| < tau_level * Ts / J_joint,
    tau_level = max |tau(v')| over the tested velocities v' of the same joint and sign

with tau the identified mean torques, Ts the device's sample time and J_joint the decoupled
joint's inertia from the device file (:func:`decoupled_joint_inertia`). The friction level
(the largest torque seen in that direction: the Stribeck peak or the fastest point) stands
in for tau(v) itself because at the speeds in question the joint sticks and slips, so its
own mean torque is not the friction at v (it can even have the wrong sign); tau_level >=
tau(v) makes the rule the conservative form of "|v| < |tau(v)| Ts / J".
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from munin_cli.control.joint_pd import JointReference
from munin_cli.errors import InputError
from munin_cli.model.friction import FrictionTable
from munin_cli.model.kinematics import ik
from munin_cli.model.params import Device, _Reader
from munin_cli.plan import DevicePlan, JointPDPlan, RunPlan
from munin_cli.protocols.coverage import RULE as COVERAGE_RULE
from munin_cli.protocols.coverage import MIN_WINDOW_SAMPLES, tick_indices, window_coverage

N_JOINTS = 4
DEFAULT_PROTOCOL_PATH = Path("protocols/friction.toml")

_KEYS = (
    "name",
    "joints",
    "runs",
    "together",
    "speeds_rad_s",
    "constant_velocity_s",
    "discard_s",
    "hold_s",
    "settle_s",
    "range_margin_rad",
    "run_shift_rad",
    "gains",
    "joint_range_rad",
)
_GAIN_KEYS = ("kp_Nm_per_rad", "kd_Nm_s_per_rad", "velocity_filter_hz")


# --------------------------------------------------------------------------------------------
# protocol
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FrictionProtocol:
    """A validated friction protocol, resolved against one device."""

    source: str
    text: str
    sha256: str
    joints: tuple[int, ...]  # 1-based
    runs: int
    together: bool
    speeds_rad_s: tuple[float, ...]  # increasing, > 0
    constant_velocity_s: float
    discard_s: float
    hold_s: float
    settle_s: float
    range_margin_rad: float
    run_shift_rad: float
    kp: tuple[float, float, float, float]
    kd: tuple[float, float, float, float]
    velocity_filter_hz: float
    joint_range_rad: tuple[tuple[float, float], ...]  # 4 x (low, high)
    range_source: str  # "protocol" or "device workspace"
    # from the device
    device_name: str
    sample_time_s: float
    torque_per_amp: float
    current_limit_A: float
    joint_inertia: tuple[float, float, float, float]  # decoupled joint inertia [kg m^2]

    def ticks(self, seconds: float) -> int:
        return int(round(seconds / self.sample_time_s))

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "sha256": self.sha256,
            "joints": list(self.joints),
            "runs": self.runs,
            "together": self.together,
            "speeds_rad_s": list(self.speeds_rad_s),
            "constant_velocity_s": self.constant_velocity_s,
            "discard_s": self.discard_s,
            "hold_s": self.hold_s,
            "settle_s": self.settle_s,
            "range_margin_rad": self.range_margin_rad,
            "run_shift_rad": self.run_shift_rad,
            "kp_Nm_per_rad": list(self.kp),
            "kd_Nm_s_per_rad": list(self.kd),
            "velocity_filter_hz": self.velocity_filter_hz,
            "joint_range_rad": [list(r) for r in self.joint_range_rad],
            "range_source": self.range_source,
        }


def decoupled_joint_inertia(device: Device) -> np.ndarray:
    """Inertia [kg m^2] (4,) of each actuated joint with its second link removed: the motor
    and transmission (``actuation.joint_inertia``), the first link about its pivot
    (``Izz + mass * com^2``) and the elbow joint's mass at the link's end
    (``joint2_mass * L1^2``), the model's K1 (munin_cli.model.dynamics)."""
    a = device.actuation
    it = device.inertia
    return np.array(
        [
            a.joint_inertia + b.Izz + b.mass * b.com**2 + it.joint2_mass * leg.L1**2
            for b, leg in zip(it.link1, device.geometry.legs)
        ],
        dtype=float,
    )


def workspace_joint_ranges(device: Device, n: int = 9) -> np.ndarray:
    """(4, 2) range [rad] of each actuated joint over the device's workspace box, by inverse
    kinematics on an n x n x n grid (the angles the assembled mechanism is known to reach)."""
    ws = device.workspace
    lo, hi = ws.lower, ws.upper
    qs = []
    for th in np.linspace(lo[0], hi[0], n):
        for x in np.linspace(lo[1], hi[1], n):
            for y in np.linspace(lo[2], hi[2], n):
                qs.append(ik(device.geometry, (th, x, y)))
    qs = np.asarray(qs)
    return np.stack([qs.min(axis=0), qs.max(axis=0)], axis=1)


def _per_joint(r: _Reader, tbl: Mapping, key: str, path: str, *, positive: bool) -> tuple[float, ...]:
    full = f"{path}.{key}"
    if key not in tbl:
        raise r.fail(full, "a number or a list of 4 numbers (missing)")
    val = tbl[key]
    if isinstance(val, list):
        vals = r.vector(tbl, key, path, N_JOINTS)
    else:
        vals = (r.number(tbl, key, path),) * N_JOINTS
    if positive and not all(v > 0 for v in vals):
        raise r.fail(full, "numbers > 0", val)
    if not positive and not all(v >= 0 for v in vals):
        raise r.fail(full, "numbers >= 0", val)
    return tuple(float(v) for v in vals)


def parse_protocol(data: Mapping, device: Device, source: str = "<memory>", text: str = "") -> FrictionProtocol:
    """Validate a protocol table (as read from TOML) against ``device``."""
    r = _Reader(source)
    r.no_unknown(data, _KEYS, "")
    if "name" in data and data["name"] != "friction":
        raise r.fail("name", "'friction'", data["name"])

    joints_val = data.get("joints", [1, 2, 3, 4])
    if (
        not isinstance(joints_val, list)
        or not joints_val
        or any(isinstance(j, bool) or not isinstance(j, int) or not 1 <= j <= N_JOINTS for j in joints_val)
        or len(set(joints_val)) != len(joints_val)
    ):
        raise r.fail("joints", "a non-empty list of distinct joints in 1..4", joints_val)
    joints = tuple(sorted(joints_val))

    runs = r.integer(data, "runs", "") if "runs" in data else 3
    if runs < 2:
        raise r.fail("runs", "an integer >= 2 (the spread across runs needs two)", runs)

    together = data.get("together", True)
    if not isinstance(together, bool):
        raise r.fail("together", "true or false", together)

    speeds_val = data.get("speeds_rad_s")
    if (
        not isinstance(speeds_val, list)
        or len(speeds_val) < 2
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in speeds_val)
    ):
        raise r.fail("speeds_rad_s", "a list of at least 2 speeds [rad/s] (each tested at +v and -v)", speeds_val)
    speeds = [float(v) for v in speeds_val]
    if not all(math.isfinite(v) and v > 0 for v in speeds):
        raise r.fail("speeds_rad_s", "speeds > 0 (each is tested in both directions)", speeds_val)
    if any(b <= a for a, b in zip(speeds, speeds[1:])):
        raise r.fail("speeds_rad_s", "strictly increasing speeds (slow to fast)", speeds_val)

    cv = r.number(data, "constant_velocity_s", "", positive=True)
    discard = r.number(data, "discard_s", "", nonneg=True) if "discard_s" in data else 0.2
    hold = r.number(data, "hold_s", "", nonneg=True) if "hold_s" in data else 0.1
    settle = r.number(data, "settle_s", "", nonneg=True) if "settle_s" in data else 0.3
    margin = r.number(data, "range_margin_rad", "", nonneg=True) if "range_margin_rad" in data else 0.05
    shift = r.number(data, "run_shift_rad", "", nonneg=True) if "run_shift_rad" in data else 0.0
    ts = device.sample_time
    if (cv - discard) / ts < MIN_WINDOW_SAMPLES:
        raise r.fail(
            "constant_velocity_s",
            f"a duration leaving at least {MIN_WINDOW_SAMPLES} samples after discard_s = {discard} s "
            f"(> {discard + MIN_WINDOW_SAMPLES * ts:g} s)",
            cv,
        )

    gains = r.table(data, "gains", "")
    r.no_unknown(gains, _GAIN_KEYS, "gains")
    kp = _per_joint(r, gains, "kp_Nm_per_rad", "gains", positive=True)
    kd = _per_joint(r, gains, "kd_Nm_s_per_rad", "gains", positive=False)
    fc = r.number(gains, "velocity_filter_hz", "gains", positive=True)
    if fc >= 0.5 / ts:
        raise r.fail("gains.velocity_filter_hz", f"a frequency below the Nyquist frequency {0.5 / ts:g} Hz", fc)

    if "joint_range_rad" in data:
        rng_tbl = r.table(data, "joint_range_rad", "")
        allowed = tuple(f"joint{j}" for j in range(1, N_JOINTS + 1))
        r.no_unknown(rng_tbl, allowed, "joint_range_rad")
        dev_ranges = workspace_joint_ranges(device)
        ranges = []
        for j in range(1, N_JOINTS + 1):
            key = f"joint{j}"
            if key in rng_tbl:
                ranges.append(r.range(rng_tbl, key, "joint_range_rad"))
            elif j in joints:
                raise r.fail(f"joint_range_rad.{key}", "[low, high] in rad for every identified joint (missing)")
            else:
                ranges.append(tuple(float(x) for x in dev_ranges[j - 1]))
        range_source = "protocol"
    else:
        ranges = [tuple(float(x) for x in rr) for rr in workspace_joint_ranges(device)]
        range_source = "device workspace"

    for j in joints:
        lo, hi = ranges[j - 1]
        usable = hi - lo - 2 * margin - shift
        if usable <= 0:
            raise r.fail(
                "range_margin_rad",
                f"a margin (and run_shift_rad) leaving room in joint {j}'s range {hi - lo:.3f} rad",
                margin,
            )
        for v in speeds:
            travel = v * cv
            if travel > usable:
                raise r.fail(
                    "speeds_rad_s",
                    f"speeds joint {j} can hold for constant_velocity_s = {cv:g} s: {v:g} rad/s travels "
                    f"{travel:.3f} rad, its range ({range_source}) minus margins and run shift leaves {usable:.3f} rad "
                    f"(max {usable / cv:.3f} rad/s)",
                    v,
                )

    raw = text or repr(dict(data))
    J = decoupled_joint_inertia(device)
    return FrictionProtocol(
        source=source,
        text=raw,
        sha256=hashlib.sha256(raw.encode()).hexdigest(),
        joints=joints,
        runs=runs,
        together=together,
        speeds_rad_s=tuple(speeds),
        constant_velocity_s=cv,
        discard_s=discard,
        hold_s=hold,
        settle_s=settle,
        range_margin_rad=margin,
        run_shift_rad=shift,
        kp=kp,
        kd=kd,
        velocity_filter_hz=fc,
        joint_range_rad=tuple((float(a), float(b)) for a, b in ranges),
        range_source=range_source,
        device_name=device.name,
        sample_time_s=ts,
        torque_per_amp=device.actuation.torque_per_amp,
        current_limit_A=device.actuation.current_limit,
        joint_inertia=tuple(float(x) for x in J),
    )


def load_protocol(path: str | Path, device: Device) -> FrictionProtocol:
    """Read and validate a friction protocol file (InputError naming file and key)."""
    from munin_cli.logs import read_text_file  # missing, binary, non-UTF-8: InputError naming the file

    path = Path(path)
    text = read_text_file(path, "protocol file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    return parse_protocol(data, device, source=str(path), text=text)


# --------------------------------------------------------------------------------------------
# plan
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Segment:
    """One constant-velocity segment of one joint; ticks relative to the session start.
    The analysis window is ``[k_window, k_end)``."""

    joint: int  # 1-based
    velocity_rad_s: float
    k_start: int
    k_window: int
    k_end: int


@dataclass(frozen=True)
class SessionPlan:
    """One session (one run log): which joints move, their references, their segments."""

    index: int  # 0-based over the whole plan
    run: int  # 1-based repeat number
    joints: tuple[int, ...]
    q0_rad: tuple[float, float, float, float]
    reference: JointReference
    n_samples: int
    segments: tuple[Segment, ...]
    reference_sample_time: float = 0.001

    @property
    def duration_s(self) -> float:
        return self.n_samples * self.reference_sample_time

    @property
    def tag(self) -> str:
        js = "".join(str(j) for j in self.joints)
        return f"run{self.run}-j{js}"


@dataclass(frozen=True)
class FrictionPlan:
    protocol: FrictionProtocol
    sessions: tuple[SessionPlan, ...]
    seed: int = 0

    @property
    def n_segments(self) -> int:
        return sum(len(s.segments) for s in self.sessions)

    @property
    def duration_s(self) -> float:
        return sum(s.n_samples for s in self.sessions) * self.protocol.sample_time_s


def start_positions(protocol: FrictionProtocol) -> np.ndarray:
    """Start [rad] (4,) of every joint: the low end of its range plus the margin (every
    back-and-forth pair goes up first, then back down to the start)."""
    return np.array([lo + protocol.range_margin_rad for lo, _ in protocol.joint_range_rad])


def run_shifts(protocol: FrictionProtocol, seed: int) -> np.ndarray:
    """(runs, 4) start shifts [rad], uniform in [0, run_shift_rad) from ``seed``: repeated
    runs start at slightly different angles, so they sample different parts of the joint and
    of the encoder grid and their spread means something (zero shift: identical starts)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(0.0, 1.0, size=(protocol.runs, N_JOINTS)) * protocol.run_shift_rad


def plan(protocol: FrictionProtocol, seed: int = 0) -> FrictionPlan:
    """Sessions of constant-velocity segments (thesis fig 4-2), no I/O.

    Per moving joint: hold ``settle_s`` at the start, then for every speed v (slow to fast):
    +v for ``constant_velocity_s``, hold ``hold_s``, -v for ``constant_velocity_s``, hold
    ``hold_s``. Idle joints hold at their start. With ``together`` one session per run
    moves all joints; otherwise one session per run and joint. Run r starts at
    :func:`start_positions` plus :func:`run_shifts` (seeded).
    """
    p = protocol
    ts = p.sample_time_s
    q_base = start_positions(p)
    shifts = run_shifts(p, seed)
    n_settle, n_cv, n_hold = p.ticks(p.settle_s), p.ticks(p.constant_velocity_s), p.ticks(p.hold_s)
    n_discard = p.ticks(p.discard_s)
    groups = [p.joints] if p.together else [(j,) for j in p.joints]

    # one timeline shared by every moving joint: knots in ticks, position offsets from start
    knots_k = [0, n_settle]
    offsets = [0.0, 0.0]
    seg_times: list[tuple[float, int, int]] = []  # (velocity, k_start, k_end)
    k = n_settle
    for v in p.speeds_rad_s:
        for sign in (1.0, -1.0):
            vel = sign * v
            seg_times.append((vel, k, k + n_cv))
            k += n_cv
            knots_k.append(k)
            offsets.append(v * n_cv * ts if sign > 0 else 0.0)
            if n_hold > 0:
                k += n_hold
                knots_k.append(k)
                offsets.append(offsets[-1])
    n_samples = k + 1

    sessions = []
    index = 0
    for run in range(1, p.runs + 1):
        q_start = q_base + shifts[run - 1]
        for group in groups:
            times, positions, segments = [], [], []
            for j in range(1, N_JOINTS + 1):
                if j in group:
                    times.append(tuple(kk * ts for kk in knots_k))
                    positions.append(tuple(float(q_start[j - 1] + o) for o in offsets))
                else:
                    times.append((0.0,))
                    positions.append((float(q_start[j - 1]),))
            for j in group:
                for vel, k0, k1 in seg_times:
                    segments.append(Segment(j, vel, k0, k0 + n_discard, k1))
            sessions.append(
                SessionPlan(
                    index=index,
                    run=run,
                    joints=tuple(group),
                    q0_rad=tuple(float(x) for x in q_start),
                    reference=JointReference(tuple(times), tuple(positions)),
                    n_samples=n_samples,
                    segments=tuple(segments),
                    reference_sample_time=ts,
                )
            )
            index += 1
    return FrictionPlan(protocol=p, sessions=tuple(sessions), seed=int(seed))


def run_plans(fplan: FrictionPlan, device_fields: Mapping[str, Any], *, profile: str = "realistic", tag: str = "") -> list[RunPlan]:
    """One :class:`munin_cli.plan.RunPlan` per session: the decoupled joints (second links
    removed) starting at the session's angles, a joint PD on its references (lead-in
    ``settle_s`` from wherever the joints are), the simulator seeded with the plan's seed plus
    the session index. ``device_fields``: :func:`munin_cli.plan.device_plan_fields`."""
    p = fplan.protocol
    hardware = device_fields.get("backend") == "udp"
    out = []
    for s in fplan.sessions:
        ctl = JointPDPlan(
            times_s=s.reference.times_s, positions_rad=s.reference.positions_rad, kp=tuple(p.kp), kd=tuple(p.kd),
            torque_per_amp=float(p.torque_per_amp), current_limit_A=float(p.current_limit_A),
            velocity_filter_hz=float(p.velocity_filter_hz), lead_in_s=float(p.settle_s),
        )
        dev = DevicePlan(**device_fields, profile="" if hardware else profile, seed=int(fplan.seed + s.index), decoupled=True,
                         q0_rad=tuple(s.q0_rad))
        out.append(RunPlan(
            protocol="friction", name=s.tag, tag=f"{tag}-{s.tag}" if tag else s.tag, device=dev, controller=ctl,
            duration_s=s.n_samples * p.sample_time_s, protocol_file=p.source,
            labels={"run": s.run, "joints": tuple(s.joints), "session_index": s.index},
        ))
    return out


# --------------------------------------------------------------------------------------------
# analysis
# --------------------------------------------------------------------------------------------
def stribeck_magnitude(speed, Fc, Fs, vs, b):
    """|tau| at speed |v| >= 0: Coulomb Fc, static (Stribeck peak) Fs, Stribeck speed vs,
    viscous b: ``Fc + (Fs - Fc) exp(-(|v|/vs)^2) + b |v|``."""
    s = np.abs(speed)
    return Fc + (Fs - Fc) * np.exp(-((s / vs) ** 2)) + b * s


FIT_PARAMS = ("coulomb_Nm", "static_Nm", "stribeck_speed_rad_s", "viscous_Nm_s_per_rad")
#: the fit's bounds per parameter (its confidence intervals stay inside them)
FIT_LOWER, FIT_UPPER = (0.0, 0.0, 1e-3, 0.0), (math.inf, math.inf, 10.0, math.inf)


@dataclass
class FrictionResult:
    """What :func:`analyze` returns.

    - ``points``: one row per run, joint and velocity: ``run, joint, velocity_rad_s,
      torque_Nm`` (mean control torque over the window), ``velocity_measured_rad_s`` (encoder
      travel over the window / its duration), ``true_torque_Nm`` (mean logged simulator
      truth, NaN on hardware), ``saturated_fraction``.
    - ``table``: one row per joint and velocity: mean ``torque_Nm`` over runs, ``spread_Nm``
      (sample standard deviation across runs, ddof=1), ``range_Nm`` (max - min across runs),
      ``n_runs``, ``true_torque_Nm``, ``drop_threshold_rad_s`` (= |torque| Ts / J), ``kept``.
    - ``fits``: per joint and direction (``"+"``, ``"-"``), the Coulomb + viscous + Stribeck
      fit of the kept per-run points with 95 % confidence intervals.
    - ``lookup``: the :class:`FrictionTable` of the kept points (joints not identified get a
      zero table).
    """

    points: pd.DataFrame
    table: pd.DataFrame
    fits: dict[int, dict[str, dict[str, Any]]]
    lookup: FrictionTable
    joints: tuple[int, ...]
    criterion: dict[str, Any] = field(default_factory=dict)

    def meta(self) -> dict[str, Any]:
        """The TOML-friendly part of the result for the table's ``meta.toml``: ``criterion``
        and ``fit`` (``fit.joint<j>.pos`` / ``.neg``), ``joints``, ``n_runs``, ``spread``,
        ``max_spread_Nm`` per joint."""
        fit = {f"joint{j}": {"pos": self.fits[j]["+"], "neg": self.fits[j]["-"]} for j in self.joints}
        max_spread = {
            f"joint{j}": float(np.nanmax(self.table.spread_Nm[(self.table.joint == j) & self.table.kept]))
            for j in self.joints
        }
        return {
            "joints": list(self.joints),
            "n_runs": int(self.points.run.nunique()),
            "spread": self.criterion.get("spread", ""),
            "max_spread_Nm": max_spread,
            "criterion": self.criterion,
            "fit": fit,
        }

    def dropped(self) -> dict[int, list[float]]:
        t = self.table
        return {
            int(j): sorted(float(v) for v in t[(t.joint == j) & ~t.kept].velocity_rad_s)
            for j in self.joints
        }


def _truth_column(df: pd.DataFrame, j: int) -> str | None:
    name = f"tau_fric_true{j}_Nm"
    return name if name in df.columns else None


def window_means(session: SessionPlan, log: pd.DataFrame, protocol: FrictionProtocol) -> list[dict[str, Any]]:
    """Per segment of ``session``: the means over its window in ``log`` (columns ``t_s``,
    ``q<j>_rad``, ``i<j>_A``, optionally ``tau_fric_true<j>_Nm``)."""
    ts = protocol.sample_time_s
    t = log["t_s"].to_numpy(dtype=float)
    if t.size == 0:
        raise InputError(f"run log of session {session.tag}: no samples")
    k = tick_indices(t, ts, t[0])
    out = []
    for seg in session.segments:
        j = seg.joint
        cov = window_coverage(k, seg.k_window, seg.k_end, ts)
        if not cov.ok:
            raise InputError(
                f"run log of session {session.tag}: joint {j} segment {seg.velocity_rad_s:+g} rad/s: "
                f"{cov.problem()} (run ended early, or the host lost that many states?)"
            )
        mask = (k >= seg.k_window) & (k < seg.k_end)
        i = log[f"i{j}_A"].to_numpy(dtype=float)[mask]
        q = log[f"q{j}_rad"].to_numpy(dtype=float)[mask]
        tau = protocol.torque_per_amp * i
        sat = np.abs(i) >= protocol.current_limit_A * (1 - 1e-9)
        tc = _truth_column(log, j)
        # the log's truth is the torque friction exerts ON the joint (opposing the motion);
        # the table holds the torque needed to overcome it, hence the minus sign
        true_tau = -float(np.mean(log[tc].to_numpy(dtype=float)[mask])) if tc else math.nan
        out.append(
            {
                "run": session.run,
                "joint": j,
                "velocity_rad_s": seg.velocity_rad_s,
                "torque_Nm": float(np.mean(tau)),
                "velocity_measured_rad_s": float((q[-1] - q[0]) / (ts * (k[mask][-1] - k[mask][0]))),
                "true_torque_Nm": true_tau,
                "saturated_fraction": float(np.mean(sat)),
                "missing_fraction": cov.missing_fraction,
                "max_gap_s": cov.max_gap_s,
            }
        )
    return out


def fit_direction(speeds: np.ndarray, torques: np.ndarray) -> dict[str, Any]:
    """Fit ``stribeck_magnitude`` to (|v|, |tau|) points with scipy's curve_fit; parameters
    with 95 % confidence intervals from the covariance and Student's t (n - 4 dof)."""
    from scipy import optimize

    from munin_cli.protocols.stats import t_quantile

    s = np.abs(np.asarray(speeds, dtype=float))
    y = np.abs(np.asarray(torques, dtype=float))
    n = s.size
    res: dict[str, Any] = {"n_points": int(n), "model": "Fc + (Fs - Fc) exp(-(|v|/vs)^2) + b |v|"}
    if n < 5:
        res.update(ok=False, message=f"{n} points, need at least 5 for 4 parameters")
        return res
    order = np.argsort(s)
    b0 = max(0.0, float(np.polyfit(s[order][-max(3, n // 3):], y[order][-max(3, n // 3):], 1)[0]))
    Fc0 = max(1e-6, float(np.min(y - b0 * s)))
    Fs0 = max(Fc0 * 1.01, float(y[order][0] - b0 * s[order][0]))
    p0 = [Fc0, Fs0, max(0.05, float(np.median(s)) / 3), b0]
    try:
        popt, pcov = optimize.curve_fit(
            stribeck_magnitude,
            s,
            y,
            p0=p0,
            bounds=(list(FIT_LOWER), list(FIT_UPPER)),
            maxfev=20000,
        )
    except (RuntimeError, ValueError) as exc:
        res.update(ok=False, message=f"curve_fit failed: {exc}")
        return res
    resid = y - stribeck_magnitude(s, *popt)
    dof = n - 4
    tq = t_quantile(dof, 0.95) if dof > 0 else math.inf
    se = np.sqrt(np.clip(np.diag(pcov), 0, np.inf)) if np.all(np.isfinite(pcov)) else np.full(4, math.inf)
    res.update(ok=True, message="", rms_residual_Nm=float(np.sqrt(np.mean(resid**2))), dof=int(dof))
    for name, val, e, lo_b, hi_b in zip(FIT_PARAMS, popt, se, FIT_LOWER, FIT_UPPER):
        res[name] = float(val)
        # (within the parameters' bounds: a torque or a speed below 0 is not a value the model has)
        res[name + "_ci95"] = [float(max(lo_b, val - tq * e)), float(min(hi_b, val + tq * e))]
    # the Stribeck speed means something only where there is a Stribeck peak: with static and
    # Coulomb friction alike it moves nothing, and its interval was e.g. [-13.2, 13.4] rad/s
    excess = float(popt[1] - popt[0])
    var = float(pcov[1, 1] + pcov[0, 0] - 2 * pcov[0, 1]) if np.all(np.isfinite(pcov)) else math.inf
    if not excess - tq * math.sqrt(max(var, 0.0)) > 0.0:
        res["stribeck_speed_rad_s_ci95"] = [math.nan, math.nan]
        res["note"] = "no Stribeck peak resolved (static - Coulomb not above 0 at 95 %): its speed is not identified"
    return res


def fit_torque(fit: dict[str, Any], velocity) -> np.ndarray:
    """Evaluate one direction's fit (sign applied from the velocity)."""
    v = np.asarray(velocity, dtype=float)
    mag = stribeck_magnitude(
        v, fit["coulomb_Nm"], fit["static_Nm"], fit["stribeck_speed_rad_s"], fit["viscous_Nm_s_per_rad"]
    )
    return np.sign(v) * mag


def analyze(logs: Sequence[tuple[SessionPlan, pd.DataFrame]], protocol: FrictionProtocol) -> FrictionResult:
    """Identified friction from the run logs of a plan (one DataFrame per session)."""
    rows: list[dict[str, Any]] = []
    for session, log in logs:
        rows.extend(window_means(session, log, protocol))
    if not rows:
        raise InputError("friction analysis: no segments in the run logs")
    points = pd.DataFrame(rows).sort_values(["joint", "velocity_rad_s", "run"], kind="stable").reset_index(drop=True)
    ts = protocol.sample_time_s
    J = np.asarray(protocol.joint_inertia)

    g = points.groupby(["joint", "velocity_rad_s"], sort=True)
    table = g.agg(
        torque_Nm=("torque_Nm", "mean"),
        spread_Nm=("torque_Nm", lambda x: float(np.std(x, ddof=1)) if len(x) > 1 else math.nan),
        range_Nm=("torque_Nm", lambda x: float(np.max(x) - np.min(x))),
        n_runs=("torque_Nm", "size"),
        true_torque_Nm=("true_torque_Nm", "mean"),
        velocity_measured_rad_s=("velocity_measured_rad_s", "mean"),
        saturated_fraction=("saturated_fraction", "max"),
        missing_fraction=("missing_fraction", "max"),
        max_gap_s=("max_gap_s", "max"),
    ).reset_index()
    table["joint_inertia_kg_m2"] = J[table["joint"].to_numpy() - 1]
    side = np.sign(table["velocity_rad_s"])
    table["friction_level_Nm"] = (
        table.assign(_side=side, _abs=np.abs(table["torque_Nm"])).groupby(["joint", "_side"])["_abs"].transform("max")
    )
    table["drop_threshold_rad_s"] = table["friction_level_Nm"] * ts / table["joint_inertia_kg_m2"]
    table["kept"] = np.abs(table["velocity_rad_s"]) >= table["drop_threshold_rad_s"]

    joints = tuple(sorted(int(j) for j in table["joint"].unique()))
    vel, tor = [], []
    for j in range(1, N_JOINTS + 1):
        rows_j = table[(table.joint == j) & table.kept]
        if j in joints:
            if (rows_j.velocity_rad_s > 0).sum() < 2 or (rows_j.velocity_rad_s < 0).sum() < 2:
                thr = float(table.drop_threshold_rad_s[table.joint == j].max())
                raise InputError(
                    f"{protocol.source}: key 'speeds_rad_s': joint {j} keeps fewer than two velocities per direction after "
                    f"dropping |v| < tau_level Ts / J (its threshold: {thr:.3g} rad/s); expected at least two speeds "
                    f"above it, got {list(protocol.speeds_rad_s)}"
                )
            vel.append(rows_j.velocity_rad_s.to_numpy())
            tor.append(rows_j.torque_Nm.to_numpy())
        else:  # not identified: no points, zero friction in the lookup
            vel.append(np.array([]))
            tor.append(np.array([]))
    lookup = FrictionTable(vel, tor)

    kept_keys = set(zip(table.joint[table.kept], table.velocity_rad_s[table.kept]))
    fits: dict[int, dict[str, dict[str, Any]]] = {}
    for j in joints:
        fits[j] = {}
        pj = points[points.joint == j]
        mask = np.array([(j, v) in kept_keys for v in pj.velocity_rad_s])
        pk = pj[mask]
        for name, sel in (("+", pk.velocity_rad_s > 0), ("-", pk.velocity_rad_s < 0)):
            fits[j][name] = fit_direction(pk.velocity_rad_s[sel].to_numpy(), pk.torque_Nm[sel].to_numpy())

    criterion = {
        "rule": "drop (joint, v) when |v| < tau_level * Ts / J_joint, tau_level = max |tau| over the joint's tested velocities of the same sign",
        "meaning": "the friction torque alone would reverse the velocity within one sample (thesis ch 4-2-2)",
        "sample_time_s": ts,
        "joint_inertia_kg_m2": {f"joint{j}": float(J[j - 1]) for j in joints},
        "joint_inertia_source": "device file: actuation.joint_inertia + link1 Izz + link1 mass com^2 + joint2_mass L1^2",
        "spread": "sample standard deviation across runs of the per-run window means (ddof=1)",
        "coverage": COVERAGE_RULE + "; the table gives the largest missing fraction and gap over the runs",
    }
    for j in joints:
        cj: dict[str, Any] = {"joint_inertia_kg_m2": float(J[j - 1])}
        for key, sign in (("pos", 1.0), ("neg", -1.0)):
            tj = table[(table.joint == j) & (np.sign(table.velocity_rad_s) == sign)]
            cj[key] = {
                "tau_level_Nm": float(tj.friction_level_Nm.iloc[0]),
                "threshold_rad_s": float(tj.drop_threshold_rad_s.iloc[0]),
                "dropped_rad_s": sorted(float(v) for v in tj.velocity_rad_s[~tj.kept]),
            }
        criterion[f"joint{j}"] = cj
    return FrictionResult(points=points, table=table, fits=fits, lookup=lookup, joints=joints, criterion=criterion)


# --------------------------------------------------------------------------------------------
# comparison of two identified tables
# --------------------------------------------------------------------------------------------
COMPARE_FLOOR_NM = 0.002
COMPARE_RATIONALE = (
    "per velocity, the runs' window means of the two tables are compared with Welch's t-test "
    "(the run-to-run spread is measured, not assumed), the p-values of all compared velocities "
    "of all joints corrected together by Holm's method (with nothing changed, the chance that "
    "any velocity of the comparison is flagged is at most 5 %); the floor of 2 mN m (the "
    "identification's accuracy tolerance, about 15 % of the lowest Coulomb level) is the "
    "practically relevant difference. A replaced cable changes the Coulomb level by tens of "
    "percent, several mN m, far above it."
)


def _kept_velocities(rows: pd.DataFrame, j: int) -> np.ndarray:
    t = rows[rows.joint == j]
    if "kept" in t.columns:
        t = t[t.kept.astype(bool)]
    return np.sort(t.velocity_rad_s.to_numpy(dtype=float))


def compare(
    rows_a: pd.DataFrame,
    points_a: pd.DataFrame,
    rows_b: pd.DataFrame,
    points_b: pd.DataFrame,
    *,
    floor_Nm: float = COMPARE_FLOOR_NM,
) -> dict[str, Any]:
    """Per joint: did the friction change from table A to table B?

    Compared: every velocity kept in both tables (``rows``: the lookup's points with ``kept``)
    at which both have per-run window means (``points``: columns ``joint``, ``velocity_rad_s``,
    ``torque_Nm``, one row per run). At each: d = mean_B - mean_A with its 95 % CI and Welch's
    p; Holm's correction over every compared velocity of every joint; a velocity is flagged
    when the corrected p < 0.05 **and** |d| > ``floor_Nm``; a joint changed when any of its
    velocities is flagged. Why: :data:`COMPARE_RATIONALE`.
    """
    from munin_cli.protocols.stats import ALPHA, holm, welch

    joints = sorted(set(int(j) for j in rows_a.joint.unique()) & set(int(j) for j in rows_b.joint.unique()))
    per = []
    for j in joints:
        va, vb = _kept_velocities(rows_a, j), _kept_velocities(rows_b, j)
        common = [v for v in va if np.any(np.isclose(vb, v, rtol=0, atol=1e-9))]
        pa, pb = points_a[points_a.joint == j], points_b[points_b.joint == j]
        for v in common:
            xa = pa.torque_Nm[np.isclose(pa.velocity_rad_s, v, rtol=0, atol=1e-9)].to_numpy(dtype=float)
            xb = pb.torque_Nm[np.isclose(pb.velocity_rad_s, v, rtol=0, atol=1e-9)].to_numpy(dtype=float)
            w = welch(xa, xb)
            per.append({"joint": j, "velocity_rad_s": float(v), "n_a": int(xa.size), "n_b": int(xb.size), **w})
    p_adj = holm([r["p"] for r in per])
    for r, q in zip(per, p_adj):
        r["p_holm"] = float(q)
        r["flagged"] = bool(math.isfinite(q) and q < ALPHA and abs(r["difference"]) > floor_Nm)
    out = []
    for j in joints:
        rj = [r for r in per if r["joint"] == j]
        d = np.array([r["difference"] for r in rj])
        imax = int(np.nanargmax(np.abs(d))) if d.size and np.isfinite(d).any() else -1
        out.append(
            {
                "joint": j,
                "compared": bool(rj),  # False: no velocity kept in both tables, nothing to say about this joint
                "changed": any(r["flagged"] for r in rj),
                "max_difference_Nm": float(d[imax]) if imax >= 0 else math.nan,  # B - A where |B - A| is largest (signed, as its CI)
                # the same difference as a change of the friction's magnitude |B| - |A| (> 0: more friction in B): the
                # torques carry the velocity's sign, so at a negative velocity B - A < 0 is an increase
                "magnitude_change_at_max_Nm": float(math.copysign(1.0, rj[imax]["velocity_rad_s"]) * d[imax]) if imax >= 0 else math.nan,
                "max_difference_at_rad_s": float(rj[imax]["velocity_rad_s"]) if imax >= 0 else math.nan,
                "ci95_at_max_Nm": [float(rj[imax]["ci95_lo"]), float(rj[imax]["ci95_hi"])] if imax >= 0 else [math.nan, math.nan],
                "p_holm_at_max": float(rj[imax]["p_holm"]) if imax >= 0 else math.nan,
                "min_p_holm": float(np.nanmin([r["p_holm"] for r in rj])) if rj and np.isfinite([r["p_holm"] for r in rj]).any() else math.nan,
                "n_velocities": len(rj),
                "n_flagged": sum(r["flagged"] for r in rj),
                "n_tested": sum(math.isfinite(r["p"]) for r in rj),
                "velocities_rad_s": [r["velocity_rad_s"] for r in rj],
                "difference_Nm": [r["difference"] for r in rj],
                "ci95_lo_Nm": [r["ci95_lo"] for r in rj],
                "ci95_hi_Nm": [r["ci95_hi"] for r in rj],
                "p": [r["p"] for r in rj],
                "p_holm": [r["p_holm"] for r in rj],
                "flagged": [r["flagged"] for r in rj],
            }
        )
    return {
        "test": (f"changed at a velocity if Welch's t-test on the runs' window means, Holm-corrected over every compared velocity of "
                 f"every joint ({len(per)}), gives p < {ALPHA:g} and |B - A| > {floor_Nm * 1000:g} mN m; a joint changed when any of "
                 "its velocities did"),
        "floor_Nm": floor_Nm,
        "alpha": ALPHA,
        "rationale": COMPARE_RATIONALE,
        "joints": out,
    }
