"""The run engine: plans are data, one module executes them, every run records its plan and
reruns bit-identical on the simulator."""

from __future__ import annotations

import ast
import json
import pickle
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import REPO_ROOT

from munin_cli import logs
from munin_cli.plan import from_dict, plan_of

PACKAGE = REPO_ROOT / "munin_cli"


def _calls(tree: ast.AST, name: str) -> list[int]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            called = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else None
            if called == name:
                out.append(node.lineno)
    return out


def test_exactly_one_module_calls_run_session_and_start_run():
    callers = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for name in ("run_session", "start_run"):
            if _calls(tree, name):
                callers.setdefault(name, []).append(str(path.relative_to(REPO_ROOT)))
    assert callers == {"run_session": ["munin_cli/engine.py"], "start_run": ["munin_cli/engine.py"]}


def test_commands_do_not_import_each_other():
    bad = []
    for path in sorted((PACKAGE / "commands").glob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("munin_cli.commands."):
                if node.module != "munin_cli.commands.common":
                    bad.append(f"{path.name}: {node.module}")
    assert bad == []


def test_protocol_plans_are_picklable_data_and_survive_toml():
    from munin_cli.protocols import mass, spring, step
    from munin_cli.protocols.scenario import list_scenarios, load_scenario

    plans = []
    for mod in (step, spring, mass):
        plans += mod.plan(mod.load_config(REPO_ROOT / "protocols" / f"{mod.NAME}.toml"))
    plans += [load_scenario(n) for n in list_scenarios()]
    assert len(plans) > 40
    for p in plans:
        assert pickle.loads(pickle.dumps(p)) == p
        text = logs.dumps_toml({"plan": p.to_dict()})
        assert from_dict(tomllib.loads(text)["plan"]) == p, p.name


def test_a_plan_with_an_unknown_key_or_kind_is_an_input_error():
    from munin_cli.errors import InputError
    from munin_cli.protocols.scenario import load_scenario

    d = load_scenario("push-x").to_dict()
    d["controller"]["kind"] = "magic"
    with pytest.raises(InputError, match=r"^\[plan.controller\] key 'kind': expected one of admittance, joint_pd, constant"):
        from_dict(d)
    d = load_scenario("push-x").to_dict()
    d["device"]["colour"] = "red"
    with pytest.raises(InputError, match=r"^x/run.toml: \[plan.device\] key 'colour': expected one of backend, .* \(unknown key\)$"):
        from_dict(d, "x/run.toml")


def _samples(run_dir) -> pd.DataFrame:
    return pd.read_parquet(Path(run_dir) / "samples")


def _assert_bit_identical(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert list(a.columns) == list(b.columns) and len(a) == len(b) and len(a) > 0
    assert list(a.dtypes) == list(b.dtypes)
    for c in a.columns:
        if c == "host_unix_s":  # the host's clock at each read: the one column a rerun changes
            continue
        x, y = a[c].to_numpy(), b[c].to_numpy()
        if x.dtype.kind == "f":
            # bit for bit, NaN included
            assert np.array_equal(x.view(np.int64), y.view(np.int64)), c
        else:
            assert np.array_equal(x, y), c


def _rerun(run_cli, data_dir, run_dir):
    r = run_cli("--data-dir", data_dir, "runs", "rerun", Path(run_dir).name, "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["rerun_of"] == Path(run_dir).name
    return out


def test_a_rerun_stopped_by_ctrl_c_ends_in_the_interrupt_line(run_cli, tmp_path):
    """Ctrl-C in the loop of `munin runs rerun`: one `munin: interrupted: ...` line saying
    what was saved (it printed a bare `munin: interrupted`), exit 130."""
    import os
    import signal
    import threading
    import time

    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x", "--duration", "240",
                "--no-report", "--json")  # long: about 4 s of wall time compiled (a starved signal thread still lands in the loop)
    assert r.exit_code == 0, r.stderr
    first = Path(json.loads(r.stdout.strip().splitlines()[-1])["run_dir"])

    def interrupt_once_logging():  # SIGINT once the rerun's session is logging rows (its Ctrl-C flag is set then)
        t0 = time.time()
        while time.time() - t0 < 60:
            new = [p for p in (d / "runs").iterdir() if p != first]
            if new and any(new[0].glob("samples/*")):
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.01)

    th = threading.Thread(target=interrupt_once_logging, daemon=True)
    th.start()
    r = run_cli("--data-dir", d, "runs", "rerun", first.name)
    th.join(5)
    new = [p for p in (d / "runs").iterdir() if p != first]
    assert r.exit_code == 130, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"munin: interrupted: rerun of {first.name} stopped after "), r.stderr
    assert f"saved in {new[0]} (end reason interrupted)" in last and logs.read_meta(new[0])["end_reason"] == "interrupted", last


def test_admittance_run_reruns_bit_identical(run_cli, tmp_path):
    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "run-admittance", "--scenario", "push-x", "--profile", "realistic",
                "--duration", "0.6", "--seed", "3", "--no-report", "--json")
    assert r.exit_code == 0, r.stderr
    first = json.loads(r.stdout.strip().splitlines()[-1])
    meta = logs.read_meta(first["run_dir"])
    plan = plan_of(meta)
    assert plan.protocol == "admittance" and plan.device.seed == 3 and plan.device.profile == "realistic"
    assert plan.controller.kind == "admittance" and plan.duration_s == 0.6 and plan.labels["scenario"] == "push-x"
    again = _rerun(run_cli, d, first["run_dir"])
    assert again["run_dir"] != first["run_dir"]
    _assert_bit_identical(_samples(first["run_dir"]), _samples(again["run_dir"]))
    assert plan_of(logs.read_meta(again["run_dir"])) == plan


def test_validation_run_reruns_bit_identical(run_cli, tmp_path):
    from munin_cli.engine import active_friction_table, execute
    from munin_cli.protocols import mass
    from munin_cli.protocols.common import bind
    from munin_cli.model.params import load_device

    params = load_device(REPO_ROOT / "data" / "devices" / "munin.toml")
    d = tmp_path / "d"
    plans = mass.plan(mass.load_config(REPO_ROOT / "protocols" / "mass.toml"))[:1]
    plans = [p.replace(duration_s=0.5) for p in plans]
    bound = bind(plans, params, profile="realistic", seed=2, friction_table=active_friction_table(d), group="g")
    res = execute(bound, d)
    assert res[0].ok
    meta = logs.read_meta(res[0].run_dir)
    assert meta["plan"]["labels"]["validation"] == "g" and meta["plan"]["device"]["environment"]["springs"]
    again = _rerun(run_cli, d, res[0].run_dir)
    _assert_bit_identical(_samples(res[0].run_dir), _samples(again["run_dir"]))


def test_friction_run_reruns_bit_identical(run_cli, tmp_path):
    from test_friction_protocol import SHORT

    proto = tmp_path / "friction.toml"
    proto.write_text(SHORT, encoding="utf-8")
    d = tmp_path / "d"
    r = run_cli("--data-dir", d, "--reports-dir", tmp_path / "r", "identify-friction", "--protocol", proto, "--json")
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    run0 = out["runs"][1]
    plan = plan_of(logs.read_meta(run0))
    assert plan.controller.kind == "joint_pd" and plan.device.decoupled and len(plan.device.q0_rad) == 4
    again = _rerun(run_cli, d, run0)
    _assert_bit_identical(_samples(run0), _samples(again["run_dir"]))


def test_simulate_run_reruns_and_counts_are_int64(run_cli, tmp_path):
    d = tmp_path / "d"
    for profile in ("ideal", "realistic"):
        r = run_cli("--data-dir", d, "simulate", "--pose", "0,0.01,0", "--currents", "0.05,-0.05,0.05,-0.05", "--duration", "0.2",
                    "--profile", profile, "--json")
        assert r.exit_code == 0, r.stderr
        first = json.loads(r.stdout.strip().splitlines()[-1])
        df = _samples(first["run_dir"])
        assert all(df[f"counts{j}"].dtype == np.int64 for j in range(1, 5)), profile
        again = _rerun(run_cli, d, first["run_dir"])
        _assert_bit_identical(df, _samples(again["run_dir"]))


def _literal_text(node: ast.AST) -> str:
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        return "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)
    return ""


def test_no_error_below_the_cli_names_a_cli_option():
    # domain errors name the value (field), the CLI boundary names the option (commands/common.options)
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(REPO_ROOT).as_posix()
        if rel.startswith("munin_cli/commands/") or rel == "munin_cli/cli.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) in ("InputError", "bad_value"):
                text = " ".join(_literal_text(a) for a in node.args)
                if "--" in text.replace("---", ""):
                    bad.append(f"{rel}:{node.lineno}: {text[:60]}")
    assert bad == []


@pytest.mark.parametrize(
    "args, expected",
    [
        (("run-admittance", "--md", "0,1,1", "--duration", "1"), "munin: error: --md: expected desired masses > 0, got [0.0, 1.0, 1.0]"),
        (("run-admittance", "--md", "1,1,1", "--duration", "-1"), "munin: error: --duration: expected a duration > 0 s, got -1.0"),
        (("run-admittance", "--md", "1,1,1", "--duration", "1", "--coriolis", "x"), "munin: error: --coriolis: expected one of complete, thesis, none, got 'x'"),
        (("validate", "--protocol", "nope"), "munin: error: --protocol: expected one of step, spring, mass, bandwidth, got 'nope'"),
        (("identify-friction", "--seed", "-3"), "munin: error: --seed: expected an integer >= 0, got -3"),
        (("simulate", "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "1", "--profile", "nope"),
         "munin: error: --profile: expected one of ideal, realistic, cable-replaced, got 'nope'"),
        (("run-admittance", "--scenario", "nope", "--md", "1,1,1", "--duration", "1"), "munin: error: --scenario: expected one of guide-path"),
    ],
)
def test_the_cli_names_the_option_the_user_typed(run_cli, tmp_path, args, expected):
    r = run_cli("--data-dir", tmp_path, "--reports-dir", tmp_path / "r", *args)
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines()[-1].startswith(expected), r.stderr


def test_a_process_pool_gives_the_same_samples_as_inline_execution(tmp_path):
    # workers get plans and data (device parameters, observer, friction lookup), run into
    # memory and return Arrow tables; the client writes the run folders
    from munin_cli.engine import execute, make_executor
    from munin_cli.model.params import load_device
    from munin_cli.protocols import mass
    from munin_cli.protocols.common import bind

    params = load_device(REPO_ROOT / "data" / "devices" / "munin.toml")
    plans = [p.replace(duration_s=0.4) for p in mass.plan(mass.load_config(REPO_ROOT / "protocols" / "mass.toml"))[:3]]
    bound = bind(plans, params, profile="realistic", seed=5, group="g", protocol_file=REPO_ROOT / "protocols" / "mass.toml")
    inline = execute(bound, tmp_path / "a")
    with make_executor(workers=2) as ex:
        pooled = execute(bound, tmp_path / "b", executor=ex)
    assert [r.plan for r in pooled] == bound and all(r.ok for r in pooled)
    for a, b in zip(inline, pooled):
        _assert_bit_identical(_samples(a.run_dir), _samples(b.run_dir))
        ma, mb = logs.read_meta(a.run_dir), logs.read_meta(b.run_dir)
        assert ma["plan"] == mb["plan"] and ma["n_samples"] == mb["n_samples"] == 400
        assert ma["protocol_file"] == mb["protocol_file"] and mb["observer_gains"] == ma["observer_gains"]
        assert mb["run_id"] == Path(b.run_dir).name and mb["end_reason"] == "completed"


def test_a_batch_counts_runs_as_they_finish_and_writes_them_in_its_order(tmp_path):
    """A long first run held the count of the runs done after it (the progress waited on the
    futures in the batch's order); now each run is counted as it finishes, and the folders
    are still written in the batch's order."""
    import concurrent.futures as cf
    import threading

    from munin_cli.engine import as_finished, execute, make_executor
    from munin_cli.model.params import load_device
    from munin_cli.protocols import mass
    from munin_cli.protocols.common import bind

    # as_finished: the order futures finish in, for concurrent futures and for objects with
    # done() and result() only (a Dask client's futures)
    futs = [cf.Future() for _ in range(3)]
    order = []

    def finish():
        for i in (2, 0, 1):
            futs[i].set_result(i)
            threading.Event().wait(0.05)

    th = threading.Thread(target=finish)
    th.start()
    order = [i for i, _ in as_finished(futs)]
    th.join()
    assert order == [2, 0, 1]

    class Polled:
        def __init__(self, at):
            self.at = at
            self.t0 = __import__("time").monotonic()

        def done(self):
            return __import__("time").monotonic() - self.t0 >= self.at

        def result(self):
            return self.at

    assert [i for i, _ in as_finished([Polled(0.2), Polled(0.0), Polled(0.1)])] == [1, 2, 0]

    params = load_device(REPO_ROOT / "data" / "devices" / "munin.toml")
    plans = mass.plan(mass.load_config(REPO_ROOT / "protocols" / "mass.toml"))[:3]
    plans = [plans[0].replace(duration_s=30.0), plans[1].replace(duration_s=0.3), plans[2].replace(duration_s=0.3)]
    bound = bind(plans, params, profile="realistic", seed=5, group="g", protocol_file=REPO_ROOT / "protocols" / "mass.toml")
    seen = []
    with make_executor(workers=2) as ex:
        # both workers import and warm up first (a worker's first run pays its imports, about a
        # second: the 30 s run, 100 times longer than the others, must be the last to end)
        execute([bound[1], bound[2]], tmp_path / "warm", executor=ex)
        res = execute(bound, tmp_path / "d", executor=ex, progress=lambda i, k, n, _c: seen.append(i))
    assert seen[-1] == 0 and sorted(seen) == [0, 1, 2]  # the 30 s run ends last, the short ones are counted first
    assert [r.plan for r in res] == bound and all(r.ok for r in res)
    assert [logs.read_meta(r.run_dir)["n_samples"] for r in res] == [30000, 300, 300]


def test_a_device_files_own_profiles_are_accepted_everywhere(run_cli, tmp_path):
    # the truth profiles come from the device file given, not from the Munin's file: a lab's
    # own [profiles.<name>] runs, and an unknown name lists that file's profiles
    from munin_cli.model.params import load_device
    from munin_cli.sim.profiles import check_profile, profile_names

    src = (Path(__file__).resolve().parents[1] / "data" / "devices" / "munin.toml").read_text()
    dev = tmp_path / "lab.toml"
    dev.write_text(src + '\n[profiles.dry]\ndescription = "realistic without friction"\nbase = "realistic"\n'
                   'coulomb_scale = [0.0, 0.0, 0.0, 0.0]\nviscous_scale = [0.0, 0.0, 0.0, 0.0]\n')
    params = load_device(dev)
    assert profile_names(params) == ("ideal", "realistic", "cable-replaced", "dry")
    check_profile(params, "dry")
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "simulate", "--device", str(dev), "--profile", "dry",
                "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "0.05")
    assert r.exit_code == 0, r.stderr
    r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", "simulate", "--device", str(dev), "--profile", "wet",
                "--pose", "0,0,0", "--currents", "0,0,0,0", "--duration", "0.05")
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines()[-1] == "munin: error: --profile: expected one of ideal, realistic, cable-replaced, dry, got 'wet'"
    for cmd in (("validate", "--protocol", "mass"), ("identify-friction",), ("campaign",)):
        r = run_cli("--data-dir", tmp_path / "d", "--reports-dir", tmp_path / "r", *cmd, "--device", str(dev), "--profile", "wet")
        assert r.exit_code == 2, (cmd, r.stderr)
        assert r.stderr.strip().splitlines()[-1].endswith("expected one of ideal, realistic, cable-replaced, dry, got 'wet'"), (cmd, r.stderr)


def _sigint_disposition():
    import signal

    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN


def test_a_local_pools_workers_leave_ctrl_c_to_the_parent():
    """Every local pool (make_executor: validate, campaign, explore-limits, compare-designs):
    its workers start with SIGINT ignored, so a terminal's Ctrl-C (sent to the whole process
    group) does not print a worker's traceback from its imports; leaving the pool by Ctrl-C
    cancels the queued runs. (explore-limits and compare-designs had neither: the guard was
    written around the pool by two commands only.)"""
    import time

    from munin_cli.engine import make_executor

    with make_executor(workers=2) as ex:
        assert ex.submit(_sigint_disposition).result() is True
    queued = []
    with pytest.raises(KeyboardInterrupt):
        with make_executor(workers=2) as ex:
            queued = [ex.submit(time.sleep, 0.2) for _ in range(20)]
            raise KeyboardInterrupt
    t0 = time.time()  # (the pool's manager thread cancels them after the shutdown)
    while time.time() - t0 < 10 and not all(f.done() for f in queued):
        time.sleep(0.05)
    assert sum(f.cancelled() for f in queued) >= 15


def test_ctrl_c_while_explore_limits_starts_its_pool_is_one_line(tmp_path):
    """Ctrl-C to the process group just after the workers were spawned (still importing):
    one 'munin: interrupted' line, exit 130, no worker traceback."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cmd = [sys.executable, "-m", "munin_cli", "--data-dir", str(tmp_path / "d"), "--reports-dir", str(tmp_path / "r"),
           "explore-limits", "--md", "1,2", "--rays", "8", "--steps", "3", "--no-activate", "--workers", "2"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, cwd=REPO_ROOT,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        t0 = time.time()
        while time.time() - t0 < 60 and p.poll() is None:
            kids = Path(f"/proc/{p.pid}/task/{p.pid}/children").read_text().split()
            if len(kids) >= 2:  # (the resource tracker and the first worker at least)
                break
            time.sleep(0.01)
        assert p.poll() is None, "finished before it could be interrupted"
        time.sleep(0.05)
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    # exit 130; in about 1 of 20 runs on this loaded machine the process instead ends by the
    # signal itself after printing its line (returncode -2), which a shell reports as 130 too
    assert p.returncode in (130, -signal.SIGINT), repr(err)
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("munin: interrupted: explore-limits: stopped before "
                                                                              "the map was written; no report and no limits file"), err
