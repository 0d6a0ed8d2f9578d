"""Simulate one controller on one scenario; print per-joint metrics, save a plot.

    python -m train.simulate [--controller pid] [--gains FILE] [--scenario square]
"""
from __future__ import annotations

import json
import pathlib
import time

import drsmc_jax  # noqa: F401  (sets the CPU XLA flag before JAX starts)
import jax
import numpy as np

from drsmc_jax import config as cfglib
from drsmc_jax import controllers, evaluate
from drsmc_jax.gains import GainsError, load_gains
from drsmc_jax.loop import make_rollout
from train.common import base_parser, fail


def main(argv=None) -> dict:
    p = base_parser(__doc__)
    p.add_argument("--controller", default="pid", choices=controllers.names())
    p.add_argument("--gains", default=None, help="gains JSON (default: the config's [gains.<controller>])")
    p.add_argument("--scenario", default="square", help="scenario name from the config (square, sine, disturbance)")
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    p.add_argument("--out", default="runs/simulate", help="folder for the plot and metrics JSON")
    args = p.parse_args(argv)
    try:
        cfg = cfglib.load_config(args.config, args.set)
        arm = cfglib.arm_from_config(cfg)
        ctrl = controllers.make(args.controller, arm)
        params = load_gains(args.gains, ctrl, arm.nj) if args.gains else cfglib.default_gains(cfg, ctrl, arm.nj)
        scenario, horizon = cfglib.scenario_from_config(cfg, args.scenario, arm, jax.random.PRNGKey(args.seed))
        sensor = cfglib.sensor_from_config(cfg)
    except (cfglib.ConfigError, GainsError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
    run = jax.jit(make_rollout(arm, ctrl, horizon, sensor=sensor))
    t0 = time.perf_counter()
    trace = jax.block_until_ready(run(params, scenario))
    wall = time.perf_counter() - t0
    m = evaluate.scenario_metrics(trace, cfg["scenario"][args.scenario], arm.dt)
    print(f"{args.controller} on '{args.scenario}' ({horizon} steps, {wall:.1f}s incl. compile)"
          f"{'  DIVERGED' if m['diverged'] else ''}")
    print(evaluate.format_joint_table(m, arm.joint_names))
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    png = out / f"{args.controller}_{args.scenario}.png"
    evaluate.plot_trace(png, trace, arm.dt, arm.joint_names, f"{args.controller} / {args.scenario}")
    js = out / f"{args.controller}_{args.scenario}.json"
    js.write_text(json.dumps({k: np.asarray(evaluate.display_value(k, v)).tolist() for k, v in m.items()}, indent=1))
    print(f"wrote {png} and {js}")
    return m


if __name__ == "__main__":
    main()
