"""Closed-loop throughput on the current JAX device, beside MuJoCo C's plant-only rate.

    python -m train.bench [--batches 64,256,1024,4096] [--horizon 1000] [--controller pid|all]
    python -m train.bench --ga --skip-loop --controller drsmc [--config configs/paper.toml]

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


def bench_closed_loop(arm, ctrl, params, q0, batch: int, horizon: int, sensor, repeats: int = 3, actuator=None):
    run = make_rollout(arm, ctrl, horizon, sensor=sensor, record=("q",), actuator=actuator)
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


def bench_ga(arm, cfg, name: str, repeats: int = 3) -> dict:
    """Seconds per GA generation (fitness of the whole population plus the GA step) of
    the ESO and law stages at the config's budget, after compilation."""
    from drsmc_jax import ga, tuning
    settings = tuning.settings_from_config(cfg)
    stages = []
    if name in ("ladrc", "drsmc"):
        stages.append(("eso", tuning.eso_stage(arm, cfg, name, settings)))
    stages.append(("law", tuning.law_stage(arm, cfg, name, settings)))
    out = {}
    c = settings.ga
    step = jax.jit(lambda k, g, f, i: ga.ga_step(k, g, f, i, c))
    for tag, st in stages:
        genes = ga.init_population(jax.random.PRNGKey(0), c.population, arm.nj, len(st.space.names))
        t0 = time.perf_counter()
        f = jax.block_until_ready(st.fitness(genes, jax.random.PRNGKey(1)))
        g2 = jax.block_until_ready(step(jax.random.PRNGKey(2), genes, f, 0))
        compile_s = time.perf_counter() - t0
        times = []
        for r in range(repeats):
            t0 = time.perf_counter()
            f = st.fitness(g2, jax.random.PRNGKey(3 + r))
            g2 = jax.block_until_ready(step(jax.random.PRNGKey(9 + r), g2, f, r + 1))
            times.append(time.perf_counter() - t0)
        sec = float(np.median(times))
        out[tag] = {"seconds_per_generation": sec, "compile_s": compile_s,
                    "candidate_evals_per_s": c.population * settings.n_scenarios / sec}
    total = sum(v["seconds_per_generation"] for v in out.values()) * c.generations
    # pipeline: + a joint fine-tune of generations // 3 under J_e
    total += out["law"]["seconds_per_generation"] * max(2, c.generations // 3)
    out["pipeline_estimate_s"] = total
    return out


def main(argv=None):
    p = base_parser(__doc__)
    p.add_argument("--batches", default="64,256,1024,4096")
    p.add_argument("--horizon", type=int, default=1000, help="control steps per rollout")
    p.add_argument("--controller", default="pid", help="comma list of registered controllers, or 'all'")
    p.add_argument("--c-batch", type=int, default=256, help="rollouts for the MuJoCo C figures")
    p.add_argument("--json", default=None, help="also write results to this JSON file")
    p.add_argument("--ga", action="store_true",
                   help="also time GA generations at the config's [tune] budget (e.g. --config configs/paper.toml)")
    p.add_argument("--skip-loop", action="store_true", help="skip the closed-loop table (with --ga)")
    p.add_argument("--actuator", default="ideal", help="comma list: ideal, mlp (the actuation network in the loop)")
    p.add_argument("--net", default=None, help="actuation network weights for 'mlp' (default: random weights, "
                   "same cost)")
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
    if not args.skip_loop:
        print(f"{'controller':<10}{'batch':>8}{'steps/s':>16}{'vs C 1-thread':>15}{'vs C all':>10}{'compile [s]':>13}{'diverged':>10}")
    acts = {}
    for a in args.actuator.split(","):
        if a == "ideal":
            acts[a] = None
        elif a == "mlp":
            from drsmc_jax import actuation_net as an
            if args.net:
                net = an.load(args.net, arm.nj)
            else:
                net = an.ActuationNet(an.init_params(jax.random.PRNGKey(0), arm.nj), an.Norm(
                    jnp.zeros((arm.nj, 2 * an.HISTORY)), jnp.ones((arm.nj, 2 * an.HISTORY)), jnp.zeros(arm.nj),
                    jnp.ones(arm.nj)), an.HISTORY, 1.0 / arm.dt, arm.joint_names)
            acts[a] = an.mlp_actuator(net, arm.rated_torque)
        else:
            raise SystemExit(f"error: unknown actuator {a!r} (ideal, mlp)")
    for name in ([] if args.skip_loop else names):
        ctrl = controllers.make(name, arm)
        params = cfglib.default_gains(cfg, ctrl, arm.nj)
        for aname, act in acts.items():
            label = name if aname == "ideal" else f"{name}+{aname}"
            for b in batches:
                sps, comp, ndiv = bench_closed_loop(arm, ctrl, params, q0, b, args.horizon, sensor, actuator=act)
                results["closed_loop"].append({"controller": name, "actuator": aname, "batch": b,
                                               "steps_per_s": sps, "compile_s": comp, "diverged": ndiv})
                print(f"{label:<10}{b:>8}{sps:>16,.0f}{sps / c1:>14.2f}x{sps / call:>9.2f}x{comp:>13.1f}{ndiv:>10}",
                      flush=True)
    if args.ga:
        t = cfg["tune"]
        T = int(round(float(t["horizon_s"]) / arm.dt))
        print(f"GA at population {t['population']}, {t['n_scenarios']} scenarios/candidate, {T}-step rollouts, "
              f"{t['generations']} generations:")
        print(f"{'controller':<10}{'stage':>6}{'s/generation':>14}{'candidate-evals/s':>19}{'steps/s':>14}{'compile [s]':>13}")
        results["ga"] = {}
        for name in names:
            r = bench_ga(arm, cfg, name)
            results["ga"][name] = r
            for tag in ("eso", "law"):
                if tag in r:
                    v = r[tag]
                    print(f"{name:<10}{tag:>6}{v['seconds_per_generation']:>14.3f}{v['candidate_evals_per_s']:>19,.0f}"
                          f"{v['candidate_evals_per_s'] * T:>14,.0f}{v['compile_s']:>13.1f}", flush=True)
            print(f"{name:<10} estimated pipeline time (ESO + law + fine-tune, {t['generations']} generations): "
                  f"{r['pipeline_estimate_s']:.0f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return results


if __name__ == "__main__":
    main()
