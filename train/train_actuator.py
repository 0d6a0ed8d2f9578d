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
    p.add_argument("--epochs", type=int, default=30, help="most training epochs (early stopping may end sooner)")
    p.add_argument("--batch", type=int, default=1024, help="minibatch size")
    p.add_argument("--lr", type=float, default=2e-3, help="adam learning rate")
    p.add_argument("--patience", type=int, default=5,
                   help="early stopping: epochs without a better validation loss")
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

import json  # noqa: E402
import pathlib  # noqa: E402
import time  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from drsmc_jax import actuation_net as an  # noqa: E402
from drsmc_jax import actuator_data  # noqa: E402
from train.common import fail  # noqa: E402


def twin_step_log(joint: int = 1, level: float = 10.0, T: int = 400, k_step: int = 100) -> actuator_data.Log:
    """The twin's drives answering a commanded torque step on `joint` (joint at rest)."""
    import jax
    from drsmc_jax import config as cfglib
    from drsmc_jax.twin import twin_actuator
    arm = cfglib.arm_from_config(cfglib.load_config())
    act = twin_actuator(arm)
    cmd = np.zeros((T, arm.nj))
    cmd[k_step:, joint] = level
    qv = np.zeros_like(cmd)

    def body(st, x):
        tau, st = act.apply(st, *x)
        return st, tau
    tau = np.asarray(jax.lax.scan(body, act.init(arm.nj, jnp.float32),
                                  (jnp.asarray(cmd, jnp.float32), jnp.asarray(qv, jnp.float32)))[1])
    return actuator_data.Log(cmd[None], qv[None], tau[None], 1.0 / arm.dt, arm.joint_names)


def plot_validation(path, net, log: actuator_data.Log, joint: int = 1, window: float = 0.3) -> None:
    """Fig. 3: commanded (= ideal model), delivered and MLP-predicted torque around the
    largest commanded step of the log's first run."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    H = net.history
    tc, qv, tq = log.tau_cmd[0], log.qvel[0], log.tau[0]
    k = int(np.argmax(np.abs(np.diff(tc[:, joint])))) + 1
    n = int(window * log.rate_hz)
    lo, hi = max(H, k - n // 3), min(len(tc), k + n)
    idx = np.arange(lo, hi)
    th = np.stack([tc[i - H + 1:i + 1] for i in idx])
    vh = np.stack([qv[i - H + 1:i + 1] for i in idx])
    pred = np.asarray(an.predict(net, jnp.asarray(th, jnp.float32), jnp.asarray(vh, jnp.float32)))[:, joint]
    t = (idx - k) / log.rate_hz
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, tc[idx, joint], "k--", lw=1, label="commanded (= ideal model)")
    ax.plot(t, tq[idx, joint], lw=1.4, label="delivered (twin)")
    ax.plot(t, pred, lw=1.2, label="actuation network")
    ax.set_xlabel("time from step [s]")
    ax.set_ylabel(f"{log.joint_names[joint]} torque [Nm]")
    ax.legend()
    ax.set_title("Actuation network validation (cf. Fig. 3)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        log = actuator_data.read_log(args.data, rate_hz=args.rate, expect_rate=args.expect_rate)
    except actuator_data.LogError as exc:
        fail(str(exc))
    n = log.tau.shape[0] * log.tau.shape[1]
    print(f"log: {log.tau.shape[0]} run(s), {n:,} samples per joint, {len(log.joint_names)} joints, {log.rate_hz:g} Hz")
    t0 = time.perf_counter()
    res = actuator_data.train(log, epochs=args.epochs, batch=args.batch, lr=args.lr, patience=args.patience,
                              seed=args.seed, steps_per_epoch=args.steps_per_epoch, progress=not args.no_progress)
    v = res.val
    print(f"trained {res.epochs} epochs in {time.perf_counter() - t0:.1f}s; validation split:")
    print(f"{'joint':<14}{'RMS net':>10}{'RMS ideal':>11}{'MAE net':>10}{'MAE ideal':>11}  [Nm]")
    for j, name in enumerate(log.joint_names):
        print(f"{name:<14}{v['rms'][j]:>10.4f}{v['rms_ideal'][j]:>11.4f}{v['mae'][j]:>10.4f}{v['mae_ideal'][j]:>11.4f}")
    print(f"{'mean':<14}{v['rms'].mean():>10.4f}{v['rms_ideal'].mean():>11.4f}{v['mae'].mean():>10.4f}"
          f"{v['mae_ideal'].mean():>11.4f}   (paper: MAE 0.297 net vs 0.578 ideal)")
    meta = {"data": str(args.data), "epochs": res.epochs, "seed": args.seed, "history_log": res.history,
            "val": {k: np.asarray(x).tolist() for k, x in v.items()}}
    path = an.save(args.out, res.net, meta)
    print(f"wrote {path}")
    if args.plot:
        from drsmc_jax import config as cfglib
        twin_data = log.joint_names == cfglib.arm_from_config(cfglib.load_config()).joint_names
        # on twin data, show a clean commanded step through the twin's drives (as in Fig. 3)
        plot_validation(args.plot, res.net, twin_step_log() if twin_data else log)
        print(f"wrote {args.plot}")
    return res


if __name__ == "__main__":
    main()
