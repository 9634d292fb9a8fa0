"""``munin run-admittance``: an admittance session (eq 5-4 with the observer of ch 5-1).

Scenarios (``protocols/scenarios/<name>.toml``, simulator only) set the start pose, default
gains and the environment:

- ``[[wrench]]`` scripted wrenches: ``type = "step"`` (``wrench``, ``t_on_s``, ``t_off_s``),
  ``"ramp"`` (``wrench``, ``t_start_s``, ``t_end_s``), ``"chirp"`` (``amplitude``, ``f0_Hz``,
  ``f1_Hz``, ``duration_s``, ``t_start_s``);
- ``[[spring]]`` ``stiffness_N_m``, ``anchor_m`` = [x, y], ``rest_length_m`` (0);
- ``[[anchor_move]]`` ``t_s``, ``spring`` (index), ``anchor_m``;
- ``[[hand]]`` ``stiffness``, ``damping`` (theta, x, y) and ``path`` = waypoints
  ``[t_s, theta, x, y]`` (linear in between, held after the last);
- ``[[reference]]`` ``t_s``, ``p_ref`` (and optional ``pdot_ref``): reference changes;
- ``[safety]``: supervisor speed limits for this simulated scenario (``max_speed_m_s``,
  ``max_angular_speed_rad_s``, ``max_joint_speed_rad_s``), e.g. for the 5 cm reference step of
  fig 6-1, whose ideal response exceeds the default 1 m/s;
- top level ``description``, ``duration_s``, ``start_pose``, ``[gains]`` md/kd/kp.
"""

from __future__ import annotations

import math
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Optional

import numpy as np
import typer

from munin_cli.commands.common import (
    REPO_ROOT,
    DeviceFileOption,
    DeviceOption,
    JsonOption,
    ctx_obj,
    parse_vector,
    print_json,
    resolve_device,
    run_summary,
)
from munin_cli.errors import InputError, SafetyStop

PROFILES = ("ideal", "realistic", "cable-replaced")
SCENARIO_KEYS = ("description", "duration_s", "start_pose", "gains", "wrench", "spring", "anchor_move", "hand", "reference", "safety")
SAFETY_OVERRIDES = ("max_speed_m_s", "max_angular_speed_rad_s", "max_joint_speed_rad_s")


def scenarios_dir() -> Path:
    local = Path("protocols/scenarios")
    return local if local.is_dir() else REPO_ROOT / "protocols" / "scenarios"


def list_scenarios() -> list[str]:
    d = scenarios_dir()
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


@dataclass
class Scenario:
    name: str
    path: Path | None
    description: str = ""
    duration_s: float | None = None
    start_pose: tuple = (0.0, 0.0, 0.0)
    gains: dict = field(default_factory=dict)
    wrenches: list = field(default_factory=list)
    springs: list = field(default_factory=list)  # dicts
    anchor_moves: list = field(default_factory=list)  # (t_s, index, anchor)
    hands: list = field(default_factory=list)  # dicts
    references: list = field(default_factory=list)  # (t_s, p_ref, pdot_ref)
    safety: dict = field(default_factory=dict)


def _vec(tbl, key, n, where, default=None):
    if key not in tbl:
        if default is not None:
            return tuple(default)
        raise InputError(f"{where}: key '{key}': expected a list of {n} numbers (missing)")
    v = tbl[key]
    if not isinstance(v, list) or len(v) != n or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in v):
        raise InputError(f"{where}: key '{key}': expected a list of {n} numbers, got {v!r}")
    if not all(math.isfinite(float(e)) for e in v):
        raise InputError(f"{where}: key '{key}': expected finite numbers, got {v!r}")
    return tuple(float(e) for e in v)


def _num(tbl, key, where, default=None, *, nonneg=False):
    if key not in tbl:
        if default is not None:
            return float(default)
        raise InputError(f"{where}: key '{key}': expected a number (missing)")
    v = tbl[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)) or (nonneg and v < 0):
        raise InputError(f"{where}: key '{key}': expected a finite number{' >= 0' if nonneg else ''}, got {v!r}")
    return float(v)


def _only(tbl, allowed, where):
    for k in tbl:
        if k not in allowed:
            raise InputError(f"{where}: key '{k}': expected one of {', '.join(allowed)} (unknown key)")


def load_scenario(name_or_path: str) -> Scenario:
    """A scenario by name (``protocols/scenarios/<name>.toml``) or path, validated."""
    p = Path(name_or_path)
    if not (p.suffix == ".toml" and p.exists()):
        p = scenarios_dir() / f"{name_or_path}.toml"
    if not p.exists():
        raise InputError(f"--scenario: expected one of {', '.join(list_scenarios())} or a scenario file, got {name_or_path!r}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{p}: not valid TOML ({exc})") from None
    src = str(p)
    _only(data, SCENARIO_KEYS, src)
    sc = Scenario(name=p.stem, path=p, description=str(data.get("description", "")))
    if "duration_s" in data:
        sc.duration_s = _num(data, "duration_s", src)
        if sc.duration_s <= 0:
            raise InputError(f"{src}: key 'duration_s': expected a duration > 0 s, got {sc.duration_s!r}")
    sc.start_pose = _vec(data, "start_pose", 3, src, default=(0.0, 0.0, 0.0))
    g = data.get("gains", {})
    _only(g, ("md", "kd", "kp"), f"{src} [gains]")
    sc.gains = {k: _vec(g, k, 3, f"{src} [gains]") for k in g}
    for i, w in enumerate(data.get("wrench", [])):
        where = f"{src} [[wrench]] #{i + 1}"
        kind = w.get("type")
        if kind == "step":
            _only(w, ("type", "wrench", "t_on_s", "t_off_s"), where)
            sc.wrenches.append(("step", _vec(w, "wrench", 3, where), _num(w, "t_on_s", where, 0.0), _num(w, "t_off_s", where, math.inf)))
        elif kind == "ramp":
            _only(w, ("type", "wrench", "t_start_s", "t_end_s"), where)
            sc.wrenches.append(("ramp", _vec(w, "wrench", 3, where), _num(w, "t_start_s", where), _num(w, "t_end_s", where)))
        elif kind == "chirp":
            _only(w, ("type", "amplitude", "f0_Hz", "f1_Hz", "duration_s", "t_start_s"), where)
            sc.wrenches.append(
                ("chirp", _vec(w, "amplitude", 3, where), _num(w, "f0_Hz", where, nonneg=True), _num(w, "f1_Hz", where, nonneg=True),
                 _num(w, "duration_s", where), _num(w, "t_start_s", where, 0.0))
            )
        else:
            raise InputError(f"{where}: key 'type': expected one of step, ramp, chirp, got {kind!r}")
    for i, s in enumerate(data.get("spring", [])):
        where = f"{src} [[spring]] #{i + 1}"
        _only(s, ("stiffness_N_m", "anchor_m", "rest_length_m"), where)
        sc.springs.append(
            {"stiffness_N_m": _num(s, "stiffness_N_m", where, nonneg=True), "anchor_m": _vec(s, "anchor_m", 2, where),
             "rest_length_m": _num(s, "rest_length_m", where, 0.0, nonneg=True)}
        )
    for i, a in enumerate(data.get("anchor_move", [])):
        where = f"{src} [[anchor_move]] #{i + 1}"
        _only(a, ("t_s", "spring", "anchor_m"), where)
        idx = a.get("spring")
        if isinstance(idx, bool) or not isinstance(idx, int) or not 0 <= idx < len(sc.springs):
            raise InputError(f"{where}: key 'spring': expected a spring index 0..{len(sc.springs) - 1}, got {idx!r}")
        sc.anchor_moves.append((_num(a, "t_s", where, nonneg=True), idx, _vec(a, "anchor_m", 2, where)))
    for i, h in enumerate(data.get("hand", [])):
        where = f"{src} [[hand]] #{i + 1}"
        _only(h, ("stiffness", "damping", "path"), where)
        path = h.get("path")
        if not isinstance(path, list) or len(path) < 1 or any(not isinstance(r, list) or len(r) != 4 for r in path):
            raise InputError(f"{where}: key 'path': expected waypoints [t_s, theta, x, y], got {path!r}")
        arr = np.array(path, dtype=float)
        if not np.all(np.isfinite(arr)) or np.any(np.diff(arr[:, 0]) <= 0):
            raise InputError(f"{where}: key 'path': expected finite waypoints with increasing times")
        sc.hands.append({"stiffness": _vec(h, "stiffness", 3, where), "damping": _vec(h, "damping", 3, where), "path": arr})
    for i, r in enumerate(data.get("reference", [])):
        where = f"{src} [[reference]] #{i + 1}"
        _only(r, ("t_s", "p_ref", "pdot_ref"), where)
        sc.references.append((_num(r, "t_s", where, nonneg=True), _vec(r, "p_ref", 3, where), _vec(r, "pdot_ref", 3, where, default=(0.0, 0.0, 0.0))))
    sc.references.sort(key=lambda e: e[0])
    sf = data.get("safety", {})
    _only(sf, SAFETY_OVERRIDES, f"{src} [safety]")
    for k in sf:
        v = _num(sf, k, f"{src} [safety]")
        if v <= 0:
            raise InputError(f"{src} [safety]: key '{k}': expected a speed > 0, got {v!r}")
        sc.safety[k] = v
    return sc


def _waypoint_path(arr: np.ndarray):
    t = arr[:, 0].tolist()
    cols = [arr[:, j].tolist() for j in (1, 2, 3)]

    def path(tt: float):
        return tuple(float(np.interp(tt, t, c)) for c in cols)

    def vel(tt: float):
        if len(t) < 2 or tt < t[0] or tt >= t[-1]:
            return (0.0, 0.0, 0.0)
        i = int(np.searchsorted(t, tt, side="right")) - 1
        dt = t[i + 1] - t[i]
        return tuple((c[i + 1] - c[i]) / dt for c in cols)

    return path, vel


def build_environment(sc: Scenario):
    """The simulator environment and the session actions (anchor moves) of a scenario."""
    from munin_cli.session import Action
    from munin_cli.sim.environment import ChirpWrench, Environment, HandImpedance, RampWrench, Spring, StepWrench

    env = Environment()
    for w in sc.wrenches:
        if w[0] == "step":
            env.add_wrench(StepWrench(w[1], t_on_s=w[2], t_off_s=w[3]))
        elif w[0] == "ramp":
            env.add_wrench(RampWrench(w[1], t_start_s=w[2], t_end_s=w[3]))
        else:
            env.add_wrench(ChirpWrench(w[1], f0_Hz=w[2], f1_Hz=w[3], duration_s=w[4], t_start_s=w[5]))
    for s in sc.springs:
        env.add_spring(Spring(s["stiffness_N_m"], s["anchor_m"], s["rest_length_m"]))
    for h in sc.hands:
        path, vel = _waypoint_path(h["path"])
        env.add_hand(HandImpedance(h["stiffness"], h["damping"], path, vel))
    actions = []
    for t_s, idx, anchor in sc.anchor_moves:
        actions.append(Action(t_s, (lambda dev, i=idx, a=anchor: dev.environment.set_anchor(i, a)), f"spring {idx} anchor -> {list(anchor)}"))
    return env, actions


def reference_schedule(sc: Scenario, p_ref0):
    """``reference(t) -> (p_ref, pdot_ref)`` from the scenario's reference changes."""
    steps = [(t, list(p), list(v)) for t, p, v in sc.references]
    base = ([float(v) for v in p_ref0], [0.0, 0.0, 0.0])
    if not steps:
        return None

    def reference(t: float):
        cur = base
        for ts, p, v in steps:
            if t + 1e-12 >= ts:
                cur = (p, v)
            else:
                break
        return cur

    return reference


# ----------------------------------------------------------------------------- the run
def _status_printer(total_s: float, adapter, stream):
    state = {"wall0": time.perf_counter()}

    def show(k: int, n: int) -> None:
        ctl = adapter.controller
        w = ctl.observer.state.w_ext_hat
        t = k / n * total_s
        wall = time.perf_counter() - state["wall0"]
        rate = k / wall if wall > 0 else 0.0
        sat = adapter.n_saturated / max(1, adapter.n_ticks)
        stream.write(
            f"\rrun-admittance: t {t:7.2f}/{total_s:.2f} s  {rate:8.0f} ticks/s  "
            f"W_ext_hat ({w[0] * 1e3:+7.2f} mN m, {w[1]:+6.2f} N, {w[2]:+6.2f} N)  saturated {100 * sat:5.1f} %"
        )
        if k >= n:
            stream.write("\n")
        stream.flush()

    return show


def run_admittance(
    spec,
    context,
    *,
    md=None,
    kd=None,
    kp=None,
    p_ref=None,
    duration_s: float | None = None,
    scenario: str | None = None,
    profile: str = "ideal",
    force: bool = False,
    yes: bool = False,
    seed: int = 0,
    force_estimate: bool = True,
    mass_compensation: bool = True,
    friction_compensation: bool = True,
    coriolis: str = "complete",
    observer_name: str | None = None,
    friction_ref: str | None = None,
    friction_table=None,
    report: bool = True,
    tag: str | None = None,
    command_line=None,
    status_stream=None,
    warn_stream=None,
) -> dict[str, Any]:
    """Run one admittance session and (optionally) its report; returns the summary."""
    from munin_cli.control import observer_store
    from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, ControllerOptions, SessionAdmittance
    from munin_cli.control.limits import enforce, limits_of_device
    from munin_cli.model.dynamics import MuninModel
    from munin_cli.session import run_session, start_run

    params = spec.params
    sc = load_scenario(scenario) if scenario else None
    if sc is not None and spec.is_hardware:
        raise InputError("--scenario: scenarios drive the simulator's environment; not available with a udp:// device")
    md = md if md is not None else (sc.gains.get("md") if sc else None)
    kd = kd if kd is not None else (sc.gains.get("kd") if sc else None)
    kp = kp if kp is not None else (sc.gains.get("kp") if sc else None)
    if md is None:
        raise InputError("--md: expected the desired mass T,X,Y (kg m^2, kg, kg) (or a --scenario with [gains])")
    kd = kd if kd is not None else (0.0, 0.0, 0.0)
    kp = kp if kp is not None else (0.0, 0.0, 0.0)
    duration_s = duration_s if duration_s is not None else (sc.duration_s if sc else None)
    if duration_s is None:
        raise InputError("--duration: expected a duration in s (or a --scenario with duration_s)")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InputError(f"--duration: expected a duration > 0 s, got {duration_s!r}")
    # the stable-range guard: refuse on hardware (unless --force), warn on the simulator
    warnings = enforce(limits_of_device(params), md, kd, kp, hardware=spec.is_hardware, force=force)
    for w in warnings:
        print(f"munin: warning: gains outside the stable range: {w}", file=warn_stream or sys.stderr)
    gains = AdmittanceGains(md=tuple(md), kd=tuple(kd), kp=tuple(kp))
    options = ControllerOptions(
        force_estimate=force_estimate, mass_compensation=mass_compensation, friction_compensation=friction_compensation, coriolis=coriolis
    )
    if observer_name:
        design = observer_store.load_named(context.observers_dir, observer_name)
        obs_src = str(context.observers_dir / f"{observer_name}.toml")
    else:
        design, obs_src = observer_store.load_active(context.observers_dir, params.sample_time)
    # friction compensation table (the active one unless told; none until one exists)
    fric_id = ""
    if friction_compensation and friction_table is None:
        from munin_cli import friction_store

        if friction_ref:
            st = friction_store.load(context.friction_dir, friction_ref)
            friction_table, fric_id = st.table, st.id
        elif friction_store.active_id(context.friction_dir) is not None:
            st = friction_store.load_active(context.friction_dir)
            friction_table, fric_id = st.table, st.id
    elif friction_table is not None:
        fric_id = getattr(friction_table, "id", "<given>")
    if not friction_compensation:
        friction_table = None

    start = sc.start_pose if sc else (0.0, 0.0, 0.0)
    p_ref0 = tuple(p_ref) if p_ref is not None else (0.0, 0.0, 0.0)
    actions = []
    from munin_cli.device.factory import confirm_enable, open_device, session_extras

    env = None
    if not spec.is_hardware:
        if profile not in PROFILES:
            raise InputError(f"--profile: expected one of {', '.join(PROFILES)}, got {profile!r}")
        if not params.workspace.contains(start):
            raise InputError(f"start pose {list(start)} outside the workspace of {params.source}")
        if sc is not None:
            env, actions = build_environment(sc)
        device = open_device(spec, profile=profile, p0=start, seed=seed, environment=env)
    else:
        device = open_device(spec, data_dir=context.data_dir)
    try:
        confirm_enable(device, yes, what="run an admittance session (motors enabled)")
    except BaseException:
        device.close()
        raise
    extras = session_extras(device)
    model = MuninModel(params)
    ctl = AdmittanceController(model, design, gains, options, friction=friction_table)
    adapter = SessionAdmittance(ctl, p_ref=p_ref0, reference=reference_schedule(sc, p_ref0) if sc else None)
    session_ctl = extras["wrap"](adapter)
    settings = {
        "scenario": sc.name if sc else "",
        "scenario_description": sc.description if sc else "",
        "profile": profile,
        "md": list(gains.md),
        "kd": list(gains.kd),
        "kp": list(gains.kp),
        "p_ref": list(p_ref0),
        "start_pose": list(start),
        "duration_s": float(duration_s),
        "force_estimate": force_estimate,
        "mass_compensation": mass_compensation,
        "friction_compensation": friction_compensation and friction_table is not None,
        "coriolis": coriolis,
        "observer_source": obs_src,
        "gain_warnings": list(warnings),
    }
    try:
        writer = start_run(
            context.runs_dir,
            "admittance",
            device,
            session_ctl,
            tag=tag or (sc.name if sc else None),
            command_line=command_line,
            protocol_file=sc.path if sc else None,
            friction_table=fric_id,
            observer_gains=design.to_dict(),
            seed=seed,
            settings=settings,
        )
        progress = _status_printer(duration_s, adapter, status_stream) if status_stream is not None else None
        supervisor = None
        if sc is not None and sc.safety:
            from munin_cli.session import SafetyLimits, Supervisor

            supervisor = Supervisor(params, SafetyLimits.from_device(params, **sc.safety), sample_time_s=params.sample_time)
        result = run_session(
            device,
            session_ctl,
            duration_s=duration_s,
            writer=writer,
            supervisor=supervisor,
            actions=actions,
            progress=progress,
            progress_every=250,
            pacer=extras["pacer"],
        )
    finally:
        device.close()
    out: dict[str, Any] = {
        **run_summary(writer, result),
        "saturated_fraction": adapter.n_saturated / max(1, adapter.n_ticks),
        "warnings": list(warnings),
        "friction_table": fric_id,
        "observer": obs_src,
    }
    from munin_cli.report.admittance import summarize, write_report

    out["summary"] = summarize(writer.run_dir)
    if report:
        out["report"] = str(write_report(writer.run_dir, context.reports_dir))
    return out


def register(app: typer.Typer) -> None:
    @app.command("run-admittance")
    def run_admittance_cmd(
        ctx: typer.Context,
        md: Annotated[Optional[str], typer.Option("--md", help="Desired mass T,X,Y (kg m^2, kg, kg).")] = None,
        kd: Annotated[Optional[str], typer.Option("--kd", help="Desired damping T,X,Y (N m s/rad, N s/m, N s/m).")] = None,
        kp: Annotated[Optional[str], typer.Option("--kp", help="Desired stiffness T,X,Y (N m/rad, N/m, N/m).")] = None,
        ref: Annotated[Optional[str], typer.Option("--ref", help="Reference pose T,X,Y (rad, m, m); default 0,0,0.")] = None,
        duration: Annotated[Optional[float], typer.Option("--duration", help="Run length (s); default: the scenario's.")] = None,
        scenario: Annotated[Optional[str], typer.Option("--scenario", help="Simulator scenario (protocols/scenarios/NAME.toml) or file.")] = None,
        profile: Annotated[str, typer.Option("--profile", help="Simulator truth profile: ideal, realistic, cable-replaced.")] = "ideal",
        force: Annotated[bool, typer.Option("--force", help="Run on hardware even with gains outside the stable range.")] = False,
        yes: Annotated[bool, typer.Option("--yes", help="Hardware: enable the motors without asking.")] = False,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the simulator's randomness.")] = 0,
        no_force_estimate: Annotated[bool, typer.Option("--no-force-estimate", help="Force estimate off (computed-torque position control, ch 6-1).")] = False,
        no_mass_compensation: Annotated[bool, typer.Option("--no-mass-compensation", help="Bypass M(p) Md^-1 (fig 6-1 ablation).")] = False,
        no_friction_compensation: Annotated[bool, typer.Option("--no-friction-compensation", help="No friction compensation.")] = False,
        coriolis: Annotated[str, typer.Option("--coriolis", help="Coriolis term: complete, thesis (discrete dM/dt pdot), none.")] = "complete",
        observer: Annotated[Optional[str], typer.Option("--observer", help="Observer file name (default: the active one).")] = None,
        friction_table: Annotated[Optional[str], typer.Option("--friction-table", help="Friction table id (default: the active one).")] = None,
        no_report: Annotated[bool, typer.Option("--no-report", help="Do not write the report.")] = False,
        tag: Annotated[Optional[str], typer.Option("--tag", help="Short tag at the end of the run id.")] = None,
        device: DeviceOption = "sim",
        device_file: DeviceFileOption = None,
        json_out: JsonOption = False,
    ) -> None:
        """Render a desired mass, damping and stiffness at the handle (eq 5-4), with the
        external wrench estimated by the observer; log the run and write a short report."""
        c = ctx_obj(ctx)
        spec = resolve_device(device, device_file, c)
        out = run_admittance(
            spec,
            c,
            md=None if md is None else tuple(parse_vector(md, 3, "--md", names="T,X,Y (kg m^2, kg, kg)")),
            kd=None if kd is None else tuple(parse_vector(kd, 3, "--kd", names="T,X,Y")),
            kp=None if kp is None else tuple(parse_vector(kp, 3, "--kp", names="T,X,Y")),
            p_ref=None if ref is None else tuple(parse_vector(ref, 3, "--ref", names="T,X,Y (rad, m, m)")),
            duration_s=duration,
            scenario=scenario,
            profile=profile,
            force=force,
            yes=yes,
            seed=seed,
            force_estimate=not no_force_estimate,
            mass_compensation=not no_mass_compensation,
            friction_compensation=not no_friction_compensation,
            coriolis=coriolis,
            observer_name=observer,
            friction_ref=friction_table,
            report=not no_report,
            tag=tag,
            command_line=["munin", *sys.argv[1:]],
            status_stream=sys.stderr if sys.stderr.isatty() and not json_out else None,
        )
        if not json_out:
            s = out["summary"]
            typer.echo(
                f"run {out['run_id']}: {out['end_reason']}, {out['n_samples']} samples "
                f"({out['t_end_s']:.3f} s simulated in {out['wall_s']:.2f} s), saturated {100 * out['saturated_fraction']:.1f} % of ticks"
            )
            for line in s.get("lines", []):
                typer.echo("  " + line)
            typer.echo(f"log: {out['run_dir']}")
            if "report" in out:
                typer.echo(f"report: {out['report']}")
        else:
            print_json(out)
        if out["exit_code"] == 130:
            print(f"munin: interrupted; {out['n_samples']} samples saved in {out['run_dir']}", file=sys.stderr)
            sys.exit(130)
        if out["exit_code"] != 0:
            raise SafetyStop(f"run stopped: {out['end_reason']}: {out['detail']} (log in {out['run_dir']})")
