"""Parameter sweeps: run a tuning stage over a grid or list of config overrides.

    python -m train.sweep --stage controller --controller drsmc \\
        --grid tune.seed=0,1,2 --grid tune.law_weights.l3=500,2000
    python -m train.sweep --stage eso --point "tune.seed=0" --point "tune.seed=1 tune.population=64"

Each point runs in <out>/point_<i>/ and writes point.json (its overrides, the
objective per joint, default vs tuned, time); the sweep writes summary.json
and summary.csv and prints the table. Points run one after the other on the
current device (each compiles its own rollout).
"""
from __future__ import annotations

from train import common


def build_parser(names=common.CONTROLLERS):
    """`names`: the --controller choices (main passes the live registry)."""
    p = common.base_parser(__doc__, prog="python -m train.sweep")
    p.add_argument("--stage", choices=("eso", "controller"), default="controller",
                   help="which tuning command each point runs (train.tune_eso or train.tune_controller)")
    p.add_argument("--controller", default="drsmc", choices=names, help="controller to tune")
    p.add_argument("--grid", action="append", default=[], help="key=v1,v2,... (cartesian product)")
    p.add_argument("--point", action="append", default=[], help="one point: 'key=v key2=v2'")
    p.add_argument("--out", default="runs/sweep", help="folder for point_<i>/ and the summary")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import csv  # noqa: E402
import itertools  # noqa: E402
import pathlib  # noqa: E402
import shlex  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import numpy as np  # noqa: E402

from drsmc_jax import controllers, io_util  # noqa: E402
from train import tuning_cli  # noqa: E402
from train.common import fail  # noqa: E402


def points_from(grids, points):
    out = [shlex.split(p) for p in points]
    if grids:
        axes = []
        for g in grids:
            if "=" not in g:
                fail(f"--grid {g!r} must look like key=v1,v2,...")
            k, vals = g.split("=", 1)
            axes.append([f"{k}={v}" for v in vals.split(",")])
        out += [list(c) for c in itertools.product(*axes)]
    if not out:
        fail("give at least one --grid or --point")
    return out


def main(argv=None):
    args = build_parser(controllers.names()).parse_args(argv)
    pts = points_from(args.grid, args.point)
    out = pathlib.Path(args.out)
    rows = []
    for i, ov in enumerate(pts):
        pdir = out / f"point_{i}"
        print(f"--- point {i}: {' '.join(ov)}")
        cfg, arm, settings, sharding = tuning_cli.setup(args, overrides=ov)
        r = tuning_cli.tune_command(args.stage, cfg, arm, settings, sharding, args.controller, out=pdir,
                                    progress=False)
        row = {"point": i, "overrides": ov, "gains": r["path"],
               "J_default": np.asarray(r["J_default"]).tolist(), "J_tuned": np.asarray(r["J_tuned"]).tolist(),
               "J_tuned_mean": float(np.mean(r["J_tuned"])), "seconds": r["result"].seconds}
        io_util.write_json_atomic(pdir / "point.json", row, indent=1)
        rows.append(row)
    io_util.write_json_atomic(out / "summary.json", rows, indent=1)
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["point", "overrides", "J_tuned_mean", "J_default_mean", "seconds", "gains"])
        for r in rows:
            w.writerow([r["point"], " ".join(r["overrides"]), r["J_tuned_mean"], float(np.mean(r["J_default"])),
                        f"{r['seconds']:.1f}", r["gains"]])
    print(f"\n{'point':<6}{'overrides':<50}{'J tuned (mean)':>16}{'J default':>12}{'s':>8}")
    for r in rows:
        print(f"{r['point']:<6}{' '.join(r['overrides'])[:49]:<50}{r['J_tuned_mean']:>16.5g}"
              f"{float(np.mean(r['J_default'])):>12.5g}{r['seconds']:>8.1f}")
    print(f"wrote {out / 'summary.csv'}")
    return rows


if __name__ == "__main__":
    common.entry(main)
