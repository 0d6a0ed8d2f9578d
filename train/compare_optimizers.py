"""The law stage tuned by each population optimiser at equal compute, side by side.

    python -m train.compare_optimizers [--controller smc,drsmc] [--optimizers ga,cma]

Every optimiser starts from the config's default gains, gets the same budget
(population x generations x n_scenarios rollouts of horizon_s), the same
stage, scorer, selection and guard, and is judged by the gains it returns:
their closed-loop J_e on the fixed validation scenarios against the start,
per joint and in the mean (lower is better). Prints the table; --json writes it.
"""
from __future__ import annotations

from train import common


def build_parser():
    p = common.base_parser(__doc__, prog="python -m train.compare_optimizers")
    p.add_argument("--controller", default="smc,drsmc", help="comma-separated controllers")
    p.add_argument("--optimizers", default="ga,cma", help="comma-separated: ga, cma")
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

from drsmc_jax import config as cfglib, controllers, io_util, optim, tuning  # noqa: E402
from train.common import fail  # noqa: E402


def compare(arm, cfg, name: str, optimizers) -> dict:
    """{optimizer: {J_e per joint and mean, seconds, rollouts}} plus the start's J_e."""
    settings = tuning.settings_from_config(cfg)
    st = tuning.law_stage(arm, cfg, name, settings)
    start = st.space.encode(np.stack([np.asarray(getattr(st.base, n)) for n in st.space.names], -1))
    J_start = np.asarray(st.evaluate(tuning.assemble(st.base, st.space, st.space.decode(start[None]))))[0]
    rollouts = settings.ga.population * settings.n_scenarios * settings.ga.generations
    out = {"start": {"J_e": J_start.tolist(), "J_e_mean": float(np.mean(J_start))}}
    for opt in optimizers:
        s = dataclasses.replace(settings, optimizer=opt)
        t0 = time.perf_counter()
        res = tuning.run_search(st, s, nj=arm.nj, seeds=start[None], progress=False)
        genes = tuning.select(st, res, start_genes=start)
        search_s = time.perf_counter() - t0
        picked = tuning.assemble(st.base, st.space, st.space.decode(genes))
        g = tuning.guard(st.evaluate, st.base, {opt: picked})
        out[opt] = {"J_e": np.asarray(g.J_kept).tolist(), "J_e_mean": float(np.mean(g.J_kept)),
                    "kept": g.label, "change_of_mean_pct": float(100 * (np.mean(g.J_kept) / np.mean(J_start) - 1)),
                    "joints_improved": int(np.sum(g.J_kept < g.J_start * (1 - 1e-9))),
                    "seconds": search_s, "rollouts": rollouts, "evals_per_s": res.evals_per_s}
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
    rows.append(f"{'rollouts':<14}{'':>12}" + "".join(f"{res[c]['rollouts']:>12d}" for c in cols))
    return "\n".join(rows)


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    names = [n for n in args.controller.split(",") if n]
    opts = [o for o in args.optimizers.split(",") if o]
    for o in opts:
        if o not in optim.OPTIMIZERS:
            fail(f"--optimizers: unknown {o!r}; choose from {list(optim.OPTIMIZERS)}")
    for n in names:
        if n not in controllers.names():
            fail(f"--controller: unknown {n!r}; choose from {controllers.names()}")
    try:
        cfg = cfglib.load_config(args.config, args.set)
        arm = cfglib.arm_from_config(cfg)
    except (cfglib.ConfigError, OSError, ValueError) as exc:
        fail(str(exc))
    s = tuning.settings_from_config(cfg)
    print(f"budget: population {s.ga.population} x {s.ga.generations} generations x {s.n_scenarios} scenarios "
          f"of {s.horizon_s} s; device {jax.devices()[0].platform}; plant step {arm.backend}", flush=True)
    out = {"meta": {"budget": {"population": s.ga.population, "generations": s.ga.generations,
                               "n_scenarios": s.n_scenarios, "horizon_s": s.horizon_s},
                    "device": str(jax.devices()[0]), "plant_backend": arm.backend, "overrides": args.set,
                    "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}}
    for n in names:
        out[n] = compare(arm, cfg, n, opts)
        print(table(n, out[n], arm.joint_names), flush=True)
    if args.json:
        io_util.write_json_atomic(args.json, out)
    return out


if __name__ == "__main__":
    main()
