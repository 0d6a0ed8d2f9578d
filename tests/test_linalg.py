"""The unrolled SPD solve against NumPy, under jit, vmap and grad."""
import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax.linalg import spd_solve


def _spd(rng, n, batch):
    X = rng.normal(size=(batch, n, n))
    return X @ np.swapaxes(X, 1, 2) + n * np.eye(n)


def test_spd_solve_matches_numpy_under_jit_and_vmap(rng):
    A = _spd(rng, 6, 32)
    b = rng.normal(size=(32, 6))
    x = np.asarray(jax.jit(jax.vmap(spd_solve))(A, b))
    np.testing.assert_allclose(x, np.linalg.solve(A, b[..., None])[..., 0], rtol=1e-11, atol=1e-12)
    # an ill-conditioned but SPD mass-matrix-like case (the wrist is ~1000x lighter than the base)
    s = np.diag([30.0, 20.0, 5.0, 1.0, 0.08, 0.06])
    A2 = s @ _spd(rng, 6, 1)[0] @ s
    np.testing.assert_allclose(np.asarray(spd_solve(A2, b[0])), np.linalg.solve(A2, b[0]), rtol=1e-8)


def test_spd_solve_derivatives_match_lapack_solve(rng):
    A = jnp.asarray(_spd(rng, 6, 1)[0])
    b = jnp.asarray(rng.normal(size=6))
    f = lambda A, b: jnp.sum(jnp.sin(spd_solve(A, b)))
    g = lambda A, b: jnp.sum(jnp.sin(jnp.linalg.solve(A, b)))
    np.testing.assert_allclose(np.asarray(jax.grad(f, 1)(A, b)), np.asarray(jax.grad(g, 1)(A, b)), rtol=1e-9)
    # spd_solve reads A's lower triangle only, so compare along symmetric directions (A stays SPD)
    E = rng.normal(size=(6, 6))
    E = jnp.asarray(E + E.T)
    df = jax.jvp(lambda a: f(a, b), (A,), (E,))[1]
    dg = jax.jvp(lambda a: g(a, b), (A,), (E,))[1]
    np.testing.assert_allclose(float(df), float(dg), rtol=1e-9)
    assert abs(float(dg)) > 1e-6


def test_expm_matches_pade_over_six_decades_of_norm(rng):
    from drsmc_jax.linalg import expm
    for scale in (1e-4, 1e-2, 0.3, 1.0, 5.0, 30.0):
        A = rng.normal(size=(8, 7, 7)) * scale / 7
        ref = np.asarray(jax.vmap(jax.scipy.linalg.expm)(jnp.asarray(A)))
        out = np.asarray(jax.jit(expm)(jnp.asarray(A)))
        np.testing.assert_allclose(out, ref, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(ref).max()))
    # derivative along a direction, against the Pade form
    A = jnp.asarray(rng.normal(size=(7, 7)))
    E = jnp.asarray(rng.normal(size=(7, 7)))
    d1 = jax.jvp(lambda a: jnp.sum(expm(a) ** 2), (A,), (E,))[1]
    d2 = jax.jvp(lambda a: jnp.sum(jax.scipy.linalg.expm(a) ** 2), (A,), (E,))[1]
    np.testing.assert_allclose(float(d1), float(d2), rtol=1e-9)
