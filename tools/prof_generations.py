"""Where a tuning run's generations spend their time: `train.pipeline` with run_search timed,
each generation's wall time and its fitness's own (blocked), and the GA's bookkeeping calls.

    python tools/prof_generations.py --controller drsmc --no-progress --out /tmp/prof [--set ...]

Prints `[prof]` lines at the end: per stage the search's seconds, per generation the median wall
time and the median time outside the fitness (keys, best-of, the optimiser's step, checkpoints).
The blocking adds a sync a generation, so totals are a little above an unprofiled run's.
"""
import time

import drsmc_jax  # noqa: F401  (XLA CPU flag before JAX starts)
import jax
import numpy as np

from drsmc_jax import optim
from drsmc_jax.tune import api, search

T, STARTS = {}, []


def timed(name, f, block=True):
    def w(*a, **k):
        t = time.perf_counter()
        if name == "fitness":
            STARTS.append(t)
        r = f(*a, **k)
        if block:
            jax.block_until_ready(r)
        T.setdefault(name, []).append(time.perf_counter() - t)
        return r
    return w


_run = search.run_search


def run_search(stage, settings, **kw):
    stage = stage._replace(fitness=timed("fitness", stage.fitness))
    t = time.perf_counter()
    r = _run(stage, settings, **kw)
    T.setdefault("run_search", []).append(time.perf_counter() - t)
    print(f"[prof] {stage.name}: gens {r.generations_run}, run_search {T['run_search'][-1]:.2f}s", flush=True)
    return r


def main():
    search.run_search = api.run_search = run_search
    search.save_npz_atomic = timed("save", search.save_npz_atomic, block=False)
    make = optim.make
    search.optim.make = lambda *a, **k: (lambda o: o._replace(tell=timed("tell", o.tell)))(make(*a, **k))
    from train import common, pipeline
    t0 = time.perf_counter()
    try:
        common.entry(pipeline.main)
    except SystemExit:
        pass
    print(f"[prof] wall {time.perf_counter() - t0:.1f}s")
    if len(STARTS) > 1:
        gap = np.diff(STARTS)
        out = gap - np.array(T["fitness"][:-1])
        print(f"[prof] per gen: wall median {1e3 * np.median(gap):.2f}ms, outside fitness median "
              f"{1e3 * np.median(out):.2f}ms, p90 {1e3 * np.percentile(out, 90):.2f}ms")
    for k, v in T.items():
        v = np.array(v)
        print(f"[prof] {k:10s} n={len(v):4d} total {v.sum():7.2f}s  median {1e3 * np.median(v):8.2f}ms")


if __name__ == "__main__":
    main()
