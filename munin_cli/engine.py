"""The run engine: the one place that executes :class:`munin_cli.plan.RunPlan` s.

For each plan, :func:`execute` does what every run needs, in one way:

1. loads the plan's device file (once per file) and warns when its sha256 differs from the
   one the plan was made with;
2. selects the stores by id, once per batch: the observer named by the plan (``""``: the
   thesis' default design) and the friction table (``""``: none; compensation then uses zero
   friction, as for the joints a table does not cover);
3. opens the device: the simulator with the plan's profile, seed, start pose or joint angles
   and environment, or the UDP hardware client (showing the operator the plan's instructions
   before each run, and asking once per batch before the motors are enabled, after the first
   run's instructions; the refusals that need no answer, not homed or no terminal to ask on,
   come first and alone, never after an instruction for a run that does not happen);
4. builds the controller of the plan (admittance, joint PD, constant currents) and the
   session's supervisor with the plan's safety overrides;
5. creates the run folder, whose ``run.toml`` records the plan (``[plan]``), starts the log
   writer, runs the session (:func:`munin_cli.session.run_session`, called from nowhere
   else), closes the device, and returns a :class:`RunResult` with the exit code of the
   outcome (0 done, 1 safety stop or device fault, 130 interrupted).

A batch stops at the first run that did not complete (``stop_on_failure``). Errors raised
here are domain errors (values, limits, files); the CLI turns them into its one-line message.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from munin_cli.errors import InputError, warn
from munin_cli.plan import AdmittancePlan, ConstantPlan, EnvironmentPlan, HomingPlan, JointPDPlan, RunPlan


@dataclass
class RunResult:
    """What one executed plan gave: where its log is, how it ended, and its counters."""

    plan: RunPlan
    run_id: str
    run_dir: Path
    end_reason: str
    exit_code: int
    detail: str
    n_samples: int
    t_end_s: float
    wall_s: float
    stats: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.exit_code == 0

    def summary(self) -> dict[str, Any]:
        """The fields every run-producing command reports (and prints with ``--json``)."""
        return {
            "run_id": self.run_id,
            "run_dir": str(self.run_dir),
            "n_samples": self.n_samples,
            "end_reason": self.end_reason,
            "detail": self.detail,
            "exit_code": self.exit_code,
            "t_end_s": self.t_end_s,
            "wall_s": self.wall_s,
            **self.stats,
        }


@dataclass
class Stores:
    """Where runs go and where the observer and friction stores are; loaded designs and
    tables are cached by id for the batch."""

    data_dir: Path
    _observers: dict = field(default_factory=dict)
    _tables: dict = field(default_factory=dict)
    _devices: dict = field(default_factory=dict)

    @property
    def runs_dir(self) -> Path:
        return Path(self.data_dir) / "runs"

    def device(self, plan: RunPlan):
        from munin_cli.model.params import load_device

        path = plan.device.device_file
        if not path:
            raise InputError("plan: no device file")
        if path not in self._devices:
            params = load_device(path)
            if plan.device.device_sha256 and params.sha256 != plan.device.device_sha256:
                warn(f"{path} changed since the plan was made (sha256 {plan.device.device_sha256[:12]} then, "
                     f"{params.sha256[:12]} now); running with the file as it is now")
            self._devices[path] = params
        return self._devices[path]

    def observer(self, name: str, sample_time_s: float):
        """``(design, source)`` of an observer name (``""``: the thesis' default design)."""
        from munin_cli.control import observer_store

        key = (name, float(sample_time_s))
        if key not in self._observers:
            if name:
                d = Path(self.data_dir) / "observers"
                self._observers[key] = (observer_store.load_named(d, name), str(d / f"{name}.toml"))
            else:
                self._observers[key] = observer_store.thesis_default(sample_time_s)
        return self._observers[key]

    def for_plan(self, plan: RunPlan):
        """``(params, observer, friction)``: what a plan's run needs from the files, as data
        (a worker without the data directory can run the plan with them)."""
        params = self.device(plan)
        c = plan.controller
        if isinstance(c, AdmittancePlan):
            return params, self.observer(plan.observer, float(params.sample_time)), self.friction(plan.friction_table) if c.friction_compensation else None
        return params, None, None

    def friction(self, table_id: str):
        """The friction lookup of a table id (``""``: None)."""
        if not table_id:
            return None
        if table_id not in self._tables:
            from munin_cli import friction_store

            self._tables[table_id] = friction_store.load(Path(self.data_dir) / "friction", table_id).table
        return self._tables[table_id]


def active_observer(data_dir: Path) -> str:
    """The name of the active observer (``""`` when there is none: the thesis' defaults). An
    ``ACTIVE`` marker naming a missing observer file is an error saying so."""
    from munin_cli.control import observer_store

    return observer_store.active_existing(Path(data_dir) / "observers") or ""


def active_friction_table(data_dir: Path) -> str:
    """The id of the active friction table (``""`` when there is none). An ``active`` marker
    naming a missing or broken table is an error, never a silent "no table"."""
    from munin_cli import friction_store

    fdir = Path(data_dir) / "friction"
    if friction_store.active_id(fdir) is None:
        return ""
    return friction_store.load_active(fdir).id


# ----------------------------------------------------------------------------- builders
def build_environment(env: EnvironmentPlan, prompt: Callable[[str], None] | None = None):
    """The simulator's :class:`munin_cli.sim.environment.Environment` of a plan and the
    session actions that move its spring anchors."""
    from munin_cli.session import Action
    from munin_cli.sim.environment import ChirpWrench, Environment, HandImpedance, RampWrench, Spring, StepWrench

    e = Environment()
    for w in env.wrenches:
        if w.kind == "step":
            e.add_wrench(StepWrench(w.wrench, t_on_s=w.t_start_s, t_off_s=w.t_end_s))
        elif w.kind == "ramp":
            e.add_wrench(RampWrench(w.wrench, t_start_s=w.t_start_s, t_end_s=w.t_end_s))
        elif w.kind == "chirp":
            e.add_wrench(ChirpWrench(w.wrench, f0_Hz=w.f0_Hz, f1_Hz=w.f1_Hz, duration_s=w.t_end_s - w.t_start_s, t_start_s=w.t_start_s))
        elif w.kind == "multisine":
            from munin_cli.sim.environment import MultisineWrench

            e.add_wrench(MultisineWrench(w.wrench, w.f0_Hz, w.f1_Hz, w.period_s, w.n_lines, t_start_s=w.t_start_s, t_end_s=w.t_end_s,
                                         ramp_s=w.ramp_s))
        else:
            raise InputError(f"wrench kind: expected step, ramp, chirp or multisine, got {w.kind!r}")
    for s in env.springs:
        e.add_spring(Spring(s.stiffness_N_m, s.anchor_m, s.rest_length_m))
    for h in env.hands:
        e.add_hand(HandImpedance.from_waypoints(h.stiffness, h.damping, h.path))
    actions = [
        Action(m.t_s, _anchor_mover(m.spring, m.anchor_m), f"spring {m.spring} anchor -> {list(m.anchor_m)}")
        for m in env.anchor_moves
    ]
    return e, actions


def _anchor_mover(index: int, anchor):
    def move(device):
        device.environment.set_anchor(index, anchor)

    return move


def _anchor_prompts(env: EnvironmentPlan) -> list[tuple[float, str]]:
    return [(m.t_s, f"move spring {m.spring + 1}'s anchor to x = {m.anchor_m[0]:.3f} m, y = {m.anchor_m[1]:.3f} m now")
            for m in env.anchor_moves]


def open_device(plan: RunPlan, params, data_dir: Path):
    """``(device, actions)`` of the plan's device (see the module docstring)."""
    d = plan.device
    if d.is_hardware:
        from munin_cli.device.factory import reply_timeout_s
        from munin_cli.device.udp_client import UdpDevice

        host, _, port = d.address.rpartition(":")
        device = UdpDevice(params, host, int(port), data_dir=data_dir, require_homing=d.homed, timeout_s=reply_timeout_s(params))
        if isinstance(plan.controller, HomingPlan):
            device.limit_current(plan.controller.current_limit_A)
        device.decoupled = bool(d.decoupled) or not d.homed  # no pose before homing
        return device, []
    from munin_cli.device.sim_device import open_sim_device

    env, actions = (None, []) if d.environment.empty else build_environment(d.environment)
    kw = {}
    c = plan.controller
    if isinstance(c, HomingPlan):  # the simulated limit switches of the [homing] section
        kw = {"limit_switch_angles_rad": c.switch_angle_rad, "limit_switch_sides": c.side}
    device = open_sim_device(
        params, d.profile, p0=d.start_pose, pdot0=d.start_pdot, q0=d.q0_rad or None, decoupled=d.decoupled,
        environment=env, seed=d.seed, **kw,
    )
    if isinstance(c, HomingPlan):
        device.limit_current(c.current_limit_A)
    return device, actions


def build_controller(plan: RunPlan, params, observer=None, friction=None, *, prompt: Callable[[str], None] | None = None):
    """``(session controller, provenance)`` of the plan's controller spec; ``observer`` is the
    ``(design, source)`` and ``friction`` the lookup (or None) the stores gave for the plan's
    ids (:meth:`Stores.for_plan`)."""
    c = plan.controller
    if isinstance(c, ConstantPlan):
        from munin_cli.session import ConstantCurrents

        return ConstantCurrents(c.currents_A), {}
    if isinstance(c, JointPDPlan):
        from munin_cli.control.joint_pd import JointPD, JointReference

        ts = float(params.sample_time)
        ctl = JointPD(
            JointReference(c.times_s, c.positions_rad), kp=c.kp, kd=c.kd, torque_per_amp=c.torque_per_amp,
            current_limit=c.current_limit_A, sample_time_s=ts, velocity_filter_hz=c.velocity_filter_hz,
            n_samples=int(round(plan.duration_s / ts)), lead_in_s=c.lead_in_s, max_lag_rad=c.max_lag_rad, max_lag_s=c.max_lag_s,
        )
        return ctl, {}
    if isinstance(c, HomingPlan):
        from munin_cli.device.homing_control import LegsController, LocateController

        if c.phase == "locate":
            return LocateController(params, c), {}
        if c.phase == "legs":
            return LegsController(params, c), {}
        raise InputError(f"homing plan: phase: expected locate or legs, got {c.phase!r}")
    if isinstance(c, AdmittancePlan):
        from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, AdmittanceSession, ControllerOptions
        from munin_cli.model.dynamics import MuninModel

        if not c.md:
            raise InputError("admittance plan: no desired mass md")
        design, source = observer
        table = friction if c.friction_compensation else None
        gains = AdmittanceGains(md=c.md, kd=c.kd, kp=c.kp)
        opts = ControllerOptions(force_estimate=c.force_estimate, mass_compensation=c.mass_compensation,
                                 friction_compensation=c.friction_compensation, coriolis=c.coriolis)
        ctl = AdmittanceController(MuninModel(params), design, gains, opts, friction=table)
        lead = None
        prompts: list = []
        if plan.device.is_hardware:
            if c.lead_in_s > 0:
                lead = (c.lead_in_s, AdmittanceGains(md=c.md, kd=c.hold_kd, kp=c.hold_kp),
                        ControllerOptions(force_estimate=False, mass_compensation=True, friction_compensation=True))
            prompts = _anchor_prompts(plan.device.environment)
        session_ctl = AdmittanceSession(
            ctl, p_ref=c.p_ref or None, references=c.references, dither=c.dither, dither_hz=c.dither_hz,
            start_pose=plan.device.start_pose, lead_in=lead, prompts=prompts, prompt=prompt,
        )
        prov = {"observer_gains": design.to_dict() | {"source": source}, "friction_active": table is not None}
        return session_ctl, prov
    raise InputError(f"plan controller: unknown kind {getattr(c, 'kind', type(c).__name__)!r}")


# ----------------------------------------------------------------------------- execute
def execute(
    plans: RunPlan | Sequence[RunPlan],
    data_dir: str | Path,
    *,
    command_line: Sequence[str] | None = None,
    confirm: Callable[[Any], None] | None = None,
    prompt: Callable[[str], None] | None = None,
    progress: Callable[[int, int, int, Any], None] | None = None,
    progress_every: int = 1000,
    stop_on_failure: bool = True,
    stores: Stores | None = None,
    part_rows: int | None = None,
    executor=None,
):
    """Execute one plan (returns its :class:`RunResult`) or a sequence (returns the list, in
    plan order, stopping after the first that did not complete when ``stop_on_failure``).

    ``confirm(device)``: asked once before the first hardware run enables the motors (it raises
    to refuse). ``prompt(text)``: tells the hardware operator what to do (the plan's
    ``instructions`` before a run, after ``confirm.check`` and before ``confirm`` when it has them; spring-anchor moves during it). ``progress(index, k, n,
    controller)``: every ``progress_every`` ticks of run ``index`` (``controller`` None when
    the run went to a worker; ``k == n`` when it is done).

    ``executor``: an object with ``submit(fn, *args)`` returning futures with ``result()``
    (a :class:`concurrent.futures.ProcessPoolExecutor`, a ``dask.distributed.Client``; see
    :func:`make_executor`). Simulator plans then run on it in parallel as data: each worker
    gets the plan, the device parameters, the observer design and the friction lookup, runs
    the session into memory and returns the samples (Arrow tables); only this process writes
    run folders, so workers need no shared file system. Same plans and seeds give the same
    samples on any executor. Hardware plans always run here, one at a time, logged as they go."""
    single = isinstance(plans, RunPlan)
    batch = [plans] if single else list(plans)
    stores = stores or Stores(Path(data_dir))
    from munin_cli.limits import check_plan

    for p in batch:  # every plan of the batch within its physical ranges before the first run (docs/limits.md)
        check_plan(p, stores.device(p) if p.device.device_file else None)
    if executor is not None and len(batch) > 1 and not any(p.device.is_hardware for p in batch):
        results = _execute_parallel(batch, stores, executor, command_line=command_line, progress=progress,
                                    stop_on_failure=stop_on_failure)
        return results[0] if single else results
    results: list[RunResult] = []
    confirmed = False
    for index, plan in enumerate(batch):
        res = _execute_one(
            plan, index, stores, command_line=command_line, confirm=None if confirmed else confirm, prompt=prompt,
            progress=progress, progress_every=progress_every, part_rows=part_rows,
        )
        confirmed = confirmed or plan.device.is_hardware
        results.append(res)
        if not res.ok and (stop_on_failure or res.exit_code == 130):  # Ctrl-C stops the batch anyway
            break
    return results[0] if single else results


def _tag(plan: RunPlan):
    """The run id's tag: the plan's tag, else its name (a dot reads 'p': md0.2 -> md0p2)."""
    import re

    tag = plan.tag or (plan.name if plan.name != plan.protocol else None)
    return re.sub(r"[^A-Za-z0-9_-]", "-", tag.replace(".", "p")) if tag else tag


def _session(plan: RunPlan, params, observer, friction, *, runs_dir, data_dir, command_line, confirm, prompt, progress,
             progress_every, part_rows, index: int = 0):
    """Open the device, build the controller, run the session into a writer (a run folder under
    ``runs_dir``, or memory when ``runs_dir`` is None); returns ``(session result, writer,
    controller)``. The device is closed on every path."""
    from munin_cli.device.factory import session_extras
    from munin_cli.session import SafetyLimits, Supervisor, run_session, start_run

    controller, prov = build_controller(plan, params, observer, friction, prompt=prompt)
    limits = SafetyLimits.from_device(params, **dict(plan.safety))
    device, actions = open_device(plan, params, data_dir)
    if getattr(plan.controller, "current_limit_A", 0.0) > 0 and not isinstance(plan.controller, HomingPlan):
        device.limit_current(plan.controller.current_limit_A)
    writer = None
    try:
        if plan.device.is_hardware:
            check = getattr(confirm, "check", None)
            if check is not None:
                check(device)  # the refusals that need no answer (not homed, no terminal) before anything is announced
            if plan.instructions and prompt is not None:
                prompt(plan.instructions)  # what to set up: before the question, which is then the operator's pause
            if confirm is not None:
                confirm(device)
        extras = session_extras(device)
        watched = controller
        if isinstance(plan.controller, AdmittancePlan):  # every rendering session: the oscillation detector
            from munin_cli.oscillation import OscillationWatch

            broadband = any(w.kind in ("multisine", "chirp") for w in plan.device.environment.wrenches)
            watched = OscillationWatch(controller, limits, float(params.sample_time), float(device.current_limit_A),
                                       half_period=not broadband)
        session_ctl = extras["wrap"](watched)
        writer = start_run(
            runs_dir, plan.protocol, device, session_ctl, tag=_tag(plan), command_line=command_line,
            protocol_file=plan.protocol_file or None, friction_table=plan.friction_table if prov.get("friction_active") else "",
            observer_gains=prov.get("observer_gains"), seed=plan.device.seed, plan=plan.to_dict(), part_rows=part_rows,
        )
        sup = Supervisor(params, limits, decoupled=plan.device.decoupled or not plan.device.homed, sample_time_s=device.sample_time_s)
        lead = plan.controller.lead_in_s if isinstance(plan.controller, AdmittancePlan) and plan.device.is_hardware else 0.0
        def tick(k, n, _i=index, _c=controller):
            progress(_i, k, n, _c)
        res = run_session(device, session_ctl, duration_s=plan.duration_s + lead, writer=writer, supervisor=sup,
                          actions=actions, pacer=extras["pacer"], progress=tick if progress is not None else None, progress_every=progress_every)
    except BaseException as exc:
        if writer is not None and not writer.closed:
            code = 130 if isinstance(exc, KeyboardInterrupt) else getattr(exc, "exit_code", 1)
            writer.close("interrupted" if code == 130 else "error", end_detail=f"{type(exc).__name__}: {exc}", exit_code=code)
        raise
    finally:
        device.close()
    return res, writer, controller


def _stats(controller, writer) -> dict:
    stats = {}
    result = getattr(controller, "result", None)
    if callable(result):
        stats["result"] = result()
    n_sat = getattr(controller, "n_saturated", None)
    if n_sat is not None:
        stats["saturated_fraction"] = n_sat / max(1, getattr(controller, "n_ticks", 0))
    hw = writer.meta.get("hardware")
    if hw:
        stats["hardware"] = hw
    return stats


def _execute_one(plan: RunPlan, index: int, stores: Stores, *, command_line, confirm, prompt, progress, progress_every, part_rows) -> RunResult:
    params, observer, friction = stores.for_plan(plan)
    res, writer, controller = _session(
        plan, params, observer, friction, runs_dir=stores.runs_dir, data_dir=stores.data_dir, command_line=command_line,
        confirm=confirm, prompt=prompt, progress=progress, progress_every=progress_every, part_rows=part_rows, index=index,
    )
    return RunResult(plan, str(writer.meta["run_id"]), Path(writer.run_dir), res.end_reason, res.exit_code, res.detail,
                     writer.n_samples, res.t_end_s, res.wall_s, _stats(controller, writer))


def run_in_memory(plan: RunPlan, params, observer, friction, command_line=None) -> dict:
    """Worker side of a parallel batch: run a simulator plan with the given device parameters,
    observer and friction lookup, into memory. Returns plain data: the run.toml fields, the
    sample parts (Arrow tables) and the outcome."""
    res, writer, controller = _session(
        plan, params, observer, friction, runs_dir=None, data_dir=None, command_line=command_line, confirm=None,
        prompt=None, progress=None, progress_every=1000, part_rows=None,
    )
    return {"meta": dict(writer.meta), "parts": list(writer.parts), "end_reason": res.end_reason, "exit_code": res.exit_code,
            "detail": res.detail, "n_samples": writer.n_samples, "t_end_s": res.t_end_s, "wall_s": res.wall_s,
            "stats": _stats(controller, writer)}


def as_finished(futures):
    """``(index, future)`` of ``futures`` as each finishes, in the order they finish (not the
    order given): a process pool's through ``concurrent.futures.wait``, a Dask client's by
    polling ``done()``. What batch progress counts, so that a long first run does not hold
    the count of the runs done after it."""
    import concurrent.futures as cf
    import time

    pending = dict(enumerate(futures))
    while pending:
        if all(isinstance(f, cf.Future) for f in pending.values()):
            done = cf.wait(list(pending.values()), return_when=cf.FIRST_COMPLETED)[0]
            ready = sorted(i for i, f in pending.items() if f in done)
        else:
            ready = [i for i, f in pending.items() if f.done()]
            if not ready:
                time.sleep(0.02)
                continue
        for i in ready:
            yield i, pending.pop(i)


def _execute_parallel(batch, stores: Stores, executor, *, command_line, progress, stop_on_failure) -> list[RunResult]:
    from munin_cli import logs

    futures = []
    for plan in batch:
        params, observer, friction = stores.for_plan(plan)
        futures.append(executor.submit(run_in_memory, plan, params, observer, friction, list(command_line or [])))
    results: list[RunResult] = []
    failed = False
    finished: dict[int, Any] = {}
    nxt = 0
    for i, fut in as_finished(futures):
        finished[i] = fut
        if progress is not None:  # counted as it finishes, written below in the batch's order
            progress(i, 1, 1, None)
        while nxt in finished:
            plan, out = batch[nxt], finished.pop(nxt).result()  # (a worker's exception: raised in the batch's order)
            nxt += 1
            if failed:
                continue  # a later plan of a stopped batch: computed, not logged
            run_id, run_dir = logs.write_run_folder(stores.runs_dir, plan.protocol, _tag(plan), out["meta"], out["parts"],
                                                    protocol_file=plan.protocol_file or None)
            results.append(RunResult(plan, run_id, run_dir, out["end_reason"], out["exit_code"], out["detail"], out["n_samples"],
                                     out["t_end_s"], out["wall_s"], out["stats"]))
            if stop_on_failure and out["exit_code"] != 0:
                failed = True
    return results


def run_and_summarize(plan: RunPlan, params, observer, friction, summarize) -> dict:
    """Worker side of :func:`summarize_plans`: run into memory, keep only ``summarize(plan,
    samples)`` (a DataFrame of the run's samples) and the outcome."""
    import pyarrow as pa

    out = run_in_memory(plan, params, observer, friction)
    table = pa.concat_tables(out["parts"]).to_pandas() if out["parts"] else None
    return {"end_reason": out["end_reason"], "exit_code": out["exit_code"], "detail": out["detail"], "n_samples": out["n_samples"],
            "wall_s": out["wall_s"], **summarize(plan, table)}


def summarize_plans(plans: Sequence[RunPlan], data_dir: str | Path, summarize, *, executor=None, stores: Stores | None = None,
                    progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """Run many simulator plans (thousands: a stability map) and keep only a summary of each:
    ``summarize(plan, samples) -> dict`` (a module-level function, so a worker can import it;
    ``samples`` a DataFrame or None), with the run's end reason, exit code, detail. No run
    folders are written (runs that must be kept go through :func:`execute`). On ``executor``
    in parallel, else here; same numbers either way. ``progress(done, total)``."""
    plans = list(plans)
    if any(p.device.is_hardware for p in plans):
        raise InputError("summarize_plans: simulator plans only (hardware runs go through execute, one at a time, logged)")
    stores = stores or Stores(Path(data_dir))
    args = [(p, *stores.for_plan(p)) for p in plans]
    out: list[dict] = []
    if executor is None:
        for i, a in enumerate(args):
            out.append(run_and_summarize(*a, summarize))
            if progress is not None:
                progress(i + 1, len(args))
        return out
    futures = [executor.submit(run_and_summarize, *a, summarize) for a in args]
    for n, (_, f) in enumerate(as_finished(futures), start=1):
        f.result()  # (a worker's exception: raised as soon as its run ends)
        if progress is not None:
            progress(n, len(futures))
    return [f.result() for f in futures]


def make_executor(workers: int | None = None, scheduler: str | None = None):
    """The executor of a parallel batch: a ``dask.distributed.Client`` for ``scheduler``
    (``tcp://HOST:PORT``; the optional extra ``pip install -e '.[cluster]'``), else a local
    process pool of ``workers`` processes (default: the number of cores; 1: None, everything
    runs in this process). Use it as a context manager."""
    import contextlib
    import os

    if scheduler:
        try:
            from dask.distributed import Client
        except ImportError:
            raise InputError("scheduler: a Dask cluster needs dask.distributed (pip install -e '.[cluster]')") from None
        try:
            return Client(scheduler, timeout=10)
        except (OSError, TimeoutError) as exc:
            raise InputError(f"scheduler: cannot reach the Dask scheduler at {scheduler} ({exc})") from None
        except ValueError as exc:  # dask's parse of the address: no port, a port that is no number, an unknown scheme
            raise InputError(f"scheduler: expected an address tcp://HOST:PORT, got {scheduler!r} ({exc})") from None
    n = workers if workers is not None else (os.cpu_count() or 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise InputError(f"workers: expected an integer >= 1, got {workers!r}")
    if n == 1:
        return contextlib.nullcontext(None)
    import multiprocessing

    return local_pool_class()(max_workers=n, mp_context=multiprocessing.get_context("spawn"))


@functools.cache
def local_pool_class():
    """The class of :func:`make_executor`'s local pools (made on first use: a command without
    a pool does not import concurrent.futures' process pool)."""
    from concurrent.futures import ProcessPoolExecutor

    class LocalPool(ProcessPoolExecutor):
        """The local process pool of :func:`make_executor`: Ctrl-C is the parent's alone.

        A terminal sends Ctrl-C to the whole process group, worker processes included: a
        worker still importing printed a traceback, and the pool finished every queued run
        before the command could stop. So entering the pool starts its workers with SIGINT
        ignored (they inherit that, and Python then installs no KeyboardInterrupt handler),
        and leaving it by Ctrl-C cancels the runs still queued (the running ones end with
        their run; nothing of theirs is written)."""

        def __enter__(self):
            import signal
            import threading

            if threading.current_thread() is threading.main_thread():
                old = signal.signal(signal.SIGINT, signal.SIG_IGN)
                try:  # one trivial task per worker starts them all now
                    for _ in range(self._max_workers):
                        self.submit(int)
                finally:
                    signal.signal(signal.SIGINT, old)
            return self

        def __exit__(self, exc_type, exc, tb):
            if exc_type is not None and issubclass(exc_type, KeyboardInterrupt):
                self.shutdown(wait=False, cancel_futures=True)
                return False
            return super().__exit__(exc_type, exc, tb)

    return LocalPool


#: the table of ``run.toml`` each value :func:`munin_cli.limits.check_plan` (and the simulator's
#: profile check) names by its field is in
_PLAN_TABLES = {"duration_s": "plan", "seed": "plan.device", "start_pose": "plan.device", "profile": "plan.device",
                "md": "plan.controller", "kd": "plan.controller", "kp": "plan.controller", "p_ref": "plan.controller",
                "dither_hz": "plan.controller", "velocity_filter_hz": "plan.controller"}
#: the labels that make a run a member of a validation (its id, and the run's place in it)
MEMBERSHIP_LABELS = ("validation", "validation_index")


def rerun_plan(run_dir: str | Path, stores: Stores) -> RunPlan:
    """The plan a rerun of the run in ``run_dir`` executes (``munin runs rerun``): its
    ``run.toml``'s ``[plan]`` read back and checked as a plan made from the command line or a
    protocol file is (:func:`munin_cli.plan.plan_of`: types, choices and ranges; then, with
    the plan's device file, :func:`munin_cli.limits.check_plan`: the start pose and references
    inside the workspace, the seed, the duration; and the simulator's profile): a wrong value is
    one InputError naming the file, the table and the key. The new run is not a member of the
    validation the old one belonged to: the labels ``validation`` and ``validation_index``
    are dropped (a report of that validation holds its own runs, one per index; the rerun's
    ``command_line`` says what it reran). ``stores``: those of the batch that executes it."""
    from munin_cli.limits import check_plan
    from munin_cli.logs import RUN_FILE, read_meta
    from munin_cli.plan import plan_of

    source = str(Path(run_dir) / RUN_FILE)
    plan = plan_of(read_meta(run_dir), source)
    if not plan.device.device_file:
        raise InputError(f"{source}: [plan.device] key 'device_file': expected the path of a device file, got ''")
    if not Path(plan.device.device_file).is_file():
        raise InputError(f"{source}: [plan.device] key 'device_file': expected a device file, got {plan.device.device_file!r} "
                         "(no such file)")
    params = stores.device(plan)  # (the batch's stores: the engine neither loads it again nor warns twice)
    try:
        if not plan.device.is_hardware:
            from munin_cli.sim.profiles import check_profile

            check_profile(params, plan.device.profile)
        check_plan(plan, params)
    except InputError as exc:
        table = _PLAN_TABLES.get(exc.field or "")
        if table is None:
            raise
        raise InputError(f"{source}: [{table}] key '{exc.field}': {str(exc).removeprefix(exc.field + ': ')}") from None
    return plan.replace(labels={k: v for k, v in plan.labels.items() if k not in MEMBERSHIP_LABELS})


def stopped_text(end_reason: str, detail: str, run_dir) -> str:
    """``run stopped: <end reason>: <detail> (log in <run>)``, the one wording of a run that
    did not complete; a detail that begins with its end reason (the oscillation detector's
    do) is not preceded by it a second time."""
    head = detail if detail.startswith(f"{end_reason}:") else f"{end_reason}: {detail}"
    return f"run stopped: {head} (log in {run_dir})"


def raise_for(result: RunResult, what: str) -> None:
    """Turn a run that did not complete into the CLI's exception: KeyboardInterrupt for an
    interrupted run (its text says what was saved: the CLI's ``munin: interrupted: ...``
    line), :class:`munin_cli.errors.SafetyStop` naming the run otherwise."""
    from munin_cli.errors import SafetyStop

    if result.exit_code == 130:
        raise KeyboardInterrupt(f"{what} stopped after {result.n_samples} samples ({result.detail or 'Ctrl-C'}), saved in "
                                f"{result.run_dir} (end reason interrupted); the motors are disabled")
    if result.exit_code != 0:
        raise SafetyStop(f"{what}: {stopped_text(result.end_reason, result.detail, result.run_dir)}")
