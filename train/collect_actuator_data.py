"""Excite the hardware twin and log its actuators (Sec. 3.2, 4.2).

    python -m train.collect_actuator_data [--runs 64] [--seconds 8] [--out runs/actuator/twin_log.npz]

A PID with the paper's gains tracks varied references on the twin (drsmc_jax.excitation
says which), whose drives add delay, current-loop lag, noise and ripple. Logged at 1 kHz:
commanded torque, joint velocity and angle, delivered torque (NPZ; format in
drsmc_jax/actuator_data.py). Default: 64 runs x 8 s = 512,000 samples per joint.
"""
from __future__ import annotations

from train import common




def build_parser():
    p = common.base_parser(__doc__, prog="python -m train.collect_actuator_data")
    p.add_argument("--runs", type=int, default=common.EXCITE_RUNS, help="excitation runs (one random reference each)")
    p.add_argument("--seconds", type=float, default=common.EXCITE_RUN_S, help="length of each run [s]")
    p.add_argument("--seed", type=int, default=common.EXCITE_SEED, help="seed for the references and the twin's noise")
    p.add_argument("--out", default="runs/actuator/twin_log.npz", help="where to write the log (NPZ)")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import time  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import numpy as np  # noqa: E402

from drsmc_jax import actuator_data, excitation  # noqa: E402
from drsmc_jax import config as cfglib  # noqa: E402
from train.common import fail  # noqa: E402


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        cfg = cfglib.load_config(args.config, args.set)
    except cfglib.ConfigError as exc:
        fail(str(exc))
    t0 = time.perf_counter()
    log, q, div = excitation.collect(cfg, args.runs, args.seconds, args.seed)
    path = actuator_data.save_log(args.out, log, q=q)
    n = log.tau.shape[0] * log.tau.shape[1]
    print(f"collected {args.runs} runs x {args.seconds:g} s = {n:,} samples per joint at {log.rate_hz:g} Hz "
          f"in {time.perf_counter() - t0:.1f}s ({int(div.sum())} runs diverged); wrote {path}")
    span = np.ptp(log.qvel, axis=(0, 1))
    print("joint velocity range [rad/s]: " + ", ".join(f"{v:.2f}" for v in span))
    return path


if __name__ == "__main__":
    common.entry(main)
