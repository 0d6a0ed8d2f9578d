"""Why gradient refinement does or does not help: the law stage's gradients, measured.

    python -m train.grad_check [--controller smc,drsmc] [--gains-dir DIR] [--horizons 0.25,0.5,1]

At the given gains (the config's unless --gains-dir), per joint j and on the same
refinement scenarios:
- the gradient of J_j w.r.t. joint j's own genes (GA gene units) three ways:
  autodiff through the smooth surrogate law (what tune.refine follows),
  autodiff through the law as it runs, and central finite differences of
  the law as it runs (the exact loss; step --fd-eps gene units);
- cos(surrogate, FD) and cos(exact autodiff, FD): 1 is a perfect direction,
  0 none; |surrogate| / |FD|;
- the surrogate's gap to the exact loss, |J_s - J| / J;
- the scatter of the surrogate gradient over scenarios (per-scenario
  gradients: |std| / |mean|, above 1 means the scenarios disagree);
- the surrogate gradient's norm, and whether it is finite, as the horizon grows.
Runs in float64 (--no-x64 for the tuner's float32). --json writes the results.
"""
from __future__ import annotations

from train import common


def build_parser():
    p = common.base_parser(__doc__, prog="python -m train.grad_check")
    p.add_argument("--controller", default="smc,drsmc", help="comma-separated controllers")
    p.add_argument("--gains-dir", default=None, help="folder of <controller>.json gains (default: the config's)")
    p.add_argument("--horizons", default="0.25,0.5,1.0", help="comma-separated horizons [s] for the norm sweep")
    p.add_argument("--scenarios", type=int, default=4, help="refinement scenarios")
    p.add_argument("--fd-eps", type=float, default=1e-3, help="central-difference step in gene units")
    p.add_argument("--no-x64", action="store_true", help="float32 as the tuner runs")
    p.add_argument("--json", default=None, help="write the results here")
    return p


if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import dataclasses  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402


def _cos(a, b):
    import numpy as np
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    return float(a @ b / (na * nb)) if na > 0 and nb > 0 and np.isfinite(na * nb) else float("nan")


def check(arm, cfg, name: str, gains_path, horizon_s: float, S: int, eps: float) -> dict:
    import jax.numpy as jnp
    import numpy as np

    from drsmc_jax import controllers, tune
    from drsmc_jax.gains import load_gains
    s = dataclasses.replace(tune.settings_from_config(cfg), horizon_s=horizon_s, refine_scenarios=S)
    base = None
    if gains_path is not None:
        base = load_gains(gains_path, controllers.make(name, arm), arm.nj)
    sur = tune.law_stage(arm, cfg, name, s, base=base, smooth=True)
    ex = tune.law_stage(arm, cfg, name, s, base=sur.base, smooth=True, surrogate=False)
    names = sur.space.names
    g0 = jnp.asarray(tune.encode(sur.space, sur.base))
    nj, d = g0.shape
    sc = sur.sample(jax.random.fold_in(jax.random.PRNGKey(s.seed), 10 ** 6 + 1))

    t0 = time.perf_counter()
    Js, Gs = jax.jit(lambda g: (sur.loss(g, sc), jax.jacrev(sur.loss)(g, sc)))(g0)
    Je, Ge = jax.jit(lambda g: (ex.loss(g, sc), jax.jacrev(ex.loss)(g, sc)))(g0)
    Gs, Ge, Js, Je = (np.asarray(x) for x in (own(Gs, nj), own(Ge, nj), Js, Je))
    # central differences of the exact loss, one joint's one gene at a time, in one batch
    E = np.zeros((nj * d, nj, d))
    E[np.arange(nj * d), np.repeat(np.arange(nj), d), np.tile(np.arange(d), nj)] = eps
    pert = jnp.concatenate([g0[None] + E, g0[None] - E])
    Lp = np.asarray(jax.jit(jax.vmap(lambda g: ex.loss(g, sc)))(pert))  # (2 nj d, nj)
    k = np.arange(nj * d)
    fd = ((Lp[:nj * d] - Lp[nj * d:])[k, np.repeat(np.arange(nj), d)] / (2 * eps)).reshape(nj, d)
    # per-scenario surrogate gradients
    per = jax.jit(jax.vmap(lambda one: own(jax.jacrev(sur.loss)(g0, one), nj), in_axes=0))(
        jax.tree_util.tree_map(lambda x: x[:, None], sc))
    per = np.asarray(per)  # (S, nj, d)
    scatter = np.linalg.norm(per.std(0), axis=-1) / np.maximum(np.linalg.norm(per.mean(0), axis=-1), 1e-300)
    joints = []
    for j in range(nj):
        joints.append({"joint": arm.joint_names[j], "J_exact": float(Je[j]), "J_surrogate": float(Js[j]),
                       "gap": float(abs(Js[j] - Je[j]) / Je[j]) if Je[j] else float("nan"),
                       "cos_surrogate_fd": _cos(Gs[j], fd[j]), "cos_exact_ad_fd": _cos(Ge[j], fd[j]),
                       "norm_ratio_surrogate_fd": float(np.linalg.norm(Gs[j]) / max(np.linalg.norm(fd[j]), 1e-300)),
                       "norm_fd": float(np.linalg.norm(fd[j])), "scenario_scatter": float(scatter[j]),
                       "finite": bool(np.all(np.isfinite(Gs[j])))})
    return {"controller": name, "genes": list(names), "horizon_s": horizon_s, "scenarios": S, "fd_eps": eps,
            "seconds": time.perf_counter() - t0, "joints": joints}


def own(jac, nj):
    """(nj, nj, d) Jacobian of J per joint -> (nj, d): J_j against joint j's own genes."""
    import jax.numpy as jnp
    return jac[jnp.arange(nj), jnp.arange(nj)]


def norm_sweep(arm, cfg, name: str, gains_path, horizons, S: int) -> list:
    import jax.numpy as jnp
    import numpy as np

    from drsmc_jax import controllers, tune
    from drsmc_jax.gains import load_gains
    out = []
    for h in horizons:
        s = dataclasses.replace(tune.settings_from_config(cfg), horizon_s=h, refine_scenarios=S)
        base = load_gains(gains_path, controllers.make(name, arm), arm.nj) if gains_path else None
        st = tune.law_stage(arm, cfg, name, s, base=base, smooth=True)
        g0 = jnp.asarray(tune.encode(st.space, st.base))
        sc = st.sample(jax.random.fold_in(jax.random.PRNGKey(s.seed), 10 ** 6 + 1))
        G = np.asarray(own(jax.jit(jax.jacrev(st.loss))(g0, sc), arm.nj))
        out.append({"horizon_s": h, "norm_per_joint": np.linalg.norm(G, axis=-1).tolist(),
                    "finite": bool(np.all(np.isfinite(G)))})
    return out


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    if not args.no_x64:
        jax.config.update("jax_enable_x64", True)
    from drsmc_jax import config as cfglib
    from drsmc_jax import io_util
    from train.common import fail
    try:
        cfg = cfglib.load_config(args.config, args.set)
        arm = cfglib.arm_from_config(cfg)
    except (cfglib.ConfigError, OSError, ValueError) as exc:
        fail(str(exc))
    horizons = [float(h) for h in args.horizons.split(",") if h]
    s_h = float(cfg["tune"]["horizon_s"])
    out = {"meta": {"device": str(jax.devices()[0]), "x64": not args.no_x64, "overrides": args.set,
                    "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}}
    for name in [n for n in args.controller.split(",") if n]:
        gp = pathlib.Path(args.gains_dir) / f"{name}.json" if args.gains_dir else None
        r = check(arm, cfg, name, gp, s_h, args.scenarios, args.fd_eps)
        r["horizons"] = norm_sweep(arm, cfg, name, gp, horizons, args.scenarios)
        out[name] = r
        print(f"{name} at {'the config defaults' if gp is None else gp}, horizon {s_h} s, {args.scenarios} scenarios, "
              f"{'float64' if not args.no_x64 else 'float32'}:")
        print(f"{'joint':<14}{'J exact':>10}{'gap':>8}{'cos(sur,FD)':>12}{'cos(AD,FD)':>11}{'|sur|/|FD|':>11}"
              f"{'scatter':>9}")
        for j in r["joints"]:
            print(f"{j['joint']:<14}{j['J_exact']:>10.4g}{j['gap']:>8.3f}{j['cos_surrogate_fd']:>12.3f}"
                  f"{j['cos_exact_ad_fd']:>11.3f}{j['norm_ratio_surrogate_fd']:>11.3g}{j['scenario_scatter']:>9.3g}")
        for h in r["horizons"]:
            print(f"  horizon {h['horizon_s']:g} s: surrogate |grad| per joint "
                  f"{[round(x, 4) for x in h['norm_per_joint']]}{'' if h['finite'] else ' (NOT finite)'}")
        sys.stdout.flush()
    if args.json:
        io_util.write_json_atomic(args.json, out)
    return out


if __name__ == "__main__":
    main()
