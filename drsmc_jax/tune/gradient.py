"""Gradient refinement through the differentiable closed loop (#15)."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from drsmc_jax.tune.search import _mean_or_inf
from drsmc_jax.tune.selection import log_score
from drsmc_jax.tune.settings import TuneSettings
from drsmc_jax.tune.space import stage_params
from drsmc_jax.tune.stages import Stage


@functools.lru_cache(maxsize=16)
def log_loss_grad(loss):
    """jit(value_and_grad) of sum_j log loss(g, d)_j, compiled once per stage loss."""
    return jax.jit(jax.value_and_grad(lambda g, d: jnp.sum(jnp.log(jnp.maximum(loss(g, d), 1e-12)))))


def refine(stage: Stage, genes, settings: TuneSettings, *, progress: bool = True):
    """Gradient descent from `genes` (nj, d) through the differentiable rollout, each move
    kept per joint only where the exact score fell.

    Step: the gradient of sum_j log J_j (the stage's smooth surrogate loss, scale-free
    across joints) on fixed refinement scenarios, through optax's Adam scaling; per
    joint a move of eta_j gene units along it (start refine_lr). The moved set is scored
    exactly (stage.evaluate, the law as it runs, on a check draw apart from the validation
    draw); joints whose exact
    J fell keep their move and grow eta_j by 1.5, the others go back and halve it. The
    joints are coupled, so that mix is scored again and kept only if its sum of log J
    fell. Returns the best set met by that sum (the guard then compares it with the start
    per joint on the validation draw): (genes, exact check J before (nj,), after (nj,))."""
    base_key = jax.random.PRNGKey(settings.seed)
    sc = stage.sample(jax.random.fold_in(base_key, 10 ** 6 + 1))
    check_key = jax.random.fold_in(base_key, 10 ** 6 + 2)
    vg = log_loss_grad(stage.loss)

    def exact(g):
        J = np.asarray(stage.evaluate(stage_params(stage, np.asarray(g)[None]), check_key))[0]
        return np.where(np.isfinite(J), J, np.inf)

    g = np.asarray(genes, np.float64)
    nj = g.shape[0]
    J = J0 = J_best = exact(g)
    g_best = g
    eta = np.full(nj, settings.refine_lr)
    adam = optax.scale_by_adam()  # the direction: per-gene scaled, with momentum across steps
    st = adam.init(jnp.zeros(g.shape))
    for i in range(settings.refine_steps):
        val, grad = vg(jnp.asarray(g, jnp.zeros(0).dtype), sc)
        fin = np.all(np.isfinite(np.asarray(grad)), axis=-1)
        d, st = adam.update(jnp.where(fin[:, None], grad, 0.0), st)
        d = np.asarray(d, np.float64)
        norm = np.linalg.norm(d, axis=-1)
        ok = fin & np.isfinite(norm) & (norm > 0)
        step = np.where(ok[:, None], d / np.where(ok, norm, 1.0)[:, None], 0.0)
        g_try = np.clip(g - eta[:, None] * step, 0.0, 1.0)
        J_try = exact(g_try)
        better = ok & (J_try < J)
        if better.any():
            g_mix = np.where(better[:, None], g_try, g)
            J_mix = J_try if better.all() else exact(g_mix)
            if _logsum(J_mix) < _logsum(J):  # the coupled set as a whole must improve
                g, J = g_mix, J_mix
            else:
                better[:] = False
        eta = np.where(better, eta * 1.5, eta * 0.5)
        if _logsum(J) < _logsum(J_best):
            g_best, J_best = g, J
        if progress:
            print(f"  refine step {i + 1}/{settings.refine_steps}: surrogate {float(val):.5g}, exact mean "
                  f"{_mean_or_inf(J):.5g}, joints moved {(np.flatnonzero(better) + 1).tolist()}", flush=True)
    return g_best.astype(np.asarray(genes).dtype), J0, J_best


def _logsum(J) -> float:
    return float(log_score(np.asarray(J)[None])[0])
