"""Excite the hardware twin and log its actuators (Sec. 3.2, 4.2).

    python -m train.collect_actuator_data [--runs 64] [--seconds 8] [--out runs/actuator/twin_log.npz]

A PID with the paper's gains (P=10, I=0.1, D=5; plus gravity feed-forward from
the nominal model so the arm holds its pose) tracks varied references
(square, sine, triangle, smooth step; 5-25 deg; 0.2-4 Hz) on the twin, whose
drives add delay, current-loop lag, noise and ripple. Logged at 1 kHz:
commanded torque, joint velocity and angle, delivered torque (NPZ; format in
drsmc_jax/actuator_data.py). Default: 64 runs x 8 s = 512,000 samples per joint.
"""
from __future__ import annotations

from train import common


def build_parser():
    p = common.base_parser(__doc__, prog="python -m train.collect_actuator_data")
    p.add_argument("--runs", type=int, default=64, help="excitation runs (one random reference each)")
    p.add_argument("--seconds", type=float, default=8.0, help="length of each run [s]")
    p.add_argument("--seed", type=int, default=0, help="seed for the references and the twin's noise")
    p.add_argument("--out", default="runs/actuator/twin_log.npz", help="where to write the log (NPZ)")
    return p


# --help answers before JAX loads (the imports below take seconds)
if __name__ == "__main__" and common.help_requested():
    build_parser().parse_args()

import time  # noqa: E402

import drsmc_jax  # noqa: E402,F401  (sets the CPU XLA flag before JAX starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from drsmc_jax import actuator_data, controllers, signals  # noqa: E402
from drsmc_jax import config as cfglib  # noqa: E402
from drsmc_jax.controllers.base import Controller  # noqa: E402
from drsmc_jax.loop import Scenario, make_rollout  # noqa: E402
from drsmc_jax.nominal import make_nominal  # noqa: E402
from drsmc_jax.twin import TwinConfig, twin_actuator, twin_arm  # noqa: E402
from train.common import fail  # noqa: E402

PAPER_PID = dict(kp=10.0, ki=0.1, kd=5.0, tf=0.002)


def excitation_controller(arm) -> Controller:
    """PID (Sec. 4.2 gains) + G0(q) feed-forward of the nominal model."""
    pid = controllers.make("pid", arm)
    nom = make_nominal(arm)

    def update(p, s, obs):
        u, s, aux = pid.update(p, s, obs)
        g = nom.bias(obs.q, jnp.zeros_like(obs.q))
        r = jnp.asarray(arm.rated_torque, u.dtype)
        return jnp.clip(u + g, -r, r), s, aux

    return Controller("pid+g", pid.params_type, pid.init, update, pid.check)


def collect(cfg, runs: int, seconds: float, seed: int, twin_cfg: TwinConfig = TwinConfig()):
    arm = cfglib.arm_from_config(cfg)
    tw = twin_arm(arm, twin_cfg)
    ctrl = excitation_controller(arm)
    params = controllers.params_from_dict(controllers.make("pid", arm), PAPER_PID, arm.nj)
    T = int(round(seconds / arm.dt))
    run = make_rollout(tw, ctrl, T, sensor=cfglib.sensor_from_config(cfg),
                       actuator=twin_actuator(arm, twin_cfg, jax.random.PRNGKey(seed + 1)),
                       record=("q", "dq", "tau_cmd", "tau"))
    key = jax.random.PRNGKey(seed)
    q0 = jnp.asarray(cfglib.q0_from_config(cfg, arm), jnp.zeros(0).dtype)
    refs = signals.random_references(key, runs, arm.nj, amp_deg=(5.0, 25.0), freq=(0.2, 4.0),
                                     forms=("square", "sine", "triangle", "smooth_step"))
    refs = refs._replace(offset=refs.offset + q0)
    dist = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (runs,) + x.shape), signals.no_disturbance(arm.nj))
    sc = Scenario(refs, dist, jax.random.split(jax.random.fold_in(key, 1), runs), jnp.broadcast_to(q0, (runs, arm.nj)))
    tr = jax.jit(jax.vmap(run, in_axes=(None, 0)))(params, sc)
    r = jnp.asarray(arm.rated_torque, tr.tau_cmd.dtype)
    log = actuator_data.Log(np.asarray(jnp.clip(tr.tau_cmd, -r, r)), np.asarray(tr.dq), np.asarray(tr.tau),
                            1.0 / arm.dt, arm.joint_names)
    return log, np.asarray(tr.q), np.asarray(tr.diverged)


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        cfg = cfglib.load_config(args.config, args.set)
    except cfglib.ConfigError as exc:
        fail(str(exc))
    t0 = time.perf_counter()
    log, q, div = collect(cfg, args.runs, args.seconds, args.seed)
    path = actuator_data.save_log(args.out, log, q=q)
    n = log.tau.shape[0] * log.tau.shape[1]
    print(f"collected {args.runs} runs x {args.seconds:g} s = {n:,} samples per joint at {log.rate_hz:g} Hz "
          f"in {time.perf_counter() - t0:.1f}s ({int(div.sum())} runs diverged); wrote {path}")
    span = np.ptp(log.qvel, axis=(0, 1))
    print("joint velocity range [rad/s]: " + ", ".join(f"{v:.2f}" for v in span))
    return path


if __name__ == "__main__":
    main()
