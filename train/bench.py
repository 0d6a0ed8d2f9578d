"""Closed-loop throughput on the current JAX device, beside MuJoCo C's plant-only rate.

    python -m train.bench [--batches 64,256,1024,4096] [--horizon 1000] [--controller pid]

Steps/s counts control steps x batch elements (one control step = n_substeps
physics steps; default 1). MuJoCo C is measured in the same process on the
same host: mj_step through mujoco.rollout with one thread, and with one thread
per core, applying torques through qfrc_applied (no controller, no friction
model: a lower bound on the work the closed loop does).
"""
from __future__ import annotations

import json
import os
import platform
import time

import drsmc_jax  # noqa: F401  (sets the CPU XLA flag before JAX starts)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, signals
from drsmc_jax.loop import Scenario, make_rollout
from train.common import base_parser


def bench_closed_loop(arm, ctrl, params, q0, batch: int, horizon: int, sensor, repeats: int = 3):
    run = make_rollout(arm, ctrl, horizon, sensor=sensor, record=("q",))
    f = jax.jit(jax.vmap(run, in_axes=(None, 0)))
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    refs = signals.random_references(jax.random.PRNGKey(1), batch, arm.nj)
    refs = refs._replace(offset=refs.offset + q0)
    dist = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), signals.no_disturbance(arm.nj))
    sc = Scenario(refs, dist, keys, jnp.broadcast_to(q0, (batch, arm.nj)))
    t0 = time.perf_counter()
    lowered = f.lower(params, sc)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(params, sc))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(params, sc))
        times.append(time.perf_counter() - t0)
    n_div = int(np.sum(np.asarray(out.diverged)))
    return batch * horizon / float(np.median(times)), compile_s, n_div


def bench_mujoco_c(arm, nthread: int, batch: int, nstep: int, q0) -> float:
    m = arm.mj_model
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros((batch, mujoco.mj_stateSize(m, spec)))
    d = mujoco.MjData(m)
    d.qpos[:] = q0
    mujoco.mj_getState(m, d, state[0], spec)
    state[:] = state[0]
    rng = np.random.default_rng(0)
    tau = rng.uniform(-1, 1, (batch, nstep, m.nv)) * arm.rated_torque * 0.2
    kw = dict(control_spec=int(mujoco.mjtState.mjSTATE_QFRC_APPLIED), skip_checks=False)
    mj_rollout.rollout(m, datas, state, tau[:, :10], **kw)  # warm the pool
    t0 = time.perf_counter()
    mj_rollout.rollout(m, datas, state, tau, **kw)
    return batch * nstep * arm.n_substeps / (time.perf_counter() - t0) / arm.n_substeps


def main(argv=None):
    p = base_parser(__doc__)
    p.add_argument("--batches", default="64,256,1024,4096")
    p.add_argument("--horizon", type=int, default=1000, help="control steps per rollout")
    p.add_argument("--controller", default="pid", help="comma list of registered controllers, or 'all'")
    p.add_argument("--c-batch", type=int, default=256, help="rollouts for the MuJoCo C figures")
    p.add_argument("--json", default=None, help="also write results to this JSON file")
    args = p.parse_args(argv)
    cfg = cfglib.load_config(args.config, args.set)
    arm = cfglib.arm_from_config(cfg)
    q0 = jnp.asarray(cfglib.q0_from_config(cfg, arm), jnp.zeros(0).dtype)
    sensor = cfglib.sensor_from_config(cfg)
    names = controllers.names() if args.controller == "all" else args.controller.split(",")
    batches = [int(b) for b in args.batches.split(",")]
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), jax {jax.__version__}, mujoco {mujoco.__version__}, "
          f"dtype {jnp.zeros(0).dtype}, host {platform.node()} with {os.cpu_count()} cores")
    print(f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; horizon {args.horizon} control steps, "
          f"{arm.n_substeps} substep(s), friction '{arm.friction}'")
    results = {"device": f"{dev.platform}:{dev.device_kind}", "jax": jax.__version__, "horizon": args.horizon,
               "closed_loop": [], "mujoco_c": {}}
    c1 = bench_mujoco_c(arm, 1, args.c_batch, args.horizon, np.asarray(q0))
    ncores = os.cpu_count() or 1
    call = bench_mujoco_c(arm, ncores, max(args.c_batch, 4 * ncores), args.horizon, np.asarray(q0))
    results["mujoco_c"] = {"single_thread": c1, "all_cores": call, "threads": ncores}
    print(f"MuJoCo C plant-only (mujoco.rollout): 1 thread {c1:,.0f} steps/s; {ncores} threads {call:,.0f} steps/s")
    print(f"{'controller':<10}{'batch':>8}{'steps/s':>16}{'vs C 1-thread':>15}{'vs C all':>10}{'compile [s]':>13}{'diverged':>10}")
    for name in names:
        ctrl = controllers.make(name, arm)
        params = cfglib.default_gains(cfg, ctrl, arm.nj)
        for b in batches:
            sps, comp, ndiv = bench_closed_loop(arm, ctrl, params, q0, b, args.horizon, sensor)
            results["closed_loop"].append({"controller": name, "batch": b, "steps_per_s": sps,
                                           "compile_s": comp, "diverged": ndiv})
            print(f"{name:<10}{b:>8}{sps:>16,.0f}{sps / c1:>14.2f}x{sps / call:>9.2f}x{comp:>13.1f}{ndiv:>10}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return results


if __name__ == "__main__":
    main()
