"""The compiled oscillation detector (munin_cli.fast ``Watch``, munin_cli/oscillation.py
"Compiled path") against the plain-Python reference: on the same input streams both must give
the same currents, stop on the same tick with the same ControllerStop message and keep the
same state, bit for bit, tick by tick (no tolerance: the kernel is a transcription with the
same operations in the same order).

The streams: seeded random ones (noise, oscillation bursts that grow and decay, reference
steps, alternating and saturated currents, NaN, inputs of every plain type and some that are
not plain, which run the reference's checks for that tick), one made to trigger each of the
four stops (half-period growth, current buzz, saturated sustained oscillation, speed growth
over windows), a reference step with its quiet period, and whole simulated sessions that the
detector stops, run with and without ``MUNIN_NO_JIT``.

``MUNIN_NO_JIT`` is read when the watch is built, so each test builds one watch under each
setting."""

from __future__ import annotations

import array
import copy
import math
import pickle
import shutil
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import REPO_ROOT
from munin_cli import fast
from munin_cli.errors import ControllerStop
from munin_cli.model.params import load_device
from munin_cli.oscillation import STATE, OscillationWatch
from munin_cli.session import SafetyLimits

_NO_COMPILER = shutil.which("cc") is None and shutil.which("gcc") is None
pytestmark = pytest.mark.skipif(fast.forced_reference() or (fast.kernels() is None and _NO_COMPILER),
                                reason=f"compiled path not available: {fast.status()}")

TS = 1e-3
I_LIM = 2.5
PHRASE = {"half": "from one half-period to the next", "buzz": "alternated by more than", "held": "saturated current with the joints reversing",
          "growth": "the joint speed rms grew"}


# ----------------------------------------------------------------------------- the wrapped controller
class Feed:
    """What a watch wraps here: ``step(sample)`` puts the tick's velocity estimate where the
    watch reads it (``controller.observer.state.pdot_hat``: in place, or a new object, or a new
    state), moves the reference in place (``controller.p_ref``) and returns the tick's
    currents."""

    columns = ("a", "b")

    def __init__(self, with_observer=True):
        if with_observer:
            self.controller = SimpleNamespace(observer=SimpleNamespace(state=SimpleNamespace(pdot_hat=[0.0, 0.0, 0.0])),
                                              p_ref=[0.0, 0.0, 0.0])
        self.n = 0

    def step(self, sample):
        self.n += 1
        c = getattr(self, "controller", None)
        if c is not None:
            how = getattr(sample, "how", "inplace")
            st = c.observer.state
            if how == "inplace" and type(st.pdot_hat) is list:
                st.pdot_hat[:] = sample.pdh
            elif how in ("inplace", "object"):
                st.pdot_hat = sample.pdh if how == "object" else list(sample.pdh)
            else:  # a new state object
                c.observer.state = SimpleNamespace(pdot_hat=sample.pdh)
            if sample.ref is not None:
                c.p_ref[:] = sample.ref
        return sample.cmd

    def log_values(self):
        return (1.0, 2.0)

    def something(self):
        return "passed through"


def _limits(**kw):
    return SafetyLimits(**kw)


def _pair(monkeypatch, limits=None, *, with_observer=True, half_period=True, current_limit=I_LIM, ts=TS):
    """A compiled and a reference watch, each around its own Feed."""
    limits = limits or _limits()
    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    a = OscillationWatch(Feed(with_observer), limits, ts, current_limit, half_period=half_period)
    monkeypatch.setenv("MUNIN_NO_JIT", "1")
    b = OscillationWatch(Feed(with_observer), limits, ts, current_limit, half_period=half_period)
    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    assert a._kw is not None and b._kw is None
    assert type(a.step).__name__ == "builtin_function_or_method" and a.step.__self__ is a._kw  # the compiled step is bound
    return a, b


def _bits(x):
    """Exact comparison key: floats by their bit patterns (so -0.0 != 0.0, NaN == NaN) and their
    type (float or numpy.float64: after an input of another numpy type the reference's results
    depend on it), other numbers by type and value."""
    if type(x) in (float, np.float64):
        return (type(x).__name__, np.float64(x).view(np.int64).item())
    if type(x) in (bool, int):
        return (type(x).__name__, x)
    if isinstance(x, (list, tuple)):
        return ("s", tuple(_bits(v) for v in x))
    if isinstance(x, np.ndarray):
        return ("a", x.dtype.str, x.shape, x.tobytes())
    return ("o", type(x).__name__, repr(x))


def _state(w):
    s = w.state_snapshot()
    assert tuple(s) == STATE
    return {k: _bits(v) for k, v in s.items()}


def _outcome(w, sample):
    try:
        return ("ok", _bits(w.step(sample)))
    except ControllerStop as exc:
        return ("stop", exc.reason, str(exc))


def _replay(a, b, samples, *, every=1):
    """Both watches over the same samples: the same outcome every tick and the same state every
    ``every`` ticks and at the end. Returns the ticks and messages of the stops."""
    stops = []
    n0 = a.controller.n, b.controller.n
    for k, s in enumerate(samples):
        ra, rb = _outcome(a, s), _outcome(b, s)
        assert ra == rb, (k, ra, rb)
        if every and k % every == 0:
            assert _state(a) == _state(b), k
        if rb[0] == "stop":
            stops.append((k, rb[2]))
    assert _state(a) == _state(b)
    assert (a.controller.n - n0[0], b.controller.n - n0[1]) == (len(samples), len(samples))
    return stops


def _sample(cmd, q, pdh=(0.0, 0.0, 0.0), ref=None, how="inplace"):
    return SimpleNamespace(cmd=cmd, q_rad=q, pdh=pdh, ref=ref, how=how)


# ----------------------------------------------------------------------------- structure
def test_columns_log_values_and_passthrough_are_the_wrapped_controllers(monkeypatch):
    a, b = _pair(monkeypatch)
    for w in (a, b):
        assert w.columns == ("a", "b") and w.log_values() == (1.0, 2.0) and w.something() == "passed through"
        with pytest.raises(AttributeError):
            w.no_such_attribute
    monkeypatch.setenv("MUNIN_NO_JIT", "0")  # "0": not forced
    assert OscillationWatch(Feed(), _limits(), TS, I_LIM)._kw is not None


def test_lengths_beyond_64_bits_run_on_the_reference(monkeypatch):
    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    w = OscillationWatch(Feed(), _limits(oscillation_min_hz=1e-300), TS, I_LIM)
    assert w._kw is None and w.max_half > 2**62 and "step" not in vars(w)
    for s in _random_stream(np.random.default_rng(3), 200):
        _outcome(w, s)
    assert w._tick == 200


def test_a_stale_python_state_is_not_what_the_compiled_step_runs_on(monkeypatch):
    """While the compiled step is bound the state is the kernel's: a snapshot exports it into
    the attributes, and the reference can go on from there (Python and C taking turns)."""
    rng = np.random.default_rng(11)
    samples = _random_stream(rng, 3000)
    a, b = _pair(monkeypatch, _limits(oscillation_window_s=0.01))
    for k, s in enumerate(samples):
        if k % 500 == 250:  # a few ticks on the reference from the exported state, then back
            a.state_snapshot()
            ra, rb = _outcome_ref(a, s), _outcome(b, s)
            a._kw.import_()
        else:
            ra, rb = _outcome(a, s), _outcome(b, s)
        assert ra == rb, k
    assert _state(a) == _state(b)


def _outcome_ref(w, sample):
    try:
        return ("ok", _bits(OscillationWatch.step(w, sample)))
    except ControllerStop as exc:
        return ("stop", exc.reason, str(exc))


# ----------------------------------------------------------------------------- random streams
def _random_stream(rng, n, *, types=True, nan=True):
    """Noise below and above the hysteresis, oscillation bursts (40-300 Hz) whose amplitude
    grows or decays at random, reference steps and slow drift, currents with alternating and
    saturated stretches, joints oscillating; lists, tuples, float64 arrays, numpy.float64 items,
    the velocity estimate replaced by a new object or a new state; with ``types`` also some
    inputs that are not plain (ints, float32), with ``nan`` some NaN."""
    out = []
    amp = np.zeros(3)
    ph = np.zeros(3)
    f = rng.uniform(40, 300, 3)
    g = np.ones(3)
    qa, qf, qg, qph = 0.0, 60.0, 1.0, 0.0
    q0 = np.array([0.3, 0.6, 2.4, 2.7])
    ref = [0.0, 0.0, 0.0]
    cmode, clen = "noise", 0
    h = np.array([1.0, 0.02, 0.02])
    for k in range(n):
        if rng.random() < 0.01:
            f = rng.uniform(40, 300, 3)
            g = rng.uniform(0.97, 1.12, 3)
            amp = np.where(rng.random(3) < 0.5, rng.uniform(0.5, 3.0, 3) * h, amp)
        amp = np.minimum(amp * g, 20 * h)
        ph += 2 * math.pi * f * TS
        pdh = amp * np.sin(ph) + rng.normal(0.0, 0.3, 3) * h + 0.5 * h * math.sin(2 * math.pi * 2.0 * k * TS)
        if rng.random() < 0.004:  # a reference step (a jump), or a slow drift
            ref = [ref[0] + rng.normal(0, 0.1), ref[1] + rng.normal(0, 0.01), ref[2] + rng.normal(0, 0.01)]
        else:
            ref = [ref[0] + 1e-6, ref[1] + 1e-8, ref[2] - 1e-8]
        if clen <= 0:
            cmode, clen = rng.choice(["noise", "alternate", "saturate", "saturate-alt"]), int(rng.integers(5, 200))
        clen -= 1
        c = rng.normal(0.0, 0.05, 4)
        if cmode == "alternate":
            c += 0.5 * (-1) ** k * rng.uniform(0.5, 1.5, 4)
        elif cmode == "saturate":
            c[int(rng.integers(4))] = I_LIM * rng.choice([-1.0, 1.0])
        elif cmode == "saturate-alt":
            c[:] = I_LIM * (-1) ** k
        if rng.random() < 0.01:
            qf, qg, qa = rng.uniform(20, 200), rng.uniform(0.95, 1.1), rng.uniform(0.0, 3e-3)
        qa = min(qa * qg, 0.02)
        qph += 2 * math.pi * qf * TS
        q = q0 + qa * math.sin(qph) * np.array([1.0, -1.0, 0.5, -0.5]) + rng.normal(0, 1e-5, 4)
        if rng.random() < 0.02:
            q = q0.copy()  # not moving (vm == 0)
        if nan and rng.random() < 0.002:
            [c, q, pdh][int(rng.integers(3))][int(rng.integers(3))] = math.nan
        r = rng.random()
        cmd = c.tolist() if r < 0.6 else c if r < 0.85 else tuple(c.tolist()) if r < 0.92 else [np.float64(v) for v in c]
        qq = q if rng.random() < 0.8 else q.tolist()
        r = rng.random()
        pv = pdh.tolist() if r < 0.7 else pdh.copy() if r < 0.8 else tuple(pdh.tolist()) if r < 0.9 else [np.float64(v) for v in pdh]
        how = "inplace" if isinstance(pv, list) and rng.random() < 0.8 else ("object" if rng.random() < 0.7 else "state")
        if types:
            r = rng.random()
            if r < 0.005:
                cmd = [1, 0, -1, 2]  # ints
            elif r < 0.01:
                cmd = c.astype(np.float32)
            elif r < 0.015:
                qq = [int(v) for v in q]
            elif r < 0.02:
                pv, how = [0, 1, 0], "object"
            elif r < 0.025:
                qq = q[::-1][::-1].astype(np.float64)[::1]  # a (contiguous) copy: plain
            elif r < 0.03:
                qq = np.repeat(q, 2)[::2]  # a strided view: not plain
            elif r < 0.035:
                qq = array.array("d", q.tolist())  # a float64 buffer whose items are floats: not plain
            elif r < 0.04:
                cmd = c.astype(">f8")  # float64 of the other byte order: not plain
            elif r < 0.045:
                pv, how = np.ma.masked_array(pdh), "object"  # an ndarray subclass: not plain
        out.append(_sample(cmd, qq, pv, list(ref), how))
    return out


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_random_streams_give_the_same_stops_and_states(monkeypatch, seed):
    rng = np.random.default_rng(seed)
    lim = [_limits(), _limits(oscillation_window_s=0.01, oscillation_step_quiet_s=0.05),
           _limits(oscillation_window_s=0.004, oscillation_half_growth=1.05, oscillation_growth=1.1, oscillation_step_quiet_s=0.002),
           _limits(oscillation_min_hz=5.0, oscillation_speed_rad_s=0.01)][seed - 1]
    samples = _random_stream(rng, 6000)
    a, b = _pair(monkeypatch, lim)
    stops = _replay(a, b, samples, every=7)
    kinds = {k for k, p in PHRASE.items() for _t, m in stops if p in m}
    print(f"\nseed {seed}: {len(stops)} stops, kinds {sorted(kinds)}")
    assert stops and "half" in kinds and "buzz" in kinds  # (the streams do reach the stops)


def test_random_streams_on_plain_inputs_never_leave_the_kernel(monkeypatch):
    """With plain inputs every tick runs in C (the reference's checks are never called); with
    inputs that are not plain, those ticks run the reference's (and the answers stay equal)."""
    calls = {}
    ref_watch = OscillationWatch._watch

    def spy(self, cmd, sample):
        calls[id(self)] = calls.get(id(self), 0) + 1
        return ref_watch(self, cmd, sample)

    monkeypatch.setattr(OscillationWatch, "_watch", spy)
    lim = _limits(oscillation_window_s=0.01, oscillation_step_quiet_s=0.05)
    a, b = _pair(monkeypatch, lim)
    _replay(a, b, _random_stream(np.random.default_rng(7), 4000, types=False), every=0)
    assert calls.get(id(a), 0) == 0 and calls[id(b)] == 4000
    a, b = _pair(monkeypatch, lim)
    _replay(a, b, _random_stream(np.random.default_rng(8), 4000, types=True), every=3)
    assert 40 < calls.get(id(a), 0) < 400, calls


def test_without_the_half_period_test_or_an_observer(monkeypatch):
    for kw in ({"half_period": False}, {"with_observer": False}):
        a, b = _pair(monkeypatch, _limits(oscillation_window_s=0.01), **kw)
        assert a._obs is None
        stops = _replay(a, b, _random_stream(np.random.default_rng(5), 3000), every=5)
        assert stops and not any(PHRASE["half"] in m for _k, m in stops)


def test_an_infinite_current_limit(monkeypatch):
    a, b = _pair(monkeypatch, _limits(oscillation_window_s=0.01), current_limit=math.inf)
    _replay(a, b, _random_stream(np.random.default_rng(6), 2000), every=3)


# ----------------------------------------------------------------------------- ties
# On a dyadic grid (sample time 2^-10 s, values and thresholds of a few binary digits) the
# comparisons meet their thresholds exactly (a peak equal to 1.25 times the one before, a
# velocity estimate equal to the hysteresis, a reference moving by exactly h Ts, a current
# equal to the limit, a current step equal to oscillation_current_step_A, two joints equally
# fast in opposite directions, a window's rms equal to 0.8 times the one before, a window of
# rest before the growth), so that a kernel with > where the reference has >= (or the other way
# round) gives other states or stops. oscillation_min_hz = 2e-16 makes the slow mean 4e-19 of
# the estimate per tick: below half an ulp of the grid's values, the estimate less its mean is
# the estimate itself.
TG = 2.0 ** -10
LIM_G = 2.0
GRID = dict(oscillation_min_hz=2e-16, oscillation_half_speed_rad_s=0.25, oscillation_half_speed_m_s=1 / 64,
            oscillation_half_growth=1.25, oscillation_current_step_A=0.25, oscillation_window_s=4 * TG, oscillation_step_quiet_s=3 * TG)


def _grid_stream(rng, n):
    amps = np.array([0.0, 0.25, 0.5, 0.625, 0.75, 0.78125, 1.0, 1.25, 1.5625])
    i_lim = LIM_G * (1 - 1e-9)
    cgrid = np.array([0.0, 0.25, -0.25, 0.5, -0.5, 0.75, 1.0, -1.0, i_lim, -i_lim, 2.0, -2.0])
    out = []
    sign, left, amp = np.ones(3), np.zeros(3, int), np.zeros(3)
    ref = [0.5, 0.0, 0.0]  # (a jump on the first tick: not a step)
    q = np.array([0.5, 0.75, 2.5, 2.75])
    calt = 0
    for k in range(n):
        for i in range(3):
            if left[i] <= 0:
                sign[i], left[i], amp[i] = -sign[i], int(rng.integers(1, 7)), rng.choice(amps)
            left[i] -= 1
        v = (sign * amp * np.array([1.0, 1 / 16, 1 / 16]) * np.where(rng.random(3) < 0.15, rng.choice(amps, 3) / 1.25, 1.0)).tolist()
        r = rng.random()
        if r < 0.04:  # by exactly h Ts (not a step), or 2 h Ts (a step)
            ref = [ref[0] + rng.choice([1, -1, 2]) * 0.25 * TG, ref[1] + rng.choice([0, 1, 2]) / 64 * TG, ref[2]]
        elif r < 0.06:
            ref = [ref[0], ref[1], ref[2] - rng.choice([1, 2]) / 64 * TG]
        if calt <= 0 and rng.random() < 0.05:
            calt = int(rng.integers(3, 12))
        if calt > 0:
            calt -= 1
            c = [0.25 * (-1) ** k * rng.choice([1, 2, 3]), 0.0, 0.125, rng.choice(cgrid)]
        else:
            c = rng.choice(cgrid, 4).tolist()
        dq = rng.choice([0, 1, -1, 2, -2], 4) * 2.0 ** -12
        if rng.random() < 0.3:
            dq[3] = -dq[0]  # equally fast, opposite
        q = q + dq
        out.append(_sample([float(x) for x in c], q.copy(), v, list(ref)))
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_ties_on_a_dyadic_grid_give_the_same_stops_and_states(monkeypatch, seed):
    a, b = _pair(monkeypatch, _limits(**GRID), current_limit=LIM_G, ts=TG)
    assert a.max_half > 10 ** 18 and a._alpha < 1e-18
    stops = _replay(a, b, _grid_stream(np.random.default_rng(seed), 4000), every=1)
    kinds = {k for k, p in PHRASE.items() for _t, m in stops if p in m}
    assert {"half", "buzz", "held"} <= kinds, kinds


def _theta(vs, refs):
    return [_sample([0.0, 0.0, 0.0, 0.0], Q0, [v, 0.0, 0.0], [r, 0.0, 0.0]) for v, r in zip(vs, refs)]


def test_a_peak_equal_to_the_growth_limit_is_growth_and_one_equal_to_the_hysteresis_is_none(monkeypatch):
    lim = _limits(**GRID)
    # +0.5, -0.5, +0.625 (= 1.25 x 0.5): stopped in the third half-period
    a, b = _pair(monkeypatch, lim, ts=TG)
    k, msg = _first_stop(a, b, _theta([0.0, 0.5, 0.5, -0.5, -0.5, 0.625, 0.0], [0.0] * 7))
    assert k == 5 and "from 0.5 to 0.625 rad/s" in msg, (k, msg)
    # the same with the half-periods at exactly the hysteresis (0.25): no half-period at all
    a, b = _pair(monkeypatch, lim, ts=TG)
    assert not _replay(a, b, _theta([0.0, 0.25, -0.25, 0.25, -0.25, 0.25, 0.0], [0.0] * 7))
    assert a.state_snapshot()["_sign"] == [0, 0, 0]


def test_a_half_period_starting_with_a_reference_step_or_at_the_end_of_its_quiet_period(monkeypatch):
    step = 0.25 * TG * 2  # (2 h Ts: a step)
    # quiet 0: the half-period that starts in the step's tick is no base
    a, b = _pair(monkeypatch, _limits(**{**GRID, "oscillation_step_quiet_s": 1e-9}), ts=TG)
    assert not _replay(a, b, _theta([0.0, 0.5, 0.5, -0.5, -0.5, 0.625, 0.0], [0.0, 0.0, 0.0, step, step, step, step]))
    assert a.state_snapshot()["_k_step"] == a.state_snapshot()["_k_free"] == 4
    # quiet 1 tick: the half-period that starts in the first tick after it is a base
    a, b = _pair(monkeypatch, _limits(**{**GRID, "oscillation_step_quiet_s": TG}), ts=TG)
    k, msg = _first_stop(a, b, _theta([0.0, 0.5, 0.5, -0.5, -0.5, 0.625, 0.0], [0.0, 0.0, step, step, step, step, step]))
    assert k == 5, (k, msg)
    # a reference moving by exactly h Ts is no step; a jump in the first tick neither
    a, b = _pair(monkeypatch, _limits(**GRID), ts=TG)
    _replay(a, b, _theta([0.0] * 4, [1.0, 1.0, 1.0 + 0.25 * TG, 1.0 + 0.25 * TG]))
    assert a.state_snapshot()["_k_step"] == 0


@pytest.mark.parametrize("first, gap, stops", [(12, 3, True), (13, 3, False), (5, 12, True), (5, 13, False)])
def test_half_periods_of_exactly_the_longest_length(monkeypatch, first, gap, stops):
    # default limits: half-periods up to 12 ticks (40 Hz at 1 kHz) count. x: +0.1 for `first`
    # ticks (the base), then -0.03 for `gap` ticks (below 1.2 x its peak), then -0.2: a growth
    # if the base counted (first <= 12) and the peak is reached within 12 ticks (gap <= 12)
    vs = [0.0] * 10 + [0.1] * first + [-0.03] * gap + [-0.2] * 3 + [0.0] * 5
    samples = [_sample(QUIET_CMD, Q0, [0.0, v, 0.0], [0.0, 0.0, 0.0]) for v in vs]
    a, b = _pair(monkeypatch)
    got = _replay(a, b, samples)
    assert bool(got) == stops, got
    if stops:
        assert got[0][0] == 10 + first + gap, got


@pytest.mark.parametrize("v_min", [0.05, 4.0])
def test_a_window_at_exactly_0_8_of_the_one_before_holds_on(monkeypatch, v_min):
    # 4-tick windows at 2^-10 s, saturated; the joints reverse twice per window: 5 rad/s rms,
    # 5, then 4 (= 0.8 x 5), 4: the fourth window makes three held ones; not when 4 rad/s is
    # oscillation_speed_rad_s itself (the rms must be above it)
    lim = _limits(oscillation_window_s=4 * TG, oscillation_half_growth=1e5, oscillation_speed_rad_s=v_min)
    q, samples = np.array([0.5, 0.75, 2.5, 2.75]), []  # (dyadic: the angle differences are exact)
    for w, speed in enumerate([0, 0, 5, 5, 4, 4, 0, 0]):
        for j, sg in enumerate((1, 1, -1, -1)):
            q = q + sg * speed * TG * np.array([1.0, 0.0, 0.0, 0.0])
            samples.append(_sample([LIM_G, 0.0, 0.0, 0.0] if speed else [0.0] * 4, q.copy(), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    a, b = _pair(monkeypatch, lim, current_limit=LIM_G, ts=TG)
    if v_min == 4.0:
        assert not _replay(a, b, samples)
        return
    k, msg = _first_stop(a, b, samples)
    assert PHRASE["held"] in msg and "at 4.00 rad/s" in msg and k == 23, (k, msg)


def test_growth_from_a_window_at_rest_is_no_growth(monkeypatch):
    # a window at rest (rms exactly 0), then three windows growing 1.6x each, then constant:
    # no stop (the first of the four windows must be above 0)
    samples = []
    for k in range(300):
        w = k // 50
        amp = 0.0 if w == 0 else 2e-3 * 1.6 ** min(w - 1, 2)
        samples.append(_sample(QUIET_CMD, Q0 + amp * math.sin(2 * math.pi * 30 * k * TS), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    a, b = _pair(monkeypatch)
    assert not _replay(a, b, samples[:200])
    h = a.state_snapshot()["_hist"]
    assert h[0] == 0.0 and h[1] > 0 and h[2] >= 1.5 * h[1] and h[3] >= 1.5 * h[2] and h[3] > 0.05, h  # (the growth, from rest)
    assert not _replay(a, b, samples[200:])


# ----------------------------------------------------------------------------- each stop
Q0 = np.array([0.3, 0.6, 2.4, 2.7])
QUIET_CMD = [0.1, -0.1, 0.05, 0.0]


def _first_stop(a, b, samples):
    stops = _replay(a, b, samples)
    assert stops, "no stop"
    return stops[0]


def test_half_period_growth(monkeypatch):
    # noise, then on one axis a 100 Hz oscillation growing 1.5x per half-period from 1.5 times
    # the hysteresis: stopped in the second half-period above it, in the tick its peak reaches
    # 1.2x the first's
    for axis, h in ((1, 0.02), (2, 0.02), (0, 1.0)):
        rng = np.random.default_rng(axis)
        samples = []
        for k in range(300):
            v = rng.normal(0.0, 0.2, 3) * [1.0, 0.02, 0.02]  # (a fifth of each axis' hysteresis)
            if k >= 100:
                j = k - 100
                v[axis] += 1.5 * h * 1.5 ** (j / 5) * math.sin(2 * math.pi * 100 * j * TS + 0.3)
            samples.append(_sample(QUIET_CMD, Q0, v.tolist(), [0.0, 0.0, 0.0]))
        a, b = _pair(monkeypatch)
        k, msg = _first_stop(a, b, samples)
        assert PHRASE["half"] in msg and f"in {('theta', 'x', 'y')[axis]} grew" in msg and " Hz; limit" in msg, msg
        assert 100 + 5 < k < 100 + 15, (k, msg)


def test_current_buzz(monkeypatch):
    # a current alternating by 0.6 A from tick to tick from tick 130: stopped when the first
    # window with more than half its ticks alternating closes (not the one of ticks 100-149)
    samples = []
    for k in range(400):
        c = [0.2, -0.1, 0.3, 0.0]
        if k >= 130:
            c[2] += 0.3 * (-1) ** k
        samples.append(_sample(c, Q0 + 1e-6 * k, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    a, b = _pair(monkeypatch)
    k, msg = _first_stop(a, b, samples)
    assert PHRASE["buzz"] in msg and "of 50 ticks" in msg, msg
    assert k == 199, (k, msg)  # (the window of ticks 150-199: 50 alternations of 50)


def test_saturated_sustained_oscillation(monkeypatch):
    # the current at the limit, the joints oscillating at 25 Hz with 0.3 rad/s rms and a constant
    # amplitude: stopped at the end of the third such window
    samples = []
    for k in range(500):
        c = [I_LIM, 0.1, -0.2, 0.0] if k >= 100 else QUIET_CMD
        q = Q0 + (2e-3 * math.sin(2 * math.pi * 25 * k * TS) if k >= 100 else 0.0)
        samples.append(_sample(c, q, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    a, b = _pair(monkeypatch)
    k, msg = _first_stop(a, b, samples)
    assert PHRASE["held"] in msg and "over 150 ms" in msg, msg
    assert k == 249, (k, msg)  # (windows 100-149, 150-199, 200-249)


def _crossing_joints(n: int, cmd):
    """Joints 2 and 4 moving the other way from each other (a y motion), neither reversing,
    the faster of the two changing every 10 ticks (0.4 and 0.3 rad/s in turns), ``cmd`` the
    currents of every tick."""
    q, out = Q0.copy(), []
    for k in range(n):
        fast_2 = (k // 10) % 2 == 0
        q = q + TS * np.array([0.0, 0.4 if fast_2 else 0.3, 0.0, -(0.3 if fast_2 else 0.4)])
        out.append(_sample(cmd, q.copy(), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    return out


def test_a_saturated_motion_whose_fastest_joint_changes_is_not_held(monkeypatch):
    """The held check counts each joint's own reversals: in a saturated y push the fastest joint
    changes between joints 2 and 4, which move the other way from each other; following the
    fastest joint's sign counted every change as a reversal (5 per 50 ms window) and stopped
    such a run after three windows. The same motion with joint 2 reversing twice per window is
    still stopped."""
    a, b = _pair(monkeypatch)
    assert not _replay(a, b, _crossing_joints(500, [I_LIM, -I_LIM, 0.3, 0.0]))
    assert a.state_snapshot()["_held"] == 0
    # joint 2 reverses at ticks 0, 20, 40, ... (twice per window): held from the first window on
    q, samples = Q0.copy(), []
    for k in range(500):
        q = q + TS * np.array([0.0, 0.4 if (k // 20) % 2 == 0 else -0.4, 0.0, -0.3])
        samples.append(_sample([I_LIM, -I_LIM, 0.3, 0.0], q.copy(), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    a, b = _pair(monkeypatch)
    k, msg = _first_stop(a, b, samples)
    assert PHRASE["held"] in msg and k == 149, (k, msg)


def test_speed_growth_over_windows(monkeypatch):
    # the joints oscillating at 30 Hz with an amplitude growing 1.8x per 50 ms window, currents
    # small: stopped when the fourth window in a row closes (each 1.5x the one before)
    samples = []
    for k in range(600):
        amp = 3e-5 * 1.8 ** (k / 50)
        q = Q0 + amp * math.sin(2 * math.pi * 30 * k * TS)
        samples.append(_sample(QUIET_CMD, q, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]))
    a, b = _pair(monkeypatch)
    k, msg = _first_stop(a, b, samples)
    assert PHRASE["growth"] in msg and "over 150 ms" in msg, msg
    assert k % 50 == 49 and k >= 199, (k, msg)


@pytest.mark.parametrize("joints", [(1.0, -0.8, 0.6, 0.5), (0.3, 1.0, 0.2, -1.0)])
def test_a_slow_swing_speeding_up_through_zero_speed_is_no_growth(monkeypatch, joints):
    # the mass test at Md = 6 kg on an ideal device: a slow swing, its turning point (zero
    # speed) inside a window, then speeding up faster than 1.5x per 50 ms window for three windows
    # (measured: a kalman + virtual design was stopped so, 5.8x over 150 ms) but never
    # reverses in them: no stop. The same growth with the speed reversing is stopped
    # (test_speed_growth_over_windows).
    w = 2 * math.pi * 0.3
    t0 = 0.035  # the turning point (zero speed), within the first window
    amp = 0.3  # rad
    samples = [_sample(QUIET_CMD, Q0 + amp * np.cos(w * (k * TS - t0)) * np.array(joints),
                       [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]) for k in range(200)]
    a, b = _pair(monkeypatch)
    assert not _replay(a, b, samples)
    h, rh = a.state_snapshot()["_hist"], a.state_snapshot()["_rev_hist"]
    assert h[3] > 0.05 and h[1] >= 1.5 * h[0] and h[2] >= 1.5 * h[1] and h[3] >= 1.5 * h[2], h  # grew as fast as a stop needs
    assert rh[1] + rh[2] + rh[3] < 2, rh  # without reversing
    # (the second case: joints 2 and 4 move the other way at the same speed, as in a y motion,
    # and the fastest of them changes from tick to tick: counted across joints, that looked like
    # many reversals per window; each joint's own do not reverse)


def test_a_reference_step_makes_the_half_periods_before_and_within_the_quiet_period_no_base(monkeypatch):
    # a 100 Hz oscillation growing 1.5x per half-period starts with a reference step at tick
    # 100 (as a step's transient): no stop within oscillation_step_quiet_s (0.2 s here), the same
    # growth started after the quiet period is stopped at once
    lim = _limits(oscillation_step_quiet_s=0.2)
    samples = []
    for k in range(900):
        ref = [0.0, 0.0, 0.0] if k < 100 else [0.0, 0.05, 0.0]
        v = [0.0, 0.0, 0.0]
        j = k - 100
        if 0 <= j < 150:  # growing for 50 ticks (10 half-periods), then decaying
            v[1] += 0.03 * 1.5 ** (min(j, 50) / 5 - max(0, j - 50) / 2.5) * math.sin(2 * math.pi * 100 * j * TS + 0.3)
        j = k - 400
        if j >= 0:
            v[1] += 0.03 * 1.5 ** (j / 5) * math.sin(2 * math.pi * 100 * j * TS + 0.3)
        samples.append(_sample(QUIET_CMD, Q0, v, ref))
    a, b = _pair(monkeypatch, lim)
    k, msg = _first_stop(a, b, samples)
    assert PHRASE["half"] in msg, msg
    assert 400 < k < 420, (k, msg)  # (tick 100 + 200 ticks of quiet; the first burst was no base)
    st = a.state_snapshot()
    assert st["_k_step"] == 101 and st["_k_free"] == 301  # (ticks count from 1)


def test_a_stop_leaves_the_same_state_and_the_run_can_go_on(monkeypatch):
    # after each stop (the half-period test stops mid-axis, the windows after resetting their
    # counters) both go on from the state the stop left
    rng = np.random.default_rng(21)
    a, b = _pair(monkeypatch, _limits(oscillation_window_s=0.005, oscillation_half_growth=1.02))
    stops = _replay(a, b, _random_stream(rng, 3000, types=False, nan=False))
    assert len(stops) > 20


def test_copies_and_pickles_go_on_with_the_same_state(monkeypatch):
    rng = np.random.default_rng(31)
    samples = _random_stream(rng, 3000)
    a, b = _pair(monkeypatch, _limits(oscillation_window_s=0.01))
    for k, s in enumerate(samples):
        ra, rb = _outcome(a, s), _outcome(b, s)
        assert ra == rb, k
        if k % 1000 == 500:
            a = copy.deepcopy(a) if k < 1500 else pickle.loads(pickle.dumps(a))
            monkeypatch.setenv("MUNIN_NO_JIT", "1")  # (the reference's copy stays on the reference)
            b = pickle.loads(pickle.dumps(b))
            monkeypatch.delenv("MUNIN_NO_JIT")
            assert a._kw is not None and b._kw is None
            assert _state(a) == _state(b)
    assert _state(a) == _state(b)


# ----------------------------------------------------------------------------- whole sessions
UNSTABLE = dict(md=(6.39e-5, 0.05, 0.2), kd=(0.0023, 0.0, 11.3), kp=(0.085, 20000.0, 640.0))  # tests/test_oscillation.py
BUZZ = dict(md=(6.39e-5, 1.0, 1.0), kd=(0.0023, 5000.0, 11.3), kp=(0.085, 0.0, 640.0))  # tests/test_oscillation.py, the buzz
HALF_OFF = {"oscillation_half_growth": 1e5}
SESSIONS = {
    "half": (UNSTABLE, {}),
    "buzz": (BUZZ, HALF_OFF),
    "held": (UNSTABLE, HALF_OFF),
    "growth": (UNSTABLE, {**HALF_OFF, "oscillation_window_s": 0.01, "oscillation_growth": 1.2}),
}


@pytest.mark.parametrize("kind", list(SESSIONS))
def test_sessions_the_detector_stops_end_the_same_on_both_paths(monkeypatch, tmp_path, kind):
    """A simulated session (realistic, seed 1) stopped by each of the four checks: the same end
    reason, detail and tick count, and the same log, bit for bit, with and without
    MUNIN_NO_JIT; the compiled run used the compiled detector."""
    import pyarrow as pa

    from munin_cli.engine import Stores, run_in_memory
    from munin_cli.plan import AdmittancePlan, DevicePlan, RunPlan, device_plan_fields

    params = load_device(REPO_ROOT / "data" / "devices" / "munin.toml")
    ctl, safety = SESSIONS[kind]
    plan = RunPlan(protocol="osc", name=f"unstable-{kind}", device=DevicePlan(**device_plan_fields(params), profile="realistic", seed=1),
                   controller=AdmittancePlan(**ctl, p_ref=(0.0, 0.0, 0.0)), duration_s=1.0, safety=dict(safety))
    used = []
    attach = OscillationWatch._attach_compiled

    def spy(self):
        attach(self)
        used.append(self._kw is not None)

    monkeypatch.setattr(OscillationWatch, "_attach_compiled", spy)

    def run():
        _p, observer, friction = Stores(tmp_path).for_plan(plan)
        out = run_in_memory(plan, params, observer, friction)
        return out, pa.concat_tables(out["parts"])

    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    ra, ta = run()
    monkeypatch.setenv("MUNIN_NO_JIT", "1")
    rb, tb = run()
    monkeypatch.delenv("MUNIN_NO_JIT", raising=False)
    assert used == [True, False]
    print(f"\n{kind}: {rb['n_samples']} ticks: {rb['detail']}")
    assert rb["end_reason"] == "oscillation" and PHRASE[kind] in rb["detail"], rb["detail"]
    assert (ra["end_reason"], ra["detail"], ra["n_samples"], ra["exit_code"]) == (rb["end_reason"], rb["detail"], rb["n_samples"],
                                                                                rb["exit_code"])
    assert rb["n_samples"] < 1000
    assert ta.column_names == tb.column_names
    for c in ta.column_names:
        if c == "host_unix_s":
            continue
        x, y = ta[c].to_numpy(), tb[c].to_numpy()
        if x.dtype.kind == "f":
            assert np.array_equal(x.view(np.int64), y.view(np.int64)), c
        else:
            assert np.array_equal(x, y), c
