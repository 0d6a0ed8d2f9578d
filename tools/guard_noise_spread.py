"""How far the named guard's rows move between sensor-noise seeds, at each controller's defaults.

    python tools/guard_noise_spread.py [--seeds 8] [--controllers drsmc,pid,smc,ladrc] [--set k=v ...]
    python tools/guard_noise_spread.py --controllers drsmc --gains A.json [B.json ...]

The guard scores each row as its mean over noise seeds 0 .. tune.guard_noise_seeds - 1. The
first form prints each row's spread at the defaults; the second the paired question the guard
asks: each file's rise over the defaults on the same noise seed, per seed, and whether the
guard's verdict on the rows (each row's mean no worse, each joint within tune.guard_rise_max)
holds on each seed and on the seeds' mean (README, 'Named guard scenarios').
"""
from __future__ import annotations

import argparse

import drsmc_jax  # noqa: F401  (sets the CPU XLA flag before JAX starts)
import jax
import numpy as np

from drsmc_jax import config as cfglib, controllers, tune
from drsmc_jax.tune.api import NamedChecks
from drsmc_jax.tune.selection import rows_pass


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--controllers", default="drsmc,pid,smc,ladrc")
    p.add_argument("--config", default=None)
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1 "
                   "(the guard uses 0 .. tune.guard_noise_seeds - 1; later ones are held out)")
    p.add_argument("--gains", nargs="+", default=[], help="gains files to compare with the defaults, paired by seed")
    a = p.parse_args(argv)
    cfg = cfglib.load_config(a.config, a.set)
    arm = cfglib.arm_from_config(cfg)
    settings = tune.settings_from_config(cfg)
    if not settings.guard_scenarios:
        raise SystemExit("tune.guard_scenarios is empty: nothing to measure")
    if a.gains:
        return paired(a, cfg, arm, settings)
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    print(f"named guard rows at the defaults over sensor-noise seeds {seeds[0]}-{seeds[-1]}: "
          f"(max - min) / seed {seeds[0]}'s value, per joint [%]")
    for c in a.controllers.split(","):
        checks = NamedChecks(arm, cfg, settings, c)
        p1 = jax.tree_util.tree_map(lambda v: np.asarray(v)[None],
                                    cfglib.default_gains(cfg, controllers.make(c, arm), arm.nj, arm))
        v = np.stack([checks.with_noise_seed(k)(p1)[0] for k in seeds])  # (seeds, rows, nj)
        spread = 100 * (v.max(0) - v.min(0)) / v[0]
        print(c)
        for (name, metric), row in zip(checks.rows, spread):
            print(f"  {name:>14} {metric:<5} " + " ".join(f"{x:6.2f}" for x in row) + f"   max {row.max():.2f}")


def paired(a, cfg, arm, settings):
    from drsmc_jax.gains import load_gains
    if "," in a.controllers:
        raise SystemExit("--gains compares files of one controller: pass --controllers NAME")
    c = a.controllers
    ctrl = controllers.make(c, arm)
    plist = [cfglib.default_gains(cfg, ctrl, arm.nj, arm)] + [load_gains(f, ctrl, arm) for f in a.gains]
    stacked = jax.tree_util.tree_map(lambda *v: np.stack([np.asarray(x) for x in v]), *plist)
    checks = NamedChecks(arm, cfg, settings, c)
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    v = np.stack([checks.with_noise_seed(k)(stacked) for k in seeds])  # (seeds, 1 + files, rows, nj)
    rmax = settings.guard_rise_max
    held = checks.guarded  # the rows the guard holds (chattering only with tune.guard_chattering)
    print(f"paired against the defaults, sensor-noise seeds {seeds[0]}-{seeds[-1]}: rise = file / defaults - 1 on the "
          f"same seed [%]; guard bound per joint {100 * rmax:g} %")
    for i, f in enumerate(a.gains, 1):
        rise = 100 * (v[:, i] / v[:, 0] - 1)  # (seeds, rows, nj)
        mean_rise = 100 * (v[:, i].mean(-1) / v[:, 0].mean(-1) - 1)  # (seeds, rows)
        ok = rows_pass(v[:, i][:, held], v[:, 0][:, held], rmax)  # (seeds,): the guard's rule on each seed
        mean_ok = bool(rows_pass(v[:, i].mean(0)[held], v[:, 0].mean(0)[held], rmax))
        print(f"{f}: the rows' verdict passes on {int(ok.sum())} of {a.seeds} seeds one by one "
              f"(seed {seeds[0]}: {'pass' if ok[0] else 'fail'}); on their mean: {'pass' if mean_ok else 'fail'}")
        print(f"  {'row':>20}  {'all seeds':>9}  {'mean over joints: first / min / max':>36}   per joint, first seed [min, max]")
        for r, (name, metric) in enumerate(checks.rows):
            m = mean_rise[:, r]
            pooled = 100 * (v[:, i, r].mean() / v[:, 0, r].mean() - 1)  # the mean over seeds and joints
            joints = " ".join(f"{rise[0, r, j]:+6.1f}[{rise[:, r, j].min():+.1f},{rise[:, r, j].max():+.1f}]"
                              for j in range(arm.nj))
            print(f"  {name + ' ' + metric:>20}  {pooled:+9.2f}  {m[0]:+11.2f} / {m.min():+6.2f} / {m.max():+6.2f}          {joints}"
                  + ("" if held[r] else "   (reported, not guarded)"))


if __name__ == "__main__":
    main()
