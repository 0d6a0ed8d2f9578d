"""Tuning objectives of Sec. 3.1, per joint, jit-able and batched.

Arrays are (..., T, nj), time on axis -2; the result is (..., nj).

J(n), Eq. 25 (ESO):
    J = l1 J1 + l2 J2,
    J1 = 1/T int (l01 t |eta1| + l02 t |eta2|) dt,  eta = z - x (true states),
    J2 = max_t |a/b + b/a|,  a = u, b = l03 b0 z3.
  Guard: |a/b + b/a| = (a^2 + b^2) / |a b| is evaluated as
  (a^2 + b^2) / (|a b| + eps^2), eps = j2_eps (default 0.5, 5% of the
  smallest rated torque), so near-zero torques or z3 give a large but finite
  value instead of inf/NaN.

J_e(n), Eqs. 26-27 (control law):
    J_e = l1 J1 + l2 J2 + l3 J3,
    J1 = 1/T int (e01 |e1| + e02 |e2|) dt,   e1 = q_d - q, e2 = dq_d - dq,
    J2 = max_{t >= T0} |e1| / A,  A = max_t |q_d - q_d(0)| (floored at a_min),
    J3 = mean |e1| over the last dT seconds (steady state).
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class ESOWeights(NamedTuple):
    l1: float = 2.0
    l2: float = 1.0
    l01: float = 2.0
    l02: float = 1.0
    l03: float = 3.0
    j2_eps: float = 0.5  # guard scale of J2 (torque units)


class LawWeights(NamedTuple):
    l1: float = 1.0
    l2: float = 10.0
    l3: float = 2000.0
    e01: float = 2.0
    e02: float = 1.0
    T0: float = 0.3  # s
    dT: float = 0.1  # s
    a_min: float = 1e-3  # rad


def eso_objective(z, q, dq, u, b0, dt: float, w: ESOWeights = ESOWeights()):
    """Eq. 25. z: (..., T, nj, 3) ESO states; q, dq: true states; u: torque; b0: (..., nj)."""
    T = q.shape[-2]
    t = (jnp.arange(T) * dt)[:, None]
    eta1 = jnp.abs(z[..., 0] - q)
    eta2 = jnp.abs(z[..., 1] - dq)
    J1 = jnp.sum(w.l01 * t * eta1 + w.l02 * t * eta2, axis=-2) * dt / (T * dt)
    a = u
    b = w.l03 * jnp.expand_dims(b0, -2) * z[..., 2]
    J2 = jnp.max((a * a + b * b) / (jnp.abs(a * b) + w.j2_eps ** 2), axis=-2)
    return w.l1 * J1 + w.l2 * J2, {"J1": J1, "J2": J2}


def law_objective(q, dq, q_ref, dt: float, w: LawWeights = LawWeights()):
    """Eqs. 26-27 on true q, dq against the desired q_d (dq_d by backward difference)."""
    T = q.shape[-2]
    e1 = q_ref - q
    dq_ref = jnp.concatenate([jnp.zeros_like(q_ref[..., :1, :]), jnp.diff(q_ref, axis=-2) / dt], axis=-2)
    e2 = dq_ref - dq
    J1 = jnp.mean(w.e01 * jnp.abs(e1) + w.e02 * jnp.abs(e2), axis=-2)
    amp = jnp.maximum(jnp.max(jnp.abs(q_ref - q_ref[..., :1, :]), axis=-2), w.a_min)
    k0 = min(int(round(w.T0 / dt)), T - 1)
    J2 = jnp.max(jnp.abs(e1[..., k0:, :]), axis=-2) / amp
    k1 = max(0, T - max(1, int(round(w.dT / dt))))
    J3 = jnp.mean(jnp.abs(e1[..., k1:, :]), axis=-2)
    return w.l1 * J1 + w.l2 * J2 + w.l3 * J3, {"J1": J1, "J2": J2, "J3": J3}


def law_reducer(dt: float, horizon: int, w: LawWeights = LawWeights()):
    """J_e accumulated inside the rollout (no stored trace); equals `law_objective`.

    Returns a loop.Reducer whose result is (J_e, {"J1", "J2", "J3"}), each (nj,)."""
    from drsmc_jax.loop import Reducer

    k0 = min(int(round(w.T0 / dt)), horizon - 1)
    k1 = max(0, horizon - max(1, int(round(w.dT / dt))))
    n3 = horizon - k1

    def init(nj, dtype):
        z = jnp.zeros(nj, dtype)
        return dict(ref_prev=z, ref0=z, j1=z, amp=z, maxe=z, j3=z)

    def update(acc, rec, k):
        q, dq, qr = rec["q"], rec["dq"], rec["q_ref"]
        first = k == 0
        ref0 = jnp.where(first, qr, acc["ref0"])
        dq_ref = jnp.where(first, 0.0, (qr - acc["ref_prev"]) / dt)
        e1 = qr - q
        e2 = dq_ref - dq
        return dict(
            ref_prev=qr, ref0=ref0,
            j1=acc["j1"] + w.e01 * jnp.abs(e1) + w.e02 * jnp.abs(e2),
            amp=jnp.maximum(acc["amp"], jnp.abs(qr - ref0)),
            maxe=jnp.where(k >= k0, jnp.maximum(acc["maxe"], jnp.abs(e1)), acc["maxe"]),
            j3=jnp.where(k >= k1, acc["j3"] + jnp.abs(e1), acc["j3"]))

    def finalize(acc):
        J1 = acc["j1"] / horizon
        J2 = acc["maxe"] / jnp.maximum(acc["amp"], w.a_min)
        J3 = acc["j3"] / n3
        return w.l1 * J1 + w.l2 * J2 + w.l3 * J3, {"J1": J1, "J2": J2, "J3": J3}

    return Reducer(init, update, finalize)
