"""The batched closed loop: end to end against MuJoCo C + a NumPy PID, divergence isolation."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import signals
from drsmc_jax.controllers import base as cbase
from drsmc_jax.loop import ALL_FIELDS, Scenario, SensorConfig, make_rollout, stack_scenarios
from tests.refs import c_physics_step, square_reference
from tests.test_pid import np_pid

T = 300


@pytest.fixture(scope="module")
def batched(arm, pid):
    run = make_rollout(arm, pid, T, sensor=SensorConfig(noise_std_deg=0.0, delay_steps=1))
    return jax.jit(jax.vmap(run))


def _scenario(arm, q0, amp=15.0, tq=0.0, seed=0):
    ref = square_reference(arm.nj, amp_deg=amp, period=2.0)
    ref = ref._replace(offset=ref.offset + q0)
    dist = signals.make_disturbance(arm.nj, tq=tq * arm.rated_torque, freq=4.0, t1=0.1, const=0.0)
    return Scenario(ref, dist, jax.random.PRNGKey(seed), jnp.asarray(q0))


def _stack_params(ps):
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)


def test_closed_loop_matches_c_engine_with_numpy_pid(arm, pid, pid_gains, batched, cfg):
    q0 = np.deg2rad(np.asarray(cfg["arm"]["q0_deg"]))
    sc = _scenario(arm, q0, tq=0.1)
    tr = batched(_stack_params([pid_gains]), stack_scenarios([sc]))
    # reference: C engine, NumPy PID fed the 1-step-delayed angle, Eq. 29 disturbance
    d = mujoco.MjData(arm.mj_model)
    d.qpos[:] = q0
    qs = []
    gains = [np.asarray(g) for g in jax.tree_util.tree_leaves(pid_gains)]  # kp, ki, kd, tf
    q_prev = q0.copy()
    e_seq = []
    tau_ref = []
    for k in range(T):
        t = k * arm.dt
        q_meas = q_prev
        qd = np.asarray(signals.reference_value(sc.ref, t))
        e_seq.append(qd - q_meas)
        u = np_pid(*gains, arm.rated_torque, np.array(e_seq), arm.dt)[-1]
        dist = np.asarray(signals.disturbance_value(sc.dist, t))
        qs.append(d.qpos.copy())
        tau_ref.append(u)
        q_prev = d.qpos.copy()
        c_physics_step(arm, d, u + dist)
    np.testing.assert_allclose(np.asarray(tr.tau[0]), np.array(tau_ref), atol=1e-6)
    np.testing.assert_allclose(np.asarray(tr.q[0]), np.array(qs), atol=1e-8)
    assert np.abs(np.array(qs)[-1] - q0).max() > 0.1  # it tracked the step


def test_records_and_divergence_is_isolated(arm, pid, pid_gains, batched, cfg):
    q0 = np.deg2rad(np.asarray(cfg["arm"]["q0_deg"]))
    bad = cbase.replace(pid_gains, kp=pid_gains.law.kp * jnp.nan)  # a NaN gain: non-finite command
    params = _stack_params([pid_gains, bad, pid_gains])
    scs = stack_scenarios([_scenario(arm, q0), _scenario(arm, q0), _scenario(arm, q0, amp=-12.0)])
    tr = batched(params, scs)
    np.testing.assert_array_equal(np.asarray(tr.diverged), [False, True, False])
    for f in ALL_FIELDS[:-1]:
        assert getattr(tr, f).shape == (3, T, arm.nj), f
    assert set(tr.aux) == {"integral", "d_filt", "ref", "dref"}
    # PID's own reference is q_d itself (Eq. 15's e1 is then the raw error at the sensor)
    np.testing.assert_array_equal(np.asarray(tr.q_law), np.asarray(tr.q_ref))
    good = np.asarray(tr.q)[[0, 2]]
    assert np.all(np.isfinite(good)) and np.all(np.isfinite(np.asarray(tr.q)[1]))
    # the good elements are what they are alone
    solo = batched(_stack_params([pid_gains, pid_gains]), stack_scenarios([_scenario(arm, q0), _scenario(arm, q0, amp=-12.0)]))
    np.testing.assert_allclose(good, np.asarray(solo.q), atol=1e-12)
    # measured = true angle one step late (noise off)
    np.testing.assert_allclose(np.asarray(tr.q_meas[0, 1:]), np.asarray(tr.q[0, :-1]), atol=0)


def test_noise_seed_and_float32(arm, pid, pid_gains, cfg):
    q0 = np.deg2rad(np.asarray(cfg["arm"]["q0_deg"]))
    run = jax.jit(jax.vmap(make_rollout(arm, pid, 50, sensor=cfglib.sensor_from_config(cfg), record=("q", "q_meas")), in_axes=(None, 0)))
    scs = stack_scenarios([_scenario(arm, q0, seed=s) for s in (0, 0, 1)])
    tr = run(pid_gains, scs)
    n = np.asarray(tr.q_meas[:, 1:] - tr.q[:, :-1])
    np.testing.assert_array_equal(n[0], n[1])
    assert not np.allclose(n[0], n[2])
    np.testing.assert_allclose(n.std(), np.deg2rad(0.001), rtol=0.15)
    assert tr.tau is None
