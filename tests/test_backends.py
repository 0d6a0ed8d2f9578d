"""The fused plant step (straight-line serial-chain dynamics) against the MJX step
it replaces: every controller's closed loop, a perturbed plant, gradients and the
GA's choices. MJX itself is tested against MuJoCo C in test_plant / test_loop."""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, robust, tune
from drsmc_jax.controllers import base as cbase
from drsmc_jax.loop import make_rollout
from drsmc_jax.plant import PlantState, physics_step, resolve_backend
from tests import refs
from tests.refs import c_physics_step

CONTROLLERS = ("pid", "ladrc", "smc", "drsmc")


@pytest.fixture(scope="module")
def arms(arm):
    return {b: resolve_backend(arm, b) for b in ("mjx", "fused")}


def test_fused_step_matches_mujoco_c(arms, rng):
    a = arms["fused"]
    step = jax.jit(lambda s, u: physics_step(a, s, u))
    d = mujoco.MjData(a.mj_model)
    q0 = rng.uniform(-1, 1, a.nj)
    d.qpos[:] = q0
    s = PlantState(jnp.asarray(q0), jnp.zeros(a.nj))
    for k in range(300):
        u = 20 * np.sin(0.02 * k + np.arange(a.nj)) - 5 * np.asarray(s.qvel)
        s = step(s, jnp.asarray(u))
        c_physics_step(a, d, u)
    np.testing.assert_allclose(np.asarray(s.qpos), d.qpos, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(s.qvel), d.qvel, rtol=0, atol=1e-8)
    assert np.max(np.abs(d.qpos - q0)) > 0.1  # the arm moved


@pytest.mark.parametrize("name", CONTROLLERS)
def test_closed_loop_fused_equals_mjx_over_2s(arms, cfg, name):
    """Every law, 2 s of the Eq. 29 disturbance case (noise, delay, TD, ESO, friction
    feed-forward), float64: the two plant steps agree to 1e-8 rad."""
    sc, _ = cfglib.scenario_from_config(cfg, "disturbance", arms["mjx"])
    out = {}
    for b, a in arms.items():
        c = controllers.make(name, a)
        run = jax.jit(make_rollout(a, c, 2000, sensor=cfglib.sensor_from_config(cfg), record=("q", "tau")))
        out[b] = run(cfglib.default_gains(cfg, c, a.nj, a), sc)
    dq = np.max(np.abs(np.asarray(out["fused"].q) - np.asarray(out["mjx"].q)))
    assert dq < 1e-8, f"{name}: fused and MJX loops differ by {dq:.3g} rad"
    assert not bool(out["fused"].diverged)
    assert np.ptp(np.asarray(out["mjx"].q)[:, 1]) > 0.05  # the joints tracked the sine


def test_perturbed_plant_and_gradient_agree(arms, cfg):
    """The robustness grid's traced masses and friction reach the fused step, and
    reverse mode through it gives MJX's gradient."""
    sc, _ = cfglib.scenario_from_config(cfg, "square", arms["mjx"])
    base = robust.plant_params(arms["mjx"])
    heavy = robust.perturb(base, 1.1, 0.7)
    res = {}
    for b, a in arms.items():
        c = controllers.make("pid", a)
        p = cfglib.default_gains(cfg, c, a.nj, a)
        run = robust.make_plant_rollout(a, c, 300, sensor=cfglib.sensor_from_config(cfg), record=("q",))
        loss = lambda kp: jnp.sum(run(cbase.replace(p, kp=kp), sc, heavy).q[-1] ** 2)  # noqa: E731
        jrun = jax.jit(run)
        res[b] = (np.asarray(jrun(p, sc, heavy).q), np.asarray(jax.jit(jax.grad(loss))(p.law.kp)),
                  np.asarray(jrun(p, sc, base).q))
    np.testing.assert_allclose(res["fused"][0], res["mjx"][0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(res["fused"][1], res["mjx"][1], rtol=1e-7, atol=1e-9)
    assert np.max(np.abs(res["fused"][2] - res["fused"][0])) > 1e-4  # the perturbation mattered


def test_ga_makes_the_same_choices_on_both_backends(arms):
    from tests.test_tuning import TINY
    cfg = cfglib.load_config(overrides=TINY + ["tune.generations=3"])
    s = tune.settings_from_config(cfg)
    res = {b: tune.run_search(tune.law_stage(a, cfg, "pid", s), s, nj=a.nj, progress=False)
           for b, a in arms.items()}
    np.testing.assert_array_equal(res["fused"].genes, res["mjx"].genes)
    np.testing.assert_allclose(res["fused"].fitness, res["mjx"].fitness, rtol=1e-9)


def test_backend_choice_and_refusal(arm):
    tree = mujoco.MjModel.from_xml_string(refs.BRANCHED_MJCF)
    other = dataclasses.replace(arm, mj_model=tree)
    assert resolve_backend(other, "auto").backend == "mjx"
    with pytest.raises(ValueError, match="serial chain.*use 'mjx'"):
        resolve_backend(other, "fused")
    with pytest.raises(ValueError, match="backend must be one of"):
        resolve_backend(arm, "cuda")
    assert resolve_backend(refs.load_arm(), "auto").backend == "fused"
    with pytest.raises(cfglib.ConfigError, match="tune.backend"):
        cfglib.load_config(overrides=["tune.backend=gpu"])
