"""How far the named guard's rows move between sensor-noise seeds, at each controller's defaults.

    python tools/guard_noise_spread.py [--seeds 8] [--controllers drsmc,pid,smc,ladrc] [--set k=v ...]

The guard scores its rows on noise seed 0 alone, so a rise smaller than this spread is not
resolved by one seed; tune.guard_rise_max is chosen against it (README, 'Named guard scenarios').
"""
from __future__ import annotations

import argparse

import drsmc_jax  # noqa: F401  (sets the CPU XLA flag before JAX starts)
import jax
import numpy as np

from drsmc_jax import config as cfglib, controllers, tune
from drsmc_jax.tune.api import NamedChecks


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--controllers", default="drsmc,pid,smc,ladrc")
    p.add_argument("--config", default=None)
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args(argv)
    cfg = cfglib.load_config(a.config, a.set)
    arm = cfglib.arm_from_config(cfg)
    settings = tune.settings_from_config(cfg)
    if not settings.guard_scenarios:
        raise SystemExit("tune.guard_scenarios is empty: nothing to measure")
    print(f"named guard rows at the defaults over sensor-noise seeds 0-{a.seeds - 1}: "
          "(max - min) / seed 0's value, per joint [%]")
    for c in a.controllers.split(","):
        checks = NamedChecks(arm, cfg, settings, c)
        p1 = jax.tree_util.tree_map(lambda v: np.asarray(v)[None],
                                    cfglib.default_gains(cfg, controllers.make(c, arm), arm.nj, arm))
        v = np.stack([checks.with_noise_seed(k)(p1)[0] for k in range(a.seeds)])  # (seeds, rows, nj)
        spread = 100 * (v.max(0) - v.min(0)) / v[0]
        print(c)
        for (name, metric), row in zip(checks.rows, spread):
            print(f"  {name:>14} {metric:<5} " + " ".join(f"{x:6.2f}" for x in row) + f"   max {row.max():.2f}")


if __name__ == "__main__":
    main()
