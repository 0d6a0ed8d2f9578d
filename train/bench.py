"""Closed-loop throughput on the current JAX device, beside MuJoCo C's plant-only rate.

    python -m train.bench [--batches 64,256,1024,4096] [--horizon 1000] [--controller pid|all]
    python -m train.bench --ga --skip-loop --controller drsmc [--config configs/paper.toml]
    python -m train.bench --grad --skip-loop --controller drsmc --batches 1600 --horizon 2000 \\
        [--config configs/paper.toml]
    python -m train.bench --unroll 1,4 --batches 400,1600   # lax.scan unroll side by side
    python -m train.bench --search --skip-loop --controller pid [--search-seeds 2] [--config configs/paper.toml]

Steps/s counts control steps x batch elements (one control step = n_substeps
physics steps; default 1). MuJoCo C is measured in the same process on the
same host: mj_step through mujoco.rollout with one thread, and with one thread
per core, applying torques through qfrc_applied (no controller, no friction
model: a lower bound on the work the closed loop does). "vs C 1-thread" divides
each row by a single-thread C run made right before that row (the host's speed
drifts over minutes; the header's figures are from the start).

Each closed-loop row also gives the kernels XLA launches per control step (the
non-trivial instructions of the scan's loop body, from the compiled HLO) and
the executable's temporary buffer size; --grad times jax.value_and_grad of the
law stage's own smooth, checkpointed refinement loss (tune.law_stage(...).loss,
summed over a population of batch / n_scenarios candidates) beside its forward.
"""
from __future__ import annotations

from train import common


def build_parser():
    p = common.base_parser(__doc__, prog="python -m train.bench")
    p.add_argument("--batches", default="64,256,1024,4096", help="comma list of batch sizes (rollouts side by side)")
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
    p.add_argument("--unroll", default="1", help="comma list of lax.scan unroll factors for the closed-loop "
                   "table (the first also for --ga)")
    p.add_argument("--backends", default="mjx,fused",
                   help="comma list of plant steps measured side by side (mjx, fused; 'fused' is skipped where "
                   "the model is outside it)")
    p.add_argument("--loops", default="scan,fused",
                   help="comma list of closed loops measured side by side on the fused plant step: scan (vmapped "
                   "lax.scan), fused (drsmc_jax/fused.py; one Pallas kernel on a GPU); MJX rows use scan")
    p.add_argument("--search", action="store_true",
                   help="time whole law-stage searches (tune.run_search) at the config's [tune] budget: a copy "
                   "back each generation (as before 2026-12-22) vs the default, alternated in one process")
    p.add_argument("--search-seeds", type=int, default=1,
                   help="with --search: tuning seeds searching at once in threads, their kernel launches merged "
                   "(as train.reproduce runs them on a GPU)")
    p.add_argument("--grad", action="store_true",
                   help="time forward vs jax.value_and_grad of the smooth law loss at each --batches, --horizon")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import dataclasses  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import time  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import rollout as mj_rollout  # noqa: E402

from drsmc_jax import config as cfglib  # noqa: E402
from drsmc_jax import controllers, fused, io_util, objectives, signals, tune  # noqa: E402
from drsmc_jax.loop import Scenario, make_rollout  # noqa: E402
from drsmc_jax.plant import resolve_backend  # noqa: E402


_TRIVIAL = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast", "after-all", "partition-id",
            "replica-id", "opt-barrier", "add-dependency"}


def _computations(hlo: str) -> dict:
    """{computation name: [(opcode, line)]} of an HLO module's text."""
    comps, cur = {}, None
    for line in hlo.splitlines():
        if not line.startswith((" ", "\t")) and line.rstrip().endswith("{"):
            m = re.match(r"(?:ENTRY )?%?([\w.\-]+)", line)
            cur = m.group(1) if m else None
            comps[cur] = []
        elif cur is not None and " = " in line:
            rhs = line.split(" = ", 1)[1]
            # the opcode is the word right before the first '(' that follows the result shape
            m = re.search(r"(?:^|[\s}\]])([a-z][a-z0-9\-]*)\(", rhs)
            if m:
                comps[cur].append((m.group(1), line))
    return comps


def loop_kernels(hlo: str, horizon: int):
    """Kernel-launching instructions per control step: those of the while body whose known
    trip count is `horizon` (divided by the scan's unroll), counting into called (non-fused)
    computations and nested loops. Returns (kernels per step, {opcode: count}) or (None, {})."""
    comps = _computations(hlo)
    body, trips = None, None
    for ops in comps.values():
        for op, line in ops:
            if op == "while":
                m = re.search(r'known_trip_count"?\s*[:=]\s*\{\s*"?n"?\s*[:=]\s*"?(\d+)', line)
                b = re.search(r"body=%?([\w.\-]+)", line)
                if m and b and horizon % int(m.group(1)) == 0 and (trips is None or int(m.group(1)) > trips):
                    body, trips = b.group(1), int(m.group(1))
    if body is None:
        return None, {}
    counts: dict = {}

    def walk(name, mult, depth=0):
        for op, line in comps.get(name, []):
            if op in _TRIVIAL:
                continue
            if op in ("while", "call", "conditional") and depth < 8:
                n = 1
                if op == "while":
                    m = re.search(r'known_trip_count"?\s*[:=]\s*\{\s*"?n"?\s*[:=]\s*"?(\d+)', line)
                    n = int(m.group(1)) if m else 1
                for sub in re.findall(r"(?:body|to_apply|branch_computations=\{|true_computation|"
                                      r"false_computation)=?%?([\w.\-]+)", line):
                    walk(sub, mult * n, depth + 1)
                if op != "call":
                    counts[op] = counts.get(op, 0) + mult
                continue
            counts[op] = counts.get(op, 0) + mult

    walk(body, 1)
    per_iter = sum(counts.values())
    return per_iter * trips / horizon, counts


def _peak_bytes():
    try:
        return int(jax.devices()[0].memory_stats().get("peak_bytes_in_use", 0)) or None
    except Exception:  # noqa: BLE001  (CPU or an old plugin: no stats)
        return None


def _temp_bytes(compiled):
    try:
        return int(compiled.memory_analysis().temp_size_in_bytes)
    except Exception:  # noqa: BLE001
        return None


def _mb(b):
    return float("nan") if b is None else b / 2 ** 20


# the benchmark's workload: references of every form, 10-25 deg, 0.25-1.5 Hz
BENCH_REFS = ((10.0, 25.0), (0.25, 1.5), ("square", "sine", "triangle", "smooth_step"))


def bench_scenarios(arm, q0, batch: int) -> Scenario:
    """The benchmarks' batch: random training references about q0, no disturbance, fixed keys."""
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    refs = signals.random_references(jax.random.PRNGKey(1), batch, arm.nj, *BENCH_REFS)
    refs = refs._replace(offset=refs.offset + q0)
    dist = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), signals.no_disturbance(arm.nj))
    return Scenario(refs, dist, keys, jnp.broadcast_to(q0, (batch, arm.nj)))


def bench_closed_loop(arm, ctrl, params, q0, batch: int, horizon: int, sensor, repeats: int = 3, actuator=None,
                      unroll: int = 1, detail: dict | None = None, loop: str = "scan", law_w=None):
    """Steps/s of `batch` rollouts reducing J_e (the GA's work): loop "scan" is the vmapped
    lax.scan, "fused" the fused loop (drsmc_jax/fused.py: one kernel on a GPU)."""
    red = objectives.law_reducer(arm.dt, horizon, law_w, u_scale=np.asarray(arm.rated_torque))
    if loop == "fused":
        run = fused.make_batched(arm, ctrl, horizon, sensor=sensor, reducer=red, actuator=actuator)
        f = jax.jit(lambda p, s: run(jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), p), s))
    else:
        run = make_rollout(arm, ctrl, horizon, sensor=sensor, reducer=red, actuator=actuator, unroll=unroll)
        f = jax.jit(jax.vmap(run, in_axes=(None, 0)))
    sc = bench_scenarios(arm, q0, batch)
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
    n_div = int(np.sum(np.asarray(out[1])))
    if detail is not None:
        detail["mean_J"] = float(np.mean(np.asarray(out[0][0])))
    if detail is not None:
        try:
            k, ops = loop_kernels(compiled.as_text(), horizon)
        except Exception:  # noqa: BLE001  (diagnostic only)
            k, ops = None, {}
        detail.update(kernels_per_step=k, loop_ops=ops, temp_bytes=_temp_bytes(compiled),
                      seconds=float(np.median(times)), spread=[float(min(times)), float(max(times))])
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


def bench_ga(arm, cfg, name: str, repeats: int = 3, unroll: int | None = None, loop: str = "scan") -> dict:
    """Seconds per GA generation (fitness of the whole population plus the GA step) of
    the ESO and law stages at the config's budget, after compilation; `loop` is the law
    stage's ([tune] loop: scan or fused)."""
    from drsmc_jax import optim
    settings = dataclasses.replace(tune.settings_from_config(cfg), loop=loop)
    if unroll is not None:
        settings = dataclasses.replace(settings, unroll=unroll)
    stages = []
    if name in tune.HAS_ESO:
        stages.append(("eso", tune.eso_stage(arm, cfg, name, settings)))
    stages.append(("law", tune.law_stage(arm, cfg, name, settings)))
    out = {}
    c = settings.ga
    for tag, st in stages:
        # the optimiser step the tuning commands take ([tune] optimizer)
        opt = optim.make(settings.optimizer, c, arm.nj, len(st.space.names), settings.cma_std)
        state = opt.init(jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        f = jax.block_until_ready(st.fitness(state["genes"], jax.random.PRNGKey(1)))
        state = jax.block_until_ready(opt.tell(jax.random.PRNGKey(2), state, f, 0))
        compile_s = time.perf_counter() - t0
        times = []
        for r in range(repeats):
            t0 = time.perf_counter()
            f = st.fitness(state["genes"], jax.random.PRNGKey(3 + r))
            state = jax.block_until_ready(opt.tell(jax.random.PRNGKey(9 + r), state, f, r + 1))
            times.append(time.perf_counter() - t0)
        sec = float(np.median(times))
        out[tag] = {"seconds_per_generation": sec, "compile_s": compile_s,
                    "candidate_evals_per_s": c.population * settings.n_scenarios / sec}
    total = sum(v["seconds_per_generation"] for v in out.values()) * c.generations
    # pipeline: + a joint fine-tune of generations // 3 under J_e
    total += out["law"]["seconds_per_generation"] * max(2, c.generations // 3)
    out["pipeline_estimate_s"] = total
    return out


def bench_search(arm, cfg, name: str, loop: str, repeats: int = 3, seeds: int = 1) -> dict:
    """Wall seconds of whole law-stage searches (tune.run_search, no progress bar) after a first
    that compiles: each generation's best copied back before the next is queued
    (sync_each_generation, as before 2026-12-22) and the default (copied at checkpoints and the
    end), alternated. With seeds > 1, that many tuning seeds search at once in threads, their
    launches merged on the kernel path (tune.merging, as train.reproduce runs its seeds)."""
    import concurrent.futures
    import contextlib
    base = dataclasses.replace(tune.settings_from_config(cfg), loop=loop)
    runs = [dataclasses.replace(base, seed=base.seed + k) for k in range(seeds)]
    modes = ("sync_each_generation", "default")
    times = {m: [] for m in modes}
    with tune.shared_scorers(), (tune.merging(seeds) if seeds > 1 else contextlib.nullcontext()):
        built = [tune.law_stage(arm, cfg, name, s) for s in runs]

        def run_all(sync):  # every seed's search in a thread of its own, at once; a failure raised
            with concurrent.futures.ThreadPoolExecutor(max_workers=seeds) as pool:
                futures = [pool.submit(tune.run_search, st, s, nj=arm.nj, progress=False, sync_each_generation=sync)
                           for st, s in zip(built, runs)]
                return [f.result() for f in futures]

        t0 = time.perf_counter()
        first = run_all(False)
        out = {"compile_and_first_s": time.perf_counter() - t0, "generations": base.ga.generations, "seeds": seeds}
        for _ in range(repeats):
            for mode in modes:
                t0 = time.perf_counter()
                res = run_all(mode == "sync_each_generation")
                times[mode].append(time.perf_counter() - t0)
                for r, f in zip(res, first):  # the same searches either way
                    if not np.array_equal(r.genes, f.genes):
                        raise RuntimeError(f"{name}: the {mode} search chose other genes than the first")
    G, n = base.ga.generations, base.ga.population * base.n_scenarios * seeds
    for mode, v in times.items():
        sec = float(np.median(v))
        out[mode] = {"seconds": v, "ms_per_generation": 1e3 * sec / G, "candidate_evals_per_s": G * n / sec}
    return out


def bench_grad(arm, cfg, name: str, batch: int, horizon: int, repeats: int = 3) -> dict:
    """Forward and jax.value_and_grad of the law stage's smooth, checkpointed loss
    (tune.law_stage(..., smooth=True).loss: J_e of tanh/fhan-smoothed laws) summed
    over P = batch // n_scenarios candidates on n_scenarios scenarios, w.r.t. the
    candidates' genes (P, nj, d)."""
    from drsmc_jax import ga, tune
    settings = tune.settings_from_config(cfg)
    settings = dataclasses.replace(settings, horizon_s=horizon * arm.dt)
    S = settings.n_scenarios
    P = max(1, batch // S)
    st = tune.law_stage(arm, cfg, name, settings, smooth=True)
    genes = ga.init_population(jax.random.PRNGKey(0), P, arm.nj, len(st.space.names))
    q0 = cfglib.q0_from_config(cfg, arm)
    sc = tune.sample_scenarios(jax.random.PRNGKey(1), S, arm, q0, settings.train, settings.horizon_s)

    def total(g, s):
        return jnp.sum(jax.vmap(st.loss, in_axes=(0, None))(g, s))

    out = {"controller": name, "batch": P * S, "population": P, "scenarios": S, "horizon": horizon}
    for tag, fn in (("forward", total), ("grad", jax.value_and_grad(total))):
        f = jax.jit(fn)
        t0 = time.perf_counter()
        compiled = f.lower(genes, sc).compile()
        compile_s = time.perf_counter() - t0
        res = jax.block_until_ready(compiled(genes, sc))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = jax.block_until_ready(compiled(genes, sc))
            times.append(time.perf_counter() - t0)
        sec = float(np.median(times))
        val = res[0] if tag == "grad" else res
        r = {"seconds": sec, "steps_per_s": P * S * horizon / sec, "compile_s": compile_s,
             "temp_bytes": _temp_bytes(compiled), "peak_bytes_in_use": _peak_bytes(),
             "loss": float(val)}
        if tag == "grad":
            g = np.asarray(res[1])
            r["grad_finite"] = bool(np.all(np.isfinite(g)))
            r["grad_norm"] = float(np.linalg.norm(g[np.isfinite(g)]))
        out[tag] = r
    return out


def main(argv=None):
    args = build_parser().parse_args(argv)
    cfg = cfglib.load_config(args.config, args.set)
    arm = cfglib.arm_from_config(cfg)
    arms = {}
    for b in args.backends.split(","):
        try:
            arms[b] = resolve_backend(arm, b)
        except ValueError as exc:
            print(f"skipping backend {b!r}: {exc}")
    if not arms:
        raise SystemExit("error: no backend to measure (--backends)")
    q0 = jnp.asarray(cfglib.q0_from_config(cfg, arm), jnp.zeros(0).dtype)
    sensor = cfglib.sensor_from_config(cfg)
    names = controllers.names() if args.controller == "all" else args.controller.split(",")
    batches = [int(b) for b in args.batches.split(",")]
    unrolls = [int(u) for u in args.unroll.split(",")]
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
        print(f"{'controller':<10}{'backend':>8}{'loop':>7}{'batch':>8}{'unroll':>7}{'steps/s':>16}{'vs C 1-thread':>15}{'vs C all':>10}"
              f"{'compile [s]':>13}{'diverged':>10}{'us/step':>9}{'kernels/step':>14}{'temp [MiB]':>12}")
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
    law_w = tune.settings_from_config(cfg).law_w
    loops = args.loops.split(",")
    if args.search_seeds < 1:
        raise SystemExit(f"error: --search-seeds must be at least 1, got {args.search_seeds}")
    for lp in loops:
        if lp not in ("scan", "fused"):
            raise SystemExit(f"error: unknown loop {lp!r} (scan, fused)")
    for name, (be, arm_b) in ((n, x) for n in ([] if args.skip_loop else names) for x in arms.items()):
        ctrl = controllers.make(name, arm_b)
        params = cfglib.default_gains(cfg, ctrl, arm_b.nj, arm_b)
        for aname, act in acts.items():
            label = name if aname == "ideal" else f"{name}+{aname}"
            for lp in loops:
                if lp == "fused" and fused.supported(arm_b, act):
                    continue
                for b in batches:
                    for u in (unrolls if lp == "scan" else [1]):
                        det: dict = {}
                        # MuJoCo C again right before the row: the host's speed drifts over minutes
                        c1_row = bench_mujoco_c(arm, 1, args.c_batch, args.horizon, np.asarray(q0))
                        sps, comp, ndiv = bench_closed_loop(arm_b, ctrl, params, q0, b, args.horizon, sensor,
                                                            actuator=act, unroll=u, detail=det, loop=lp, law_w=law_w)
                        results["closed_loop"].append({"controller": name, "backend": be, "loop": lp,
                                                       "actuator": aname, "batch": b, "unroll": u, "steps_per_s": sps,
                                                       "compile_s": comp, "diverged": ndiv,
                                                       "mujoco_c_single_thread_beside": c1_row, **det})
                        k = det.get("kernels_per_step")  # none found: no XLA loop (the kernel loops inside)
                        print(f"{label:<10}{be:>8}{lp:>7}{b:>8}{u:>7}{sps:>16,.0f}{sps / c1_row:>14.2f}x{sps / call:>9.2f}x{comp:>13.1f}"
                              f"{ndiv:>10}{b / sps * 1e6:>9.1f}{'' if k is None else f'{k:.0f}':>14}"
                              f"{_mb(det.get('temp_bytes')):>12.1f}", flush=True)
    if args.ga:
        t = cfg["tune"]
        T = int(round(float(t["horizon_s"]) / arm.dt))
        print(f"GA at population {t['population']}, {t['n_scenarios']} scenarios/candidate, {T}-step rollouts, "
              f"{t['generations']} generations:")
        print(f"{'controller':<10}{'backend':>8}{'loop':>7}{'stage':>6}{'s/generation':>14}{'candidate-evals/s':>19}"
              f"{'steps/s':>14}{'compile [s]':>13}")
        results["ga"] = {}
        for name, (be, arm_b) in ((n, x) for n in names for x in arms.items()):
            for lp in loops:
                if lp == "fused" and fused.supported(arm_b):
                    continue
                r = bench_ga(arm_b, cfg, name, unroll=unrolls[0], loop=lp)
                results["ga"][f"{name}/{be}" + ("" if lp == "scan" else f"/{lp}")] = r
                for tag in ("eso", "law"):
                    if tag in r:
                        v = r[tag]
                        print(f"{name:<10}{be:>8}{lp:>7}{tag:>6}{v['seconds_per_generation']:>14.3f}"
                              f"{v['candidate_evals_per_s']:>19,.0f}{v['candidate_evals_per_s'] * T:>14,.0f}"
                              f"{v['compile_s']:>13.1f}", flush=True)
                print(f"{name:<10}{be:>8}{lp:>7} estimated pipeline time (ESO + law + fine-tune, {t['generations']} "
                      f"generations): {r['pipeline_estimate_s']:.0f} s")
    if args.search:
        t = cfg["tune"]
        T = int(round(float(t["horizon_s"]) / arm.dt))
        print(f"law-stage searches at population {t['population']}, {t['n_scenarios']} scenarios/candidate, "
              f"{T}-step rollouts, {t['generations']} generations, no progress bar, {args.search_seeds} seed(s) at "
              f"once; medians of 3, alternated (ms/generation: the wall time over the generations):")
        print(f"{'controller':<10}{'backend':>8}{'loop':>7}{'copy back':>22}{'s/search':>10}{'ms/generation':>15}"
              f"{'candidate-evals/s':>19}{'vs each gen':>13}")
        results["search"] = {}
        for name, (be, arm_b) in ((n, x) for n in names for x in arms.items()):
            for lp in loops:
                if lp == "fused" and fused.supported(arm_b):
                    continue
                r = bench_search(arm_b, cfg, name, lp, seeds=args.search_seeds)
                results["search"][f"{name}/{be}/{lp}"] = r
                ref = r["sync_each_generation"]["ms_per_generation"]
                for mode, label in (("sync_each_generation", "each generation"), ("default", "checkpoints, end")):
                    v = r[mode]
                    print(f"{name:<10}{be:>8}{lp:>7}{label:>22}{float(np.median(v['seconds'])):>10.3f}"
                          f"{v['ms_per_generation']:>15.2f}{v['candidate_evals_per_s']:>19,.0f}"
                          f"{ref / v['ms_per_generation']:>12.2f}x", flush=True)
    if args.grad:
        print(f"gradient through the rollout ({args.horizon} steps, jax.checkpoint on the scan body), "
              f"smooth law loss of tune.law_stage:")
        print(f"{'controller':<10}{'batch':>7}{'P x S':>10}{'mode':>9}{'steps/s':>14}{'seconds':>10}"
              f"{'compile [s]':>13}{'temp [MiB]':>12}{'peak [MiB]':>12}")
        results["grad"] = []
        for name in names:
            for b in batches:
                r = bench_grad(next(iter(arms.values())), cfg, name, b, args.horizon)
                results["grad"].append(r)
                for tag in ("forward", "grad"):
                    v = r[tag]
                    print(f"{name:<10}{r['batch']:>7}{r['population']:>6} x {r['scenarios']:<1}{tag:>9}"
                          f"{v['steps_per_s']:>14,.0f}{v['seconds']:>10.3f}{v['compile_s']:>13.1f}"
                          f"{_mb(v['temp_bytes']):>12.1f}{_mb(v['peak_bytes_in_use']):>12.1f}", flush=True)
                print(f"{name:<10} grad/forward time {r['grad']['seconds'] / r['forward']['seconds']:.2f}x, "
                      f"grad finite: {r['grad']['grad_finite']}, |grad| {r['grad']['grad_norm']:.3g}")
    pk = _peak_bytes()
    results["peak_bytes_in_use"] = pk
    if pk is not None:
        print(f"device peak_bytes_in_use over the process: {pk / 2 ** 20:,.1f} MiB")
    if args.json:
        io_util.write_json_atomic(args.json, results, indent=1)  # strict JSON: nan/inf -> null + reason
    return results


if __name__ == "__main__":
    main()
