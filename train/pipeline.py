"""The full design process of Sec. 3.1 for one controller (or all four):
ESO under J, then the law under J_e with that ESO, then a joint fine-tune of
ESO and law together under J_e (separation principle, then the complete
closed-loop response).

    python -m train.pipeline --controller drsmc [--config configs/paper.toml]
    python -m train.pipeline --controller all      # four controllers, same budget, then --compare
"""
from __future__ import annotations

from train import common


def build_parser(names=common.CONTROLLERS):
    """`names`: the --controller choices besides 'all' (main passes the live registry)."""
    return common.tuning_parser(__doc__, tuple(names) + ("all",), prog="python -m train.pipeline")


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import copy  # noqa: E402
import dataclasses  # noqa: E402
import pathlib  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from drsmc_jax import controllers, tuning  # noqa: E402
from train import simulate, tuning_cli  # noqa: E402

HAS_ESO = ("ladrc", "drsmc")


def run_one(args, cfg, arm, settings, controller: str) -> dict:
    print(f"=== {controller} ===")
    base = tuning_cli.load_base(None, cfg, arm, controller)
    if controller in HAS_ESO:  # the guard keeps the J-tuned ESO only where J_e does not suffer
        st = tuning.eso_stage(arm, cfg, controller, settings, base, sharding=tuning_cli.SHARDING)
        base = tuning_cli.run_stage(args, cfg, arm, settings, st, controller, f"{controller}_eso", "J", base)["params"]
    st = tuning.law_stage(arm, cfg, controller, settings, base, sharding=tuning_cli.SHARDING)
    r = tuning_cli.run_stage(args, cfg, arm, settings, st, controller, f"{controller}_law", "J_e", base)
    base = r["params"]
    # joint fine-tune over the ESO and law parameters together, seeded with the result so far
    fcfg = copy.deepcopy(cfg)
    bounds = fcfg["tune"]["bounds"]
    joint = dict(bounds.get(f"eso_{controller}", {}))
    joint.update(bounds[controller])
    bounds[f"joint_{controller}"] = joint
    fine = dataclasses.replace(settings, ga=settings.ga._replace(generations=max(2, settings.ga.generations // 3)))
    st = tuning.law_stage(arm, fcfg, controller, fine, base, table=f"joint_{controller}", sharding=tuning_cli.SHARDING)
    return tuning_cli.run_stage(args, fcfg, arm, fine, st, controller, controller, "J_e", base)


def main(argv=None):
    args = build_parser(controllers.names()).parse_args(argv)
    cfg, arm, settings = tuning_cli.setup(args)
    names = controllers.names() if args.controller == "all" else (args.controller,)
    results = {n: run_one(args, cfg, arm, settings, n) for n in names}
    if args.controller == "all":
        out = pathlib.Path(args.out)
        base = ["--gains-dir", str(out), "--out", str(out)] + sum([["--set", s] for s in args.set], [])
        if args.config:
            base += ["--config", args.config]
        for scen in ("square", "disturbance"):
            simulate.main(["--compare", "--scenario", scen] + base)
    return results


if __name__ == "__main__":
    main()
