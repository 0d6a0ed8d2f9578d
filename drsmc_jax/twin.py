"""The hardware twin: a stand-in for the real robot that the controller and its
nominal model do not know exactly (DESIGN.md, "The hardware twin").

It differs from the nominal arm the way hardware does:
- actuation: a delay of `delay_steps` samples, a first-order current-loop lag,
  white torque noise and position-dependent ripple (cogging), then the rated
  clip (an `Actuator`, its state in the scan carry);
- plant: link masses/inertias scaled and a payload on the last link, and static
  (Stribeck) friction on top of Eq. 28.

Its ground-truth settings are for data collection and for the "experiments";
the tuner never reads them (it sees only logged data or the learned network).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from drsmc_jax.actuator import Actuator
from drsmc_jax.nominal import perturbed_model
from drsmc_jax.plant import Arm


@dataclasses.dataclass(frozen=True)
class TwinConfig:
    delay_steps: int = 3  # actuation delay [samples] (3-4 on the paper's robot)
    current_tau: float = 0.002  # current-loop time constant [s]
    noise_frac: float = 0.01  # torque noise std, fraction of rated torque
    ripple_frac: float = 0.02  # ripple amplitude, fraction of rated torque
    ripple_cycles: float = 50.0  # ripple periods per joint revolution
    stribeck_frac: float = 0.3  # static friction above Coulomb, fraction of f_c1
    stribeck_vel: float = 0.02  # Stribeck velocity [rad/s]
    mass_scale: float = 1.08
    inertia_scale: float = 1.08
    payload: float = 0.5  # kg on the last link


class TwinActState(NamedTuple):
    buf: jax.Array  # (delay, nj) commanded torques in flight, oldest first
    lag: jax.Array  # (nj,) current-loop output
    key: jax.Array
    step: jax.Array
    q: jax.Array  # (nj,) joint angle for the ripple (set by the loop via qvel integration)


def twin_actuator(arm: Arm, cfg: TwinConfig = TwinConfig(), key=None) -> Actuator:
    """commanded torque -> delivered joint torque of the twin's drives."""
    rated = np.asarray(arm.rated_torque, np.float64)
    dt = arm.dt
    a = dt / (cfg.current_tau + dt)
    key0 = jax.random.PRNGKey(7) if key is None else key

    def init(nj, dtype):
        z = jnp.zeros(nj, dtype)
        return TwinActState(jnp.zeros((cfg.delay_steps, nj), dtype), z, key0, jnp.asarray(0), z)

    def apply(s: TwinActState, tau_cmd, qvel):
        r = jnp.asarray(rated, tau_cmd.dtype)
        u = jnp.clip(tau_cmd, -r, r)
        if cfg.delay_steps > 0:
            out = s.buf[0]
            buf = jnp.concatenate([s.buf[1:], u[None]], 0)
        else:
            out, buf = u, s.buf
        lag = s.lag + a * (out - s.lag)
        q = s.q + qvel * dt
        noise = cfg.noise_frac * r * jax.random.normal(jax.random.fold_in(s.key, s.step), u.shape, u.dtype)
        ripple = cfg.ripple_frac * r * jnp.sin(cfg.ripple_cycles * q)
        tau = jnp.clip(lag + noise + ripple, -r, r)
        return tau, TwinActState(buf, lag, s.key, s.step + 1, q)

    return Actuator("twin", init, apply)


def twin_arm(arm: Arm, cfg: TwinConfig = TwinConfig()) -> Arm:
    """The twin's plant: the arm with link-parameter error, payload and Stribeck friction."""
    m = perturbed_model(arm, cfg.mass_scale, cfg.inertia_scale, cfg.payload)
    return dataclasses.replace(arm, mj_model=m, mjx_model=mjx.put_model(m),
                               fs=np.asarray(arm.fc1) * cfg.stribeck_frac, vs=float(cfg.stribeck_vel))
