"""Property-based fuzzing (issue 12): whatever a device file, protocol file, scenario, observer
file or option value holds, munin answers with a result or bad input (InputError: exit 2),
never another exception (a traceback). Inputs: the real files with numbers replaced by
anything (huge, tiny, negative, non-finite, the wrong type), lines deleted or duplicated,
bytes inserted, the file cut short; arbitrary bytes; arbitrary option text."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from munin_cli.errors import InputError

REPO = Path(__file__).resolve().parents[1]
DEVICE_TEXT = (REPO / "data" / "devices" / "munin.toml").read_text(encoding="utf-8")
PROTOCOLS = {n: (REPO / "protocols" / f"{n}.toml").read_text(encoding="utf-8") for n in ("step", "spring", "mass", "friction", "bandwidth")}
SCENARIOS = sorted((REPO / "protocols" / "scenarios").glob("*.toml"))
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

_NUM = re.compile(r"(?<![\w.])-?\d+(\.\d+)?([eE][-+]?\d+)?(?![\w.])")

numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(lambda v: repr(v).replace("inf", "inf").replace("nan", "nan")),
    st.integers(min_value=-(2**70), max_value=2**70).map(str),
    st.sampled_from(["1e308", "-1e308", "1e-300", "0", "-0.0", "9e18", "1e11", "true", '"x"', "[]", "[1, 2]", "{}", "nan", "-inf"]),
)


@st.composite
def mutated(draw, text: str) -> bytes:
    """``text`` with a few random edits."""
    out = text
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["number", "number", "number", "delete", "duplicate", "bytes", "truncate"]))
        if kind == "number":
            spots = list(_NUM.finditer(out))
            if spots:
                m = spots[draw(st.integers(0, len(spots) - 1))]
                out = out[: m.start()] + draw(numbers) + out[m.end():]
        elif kind in ("delete", "duplicate"):
            lines = out.splitlines(keepends=True)
            if lines:
                i = draw(st.integers(0, len(lines) - 1))
                lines[i: i + 1] = [] if kind == "delete" else [lines[i], lines[i]]
                out = "".join(lines)
        elif kind == "truncate":
            out = out[: draw(st.integers(0, len(out)))]
        else:
            raw = out.encode("utf-8")
            i = draw(st.integers(0, len(raw)))
            return raw[:i] + draw(st.binary(min_size=1, max_size=8)) + raw[i:]
    return out.encode("utf-8")


def _write(tmp_path: Path, name: str, data: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


def _ok_or_input_error(fn, *args):
    try:
        return fn(*args)
    except InputError:
        return None


@FUZZ
@given(data=st.one_of(mutated(DEVICE_TEXT), st.binary(max_size=200)))
def test_device_file_loader(tmp_path, data):
    from munin_cli.model.params import load_device
    from munin_cli.session import SafetyLimits

    params = _ok_or_input_error(load_device, _write(tmp_path, "dev.toml", data))
    if params is not None:
        _ok_or_input_error(SafetyLimits.from_device, params)


@FUZZ
@given(name=st.sampled_from(sorted(PROTOCOLS)), data=st.data())
def test_protocol_loaders(tmp_path, munin_device, name, data):
    import importlib

    raw = data.draw(st.one_of(mutated(PROTOCOLS[name]), st.binary(max_size=100)))
    path = _write(tmp_path, f"{name}.toml", raw)
    mod = importlib.import_module(f"munin_cli.protocols.{name}")
    if name == "friction":
        proto = _ok_or_input_error(mod.load_protocol, path, munin_device)
        if proto is not None:
            _ok_or_input_error(mod.plan, proto)
        return
    cfg = _ok_or_input_error(mod.load_config, path)
    if cfg is not None:
        plans = _ok_or_input_error(mod.plan, cfg)
        if plans:
            from munin_cli.limits import check_plan
            from munin_cli.protocols.common import bind

            bound = _ok_or_input_error(bind, plans, munin_device)
            for p in bound or []:
                if _ok_or_input_error(check_plan, p, munin_device) is None:
                    break


@FUZZ
@given(data=st.data())
def test_scenario_loader(tmp_path, data):
    from munin_cli.protocols.scenario import load_scenario

    src = data.draw(st.sampled_from(SCENARIOS)).read_text(encoding="utf-8")
    raw = data.draw(st.one_of(mutated(src), st.binary(max_size=100)))
    _ok_or_input_error(load_scenario, str(_write(tmp_path, "scenario.toml", raw)))


@FUZZ
@given(name=st.text(max_size=300))
def test_scenario_names(name):
    from munin_cli.protocols.scenario import load_scenario

    _ok_or_input_error(load_scenario, name)


@pytest.fixture(scope="module")
def observer_text(tmp_path_factory):
    from munin_cli.control import observer_store
    from munin_cli.control.observer import design_observer

    d = tmp_path_factory.mktemp("obs")
    return observer_store.save(d, design_observer(0.001, name="fuzz")).read_text(encoding="utf-8")


@FUZZ
@given(data=st.data())
def test_observer_loader(tmp_path, observer_text, data):
    from munin_cli.control import observer_store

    raw = data.draw(st.one_of(mutated(observer_text), st.binary(max_size=100)))
    _ok_or_input_error(observer_store.load, _write(tmp_path, "o.toml", raw))


@pytest.fixture(scope="module")
def plan_texts(munin_device):
    """run.toml texts with the plans of a spring validation run (springs, anchor moves), a
    scenario's (a guiding hand, scripted wrenches) and a friction session's (joint PD)."""
    from munin_cli import logs
    from munin_cli.plan import device_plan_fields
    from munin_cli.protocols import friction, spring
    from munin_cli.protocols.common import bind
    from munin_cli.protocols.scenario import load_scenario

    plans = bind(spring.plan(spring.load_config(REPO / "protocols" / "spring.toml"))[:1], munin_device, group="g")
    for name in ("guide-path", "push-x"):
        sc = load_scenario(name)
        plans.append(sc.replace(device=bind([sc], munin_device)[0].device).with_controller(md=(0.01, 1.0, 1.0)))
    fp = friction.plan(friction.load_protocol(REPO / "protocols" / "friction.toml", munin_device))
    plans.append(friction.run_plans(fp, device_plan_fields(munin_device))[0])
    return [logs.dumps_toml({"run_id": "fuzz", "protocol": p.protocol, "end_reason": "completed", "plan": p.to_dict()}) for p in plans]


@FUZZ
@given(data=st.data())
def test_plan_reader_of_a_rerun_and_a_report(tmp_path, plan_texts, data):
    """What `munin runs rerun` and a report read of a run.toml's [plan]: a plan or bad input,
    never a traceback; a plan it accepts builds its controller and device."""
    from munin_cli import engine
    from munin_cli.protocols.common import load_runs

    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    raw = data.draw(mutated(data.draw(st.sampled_from(plan_texts))))
    _write(run, "run.toml", raw)
    load_runs([run])  # (left out with a warning, or read)
    stores = engine.Stores(tmp_path)
    plan = _ok_or_input_error(engine.rerun_plan, run, stores)
    if plan is not None and not plan.device.is_hardware:
        params, observer, fric = stores.for_plan(plan)
        _ok_or_input_error(engine.build_controller, plan, params, observer, fric)
        dev = _ok_or_input_error(engine.open_device, plan, params, tmp_path)
        if dev is not None:
            dev[0].close()


def _num_text():
    return st.one_of(numbers, st.text(max_size=12))


@FUZZ
@given(a=_num_text(), b=_num_text(), c=_num_text(), sep=st.sampled_from([",", ", ", ";", ""]))
def test_vector_option_parser(a, b, c, sep):
    from munin_cli.commands.common import parse_vector

    _ok_or_input_error(parse_vector, sep.join((a, b, c)), 3, "--md")


@FUZZ
@given(
    md=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3),
    kd=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3),
    ref=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3),
    duration=st.floats(allow_nan=True, allow_infinity=True),
    seed=st.integers(min_value=-(2**70), max_value=2**70),
)
def test_plan_values_are_checked(munin_device, md, kd, ref, duration, seed):
    """What every numeric run option becomes: a plan's values, checked before any run."""
    from munin_cli.limits import check_plan
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan

    plan = RunPlan(protocol="admittance", name="fuzz", device=DevicePlan(seed=seed),
                   controller=AdmittancePlan(md=tuple(md), kd=tuple(kd), p_ref=tuple(ref)), duration_s=duration)
    _ok_or_input_error(check_plan, plan, munin_device)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(
    opt=st.sampled_from(["--md", "--kd", "--kp", "--ref", "--duration", "--seed", "--tag", "--profile"]),
    value=st.one_of(numbers, st.text(min_size=1, max_size=40).filter(lambda s: not s.startswith("-"))),
)
def test_run_admittance_options_exit_0_or_2(tmp_path, run_cli, opt, value):
    """The command line itself: any value of a numeric option is exit 0 or 2, one line, no
    traceback (runs are kept to 10 ms; a valid --duration is capped at 20 ms here)."""
    args = {"--md": "0.0001,0.5,0.5", "--duration": "0.01", "--profile": "ideal"}
    if opt == "--duration":
        try:
            if float(value) > 0.02:
                value = "0.02"
        except ValueError:
            pass
    args[opt] = value
    argv = [x for kv in args.items() for x in kv]
    res = run_cli("--data-dir", str(tmp_path), "run-admittance", *argv)
    assert res.exit_code in (0, 2), (argv, res.exit_code, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr
    if res.exit_code == 2:
        assert res.stderr.startswith("munin: error: ") and res.stderr.count("\n") == 1, res.stderr


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(
    opt=st.sampled_from(["--theta-hz", "--xy-hz", "--zeta", "--filter-hz", "--filter-zeta", "--current-noise", "--kalman-q-w",
                         "--inner-hz", "--inner-zeta", "--lead", "--lead-hz"]),
    value=st.one_of(numbers, st.text(min_size=1, max_size=20).filter(lambda s: not s.startswith("-"))),
    design=st.sampled_from([(), ("--estimator", "kalman", "--law", "virtual"), ("--estimator", "momentum", "--law", "virtual")]),
)
@example(opt="--filter-zeta", value="2.7078810371238704e+39", design=())  # once a scipy traceback
@example(opt="--theta-hz", value="2.225073858507e-311", design=())  # once NaN gains from place_poles (a traceback)
@example(opt="--filter-hz", value="1e-300", design=())
@example(opt="--current-noise", value="134207663", design=("--estimator", "kalman", "--law", "virtual"))  # once a DARE traceback
@example(opt="--kalman-q-w", value="1e30", design=("--estimator", "kalman", "--law", "virtual"))
def test_place_observer_options_exit_0_or_2(tmp_path, run_cli, opt, value, design):
    res = run_cli("--data-dir", str(tmp_path), "place-observer", *design, opt, value, "--no-activate")
    assert res.exit_code in (0, 2), (opt, value, res.exit_code, res.stderr)
    assert "Traceback" not in res.stderr, res.stderr


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(
    opt=st.sampled_from(["--pose", "--currents", "--duration", "--seed"]),
    value=st.one_of(numbers, st.lists(numbers, min_size=1, max_size=5).map(",".join),
                    st.text(min_size=1, max_size=30).filter(lambda s: not s.startswith("-"))),
)
def test_simulate_options_exit_0_or_2(tmp_path, run_cli, opt, value):
    args = {"--pose": "0,0,0", "--currents": "0,0,0,0", "--duration": "0.01", "--profile": "ideal"}
    if opt == "--duration":
        try:
            if float(value) > 0.02:
                value = "0.02"
        except ValueError:
            pass
    args[opt] = value
    res = run_cli("--data-dir", str(tmp_path), "simulate", *[x for kv in args.items() for x in kv])
    assert res.exit_code in (0, 1, 2), (opt, value, res.exit_code, res.stderr)  # 1: a safety stop of a wild pose
    assert "Traceback" not in res.stderr, res.stderr
