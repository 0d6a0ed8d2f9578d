"""TD (Eqs. 4-6) and ESO (Eqs. 9-14) against NumPy references; smooth surrogates; grad."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import eso, td
from tests import refs

H = 1e-3


def test_fhan_matches_eq6(rng):
    x1 = np.concatenate([rng.uniform(-1, 1, 300), rng.uniform(-1e-4, 1e-4, 300), [0.0]])
    x2 = np.concatenate([rng.uniform(-5, 5, 300), rng.uniform(-1e-2, 1e-2, 300), [0.0]])
    r = rng.uniform(1, 200, x1.size)
    h = rng.uniform(0.001, 0.02, x1.size)
    got = np.asarray(jax.jit(jax.vmap(td.fhan))(x1, x2, r, h))
    want = np.array([refs.fhan(*a) for a in zip(x1, x2, r, h)])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    # both branches (linear zone |a| <= d and saturated) occur
    assert np.any(np.abs(want) < 0.999 * r) and np.any(np.isclose(np.abs(want), r))


def test_td_cascade_matches_eq5(rng):
    T, nj = 800, 6
    qd = np.where(np.arange(T)[:, None] >= 100, rng.uniform(-0.4, 0.4, nj), 0.0) + 0.05 * np.sin(np.arange(T)[:, None] * 0.01)
    p = td.TDParams(r0=rng.uniform(10, 80, nj), h0=rng.uniform(0.001, 0.01, nj), c=rng.uniform(0.5, 1.5, nj),
                    r1=rng.uniform(500, 3000, nj), c2=rng.uniform(0.5, 1.5, nj))

    def run(p, qd):
        def body(s, x):
            s = td.td_update(p, s, x, H)
            return s, jnp.stack([s.q1, s.q2, s.q3], -1)
        return jax.lax.scan(body, td.td_init(qd[0]), qd)[1]

    P = jax.tree_util.tree_map(lambda a: jnp.stack([a, a * 1.1]), p)
    got = np.asarray(jax.jit(jax.vmap(run, in_axes=(0, None)))(P, qd))
    for b, scale in enumerate((1.0, 1.1)):
        for j in range(nj):
            want = refs.td_run(qd[:, j], p.r0[j] * scale, p.h0[j] * scale, p.c[j] * scale, p.r1[j] * scale,
                               p.c2[j] * scale, H, qd[0, j])
            np.testing.assert_allclose(got[b, :, j], want, rtol=1e-10, atol=1e-10)
    # the TD settles on a step: q1 -> q_d, q2 -> 0
    assert np.abs(got[0, -1, :, 0] - qd[-1]).max() < 0.02


def test_smooth_fhan_converges_and_grad_matches_fd(rng):
    x1 = rng.uniform(-0.05, 0.05, 200); x2 = rng.uniform(-1, 1, 200)
    r, h = 50.0, 0.01
    exact = np.asarray(td.fhan(x1, x2, r, h))
    errs = [np.abs(np.asarray(td.fhan(x1, x2, r, h, eps)) - exact).mean() for eps in (1e-1, 1e-2, 1e-3, 1e-4)]
    assert all(a > b for a, b in zip(errs, errs[1:])) and errs[-1] < 1e-3 * r
    f = lambda a: td.fhan(a[0], a[1], a[2], a[3], 0.05)
    for i in range(5):
        pt = jnp.array([x1[i], x2[i], r, h])
        g = np.asarray(jax.grad(f)(pt))
        fd = np.array([(f(pt + dv) - f(pt - dv)) / (2 * dv[k]) for k, dv in enumerate(np.eye(4) * np.array([1e-6, 1e-5, 1e-4, 1e-7]))])
        np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-4)


def test_grad_through_smooth_td_rollout_matches_fd():
    qd = jnp.where(jnp.arange(300) >= 20, 0.3, 0.0)

    def loss(r0):
        p = td.TDParams(r0, jnp.full(1, 0.01), jnp.ones(1), jnp.full(1, 2000.0), jnp.ones(1))
        def body(s, x):
            s = td.td_update(p, s, x[None], H, eps=0.05)
            return s, s.q1
        q1 = jax.lax.scan(body, td.td_init(jnp.zeros(1)), qd)[1]
        return jnp.sum((q1[:, 0] - qd) ** 2)

    r0 = jnp.array([30.0])
    g = float(jax.jit(jax.grad(loss))(r0)[0])
    fd = float((loss(r0 + 1e-3) - loss(r0 - 1e-3)) / 2e-3)
    assert g < 0  # a faster TD tracks the step better
    np.testing.assert_allclose(g, fd, rtol=1e-4)


def _eso_params(rng, nj):
    w = rng.uniform(20, 400, nj)
    p = eso.bandwidth_betas(w)
    # perturb off the bandwidth line but keep Remark 1's condition
    return eso.ESOParams(p.beta1 * rng.uniform(0.8, 1.2, nj), p.beta2 * rng.uniform(0.8, 1.2, nj),
                         p.beta3 * rng.uniform(0.8, 1.2, nj))


def test_eso_matches_numpy_zoh_and_eq9(rng):
    T, nj = 400, 6
    p = jax.tree_util.tree_map(np.asarray, _eso_params(rng, nj))
    assert np.all(np.asarray(eso.is_stable(p)))
    y = np.cumsum(rng.normal(size=(T, nj)) * 1e-3, 0)
    u = rng.normal(size=(T, nj))

    def run(p, y, u):
        def body(s, x):
            yk, uprev = x
            s = eso.eso_update(s, uprev, yk)
            return s, s.z
        uprev = jnp.concatenate([jnp.zeros((1, nj)), u[:-1]])
        return jax.lax.scan(body, eso.eso_init(p, y[0], H), (y, uprev))[1]

    got = np.asarray(jax.jit(jax.vmap(run, in_axes=(None, 0, 0)))(p, jnp.stack([y, -y]), jnp.stack([u, u])))
    for j in range(nj):
        want = refs.eso_run(p.beta1[j], p.beta2[j], p.beta3[j], H, y[:, j], u[:, j], y[0, j])
        scale = np.abs(want).max(axis=0)
        np.testing.assert_allclose(got[0, :, j] / scale, want / scale, rtol=1e-10, atol=1e-12)
    # the ZOH is Eq. 9 integrated exactly with held inputs: compare with fine Euler
    j = 0
    fine = refs.eso_euler_fine(p.beta1[j], p.beta2[j], p.beta3[j], H, y[:60, j], u[:60, j], y[0, j])
    scale = np.abs(fine).max(axis=0)
    np.testing.assert_allclose(got[0, :60, j] / scale, fine / scale, rtol=2e-3, atol=2e-3)


def test_eso_stability_checks():
    ok = eso.bandwidth_betas(np.array([50.0, 100.0]))
    eso.check(ok, "x")
    bad = eso.ESOParams(np.array([10.0, 10.0]), np.array([10.0, 10.0]), np.array([50.0, 200.0]))
    np.testing.assert_array_equal(np.asarray(eso.is_stable(bad)), [True, False])
    with pytest.raises(ValueError, match=r"unstable ESO on joint\(s\) \[2\]: need beta1, beta2, beta3 > 0 and beta1\*beta2 > beta3"):
        eso.check(bad, "drsmc")
    neg = eso.ESOParams(np.array([-1.0]), np.array([1.0]), np.array([0.1]))
    assert not bool(eso.is_stable(neg)[0])


def test_zoh_stays_stable_where_euler_diverges():
    """Bandwidth 3000 rad/s at 1 kHz: forward Euler's poles leave the unit circle, ZOH's don't."""
    p = eso.bandwidth_betas(jnp.array([3000.0]))
    phi, _ = eso.discretise(p, H)
    assert np.abs(np.linalg.eigvals(np.asarray(phi[0]))).max() < 1
    b1, b2, b3 = (float(x[0]) for x in p)
    F = np.array([[-b1, 1, 0], [-b2, 0, 1], [-b3, 0, 0]])
    assert np.abs(np.linalg.eigvals(np.eye(3) + H * F)).max() > 1


@pytest.mark.parametrize("omega", [50.0, 100.0])
def test_eso_tracks_constant_and_4hz_disturbance_within_eq14_bound(omega):
    """Double integrator x'' = b0 u + f(t); y = x sampled at 1 kHz. The ESO's z3 estimates f:
    exactly for a constant, within sigma3 = 3 M / omega (Eqs. 12-14, M = sup|df/dt|) for 4 Hz."""
    b0, T = 2.0, 4000
    A, fdis = 3.0, 4.0
    p = eso.bandwidth_betas(jnp.array([omega, omega]))
    t = np.arange(T) * H
    u = 0.5 * np.sin(2 * np.pi * 0.7 * t) - np.array([1.7, 0.0])[:, None] / b0  # keeps the motion bounded
    f_true = np.stack([np.full(T, 1.7), A * np.sin(2 * np.pi * fdis * t)], -1)
    # plant integrated finely (f varies within a period; u held)
    x, v, n_sub = np.zeros(2), np.zeros(2), 50
    ys = []
    for k in range(T):
        ys.append(x.copy())
        for i in range(n_sub):
            tt = t[k] + i * H / n_sub
            f = np.array([1.7, A * np.sin(2 * np.pi * fdis * tt)])
            acc = b0 * u[:, k] + f
            x = x + H / n_sub * v + 0.5 * (H / n_sub) ** 2 * acc
            v = v + H / n_sub * acc
    ys = np.array(ys)

    def body(s, xk):
        yk, uprev = xk
        s = eso.eso_update(s, b0 * uprev, yk)
        return s, s.z
    uprev = np.concatenate([np.zeros((2, 1)), u[:, :-1]], 1).T
    z = np.asarray(jax.lax.scan(body, eso.eso_init(p, jnp.zeros(2), H), (ys, uprev))[1])
    tail = slice(T // 2, T)
    eta3 = z[tail, :, 2] - f_true[tail]
    assert np.abs(eta3[:, 0]).max() < 1e-3  # constant: estimated (to the sampling error)
    sigma3 = float(eso.error_bound_sigma3(omega, 2 * np.pi * fdis * A))
    peak = np.abs(eta3[:, 1]).max()
    assert peak <= sigma3, (peak, sigma3)
    assert peak > 0.5 * sigma3  # the bound is not vacuous here: near-tight at low frequency
