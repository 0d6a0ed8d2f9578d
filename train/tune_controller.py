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

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)

from drsmc_jax import controllers  # noqa: E402
from train import tuning_cli  # noqa: E402


def main(argv=None, stop_after=None):
    return tuning_cli.main_for("controller", build_parser(controllers.names()).parse_args(argv), stop_after)


if __name__ == "__main__":
    common.entry(main)
