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

J_e(n), Eqs. 26-27 (control law), plus an effort term:
    J_e = l1 J1 + l2 J2 + l3 J3 + l4 J4,
    J1 = 1/T int (e01 |e1| + e02 |e2|) dt,
    J2 = max_{t >= T0} |e1| / A,  A = max_t |q_d - q_d(0)| (floored at a_min),
    J3 = mean |e1| over the last dT seconds (steady state),
    J4 = mean_k |u_k - u_{k-1}| / u_rated  (torque chattering per step).
  Errors (`errors`): "paper" (default) is Eq. 15's e1 = ~q_d - q_a, each law's own
  reference (the TD output, or q_d for PID) against the measured angle, and
  e2 = d~q_d - dq; "raw" is q_d against the true angle (the TD's lag counts).
  J4 is not in the paper: J1-J3 cannot see a boundary layer whose discrete loop
  gain makes the torque bang between its limits (measured: 21.6 Nm/step for the
  GA's DRSMC at equal t_s to a 1 Nm/step law); l4 = 0 restores Eq. 26.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


# The weights' values come from [tune.eso_weights] / [tune.law_weights] of the config.
class ESOWeights(NamedTuple):
    l1: float
    l2: float
    l01: float
    l02: float
    l03: float
    j2_eps: float  # guard scale of J2 (torque units)


class LawWeights(NamedTuple):
    l1: float
    l2: float
    l3: float
    e01: float
    e02: float
    T0: float  # s
    dT: float  # s
    a_min: float  # rad
    l4: float  # effort (chattering) weight, a departure from Eq. 26 (0: off)
    errors: str  # "paper" (Eq. 15: law's reference - measured angle) or "raw"


ERROR_CONVENTIONS = ("paper", "raw")


def law_weights(table: dict) -> LawWeights:
    """LawWeights from a [tune.law_weights] config table (numbers as floats, errors as str)."""
    return LawWeights(**{k: (str(v) if k == "errors" else float(v)) for k, v in table.items()})


def check_errors(w: LawWeights) -> None:
    if w.errors not in ERROR_CONVENTIONS:
        raise ValueError(f"law_weights.errors must be one of {ERROR_CONVENTIONS}, got {w.errors!r}")


def law_errors(w: LawWeights, q, dq, q_meas, q_ref, dq_ref, q_law, dq_law):
    """(e1, e2) in the convention `w.errors`."""
    check_errors(w)
    if w.errors == "paper":
        return q_law - q_meas, dq_law - dq
    return q_ref - q, dq_ref - dq


def eso_objective(z, q, dq, u, b0, dt: float, w: ESOWeights):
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


def law_objective(tr, dt: float, w: LawWeights, u_scale=1.0):
    """Eqs. 26-27 (+ J4) on a Trace with q, dq, q_meas, q_ref, q_law, dq_law and tau;
    the raw convention's dq_d is q_d's backward difference."""
    q, dq, q_ref = tr.q, tr.dq, tr.q_ref
    T = q.shape[-2]
    dq_ref = jnp.concatenate([jnp.zeros_like(q_ref[..., :1, :]), jnp.diff(q_ref, axis=-2) / dt], axis=-2)
    e1, e2 = law_errors(w, q, dq, tr.q_meas, q_ref, dq_ref, tr.q_law, tr.dq_law)
    J1 = jnp.mean(w.e01 * jnp.abs(e1) + w.e02 * jnp.abs(e2), axis=-2)
    amp = jnp.maximum(jnp.max(jnp.abs(q_ref - q_ref[..., :1, :]), axis=-2), w.a_min)
    k0 = min(int(round(w.T0 / dt)), T - 1)
    J2 = jnp.max(jnp.abs(e1[..., k0:, :]), axis=-2) / amp
    k1 = max(0, T - max(1, int(round(w.dT / dt))))
    J3 = jnp.mean(jnp.abs(e1[..., k1:, :]), axis=-2)
    J4 = jnp.sum(jnp.abs(jnp.diff(tr.tau, axis=-2)), axis=-2) / T / jnp.asarray(u_scale)
    return w.l1 * J1 + w.l2 * J2 + w.l3 * J3 + w.l4 * J4, {"J1": J1, "J2": J2, "J3": J3, "J4": J4}


def law_reducer(dt: float, horizon: int, w: LawWeights, u_scale=1.0):
    """J_e accumulated inside the rollout (no stored trace); equals `law_objective`.
    u_scale: (nj,) torque normalising J4 (the rated torques).

    Returns a loop.Reducer whose result is (J_e, {"J1", "J2", "J3", "J4"}), each (nj,)."""
    from drsmc_jax.loop import Reducer

    check_errors(w)  # before tracing, so a bad name fails where the reducer is built
    k0 = min(int(round(w.T0 / dt)), horizon - 1)
    k1 = max(0, horizon - max(1, int(round(w.dT / dt))))
    n3 = horizon - k1

    def init(nj, dtype):
        z = jnp.zeros(nj, dtype)
        return dict(ref_prev=z, ref0=z, tau_prev=z, j1=z, amp=z, maxe=z, j3=z, j4=z)

    def update(acc, rec, k):
        qr = rec["q_ref"]
        first = k == 0
        ref0 = jnp.where(first, qr, acc["ref0"])
        dq_ref = jnp.where(first, 0.0, (qr - acc["ref_prev"]) / dt)
        e1, e2 = law_errors(w, rec["q"], rec["dq"], rec["q_meas"], qr, dq_ref, rec["q_law"], rec["dq_law"])
        tau = rec["tau"]
        return dict(
            ref_prev=qr, ref0=ref0, tau_prev=tau,
            j1=acc["j1"] + w.e01 * jnp.abs(e1) + w.e02 * jnp.abs(e2),
            amp=jnp.maximum(acc["amp"], jnp.abs(qr - ref0)),
            maxe=jnp.where(k >= k0, jnp.maximum(acc["maxe"], jnp.abs(e1)), acc["maxe"]),
            j3=jnp.where(k >= k1, acc["j3"] + jnp.abs(e1), acc["j3"]),
            j4=acc["j4"] + jnp.where(first, 0.0, jnp.abs(tau - acc["tau_prev"])))

    def finalize(acc):
        J1 = acc["j1"] / horizon
        J2 = acc["maxe"] / jnp.maximum(acc["amp"], w.a_min)
        J3 = acc["j3"] / n3
        J4 = acc["j4"] / horizon / jnp.asarray(u_scale)
        return w.l1 * J1 + w.l2 * J2 + w.l3 * J3 + w.l4 * J4, {"J1": J1, "J2": J2, "J3": J3, "J4": J4}

    return Reducer(init, update, finalize)
