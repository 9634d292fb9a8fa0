"""Homing: initialise the relative encoders at the limit switches of the first links.

The encoders count relative to where the device was powered on, so the joint angle is
``q_i = counts_i / counts_per_rad + offset_i`` with an unknown ``offset_i`` until homing. Each
first link has a switch at its outer position (device file ``[homing]``, ``switch_angle`` [rad]
and ``side``: +1 pressed while ``q >= switch_angle``, -1 while ``q <= switch_angle``). At the
edge where the switch closes, ``q_i = switch_angle_i`` and so

    offset_i = switch_angle_i - counts_i / counts_per_rad   (counts_i at the first closed sample)

The sequence (:mod:`munin_cli.device.homing_control`, run as two plans by
:func:`munin_cli.jobs.hardware.homing_runs`; docs/hardware.md), with the mechanism assembled and every
motor current capped at ``current_limit``:

1. *locate*: a joint PD moves the handle through a small closed loop (0.15 rad, 6 mm, 12 mm)
   around the workspace centre, starting from wherever it rests. The encoder differences are
   exact relative motions, and every configuration passed must assemble, so the start pose
   follows by least squares on the handle-length mismatch (:func:`locate_start_pose`); the
   coarse offsets are ``ik(p_start) - counts_start / counts_per_rad`` (motors off while it
   solves);
2. legs 1..4 in turn: the PD tracks the joint angles of the straight workspace line from the
   located pose to the pose of the box enlarged by 10% where leg i's first link is outermost
   (:func:`switch_poses`), no joint faster than ``speed``; at the switch it backs off by
   ``backoff``, approaches again at ``slow_speed`` (the first closed sample gives the exact
   offset) and returns along the line;
3. the four homed angles must describe an assembled mechanism (handle length within 1 mm).

It stops with the motors disabled (exit 1) when a joint lags its reference by more than
0.15 rad for 0.5 s, when the estimated angles stop describing an assembled mechanism (handle
length off by more than 3 mm), when a switch does not close before the end of its path,
after ``leg_timeout``, and on e-stop, fault or watchdog.

Offsets are stored in ``<data-dir>/homing/<device>.toml`` with the UTC time, the device address
and the device's boot id; they stay valid while the device reports the same boot id (a power
cycle gives a new boot id and a new encoder origin) and the limit switches agree with the
homed angles.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from munin_cli.errors import InputError
from munin_cli.model.params import Device as DeviceParams

_LEG_KEYS = ("switch_angle", "side")
_NUM_KEYS = {
    "current_limit": (0.35, "a current > 0 in A, at most actuation.current_limit"),
    "speed": (0.3, "a speed > 0 in rad/s, at most 1"),
    "slow_speed": (0.05, "a speed > 0 in rad/s, at most speed"),
    "backoff": (0.03, "an angle > 0 in rad, at most 0.3"),
    "leg_timeout": (20.0, "a time > 0 in s"),
}


@dataclass(frozen=True)
class HomingConfig:
    """The device file's ``[homing]`` section, validated."""

    switch_angle_rad: tuple[float, float, float, float]
    side: tuple[int, int, int, int]
    current_limit_A: float = 0.35
    speed_rad_s: float = 0.3
    slow_speed_rad_s: float = 0.05
    backoff_rad: float = 0.03
    leg_timeout_s: float = 20.0


def load_homing_config(params: DeviceParams) -> HomingConfig:
    """Validate ``params.extra["homing"]`` (InputError naming file and key on a bad value)."""
    src = params.source
    tbl: Mapping[str, Any] | None = params.extra.get("homing")
    if tbl is None:
        raise InputError(f"{src}: section 'homing': expected a [homing] table with leg1..leg4 switch angles (missing)")

    def fail(key, what, got):
        return InputError(f"{src}: key 'homing.{key}': expected {what}, got {got!r}")

    allowed = {f"leg{i}" for i in range(1, 5)} | set(_NUM_KEYS)
    for k in tbl:
        if k not in allowed:
            raise fail(k, "one of " + ", ".join(sorted(allowed)) + " (unknown key)", tbl[k])
    angles, sides = [], []
    for i in range(1, 5):
        key = f"leg{i}"
        leg = tbl.get(key)
        if not isinstance(leg, Mapping):
            raise fail(key, "a table { switch_angle = <rad>, side = +1|-1 }", leg)
        for k in leg:
            if k not in _LEG_KEYS:
                raise fail(f"{key}.{k}", "switch_angle or side (unknown key)", leg[k])
        a = leg.get("switch_angle")
        if isinstance(a, bool) or not isinstance(a, (int, float)) or not math.isfinite(a) or not -math.pi <= a <= math.pi:
            raise fail(f"{key}.switch_angle", "an angle in rad within [-pi, pi]", a)
        s = leg.get("side")
        if isinstance(s, bool) or s not in (1, -1):
            raise fail(f"{key}.side", "+1 or -1", s)
        angles.append(float(a))
        sides.append(int(s))
    vals = {}
    for k, (default, what) in _NUM_KEYS.items():
        v = tbl.get(k, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise fail(k, what, v)
        vals[k] = float(v)
    if vals["current_limit"] > params.actuation.current_limit:
        raise fail("current_limit", _NUM_KEYS["current_limit"][1], vals["current_limit"])
    if vals["speed"] > 1.0:
        raise fail("speed", _NUM_KEYS["speed"][1], vals["speed"])
    if vals["slow_speed"] > vals["speed"]:
        raise fail("slow_speed", _NUM_KEYS["slow_speed"][1], vals["slow_speed"])
    if vals["backoff"] > 0.3:
        raise fail("backoff", _NUM_KEYS["backoff"][1], vals["backoff"])
    return HomingConfig(
        switch_angle_rad=tuple(angles),  # type: ignore[arg-type]
        side=tuple(sides),  # type: ignore[arg-type]
        current_limit_A=vals["current_limit"],
        speed_rad_s=vals["speed"],
        slow_speed_rad_s=vals["slow_speed"],
        backoff_rad=vals["backoff"],
        leg_timeout_s=vals["leg_timeout"],
    )


# ----------------------------------------------------------------------------- store
@dataclass(frozen=True)
class HomingRecord:
    """Stored homing result."""

    device: str
    address: str
    boot_id: int
    offsets_rad: tuple[float, float, float, float]
    counts_at_switch: tuple[int, int, int, int]
    switch_angle_rad: tuple[float, float, float, float]
    homed_utc: str
    bar_residual_m: float = math.nan

    def as_dict(self) -> dict:
        return {
            "device": self.device,
            "address": self.address,
            "boot_id": int(self.boot_id),
            "homed_utc": self.homed_utc,
            "offsets_rad": [float(v) for v in self.offsets_rad],
            "counts_at_switch": [int(v) for v in self.counts_at_switch],
            "switch_angle_rad": [float(v) for v in self.switch_angle_rad],
            "bar_residual_m": float(self.bar_residual_m),
        }


def homing_path(data_dir: str | Path, device_name: str) -> Path:
    return Path(data_dir) / "homing" / f"{device_name}.toml"


def save_homing(data_dir: str | Path, rec: HomingRecord) -> Path:
    from munin_cli.logs import dumps_toml, write_atomic

    path = homing_path(data_dir, rec.device)
    path.parent.mkdir(parents=True, exist_ok=True)
    head = (
        "# Homing offsets: q_i = counts_i / counts_per_rad + offsets_rad[i]. Valid while the device\n"
        "# reports this boot_id (a power cycle invalidates them); written by `munin home`.\n"
    )
    write_atomic(path, (head + dumps_toml(rec.as_dict())).encode("utf-8"))
    return path


def load_homing(data_dir: str | Path, device_name: str) -> HomingRecord | None:
    """The stored record, or None if there is none; InputError if it is unreadable."""
    path = homing_path(data_dir, device_name)
    if not path.exists():
        return None
    try:
        d = tomllib.loads(path.read_text(encoding="utf-8"))
        rec = HomingRecord(
            device=str(d["device"]),
            address=str(d["address"]),
            boot_id=int(d["boot_id"]),
            offsets_rad=tuple(float(v) for v in d["offsets_rad"]),  # type: ignore[arg-type]
            counts_at_switch=tuple(int(v) for v in d["counts_at_switch"]),  # type: ignore[arg-type]
            switch_angle_rad=tuple(float(v) for v in d["switch_angle_rad"]),  # type: ignore[arg-type]
            homed_utc=str(d["homed_utc"]),
            bar_residual_m=float(d.get("bar_residual_m", math.nan)),
        )
    except (KeyError, TypeError, ValueError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{path}: expected a homing record written by `munin home` ({exc}); run `munin home` again") from None
    if len(rec.offsets_rad) != 4 or not all(math.isfinite(v) for v in rec.offsets_rad):
        raise InputError(f"{path}: key 'offsets_rad': expected 4 finite angles; run `munin home` again")
    return rec


def check_switches_agree(cfg: HomingConfig, q_rad, switches, margin_rad: float = 0.01) -> str | None:
    """None if every limit switch state agrees with the homed angles (outside a band of
    ``margin_rad`` around each switch angle), else a message naming the first leg that does
    not (the encoder slipped or the offsets belong to another power cycle)."""
    for i in range(4):
        d = cfg.side[i] * (float(q_rad[i]) - cfg.switch_angle_rad[i])
        if d > margin_rad and not switches[i]:
            return f"leg {i + 1}: homed angle is {d:.3f} rad past its switch but the switch is open"
        if d < -margin_rad and switches[i]:
            return f"leg {i + 1}: switch pressed but the homed angle is {-d:.3f} rad before it"
    return None


def bar_residual_m(params: DeviceParams, q_rad) -> float:
    """How far the distance between the two five-bars' distal joints computed from the four
    angles is from the handle length [m] (inf if a five-bar cannot close)."""
    from munin_cli.model.kinematics import AssemblyError, fk

    try:
        fk(params.geometry, q_rad, bar_tolerance_m=math.inf)
    except AssemblyError:
        return math.inf
    g = params.geometry
    legs = g.legs
    E = [(leg.base[0] + leg.L1 * math.cos(q), leg.base[1] + leg.L1 * math.sin(q)) for leg, q in zip(legs, q_rad)]
    from munin_cli.model.kinematics import _circle_meet

    sa, sb = g.assembly_sign
    DA = _circle_meet(E[0], E[1], legs[0].L2, legs[1].L2, sa, "A")
    DB = _circle_meet(E[2], E[3], legs[2].L2, legs[3].L2, sb, "B")
    return abs(math.hypot(DB[0] - DA[0], DB[1] - DA[1]) - 2.0 * g.ee_half_length)


# ----------------------------------------------------------------------------- sequence
def switch_poses(params: DeviceParams, cfg: HomingConfig, *, enlarge: float = 1.1, n: int = 17) -> list[tuple[np.ndarray, np.ndarray]]:
    """For each leg, the pose of the workspace box enlarged by ``enlarge`` where its first
    link is outermost, and the joint-space direction from the box centre to it: ``[(p_i,
    dq_i)]``. Geometry only (no offsets), so it can steer the homing before the encoders
    are initialised."""
    from munin_cli.model.kinematics import AssemblyError, check_pose_assembles, ik

    g = params.geometry
    ws = params.workspace
    c = [0.5 * (lo + hi) for lo, hi in (ws.theta, ws.x, ws.y)]
    h = [0.5 * (hi - lo) * enlarge for lo, hi in (ws.theta, ws.x, ws.y)]
    grid = [np.linspace(c[k] - h[k], c[k] + h[k], n) for k in range(3)]
    P, Q = [], []
    for th in grid[0]:
        for x in grid[1]:
            for y in grid[2]:
                try:
                    check_pose_assembles(g, (th, x, y))
                    Q.append(ik(g, (th, x, y)))
                    P.append((th, x, y))
                except (AssemblyError, ValueError):
                    continue
    P_arr, Q_arr = np.array(P), np.array(Q)
    q0 = ik(g, c)
    out = []
    for i in range(4):
        k = int(np.argmax(cfg.side[i] * Q_arr[:, i]))
        out.append((P_arr[k], Q_arr[k] - q0))
    return out


def signed_bar_residual_m(params: DeviceParams, q_rad) -> float:
    """Distance between the two five-bars' distal joints minus the handle length [m], from the
    four actuated angles (raises AssemblyError if a five-bar cannot close)."""
    from munin_cli.model.kinematics import _circle_meet

    g = params.geometry
    legs = g.legs
    E = [(leg.base[0] + leg.L1 * math.cos(q), leg.base[1] + leg.L1 * math.sin(q)) for leg, q in zip(legs, q_rad)]
    sa, sb = g.assembly_sign
    DA = _circle_meet(E[0], E[1], legs[0].L2, legs[1].L2, sa, "A (legs 1, 2)")
    DB = _circle_meet(E[2], E[3], legs[2].L2, legs[3].L2, sb, "B (legs 3, 4)")
    return math.hypot(DB[0] - DA[0], DB[1] - DA[1]) - 2.0 * g.ee_half_length


#: a located start pose is accepted when the handle-length mismatch of the motion is below this
#: rms [m] (and the pose lies in the workspace)
LOCATE_RMS_M = 2e-4


def locate_start_pose(params: DeviceParams, dq_rad: np.ndarray, guess) -> tuple[np.ndarray, float]:
    """The pose ``p_s`` the mechanism started from, given the relative joint motions
    ``dq_rad`` (n, 4) (encoder differences from the start, exact up to quantization) of a
    motion through varied configurations: every configuration ``ik(p_s) + dq_k`` must
    assemble, so ``p_s`` minimises the squared handle-length mismatches (least squares).
    Returns ``(p_s, rms mismatch [m])``.

    Started at ``guess`` (the parking pose), then, while the mismatch is above
    :data:`LOCATE_RMS_M`, from the points of a 3 x 3 x 3 grid of the workspace box (at 0 and
    +-60 % of each half range, nearest the guess first): from a handle resting at (0.27 rad,
    -37 mm, -36 mm), where an interrupted homing left it, the search from the parking pose
    alone ended in a local minimum (0.30 mm rms at (0.157 rad, 5.6 mm, -6.8 mm)) and homing
    refused. The first start that fits is kept, else the best fit."""
    from scipy.optimize import least_squares

    from munin_cli.model.kinematics import AssemblyError, ik

    ws = params.workspace
    scale = np.array([ws.theta[1] - ws.theta[0], ws.x[1] - ws.x[0], ws.y[1] - ws.y[0]]) / 4.0

    def residuals(ps):
        try:
            q0 = ik(params.geometry, ps)
        except (AssemblyError, ValueError):
            return np.full(len(dq_rad), 0.05)
        out = np.empty(len(dq_rad))
        for k, d in enumerate(dq_rad):
            try:
                out[k] = signed_bar_residual_m(params, q0 + d)
            except AssemblyError:
                out[k] = 0.05
        return out

    guess = np.asarray(guess, dtype=float)
    c = np.array([0.5 * (lo + hi) for lo, hi in (ws.theta, ws.x, ws.y)])
    h = 0.6 * np.array([0.5 * (hi - lo) for lo, hi in (ws.theta, ws.x, ws.y)])
    grid = [c + h * np.array([a, b, d]) for a in (-1, 0, 1) for b in (-1, 0, 1) for d in (-1, 0, 1)]
    grid.sort(key=lambda p: float(np.sum(((p - guess) / scale) ** 2)))
    best = None
    for start in [guess, *grid]:
        r = least_squares(residuals, start, x_scale=scale, xtol=1e-10, ftol=1e-12, max_nfev=200)
        rms = float(np.sqrt(np.mean(r.fun**2)))
        if best is None or rms < best[1]:
            best = (r.x, rms)
        if rms < LOCATE_RMS_M and ws.contains(r.x):
            return r.x, rms
    return best


def _loop(u: float) -> np.ndarray:
    """A closed loop through (theta, x, y) directions for 0 <= u <= 1, starting and ending at
    0 with zero velocity: phase ``phi = 2 pi (u - sin(2 pi u) / (2 pi))``."""
    phi = 2.0 * math.pi * u - math.sin(2.0 * math.pi * u)
    return np.array([math.sin(phi), math.sin(2.0 * phi), 1.0 - math.cos(phi)])


def _path(params: DeviceParams, start, target, n: int = 400) -> np.ndarray:
    """Joint angles (n, 4) along the straight workspace line from ``start`` to ``target``."""
    from munin_cli.model.kinematics import ik

    g = params.geometry
    start, target = np.asarray(start, dtype=float), np.asarray(target, dtype=float)
    return np.array([ik(g, start + lam * (target - start)) for lam in np.linspace(0.0, 1.0, n)])


def utc_text_now() -> str:
    import datetime as _dt

    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")

