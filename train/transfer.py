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

import pathlib  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from drsmc_jax import config as cfglib  # noqa: E402
from drsmc_jax import controllers, evaluate, io_util, tune  # noqa: E402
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


def plot_transfer(path, traces: dict, dt: float, joint_names) -> None:
    """Fig. 4 style: one joint's square-wave response per gain set, simulation vs twin."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    j = 1  # the shoulder carries the most gravity load
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, tag in zip(axes, ("ideal", "mlp")):
        for where, ls in (("sim", "-"), ("twin", "-")):
            tr = traces[tag][where]
            t = np.arange(np.asarray(tr.q).shape[0]) * dt
            ax.plot(t, np.rad2deg(np.asarray(tr.q)[:, j]), ls, lw=1.2, label=where)
        ax.plot(t, np.rad2deg(np.asarray(tr.q_ref)[:, j]), "k--", lw=0.8, label="reference")
        ax.set_title(f"tuned with the {'ideal actuator' if tag == 'ideal' else 'actuation network'}")
        ax.set_xlabel("time [s]")
    axes[0].set_ylabel(f"{joint_names[j]} angle [deg]")
    axes[0].legend(fontsize=8)
    fig.suptitle("Transfer to the hardware twin (cf. Fig. 4)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    args = build_parser(controllers.names()).parse_args(argv)
    cfg, arm, settings, sharding = tuning_cli.setup(args)
    mlp, mlp_id = tuning_cli.load_actuator(args.net, arm)
    base = tuning_cli.load_base(None, cfg, arm, args.controller)
    tuned = {}
    for tag, act in (("ideal", None), ("mlp", mlp)):
        st = tune.law_stage(arm, cfg, args.controller, settings, base, actuator=act, sharding=sharding)
        r = tuning_cli.run_stage(cfg, arm, settings, st, args.controller, f"{args.controller}_{tag}", "J_e", base,
                                 out=args.out, resume=args.resume, progress=not args.no_progress, sharding=sharding,
                                 extra_meta={"actuator": tag}, actuator=act,
                                 actuator_id=mlp_id if act is not None else "")
        tuned[tag] = r["params"]
    ctrl = controllers.make(args.controller, arm)
    tw = twin_arm(arm)
    rows, traces = {}, {}
    for tag in ("ideal", "mlp"):
        sim_act = ideal(arm.rated_torque) if tag == "ideal" else mlp
        (ms, ts), (mt, tt) = (square_run(arm, arm, ctrl, tuned[tag], sim_act, cfg),
                              square_run(arm, tw, ctrl, tuned[tag], twin_actuator(arm), cfg))
        rows[tag], traces[tag] = {"sim": ms, "twin": mt}, {"sim": ts, "twin": tt}
    print(f"\ntransfer ({args.controller}, square wave, means over joints):")
    print(f"{'tuned with':<17}{'where':<7}{'t_s [s]':>10}{'overshoot [%]':>15}{'e_ss [deg]':>12}{'t_r [s]':>10}")
    for tag, r in rows.items():
        for where in ("sim", "twin"):
            m = r[where]
            print(f"{tag + ' actuator':<17}{where:<7}{m['settling_time']:>10.4g}{m['overshoot']:>15.4g}"
                  f"{m['ess']:>12.4g}{m['rise_time']:>10.4g}{'  DIVERGED' if m['diverged'] else ''}")
    out = pathlib.Path(args.out)
    io_util.write_json_atomic(out / "transfer.json", rows, indent=1)
    print(f"wrote {out / 'transfer.json'}")
    if args.plot:
        plot_transfer(args.plot, traces, arm.dt, arm.joint_names)
        print(f"wrote {args.plot}")
    return rows


if __name__ == "__main__":
    main()
