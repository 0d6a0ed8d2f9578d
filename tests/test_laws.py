"""LADRC, SMC and DRSMC update sequences against NumPy loops (MuJoCo C for D, C0 dq + G0)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import controllers
from drsmc_jax.controllers.base import Obs
from tests import refs

T = 250


@pytest.mark.parametrize("name", ["ladrc", "smc", "drsmc"])
def test_law_matches_numpy(name, arm, cfg, rng):
    ctrl = controllers.make(name, arm)
    from drsmc_jax.config import gains_table
    base = {k: np.broadcast_to(np.asarray(v, float), (arm.nj,)).copy() for k, v in gains_table(cfg, name, arm).items()}
    sets = []
    for b in range(2):
        p = {k: v * (rng.uniform(0.7, 1.3, arm.nj) if k not in ("h0",) else 1.0) for k, v in base.items()}
        if name == "drsmc":
            p["phi"][0] = 0.0  # exact sgn on one joint
            p["f_l"] = 0.3 * p["f_u"]
            p["t0"] = np.full(arm.nj, 0.1)
        sets.append(p)
    params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[controllers.params_from_dict(ctrl, p, arm.nj) for p in sets])
    q0 = np.deg2rad(np.asarray(cfg["arm"]["q0_deg"]))
    y = q0 + np.cumsum(rng.normal(size=(T, arm.nj)) * 2e-3, 0) * np.linspace(0, 1, T)[:, None]
    qd = q0 + np.where(np.arange(T)[:, None] >= 10, np.deg2rad(12.0), 0.0)

    def run(p):
        def body(s, x):
            k, yk, qdk = x
            u, s, _ = ctrl.update(p, s, Obs(k * arm.dt, k, yk, qdk))
            return s, u
        return jax.lax.scan(body, ctrl.init(p, jnp.asarray(y[0])), (jnp.arange(T), y, qd))[1]

    got = np.asarray(jax.jit(jax.vmap(run))(params))
    dyn = refs.MjDyn(arm.mj_model)
    for b, p in enumerate(sets):
        want = refs.law_run(name, p, y, qd, arm.dt, arm.rated_torque, dyn, arm.fc1, arm.fc2)
        np.testing.assert_allclose(got[b], want, rtol=1e-8, atol=1e-8)
        assert np.abs(want).max() > 1.0  # the law really acted


@pytest.mark.parametrize("name,field,value,match", [
    ("drsmc", "beta3", 1e9, r"unstable ESO on joint\(s\) \[1, 2, 3, 4, 5, 6\]"),
    ("ladrc", "b0", 0.0, "'b0' must be > 0"),
    ("smc", "c1", -1.0, "'c1' must be > 0"),
    ("drsmc", "f_l", 5.0, "need f_u >= f_l"),
    ("ladrc", "h0", 1e-4, "TD 'h0' must be >= the control period"),
])
def test_bad_gains_are_named(name, field, value, match, arm, cfg):
    ctrl = controllers.make(name, arm)
    from drsmc_jax.config import gains_table
    g = gains_table(cfg, name, arm); g[field] = value
    with pytest.raises(ValueError, match=match):
        controllers.params_from_dict(ctrl, g, arm.nj)


def test_switch_modes_and_smooth_surrogate():
    from drsmc_jax.controllers.common import switch
    s = jnp.linspace(-1, 1, 201)
    np.testing.assert_array_equal(switch(s, 0.0), np.sign(s))
    np.testing.assert_allclose(switch(s, 0.1), np.clip(s / 0.1, -1, 1))
    far = np.abs(s) > 0.05
    errs = [np.abs(np.asarray(switch(s, phi, "tanh")) - np.sign(s))[far].max() for phi in (0.05, 0.01, 0.002)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-6
    g = jax.grad(lambda x: switch(x, 0.2, "tanh"))(0.1)
    np.testing.assert_allclose(g, (1 - np.tanh(0.5) ** 2) / 0.2, rtol=1e-12)


@pytest.mark.parametrize("name", ["ladrc", "smc", "drsmc"])
def test_reference_feedforward_and_friction_feedforward(name, arm, cfg):
    """With Obs.ref_ff the law tracks q_d and its analytic derivatives, not the TD's; tau_fw
    is Eq. 28 at that reference velocity and kf = 0 turns it off."""
    from drsmc_jax.config import gains_table
    from drsmc_jax.controllers.common import FF_V_EPS
    ctrl = controllers.make(name, arm)
    g = gains_table(cfg, name, arm)
    p1 = controllers.params_from_dict(ctrl, g, arm.nj)
    p0 = controllers.params_from_dict(ctrl, {**g, "kf": 0.0}, arm.nj)
    q0 = jnp.asarray(np.deg2rad(np.asarray(cfg["arm"]["q0_deg"])))
    qd, dqd, ddqd = q0 + 0.1, jnp.full(arm.nj, 0.5), jnp.full(arm.nj, -2.0)
    for ff in (0.0, 1.0):
        obs = Obs(0.0, 0, q0, qd, dqd, ddqd, jnp.full(arm.nj, ff))
        u1, _, aux1 = ctrl.update(p1, ctrl.init(p1, q0), obs)
        u0, _, aux0 = ctrl.update(p0, ctrl.init(p0, q0), obs)
        want_ref = qd if ff else aux1["q1"]
        np.testing.assert_allclose(aux1["ref"], want_ref, atol=0)
        np.testing.assert_allclose(aux1["dref"], dqd if ff else aux1["q2"], atol=0)
        fw = np.asarray(arm.fc1) * np.tanh(np.asarray(aux1["dref"]) / FF_V_EPS) + np.asarray(arm.fc2) * np.asarray(aux1["dref"])
        np.testing.assert_allclose(aux1["tau_fw"], fw, rtol=1e-12)
        np.testing.assert_allclose(aux0["tau_fw"], 0.0)
        unclipped = np.abs(np.asarray(u1)) < arm.rated_torque - 1e-9
        np.testing.assert_allclose(np.asarray(u1 - u0)[unclipped], fw[unclipped], rtol=1e-9, atol=1e-9)
    assert np.abs(fw).max() > 1.0  # the feed-forward did something
