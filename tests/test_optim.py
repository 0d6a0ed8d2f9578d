"""The population optimisers (GA, CMA-ES) behind one init/tell interface: known optima,
state checkpoints, and CMA-ES run through a real stage with resume."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from drsmc_jax import config as cfglib
from drsmc_jax import ga, optim, tune

from tests.test_tuning import ESO_BUDGET

C = ga.GAConfig(population=16, islands=2, elite=1, crossover_fraction=0.8, migration_fraction=0.2,
                migration_interval=4, tournament=2, mutation_scale=0.15, mutation_shrink=0.8, generations=40)
TARGET = jnp.array([[0.2, 0.7, 0.4], [0.9, 0.1, 0.5]])  # a different optimum per joint


def _minimise(name, generations=40):
    o = optim.make(name, C, 2, 3, cma_std=0.2)
    st = o.init(jax.random.PRNGKey(0), np.full((1, 2, 3), 0.5))
    f = lambda g: jnp.sum((g - TARGET) ** 2, -1)  # noqa: E731  (P, nj)
    best = np.full(2, np.inf)
    for i in range(generations):
        fit = f(st["genes"])
        best = np.minimum(best, np.asarray(jnp.min(fit, 0)))
        st = o.tell(jax.random.PRNGKey(i + 1), st, fit, i)
    return best, st


@pytest.mark.parametrize("name,tol", [("ga", 2e-3), ("cma", 1e-6)])
def test_each_optimiser_finds_each_joints_optimum(name, tol):
    best, st = _minimise(name)
    assert st["genes"].shape == (16, 2, 3)
    assert np.all(best < tol), best
    assert np.all((np.asarray(st["genes"]) >= 0) & (np.asarray(st["genes"]) <= 1))


def test_cma_puts_the_start_in_its_first_population_and_ranks_inf_last():
    o = optim.make("cma", C, 2, 3, cma_std=0.2)
    seed = np.array([[[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]]])
    st = o.init(jax.random.PRNGKey(0), seed)
    np.testing.assert_allclose(st["genes"][0], seed[0], rtol=1e-6)
    mean0 = np.asarray(st["es"].mean)
    np.testing.assert_allclose(mean0, seed[0], rtol=1e-6)
    # infeasible (inf) and nan members must not drag the mean: only the first member is finite
    fit = jnp.full((16, 2), jnp.inf).at[1].set(jnp.nan).at[0].set(1.0)
    st2 = o.tell(jax.random.PRNGKey(1), st, fit, 0)
    assert np.all(np.isfinite(np.asarray(st2["es"].mean))) and np.all(np.isfinite(np.asarray(st2["genes"])))


def test_state_round_trips_through_its_leaves():
    _, st = _minimise("cma", generations=3)
    back = optim.restore(st, {k: np.asarray(v) for k, v in optim.leaves(st).items()})
    for a, b in zip(jax.tree_util.tree_leaves(st), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="optimizer state arrays"):
        optim.restore(st, {"state_0": np.zeros(3)})


def test_bad_optimizer_name_is_a_config_error():
    with pytest.raises(cfglib.ConfigError, match="tune.optimizer"):
        tune.settings_from_config(cfglib.load_config(overrides=["tune.optimizer=adam"]))
    with pytest.raises(cfglib.ConfigError, match="tune.cma_std"):
        tune.settings_from_config(cfglib.load_config(overrides=["tune.cma_std=3"]))


def test_cma_through_a_stage_resumes_to_the_same_result_and_refuses_a_switch(tmp_path, arm):
    cfg = cfglib.load_config(overrides=ESO_BUDGET + ["tune.optimizer=cma"])
    s = tune.settings_from_config(cfg)
    st = tune.eso_stage(arm, cfg, "ladrc", s)
    d = len(st.space.names)
    start = tune.encode(st.space, st.base)[None]
    full = tune.run_search(st, s, nj=arm.nj, seeds=start, progress=False)
    ck = tmp_path / "cma.ckpt.npz"
    tune.run_search(st, s, nj=arm.nj, seeds=start, ckpt=ck, progress=False, stop_after=3)
    res = tune.run_search(st, s, nj=arm.nj, seeds=start, ckpt=ck, resume=True, progress=False)
    np.testing.assert_array_equal(res.genes, full.genes)
    np.testing.assert_array_equal(res.history, full.history)
    assert full.genes.shape == (s.ga.population, arm.nj, d)
    # the start is a member of the first population: that generation's best is no worse
    k_sc = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(s.seed), 0))[0]
    J0 = np.asarray(st.fitness(jnp.asarray(start), k_sc))[0]
    assert np.all(full.history[0] <= J0 * (1 + 1e-6))
    with pytest.raises(ValueError, match="optimizer: 'cma' -> 'ga'"):
        tune.run_search(st, dataclasses.replace(s, optimizer="ga"), nj=arm.nj, seeds=start, ckpt=ck,
                          resume=True, progress=False)
