"""Island genetic algorithm with per-joint selection, inside jit.

Genes live in [0, 1]^d per joint and map to parameters through `Space`
(linear or log bounds). A population is (P, nj, d): candidate i's six joints
are simulated together, but each joint is selected by its own fitness column,
so the GA is nj independent GAs sharing every rollout.

Operators follow MATLAB's `ga`, which the paper used: per island, `elite`
best copied; of the rest a `crossover_fraction` by scattered crossover of two
tournament winners, the others by Gaussian mutation of one (scale shrinking
linearly over the run); every `migration_interval` generations the best
`migration_fraction` of each island replace the worst of the next (ring).
Non-finite fitness (infeasible or diverged) ranks last.

evosax was considered: its SimpleGA has no elitism, a fixed 50% truncation,
no crossover/mutation split, no islands or migration and a scalar fitness per
member, so these operators are written here.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np


class Space(NamedTuple):
    names: tuple[str, ...]
    lo: np.ndarray  # (d,) or (nj, d)
    hi: np.ndarray
    log: np.ndarray  # (d,) bool

    def decode(self, genes):
        """genes (..., nj, d) in [0,1] -> values (..., nj, d)."""
        lo, hi = jnp.asarray(self.lo), jnp.asarray(self.hi)
        g = jnp.clip(genes, 0.0, 1.0)
        lin = lo + g * (hi - lo)
        lg = jnp.exp(jnp.log(lo) + g * (jnp.log(hi) - jnp.log(lo)))
        return jnp.where(jnp.asarray(self.log), lg, lin)

    def encode(self, values):
        lo, hi = np.asarray(self.lo, float), np.asarray(self.hi, float)
        v = np.clip(np.asarray(values, float), lo, hi)
        with np.errstate(divide="ignore", invalid="ignore"):
            lg = (np.log(v) - np.log(lo)) / (np.log(hi) - np.log(lo))
            lin = (v - lo) / (hi - lo)
        return np.clip(np.where(self.log, lg, lin), 0.0, 1.0)


def make_space(bounds: dict, nj: int) -> Space:
    """bounds: {name: {"lo": x|[..], "hi": x|[..], "log": bool}} -> Space with (nj, d) bounds."""
    names = tuple(bounds)
    if not names:
        raise ValueError("no parameters to tune: the bounds table is empty")
    lo = np.stack([np.broadcast_to(np.asarray(bounds[n]["lo"], float), (nj,)) for n in names], -1)
    hi = np.stack([np.broadcast_to(np.asarray(bounds[n]["hi"], float), (nj,)) for n in names], -1)
    log = np.array([bool(bounds[n].get("log", False)) for n in names])
    bad = [n for i, n in enumerate(names) if np.any(hi[:, i] <= lo[:, i]) or (log[i] and np.any(lo[:, i] <= 0))]
    if bad:
        raise ValueError(f"bad bounds for {bad}: need hi > lo, and lo > 0 on a log scale")
    return Space(names, lo, hi, log)


class GAConfig(NamedTuple):
    """The GA's settings; their values come from [tune] of the config (tune.settings_from_config)."""
    population: int
    islands: int
    elite: int  # per island
    crossover_fraction: float
    migration_fraction: float
    migration_interval: int
    tournament: int
    mutation_scale: float  # std in gene units at generation 0
    mutation_shrink: float  # fraction of the scale removed by the last generation
    generations: int


def check_config(c: GAConfig) -> None:
    if c.population % c.islands:
        raise ValueError(f"GA population {c.population} must be a multiple of islands {c.islands}")
    size = c.population // c.islands
    if not 0 <= c.elite < size:
        raise ValueError(f"GA elite {c.elite} must be in [0, island size {size})")
    if not (0 <= c.crossover_fraction <= 1 and 0 <= c.migration_fraction <= 1):
        raise ValueError("GA crossover_fraction and migration_fraction must be in [0, 1]")
    if c.generations < 1 or c.migration_interval < 1 or c.tournament < 1:
        raise ValueError("GA generations, migration_interval and tournament must be >= 1")


def init_population(key, P: int, nj: int, d: int, seeds: Sequence[np.ndarray] = ()):
    """Uniform genes; `seeds` (each (nj, d) in gene space) replace the first members."""
    g = jax.random.uniform(key, (P, nj, d))
    for i, s in enumerate(seeds):
        g = g.at[i].set(jnp.asarray(s, g.dtype))
    return g


def _island_step(key, genes, fit, c: GAConfig, scale):
    """One island of one joint: genes (n, d), fit (n,) -> next genes (n, d)."""
    n, d = genes.shape
    fit = jnp.where(jnp.isfinite(fit), fit, jnp.inf)
    order = jnp.argsort(fit)
    g = genes[order]
    f = fit[order]
    n_child = n - c.elite
    n_cross = int(round(c.crossover_fraction * n_child))
    k1, k2, k3, k4 = jax.random.split(key, 4)

    def tournament(k, m):
        idx = jax.random.randint(k, (m, c.tournament), 0, n)
        return idx[jnp.arange(m), jnp.argmin(f[idx], axis=1)]

    pa = g[tournament(k1, n_child)]
    pb = g[tournament(k2, n_child)]
    mask = jax.random.bernoulli(k3, 0.5, (n_child, d))
    crossed = jnp.where(mask, pa, pb)
    mutated = jnp.clip(pa + scale * jax.random.normal(k4, (n_child, d)), 0.0, 1.0)
    is_cross = (jnp.arange(n_child) < n_cross)[:, None]
    children = jnp.where(is_cross, crossed, mutated)
    return jnp.concatenate([g[: c.elite], children], axis=0), g, f


def ga_step(key, genes, fitness, generation, c: GAConfig):
    """genes (P, nj, d), fitness (P, nj) -> next generation's genes (P, nj, d).

    Elites sit at the start of each island, so they are re-evaluated (under
    freshly drawn scenarios) every generation."""
    P, nj, d = genes.shape
    I = c.islands
    n = P // I
    frac = jnp.minimum(generation / max(c.generations - 1, 1), 1.0)
    scale = c.mutation_scale * (1.0 - c.mutation_shrink * frac)
    gi = genes.reshape(I, n, nj, d).transpose(2, 0, 1, 3)  # (nj, I, n, d)
    fi = fitness.reshape(I, n, nj).transpose(2, 0, 1)  # (nj, I, n)
    keys = jax.random.split(key, nj * I).reshape(nj, I, -1)
    step = jax.vmap(jax.vmap(lambda k, g, f: _island_step(k, g, f, c, scale)))
    new, sorted_g, sorted_f = step(keys, gi, fi)
    migrate = (generation + 1) % c.migration_interval == 0
    # migrants are the best of the *evaluated* generation
    mig = jax.vmap(lambda ng, sg: _migrate_into(ng, sg, c))(new, sorted_g)
    new = jnp.where(migrate, mig, new)
    return new.transpose(1, 2, 0, 3).reshape(P, nj, d)


def _migrate_into(new, sorted_prev, c: GAConfig):
    m = int(round(c.migration_fraction * new.shape[1]))
    if m == 0 or new.shape[0] == 1:
        return new
    incoming = jnp.roll(sorted_prev[:, :m], 1, axis=0)
    return new.at[:, -m:].set(incoming)


def best_of(genes, fitness):
    """Per-joint best member: genes (nj, d), fitness (nj,)."""
    f = jnp.where(jnp.isfinite(fitness), fitness, jnp.inf)
    i = jnp.argmin(f, axis=0)
    return genes[i, jnp.arange(genes.shape[1])], f[i, jnp.arange(genes.shape[1])]
