"""The population search with checkpoint and resume.

Every generation uses key fold_in(seed, g) for both its scenarios and its
optimiser step, so a run resumed from a checkpoint repeats an uninterrupted run.
"""
from __future__ import annotations

import hashlib
import json
import pathlib
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import ga, optim
from drsmc_jax.io_util import clear_stale_temps, save_npz_atomic
from drsmc_jax.tune.settings import TuneSettings
from drsmc_jax.tune.space import stage_params
from drsmc_jax.tune import merge, stages
from drsmc_jax.tune.stages import Stage

INIT_KEY = 2 ** 31 - 1  # fold_in index of the initial population (generations use 0..G-1)


class GAResult(NamedTuple):
    genes: np.ndarray  # (P, nj, d) final population
    fitness: np.ndarray  # (P, nj) its last training fitness
    history: np.ndarray  # (G, nj) best training fitness per generation
    hall: np.ndarray  # (G, nj, d) per joint, the genes of each generation's best
    generations_run: int
    seconds: float
    evals_per_s: float  # candidate evaluations (candidate x scenario) per second


def flatten(d, prefix: str = "") -> dict:
    """A nested dict as {dotted name: leaf}, e.g. {"tune.law_weights.l2": 10.0}."""
    out = {}
    for k, v in (d.items() if isinstance(d, dict) else ()):
        name = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(flatten(v, name))
        else:
            out[name] = v
    return out


def _run_identity(stage: Stage, settings: TuneSettings, extra: str, provenance: dict | None) -> dict:
    """Everything a checkpoint's genes depend on, flattened to dotted names."""
    ident = {"space.names": list(stage.space.names), "space.lo": np.asarray(stage.space.lo).tolist(),
             "space.hi": np.asarray(stage.space.hi).tolist(), "seed": settings.seed,
             "n_scenarios": settings.n_scenarios, "horizon_s": settings.horizon_s, "stage": extra}
    ident.update({f"ga.{k}": v for k, v in settings.ga._asdict().items()})
    ident["optimizer"] = settings.optimizer
    if settings.optimizer == "cma":
        ident["cma_std"] = settings.cma_std
    ident.update(flatten(provenance or {}))
    return json.loads(json.dumps(ident, sort_keys=True, default=str))


def _fingerprint(ident: dict) -> str:
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def _differences(old: dict, new: dict) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k}: {old.get(k, '(unset)')!r} -> {new.get(k, '(unset)')!r}" for k in keys if old.get(k) != new.get(k)]


def population_sharding(population: int, devices=None):
    """NamedSharding of the population axis over `devices` (default: all, across hosts
    after jax.distributed.initialize()), or None on one device. The population must
    divide evenly."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    devs = list(jax.devices() if devices is None else devices)
    if len(devs) <= 1:
        return None
    if population % len(devs):
        raise ValueError(f"population {population} does not divide over {len(devs)} devices")
    return NamedSharding(Mesh(np.array(devs), ("pop",)), PartitionSpec("pop"))


# A generation's bookkeeping as two small programs instead of op-by-op dispatches: the same
# numbers (the keys fold_in(seed, g) split, the per-joint best and its genes); on the 2-core CPU
# about 1.5 ms a generation less (BENCHMARKS.md).
_gen_keys = jax.jit(lambda key, g: tuple(jax.random.split(jax.random.fold_in(key, g))))
_best_of = jax.jit(ga.best_of)
# the scenario keys of generations g .. g + K - 1, as _gen_keys gives them one by one
_block_keys = jax.jit(lambda key, g, K: jax.vmap(lambda i: _gen_keys(key, g + i)[0])(jnp.arange(K)),
                      static_argnums=2)
_take = jax.jit(lambda d, i: jax.tree_util.tree_map(lambda x: x[i], d))


class _Ahead:
    """The stage's training draws made `stage.draw_ahead`'s block of generations at a time."""

    def __init__(self, stage: Stage, base_key, block: int):
        self.stage, self.key, self.K, self.g0, self.d = stage, base_key, block, None, None

    def fitness(self, genes, g: int):
        if self.g0 is None or not self.g0 <= g < self.g0 + self.K:
            self.g0 = g
            self.d = self.stage.draw_ahead(_block_keys(self.key, g, self.K))
        return self.stage.fitness_on(genes, _take(self.d, g - self.g0))


def run_search(stage: Stage, settings: TuneSettings, *, nj: int, seeds=(), ckpt: pathlib.Path | None = None,
               resume: bool = False, progress: bool = True, fingerprint_extra: str = "",
               stop_after: int | None = None, sharding=None, provenance: dict | None = None,
               sync_each_generation: bool = False) -> GAResult:
    """Run settings.optimizer ("ga": the paper's GA, "cma": CMA-ES; drsmc_jax.optim) for
    settings.ga.generations, checkpointing its state every settings.checkpoint_every.

    With a stage built with `sharding` (see population_sharding), the population
    axis lives sharded over the devices and each device scores its slice. Scores
    agree with one device to round-off (~1e-10 relative in float64, and the GA
    makes the same choices); in float32 the max-type objectives can magnify
    1-ulp differences of XLA's per-device code to ~1%.
    `stop_after` ends the run early after that many generations (to test resume).
    `provenance`: whatever else the result depends on (config, start gains); a
    resume is refused when any of it, or the stage's own settings, differ, and the
    refusal names each difference.

    A generation's best (fitness and genes) stays on the device until a checkpoint, the
    progress bar's scoring (every stages.EVAL_BATCH generations) or the end copies it back, so the host queues the next generations while the
    device runs this one (JAX's async dispatch) instead of waiting for each; the choices are the
    same. `sync_each_generation` copies every generation back, as before (kept to measure the
    difference: train.bench --search)."""
    c = settings.ga
    d = len(stage.space.names)
    base_key = jax.random.PRNGKey(settings.seed)
    ident = _run_identity(stage, settings, fingerprint_extra, provenance)
    fp = _fingerprint(ident)
    opt = optim.make(settings.optimizer, c, nj, d, settings.cma_std)
    start, history, hall = 0, [], []
    state = opt.init(jax.random.fold_in(base_key, INIT_KEY), seeds)
    if resume:
        if ckpt is not None:
            clear_stale_temps(ckpt)  # a write killed mid-way (SIGKILL) left one behind
        if ckpt is None or not ckpt.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at '{ckpt}'")
        z = np.load(ckpt)
        if str(z["fingerprint"]) != fp:
            old = json.loads(str(z["identity"])) if "identity" in z.files else {}
            diff = _differences(old, ident) if old else ["(an older checkpoint: it does not list its settings)"]
            raise ValueError(f"checkpoint '{ckpt}' was written by a run with different settings; refusing "
                             f"to resume. Differences: {'; '.join(diff[:8])}{' ...' if len(diff) > 8 else ''}")
        state = optim.restore(state, z)
        start, history, hall = int(z["generation"]), list(z["history"]), list(z["hall"])
    genes = state["genes"]
    if sharding is not None:
        genes = jax.device_put(genes, sharding)
    bar = None
    if progress:
        try:
            from tqdm.auto import tqdm
            bar = tqdm(total=c.generations, initial=start, desc=f"{opt.name.upper()} {stage.name}", unit="gen",
                       dynamic_ncols=True)
        except ImportError:  # pragma: no cover
            bar = None
    fit, val_best = None, None
    ahead = None if stage.draw_ahead is None else _Ahead(stage, base_key, stages.DRAW_AHEAD)
    pending = []  # generations' (genes of the best, best fitness) not yet copied back
    val_from = len(hall)  # the first generation the progress bar has not scored yet

    def copy_back():  # one copy for every generation since the last
        for g_best, best in jax.device_get(pending):
            hall.append(g_best)
            history.append(best)
        pending.clear()

    t0 = time.perf_counter()
    t_first = None  # after the first generation: its call compiles
    g = start
    with merge.searching():  # seed batching (merge.merging): a run in another thread may share launches
        for g in range(start, c.generations):
            k_sc, k_ga = _gen_keys(base_key, g)
            fit = stage.fitness(genes, k_sc) if ahead is None else ahead.fitness(genes, g)
            pending.append(_best_of(genes, fit))  # one program a generation
            if t_first is None or sync_each_generation:
                copy_back()
                t_first = time.perf_counter() if t_first is None else t_first
            if g + 1 < c.generations:
                state = opt.tell(k_ga, state, fit, g)
                genes = state["genes"]
                if sharding is not None:
                    genes = jax.device_put(genes, sharding)
            done = g + 1
            last = done == c.generations or (stop_after is not None and done >= stop_after)
            if bar is not None:
                # The training draw changes every generation, so its best jumps; the bar shows each
                # generation's best set on the fixed validation scenarios and the running best there,
                # scored EVAL_BATCH generations a call: a call scores that many sets, given one or
                # more (padded); one a generation cost the 2-core CPU's default DRSMC law stage
                # 19-24 % of its time.
                if done - val_from >= stages.EVAL_BATCH or last:
                    copy_back()
                    jv = np.asarray(stage.evaluate(stage_params(stage, jnp.asarray(np.stack(hall[val_from:])))))
                    val_from = len(hall)
                    val_best = np.min(jv if val_best is None else np.vstack([val_best[None], jv]), axis=0)
                    bar.set_postfix_str(f"validation {stage.name} J: gen {done} {_mean_or_inf(jv[-1]):.4g}, "
                                        f"best so far {_mean_or_inf(val_best):.4g} (per joint "
                                        f"{np.array2string(val_best, precision=3)})", refresh=False)
                bar.update(1)
            if ckpt is not None and (done % settings.checkpoint_every == 0 or done == c.generations):
                copy_back()
                save_npz_atomic(ckpt, **{k: np.asarray(v) for k, v in optim.leaves(state).items()},
                                genes=np.asarray(genes), generation=done, history=np.asarray(history),
                                hall=np.asarray(hall), fingerprint=fp, last_fitness=np.asarray(fit),
                                identity=json.dumps(ident, sort_keys=True))
            if last:
                break
        copy_back()
    t_end = time.perf_counter()
    # candidate evaluations a second over the generations after the first, their GA steps included
    n_eval = (len(history) - start - 1) * c.population * settings.n_scenarios
    evals_per_s = n_eval / (t_end - t_first) if t_first is not None and n_eval > 0 else float("nan")
    if bar is not None:
        bar.close()
    if fit is None:  # resumed a finished run
        fit = jnp.asarray(np.load(ckpt)["last_fitness"])
    genes, fit = jax.device_get((genes, fit))
    return GAResult(np.asarray(genes), np.asarray(fit), np.asarray(history), np.asarray(hall), len(history),
                    t_end - t0, evals_per_s)


def _mean_or_inf(J) -> float:
    J = np.asarray(J, float)
    return float(np.mean(J)) if np.all(np.isfinite(J)) else float("inf")
