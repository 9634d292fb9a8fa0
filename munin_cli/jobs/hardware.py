"""Hardware jobs: ``munin hold`` (the smallest complete hardware session, with the machine's
fitness for real-time work) and ``munin home`` (encoder initialisation at the limit switches),
both as plans executed by the engine and logged like every run."""

from __future__ import annotations

from munin_cli.device.base import counts_per_rad  # noqa: E402

from pathlib import Path
from typing import Callable

import numpy as np

from munin_cli.errors import InputError, SafetyStop
from munin_cli.jobs.interrupts import Interrupted

HOLD_GAINS = {"md": (1e-4, 0.3, 0.3), "kd": (0.005, 20.0, 20.0), "kp": (0.1, 200.0, 200.0)}


def require_homed(device) -> None:
    """Refuse a hardware session that needs homing before anything is run or logged (the
    engine calls the jobs' confirmation with the connected device before it creates the run
    folder): not homed, homed before the device's last power cycle, or offsets that disagree
    with its limit switches; the message says which and the command to run."""
    from munin_cli.device.udp_client import NotHomed

    if not getattr(device, "require_homing", False):
        return
    url = getattr(device, "url", "the device")
    if not getattr(device, "homed", True):
        problem = getattr(device, "homing_problem", "not homed")
        if "munin home" not in problem:
            problem += f" (run `munin home --device {url}`)"
        raise NotHomed(f"{url} is not homed: {problem}; nothing was run or logged")
    check = getattr(device, "_switch_problem", None)
    state = getattr(device, "_state", None)
    if check is not None and state is not None:
        problem = check(state)
        if problem:
            raise NotHomed(f"the homing offsets of {url} disagree with its limit switches ({problem}): run "
                           f"`munin home --device {url}`; nothing was run or logged")


def hardware_confirm(yes: bool, what: str = "enable the motors"):
    """The engine's ``confirm(device)`` of a hardware session: :func:`require_homed`, then ask
    before the motors are enabled (unless ``yes``). Its ``check(device)`` makes the refusals
    that need no answer (not homed, no terminal to ask on): the engine calls it first, then
    shows the run's instructions (what to set up), then asks."""
    from munin_cli.device.factory import confirm_enable, refuse_unconfirmable

    def check(device) -> None:
        require_homed(device)
        refuse_unconfirmable(device, yes, what=what)

    def confirm(device) -> None:
        require_homed(device)
        confirm_enable(device, yes, what=what)

    confirm.check = check
    return confirm


def _address(spec) -> str:
    return f"{spec.host}:{spec.port}"


def hold_plan(spec, context, *, duration_s: float, tag: str | None = None):
    """An admittance plan that holds the handle where it is: a soft spring to the first measured
    pose (gains :data:`HOLD_GAINS`), the active observer, no friction compensation table."""
    from munin_cli.engine import active_observer
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields

    if isinstance(duration_s, bool) or not isinstance(duration_s, (int, float)):  # (its range: the engine's check_plan)
        raise InputError(f"duration_s: expected a duration in s, got {duration_s!r}")
    return RunPlan(
        protocol="hold", name="hold", tag=tag or "", duration_s=float(duration_s),
        device=DevicePlan(**device_plan_fields(spec.params, backend="udp", address=_address(spec)), profile=""),
        controller=AdmittancePlan(md=HOLD_GAINS["md"], kd=HOLD_GAINS["kd"], kp=HOLD_GAINS["kp"], p_ref=(), friction_compensation=False),
        observer=active_observer(context.data_dir),
    )


def hold_session(spec, context, *, duration_s: float, yes: bool, tag: str | None = None, command_line: list[str] | None = None,
                 progress=None) -> dict:
    """Run the hold plan; returns the summary (run_dir, n_samples, end_reason, exit_code,
    timing, link, fitness). The fitness verdict goes into run.toml ``[hardware.fitness]``."""
    from munin_cli import logs
    from munin_cli.engine import execute

    if not spec.is_hardware:
        raise InputError(f"device: hold needs a hardware device udp://HOST:PORT, got {spec.backend!r}")
    plan = hold_plan(spec, context, duration_s=duration_s, tag=tag)
    res = execute(plan, context.data_dir, command_line=command_line, confirm=hardware_confirm(yes),
                  progress=None if progress is None else (lambda _i, k, n, _c: progress(k, n)))
    hw = dict(res.stats.get("hardware", {}))
    if hw.get("timing"):
        from munin_cli.device.realtime import fitness_verdict, system_facts

        hw["fitness"] = fitness_verdict(hw["timing"], hw.get("realtime"), system_facts(),
                                        watchdog_stop=res.end_reason == "watchdog").as_dict()
        meta = logs.read_meta(res.run_dir)
        meta.setdefault("hardware", {})["fitness"] = hw["fitness"]
        logs.write_run_toml(res.run_dir, meta)
    out = {k: v for k, v in res.summary().items() if k != "hardware"}
    return {**out, **hw}


def homing_plans_base(spec_or_params):
    """The homing configuration of the device file as the fields of a ``HomingPlan``."""
    from munin_cli.device.homing import load_homing_config

    cfg = load_homing_config(getattr(spec_or_params, "params", spec_or_params))
    return cfg, {"switch_angle_rad": tuple(cfg.switch_angle_rad), "side": tuple(cfg.side), "current_limit_A": cfg.current_limit_A,
                 "speed_rad_s": cfg.speed_rad_s, "slow_speed_rad_s": cfg.slow_speed_rad_s, "backoff_rad": cfg.backoff_rad,
                 "leg_timeout_s": cfg.leg_timeout_s}


def homing_runs(params, device_plan, data_dir: Path, fields: dict, *, confirm=None, say: Callable[[str], None] | None = None,
                command_line=None, park_pose=None) -> dict:
    """The homing sequence as two plans executed by the engine (locate, then legs; between them
    the start pose is solved with the motors off). ``device_plan``: a :class:`DevicePlan` with
    ``homed = False`` (hardware, or the simulator with its limit switches). Returns the legs'
    result (offsets, counts at the switches, residual), the located start pose, both runs."""
    from munin_cli.device.homing import LOCATE_RMS_M, locate_start_pose
    from munin_cli.engine import Stores, execute
    from munin_cli.model.kinematics import AssemblyError, fk, ik
    from munin_cli.plan import HomingPlan, RunPlan

    import time

    say = say or (lambda m: None)
    t0 = time.perf_counter()
    ws = params.workspace
    park = tuple(0.5 * (lo + hi) for lo, hi in (ws.theta, ws.x, ws.y)) if park_pose is None else tuple(float(v) for v in park_pose)
    stores = Stores(Path(data_dir))
    locate = RunPlan(protocol="home", name="locate", tag="locate", device=device_plan, duration_s=5.0,
                     controller=HomingPlan(phase="locate", park_pose=park, **fields))
    locating = "locating the handle (small loop around the parking pose)"
    if device_plan.is_hardware:  # said once the motors may come on, not before the question (nor after a no)
        def confirm_locate(d, _confirm=confirm):
            if _confirm is not None:
                _confirm(d)
            say(locating)
    else:  # (the engine asks nothing on the simulator)
        say(locating)
        confirm_locate = confirm
    r1 = execute(locate, data_dir, command_line=command_line, stores=stores, confirm=confirm_locate)
    _raise_for(r1, "homing (locate)")
    loc = r1.stats["result"]
    counts0 = np.asarray(loc["counts0"], dtype=float)
    rpc = 1.0 / counts_per_rad(params)
    p_s, rms = locate_start_pose(params, np.asarray(loc["samples"]), np.asarray(park))  # the motors are off
    if not (rms < LOCATE_RMS_M and ws.contains(p_s)):
        raise SafetyStop(
            f"homing: could not locate the handle from its motion (handle-length mismatch {rms * 1e3:.2f} mm rms, start pose "
            f"estimate {np.round(p_s, 4).tolist()}); park it at {list(park)} and run `munin home` again (log {r1.run_dir})")
    say(f"handle started at ({p_s[0]:+.4f} rad, {p_s[1] * 1e3:+.2f} mm, {p_s[2] * 1e3:+.2f} mm); mismatch {rms * 1e6:.0f} um rms")
    offsets = ik(params.geometry, p_s) - counts0 * rpc
    try:
        here = fk(params.geometry, np.asarray(loc["counts_back"], dtype=float) * rpc + offsets)
    except AssemblyError:
        here = p_s
    legs = RunPlan(protocol="home", name="legs", tag="legs", device=device_plan, duration_s=4 * fields["leg_timeout_s"] + 1.0,
                   controller=HomingPlan(phase="legs", park_pose=tuple(float(v) for v in here), offsets_rad=tuple(float(v) for v in offsets),
                                         **fields))
    state = {"leg": -1}

    def tick(_i, _k, _n, ctl):
        if getattr(ctl, "leg", -1) != state["leg"] and ctl.leg < 4:
            state["leg"] = ctl.leg
            say(f"leg {ctl.leg + 1} of 4: to its switch and back ({time.perf_counter() - t0:.1f} s elapsed; each leg at most "
                f"{fields['leg_timeout_s']:g} s)")

    r2 = execute(legs, data_dir, command_line=command_line, stores=stores, progress=tick, progress_every=50)
    _raise_for(r2, "homing (legs)")
    return {**r2.stats["result"], "start_pose": [float(v) for v in p_s], "runs": [r1, r2], "hardware": r2.stats.get("hardware", {})}


def home_device(spec, data_dir: Path, *, yes: bool, progress: Callable[[str], None] | None = None, command_line=None,
                park_pose=None) -> dict:
    """Home the hardware (:func:`homing_runs`), store the offsets under
    ``<data-dir>/homing/<device>.toml`` and return them."""
    from munin_cli.device.factory import confirm_enable
    from munin_cli.device.homing import HomingRecord, save_homing, utc_text_now
    from munin_cli.plan import DevicePlan, device_plan_fields

    if not spec.is_hardware:
        raise InputError(f"device: homing needs a hardware device udp://HOST:PORT, got {spec.backend!r}")
    params = spec.params
    cfg, fields = homing_plans_base(spec)
    dev = DevicePlan(**device_plan_fields(params, backend="udp", address=_address(spec)), profile="", homed=False)
    what = f"home (motors on, at most {cfg.current_limit_A:g} A per motor)"
    from types import SimpleNamespace

    from munin_cli.device.factory import refuse_unconfirmable

    # before 'locating the handle' and the connection (the refusal was the third line, after both)
    refuse_unconfirmable(SimpleNamespace(url=f"udp://{_address(spec)}"), yes, what=what)
    try:
        res = homing_runs(params, dev, data_dir, fields, confirm=lambda d: confirm_enable(d, yes, what=what), say=progress,
                          command_line=command_line, park_pose=park_pose)
    except Interrupted:
        raise
    except KeyboardInterrupt:  # Ctrl-C outside a run's loop (connecting, between the two runs)
        raise Interrupted(f"home: stopped outside a run (connecting, or between locating and the legs); {_HOMING_NOT_STORED}") from None
    hw = res["hardware"]
    rec = HomingRecord(
        device=params.name, address=_address(spec), boot_id=int(hw.get("boot_id") or 0),
        offsets_rad=tuple(float(v) for v in res["offsets_rad"]), counts_at_switch=tuple(int(v) for v in res["counts_at_switch"]),
        switch_angle_rad=cfg.switch_angle_rad, homed_utc=utc_text_now(), bar_residual_m=float(res["bar_residual_m"]),
    )
    path = save_homing(data_dir, rec)
    out = rec.as_dict()
    r1, r2 = res["runs"]
    out.update(path=str(path), duration_s=r1.wall_s + r2.wall_s, legs_s=res["legs_s"], link=hw.get("link", {}),
               runs=[str(r1.run_dir), str(r2.run_dir)], start_pose=res["start_pose"])
    return out


#: the end of the line of an interrupted homing: what holds and how to go on
_HOMING_NOT_STORED = ("the motors are disabled and no homing offsets were stored (a homing record from before is unchanged); "
                      "run `munin home` again to home the device")


def _raise_for(res, what: str) -> None:
    from munin_cli.engine import raise_for

    if res.exit_code == 130:  # Ctrl-C in the run: its log is kept (end reason interrupted), nothing stored
        raise Interrupted(f"{what} stopped after {res.n_samples} samples, saved in {res.run_dir} (end reason interrupted); "
                          f"{_HOMING_NOT_STORED}")
    if res.end_reason == "watchdog":
        from munin_cli.device.udp_client import watchdog_advice

        raise SafetyStop(f"{what} stopped: device watchdog expired: {watchdog_advice(res.plan.device.address)}; then run "
                         f"`munin home` again (log {res.run_dir})")
    raise_for(res, what)
