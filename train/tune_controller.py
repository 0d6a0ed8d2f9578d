"""Tune a controller's law parameters under J_e (Eqs. 26-27) in closed loop.

    python -m train.tune_controller --controller {pid,ladrc,smc,drsmc} [--base FILE] [--resume]

For ladrc/drsmc the ESO comes from --base, else from <out>/<controller>_eso.json
when train.tune_eso wrote one, else from the config. Writes <out>/<controller>.json.
"""
from __future__ import annotations

from train import common


def build_parser(names=common.CONTROLLERS):
    """`names`: the --controller choices (main passes the live registry)."""
    p = common.tuning_parser(__doc__, names, prog="python -m train.tune_controller")
    p.add_argument("--base", default=None, help="gains JSON to start from (default: <out>/<controller>_eso.json "
                   "if train.tune_eso wrote one, else the config's gains)")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import pathlib  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)

from drsmc_jax import controllers, tuning  # noqa: E402
from train import tuning_cli  # noqa: E402


def main(argv=None, stop_after=None):
    args = build_parser(controllers.names()).parse_args(argv)
    cfg, arm, settings = tuning_cli.setup(args)
    base_file = args.base
    eso_file = pathlib.Path(args.out) / f"{args.controller}_eso.json"
    if base_file is None and eso_file.is_file():
        base_file = str(eso_file)
        print(f"using the tuned ESO from {eso_file}")
    base = tuning_cli.load_base(base_file, cfg, arm, args.controller)
    stage = tuning.law_stage(arm, cfg, args.controller, settings, base, sharding=tuning_cli.SHARDING)
    return tuning_cli.run_stage(args, cfg, arm, settings, stage, args.controller, args.controller, "J_e", base,
                                stop_after=stop_after, extra_meta={"base": base_file})


if __name__ == "__main__":
    main()
