"""Train the actuation network (Sec. 3.2): one MLP per joint (4 x 16, ELU) from
the last 10 commanded torques and joint velocities to the delivered torque.

    python -m train.train_actuator [--data runs/actuator/twin_log.npz] [--out runs/actuator/net.npz]
    python -m train.train_actuator --data my_robot.csv --rate 1000     # a user's own log

80/20 split by runs (or by time for a single run), adam, early stopping.
Prints RMS and mean absolute error on the validation split for the network
and for the ideal model (delivered = commanded), and writes the weights with
their normalisation and history length (drsmc_jax.actuation_net.load reads
them). --plot writes a Fig. 3-style validation plot.
"""
from __future__ import annotations

from train import common


def build_parser():
    p = common.base_parser(__doc__, prog="python -m train.train_actuator")
    p.add_argument("--data", default="runs/actuator/twin_log.npz",
                   help="NPZ or CSV actuator log; a CSV names its columns tau_cmd_<j>, qvel_<j>, tau_<j> with "
                   "joints numbered from 1, plus an optional time [s] column")
    p.add_argument("--rate", type=float, default=None, help="sample rate [Hz] if the log does not say")
    p.add_argument("--expect-rate", type=float, default=1000.0, help="the controller's rate the log must match")
    p.add_argument("--out", default="runs/actuator/net.npz", help="where to write the trained network (NPZ)")
    # unset: drsmc_jax.actuator_data.train's keyword defaults, the one source of them
    p.add_argument("--epochs", type=int, default=None,
                   help="most training epochs, early stopping may end sooner (default: 30, actuator_data.train's)")
    p.add_argument("--batch", type=int, default=None, help="minibatch size (default: 1024, actuator_data.train's)")
    p.add_argument("--lr", type=float, default=None, help="adam learning rate (default: 2e-3, actuator_data.train's)")
    p.add_argument("--patience", type=int, default=None,
                   help="early stopping: epochs without a better validation loss (default: 5, actuator_data.train's)")
    p.add_argument("--steps-per-epoch", type=int, default=None,
                   help="minibatches per epoch (default: training windows // --batch, about one pass)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed for the train/validation split, the initial weights and the batches")
    p.add_argument("--plot", default=None, help="PNG path for the validation plot (default: no plot)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import time  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import numpy as np  # noqa: E402

from drsmc_jax import actuation_net as an  # noqa: E402
from drsmc_jax import actuator_data, excitation, plots  # noqa: E402
from train.common import fail  # noqa: E402


def fit(log: actuator_data.Log, data_label: str, out, *, plot=None, seed: int = 0, progress: bool = True,
        **train_kw) -> actuator_data.TrainResult:
    """Train on `log`, print the validation table, write the network to `out` (and the
    Fig. 3 plot to `plot`); train_kw go to actuator_data.train."""
    n = log.tau.shape[0] * log.tau.shape[1]
    print(f"log: {log.tau.shape[0]} run(s), {n:,} samples per joint, {len(log.joint_names)} joints, {log.rate_hz:g} Hz")
    t0 = time.perf_counter()
    res = actuator_data.train(log, seed=seed, progress=progress, **train_kw)
    v = res.val
    print(f"trained {res.epochs} epochs in {time.perf_counter() - t0:.1f}s; validation split:")
    print(f"{'joint':<14}{'RMS net':>10}{'RMS ideal':>11}{'MAE net':>10}{'MAE ideal':>11}  [Nm]")
    for j, name in enumerate(log.joint_names):
        print(f"{name:<14}{v['rms'][j]:>10.4f}{v['rms_ideal'][j]:>11.4f}{v['mae'][j]:>10.4f}{v['mae_ideal'][j]:>11.4f}")
    print(f"{'mean':<14}{v['rms'].mean():>10.4f}{v['rms_ideal'].mean():>11.4f}{v['mae'].mean():>10.4f}"
          f"{v['mae_ideal'].mean():>11.4f}   (paper: MAE 0.297 net vs 0.578 ideal)")
    meta = {"data": data_label, "epochs": res.epochs, "seed": seed, "history_log": res.history,
            "val": {k: np.asarray(x).tolist() for k, x in v.items()}}
    path = an.save(out, res.net, meta)
    print(f"wrote {path}")
    if plot:
        from drsmc_jax import config as cfglib
        twin_data = log.joint_names == cfglib.arm_from_config(cfglib.load_config()).joint_names
        # on twin data, show a clean commanded step through the twin's drives (as in Fig. 3)
        plots.plot_validation(plot, res.net, excitation.twin_step_log() if twin_data else log)
        print(f"wrote {plot}")
    return res


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        log = actuator_data.read_log(args.data, rate_hz=args.rate, expect_rate=args.expect_rate)
    except actuator_data.LogError as exc:
        fail(str(exc))
    given = {k: getattr(args, k) for k in ("epochs", "batch", "lr", "patience", "steps_per_epoch")
             if getattr(args, k) is not None}
    return fit(log, str(args.data), args.out, plot=args.plot, seed=args.seed, progress=not args.no_progress, **given)


if __name__ == "__main__":
    common.entry(main)
