"""Third-order linear extended state observer (Eq. 9), one per joint, in discrete form.

Eq. 9 observes x = (q, dq, x3) of q'' = b0u + x3 from y = q:
    e = z1 - y;  z1' = z2 - b1 e;  z2' = z3 - b2 e + b0u;  z3' = -b3 e
`b0u` is the known input acceleration: b0 * u for the model-free LADRC, or
D0^-1 (u - C0 dq - G0) when the nominal model is taken out of the extended
state (Remark 2), as DRSMC does.

Discrete form: the observer's plant model sampled exactly with b0u held over the
period (the actuator holds it) and x3 constant,
    x_k = Ad x_{k-1} + Bd b0u_{k-1},  Ad = [[1, h, h^2/2], [0, 1, h], [0, 0, 1]],
    Bd = [h^2/2, h, 0],  y = x_1,
observed in current form (predict, then correct with the newest sample):
    xbar = Ad z + Bd b0u_{k-1};  z = xbar + L (y_k - xbar_1).
The model is exact for constant x3, so z3 has no bias (sampling Eq. 9 itself with
y interpolated linearly biased z3 in proportion to the acceleration). L puts the
poles of the error dynamics (I - L C) Ad at exp(lambda_i h), lambda_i the roots of
s^3 + b1 s^2 + b2 s + b3: every gain set meeting Remark 1 is stable and keeps its
bandwidth at any omega_o h (forward Euler of Eq. 9 goes unstable once omega_o h
exceeds about 2 with bandwidth gains, well inside what a tuner explores).

The state is kept in error form (z1 - y_last, z2, z3, y_last): the update only
sees the increment y - y_last and small estimate errors, so float32 never
subtracts numbers of the size of beta3 h y (that cancellation read a constant
y = 0.785 rad as a disturbance of 0.125 rad/s^2 at omega_o = 1000).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax.linalg import expm


class ESOParams(NamedTuple):
    beta1: jax.Array  # (nj,) 1/s
    beta2: jax.Array  # (nj,) 1/s^2
    beta3: jax.Array  # (nj,) 1/s^3


class ESOState(NamedTuple):
    eps: jax.Array  # (nj,) z1 - y_last
    z2: jax.Array  # (nj,) velocity estimate
    z3: jax.Array  # (nj,) total disturbance estimate x3
    y_last: jax.Array  # (nj,) last measurement
    gain: jax.Array  # (nj, 3) current-form gains L (constant over a rollout)
    h: jax.Array  # (nj,) sampling period

    @property
    def z(self):
        """(nj, 3) estimates [z1, z2, z3] of q, dq and x3."""
        return jnp.stack([self.y_last + self.eps, self.z2, self.z3], -1)


def bandwidth_betas(omega_o):
    """Eq. 10: beta = (3 w, 3 w^2, w^3) (triple pole at -w)."""
    w = jnp.asarray(omega_o)
    return ESOParams(3 * w, 3 * w * w, w * w * w)


def is_stable(p: ESOParams):
    """Remark 1 (Routh-Hurwitz for s^3 + b1 s^2 + b2 s + b3): per-joint bool, jit-able."""
    return (p.beta1 > 0) & (p.beta2 > 0) & (p.beta3 > 0) & (p.beta1 * p.beta2 > p.beta3)


def disturbance_bandwidth(p: ESOParams):
    """beta3 / beta2 [rad/s]: the corner of z3's first-order tracking of a slow
    disturbance (z3 / f = beta3 / (s^3 + beta1 s^2 + beta2 s + beta3) ~ 1 / (1 + s beta2 / beta3));
    omega_o / 3 for the bandwidth form of Eq. 10."""
    return p.beta3 / p.beta2


def check(p: ESOParams, who: str) -> None:
    ok = np.asarray(is_stable(jax.tree_util.tree_map(np.asarray, p)))
    if not np.all(ok):
        bad = [int(i) + 1 for i in np.flatnonzero(~ok)]
        raise ValueError(
            f"{who} gains: unstable ESO on joint(s) {bad}: need beta1, beta2, beta3 > 0 and "
            f"beta1*beta2 > beta3 (beta1={np.asarray(p.beta1).tolist()}, beta2={np.asarray(p.beta2).tolist()}, "
            f"beta3={np.asarray(p.beta3).tolist()})")


def gains(p: ESOParams, h: float):
    """Current-form gains L (..., 3) with eig((I - L C) Ad) = exp(lambda_i h).

    The discrete characteristic polynomial phi(z) = prod (z - exp(lambda_i h)) is
    the one of Phi = expm(F h), F = [[-b1, 1, 0], [-b2, 0, 1], [-b3, 0, 0]] Eq. 9's
    error matrix (no root finding). Ad = I + N with N^3 = 0, so Ackermann's
    phi(Ad) = d3 I + d2 N + d1 N^2 needs only phi's Taylor coefficients at z = 1,
    phi(1 + w) = w^3 + d1 w^2 + d2 w + d3, the characteristic polynomial of
    M = Phi - I. Taking them from M rather than 1 + a1 + a2 + a3 from Phi's avoids
    a cancellation: d3 ~ (omega_o h)^3 is small where the poles are near 1.
    L' = phi(Ad) O^-1 e3 = [d1, (d2 - d3/2)/h, d3/h^2] places eig(Ad - L' C);
    the error of the current form, (I - L C) Ad, is similar to Ad - Ad L C, so
    L = Ad^-1 L'.
    """
    b1, b2, b3 = (jnp.asarray(b) for b in p)
    dt = jnp.result_type(b1, b2, b3, float)
    b1, b2, b3 = (b.astype(dt) for b in (b1, b2, b3))
    # Similarity T = diag(1, s, s^2) with s = max(b1, b2^1/2, b3^1/3) bounds every
    # entry of T^-1 F T by s (b3 alone is w^3 for bandwidth gains), so expm needs
    # few squarings and float32 keeps its accuracy for any gain set; the
    # characteristic polynomial does not change under a similarity.
    sc = jnp.maximum(jnp.maximum(jnp.abs(b1), jnp.sqrt(jnp.abs(b2))), jnp.cbrt(jnp.abs(b3)))
    sc = jnp.maximum(sc, 1.0)
    z = jnp.zeros_like(sc)
    Fs = jnp.stack([jnp.stack([-b1, sc, z], -1),
                    jnp.stack([-b2 / sc, z, sc], -1),
                    jnp.stack([-b3 / (sc * sc), z, z], -1)], -2)
    M = expm(Fs * h) - jnp.eye(3, dtype=dt)  # scaling and squaring, products only (no LAPACK call)
    tr = M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2]
    tr2 = jnp.sum(M * jnp.swapaxes(M, -1, -2), (-2, -1))  # tr(M @ M)
    det = (M[..., 0, 0] * (M[..., 1, 1] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 1])
           - M[..., 0, 1] * (M[..., 1, 0] * M[..., 2, 2] - M[..., 1, 2] * M[..., 2, 0])
           + M[..., 0, 2] * (M[..., 1, 0] * M[..., 2, 1] - M[..., 1, 1] * M[..., 2, 0]))
    d1, d2, d3 = -tr, 0.5 * (tr * tr - tr2), -det
    return jnp.stack([d1 - d2 + d3, (d2 - 1.5 * d3) / h, d3 / (h * h)], -1)


def eso_init(p: ESOParams, y0, h: float) -> ESOState:
    """z = (y0, 0, 0); the gains are computed here, once per rollout."""
    y0 = jnp.asarray(y0)
    L = gains(p, h).astype(y0.dtype)
    zero = jnp.zeros_like(y0)
    return ESOState(zero, zero, zero, y0, L, jnp.full_like(y0, h))


def eso_update(s: ESOState, b0u_prev, y) -> ESOState:
    """Advance one period (b0u_prev held over it) and correct with the new sample y."""
    h = s.h
    a = s.z3 + b0u_prev  # predicted acceleration over the period
    # y - xbar_1 in increments: xbar_1 - y_last = eps + h z2 + h^2/2 a
    innov = (y - s.y_last) - (s.eps + h * s.z2 + 0.5 * h * h * a)
    l1, l2, l3 = s.gain[..., 0], s.gain[..., 1], s.gain[..., 2]
    return ESOState((l1 - 1.0) * innov,  # z1_new - y = xbar_1 + l1 innov - y
                    s.z2 + h * a + l2 * innov,
                    s.z3 + l3 * innov,
                    y, s.gain, s.h)


def error_bound_sigma3(omega_o, M):
    """Eqs. 12-14 with bandwidth gains: sup|eta3| <= sigma3 = 3 M / (-lambda), lambda = -omega_o
    the error system's (repeated) eigenvalue and M the bound of |d f_w / dt|."""
    return 3.0 * jnp.asarray(M) / jnp.asarray(omega_o)
