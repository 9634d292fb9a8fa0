"""Run-to-run variation of the simulated Munin (docs/simulator.md, "Run-to-run variation"):
the seed drives four documented sources on ``realistic`` and ``cable-replaced`` (encoder
origin, current-amplifier noise, friction levels, start pose), ``ideal`` does not depend on it.

- the same seed gives bit-identical samples, different seeds differ (through open_sim_device);
- ``ideal`` is the same for every seed and the same as the plant without draws (seed=None),
  and a profile with every magnitude at 0 is the same as the nominal plant whatever the seed;
- each source's statistics over many seeds match the documented magnitude within sampling
  error, and each acts in the physics the way the docs say;
- the draw order is the documented one; the seed reaches the plant through the engine.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from munin_cli.device.sim_device import SimDevice, open_sim_device
from munin_cli.errors import InputError
from munin_cli.model.kinematics import ik
from munin_cli.sim.environment import Environment, Spring
from munin_cli.sim.plant import NOISE_BLOCK, SimulatedMunin
from munin_cli.sim.profiles import RunVariation, load_profile

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "simulator.md"
N_SEEDS = 1000

#: the shipped magnitudes, as docs/simulator.md states them
DOCUMENTED = {
    "encoder_phase_counts": 1.0,
    "current_noise_A": 0.003,
    "friction_spread": 0.005,
    "start_pose_std": (0.002, 0.0002, 0.0002),
    "start_joint_std_rad": 0.002,
}


@pytest.fixture(scope="module")
def real(munin_device):
    return load_profile(munin_device, "realistic")


def _loop(params, profile, seed, *, decoupled=False, n=600):
    """A simple closed loop through the device interface: a joint PD (on the measured angles)
    to a slowly moving reference, coupled with a spring or decoupled. Returns one row per tick:
    time, counts, measured angles, applied currents, truth."""
    if decoupled:
        q0 = ik(params.geometry, (0.0, 0.0, 0.0))
        dev = open_sim_device(params, profile, decoupled=True, q0=q0, seed=seed)
    else:
        env = Environment([Spring(59.0, (0.005, -0.004))])
        dev = open_sim_device(params, profile, p0=(0.05, 0.01, -0.01), environment=env, seed=seed)
    dev.enable()
    s = dev.read()
    qs = s.q_rad.copy()
    prev = qs.copy()
    ik_amp = 1.0 / dev.torque_per_amp
    rows = []
    for k in range(n):
        s = dev.read()
        ref = qs + 0.03 * np.sin(2 * math.pi * 0.8 * s.t_s + np.arange(4))
        cur = (3.0 * (ref - s.q_rad) - 0.03 * (s.q_rad - prev) / dev.sample_time_s) * ik_amp
        prev = s.q_rad
        res = dev.command(cur)
        rows.append(np.concatenate([[s.t_s], s.counts, s.q_rad, res.applied_A, s.truth.values]))
    dev.close()
    return np.array(rows)


# ----------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("decoupled", [False, True])
@pytest.mark.parametrize("profile", ["realistic", "cable-replaced"])
def test_same_seed_same_run_other_seed_other_run(munin_device, profile, decoupled):
    a = _loop(munin_device, profile, 5, decoupled=decoupled)
    b = _loop(munin_device, profile, 5, decoupled=decoupled)
    c = _loop(munin_device, profile, 6, decoupled=decoupled)
    assert a.tobytes() == b.tobytes()
    assert a.shape == c.shape and a.tobytes() != c.tobytes()
    # they differ in what the controller sees (counts) and in the truth, from the start
    assert np.any(a[:, 1:5] != c[:, 1:5])
    truth = slice(13, None)
    assert np.any(a[0, truth][~np.isnan(a[0, truth])] != c[0, truth][~np.isnan(c[0, truth])])


@pytest.mark.parametrize("decoupled", [False, True])
def test_ideal_does_not_depend_on_the_seed_and_is_the_nominal_plant(munin_device, decoupled):
    runs = [_loop(munin_device, "ideal", s, decoupled=decoupled) for s in (0, 7, 123456)]
    assert runs[0].tobytes() == runs[1].tobytes() == runs[2].tobytes()
    ideal = load_profile(munin_device, "ideal")
    assert not ideal.has_variation
    dev = open_sim_device(munin_device, "ideal", seed=7)
    assert dev.plant.variation == RunVariation.nominal() and "variation" not in dev.description



def test_no_seed_is_the_nominal_device(munin_device, real):
    """Randomness only through an explicit seed: open_sim_device without one draws nothing
    (and records no seed), with one it records the seed and the draws."""
    dev = open_sim_device(munin_device, "realistic", p0=(0.0, 0.01, 0.0))
    assert dev.plant.seed is None and dev.plant.variation == RunVariation.nominal()
    assert "seed" not in dev.description and "variation" not in dev.description
    np.testing.assert_array_equal(dev.plant.p_true, (0.0, 0.01, 0.0))
    dev = open_sim_device(munin_device, "realistic", p0=(0.0, 0.01, 0.0), seed=0)
    assert dev.description["seed"] == 0 and dev.description["variation"] == dev.plant.variation.to_dict(False)
    assert dev.plant.variation != RunVariation.nominal()


def test_zero_magnitudes_are_the_nominal_plant_for_any_seed(munin_device, real):
    """The draw machinery itself changes nothing: realistic with every magnitude at 0 and a
    seed runs exactly as the plant without draws (seed=None), which is the simulator as it was
    before the variation existed (tests/test_known_answers.py checks that one against the
    device file's raw numbers)."""
    nominal = real.nominal()
    assert not nominal.has_variation and real.has_variation
    env = Environment([Spring(59.0, (0.0, 0.0))])

    def run(seed):
        plant = SimulatedMunin(munin_device, nominal, environment=env, p0=(0.05, 0.01, 0.0), seed=seed)
        out = []
        for k in range(400):
            plant.step((0.02 * math.sin(0.01 * k), 0.0, -0.015, 0.01))
            out.append(np.concatenate([plant.p_true, plant.pdot_true, plant.tau_fric_true, plant.encoder_counts()]))
        return np.array(out)

    ref = run(None)
    assert np.ptp(ref[:, 1]) > 1e-4  # it moved
    for seed in (0, 3):
        assert run(seed).tobytes() == ref.tobytes()


def test_reset_repeats_the_run(munin_device, real):
    plant = SimulatedMunin(munin_device, real, p0=(0.02, 0.0, 0.01), seed=11)

    def run():
        out = []
        for k in range(2 * NOISE_BLOCK + 10):  # through more than one noise block
            plant.step((0.01, -0.01, 0.005, 0.0))
            out.append(np.concatenate([plant.p_true, plant.current_noise_A, plant.encoder_counts()]))
        return np.array(out)

    a = run()
    plant.reset()
    np.testing.assert_array_equal(plant.p_true, plant.start_state)
    assert run().tobytes() == a.tobytes()


def test_draw_order_is_the_documented_one(munin_device, real):
    for seed in (0, 1, 99):
        rng = np.random.default_rng(seed)
        u, zf, zp, zq = rng.random(4), rng.standard_normal(4), rng.standard_normal(3), rng.standard_normal(4)
        noise = rng.standard_normal((NOISE_BLOCK, 4))
        plant = SimulatedMunin(munin_device, real, seed=seed)
        v = plant.variation
        assert v == RunVariation.draw(real, np.random.default_rng(seed))
        np.testing.assert_array_equal(v.encoder_phase_counts, 0.5 + 1.0 * (u - 0.5))
        np.testing.assert_array_equal(v.friction_scale, 1.0 + 0.005 * zf)
        np.testing.assert_array_equal(v.start_pose_offset, np.array([0.002, 0.0002, 0.0002]) * zp)
        np.testing.assert_array_equal(v.start_joint_offset_rad, 0.002 * zq)
        k = munin_device.actuation.torque_per_amp
        for i in range(3):
            plant.step((0.0, 0.0, 0.0, 0.0))
            np.testing.assert_allclose(plant.current_noise_A, 0.003 * noise[i], rtol=1e-12, atol=0)
            assert plant.current_noise_A * k == pytest.approx(k * 0.003 * noise[i], rel=1e-15)


# ----------------------------------------------------------------------------- the documented magnitudes
def test_shipped_magnitudes_are_the_documented_ones(munin_device):
    doc = DOC.read_text(encoding="utf-8")
    assert "## Run-to-run variation" in doc
    for name in ("realistic", "cable-replaced"):
        p = load_profile(munin_device, name)
        for key, value in DOCUMENTED.items():
            assert getattr(p, key) == (tuple(value) if isinstance(value, tuple) else value), (name, key)
            assert f"`{key}`" in doc, key
    ideal = load_profile(munin_device, "ideal")
    assert (ideal.encoder_phase_counts, ideal.current_noise_A, ideal.friction_spread, ideal.start_joint_std_rad) == (0.0,) * 4
    assert ideal.start_pose_std == (0.0, 0.0, 0.0)
    # the doc's table row of each source names its magnitude
    assert re.search(r"`encoder_phase_counts` \| 1\.0 count", doc)
    assert re.search(r"`current_noise_A` \| 3 mA std", doc)
    assert re.search(r"`friction_spread` \| 0\.005 \(0\.5 %\)", doc)
    assert "2 mrad in theta, 0.2 mm in x and y; decoupled: 2 mrad per joint" in doc


@pytest.fixture(scope="module")
def many(munin_device, real):
    """The variation of N_SEEDS coupled plants and N_SEEDS decoupled plants (seeds 0..N-1)."""
    q0 = ik(munin_device.geometry, (0.0, 0.0, 0.0))
    p0 = np.array([0.05, 0.01, -0.01])
    out = {"phase": [], "scale": [], "dp": [], "dq": []}
    for seed in range(N_SEEDS):
        plant = SimulatedMunin(munin_device, real, p0=p0, seed=seed)
        v = plant.variation
        out["phase"].append(v.encoder_phase_counts)
        out["scale"].append(v.friction_scale)
        out["dp"].append(plant.p_true - p0)
        dec = SimulatedMunin(munin_device, real, decoupled=True, q0=q0, seed=seed)
        out["dq"].append(dec.q_true - q0)
        # the plant applies what it drew
        np.testing.assert_allclose(plant.p_true - p0, v.start_pose_offset, atol=1e-17)
        np.testing.assert_allclose(dec.q_true - q0, dec.variation.start_joint_offset_rad, atol=1e-15)
    return {k: np.array(v) for k, v in out.items()}


def test_encoder_phase_is_uniform_over_a_count(many):
    ph = many["phase"].ravel()
    assert ph.min() >= 0.0 and ph.max() < 1.0
    ks = stats.kstest(ph, "uniform")
    assert ks.pvalue > 1e-3, ks
    # the four joints' phases are independent draws
    assert np.all(np.abs(np.corrcoef(many["phase"].T) - np.eye(4)) < 4 / math.sqrt(N_SEEDS))


def test_encoder_phase_shifts_the_quantization_grid(munin_device, real):
    """A slow sweep of every decoupled joint over many counts: counts - q k lies in
    (phase - 1, phase] and averages phase - 0.5 (the nominal plant: -0.5 .. 0.5, mean 0)."""
    for seed in (2, 3):
        plant = SimulatedMunin(munin_device, real.nominal(), decoupled=True, seed=seed)
        phased = SimulatedMunin(munin_device, replace(real.nominal(), encoder_phase_counts=1.0), decoupled=True, seed=seed)
        ph = np.array(phased.variation.encoder_phase_counts)
        assert np.all(plant.variation.encoder_phase_counts == np.full(4, 0.5))
        r_nom, r_ph = [], []
        for p in (plant, phased):
            rng = np.random.default_rng(seed)
            for q in rng.uniform(0.5, 2.5, size=(3000, 4)):
                p.set_joint_state(q)
                (r_nom if p is plant else r_ph).append(p.encoder_counts() - q * p.counts_per_rad)
        r_nom, r_ph = np.array(r_nom), np.array(r_ph)
        assert np.all(r_nom > -0.5 - 1e-9) and np.all(r_nom <= 0.5 + 1e-9)
        assert np.all(r_ph > ph - 1 - 1e-9) and np.all(r_ph <= ph + 1e-9)
        assert np.allclose(r_ph.mean(axis=0), ph - 0.5, atol=4 * 0.29 / math.sqrt(3000))
        assert np.allclose(r_nom.mean(axis=0), 0.0, atol=4 * 0.29 / math.sqrt(3000))


def test_friction_factors_spread_as_documented(many, munin_device, real):
    s = many["scale"]
    z = (s - 1.0) / DOCUMENTED["friction_spread"]
    n = z.size
    # std within sampling error (std of a sample std ~ sigma / sqrt(2 n)), mean ~ 0
    assert abs(z.std(ddof=1) - 1.0) < 4 / math.sqrt(2 * n)
    assert abs(z.mean()) < 4 / math.sqrt(n)
    assert stats.normaltest(z.ravel()).pvalue > 1e-3
    # per joint, both directions and Coulomb and static levels scaled by the same factor
    plant = SimulatedMunin(munin_device, real, seed=4)
    f = np.array(plant.variation.friction_scale)
    rp = plant.run_profile
    np.testing.assert_allclose(rp.coulomb_pos_Nm, np.array(real.coulomb_pos_Nm) * f, rtol=1e-15)
    np.testing.assert_allclose(rp.coulomb_neg_Nm, np.array(real.coulomb_neg_Nm) * f, rtol=1e-15)
    np.testing.assert_allclose(rp.static_pos_Nm, np.array(real.static_pos_Nm) * f, rtol=1e-14)
    assert rp.viscous_Nms_rad == real.viscous_Nms_rad and rp.stribeck_ratio == real.stribeck_ratio


def test_the_plant_holds_at_its_own_friction_level(munin_device, real):
    """Decoupled stiction at the run's break-away level, not the nominal one: a seed whose
    factor on joint 1 is far from 1 holds just below the scaled level and slides just above."""
    seed = next(s for s in range(200) if abs(RunVariation.draw(real, np.random.default_rng(s)).friction_scale[0] - 1.0) > 0.008)
    prof = replace(real, current_noise_A=0.0)  # no noise torque on top of the test torque
    f = RunVariation.draw(prof, np.random.default_rng(seed)).friction_scale[0]
    static = real.static_pos_Nm[0] * f
    for factor, moves in ((0.999, False), (1.001, True)):
        plant = SimulatedMunin(munin_device, prof, decoupled=True, seed=seed)
        q0 = plant.q_true.copy()
        for _ in range(200):
            plant.step((factor * static, 0.0, 0.0, 0.0))
        assert (plant.q_true[0] > q0[0]) == moves, (seed, f, factor)
    # the nominal level lies between the two on the other side: the seed changed the outcome
    nominal_plant = SimulatedMunin(munin_device, prof.nominal(), decoupled=True)
    q0 = nominal_plant.q_true.copy()
    tau = (0.999 * static if f < 1 else 1.001 * static)
    for _ in range(200):
        nominal_plant.step((tau, 0.0, 0.0, 0.0))
    assert (nominal_plant.q_true[0] > q0[0]) == (f > 1)


def test_start_jitter_as_documented(many):
    n = N_SEEDS
    for key, data in (("start_pose_std", many["dp"]), ("start_joint_std_rad", many["dq"])):
        std = np.broadcast_to(np.asarray(DOCUMENTED[key]), data.shape[1:])
        z = data / std
        assert np.all(np.abs(z.std(axis=0, ddof=1) - 1.0) < 4 / math.sqrt(2 * n)), (key, z.std(axis=0))
        assert np.all(np.abs(z.mean(axis=0)) < 4 / math.sqrt(n)), key


def test_current_noise_as_documented_and_only_while_enabled(munin_device):
    """Ideal plus the amplifier noise alone, decoupled (no friction): the noise current has
    the documented std per motor, no mean, no correlation between motors or periods; it enters
    the joint's equation of motion as torque_per_amp * noise; a disabled drive carries none,
    and the logged applied currents never include it."""
    prof = replace(load_profile(munin_device, "ideal"), current_noise_A=DOCUMENTED["current_noise_A"])
    q0 = ik(munin_device.geometry, (0.0, 0.0, 0.0))
    plant = SimulatedMunin(munin_device, prof, decoupled=True, q0=q0, seed=8, decoupled_range_rad=50.0)
    dev = SimDevice(munin_device, plant, decoupled=True)
    assert not plant.amplifier_enabled  # the adapter starts with the drive off
    # disabled: no noise current, the joints stay exactly where they are
    for _ in range(50):
        dev.command([0.0, 0.0, 0.0, 0.0])
        assert np.all(plant.current_noise_A == 0.0)
    np.testing.assert_array_equal(plant.q_true, q0)
    dev.enable()
    n = 20000
    k = munin_device.actuation.torque_per_amp
    h = plant.substep_s
    noise = np.empty((n, 4))
    dv_err = 0.0
    for i in range(n):
        qd = plant.qdot_true
        res = dev.command([0.0, 0.0, 0.0, 0.0])
        noise[i] = plant.current_noise_A
        assert np.all(res.applied_A == 0.0)  # the logged current is the set point
        dv = (plant.qdot_true - qd) * np.array(plant.K1) / h
        dv_err = max(dv_err, float(np.max(np.abs(dv - k * noise[i]))))
    assert dv_err < 1e-12  # K1 dqdot / h = torque_per_amp * noise, each period
    sigma = DOCUMENTED["current_noise_A"]
    assert np.all(np.abs(noise.std(axis=0, ddof=1) / sigma - 1.0) < 4 / math.sqrt(2 * n)), noise.std(axis=0)
    assert np.all(np.abs(noise.mean(axis=0)) < 4 * sigma / math.sqrt(n))
    assert np.all(np.abs(np.corrcoef(noise.T) - np.eye(4)) < 4 / math.sqrt(n))
    lag1 = [np.corrcoef(noise[1:, j], noise[:-1, j])[0, 1] for j in range(4)]
    assert np.all(np.abs(lag1) < 4 / math.sqrt(n))
    assert stats.normaltest(noise[:, 0] / sigma).pvalue > 1e-3


def test_noise_belongs_to_the_period_not_to_the_enable_history(munin_device, real):
    """The noise row of control period k is the same whether the drive was enabled at 0 or
    later (rows are used up while disabled)."""
    def noise_at(enable_at, ticks=1500):
        dev = open_sim_device(munin_device, "realistic", p0=(0.0, 0.0, 0.0), seed=21)
        out = []
        for t in range(ticks):
            if t == enable_at:
                dev.enable()
            dev.command([0.0, 0.0, 0.0, 0.0])
            out.append(dev.plant.current_noise_A)
        return np.array(out)

    a, b = noise_at(0), noise_at(1100)
    assert np.all(b[:1100] == 0.0) and np.all(a[:1100] != 0.0)
    np.testing.assert_array_equal(a[1100:], b[1100:])


# ----------------------------------------------------------------------------- plumbing
def test_profile_keys_are_checked(munin_device):
    base = dict(munin_device.extra["profiles"])

    def load(**kw):
        return load_profile(replace(munin_device, extra={**munin_device.extra, "profiles": {**base, "realistic": {**base["realistic"], **kw}}}), "realistic")

    for kw, pattern in (
        ({"encoder_phase_counts": 1.5}, r"profiles\.realistic\.encoder_phase_counts'.*<= 1"),
        ({"current_noise_A": -0.001}, r"profiles\.realistic\.current_noise_A'.*>= 0"),
        ({"friction_spread": "2%"}, r"profiles\.realistic\.friction_spread'.*finite number"),
        ({"start_pose_std": [0.002, 0.0002]}, r"profiles\.realistic\.start_pose_std'.*list of 3"),
        ({"start_pose_std": [0.002, 0.0002, -1.0]}, r"profiles\.realistic\.start_pose_std'.*>= 0"),
        ({"start_joint_std_rad": 1.0}, r"profiles\.realistic\.start_joint_std_rad'.*<= 0\.1"),
    ):
        with pytest.raises(InputError, match=pattern):
            load(**kw)
    assert load(friction_spread=0.0, encoder_phase_counts=0.0).friction_spread == 0.0
    # cable-replaced inherits the variation from its base
    assert load_profile(munin_device, "cable-replaced").current_noise_A == load_profile(munin_device, "realistic").current_noise_A
    with pytest.raises(InputError, match="seed"):
        open_sim_device(munin_device, "realistic", seed=-1)
    with pytest.raises(InputError, match="seed"):
        SimulatedMunin(munin_device, load_profile(munin_device, "ideal"), seed=1.5)


def test_the_seed_reaches_the_plant_through_the_engine_and_the_log(munin_device, tmp_path):
    from munin_cli.engine import execute, open_device
    from munin_cli.plan import ConstantPlan, DevicePlan, RunPlan, device_plan_fields

    def plan(profile, seed):
        dev = DevicePlan(**device_plan_fields(munin_device), profile=profile, seed=seed, start_pose=(0.0, 0.01, 0.0))
        return RunPlan(protocol="simulate", name=f"var-{profile}-{seed}", device=dev, controller=ConstantPlan((0.2, -0.1, 0.0, 0.1)), duration_s=0.05)

    devs = {s: open_device(plan("realistic", s), munin_device, tmp_path)[0] for s in (1, 2)}
    assert devs[1].plant.seed == 1 and devs[2].plant.seed == 2
    assert devs[1].plant.variation != devs[2].plant.variation
    ideal = [open_device(plan("ideal", s), munin_device, tmp_path)[0].plant.variation for s in (1, 2)]
    assert ideal[0] == ideal[1] == RunVariation.nominal()
    res = execute([plan("realistic", 3)], tmp_path)
    meta = tomllib.loads((Path(res[0].run_dir) / "run.toml").read_text(encoding="utf-8"))
    v = meta["sim"]["variation"]
    expect = SimulatedMunin(munin_device, load_profile(munin_device, "realistic"), p0=(0.0, 0.01, 0.0), seed=3).variation
    assert v["friction_scale"] == list(expect.friction_scale)
    assert v["encoder_phase_counts"] == list(expect.encoder_phase_counts)
    assert v["start_pose_offset"] == list(expect.start_pose_offset)
    assert v["current_noise_A"] == 0.003
