"""Tune the ESO (beta1, beta2, beta3[, b0]) of LADRC or DRSMC under J (Eq. 25).

    python -m train.tune_eso [--controller drsmc] [--config configs/paper.toml] [--set tune.seed=1] [--resume]

Writes <out>/<controller>_eso.json: the controller's full gains with the tuned
ESO (load it with train.simulate --gains or train.tune_controller --base).
"""
from __future__ import annotations

from train import common


def build_parser():
    p = common.tuning_parser(__doc__, ("drsmc", "ladrc"), prog="python -m train.tune_eso")
    p.add_argument("--base", default=None, help="gains JSON to start from (default: the config's gains)")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)

from train import tuning_cli  # noqa: E402


def main(argv=None, stop_after=None):
    return tuning_cli.main_for("eso", build_parser().parse_args(argv), stop_after)


if __name__ == "__main__":
    common.entry(main)
