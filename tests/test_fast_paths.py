"""The compiled hot paths (munin_cli/fast, docs/simulator.md "Compiled path") against the
plain-Python reference: the same inputs must give the same numbers, bit for bit (the kernels
are transcriptions with the same operations in the same order; no tolerance is needed, so
none is allowed), the same exceptions with the same messages, on every run path.

``MUNIN_NO_JIT=1`` selects the reference; it is read when a model, measured pose or plant is
built, so each test builds one object of each kind under each setting."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT
from munin_cli import fast
from munin_cli.model.params import load_device

# skipped only where the extension cannot be there: the reference forced, or no C compiler
# (then the install built none); a missing or stale build on a machine with a compiler fails
_NO_COMPILER = shutil.which("cc") is None and shutil.which("gcc") is None
pytestmark = pytest.mark.skipif(fast.forced_reference() or (fast.kernels() is None and _NO_COMPILER),
                                reason=f"compiled path not available: {fast.status()}")

DEVICE = REPO_ROOT / "data" / "devices" / "munin.toml"


@pytest.fixture(scope="module")
def params():
    return load_device(DEVICE)


def _both(monkeypatch, build):
    """``build()`` once on the compiled path and once on the reference."""
    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    a = build()
    monkeypatch.setenv("MUNIN_NO_JIT", "1")
    b = build()
    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    return a, b


def _bits(x):
    """Exact comparison key: floats by their bit patterns (so -0.0 != 0.0, NaN == NaN)."""
    if isinstance(x, float):
        return ("f", np.float64(x).view(np.int64).item())
    if isinstance(x, (list, tuple)):
        return (type(x).__name__, tuple(_bits(v) for v in x))
    if isinstance(x, np.ndarray):
        return ("a", x.dtype.str, x.shape, x.tobytes())
    return ("o", repr(x))


def _outcome(fn, *args):
    try:
        return ("ok", _bits(fn(*args)))
    except Exception as exc:  # the exceptions must be the same too
        return ("raised", type(exc).__name__, str(exc))


# ----------------------------------------------------------------------------- switch
def test_the_extension_is_built():
    assert fast.kernels() is not None, f"{fast.status()}: reinstall the package (pip install -e .) to build munin_cli/fast/_kernels.c"


def test_the_switch_selects_the_reference(monkeypatch, params):
    from munin_cli.model.dynamics import MuninModel
    from munin_cli.model.kinematics import MeasuredPose
    from munin_cli.sim.plant import SimulatedMunin
    from munin_cli.sim.profiles import load_profile

    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    assert fast.status() == "compiled"
    assert MuninModel(params)._core.__self__.__class__.__name__ == "Core"
    assert MeasuredPose(params.geometry)._c is not None
    assert SimulatedMunin(params, load_profile(params, "realistic"))._kp is not None
    monkeypatch.setenv("MUNIN_NO_JIT", "1")
    assert fast.status().startswith("reference (MUNIN_NO_JIT")
    assert "_core" not in vars(MuninModel(params))
    assert MeasuredPose(params.geometry)._c is None
    assert SimulatedMunin(params, load_profile(params, "realistic"))._kp is None
    monkeypatch.setenv("MUNIN_NO_JIT", "0")  # "0" means: not forced
    assert fast.status() == "compiled"


# ----------------------------------------------------------------------------- model core
def test_model_core_is_the_reference_bit_for_bit(monkeypatch, params):
    from munin_cli.model.dynamics import MuninModel

    fastm, ref = _both(monkeypatch, lambda: MuninModel(params))
    fs, rs = _both(monkeypatch, lambda: MuninModel(params)._shifted((1e-4, 2e-4, 0.0, 3e-4)))
    rng = np.random.default_rng(7)
    n = 0
    for k in range(4000):
        p = (float(rng.uniform(-1.0, 1.0)), float(rng.uniform(-0.08, 0.08)), float(rng.uniform(-0.08, 0.08)))
        pd = None if k % 3 == 0 else rng.normal(size=3) * (0.1, 0.05, 0.05) * 10 ** rng.uniform(-3, 2)
        pd = pd.tolist() if k % 3 == 1 else pd  # lists (the controller) and arrays
        for a, b in ((fastm, ref), (fs, rs)):
            oa, ob = _outcome(a._core, *p, pd), _outcome(b._core, *p, pd)
            assert oa == ob, (p, pd)
            n += oa[0] == "ok"
    assert n > 4000  # most poses assemble; the rest raised the same AssemblyError
    # the public API on top of it
    p, pd = (0.2, 0.01, -0.02), (0.3, 0.05, -0.04)
    for name in ("mass_matrix", "inverse_jacobian", "ik"):
        assert np.array_equal(getattr(fastm, name)(p), getattr(ref, name)(p))
    assert np.array_equal(fastm.coriolis_complete(p, pd), ref.coriolis_complete(p, pd))
    assert np.array_equal(fastm.coriolis_thesis(p, pd), ref.coriolis_thesis(p, pd))
    assert fastm.kinetic_energy(p, pd) == ref.kinetic_energy(p, pd)
    # numpy scalars, and inputs that are not three plain numbers (the reference decides)
    assert _outcome(fastm._core, np.float64(0.1), np.float64(0.0), np.float64(0.0), None) == _outcome(ref._core, 0.1, 0.0, 0.0, None)
    for odd in ((0.1, 0.0, 0.0, np.arange(4.0) * 0.1), (0.1, 0.0, 0.0, (0.1, 0.2)), ("0.1", 0.0, 0.0, None), (0.1, 0.0, 0.0, "abc")):
        assert _outcome(fastm._core, *odd) == _outcome(ref._core, *odd), odd


def test_measured_pose_is_the_reference_bit_for_bit(monkeypatch, params):
    from munin_cli.model.kinematics import MeasuredPose, ik

    fk_c, fk_r = _both(monkeypatch, lambda: MeasuredPose(params.geometry))
    rng = np.random.default_rng(3)
    for k in range(3000):
        p = (rng.uniform(-0.8, 0.8), rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06))
        q = ik(params.geometry, p) + rng.normal(size=4) * (0.0 if k % 2 else 10 ** rng.uniform(-6, -1))
        for arg in (q, q.tolist(), tuple(q.tolist())):
            assert _outcome(fk_c, arg) == _outcome(fk_r, arg)
    for bad in ([0.0, 3.0, 1.0, 2.0], [math.nan, 0.0, 0.0, 0.0], [math.inf, 0.0, 0.0, 0.0], [1.0, 2.0, 3.0]):
        oc, orf = _outcome(fk_c, bad), _outcome(fk_r, bad)
        assert oc == orf and oc[0] == "raised", bad


# ----------------------------------------------------------------------------- environment
def test_packed_environment_gives_the_same_wrench(params):
    from munin_cli.fast import _kernels
    from munin_cli.sim.environment import ChirpWrench, Environment, HandImpedance, RampWrench, Spring, StepWrench

    hand = HandImpedance.from_waypoints((0.02, 300.0, 300.0), (5e-4, 5.0, 5.0),
                                        [[0.0, 0.0, 0.0, 0.0], [0.25, 0.1, 0.03, 0.0], [0.5, 0.0, 0.03, 0.03], [1.0, -0.1, 0.0, 0.0]])
    one = HandImpedance.from_waypoints((1.0, 2.0, 3.0), (0.1, 0.2, 0.3), [[0.3, 0.1, 0.2, 0.3]])
    env = Environment(
        [Spring(59.0, (0.0, 0.01)), Spring(100.0, (0.01, -0.02), rest_length_m=0.005)],
        [StepWrench((0.01, 1.0, -2.0), 0.1, 0.6), RampWrench((0.0, -1.5, 0.5), 0.2, 0.7), ChirpWrench((0.001, 0.5, 0.5), 1.0, 20.0, 0.5, 0.3),
         StepWrench((0.0, 0.3, 0.3))],
        [hand, one],
    )
    packed = fast.pack_environment(env)
    assert packed is not None
    rng = np.random.default_rng(1)
    knots = [0.0, 0.25, 0.5, 1.0, 0.1, 0.6, 0.2, 0.7, 0.3, 0.8]
    for k in range(3000):
        t = knots[k % len(knots)] if k < 200 else float(rng.uniform(-0.2, 1.3))
        p = (rng.normal() * 0.2, rng.normal() * 0.03, rng.normal() * 0.03)
        pd = tuple(rng.normal(size=3) * 0.1)
        assert _bits(_kernels.env_wrench(packed, t, p, pd)) == _bits(env.wrench(t, p, pd)), t
    # a spring on its anchor with a rest length (no direction): zero force, like the reference
    e2 = Environment([Spring(10.0, (0.0, 0.0), rest_length_m=0.01)])
    assert _kernels.env_wrench(fast.pack_environment(e2), 0.0, (0.0, 0.0, 0.0), (0, 0, 0)) == e2.wrench(0.0, (0.0, 0.0, 0.0), (0, 0, 0))
    # not data: the plant stays on the reference
    assert fast.pack_environment(Environment(hands=[HandImpedance((1, 1, 1), (0, 0, 0), lambda t: (0.0, 0.0, 0.0))])) is None


# ----------------------------------------------------------------------------- plant
def _record(plant, torques, *, toggle_amp=False, actions=None):
    rows = []
    for k, tau in enumerate(torques):
        if actions and k in actions:
            actions[k](plant)
        if toggle_amp:
            plant.amplifier_enabled = (k // 97) % 3 != 2
        plant.step(tau)
        rows.append((plant.t_s, *plant.p_true, *plant.pdot_true, *plant.pddot_true, *plant.q_true, *plant.qdot_true, *plant.tau_fric_true,
                     *plant.encoder_counts(), *plant.w_ext_true, *plant.current_noise_A, *plant.energy_flows.values(),
                     plant.kinetic_energy(), plant.spring_energy()))
    return np.array(rows)


def _same(a, b):
    assert a.shape == b.shape
    assert np.array_equal(a.view(np.int64), b.view(np.int64))


def _scenarios(params):
    """(name, plant factory, torques, options) covering every branch of the substep: at rest,
    sticking, sliding, stick-slip transitions with the general active-set search, viscous
    friction, substeps, noise, decoupled joints, every kind of environment."""
    import sys as _sys

    _sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
    import bench_sim_step as bss
    from munin_cli.sim.environment import Environment, HandImpedance, Spring, StepWrench
    from munin_cli.sim.plant import SimulatedMunin
    from munin_cli.sim.profiles import load_profile

    n = 1500
    out = []
    for i, (name, _plant, torque) in enumerate(bss.scenarios(params)):
        if name.startswith("realistic, hand"):
            continue  # its hand runs on Python functions: the reference on both sides

        def make(i=i):
            return list(bss.scenarios(params))[i][1]

        out.append((name, make, [torque(k) for k in range(n)], {}))
    rng = np.random.default_rng(11)
    stickslip = [tuple(0.04 * math.sin(k * 2e-3 + j) * (k % 400 < 300) + 0.004 * rng.normal() for j in range(4)) for k in range(3000)]
    for profile in ("realistic", "cable-replaced", "ideal"):
        for seed in (None, 4):

            def make(profile=profile, seed=seed):
                env = Environment([Spring(59.0, (0.0, 0.0))], [StepWrench((0.0, 0.5, -0.3), 0.4, 1.2)],
                                  [HandImpedance.from_waypoints((0.01, 150.0, 150.0), (1e-4, 2.0, 2.0),
                                                                [[0.0, 0.0, 0.0, 0.0], [1.0, 0.05, 0.02, 0.01], [2.0, 0.0, 0.0, 0.02]])])
                return SimulatedMunin(params, load_profile(params, profile), environment=env, p0=(0.02, 0.005, -0.004), seed=seed,
                                      substep_s=5e-4 if seed else None)

            out.append((f"{profile} seed {seed} stick-slip, env", make, stickslip, {"toggle_amp": True}))

    def moves():
        def mv(anchor):
            return lambda plant: plant.environment.set_anchor(0, anchor)

        return {300: mv((0.0, 0.03)), 900: mv((0.02, -0.01)), 1200: lambda plant: plant.set_state((0.01, 0.0, 0.01), (0.0, 0.01, 0.0)),
                1400: lambda plant: plant.reset(), 1700: lambda plant: plant.environment.add_spring(Spring(20.0, (0.0, 0.01)))}

    out.append(("realistic, anchor moves, set_state, reset, added spring",
                lambda: SimulatedMunin(params, load_profile(params, "realistic"), environment=Environment([Spring(59.0, (0.0, 0.0))]),
                                       seed=2),
                [(0.0, 0.0, 0.0, 0.0)] * 2000, {"actions": moves()}))
    out.append(("decoupled, seeded, stick-slip",
                lambda: SimulatedMunin(params, load_profile(params, "realistic"), decoupled=True, seed=9),
                [tuple(0.6 * v for v in t) for t in stickslip], {"toggle_amp": True}))
    return out


def test_plant_steps_are_the_reference_bit_for_bit(monkeypatch, params):
    from munin_cli.sim import friction

    # count the friction solver's branches on the reference: the scenarios must reach them
    calls = {"solve_coupled": 0, "_partial": 0, "_all_stuck": 0, "_try": 0}
    for name in calls:
        orig = getattr(friction, name)

        def counted(*a, _orig=orig, _name=name, **k):
            calls[_name] += 1
            return _orig(*a, **k)

        monkeypatch.setattr(friction, name, counted)
    import munin_cli.sim.plant as plant_mod

    monkeypatch.setattr(plant_mod, "solve_step", friction.solve_step)
    for name, make, torques, opts in _scenarios(params):
        a, b = _both(monkeypatch, make)
        assert a._kp is not None and b._kp is None, name
        _same(_record(a, torques, **opts), _record(b, torques, **opts))
        assert a._kp is not None, f"{name}: fell back to the reference"
    assert all(v > 20 for v in calls.values()), calls


def test_divergence_raises_the_same_error(monkeypatch, params):
    from munin_cli.sim.plant import SimulatedMunin, SimulationDiverged
    from munin_cli.sim.profiles import load_profile

    for kw, tau in (({}, (3.0, -3.0, 3.0, -3.0)), ({"decoupled": True, "decoupled_range_rad": 0.05}, (0.5, 0.5, 0.5, 0.5)),
                    ({}, (math.nan, 0.0, 0.0, 0.0))):
        a, b = _both(monkeypatch, lambda kw=kw: SimulatedMunin(params, load_profile(params, "realistic"), seed=1, **kw))
        errs = []
        for plant in (a, b):
            rows = []
            try:
                for _ in range(3000):
                    plant.step(tau)
                    rows.append((plant.t_s, *plant.q_true, *plant.qdot_true, *plant.tau_fric_true))
                errs.append(None)
            except SimulationDiverged as exc:
                errs.append(str(exc))
            rows.append((plant.t_s, *plant.q_true, *plant.qdot_true, *plant.tau_fric_true))
            errs.append(np.array(rows))
            errs.append(np.array(list(plant.energy_flows.values())))
        assert errs[0] is not None and errs[0] == errs[3], (kw, errs[0], errs[3])
        _same(errs[1], errs[4])
        _same(errs[2], errs[5])
        assert a._kp is None  # after a fault the plant stays on the reference


# ----------------------------------------------------------------------------- run paths
def _plans(params):
    from munin_cli.protocols import friction as friction_protocol
    from munin_cli.protocols import spring, step
    from munin_cli.protocols.common import bind
    from munin_cli.protocols.scenario import load_scenario

    plans = []
    for name in ("push-x", "guide-path", "spring-anchor-steps"):
        plans += bind([load_scenario(name).replace(duration_s=1.5)], params, profile="realistic", seed=3, group="g")
    for mod, file in ((step, "step.toml"), (spring, "spring.toml")):
        ps = [p.replace(duration_s=1.0) for p in mod.plan(mod.load_config(REPO_ROOT / "protocols" / file))[:1]]
        plans += bind(ps, params, profile="cable-replaced", seed=5, group="g")
    import tomllib

    from munin_cli.plan import device_plan_fields
    from test_friction_protocol import SHORT

    fplan = friction_protocol.plan(friction_protocol.parse_protocol(tomllib.loads(SHORT), params), seed=1)
    plans += [p.replace(duration_s=min(p.duration_s, 1.0)) for p in friction_protocol.run_plans(fplan, device_plan_fields(params))[:2]]
    return plans


def _run(plan, params, tmp_path):
    from munin_cli.engine import Stores, run_in_memory

    stores = Stores(tmp_path)
    _p, observer, friction = stores.for_plan(plan)
    out = run_in_memory(plan, params, observer, friction)
    import pyarrow as pa

    return out, pa.concat_tables(out["parts"])


def test_engine_runs_give_the_same_samples(monkeypatch, params, tmp_path):
    from munin_cli.sim.plant import SimulatedMunin

    compiled = []
    attach = SimulatedMunin._attach_compiled

    def spy(self):
        attach(self)
        compiled.append(self._kp is not None)

    monkeypatch.setattr(SimulatedMunin, "_attach_compiled", spy)
    plans = _plans(params)
    assert {p.protocol for p in plans} >= {"admittance", "friction"} and len(plans) >= 7
    for plan in plans:
        compiled.clear()
        (ra, ta), (rb, tb) = _both(monkeypatch, lambda plan=plan: _run(plan, params, tmp_path))
        assert compiled == [True, False], plan.name  # (every plan's environment is data)
        assert ra["end_reason"] == rb["end_reason"] and ra["n_samples"] == rb["n_samples"] > 0, plan.name
        assert ta.column_names == tb.column_names
        for c in ta.column_names:
            if c == "host_unix_s":
                continue
            x, y = ta[c].to_numpy(), tb[c].to_numpy()
            if x.dtype.kind == "f":
                assert np.array_equal(x.view(np.int64), y.view(np.int64)), (plan.name, c)
            else:
                assert np.array_equal(x, y), (plan.name, c)


def _worker_status():
    from munin_cli import fast as f
    from munin_cli.model.params import load_device as ld
    from munin_cli.sim.plant import SimulatedMunin
    from munin_cli.sim.profiles import load_profile

    p = ld(DEVICE)
    return f.status(), SimulatedMunin(p, load_profile(p, "realistic"))._kp is not None


def test_a_spawned_worker_runs_compiled(monkeypatch):
    import concurrent.futures as cf
    import multiprocessing as mp

    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        assert ex.submit(_worker_status).result(timeout=120) == ("compiled", True)


def test_help_loads_no_compiled_code():
    code = "import sys; sys.argv = ['munin', '--help']\ntry:\n    from munin_cli.cli import main; main()\nexcept SystemExit: pass\n" \
           "print('LOADED' if 'munin_cli.fast._kernels' in sys.modules or 'numba' in sys.modules else 'CLEAN')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert out.stdout.strip().splitlines()[-1] == "CLEAN", out.stdout[-500:] + out.stderr[-500:]


def test_copies_and_pickles_go_on_compiled_with_the_same_numbers(monkeypatch, params):
    import copy
    import pickle

    from munin_cli.model.dynamics import MuninModel
    from munin_cli.model.kinematics import MeasuredPose
    from munin_cli.sim.plant import SimulatedMunin
    from munin_cli.sim.profiles import load_profile

    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    m2 = pickle.loads(pickle.dumps(MuninModel(params)))
    assert m2._core.__self__.__class__.__name__ == "Core" and m2._core(0.1, 0.0, 0.0, None) == MuninModel(params)._core(0.1, 0.0, 0.0, None)
    fk2 = copy.deepcopy(MeasuredPose(params.geometry))
    q = [1.9, 1.3, 1.8, 1.2]
    assert fk2._c is not None and _outcome(fk2, q) == _outcome(MeasuredPose(params.geometry), q)
    taus = [(0.02 * math.sin(k * 3e-3), -0.01, 0.01, 0.0) for k in range(1500)]
    a, b = _both(monkeypatch, lambda: SimulatedMunin(params, load_profile(params, "realistic"), seed=6))
    for plant in (a, b):
        for t in taus[:700]:
            plant.step(t)
    a2, b2 = pickle.loads(pickle.dumps(a)), copy.deepcopy(b)
    assert a2._kp is not None and b2._kp is None
    _same(_record(a2, taus[700:], toggle_amp=True), _record(b2, taus[700:], toggle_amp=True))
    _same(_record(a, taus[700:], toggle_amp=True), _record(b, taus[700:], toggle_amp=True))


def test_sim_device_read_and_command_are_the_reference(monkeypatch, params):
    from munin_cli.device.sim_device import open_sim_device
    from munin_cli.errors import MuninError
    from munin_cli.sim.environment import Environment, Spring

    def build():
        env = Environment([Spring(59.0, (0.0, 0.0))])
        return open_sim_device(params, "realistic", p0=(0.01, 0.0, 0.0), environment=env, seed=8,
                               limit_switch_angles_rad=(0.0, 1.0, 2.0, 3.0), limit_switch_sides=(1, -1, 1, -1))

    a, b = _both(monkeypatch, build)
    assert a.plant._kp is not None and b.plant._kp is None
    lim = a.current_limit_A
    script = []
    for k in range(2500):
        c = [0.3 * lim * math.sin(k * 1e-2 + j) for j in range(4)]
        if k % 50 == 7:
            c[1] = 3 * lim  # clipped
        if k % 700 == 650:
            c = np.array(c)  # an array of set points
        script.append(c)
    script[1800] = [0.0, math.nan, 0.0, 0.0]  # a non-finite set point latches the fault
    out = []
    for dev in (a, b):
        rows = []
        dev.enable()
        for k, c in enumerate(script):
            if k == 300:
                dev.disable()
            if k == 500:
                dev.enable()
            if k == 900:
                dev.environment.set_anchor(0, (0.0, 0.02))
            s = dev.read()
            try:
                res = dev.command(c)
                rows.append((s.t_s, *s.counts.tolist(), *s.q_rad.tolist(), *s.truth.values, *s.limit_switches, *s.currents_A.tolist(),
                             *res.applied_A.tolist(), res.clipped, res.enabled, dev.enabled, s.status.fault))
            except MuninError as exc:
                rows.append((repr(exc),))
            if k == 1900:
                dev.inject_estop()
        out.append(rows)
    assert [_bits(r) for r in out[0]] == [_bits(r) for r in out[1]]


# ----------------------------------------------------------------------------- controller tick
def _friction_table():
    from munin_cli.model.friction import FrictionTable

    v = np.array([-8, -4, -2, -1, -0.5, -0.3, -0.2, -0.1, 0.1, 0.2, 0.3, 0.5, 1, 2, 4, 8], dtype=float)
    # asymmetric per joint, a noisy outer point (end slope clipped at 0 on joint 2), one joint
    # not identified (zero compensation)
    tabs = [np.sign(v) * (0.004 + 0.001 * np.abs(v)) + 0.0002 * j for j in range(3)]
    tabs[1][-1] = tabs[1][-2] - 0.002
    return FrictionTable([v, v, v, []], [*tabs, []])


def _tick_state(ctl, sess):
    """Everything a tick writes, exactly (observer state, filters, out, references, M_prev)."""
    s, o = ctl.observer.state, ctl.out
    m_prev = ctl._tick.m_prev() if ctl._tick is not None else ctl._m_prev
    return _bits((list(s.p_hat), list(s.v), list(s.e_prev), list(s.e), list(s.pdot_hat), list(s.w_ext_hat), list(s.pddot_hat),
                  list(s.acc), [(f.s1, f.s2) for f in ctl.observer.filters], list(o.p), list(o.p_hat), list(o.pddot_d),
                  list(o.w_c), list(o.tau), list(o.tau_fric_comp), list(o.currents), o.saturation_gain, list(ctl.p_ref),
                  list(ctl.pdot_ref), m_prev, sess.log_values(), sess.n_saturated))


def _controller_pair(monkeypatch, params, *, options, filter_mode="derivative", friction=True, lead_in=None):
    from munin_cli.control.admittance import AdmittanceController, AdmittanceGains, AdmittanceSession
    from munin_cli.control.observer import design_observer
    from munin_cli.model.dynamics import MuninModel

    gains = AdmittanceGains((6.39e-5, 0.2, 0.2), (0.0023, 11.3, 11.3), (0.085, 640, 640))
    refs = [(0.25, (0.0, 0.01, -0.005)), (0.45, (0.02, -0.01, 0.01), (0.0, 0.02, 0.0))]

    def build():
        ctl = AdmittanceController(MuninModel(params), design_observer(params.sample_time, filter_mode=filter_mode), gains, options,
                                   friction=_friction_table() if friction else None)
        return AdmittanceSession(ctl, p_ref=None, references=refs, dither=(0.005, 0.001, 0.0), dither_hz=7.0, lead_in=lead_in,
                                 start_pose=(0.0, 0.01, -0.005) if lead_in else None)

    return _both(monkeypatch, build)


@pytest.mark.parametrize("case", ["complete", "thesis", "none", "whole-filter", "no-mass-no-estimate", "no-friction", "lead-in"])
def test_controller_tick_is_the_reference_tick_by_tick(monkeypatch, params, case):
    """A realistic simulated session (friction, quantized encoders, a 40 N push that saturates
    the motors, reference steps and dither): the reference controller drives the plant; the
    compiled tick sees the same samples and must write the same state, currents and logged
    values bit for bit at every tick."""
    from munin_cli.control.admittance import ControllerOptions
    from munin_cli.control.observer import design_observer  # noqa: F401
    from munin_cli.device.sim_device import open_sim_device
    from munin_cli.sim.environment import Environment, Spring, StepWrench

    opts = {
        "complete": ControllerOptions(),
        "thesis": ControllerOptions(coriolis="thesis"),
        "none": ControllerOptions(coriolis="none"),
        "whole-filter": ControllerOptions(coriolis="thesis"),
        "no-mass-no-estimate": ControllerOptions(mass_compensation=False, force_estimate=False),
        "no-friction": ControllerOptions(friction_compensation=False),
        "lead-in": ControllerOptions(coriolis="thesis"),
    }[case]
    lead = None
    if case == "lead-in":
        from munin_cli.control.admittance import AdmittanceGains

        lead = (0.2, AdmittanceGains((1e-4, 0.5, 0.5), (0.01, 20.0, 20.0), (0.2, 300.0, 300.0)), ControllerOptions(coriolis="thesis", force_estimate=False))
    a, b = _controller_pair(monkeypatch, params, options=opts, filter_mode="whole" if case == "whole-filter" else "derivative",
                            friction=case != "no-friction", lead_in=lead)
    assert a.controller._tick is not None and b.controller._tick is None
    env = Environment(springs=[Spring(150.0, (0.01, 0.0))], wrenches=[StepWrench((0.0, 8.0, -5.0), 0.6, 0.7)])
    dev = open_sim_device(params, "realistic", p0=(0.0, 0.0, 0.0), environment=env, seed=2)
    dev.enable()
    for s in (a, b):  # a lower current limit (rebinds the compiled tick): the push saturates
        s.controller.torque_limit = 0.25
    n, saturated, moving = 1200, 0, 0
    ref_ticks = []
    py_step = a.controller._step_pose
    a.controller._step_pose = lambda p: ref_ticks.append(1) or py_step(p)  # (counts the compiled path's fallbacks)
    for k in range(n):
        sample = dev.read()
        cb = list(b.step(sample))
        ca = list(a.step(sample))
        assert _bits(ca) == _bits(cb), k
        assert _tick_state(a.controller, a) == _tick_state(b.controller, b), k
        saturated += b.controller.out.saturation_gain < 1.0
        moving += any(abs(t) > 0.0 for t in b.controller.out.tau_fric_comp)
        dev.command(cb)
    dev.close()
    assert not ref_ticks  # every tick ran in the kernel
    assert saturated >= 5, saturated  # the push saturates the motors
    if case != "no-friction":
        assert moving > n // 2  # the friction compensation is on


def test_controller_tick_falls_back_and_rebinds(monkeypatch, params):
    """Inputs the kernel does not take (not plain numbers, out of reach) go to the reference with
    the same state; swapped options or gains are picked up; copies and pickles rebuild it."""
    import copy
    import pickle

    from munin_cli.control.admittance import AdmittanceGains, ControllerOptions

    a, b = _controller_pair(monkeypatch, params, options=ControllerOptions(coriolis="thesis"))
    pa, pb = a.controller, b.controller
    for c in (pa, pb):
        c.reset((0.0, 0.0, 0.0), (0.01, 0.0, 0.0))
    poses = [(0.0, 0.001 * k, -0.0005 * k) for k in range(40)]
    for k, p in enumerate(poses):
        if k == 10:
            p = np.array(p)  # not a plain sequence of floats
        if k == 12:  # the thesis Coriolis' last M carries over the swap
            for c in (pa, pb):
                c.options = ControllerOptions(coriolis="thesis", force_estimate=False)
        if k == 15:
            for c in (pa, pb):
                c.options = ControllerOptions(coriolis="none", mass_compensation=False)
        if k == 20:
            for c in (pa, pb):
                c.set_gains(AdmittanceGains((1e-4, 0.3, 0.4), (0.002, 5.0, 6.0), (0.1, 100.0, 200.0)))
        if k == 25:
            pa = pickle.loads(pickle.dumps(pa)) if k % 2 else copy.deepcopy(pa)
            monkeypatch.setenv("MUNIN_NO_JIT", "1")  # (the reference's copy stays on the reference)
            pb = copy.deepcopy(pb)
            monkeypatch.delenv("MUNIN_NO_JIT")
            assert pa._tick is not None and pb._tick is None
        assert _outcome(pa.step_pose, p) == _outcome(pb.step_pose, p), k
    for p in [(0.0, 5.0, 5.0), (float("nan"), 0.0, 0.0)]:  # out of reach: the reference's error; NaN: its numbers
        assert _outcome(pa.step_pose, p) == _outcome(pb.step_pose, p)


def test_supervisor_check_is_the_reference(monkeypatch, params):
    """Supervisor.check compiled against the reference over a sequence that crosses every limit
    (joint speed, workspace, handle speed and rotation, non-finite angles and pose, a status that
    is not the running one, the idle status with the motors not expected on, not plain floats),
    with resets, copies and pickles between: the same answers and messages tick by tick."""
    import copy
    import pickle

    from munin_cli.session import _IDLE, _RUNNING, SafetyLimits, Supervisor, status_of

    lim = SafetyLimits(max_speed_m_s=0.3, max_angular_speed_rad_s=5.0, max_joint_speed_rad_s=4.0, speed_window=3)
    a, b = _both(monkeypatch, lambda: Supervisor(params, lim))
    assert a._ck is not None and b._ck is None
    rng = np.random.default_rng(4)
    q, p = np.array([0.3, 0.6, 2.4, 2.7]), np.array([0.0, 0.0, 0.0])
    fails = set()
    for k in range(3000):
        r = rng.random()
        q = q + rng.normal(0.0, 0.0015, 4) * (8.0 if r < 0.02 else 1.0)
        p = p + rng.normal(0.0, [0.004, 0.0002, 0.0002]) * (5.0 if 0.02 <= r < 0.05 else 1.0)
        if r > 0.995:
            p = np.array([0.0, 0.0, 0.0])
        ql, pl = q.tolist(), p.tolist()
        if 2000 <= k < 2400:  # slowly out of the workspace and back, in x, then in theta
            pl = [pl[0], 0.05 + 0.0001 * (200 - abs(k - 2200)), pl[2]]
        elif 2400 <= k < 2800:
            pl = [0.7 + 0.0005 * (200 - abs(k - 2600)), pl[1], pl[2]]
        status, en = _RUNNING, True
        if 0.05 <= r < 0.06:
            ql[1] = math.nan
        elif 0.06 <= r < 0.07:
            pl[2] = math.inf
        elif 0.07 <= r < 0.08:
            pl = (0.0, 0.5, 0.0)
        elif 0.08 <= r < 0.09:
            status = status_of(True, True, False, False)
        elif 0.09 <= r < 0.11:
            status, en = _IDLE, False
        elif 0.11 <= r < 0.12:
            ql = q  # an array, not a list
        elif 0.12 <= r < 0.14:
            pl = None  # decoupled
        args = (status, ql, pl) if en and r < 0.5 else (status, ql, pl, en)
        ra, rb = _outcome(a.check, *args), _outcome(b.check, *args)
        assert ra == rb, k
        if rb[0] == "ok" and rb[1] != _bits(None):
            fails.add(rb[1][1][0][1])  # the reason
        if k % 700 == 699:
            a.reset(), b.reset()
        if k % 1000 == 500:
            a = copy.deepcopy(a)
            monkeypatch.setenv("MUNIN_NO_JIT", "1")  # (the reference's copy stays on the reference)
            b = pickle.loads(pickle.dumps(b))
            monkeypatch.delenv("MUNIN_NO_JIT")
            assert a._ck is not None and b._ck is None
    assert fails >= {"'overspeed'", "'workspace'", "'nan'", "'estop'"}, fails


# ----------------------------------------------------------------------------- joint PD
@pytest.mark.parametrize("lead_in_s", [0.0, 0.05])
def test_joint_pd_kernel_equals_the_reference_tick_by_tick(monkeypatch, lead_in_s):
    """The friction sweeps' joint PD (munin_cli.fast JointPD against JointPD._step_k): the same
    currents and logged values bit for bit, over a lead-in from a start away from the
    reference, quantized angles, saturation (both signs), NaN and inf angles, ticks past the
    end of the reference table, and after reset()."""
    from munin_cli.control.joint_pd import JointPD, JointReference

    ref = JointReference(
        times_s=((0.0, 0.1, 0.6, 0.7, 1.2), (0.0, 0.2, 0.5), (0.0, 0.3), (0.0,)),
        positions_rad=((1.0, 1.0, 1.5, 1.5, 1.0), (0.2, -0.4, -0.4), (0.0, 0.7), (0.3,)),
    )
    kw = dict(kp=[6.0, 5.0, 4.0, 3.0], kd=[0.075, 0.06, 0.05, 0.0], torque_per_amp=5.89 * 0.0389, current_limit=2.5,
              sample_time_s=1e-3, velocity_filter_hz=40.0, n_samples=300, lead_in_s=lead_in_s)
    rng = np.random.default_rng(7)
    cpr = 11780 / (2 * math.pi)
    qs = [np.round((np.array([1.02, 0.25, -0.01, 0.3]) + 0.01 * rng.standard_normal(4)) * cpr) / cpr for _ in range(400)]
    qs[37] = np.array([1.0, math.nan, 0.0, 0.3])
    qs[38] = np.array([5.0, -5.0, math.inf, 0.3])  # saturates both ways
    qs[39] = np.array([-math.inf, 0.2, 0.0, 0.3])

    def run():
        pd_ = JointPD(ref, **kw)
        out = []
        for rep in range(2):
            for k, q in enumerate(qs):
                if k % 2:
                    cur = pd_.step(type("S", (), {"q_rad": q})())
                else:
                    cur = pd_.step_k(k, q)
                    pd_._tick += 1
                out.append(_bits([float(v) for v in cur]))
                out.append(_bits(list(pd_.log_values())))
                out.append(_bits([float(v) for a in (pd_.q_ref, pd_.qdot_ref, pd_.qdot_hat, pd_.tau_cmd, pd_.current) for v in a]))
            pd_.reset()
        return pd_, out

    with np.errstate(invalid="ignore"):  # the reference's inf - inf
        (a, ra), (b, rb) = _both(monkeypatch, run)
    assert a._fast is not None and b._fast is None
    assert len(ra) == len(rb) == 2 * 3 * len(qs)
    assert ra == rb
    # the cases are really in the run: both current limits and NaN currents
    currents = {v for row in ra[0::3] for v in row[1]}
    bits = lambda x: ("f", np.float64(x).view(np.int64).item())  # noqa: E731
    assert bits(2.5) in currents and bits(-2.5) in currents and bits(math.nan) in currents


def test_joint_pd_kernel_refuses_a_bad_table():
    from munin_cli import fast

    k = fast.kernels()
    if k is None:
        pytest.skip(fast.status())
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        k.JointPD(np.zeros((5, 3)), np.zeros((5, 3)), [1.0] * 4, [0.0] * 4, [0.0] * 4, 0.1, 1e-3, 0.2, 2.5, 0, 0.0, 0)


def test_row_into_packs_the_bytes_append_of_row_packs():
    """The session's log row packed straight into the writer's buffer (fast.row_into,
    RunWriter.append_parts) gives the bytes RunWriter.append(row(...)) gives, for every kind
    of part the session hands over; a wrong count of numbers is the writer's own error."""
    import struct

    from munin_cli.logs import RunWriter

    k = fast.kernels()
    if k is None:
        pytest.skip(fast.status())
    parts = ((1.25, 1.7e9), [3, -7, 2**40, 0], [0.1, -0.0, math.nan, math.inf], np.array([1.5, -2.5, 1e-300, -math.inf]),
             (True, False), (np.float64(0.25), np.int64(-3), 7), np.array([5, 6], dtype=np.int64), ())
    n = sum(len(p) for p in parts)
    a, b = bytearray(8 * (n + 2)), bytearray(8 * (n + 2))
    struct.Struct(f"={n}d").pack_into(memoryview(a), 8, *k.row(*parts))
    assert k.row_into(memoryview(b), 8, n, *parts) is None
    assert a == b
    with pytest.raises(ValueError, match="expected"):
        k.row_into(memoryview(b), 8, n + 1, *parts)
    with pytest.raises(ValueError, match="does not fit"):
        k.row_into(memoryview(b), 24, n, *parts)
    cols = [(f"c{i}", "f8") for i in range(n)]
    w1, w2 = RunWriter(None, cols, {}, part_rows=4), RunWriter(None, cols, {}, part_rows=4)
    for _ in range(6):  # past a part boundary
        w1.append(k.row(*parts))
        w2.append_parts(*parts)
    w1.close("completed")
    w2.close("completed")
    import pyarrow as pa

    t1, t2 = pa.concat_tables(w1.parts), pa.concat_tables(w2.parts)
    assert t1.num_rows == t2.num_rows == 6
    for c in t1.column_names:
        x, y = t1[c].to_numpy(), t2[c].to_numpy()
        assert np.array_equal(x.view(np.int64), y.view(np.int64)), c
    with pytest.raises(ValueError, match="log row: expected"):
        w3 = RunWriter(None, cols, {}, part_rows=4)
        w3.append_parts(*parts, (1.0,))


@pytest.mark.parametrize("lag_at", [60, None])
def test_joint_pd_tracking_check_trips_on_the_same_tick_on_both_paths(monkeypatch, lag_at):
    """The tracking check (a joint lagging its reference by more than max_lag_rad for
    max_lag_s): kernel and reference trip on the same tick with the same message and leave the
    same logged values; NaN angles reset its count, as numpy's max makes them."""
    from munin_cli.control.joint_pd import JointPD, JointReference
    from munin_cli.errors import ControllerStop

    ref = JointReference(times_s=((0.0, 1.0),) * 4, positions_rad=((0.0, 1.0),) * 4)
    kw = dict(kp=5.0, kd=0.05, torque_per_amp=0.23, current_limit=2.5, sample_time_s=1e-3, velocity_filter_hz=40.0, n_samples=400,
              max_lag_rad=0.05, max_lag_s=0.02)

    def run():
        pd_ = JointPD(ref, **kw)
        out = []
        for k in range(400):
            q = np.array([k * 1e-3, k * 1e-3, k * 1e-3, k * 1e-3])
            if lag_at is not None and k >= lag_at:
                q[2] = 0.0  # joint 3 stops: its lag grows 1 mrad a tick
            if k == 75:
                q[1] = math.nan  # a NaN angle: the check counts nothing on that tick
            try:
                cur = pd_.step(type("S", (), {"q_rad": q})())
            except ControllerStop as exc:
                out.append(("stop", k, exc.reason, str(exc), _bits(list(pd_.log_values()))))
                break
            out.append(_bits([float(v) for v in cur]))
        return out

    with np.errstate(invalid="ignore"):
        a, b = _both(monkeypatch, run)
    assert a == b
    if lag_at is None:
        assert all(r[0] != "stop" for r in a)
    else:
        stop = a[-1]
        # joint 3 lags k mrad from tick 60 on (> 0.05 rad at once); 20 ticks in a row are needed,
        # and the NaN tick at 75 starts the count again: ticks 76..95
        assert stop[0] == "stop" and stop[2] == "tracking" and "joint 3 lagged its reference" in stop[3], stop
        assert stop[1] == 95, stop[1]
