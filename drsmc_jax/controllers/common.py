"""Pieces shared by the controllers: the params parts more than one law has (the
TD's and the ESO's are drsmc_jax.td.TDParams and drsmc_jax.eso.ESOParams), sgn with
boundary layer, the derivative filter, the friction feed-forward, gain checks."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax.controllers import base


class Sliding(NamedTuple):
    """Surface s = c1 e1 + e2 (Eq. 15) and reaching law ds/dt = -xi sgn(s) - k s (Eq. 16)."""
    c1: jax.Array  # (nj,) 1/s, surface slope
    xi: jax.Array  # (nj,) rad/s^2, switching gain
    k: jax.Array  # (nj,) 1/s, proportional reaching gain
    phi: jax.Array  # (nj,) rad/s, boundary layer (0: exact sgn)


class Filter(NamedTuple):
    tf: jax.Array  # (nj,) s, low-pass time constant of a difference (0: none)


class FeedForward(NamedTuple):
    kf: jax.Array  # (nj,) friction feed-forward scale (1: Eq. 28 nominal, 0: off)


SWITCH_MODES = ("sign", "tanh")
# Velocity scale [rad/s] of the friction feed-forward's sgn: the TD's velocity
# decays smoothly to zero at a step's end, and an exact sgn there would flip
# +-f_c1 on round-off.
FF_V_EPS = 0.01


def law_reference(td, obs):
    """(q~_d, dq~_d, ddq~_d) the law tracks: the TD's outputs, or, where the scenario
    asks for reference feed-forward (obs.ref_ff), q_d and its analytic derivatives."""
    ff = jnp.asarray(obs.ref_ff) > 0
    return (jnp.where(ff, obs.q_ref, td.q1), jnp.where(ff, obs.dq_ref, td.q2),
            jnp.where(ff, obs.ddq_ref, td.q3))


def friction_feedforward(kf, fc1, fc2, dref):
    """tau_fw of Fig. 1: the nominal friction of Eq. 28 at the reference velocity,
    scaled per joint by kf (1: on, 0: off)."""
    return kf * (fc1 * jnp.tanh(dref / FF_V_EPS) + fc2 * dref)


def switch(s, phi, mode: str = "sign"):
    """sgn(s) of Eqs. 16-19. mode "sign": exact for phi == 0, else the boundary layer
    sat(s / phi). mode "tanh": tanh(s / phi), the smooth surrogate for gradients."""
    safe = jnp.where(phi > 0, phi, 1.0)
    if mode == "tanh":
        return jnp.tanh(s / safe)
    return jnp.where(phi > 0, jnp.clip(s / safe, -1.0, 1.0), jnp.sign(s))


def diff_filter(y, y_prev, d_prev, started, tf, dt: float):
    """Low-passed backward difference (time constant tf): a velocity estimate from angles."""
    raw = jnp.where(started, (y - y_prev) / dt, 0.0)
    a = dt / (tf + dt)
    return jnp.where(started, d_prev + a * (raw - d_prev), 0.0)


def check_positive(p, fields, who: str, strict: bool = False) -> None:
    for f in fields:
        v = np.asarray(base.get(p, f))
        ok = v > 0 if strict else v >= 0
        if not np.all(ok):
            raise ValueError(f"{who} gains: '{f}' must be {'>' if strict else '>='} 0, got {v.tolist()}")
