"""The hardware twin excited and logged (Sec. 3.2, 4.2): the data the actuation
network learns from, and a clean torque step through the twin's drives (Fig. 3).

A PID with the paper's gains (P=10, I=0.1, D=5; plus gravity feed-forward from the
nominal model so the arm holds its pose) tracks varied references (square, sine,
triangle, smooth step; 5-25 deg; 0.2-4 Hz) on the twin, whose drives add delay,
current-loop lag, noise and ripple."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import actuator_data, controllers, signals
from drsmc_jax import config as cfglib
from drsmc_jax.controllers.base import Controller
from drsmc_jax.loop import Scenario, make_rollout
from drsmc_jax.nominal import make_nominal
from drsmc_jax.twin import TwinConfig, twin_actuator, twin_arm

PAPER_PID = dict(kp=10.0, ki=0.1, kd=5.0, tf=0.002)  # Sec. 4.2 (tf: the D filter, 2 ms)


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
    """`runs` excitation runs of `seconds` on the twin of cfg's arm: (Log, q (runs, T, nj)
    [rad], diverged (runs,))."""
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


def twin_step_log(joint: int = 1, level: float = 10.0, T: int = 400, k_step: int = 100) -> actuator_data.Log:
    """The twin's drives answering a commanded torque step of `level` Nm on `joint` (joint at rest)."""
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
