"""The transfer experiment of Fig. 4: tune one controller twice, with the ideal
actuator and with the learned actuation network in the loop, then run both
gain sets in simulation and on the hardware twin.

    python -m train.transfer [--controller drsmc] [--net runs/actuator/net.npz] [--out runs/transfer]

Needs a trained network (train.collect_actuator_data, then train.train_actuator).
Prints settling time and overshoot (means over the joints, square-wave
scenario) for each gain set, simulation vs twin.
"""
from __future__ import annotations

from train import common


def build_parser(names=common.CONTROLLERS):
    """`names`: the --controller choices (main passes the live registry)."""
    p = common.tuning_parser(__doc__, names, prog="python -m train.transfer")
    p.add_argument("--net", default="runs/actuator/net.npz", help="trained actuation network")
    p.add_argument("--plot", default=None, help="PNG path for the Fig. 4 style plot (default: no plot)")
    p.set_defaults(out="runs/transfer")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import concurrent.futures  # noqa: E402
import pathlib  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from drsmc_jax import config as cfglib  # noqa: E402
from drsmc_jax import controllers, evaluate, io_util, plots, tune  # noqa: E402
from drsmc_jax.actuator import ideal  # noqa: E402
from drsmc_jax.loop import make_rollout  # noqa: E402
from drsmc_jax.twin import twin_actuator, twin_arm  # noqa: E402
from train import tuning_cli  # noqa: E402


def square_run(arm, plant, ctrl, params, actuator, cfg):
    sc, T = cfglib.scenario_from_config(cfg, "square", arm)
    run = jax.jit(make_rollout(plant, ctrl, T, sensor=cfglib.sensor_from_config(cfg), actuator=actuator,
                               record=("q", "q_ref", "tau")))
    tr = run(params, sc)
    m = evaluate.scenario_metrics(tr, cfglib.scenario_spec(cfg, "square"), arm.dt)
    return {k: float(np.mean(evaluate.display_value(k, m[k]))) for k in ("rise_time", "settling_time", "overshoot", "ess")} | {
        "diverged": bool(m["diverged"])}, tr




def run(cfg, arm, settings, sharding, controller: str, net, out, *, resume: bool = False, progress: bool = True,
        plot=None, tuned: dict | None = None) -> dict:
    """Tune `controller`'s law twice (ideal actuator, network `net` in the loop), run both
    gain sets on the square wave in simulation and on the twin; write transfer.json under
    `out` (and the plot). Returns {"ideal"|"mlp": {"sim"|"twin": metrics}}.
    `tuned` ({"ideal"|"mlp": params}): gains tuned elsewhere with each actuator (as
    train.reproduce's pipelines do); then nothing is tuned here."""
    mlp, mlp_id = tuning_cli.load_actuator(net, arm)
    ctrl = controllers.make(controller, arm)
    if tuned is None:
        tuned = tune_both(cfg, arm, settings, sharding, controller, mlp, mlp_id, out, resume=resume,
                          progress=progress)
    return compare(cfg, arm, ctrl, controller, tuned, mlp, out, plot)


def tune_both(cfg, arm, settings, sharding, controller, mlp, mlp_id, out, *, resume, progress) -> dict:
    """The law tuned from the defaults with the ideal actuator and with the network."""
    base = tuning_cli.load_base(None, cfg, arm, controller)
    tuned = {}
    for tag, act in (("ideal", None), ("mlp", mlp)):
        done = pathlib.Path(out) / f"{controller}_{tag}.json"
        if resume and done.is_file():  # a finished tune is kept
            tuned[tag] = tuning_cli.load_base(str(done), cfg, arm, controller)
            print(f"kept the finished tune {done}")
            continue
        # a tune that never started has no checkpoint: it starts afresh
        ckpt = tune.checkpoint_path(out, f"{controller}_{tag}")
        st = tune.law_stage(arm, cfg, controller, settings, base, actuator=act, sharding=sharding)
        r = tuning_cli.run_stage(cfg, arm, settings, st, controller, f"{controller}_{tag}", "J_e", base,
                                 out=out, resume=resume and ckpt.is_file(), progress=progress, sharding=sharding,
                                 extra_meta={"actuator": tag}, actuator=act,
                                 actuator_id=mlp_id if act is not None else "")
        tuned[tag] = r["params"]
    return tuned


def compare(cfg, arm, ctrl, controller, tuned, mlp, out, plot) -> dict:
    """Both gain sets on the square wave in simulation and on the twin."""
    tw = twin_arm(arm)
    rows, traces = {}, {}
    # the four runs compile in threads of their own (the compiles overlap; the same numbers)
    with concurrent.futures.ThreadPoolExecutor(max_workers=4) as pool:
        futs = {(tag, where): pool.submit(square_run, arm, plant, ctrl, tuned[tag], act, cfg)
                for tag in ("ideal", "mlp")
                for where, plant, act in (("sim", arm, ideal(arm.rated_torque) if tag == "ideal" else mlp),
                                          ("twin", tw, twin_actuator(arm)))}
        for tag in ("ideal", "mlp"):
            (ms, ts), (mt, tt) = futs[tag, "sim"].result(), futs[tag, "twin"].result()
            rows[tag], traces[tag] = {"sim": ms, "twin": mt}, {"sim": ts, "twin": tt}
    print(f"\ntransfer ({controller}, square wave, means over joints):")
    print(f"{'tuned with':<17}{'where':<7}{'t_s [s]':>10}{'overshoot [%]':>15}{'e_ss [deg]':>12}{'t_r [s]':>10}")
    for tag, r in rows.items():
        for where in ("sim", "twin"):
            m = r[where]
            print(f"{tag + ' actuator':<17}{where:<7}{m['settling_time']:>10.4g}{m['overshoot']:>15.4g}"
                  f"{m['ess']:>12.4g}{m['rise_time']:>10.4g}{'  DIVERGED' if m['diverged'] else ''}")
    out = pathlib.Path(out)
    io_util.write_json_atomic(out / "transfer.json", rows, indent=1)
    print(f"wrote {out / 'transfer.json'}")
    if plot:
        plots.plot_transfer(plot, traces, arm.dt, arm.joint_names)
        print(f"wrote {plot}")
    return rows


def main(argv=None):
    args = build_parser(controllers.names()).parse_args(argv)
    cfg, arm, settings, sharding = tuning_cli.setup(args)
    return run(cfg, arm, settings, sharding, args.controller, args.net, args.out, resume=args.resume,
               progress=not args.no_progress, plot=args.plot)


if __name__ == "__main__":
    common.entry(main)
