"""The GA on problems with known optima, and its handling of infeasible members."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import ga

# these tests' own GA settings (what a config's [tune] would give)
BASE = dict(population=32, islands=2, elite=1, crossover_fraction=0.8, migration_fraction=0.2, migration_interval=5,
            tournament=2, mutation_scale=0.15, mutation_shrink=0.9, generations=30)


def _cfg(**kw):
    return ga.GAConfig(**{**BASE, **kw})


def _run(fit_fn, space, c, nj, seeds=()):
    step = jax.jit(lambda k, g, f, i: ga.ga_step(k, g, f, i, c))
    key = jax.random.PRNGKey(0)
    g = ga.init_population(key, c.population, nj, len(space.names), seeds)
    hist = []
    for i in range(c.generations):
        f = fit_fn(g)
        hist.append(np.asarray(jnp.min(jnp.where(jnp.isfinite(f), f, jnp.inf), 0)))
        g = step(jax.random.fold_in(key, i), g, f, i)
    return g, np.array(hist)


def test_ga_reaches_quadratic_optimum_per_joint():
    nj, d = 6, 4
    space = ga.make_space({"a": {"lo": -5.0, "hi": 5.0}, "b": {"lo": -5.0, "hi": 5.0},
                           "c": {"lo": 0.1, "hi": 100.0, "log": True}, "d": {"lo": -5.0, "hi": 5.0}}, nj)
    opt = np.random.default_rng(0).uniform(-3, 3, (nj, d))
    opt[:, 2] = np.exp(np.random.default_rng(1).uniform(np.log(0.5), np.log(50), nj))
    scale = np.array([1.0, 1.0, 0.0, 1.0])

    def fit(genes):
        v = space.decode(genes)
        # log-scaled parameter scored in log space
        return (jnp.sum(scale * (v - opt) ** 2, -1) + (jnp.log(v[..., 2]) - np.log(opt[:, 2])) ** 2)

    c = _cfg(population=64, islands=4, elite=1, generations=150, migration_interval=10)
    g, hist = _run(fit, space, c, nj)
    best, bf = ga.best_of(g, fit(g))
    v = np.asarray(space.decode(best))
    # tolerance: 0.05 in each linear parameter (1% of the +-5 range), 5% in the log one
    np.testing.assert_allclose(v[:, [0, 1, 3]], opt[:, [0, 1, 3]], atol=0.05)
    np.testing.assert_allclose(v[:, 2], opt[:, 2], rtol=0.05)
    assert np.all(np.diff(hist, axis=0) <= 1e-12)  # elitism: the best never gets worse on a fixed objective


def test_infeasible_and_nan_rank_last_and_do_not_spread():
    nj = 2
    space = ga.make_space({"x": {"lo": 0.0, "hi": 1.0}, "y": {"lo": 0.0, "hi": 1.0}}, nj)

    def fit(genes):
        v = space.decode(genes)
        f = jnp.sum((v - 0.3) ** 2, -1)
        f = jnp.where(v[..., 0] > 0.7, jnp.inf, f)  # infeasible region
        return jnp.where(v[..., 1] > 0.9, jnp.nan, f)  # "diverged" region

    c = _cfg(population=32, islands=2, elite=1, generations=30, migration_interval=5)
    g, hist = _run(fit, space, c, nj)
    assert np.all(np.isfinite(hist))
    f = np.asarray(fit(g))
    assert np.isfinite(f).mean() > 0.8  # the population left the bad regions
    best, bf = ga.best_of(g, fit(g))
    assert np.all(np.asarray(bf) < 1e-3)


def test_seeds_elitism_and_space_roundtrip():
    nj = 3
    space = ga.make_space({"k": {"lo": 1.0, "hi": 1000.0, "log": True}, "m": {"lo": -1.0, "hi": 1.0}}, nj)
    vals = np.array([[10.0, 0.5], [100.0, -0.2], [3.0, 0.0]])
    g = space.encode(vals)
    np.testing.assert_allclose(np.asarray(space.decode(g)), vals, rtol=1e-6)
    pop = ga.init_population(jax.random.PRNGKey(0), 8, nj, 2, [g])
    np.testing.assert_allclose(np.asarray(pop[0]), g, rtol=1e-6)
    # the seed is best: with elitism it survives unchanged
    fit = jnp.where(jnp.arange(8)[:, None] == 0, 0.0, 1.0) * jnp.ones((8, nj))
    nxt = ga.ga_step(jax.random.PRNGKey(1), pop, fit, 0, _cfg(population=8, islands=1, elite=1, generations=5))
    np.testing.assert_allclose(np.asarray(nxt[0]), g, rtol=1e-6)


def test_bad_ga_settings_are_named():
    with pytest.raises(ValueError, match="population 30 must be a multiple of islands 4"):
        ga.check_config(_cfg(population=30, islands=4))
    with pytest.raises(ValueError, match=r"bad bounds for \['x'\]"):
        ga.make_space({"x": {"lo": 0.0, "hi": 1.0, "log": True}}, 2)
