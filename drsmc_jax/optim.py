"""Population optimisers behind one interface: the paper's GA and CMA-ES.

An optimiser is an `init`/`tell` pair over a state pytree (settings apart
from state, as evosax does): `init(key, seeds)` returns the first state,
`tell(key, state, fitness, generation)` the next one, and `state["genes"]` is
always the population to score next, (P, nj, d) in the GA's [0, 1] gene
units. Every joint is its own problem (the stages score joints separately),
so CMA-ES keeps one distribution per joint (vmapped). A checkpoint is the
state's leaves; `tune.run_search` drives either optimiser the same way.
"""
from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from drsmc_jax import ga

OPTIMIZERS = ("ga", "cma")


class Optimizer(NamedTuple):
    name: str
    init: Callable  # (key, seeds (k, nj, d)) -> state
    tell: Callable  # (key, state, fitness (P, nj), generation) -> state


def ga_optimizer(c: ga.GAConfig, nj: int, d: int) -> Optimizer:
    """The paper's GA (drsmc_jax.ga); state {"genes"}."""
    def init(key, seeds=()):
        return {"genes": ga.init_population(key, c.population, nj, d, seeds)}

    step = jax.jit(lambda k, g, f, i: ga.ga_step(k, g, f, i, c))

    def tell(key, state, fitness, generation):
        return {"genes": step(key, state["genes"], fitness, generation)}

    return Optimizer("ga", init, tell)


def cma_optimizer(population: int, nj: int, d: int, std_init: float) -> Optimizer:
    """CMA-ES (evosax's, Hansen's defaults for the weights and learning rates) per joint,
    its mean at the first seed (the start gains) or the centre of the box.

    Samples outside [0, 1] are clipped before scoring and told as clipped (the point
    that was scored). The seeds replace the first members of the first population
    only, as the GA's seeds do. State: {"genes", "es"} (evosax's state, one per joint)."""
    from evosax.algorithms import CMA_ES  # the extra dependency is needed only here

    es = CMA_ES(population_size=population, solution=jnp.zeros(d))
    params = es.default_params.replace(std_init=jnp.asarray(std_init))

    def ask(key, st):
        x, st = jax.vmap(lambda k, s: es.ask(k, s, params))(jax.random.split(key, nj), st)  # (nj, P, d)
        return jnp.clip(jnp.swapaxes(x, 0, 1), 0.0, 1.0), st

    @jax.jit
    def _init(key, mean, seeds):
        k_init, k_ask = jax.random.split(key)
        st = jax.vmap(lambda k, m: es.init(k, m, params))(jax.random.split(k_init, nj), mean)
        genes, st = ask(k_ask, st)
        return {"genes": genes.at[:seeds.shape[0]].set(seeds), "es": st}

    def init(key, seeds=()):
        seeds = jnp.asarray(seeds, jnp.zeros(0).dtype).reshape((-1, nj, d))[:population]
        mean = seeds[0] if seeds.shape[0] else jnp.full((nj, d), 0.5)
        return _init(key, mean, jnp.clip(seeds, 0.0, 1.0))

    @jax.jit
    def _tell(key, state, fitness):
        k_tell, k_ask = jax.random.split(key)
        x = jnp.swapaxes(state["genes"], 0, 1)  # (nj, P, d)
        f = jnp.where(jnp.isnan(fitness), jnp.inf, fitness).T  # (nj, P); inf ranks last
        st, _ = jax.vmap(lambda k, xx, ff, s: es.tell(k, xx, ff, s, params))(
            jax.random.split(k_tell, nj), x, f, state["es"])
        genes, st = ask(k_ask, st)
        return {"genes": genes, "es": st}

    def tell(key, state, fitness, generation):
        return _tell(key, state, fitness)

    return Optimizer("cma", init, tell)


# One optimiser per setting for the process: its step is jitted inside, and a new one per search
# traced and compiled the step again for every stage, restart and seed (the GA's step at
# population 400: 24 s of XLA compile on the 2-core CPU, each time). The closures hold no state.
@functools.lru_cache(maxsize=64)
def make(name: str, c: ga.GAConfig, nj: int, d: int, cma_std: float) -> Optimizer:
    if name == "ga":
        return ga_optimizer(c, nj, d)
    if name == "cma":
        return cma_optimizer(c.population, nj, d, cma_std)
    raise ValueError(f"unknown optimizer {name!r}; choose from {OPTIMIZERS}")


def leaves(state) -> dict:
    """The state's leaves as {"state_<i>": array} for an NPZ checkpoint."""
    return {f"state_{i}": x for i, x in enumerate(jax.tree_util.tree_leaves(state))}


def restore(template, arrays) -> object:
    """A state with `template`'s structure from the arrays `leaves` wrote."""
    flat, treedef = jax.tree_util.tree_flatten(template)
    got = [k for k in arrays if k.startswith("state_")]
    if len(got) != len(flat):
        raise ValueError(f"checkpoint holds {len(got)} optimizer state arrays, this optimizer has {len(flat)}")
    return jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(arrays[f"state_{i}"], jnp.asarray(t).dtype) for i, t in enumerate(flat)])
