"""Jit-able, batched performance metrics.

Arrays are (..., T, nj) with time on axis -2; window bounds and rates are
static Python numbers. Table 1 (step response): rise time to 90%, 2% settling
time, percentage overshoot, absolute steady-state error. Table 2 (after the
disturbance starts): M_p, M_p-p, M_a. Plus IAE, ISE and a chattering index.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np


SETTLING_BAND = 0.02  # t_s: within 2 % of the step (Table 1)


def step_metrics(y, y_ref, dt: float, k0: int, k1: int, *, band: float = SETTLING_BAND,
                 rise_level: float = 0.9, ss_samples: int | None = None) -> dict:
    """Metrics of the step of y_ref at sample k0, over the window [k0, k1).

    The step goes from y_ref[k0-1] (y[0] if k0 == 0) to target y_ref[k0].
    rise_time: first time y covers rise_level of the step (inf if never).
    settling_time: time after which |y - target| stays within band*|step|.
    overshoot: percent of |step| by which y passes the target (>= 0).
    ess: mean |y - target| over the last ss_samples of the window
    (default: last 10%).
    """
    n = k1 - k0
    ss = ss_samples if ss_samples is not None else max(1, n // 10)
    target = y_ref[..., k0, :]
    start = y_ref[..., k0 - 1, :] if k0 > 0 else y[..., 0, :]
    step = target - start
    w = y[..., k0:k1, :]
    sgn = jnp.where(step >= 0, 1.0, -1.0)
    size = jnp.abs(step)
    progress = (w - start[..., None, :]) * sgn[..., None, :]
    reached = progress >= rise_level * size[..., None, :]
    idx = jnp.arange(n)[:, None]
    first = jnp.min(jnp.where(reached, idx, n), axis=-2)
    rise = jnp.where(first < n, first * dt, jnp.inf)
    err = w - target[..., None, :]
    outside = jnp.abs(err) > band * size[..., None, :]
    last_out = jnp.max(jnp.where(outside, idx, -1), axis=-2)
    settle = jnp.where(last_out >= n - 1, jnp.inf, (last_out + 1) * dt)
    over = jnp.maximum(jnp.max(err * sgn[..., None, :], axis=-2), 0.0) / size * 100.0
    ess = jnp.mean(jnp.abs(err[..., n - ss:, :]), axis=-2)
    return dict(rise_time=rise, settling_time=settle, overshoot=over, ess=ess)


def disturbance_metrics(e, dt: float, t1: float, cycle_s: float, n_cycles: int = 10) -> dict:
    """Table 2 on tracking error e = q_d - q after the disturbance starts at t1.

    M_p: max |e| for t >= t1. M_pp: mean over the last n_cycles cycles (of
    length cycle_s, the disturbance period) of max(e) - min(e). M_a: mean |e|
    over those cycles.
    """
    T = e.shape[-2]
    k1 = int(round(t1 / dt))
    N = int(round(cycle_s / dt))
    if k1 >= T:
        raise ValueError(f"disturbance start t1={t1}s is after the horizon ({T * dt:.3f}s)")
    nc = min(n_cycles, (T - k1) // N)
    if nc < 1:
        raise ValueError(f"horizon leaves less than one {cycle_s}s cycle after t1={t1}s")
    m_p = jnp.max(jnp.abs(e[..., k1:, :]), axis=-2)
    tail = e[..., T - nc * N:, :]
    cyc = tail.reshape(tail.shape[:-2] + (nc, N, tail.shape[-1]))
    m_pp = jnp.mean(jnp.max(cyc, axis=-2) - jnp.min(cyc, axis=-2), axis=-2)
    m_a = jnp.mean(jnp.abs(tail), axis=-2)
    return dict(M_p=m_p, M_pp=m_pp, M_a=m_a)


def iae(e, dt: float):
    return jnp.sum(jnp.abs(e), axis=-2) * dt


def ise(e, dt: float):
    return jnp.sum(e * e, axis=-2) * dt


def chattering(tau):
    """Mean absolute torque change per control step [Nm/step] (total variation rate)."""
    return jnp.mean(jnp.abs(jnp.diff(tau, axis=-2)), axis=-2)


def to_numpy(d: dict) -> dict:
    return {k: np.asarray(v) for k, v in d.items()}
