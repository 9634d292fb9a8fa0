"""Shared pieces of the validation protocols (step, spring, mass; thesis ch 6, appendix B).

A protocol's ``plan(config)`` returns :class:`RunSpec` segments, plain data and no I/O: one
segment is one logged run (start pose, desired dynamics, ablation switches, a schedule of
references, springs and the times their anchors move). :func:`execute` is the one engine that
runs segments: it builds the simulated device (or, later, opens the hardware), wraps the
:class:`~munin_cli.control.admittance.AdmittanceController` in a session controller
(:class:`AdmittanceRun`) and calls :func:`munin_cli.session.run_session`. Each segment's
complete description goes into the run's ``run.toml`` (``[settings.segment]``), so that the
analysis of a protocol reads the logs only (:func:`segment_of`).

Log columns added by :class:`AdmittanceRun` (besides the session's own, docs/logs.md):
``p_ref_theta_rad, p_ref_x_m, p_ref_y_m`` (the reference in force at that tick),
``pdot_hat_theta_rad_s, pdot_hat_x_m_s, pdot_hat_y_m_s`` (observer velocity),
``w_ext_hat_theta_Nm, w_ext_hat_x_N, w_ext_hat_y_N`` (force estimate, eq 5-2, logged also
when it is not used by the controller), ``sat_gain`` (the common motor saturation gain of
ch 5-2, 1 when nothing saturates).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from munin_cli.errors import InputError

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
@dataclass(frozen=True)
class RunSpec:
    """One segment of a protocol = one run.

    ``p0`` start pose at rest; ``md``, ``kd``, ``kp`` desired dynamics (theta, x, y);
    ``references``: ``(t_s, (theta, x, y))`` pairs, the reference from ``t_s`` on (the first
    at t = 0); ``springs``: ``(stiffness_N_m, (ax, ay))`` anchors at the start;
    ``anchor_moves``: ``(t_s, spring_index, (ax, ay))``; ``labels``: what the analysis groups
    by (axis, variant, gains, ...)."""

    name: str
    duration_s: float
    p0: tuple[float, float, float]
    md: tuple[float, float, float]
    kd: tuple[float, float, float] = (0.0, 0.0, 0.0)
    kp: tuple[float, float, float] = (0.0, 0.0, 0.0)
    force_estimate: bool = True
    mass_compensation: bool = True
    friction_compensation: bool = True
    references: tuple = ()
    springs: tuple = ()
    anchor_moves: tuple = ()
    dither: tuple = (0.0, 0.0, 0.0)  # amplitude per coordinate added to the reference [rad, m, m]
    dither_hz: float = 0.0
    labels: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["references"] = [[float(t), [float(v) for v in p]] for t, p in self.references]
        d["springs"] = [[float(k), [float(v) for v in a]] for k, a in self.springs]
        d["anchor_moves"] = [[float(t), int(i), [float(v) for v in a]] for t, i, a in self.anchor_moves]
        d["labels"] = dict(self.labels)
        for key in ("p0", "md", "kd", "kp", "dither"):
            d[key] = [float(v) for v in d[key]]
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "RunSpec":
        return cls(
            name=str(d["name"]),
            duration_s=float(d["duration_s"]),
            p0=tuple(float(v) for v in d["p0"]),
            md=tuple(float(v) for v in d["md"]),
            kd=tuple(float(v) for v in d["kd"]),
            kp=tuple(float(v) for v in d["kp"]),
            force_estimate=bool(d["force_estimate"]),
            mass_compensation=bool(d["mass_compensation"]),
            friction_compensation=bool(d["friction_compensation"]),
            references=tuple((float(t), tuple(float(v) for v in p)) for t, p in d.get("references", [])),
            springs=tuple((float(k), tuple(float(v) for v in a)) for k, a in d.get("springs", [])),
            anchor_moves=tuple((float(t), int(i), tuple(float(v) for v in a)) for t, i, a in d.get("anchor_moves", [])),
            dither=tuple(float(v) for v in d.get("dither", (0.0, 0.0, 0.0))),
            dither_hz=float(d.get("dither_hz", 0.0)),
            labels=dict(d.get("labels", {})),
        )


def segment_of(meta: Mapping) -> RunSpec:
    """The :class:`RunSpec` a run was made from (its ``run.toml`` ``[settings.segment]``)."""
    try:
        return RunSpec.from_dict(meta["settings"]["segment"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"run {meta.get('run_id', '?')}: run.toml has no usable [settings.segment] ({exc})") from None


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
        return float(v)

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


def read_protocol_file(path: str | Path, name: str) -> tuple[dict, str]:
    """(table, text) of a protocol file whose ``name`` must be ``name``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"--protocol-file: {path}: file not found") from None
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


# ----------------------------------------------------------------------------- controller
ADMITTANCE_COLUMNS = REF_COLUMNS + PDOT_HAT_COLUMNS + W_HAT_COLUMNS + ("sat_gain",)


class AdmittanceRun:
    """Session controller: eq 5-4 (:class:`AdmittanceController`) with a reference schedule.

    ``step(sample)`` takes the measured angles, switches the reference when the schedule
    says so, and returns the currents; ``log_values`` gives :data:`ADMITTANCE_COLUMNS`. Times
    are relative to the first tick (hardware clocks need not start at 0).

    ``lead_in`` (hardware): ``(duration_s, hold_gains, hold_options)``. The observer starts at
    the first measured pose, the reference ramps from there to ``p0`` over 80 % of the
    lead-in with the hold gains, then the segment's gains and options take over and its
    schedule starts (its times shifted by the lead-in). ``prompts``: ``(t_s, text)`` printed
    through ``prompt`` when due (hardware: the operator moves a spring anchor)."""

    columns = ADMITTANCE_COLUMNS

    def __init__(self, controller, references: Sequence, p0, dither=(0.0, 0.0, 0.0), dither_hz: float = 0.0,
                 lead_in=None, prompts: Sequence = (), prompt: Callable[[str], None] | None = None):
        from munin_cli.model.kinematics import fk

        self.ctl = controller
        self._fk = fk
        self._geom = controller.device.geometry
        self._refs = sorted(((float(t), tuple(float(v) for v in p)) for t, p in references), key=lambda r: r[0])
        self._ri = 0
        self._p0 = tuple(float(v) for v in p0)
        self._vals: tuple = (math.nan,) * len(self.columns)
        self._dither = tuple(float(v) for v in dither) if dither_hz > 0 and any(dither) else None
        self._w = 2.0 * math.pi * float(dither_hz)
        self._t_first: float | None = None
        self._lead = lead_in
        self._t0 = float(lead_in[0]) if lead_in else 0.0
        self._prompts = sorted(((float(t), str(m)) for t, m in prompts), key=lambda e: e[0])
        self._pi = 0
        self._prompt = prompt
        if lead_in:
            self._gains, self._options, self._friction = controller.gains, controller.options, controller.friction
            controller.set_gains(lead_in[1])
            controller.options = lead_in[2]
            self._start = None
        else:
            controller.reset(p0, self._refs[0][1] if self._refs and self._refs[0][0] <= 0.0 else p0)
        self._base = list(self.ctl.p_ref)
        self._leading = bool(lead_in)

    def step(self, sample):
        ctl = self.ctl
        p = self._fk(self._geom, sample.q_rad)
        if self._t_first is None:
            self._t_first = sample.t_s
            if self._lead:
                self._start = tuple(float(v) for v in p)
                ctl.reset(self._start, self._start)
        t = sample.t_s - self._t_first
        if self._leading:
            if t < self._t0 - 1e-9:
                s = min(1.0, t / (0.8 * self._t0)) if self._t0 > 0 else 1.0
                a, b = self._start, self._p0
                ctl.set_reference(tuple(a[i] + s * (b[i] - a[i]) for i in range(3)))
            else:
                self._leading = False
                ctl.set_gains(self._gains)
                ctl.options = self._options
                ctl.friction = self._friction
        if not self._leading:
            ts = t - self._t0
            refs = self._refs
            while self._ri < len(refs) and refs[self._ri][0] <= ts + 1e-9:
                self._base = list(refs[self._ri][1])
                ctl.set_reference(self._base)
                self._ri += 1
            while self._pi < len(self._prompts) and self._prompts[self._pi][0] <= ts + 1e-9:
                if self._prompt is not None:
                    self._prompt(self._prompts[self._pi][1])
                self._pi += 1
            if self._dither is not None:
                sn, c = math.sin(self._w * ts), math.cos(self._w * ts)
                b, a = self._base, self._dither
                ctl.set_reference((b[0] + a[0] * sn, b[1] + a[1] * sn, b[2] + a[2] * sn),
                                  (a[0] * self._w * c, a[1] * self._w * c, a[2] * self._w * c))
        cur = ctl.step_pose(p)
        st = ctl.observer.state
        r = ctl.p_ref
        pd, w = st.pdot_hat, st.w_ext_hat
        self._vals = (r[0], r[1], r[2], pd[0], pd[1], pd[2], w[0], w[1], w[2], ctl.out.saturation_gain)
        return cur

    def log_values(self) -> tuple:
        return self._vals


# ----------------------------------------------------------------------------- engine
@dataclass
class Setup:
    """What every segment of one validation shares: device parameters and backend, profile,
    seed, observer, friction table, where runs go, and the protocol file for provenance."""

    params: Any
    runs_dir: Path
    observer: Any
    observer_source: str
    friction: Any = None  # FrictionTable or None
    friction_id: str = ""
    backend: str = "sim"
    profile: str = "realistic"
    seed: int = 0
    protocol_file: Path | None = None
    command_line: Sequence[str] | None = None
    prompt: Callable[[str], None] | None = None  # hardware: tell the operator what to do
    safety: Mapping[str, Any] = field(default_factory=dict)  # overrides of the supervisor limits
    group: str = ""  # id shared by the runs of one validation (``settings.validation`` in run.toml)
    device_spec: Any = None  # hardware: the resolved --device (DeviceSpec)
    data_dir: Path | None = None
    confirm: Callable[[Any], None] | None = None  # hardware: asked once before the motors are enabled
    lead_in_s: float = 2.0  # hardware: move from wherever the handle is to the segment's start
    hold_kp: tuple = (0.085, 640.0, 640.0)  # hardware lead-in gains (the fig 6-1 gains, eqs 6-5..6-7)
    hold_kd: tuple = (0.0023, 11.3, 11.3)


def load_setup(params, data_dir: Path, *, profile: str = "realistic", seed: int = 0, backend: str = "sim",
               protocol_file: Path | None = None, command_line=None, friction_ref: str | None = None) -> Setup:
    """The active observer (thesis defaults without one) and the active friction table
    (none if there is none: the runs then have no friction compensation, which the report
    says)."""
    from munin_cli import friction_store
    from munin_cli.control import observer_store
    from munin_cli.device.sim_device import PROFILES

    if backend == "sim" and profile not in PROFILES:
        raise InputError(f"--profile: expected one of {', '.join(PROFILES)}, got {profile!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"--seed: expected an integer >= 0, got {seed!r}")
    data_dir = Path(data_dir)
    design, src = observer_store.load_active(data_dir / "observers", params.sample_time)
    table, tid = None, ""
    fdir = data_dir / "friction"
    # no active table yet: run without friction compensation (what the report says); an
    # active marker naming a missing or broken table is an error, never a silent "no table"
    if friction_ref or friction_store.active_id(fdir) is not None:
        stored = friction_store.load(fdir, friction_ref) if friction_ref else friction_store.load_active(fdir)
        table, tid = stored.table, stored.id
    return Setup(params=params, runs_dir=data_dir / "runs", observer=design, observer_source=src, friction=table,
                 friction_id=tid, backend=backend, profile=profile, seed=seed, protocol_file=protocol_file,
                 command_line=command_line, data_dir=data_dir)


def _open_device(setup: Setup, spec: RunSpec):
    """(device, extras): the simulator with the segment's springs, or the hardware (UDP
    client of :mod:`munin_cli.device.factory`, paced by the device)."""
    if setup.backend != "sim":
        from munin_cli.device.factory import open_device, session_extras

        device = open_device(setup.device_spec, data_dir=setup.data_dir)
        try:
            if setup.confirm is not None:
                setup.confirm(device)
                setup.confirm = None  # once per validation
        except BaseException:
            device.close()
            raise
        return device, session_extras(device)
    from munin_cli.device.sim_device import open_sim_device
    from munin_cli.sim.environment import Environment, Spring

    env = Environment(springs=[Spring(k, a) for k, a in spec.springs])
    return open_sim_device(setup.params, setup.profile, p0=spec.p0, environment=env, seed=setup.seed), {"pacer": None, "wrap": lambda c: c}


def operator_instructions(spec: RunSpec) -> str:
    """What the operator sets up before a hardware run of this segment."""
    parts = [f"segment {spec.name}:"]
    if spec.springs:
        sp = ", ".join(f"{k:g} N/m to ({a[0]:.3f}, {a[1]:.3f}) m" for k, a in spec.springs)
        parts.append(f"attach the springs {sp};")
    else:
        parts.append("no springs attached;")
    parts.append("the handle is moved to its start and the run begins; keep clear of the handle.")
    return " ".join(parts)


def execute(protocol: str, specs: Sequence[RunSpec], setup: Setup, *, progress: Callable[[float, float], None] | None = None,
            model=None) -> list[Path]:
    """Run every segment, one run each; returns the run folders in plan order.

    ``progress(done_s, total_s)`` is called about every simulated second. A run stopped by
    the supervisor raises :class:`munin_cli.errors.SafetyStop` naming the run."""
    from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, ControllerOptions
    from munin_cli.errors import SafetyStop
    from munin_cli.model.dynamics import MuninModel
    from munin_cli.session import Action, SafetyLimits, Supervisor, run_session, start_run

    model = model or MuninModel(setup.params)
    limits = SafetyLimits.from_device(setup.params, **dict(setup.safety))
    total = sum(s.duration_s for s in specs)
    done = 0.0
    out: list[Path] = []
    hardware = setup.backend != "sim"
    for index, spec in enumerate(specs):
        if hardware and setup.prompt is not None:
            setup.prompt(operator_instructions(spec))
        device, extras = _open_device(setup, spec)
        try:
            gains = AdmittanceGains(md=spec.md, kd=spec.kd, kp=spec.kp)
            opts = ControllerOptions(force_estimate=spec.force_estimate, mass_compensation=spec.mass_compensation,
                                     friction_compensation=spec.friction_compensation)
            ctl = AdmittanceController(model, setup.observer, gains, opts,
                                       friction=setup.friction if spec.friction_compensation else None)
            actions, prompts, lead = [], [], None
            if hardware:
                lead = (setup.lead_in_s, AdmittanceGains(md=spec.md, kd=setup.hold_kd, kp=setup.hold_kp),
                        ControllerOptions(force_estimate=False, mass_compensation=True, friction_compensation=True))
                prompts = [(t, f"move spring {i + 1}'s anchor to x = {a[0]:.3f} m, y = {a[1]:.3f} m now") for t, i, a in spec.anchor_moves]
            else:
                for t, i, a in spec.anchor_moves:
                    actions.append(Action(t_s=t, fn=_anchor_mover(i, a, setup.prompt), name=f"anchor {i} -> {a}"))
            run_ctl = AdmittanceRun(ctl, spec.references, spec.p0, spec.dither, spec.dither_hz, lead_in=lead,
                                    prompts=prompts, prompt=setup.prompt)
            session_ctl = extras["wrap"](run_ctl)
            seg = spec.to_dict()
            seg["t0_s"] = float(setup.lead_in_s) if hardware else 0.0
            seg["friction_compensation_active"] = bool(spec.friction_compensation and setup.friction is not None)
            writer = start_run(
                setup.runs_dir, protocol, device, session_ctl, tag=spec.name.replace(".", "p"), command_line=setup.command_line,
                protocol_file=setup.protocol_file, friction_table=setup.friction_id,
                observer_gains=setup.observer.to_dict() | {"source": setup.observer_source}, seed=setup.seed,
                settings={"profile": setup.profile, "segment": seg, "safety": dict(setup.safety), "validation": setup.group, "validation_index": index},
            )
            base = done

            def prog(k, n, base=base, dur=spec.duration_s):
                if progress is not None:
                    progress(base + dur * k / max(n, 1), total)

            sup = Supervisor(setup.params, limits, sample_time_s=device.sample_time_s)
            res = run_session(device, session_ctl, duration_s=spec.duration_s + (setup.lead_in_s if hardware else 0.0), writer=writer,
                              actions=actions, supervisor=sup, pacer=extras["pacer"],
                              progress=prog if progress is not None else None)
        finally:
            device.close()
        done += spec.duration_s
        out.append(Path(writer.run_dir))
        if res.exit_code == 130:
            raise KeyboardInterrupt
        if res.exit_code != 0:
            raise SafetyStop(f"{protocol} segment {spec.name}: run stopped: {res.end_reason}: {res.detail} (log in {writer.run_dir})")
    return out


def _anchor_mover(index: int, anchor, prompt):
    def move(device):
        env = getattr(device, "environment", None)
        if env is not None:
            env.set_anchor(index, anchor)
        elif prompt is not None:  # hardware: the operator moves the anchor
            prompt(f"move spring {index + 1}'s anchor to x = {anchor[0]:.3f} m, y = {anchor[1]:.3f} m now")

    return move


# ----------------------------------------------------------------------------- logs
@dataclass
class ProtocolResult:
    """Result tables of one protocol (plain DataFrames; ``main`` names the main one) and
    notes for the report."""

    protocol: str
    tables: dict[str, pd.DataFrame]
    main: str
    notes: dict[str, Any] = field(default_factory=dict)

    def rows(self) -> list[dict]:
        return self.tables[self.main].to_dict(orient="records")


def saturated_mask(df: pd.DataFrame) -> np.ndarray:
    m = np.zeros(len(df), dtype=bool)
    if "sat_gain" in df:
        m |= df["sat_gain"].to_numpy(dtype=float) < 1.0 - 1e-9
    if "saturated" in df:
        m |= df["saturated"].to_numpy(dtype=bool)
    return m


def load_runs(run_dirs: Sequence[str | Path]) -> list[tuple[dict, Any, RunSpec]]:
    """``(meta, samples, segment)`` of each run folder."""
    from munin_cli.logs import read_run

    out = []
    for d in run_dirs:
        meta, df = read_run(d)
        t0 = float(meta.get("settings", {}).get("segment", {}).get("t0_s", 0.0) or 0.0)
        if len(df):
            t = df["t_s"].to_numpy(dtype=float)
            rel = t - t[0]
            if t0 > 0 or t[0] != 0.0:
                keep = rel >= t0 - 1e-9
                df = df[keep].reset_index(drop=True)
                df["t_s"] = rel[keep] - t0
        out.append((meta, df, segment_of(meta)))
    return out


def group_runs(runs_dir: str | Path, group: str) -> list[Path]:
    """The run folders under ``runs_dir`` whose ``settings.validation`` is ``group``, in order."""
    from munin_cli.logs import list_runs, read_meta

    import sys

    out = []
    unreadable = 0
    for r in list_runs(runs_dir):
        try:
            meta = read_meta(r["path"])
        except InputError:
            unreadable += 1
            continue
        st = meta.get("settings", {})
        if group and st.get("validation") == group:
            out.append((int(st.get("validation_index", 0)), Path(r["path"])))
    out.sort(key=lambda e: e[0])
    indices = [i for i, _ in out]
    if out and indices != list(range(indices[0], indices[0] + len(indices))):
        print(
            f"munin: warning: validation {group}: runs missing from the sequence (indices {indices}); "
            f"{unreadable} run folder(s) under {runs_dir} have no readable run.toml",
            file=sys.stderr,
        )
    return [p for _, p in out]


def reference_csv(name: str):
    import pandas as pd

    return pd.read_csv(REFERENCE_DIR / name)


def reference_toml() -> dict:
    return tomllib.loads((REFERENCE_DIR / "thesis_reference.toml").read_text(encoding="utf-8"))
