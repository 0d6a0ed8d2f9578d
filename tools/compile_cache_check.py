"""Compiles of a tiny DRSMC pipeline run for seed 0 and then seed 1 in one process: how many
programs compile, for how long, and how many the compilation cache reads back.

    python tools/compile_cache_check.py                                     # no cache
    JAX_COMPILATION_CACHE_DIR=/tmp/xla python tools/compile_cache_check.py  # with one
    python tools/compile_cache_check.py --seeds 0 --no-ahead                # seed 0, tune.api.PRECOMPILE off

Calls train.pipeline.main, not the command, so the cache is on only where the variable says so.
"""
import argparse
import collections
import sys
import time

import drsmc_jax  # noqa: F401  (XLA CPU flag before JAX starts)
import jax

from train import pipeline

TINY = ["--controller", "drsmc", "--no-progress", "--set", "tune.generations=2", "--set", "tune.population=8",
        "--set", "tune.restarts=1", "--set", "tune.guard_noise_seeds=1"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1", help="tuning seeds, run one after another")
    ap.add_argument("--no-ahead", action="store_true", help="no compiles ahead (tune.api.PRECOMPILE off)")
    args = ap.parse_args()
    from drsmc_jax.tune import api
    api.PRECOMPILE = not args.no_ahead
    events = collections.defaultdict(list)
    jax.monitoring.register_event_duration_secs_listener(lambda name, secs, **kw: events[name].append(secs))
    jax.monitoring.register_event_listener(lambda name, **kw: events[name].append(0.0))
    for seed in [int(x) for x in args.seeds.split(",")]:
        events.clear()
        t0 = time.perf_counter()
        pipeline.main(TINY + ["--out", f"/tmp/compile_cache_check/seed{seed}", "--set", f"tune.seed={seed}"])
        wall = time.perf_counter() - t0
        for name, v in sorted(events.items()):
            if "compile" in name or "cache" in name:
                print(f"seed {seed}: {name}: n={len(v)} total={sum(v):.1f}s", file=sys.stderr)
        print(f"seed {seed}: pipeline wall {wall:.1f}s (compiles ahead {'on' if api.PRECOMPILE else 'off'})",
              file=sys.stderr)


if __name__ == "__main__":
    main()
