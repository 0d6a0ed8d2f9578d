"""Compiles of a tiny DRSMC pipeline run for seed 0 and then seed 1 in one process: how many
programs compile, for how long, and how many the compilation cache reads back.

    python tools/compile_cache_check.py                                     # no cache
    JAX_COMPILATION_CACHE_DIR=/tmp/xla python tools/compile_cache_check.py  # with one
    python tools/compile_cache_check.py --seeds 0 --no-ahead                # seed 0, tune.api.PRECOMPILE off
    python tools/compile_cache_check.py --seeds 0 --controller all --ahead-stages on [--no-next]
        # four pipelines, the stages' fitness [and not the next controller's programs] ahead

Calls train.pipeline.main, not the command, so the cache is on only where the variable says so.
"""
import argparse
import collections
import sys
import time

import drsmc_jax  # noqa: F401  (XLA CPU flag before JAX starts)
import jax

from train import pipeline

TINY = ["--no-progress", "--set", "tune.generations=2", "--set", "tune.population=8",
        "--set", "tune.restarts=1", "--set", "tune.guard_noise_seeds=1"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,1", help="tuning seeds, run one after another")
    ap.add_argument("--no-ahead", action="store_true", help="no compiles ahead (tune.api.PRECOMPILE off)")
    ap.add_argument("--controller", default="drsmc", help="a controller, or all")
    ap.add_argument("--no-next", action="store_true", help="with --controller all: the next controller's "
                    "programs not compiled ahead (tune.pipeline's `then` dropped)")
    ap.add_argument("--ahead-stages", default="auto", choices=("auto", "on", "off"),
                    help="tune.api.AHEAD_STAGES: the stages' fitness (and the next controller) ahead too")
    args = ap.parse_args()
    from drsmc_jax import tune
    from drsmc_jax.tune import api
    api.PRECOMPILE = not args.no_ahead
    api.AHEAD_STAGES = {"auto": "auto", "on": True, "off": False}[args.ahead_stages]
    if args.no_next:
        whole = tune.pipeline
        tune.pipeline = lambda *a, then=None, **k: whole(*a, **k)
    events = collections.defaultdict(list)
    jax.monitoring.register_event_duration_secs_listener(lambda name, secs, **kw: events[name].append(secs))
    jax.monitoring.register_event_listener(lambda name, **kw: events[name].append(0.0))
    for seed in [int(x) for x in args.seeds.split(",")]:
        events.clear()
        t0 = time.perf_counter()
        pipeline.main(TINY + ["--controller", args.controller, "--out", f"/tmp/compile_cache_check/seed{seed}",
                              "--set", f"tune.seed={seed}"])
        wall = time.perf_counter() - t0
        for name, v in sorted(events.items()):
            if "compile" in name or "cache" in name:
                print(f"seed {seed}: {name}: n={len(v)} total={sum(v):.1f}s", file=sys.stderr)
        ahead = f"{'on' if api.PRECOMPILE else 'off'}, stages {args.ahead_stages}"
        print(f"seed {seed}: {args.controller} pipeline wall {wall:.1f}s (compiles ahead {ahead}"
              f"{', not the next' if args.no_next else ''})", file=sys.stderr)


if __name__ == "__main__":
    main()
