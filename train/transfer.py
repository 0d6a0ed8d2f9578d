"""The transfer experiment of Fig. 4: tune one controller twice, with the ideal
actuator and with the learned actuation network in the loop, then run both
gain sets in simulation and on the hardware twin.

    python -m train.transfer [--controller drsmc] [--net runs/actuator/net.npz] [--out runs/transfer]

Needs a trained network (train.collect_actuator_data, then train.train_actuator).
Prints settling time and overshoot (means over the joints, square-wave
scenario) for each gain set, simulation vs twin.
"""
from __future__ import annotations

import json
import pathlib

import drsmc_jax  # noqa: F401  (sets the CPU XLA flag before JAX starts)
import jax
import numpy as np

from drsmc_jax import actuation_net as an
from drsmc_jax import config as cfglib
from drsmc_jax import controllers, evaluate, tuning
from drsmc_jax.actuator import ideal
from drsmc_jax.loop import make_rollout
from drsmc_jax.twin import twin_actuator, twin_arm
from train import tuning_cli
from train.common import fail


def square_metrics(arm, plant, ctrl, params, actuator, cfg) -> dict:
    sc, T = cfglib.scenario_from_config(cfg, "square", arm)
    run = jax.jit(make_rollout(plant, ctrl, T, sensor=cfglib.sensor_from_config(cfg), actuator=actuator,
                               record=("q", "q_ref", "tau")))
    m = evaluate.scenario_metrics(run(params, sc), cfg["scenario"]["square"], arm.dt)
    return {k: float(np.mean(evaluate.display_value(k, m[k]))) for k in ("rise_time", "settling_time", "overshoot", "ess")} | {
        "diverged": bool(m["diverged"])}


def main(argv=None):
    p = tuning_cli.parser(__doc__, controllers.names())
    p.add_argument("--net", default="runs/actuator/net.npz", help="trained actuation network")
    p.set_defaults(out="runs/transfer")
    args = p.parse_args(argv)
    cfg, arm, settings = tuning_cli.setup(args)
    try:
        net = an.load(args.net, arm.nj)
    except (FileNotFoundError, ValueError) as exc:
        fail(f"{exc} (train one with train.collect_actuator_data and train.train_actuator)")
    mlp = an.mlp_actuator(net, arm.rated_torque)
    base = tuning_cli.load_base(None, cfg, arm, args.controller)
    tuned = {}
    for tag, act in (("ideal", None), ("mlp", mlp)):
        st = tuning.law_stage(arm, cfg, args.controller, settings, base, actuator=act, sharding=tuning_cli.SHARDING)
        r = tuning_cli.run_stage(args, cfg, arm, settings, st, args.controller, f"{args.controller}_{tag}",
                                 "J_e", base, extra_meta={"actuator": tag})
        tuned[tag] = r["params"]
    ctrl = controllers.make(args.controller, arm)
    tw = twin_arm(arm)
    rows = {}
    for tag in ("ideal", "mlp"):
        sim_act = ideal(arm.rated_torque) if tag == "ideal" else mlp
        rows[tag] = {"sim": square_metrics(arm, arm, ctrl, tuned[tag], sim_act, cfg),
                     "twin": square_metrics(arm, tw, ctrl, tuned[tag], twin_actuator(arm), cfg)}
    print(f"\ntransfer ({args.controller}, square wave, means over joints):")
    print(f"{'tuned with':<17}{'where':<7}{'t_s [s]':>10}{'overshoot [%]':>15}{'e_ss [deg]':>12}{'t_r [s]':>10}")
    for tag, r in rows.items():
        for where in ("sim", "twin"):
            m = r[where]
            print(f"{tag + ' actuator':<17}{where:<7}{m['settling_time']:>10.4g}{m['overshoot']:>15.4g}"
                  f"{m['ess']:>12.4g}{m['rise_time']:>10.4g}{'  DIVERGED' if m['diverged'] else ''}")
    out = pathlib.Path(args.out)
    (out / "transfer.json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {out / 'transfer.json'}")
    return rows


if __name__ == "__main__":
    main()
