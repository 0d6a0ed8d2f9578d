"""The closed loop's speed with some modules as they were at an earlier revision, side by
side with the working tree's, in one process (the host's speed drifts, so runs alternate).

    python tools/ab_revision.py --rev 8db8910 --modules td,chain [--controllers drsmc,ladrc]
                                [--batch 1024] [--horizon 1000] [--repeats 3]

Each listed module of drsmc_jax is executed from `git show REV:drsmc_jax/<name>.py` and its
public functions replace the current ones while the old variant is traced (td.fhan and
chain.make_dynamics are looked up at trace time, so both variants share everything else).
The loop is the vmapped scan over the fused plant step, reducing J_e as the GA does.
"""
from __future__ import annotations

import argparse
import contextlib
import subprocess
import time
import types

import drsmc_jax  # noqa: F401  (XLA CPU flag before JAX starts)
import jax
import numpy as np

from drsmc_jax import chain, controllers, linalg, loop, objectives, scalarize, td, tune
from drsmc_jax import config as cfglib
from drsmc_jax.plant import resolve_backend

# What each module's old variant replaces. A `scalarize.shareable` call is jitted, so its trace
# is cached by the function: each variant brings its own (td_update with its own fhan calls,
# linalg's _shared_solve around its own spd_solve), never the other's cached trace.
PATCHED = {"td": (td, ("fhan", "td_update")), "chain": (chain, ("make_dynamics",)),
           "linalg": (linalg, ("spd_solve", "_shared_solve"))}


def old_module(rev: str, name: str) -> types.ModuleType:
    src = subprocess.check_output(["git", "show", f"{rev}:drsmc_jax/{name}.py"], text=True)
    mod = types.ModuleType(f"_old_{name}")
    exec(compile(src, f"<{rev}:drsmc_jax/{name}.py>", "exec"), mod.__dict__)
    cur = PATCHED[name][0]
    for k, v in list(mod.__dict__.items()):  # the state types stay the current ones (scan carries)
        if isinstance(v, type) and issubclass(v, tuple) and hasattr(v, "_fields") \
                and getattr(getattr(cur, k, None), "_fields", None) == v._fields:
            setattr(mod, k, getattr(cur, k))
    if name == "linalg" and not hasattr(mod, "_shared_solve"):  # before the solve was shareable
        def spd_solve_lists(A, b):
            return mod.spd_solve(A, b)
        mod._shared_solve = scalarize.shareable(spd_solve_lists)
    return mod


@contextlib.contextmanager
def patched(olds: dict):
    saved = []
    for name, mod in olds.items():
        cur, attrs = PATCHED[name]
        for a in attrs:
            saved.append((cur, a, getattr(cur, a)))
            setattr(cur, a, getattr(mod, a))
    try:
        yield
    finally:
        for cur, a, f in saved:
            setattr(cur, a, f)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rev", required=True)
    ap.add_argument("--modules", default="td,chain", help=f"among {sorted(PATCHED)}")
    ap.add_argument("--controllers", default="drsmc")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--horizon", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    names = [m for m in args.modules.split(",") if m]
    bad = [m for m in names if m not in PATCHED]
    if bad:
        ap.error(f"--modules: {bad} not among {sorted(PATCHED)}")
    try:
        olds = {m: old_module(args.rev, m) for m in names}
    except subprocess.CalledProcessError:
        ap.error(f"--rev {args.rev!r}: git show found no drsmc_jax/{{{','.join(names)}}}.py there (run inside the repository)")
    cfg = cfglib.load_config()
    arm = resolve_backend(cfglib.arm_from_config(cfg), "fused")
    st = tune.settings_from_config(cfg)
    B, T = args.batch, args.horizon
    q0 = cfglib.q0_from_config(cfg, arm)
    sc = tune.sample_scenarios(jax.random.PRNGKey(0), B, arm, q0, st.train, T * arm.dt)
    red = objectives.law_reducer(arm.dt, T, st.law_w, u_scale=np.asarray(arm.rated_torque))
    sensor = cfglib.sensor_from_config(cfg)
    print(f"jax {jax.__version__}, {jax.devices()[0].platform}, batch {B}, horizon {T}; "
          f"old = drsmc_jax/{{{','.join(names)}}}.py at {args.rev}")
    for name in args.controllers.split(","):
        runs = {}
        for tag in ("old", "new"):
            with patched(olds) if tag == "old" else contextlib.nullcontext():
                ctrl = controllers.make(name, arm)
                p0 = cfglib.default_gains(cfg, ctrl, arm.nj, arm)
                params = jax.tree_util.tree_map(lambda x: np.broadcast_to(x, (B,) + np.shape(x)), p0)
                f = jax.jit(jax.vmap(loop.make_rollout(arm, ctrl, T, sensor=sensor, reducer=red)))
                t0 = time.perf_counter()
                out = jax.block_until_ready(f(params, sc))
                runs[tag] = (f, params, out)
                print(f"{name:<6} {tag}: compile+run {time.perf_counter() - t0:6.1f} s", flush=True)
        J_old, J_new = (np.asarray(runs[t][2][0][0]) for t in ("old", "new"))
        ok = np.isfinite(J_old) & np.isfinite(J_new)
        rels = np.abs(J_new - J_old)[ok] / np.maximum(np.abs(J_old[ok]), 1e-12)
        rel = float(rels.max()) if ok.any() else float("nan")
        n_far = int(np.sum(rels > 1e-6))
        secs = {"old": [], "new": []}
        for _ in range(args.repeats):  # alternate, so drift falls on both
            for tag in ("old", "new"):
                f, params, _ = runs[tag]
                t0 = time.perf_counter()
                jax.block_until_ready(f(params, sc))
                secs[tag].append(time.perf_counter() - t0)
        best = {t: min(v) for t, v in secs.items()}
        for t in ("old", "new"):
            print(f"{name:<6} {t}: best of {args.repeats} {best[t]:7.3f} s = {B * T / best[t]:12,.0f} steps/s "
                  f"(all: {', '.join(f'{s:.3f}' for s in secs[t])})")
        print(f"{name:<6} new / old speed {best['old'] / best['new']:.3f}x; J_e max rel difference {rel:.2e}, median "
              f"{float(np.median(rels)):.1e}, {n_far} of {rels.size} rollout-joints above 1e-6; "
              f"diverged {int(np.sum(runs['old'][2][1]))} / {int(np.sum(runs['new'][2][1]))}")


if __name__ == "__main__":
    main()
