"""Serial-chain dynamics (chain.py) against MuJoCo's C engine and MJX."""
import jax
import mujoco
import numpy as np
import pytest

from drsmc_jax import chain, controllers
from drsmc_jax import config as cfglib
from drsmc_jax.loop import make_rollout
from drsmc_jax.nominal import make_nominal
from drsmc_jax.twin import twin_arm
from tests import refs


@pytest.mark.parametrize("which", ["arm", "twin"])
def test_chain_matches_mujoco_c_mass_matrix_and_bias(arm, rng, which):
    m = arm.mj_model if which == "arm" else twin_arm(arm).mj_model  # the twin: other masses, a payload
    dyn = jax.jit(jax.vmap(chain.make_dynamics(m)))
    q = rng.uniform(-3, 3, (16, m.nv))
    dq = rng.uniform(-4, 4, (16, m.nv))
    _assert_matches_c(m, q, dq, *dyn(q, dq))


def _assert_matches_c(m, q, dq, D, b):
    """D and the bias at each (q, dq) row equal MuJoCo C's qM and qfrc_bias for `m`."""
    D, b = np.asarray(D), np.asarray(b)
    d = mujoco.MjData(m)
    for i in range(len(q)):
        d.qpos[:], d.qvel[:] = q[i], dq[i]
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(D[i], M, rtol=0, atol=1e-12)
        np.testing.assert_allclose(b[i], d.qfrc_bias, rtol=0, atol=1e-11)


def test_chain_folds_jointless_bodies_like_mujoco_c(rng):
    """Joints that move several bodies (folded into one composite each), a massive base, tilted
    axes and an offset anchor: against the C engine with the model's own inertial parameters
    (folded at trace time) and with other ones passed in (`body`, computed at run time)."""
    m = mujoco.MjModel.from_xml_string(refs.JOINTLESS_MJCF)
    assert chain.supported(m) is None and m.nbody == 8 and m.nv == 3
    f = chain.make_dynamics(m)
    q, dq = rng.uniform(-3, 3, (6, m.nv)), rng.uniform(-4, 4, (6, m.nv))
    m2 = mujoco.MjModel.from_xml_string(refs.JOINTLESS_MJCF)
    m2.body_mass[:] *= rng.uniform(0.7, 1.3, m.nbody)
    m2.body_inertia[:] *= rng.uniform(0.7, 1.3, (m.nbody, 3))
    m2.body_ipos[:] += rng.uniform(-0.02, 0.02, (m.nbody, 3))
    body = (m2.body_mass.copy(), m2.body_inertia.copy(), m2.body_ipos.copy())
    _assert_matches_c(m, q, dq, *jax.jit(jax.vmap(f))(q, dq))
    _assert_matches_c(m2, q, dq, *jax.jit(jax.vmap(f, in_axes=(0, 0, None)))(q, dq, body))


def test_chain_derivatives_match_mjx(arm, rng):
    f_c = make_nominal(arm, method="chain").dynamics
    f_m = make_nominal(arm, method="mjx").dynamics
    q, dq, tq, tdq = (rng.uniform(-2, 2, arm.nj) for _ in range(4))
    _, tan_c = jax.jvp(f_c, (q, dq), (tq, tdq))
    _, tan_m = jax.jvp(f_m, (q, dq), (tq, tdq))
    for a, b in zip(tan_c, tan_m):  # dD and d(C0 dq + G0) along the same direction
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-9)
    assert np.max(np.abs(np.asarray(tan_c[1]))) > 1e-3  # the direction is not trivial


def test_drsmc_with_chain_nominal_gives_the_same_closed_loop(arm, cfg):
    sc, _ = cfglib.scenario_from_config(cfg, "square", arm)
    out = []
    for method in ("mjx", "chain"):
        c = controllers.make("drsmc", arm, nominal_method=method)
        run = jax.jit(make_rollout(arm, c, 120, sensor=cfglib.sensor_from_config(cfg), record=("q", "tau_cmd")))
        out.append(run(cfglib.default_gains(cfg, c, arm.nj, arm), sc))
    np.testing.assert_allclose(np.asarray(out[0].tau_cmd), np.asarray(out[1].tau_cmd), rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(out[0].q), np.asarray(out[1].q), rtol=0, atol=1e-12)


def test_chain_refuses_what_it_cannot_do(arm):
    tree = mujoco.MjModel.from_xml_string(refs.BRANCHED_MJCF)
    assert "serial chain" in chain.supported(tree)
    with pytest.raises(ValueError, match="serial chain"):
        chain.make_dynamics(tree)
    with pytest.raises(ValueError, match="nominal method must be one of"):
        make_nominal(arm, method="fast")
    with pytest.raises(ValueError, match="needs a mujoco.MjModel"):
        make_nominal(arm, arm.mjx_model, method="chain")
