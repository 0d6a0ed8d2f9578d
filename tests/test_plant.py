"""The MJX plant against MuJoCo's C engine, and model loading errors."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from drsmc_jax.nominal import make_nominal, perturbed_model
from drsmc_jax.plant import PAPER_RATED_TORQUE, PlantState, physics_step
from tests import refs
from tests.refs import c_physics_step, friction_torque

STEPS = 1000  # 1 s at 1 kHz


def _torques(arm, rng):
    t = np.arange(STEPS)[:, None] * arm.dt
    f = rng.uniform(0.5, 3.0, arm.nj)
    return 0.3 * arm.rated_torque * np.sin(2 * np.pi * f * t + rng.uniform(0, 6, arm.nj))


def _mjx_traj(arm, q0, taus):
    def body(s, tau):
        s = physics_step(arm, s, tau)
        return s, (s.qpos, s.qvel)
    _, (q, dq) = jax.jit(lambda s, u: jax.lax.scan(body, s, u))(PlantState(q0, jnp.zeros_like(q0)), taus)
    return np.asarray(q), np.asarray(dq)


def _c_traj(arm, q0, taus):
    d = mujoco.MjData(arm.mj_model)
    d.qpos[:] = q0
    qs, dqs = [], []
    for tau in taus:
        c_physics_step(arm, d, tau)
        qs.append(d.qpos.copy())
        dqs.append(d.qvel.copy())
    return np.array(qs), np.array(dqs)


@pytest.mark.parametrize("friction,substeps", [("smooth", 1), ("sign", 2)])
def test_mjx_matches_mujoco_c_trajectory(friction, substeps, rng):
    arm = refs.load_arm(friction=friction, n_substeps=substeps)
    q0 = rng.uniform(-1, 1, arm.nj)
    taus = _torques(arm, rng)
    q, dq = _mjx_traj(arm, jnp.asarray(q0), jnp.asarray(taus))
    qc, dqc = _c_traj(arm, q0, taus)
    assert np.abs(q).max() > 0.2  # the arm really moved
    # float64 on both sides: only round-off separates them over 1 s
    np.testing.assert_allclose(q, qc, atol=1e-8, rtol=0)
    np.testing.assert_allclose(dq, dqc, atol=1e-6, rtol=0)


def test_mass_matrix_and_bias_match_c(arm, rng):
    nom = make_nominal(arm)
    qs = rng.uniform(-np.pi, np.pi, (8, arm.nj))
    dqs = rng.uniform(-2, 2, (8, arm.nj))
    D, h = jax.jit(jax.vmap(nom.dynamics))(qs, dqs)
    D2 = jax.jit(jax.vmap(nom.mass_matrix))(qs)
    d = mujoco.MjData(arm.mj_model)
    for i in range(len(qs)):
        d.qpos[:], d.qvel[:] = qs[i], dqs[i]
        mujoco.mj_forward(arm.mj_model, d)
        M = np.zeros((arm.nj, arm.nj))
        mujoco.mj_fullM(arm.mj_model, d, M)
        np.testing.assert_allclose(D[i], M, atol=1e-10)
        np.testing.assert_allclose(D2[i], M, atol=1e-10)
        np.testing.assert_allclose(h[i], d.qfrc_bias, atol=1e-10)
        assert np.all(np.linalg.eigvalsh(M) > 0)


def test_perturbed_model_changes_dynamics(arm, rng):
    from mujoco import mjx
    heavy = perturbed_model(arm, mass_scale=1.1, inertia_scale=1.1, payload=1.0)
    nom, nom_h = make_nominal(arm), make_nominal(arm, mjx.put_model(heavy))
    q = jnp.asarray(rng.uniform(-1, 1, arm.nj))
    D, g = nom.dynamics(q, jnp.zeros(arm.nj))
    Dh, gh = nom_h.dynamics(q, jnp.zeros(arm.nj))
    assert np.all(np.diag(Dh) >= np.diag(D) - 1e-12)
    assert abs(float(gh[1])) > abs(float(g[1]))  # heavier links: more gravity torque at the shoulder
    assert arm.mj_model.body_mass[-1] != heavy.body_mass[-1]  # the arm's own model is untouched


def test_friction_matches_eq28(arm, rng):
    v = rng.uniform(-1, 1, (16, arm.nj))
    v[0, :] = 0.0
    ref_sign = arm.fc1 * np.sign(v) + arm.fc2 * v
    ref_smooth = arm.fc1 * np.tanh(v / 1e-3) + arm.fc2 * v
    fs = jax.jit(jax.vmap(lambda x: friction_torque("sign", arm.fc1, arm.fc2, x)))(v)
    fm = jax.jit(jax.vmap(lambda x: friction_torque("smooth", arm.fc1, arm.fc2, x, 1e-3)))(v)
    np.testing.assert_allclose(fs, ref_sign, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(fm, ref_smooth, rtol=1e-13, atol=1e-13)
    # the smooth sgn converges to the exact one away from zero as v_eps -> 0
    big = np.abs(v) > 1e-2
    for eps in (1e-3, 1e-5):
        f = friction_torque("smooth", arm.fc1, arm.fc2, v, eps)
        assert np.abs(np.asarray(f) - ref_sign)[big].max() < 10 * np.exp(-2 * 1e-2 / eps) * arm.fc1.max() + 1e-12
    # gradient through the smooth mode: d/dv = fc1/eps sech^2 + fc2
    g = jax.grad(lambda x: friction_torque("smooth", arm.fc1, arm.fc2, x, 1e-2).sum())(jnp.asarray(v[3]))
    np.testing.assert_allclose(g, arm.fc1 / 1e-2 * (1 - np.tanh(v[3] / 1e-2) ** 2) + arm.fc2, rtol=1e-10)


def test_smooth_friction_holds_the_arm_still(rng):
    """Static friction larger than the applied torque: the joint must (nearly) stick."""
    arm = refs.load_arm(friction="smooth")
    q0 = jnp.zeros(arm.nj)
    tau = jnp.asarray(0.5 * arm.fc1)  # below Coulomb level, upright arm: ~no gravity
    taus = jnp.broadcast_to(tau, (STEPS, arm.nj))
    q, dq = _mjx_traj(arm, q0, taus)
    # creep velocity is bounded by the smoothing scale v_eps * atanh(0.5)
    assert np.abs(dq[-100:]).max() < 2 * arm.v_eps


def test_rated_torques_and_default_model():
    arm = refs.load_arm()
    assert arm.nj == 6
    np.testing.assert_allclose(arm.rated_torque, PAPER_RATED_TORQUE)
    assert arm.mj_model.opt.timestep == pytest.approx(0.001)
    assert refs.load_arm(n_substeps=4).mj_model.opt.timestep == pytest.approx(0.00025)


def test_bad_model_path_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="arm model not found: '.*nope.xml'"):
        refs.load_arm(tmp_path / "nope.xml")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    with pytest.raises(ValueError, match="could not load arm model '.*bad.xml'"):
        refs.load_arm(bad)


def test_user_mjcf_and_joint_count_mismatch(tmp_path):
    two = tmp_path / "two.xml"
    two.write_text("""<mujoco><worldbody>
      <body><joint name="a" axis="0 0 1"/><geom type="capsule" size="0.05" fromto="0 0 0 0.3 0 0" mass="1"/>
        <body pos="0.3 0 0"><joint name="b" axis="0 1 0"/><geom type="capsule" size="0.05" fromto="0 0 0 0.3 0 0" mass="1"/></body>
      </body></worldbody></mujoco>""")
    arm = refs.load_arm(two, fc1=0.1, fc2=0.2, rated_torque=5.0)
    assert arm.joint_names == ("a", "b") and arm.nj == 2
    with pytest.raises(ValueError, match="has 2 joints but 6 were expected"):
        refs.load_arm(two, fc1=0.1, fc2=0.2, n_joints=6)
    with pytest.raises(ValueError, match="fc1 has 6 values but the arm has 2 joints"):
        refs.load_arm(two)
