"""The law stage tuned by each population optimiser at equal compute, side by side.

    python -m train.compare_optimizers [--controller smc,drsmc] [--optimizers ga,cma,ga+grad,grad]

Every variant starts from the config's default gains and is judged by the gains
it returns: their closed-loop J_e on the fixed validation scenarios (which no
variant saw) against the start, per joint and in the mean (lower is better),
after the same guard. "ga" and "cma" get the same budget (population x
generations x n_scenarios rollouts of horizon_s), stage, scorer and selection;
"ga+grad" refines the GA's pick with --grad-steps gradient steps (tune.refine:
smooth surrogates, each move kept per joint where the exact J_e of a separate
check draw fell); "grad" takes those steps from the defaults alone (DiffTune-
style). Wall seconds of each search (after the scorer and the gradient are
compiled; selection and the guard not counted) are printed beside each; --json
writes the results.
"""
from __future__ import annotations

from train import common


def build_parser():
    p = common.base_parser(__doc__, prog="python -m train.compare_optimizers")
    p.add_argument("--controller", default="smc,drsmc", help="comma-separated controllers")
    p.add_argument("--optimizers", default="ga,cma", help="comma-separated: ga, cma, ga+grad, grad")
    p.add_argument("--grad-steps", type=int, default=20, help="gradient steps of ga+grad and grad")
    p.add_argument("--json", default=None, help="write the results here")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import dataclasses  # noqa: E402
import time  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from drsmc_jax import config as cfglib, controllers, io_util, optim, tune  # noqa: E402
from train.common import fail  # noqa: E402


VARIANTS = optim.OPTIMIZERS + ("ga+grad", "grad")


def compare(arm, cfg, name: str, optimizers, grad_steps: int = 20) -> dict:
    """{variant: {J_e per joint and mean, seconds, rollouts}} plus the start's J_e."""
    settings = dataclasses.replace(tune.settings_from_config(cfg), refine_steps=grad_steps)
    st = tune.law_stage(arm, cfg, name, settings, smooth=any("grad" in o for o in optimizers))
    start = tune.encode(st.space, st.base)
    rollouts = settings.ga.population * settings.n_scenarios * settings.ga.generations
    out = {}
    # compile before timing: the population scorer (GA and CMA share it) and the gradient
    P = settings.ga.population
    jax.block_until_ready(st.fitness(jax.numpy.broadcast_to(start, (P,) + start.shape), jax.random.PRNGKey(0)))
    if any("grad" in o for o in optimizers):
        sc = st.sample(jax.random.fold_in(jax.random.PRNGKey(settings.seed), 10 ** 6 + 1))
        jax.block_until_ready(tune.log_loss_grad(st.loss)(jax.numpy.asarray(start), sc))
    picks = {}
    for opt in optimizers:
        t0 = time.perf_counter()
        if opt in optim.OPTIMIZERS:
            res = tune.run_search(st, dataclasses.replace(settings, optimizer=opt), nj=arm.nj, seeds=start[None],
                                    progress=False)
            search_s = time.perf_counter() - t0
            genes = tune.select(st, res, start_genes=start)
            n = rollouts
        else:
            first = "ga" if opt == "ga+grad" else None
            if first and first not in picks:
                raise ValueError(f"{opt} refines the pick of {first}: list {first} before it")
            genes = tune.refine(st, picks[first][0] if first else start, settings, progress=False)[0]
            search_s = time.perf_counter() - t0
            n = None  # gradient steps, not rollouts of the population budget
        secs = search_s + (picks[first][1] if opt == "ga+grad" else 0.0)
        picks[opt] = (genes, secs)
        # start and pick scored in one batch (the guard's): float32 sliding-mode loops scored in
        # batches of other shapes differ by a few % per joint, so every comparison is in-batch
        g = tune.guard(st.evaluate, st.base, {opt: tune.stage_params(st, genes)})
        out.setdefault("start", {"J_e": np.asarray(g.J_start).tolist(), "J_e_mean": float(np.mean(g.J_start))})
        out[opt] = {"J_e": np.asarray(g.J_kept).tolist(), "J_e_mean": float(np.mean(g.J_kept)),
                    "kept": g.label,
                    "change_of_mean_pct": float(100 * (np.mean(g.J_kept) / np.mean(g.J_start) - 1)),
                    "joints_improved": int(np.sum(g.J_kept < g.J_start * (1 - 1e-9))),
                    "seconds": secs, "rollouts": n, "grad_steps": grad_steps if "grad" in opt else 0}
    return out


def table(name, res, joints) -> str:
    cols = [k for k in res if k != "start"]
    head = f"{name}: validation J_e (closed loop, lower is better)\n{'joint':<14}{'start':>12}" + "".join(
        f"{c:>12}" for c in cols)
    rows = [head, "-" * len(head.splitlines()[-1])]
    for j, n in enumerate(joints):
        rows.append(f"{n:<14}{res['start']['J_e'][j]:>12.5g}" + "".join(f"{res[c]['J_e'][j]:>12.5g}" for c in cols))
    rows.append(f"{'mean':<14}{res['start']['J_e_mean']:>12.5g}" + "".join(f"{res[c]['J_e_mean']:>12.5g}"
                                                                         for c in cols))
    rows.append(f"{'change':<14}{'':>12}" + "".join(f"{res[c]['change_of_mean_pct']:>11.1f}%" for c in cols))
    rows.append(f"{'seconds':<14}{'':>12}" + "".join(f"{res[c]['seconds']:>12.1f}" for c in cols))
    rows.append(f"{'GA/CMA rolls':<14}{'':>12}" + "".join(f"{res[c]['rollouts'] or 0:>12d}" for c in cols))
    rows.append(f"{'grad steps':<14}{'':>12}" + "".join(f"{res[c]['grad_steps']:>12d}" for c in cols))
    rows.append(f"{'kept':<14}{'':>12}" + "".join(f"{'start' if res[c]['kept'] == 'start' else 'tuned':>12}"
                                                 for c in cols))
    return "\n".join(rows)


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    names = [n for n in args.controller.split(",") if n]
    opts = [o for o in args.optimizers.split(",") if o]
    for o in opts:
        if o not in VARIANTS:
            fail(f"--optimizers: unknown {o!r}; choose from {list(VARIANTS)}")
    if "ga+grad" in opts and ("ga" not in opts or opts.index("ga") > opts.index("ga+grad")):
        fail("--optimizers: ga+grad refines the GA's pick, so list ga before it")
    for n in names:
        if n not in controllers.names():
            fail(f"--controller: unknown {n!r}; choose from {controllers.names()}")
    try:
        cfg = cfglib.load_config(args.config, args.set)
        arm = cfglib.arm_from_config(cfg)
    except (cfglib.ConfigError, OSError, ValueError) as exc:
        fail(str(exc))
    s = tune.settings_from_config(cfg)
    print(f"budget: population {s.ga.population} x {s.ga.generations} generations x {s.n_scenarios} scenarios "
          f"of {s.horizon_s} s; device {jax.devices()[0].platform}; plant step {arm.backend}", flush=True)
    out = {"meta": {"budget": {"population": s.ga.population, "generations": s.ga.generations,
                               "n_scenarios": s.n_scenarios, "horizon_s": s.horizon_s,
                               "grad_steps": args.grad_steps},
                    "device": str(jax.devices()[0]), "plant_backend": arm.backend, "overrides": args.set,
                    "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}}
    for n in names:
        out[n] = compare(arm, cfg, n, opts, args.grad_steps)
        print(table(n, out[n], arm.joint_names), flush=True)
    if args.json:
        io_util.write_json_atomic(args.json, out)
    return out


if __name__ == "__main__":
    main()
