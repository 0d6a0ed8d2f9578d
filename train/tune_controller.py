"""Tune a controller's law parameters under J_e (Eqs. 26-27) in closed loop.

    python -m train.tune_controller --controller {pid,ladrc,smc,drsmc} [--base FILE] [--resume]

For ladrc/drsmc the ESO comes from --base, else from <out>/<controller>_eso.json
when train.tune_eso wrote one, else from the config. Writes <out>/<controller>.json.
"""
from __future__ import annotations

import pathlib

import drsmc_jax  # noqa: F401  (sets the CPU XLA flag before JAX starts)

from drsmc_jax import controllers, tuning
from train import tuning_cli


def main(argv=None, stop_after=None):
    p = tuning_cli.parser(__doc__, controllers.names())
    p.add_argument("--base", default=None, help="gains JSON to start from")
    args = p.parse_args(argv)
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
