"""PID with derivative filter, output clipping and conditional-integration anti-windup."""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax.controllers.base import Controller, Obs, register
from drsmc_jax.controllers.common import Filter, check_positive


class PIDLaw(NamedTuple):
    kp: jax.Array  # (nj,) Nm/rad
    ki: jax.Array  # (nj,) Nm/(rad s)
    kd: jax.Array  # (nj,) Nm s/rad


class PIDParams(NamedTuple):
    law: PIDLaw
    filter: Filter  # the derivative's low-pass


class PIDState(NamedTuple):
    integral: jax.Array  # (nj,) rad s, integral of e
    e_prev: jax.Array  # (nj,) rad
    d_filt: jax.Array  # (nj,) rad/s, filtered de/dt
    started: jax.Array  # () bool, False until the first update


def pid_update_math(params: PIDParams, state: PIDState, e, dt: float, u_max):
    """One PID step on error e = q_d - q. Returns (u, new_state, u_unsaturated)."""
    de = jnp.where(state.started, (e - state.e_prev) / dt, 0.0)
    g = params.law
    alpha = dt / (params.filter.tf + dt)
    d_filt = jnp.where(state.started, state.d_filt + alpha * (de - state.d_filt), 0.0)
    u_raw = g.kp * e + g.ki * state.integral + g.kd * d_filt
    u = jnp.clip(u_raw, -u_max, u_max)
    # Anti-windup: freeze the integral while saturated and e pushes further in.
    windup = (jnp.abs(u_raw) >= u_max) & (e * u_raw > 0)
    integral = jnp.where(windup, state.integral, state.integral + e * dt)
    return u, PIDState(integral, e, d_filt, jnp.asarray(True)), u_raw


@register("pid")
def make_pid(arm, *, u_max=None) -> Controller:
    dt = arm.dt
    u_max = np.asarray(arm.rated_torque if u_max is None else u_max, np.float64)

    def init(params: PIDParams, q0) -> PIDState:
        z = jnp.zeros_like(q0)
        return PIDState(z, z, z, jnp.asarray(False))

    def update(params: PIDParams, state: PIDState, obs: Obs):
        e = obs.q_ref - obs.q
        u, state, u_raw = pid_update_math(params, state, e, dt, jnp.asarray(u_max, e.dtype))
        return u, state, {"integral": state.integral, "d_filt": state.d_filt, "ref": obs.q_ref,
                          "dref": jnp.broadcast_to(obs.dq_ref, e.shape)}

    def check(p: PIDParams) -> None:
        check_positive(p, ("kp", "ki", "kd", "tf"), "pid")

    return Controller("pid", PIDParams, init, update, check)
