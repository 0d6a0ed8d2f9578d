"""Does drawing the sensor noise ahead speed up the CPU scan? The vmapped scan over the fused
plant step (reducing J_e, as the GA does) with the noise drawn inside each step (the default:
on the CPU each draw is two 5-round threefry while loops, most of the step's counted kernels),
all ahead of the scan, or ahead in chunks of --chunk steps, side by side in one process.

    python tools/noise_ahead.py [--controllers pid,drsmc] [--batch 1024] [--horizon 500] [--chunk 50]

Prints steps/s, kernels per step (of the inner loop where chunked: the draw runs once a chunk) and a MuJoCo C single-thread run beside each controller.
The noise is the same numbers each way (fold_in(key, step)); J_e may differ by float32
round-off, since XLA fuses the rest differently.
"""
from __future__ import annotations

import argparse
import time

import drsmc_jax  # noqa: F401  (XLA CPU flag before JAX starts)
import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, loop, objectives, tune
from train import bench


def rollout_ahead(arm, ctrl, sensor, reducer, horizon: int, chunk: int):
    """make_rollout(..., reducer=) with the noise drawn ahead: all of it (chunk 0) or per chunk."""
    init, step, sens = loop._make_step(arm, ctrl, sensor, None, loop.Q_BOUND, loop.DQ_BOUND, None)

    def run(params, sc):
        def body(carry, x):
            k, noise = x
            inner, acc = carry
            inner, rec = step(params, sc, inner, k, noise)
            return (inner, reducer.update(acc, rec, k)), None

        def steps(carry, ks):
            noise = jax.vmap(lambda k: sens.draw(sc.key, k, sc.q0))(ks)
            return jax.lax.scan(body, carry, (ks, noise))[0], None

        carry = (init(params, sc), reducer.init(arm.nj, sc.q0.dtype))
        if chunk:
            carry, _ = jax.lax.scan(steps, carry, jnp.arange(horizon).reshape(-1, chunk))
        else:
            carry, _ = steps(carry, jnp.arange(horizon))
        inner, acc = carry
        return reducer.finalize(acc), inner[-1]

    return run


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--controllers", default="pid,drsmc")
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--horizon", type=int, default=500)
    ap.add_argument("--chunk", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    if a.chunk <= 0 or a.horizon % a.chunk:
        raise SystemExit(f"error: --chunk must be positive and divide --horizon {a.horizon}, got {a.chunk}")
    cfg = cfglib.load_config()
    arm = cfglib.arm_from_config(cfg)
    q0 = jnp.asarray(cfglib.q0_from_config(cfg, arm), jnp.float32)
    sensor = cfglib.sensor_from_config(cfg)
    law_w = tune.settings_from_config(cfg).law_w
    B, T = a.batch, a.horizon
    sc = bench.bench_scenarios(arm, q0, B)
    print(f"device {jax.devices()[0].platform}, jax {jax.__version__}, batch {B}, horizon {T}")
    for name in a.controllers.split(","):
        ctrl = controllers.make(name, arm)
        params = cfglib.default_gains(cfg, ctrl, arm.nj, arm)
        red = objectives.law_reducer(arm.dt, T, law_w, u_scale=np.asarray(arm.rated_torque))
        variants = {"in the step": loop.make_rollout(arm, ctrl, T, sensor=sensor, reducer=red),
                    "all ahead": rollout_ahead(arm, ctrl, sensor, red, T, 0),
                    f"ahead per {a.chunk}": rollout_ahead(arm, ctrl, sensor, red, T, a.chunk)}
        compiled, times, outs = {}, {k: [] for k in variants}, {}
        for lab, run in variants.items():
            compiled[lab] = jax.jit(jax.vmap(run, in_axes=(None, 0))).lower(params, sc).compile()
            outs[lab] = jax.block_until_ready(compiled[lab](params, sc))
        for _ in range(a.repeats):  # alternate: the host's speed drifts over minutes
            for lab, f in compiled.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(params, sc))
                times[lab].append(time.perf_counter() - t0)
        c1 = bench.bench_mujoco_c(arm, 1, 256, T, np.asarray(q0))
        print(f"{name}: MuJoCo C 1 thread {c1:,.0f} steps/s")
        for lab, f in compiled.items():
            sps = B * T / float(np.median(times[lab]))
            k, _ = bench.loop_kernels(f.as_text(), T if lab != f"ahead per {a.chunk}" else a.chunk)
            j0, j1 = (np.asarray(jax.tree_util.tree_leaves(o[0])[0], float) for o in (outs["in the step"], outs[lab]))
            d = float(np.max(np.abs(j1 - j0) / np.maximum(np.abs(j0), 1e-12)))
            same_div = bool(np.array_equal(np.asarray(outs["in the step"][1]), np.asarray(outs[lab][1])))
            print(f"  noise {lab:<14}{sps:>12,.0f} steps/s {sps / c1:>6.2f}x C   kernels/step "
                  f"{'?' if k is None else f'{k:.0f}':>4}   J_e vs in the step: max rel. diff {d:.2g}, "
                  f"divergence flags {'equal' if same_div else 'DIFFER'}", flush=True)


if __name__ == "__main__":
    main()
