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


@pytest.mark.parametrize("share", [False, True])  # td.SHARE_FHAN: fhan as a shareable call
def test_td_cascade_matches_eq5(share, monkeypatch):
    monkeypatch.setattr(td, "SHARE_FHAN", share)
    rng = np.random.default_rng(7)  # its own draw: the shared rng's state depends on the tests run before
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
            # fhan switches on sign(): one ulp apart at a switching instant, the two loops part by up
            # to ~1e-8 later on (seen in 2 of 60 random draws), so round-off, not 1e-12, is the bar
            np.testing.assert_allclose(got[b, :, j], want, rtol=1e-7, atol=1e-7)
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


def _eso_scan(p, y, b0u_prev, y0=None):
    """z (T, nj, 3) of the JAX ESO fed y_k and b0u_{k-1}."""
    def body(s, x):
        s = eso.eso_update(s, x[1], x[0])
        return s, s.z
    return jax.lax.scan(body, eso.eso_init(p, y[0] if y0 is None else y0, H), (y, b0u_prev))[1]


def _held(u):
    """b0u_{k-1} for step k (0 at k = 0)."""
    return jnp.concatenate([jnp.zeros_like(u[:1]), u[:-1]])


def test_eso_matches_numpy_reference(rng):
    """Error-form JAX ESO (gains by Ackermann from expm) vs a plain z-form loop whose gains come
    from numpy.roots and a linear solve on the characteristic polynomial; jit + vmap over gain sets."""
    T, nj, B = 400, 6, 3
    P = [_eso_params(rng, nj) for _ in range(B - 1)]
    P.append(eso.bandwidth_betas(rng.uniform(1000, 3000, nj)))  # omega_o h > 1: poles far inside
    P = [jax.tree_util.tree_map(np.asarray, p) for p in P]
    assert all(np.all(np.asarray(eso.is_stable(p))) for p in P)
    y = 0.7 + np.cumsum(rng.normal(size=(B, T, nj)) * 1e-3, 1)
    u = rng.normal(size=(B, T, nj))
    Pb = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *P)
    got = np.asarray(jax.jit(jax.vmap(lambda p, y, u: _eso_scan(p, y, _held(u))))(Pb, y, u))
    for b, p in enumerate(P):
        for j in range(nj):
            want = refs.eso_run(p.beta1[j], p.beta2[j], p.beta3[j], H, y[b, :, j], u[b, :, j], y[b, 0, j])
            scale = np.abs(want).max(axis=0)
            np.testing.assert_allclose(got[b, :, j] / scale, want / scale, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(np.asarray(eso.gains(eso.ESOParams(*(x[j] for x in p)), H)),
                                       refs.eso_gains(p.beta1[j], p.beta2[j], p.beta3[j], H), rtol=1e-10)


def test_eso_stability_checks():
    ok = eso.bandwidth_betas(np.array([50.0, 100.0]))
    eso.check(ok, "x")
    bad = eso.ESOParams(np.array([10.0, 10.0]), np.array([10.0, 10.0]), np.array([50.0, 200.0]))
    np.testing.assert_array_equal(np.asarray(eso.is_stable(bad)), [True, False])
    with pytest.raises(ValueError, match=r"unstable ESO on joint\(s\) \[2\]: need beta1, beta2, beta3 > 0 and beta1\*beta2 > beta3"):
        eso.check(bad, "drsmc")
    neg = eso.ESOParams(np.array([-1.0]), np.array([1.0]), np.array([0.1]))
    assert not bool(eso.is_stable(neg)[0])


def test_error_poles_are_exp_lambda_h(rng):
    """eig((I - L C) Ad) = exp(lambda_i h) for the continuous poles, bandwidth and other Remark-1
    gains, omega_o 50..3000 (forward Euler of Eq. 9 is unstable at the top of that range)."""
    w = np.array([50.0, 300.0, 1000.0, 2000.0, 3000.0])
    poles = [[-wi] * 3 for wi in w]  # bandwidth gains: triple pole
    for wi in w:  # a real pole and a complex pair (damping 0.7 and 0.1)
        poles.append([-wi, -0.5 * wi * (0.7 + 0.714j), -0.5 * wi * (0.7 - 0.714j)])
        poles.append([-0.3 * wi, -wi * (0.1 + 0.995j), -wi * (0.1 - 0.995j)])
    p = eso.ESOParams(*(np.array([np.poly(pl).real[i] for pl in poles]) for i in (1, 2, 3)))
    assert np.all(np.asarray(eso.is_stable(p)))
    L = np.asarray(jax.jit(eso.gains, static_argnums=1)(p, H))
    L32 = np.asarray(eso.gains(jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), p), H))
    np.testing.assert_allclose(L32, L, rtol=2e-5)  # float32 keeps the gains at high bandwidth
    Ad, _, C = refs.eso_model(H)
    S = np.diag([1.0, 1 / H, 1 / H ** 2])  # balance: eigenvalues of an O(1) matrix
    for k, pl in enumerate(poles):
        lam = np.roots([1.0, p.beta1[k], p.beta2[k], p.beta3[k]])
        want = np.exp(lam * H)
        A = np.linalg.inv(S) @ (np.eye(3) - np.outer(L[k], C)) @ Ad @ S
        np.testing.assert_allclose(np.poly(A).real, np.poly(want).real, atol=1e-12)
        got = np.linalg.eigvals(A)
        tol = 1e-4 if k < len(w) else 1e-9  # a triple root moves by eps^(1/3)
        assert max(np.abs(got - g).min() for g in want) < tol, (pl, got, want)
        assert np.abs(got).max() < 1
    b1, b2, b3 = 9000.0, 2.7e7, 2.7e10  # omega_o = 3000
    F = np.array([[-b1, 1, 0], [-b2, 0, 1], [-b3, 0, 0]])
    assert np.abs(np.linalg.eigvals(np.eye(3) + H * F)).max() > 1


OMEGAS = np.array([50.0, 300.0, 1000.0, 2000.0])  # one per "joint"


@pytest.fixture(scope="module")
def const_acc():
    """q'' = b0u + x3 with b0u = 3.0 held and x3 = 0.5, y = q sampled exactly at 1 kHz, 0.5 s."""
    T = 500
    t = np.arange(T) * H
    q = 0.785 + 3.5 * t * t / 2
    y = np.repeat(q[:, None], OMEGAS.size, 1)
    u = np.full_like(y, 3.0)
    run = jax.jit(lambda p, y, u: _eso_scan(p, y, _held(u))[..., 2])
    z3 = {}
    for dt in (np.float64, np.float32):
        p = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), eso.bandwidth_betas(OMEGAS))
        z3[dt] = run(p, jnp.asarray(y, dt), jnp.asarray(u, dt))
    # float64 ESO fed the float32-rounded samples: what float32 arithmetic alone adds
    z3["rounded"] = run(eso.bandwidth_betas(OMEGAS), jnp.asarray(y.astype(np.float32), np.float64), u)
    return {k: np.asarray(v) for k, v in z3.items()}, slice(300, T)


def test_constant_acceleration_unbiased_float64(const_acc):
    """The model is exact for constant x3 under held b0u: no interpolation bias at any bandwidth."""
    z3, tail = const_acc
    assert z3[np.float64].dtype == np.float64
    # (1e-4: what is left of omega_o = 50's transient at 0.3 s; the others are at 1e-10)
    np.testing.assert_allclose(z3[np.float64][tail], 0.5, rtol=1e-4)


def test_constant_acceleration_float32(const_acc):
    """float32: unbiased, and the ESO's arithmetic adds < 0.2 % to what rounding y to float32
    already does. The per-sample spread is that quantisation of y (ulp 1.2e-7 rad near 1.2 rad)
    twice differentiated by the observer: 5 % at omega_o 1000 and 18 % at 2000 here, so the
    per-sample 1 % check applies only up to 300."""
    z3, tail = const_acc
    z = z3[np.float32]
    assert z.dtype == np.float32
    np.testing.assert_allclose(z[tail].mean(0), 0.5, rtol=1e-3)
    assert np.abs(z[tail] - z3["rounded"][tail]).max() < 1e-3
    low = OMEGAS <= 300
    np.testing.assert_allclose(z[tail][:, low], 0.5, rtol=1e-2)


def test_constant_measurement_float32_reads_no_disturbance():
    """y held at 0.785 rad in float32 for 2 s: z3 stays at 0 (started at y, and after a step
    from 0, whose transient decays), < 1e-3 rad/s^2 at every bandwidth."""
    T = 2000
    p = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), eso.bandwidth_betas(OMEGAS))
    y = jnp.full((T, OMEGAS.size), 0.785, jnp.float32)
    run = jax.jit(lambda y0: _eso_scan(p, y, jnp.zeros_like(y), y0)[..., 2])
    for y0 in (0.785, 0.0):
        z3 = np.asarray(run(jnp.full(OMEGAS.size, y0, jnp.float32)))
        assert z3.dtype == np.float32
        assert np.abs(z3[-500:]).max() < 1e-3, np.abs(z3[-500:]).max(0)


def _double_integrator(b0u, c, amp, freq, T):
    """y_k of x'' = b0u_k (held) + c + amp sin(2 pi freq t), integrated in closed form
    (b0u (T, nj); c, amp, freq (nj,))."""
    t = np.arange(T)[:, None] * H
    w = 2 * np.pi * freq
    dv = H * (b0u + c) + amp * (np.cos(w * t) - np.cos(w * (t + H))) / w
    dx_f = H * H / 2 * (b0u + c) + amp * (H * np.cos(w * t) / w - (np.sin(w * (t + H)) - np.sin(w * t)) / w ** 2)
    v = np.concatenate([np.zeros((1,) + dv.shape[1:]), np.cumsum(dv, 0)[:-1]])
    x = np.concatenate([np.zeros((1,) + dv.shape[1:]), np.cumsum(H * v + dx_f, 0)[:-1]])
    return x, c + amp * np.sin(w * t)


@pytest.mark.parametrize("omega", [50.0, 100.0])
def test_eso_tracks_constant_and_sine_disturbance_within_eq14_bound(omega):
    """Double integrator x'' = b0 u + f(t); y = x sampled at 1 kHz. The ESO's z3 estimates f:
    exactly for a constant, within sigma3 = 3 M / omega (Eqs. 12-14, M = sup|df/dt|) for 1 and 4 Hz."""
    b0, T, A = 2.0, 4000, 3.0
    c, amp, freq = np.array([1.7, 0.0, 0.0]), np.array([0.0, A, A]), np.array([1.0, 1.0, 4.0])
    p = eso.bandwidth_betas(jnp.full(3, omega))
    t = np.arange(T)[:, None] * H
    u = 0.5 * np.sin(2 * np.pi * 0.7 * t) - c / b0  # keeps the motion bounded
    y, f_true = _double_integrator(b0 * u, c, amp, freq, T)
    z = np.asarray(jax.jit(_eso_scan)(p, y, _held(b0 * u)))
    tail = slice(T // 2, T)
    eta3 = z[tail, :, 2] - f_true[tail]
    assert np.abs(eta3[:, 0]).max() < 1e-9  # constant: exact (the model is)
    for j in (1, 2):
        sigma3 = float(eso.error_bound_sigma3(omega, 2 * np.pi * freq[j] * A))
        peak = np.abs(eta3[:, j]).max()
        assert 0.5 * sigma3 < peak <= sigma3, (freq[j], peak, sigma3)  # near-tight at low frequency


def test_grad_through_eso_rollout_matches_fd():
    """d/d beta of a z3 tracking loss, reverse mode through expm and the scan, vs central differences."""
    T = 300
    y, f_true = _double_integrator(np.zeros((T, 1)), np.zeros(1), np.full(1, 3.0), np.full(1, 4.0), T)

    def loss(b):
        p = eso.ESOParams(b[0:1], b[1:2], b[2:3])
        z3 = _eso_scan(p, jnp.asarray(y), jnp.zeros((T, 1)))[:, 0, 2]
        return jnp.mean((z3 - f_true[:, 0]) ** 2)

    b = jnp.array([240.0, 1.8e4, 4.0e5])  # off the bandwidth line (w = 80: 240, 19200, 512000)
    g = np.asarray(jax.jit(jax.grad(loss))(b))
    f = jax.jit(loss)
    fd = np.array([(f(b + dv) - f(b - dv)) / (2 * dv[k]) for k, dv in enumerate(np.diag(np.asarray(b) * 1e-5))])
    np.testing.assert_allclose(g, fd, rtol=1e-5)
