"""Pieces shared by the TD-based controllers: sgn with boundary layer, the
sliding surface and reaching law, derivative filter, TD checks."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from drsmc_jax.td import TDParams

TD_FIELDS = TDParams._fields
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


def td_params(p) -> TDParams:
    return TDParams(*(getattr(p, f) for f in TD_FIELDS))


def diff_filter(y, y_prev, d_prev, started, tf, dt: float):
    """Low-passed backward difference (time constant tf): a velocity estimate from angles."""
    raw = jnp.where(started, (y - y_prev) / dt, 0.0)
    a = dt / (tf + dt)
    return jnp.where(started, d_prev + a * (raw - d_prev), 0.0)


def check_positive(p, fields, who: str, strict: bool = False) -> None:
    for f in fields:
        v = np.asarray(getattr(p, f))
        ok = v > 0 if strict else v >= 0
        if not np.all(ok):
            raise ValueError(f"{who} gains: '{f}' must be {'>' if strict else '>='} 0, got {v.tolist()}")
