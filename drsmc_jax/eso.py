"""Third-order linear extended state observer (Eq. 9), one per joint.

    e = z1 - y;  z1' = z2 - b1 e;  z2' = z3 - b2 e + b0u;  z3' = -b3 e

`b0u` is the known input acceleration: b0 * u for the model-free LADRC, or
D0^-1 (u - C0 dq - G0) when the nominal model is taken out of the extended
state (Remark 2), as DRSMC does.

Discretisation: Eq. 9 integrated exactly over each period with u held (the
actuator holds it: zero-order hold) and y interpolated linearly between its
last two samples (first-order hold),
    z_k = Phi z_{k-1} + Gu b0u_{k-1} + Gy0 y_{k-1} + Gy1 (y_k - y_{k-1}),
Phi = expm(F h), the G terms from one expm of an augmented matrix. Its poles
are exp(lambda h) for the continuous poles lambda, so every gain set that
meets Remark 1's condition is stable at 1 kHz whatever its bandwidth (forward
Euler goes unstable once omega_o h exceeds about 2 with bandwidth gains, well
inside what a tuner explores). Holding y instead of interpolating it would
bias the estimates in proportion to the joint velocity.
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
    z: jax.Array  # (nj, 3) estimates of q, dq and the total disturbance x3
    y_prev: jax.Array  # (nj,) last measurement
    phi: jax.Array  # (nj, 3, 3) transition (constant over a rollout)
    gam: jax.Array  # (nj, 3, 3) input matrix for [b0u_{k-1}, y_{k-1}, y_k - y_{k-1}]


def bandwidth_betas(omega_o):
    """Eq. 10: beta = (3 w, 3 w^2, w^3) (triple pole at -w)."""
    w = jnp.asarray(omega_o)
    return ESOParams(3 * w, 3 * w * w, w * w * w)


def is_stable(p: ESOParams):
    """Remark 1 (Routh-Hurwitz for s^3 + b1 s^2 + b2 s + b3): per-joint bool, jit-able."""
    return (p.beta1 > 0) & (p.beta2 > 0) & (p.beta3 > 0) & (p.beta1 * p.beta2 > p.beta3)


def check(p: ESOParams, who: str) -> None:
    ok = np.asarray(is_stable(jax.tree_util.tree_map(np.asarray, p)))
    if not np.all(ok):
        bad = [int(i) + 1 for i in np.flatnonzero(~ok)]
        raise ValueError(
            f"{who} gains: unstable ESO on joint(s) {bad}: need beta1, beta2, beta3 > 0 and "
            f"beta1*beta2 > beta3 (beta1={np.asarray(p.beta1).tolist()}, beta2={np.asarray(p.beta2).tolist()}, "
            f"beta3={np.asarray(p.beta3).tolist()})")


def _continuous(p: ESOParams):
    """F (nj,3,3) and G (nj,3,2) of z' = F z + G [b0u, y]."""
    b1, b2, b3 = p.beta1, p.beta2, p.beta3
    z = jnp.zeros_like(b1)
    o = jnp.ones_like(b1)
    F = jnp.stack([jnp.stack([-b1, o, z], -1), jnp.stack([-b2, z, o], -1), jnp.stack([-b3, z, z], -1)], -2)
    G = jnp.stack([jnp.stack([z, b1], -1), jnp.stack([o, b2], -1), jnp.stack([z, b3], -1)], -2)
    return F, G


def discretise(p: ESOParams, h: float):
    """Phi (nj,3,3) and Gamma (nj,3,3) for inputs [b0u (held), y_{k-1}, y_k - y_{k-1}].

    For z' = F z + G w with w(s) = w0 + (w1 - w0) s / h over one period,
    expm([[F, G, 0], [0, 0, I/h], [0, 0, 0]] h) = [[Phi, Ga, Gb], ...] and
    z(h) = Phi z0 + Ga w0 + Gb (w1 - w0); u's slope is zero (held).
    """
    F, G = _continuous(p)
    # Similarity T = diag(1, s, s^2) with s = max(b1, b2^1/2, b3^1/3) bounds every
    # entry of T^-1 F T by s (b3 alone is w^3 for bandwidth gains), so expm needs
    # few squarings and float32 keeps its accuracy for any gain set.
    sc = jnp.maximum(jnp.maximum(jnp.abs(p.beta1), jnp.sqrt(jnp.abs(p.beta2))), jnp.cbrt(jnp.abs(p.beta3)))
    sc = jnp.maximum(sc, 1.0)
    t = jnp.stack([jnp.ones_like(sc), sc, sc * sc], -1)  # (nj, 3)
    F = F * t[:, None, :] / t[:, :, None]
    G = G / t[:, :, None]
    nj = F.shape[0]
    z = lambda r, c: jnp.zeros((nj, r, c), F.dtype)
    eye = jnp.broadcast_to(jnp.eye(2, dtype=F.dtype) / h, (nj, 2, 2))
    aug = jnp.concatenate([
        jnp.concatenate([F, G, z(3, 2)], -1),
        jnp.concatenate([z(2, 3), z(2, 2), eye], -1),
        z(2, 7)], -2) * h
    E = expm(aug)  # scaling and squaring, products only (no LAPACK custom call)
    phi, ga, gb = E[:, :3, :3], E[:, :3, 3:5], E[:, :3, 5:7]
    phi = phi * t[:, :, None] / t[:, None, :]
    gam = jnp.concatenate([ga, gb[:, :, 1:2]], -1) * t[:, :, None]
    return phi, gam


def eso_init(p: ESOParams, y0, h: float) -> ESOState:
    phi, gam = discretise(p, h)
    z = jnp.stack([y0, jnp.zeros_like(y0), jnp.zeros_like(y0)], -1)
    return ESOState(z, y0, phi, gam)


def eso_update(s: ESOState, b0u_prev, y) -> ESOState:
    """Advance one period: b0u_prev held over it, y interpolated from y_prev to y."""
    inp = jnp.stack([b0u_prev, s.y_prev, y - s.y_prev], -1)
    z = jnp.einsum("jab,jb->ja", s.phi, s.z) + jnp.einsum("jab,jb->ja", s.gam, inp)
    return ESOState(z, y, s.phi, s.gam)


def error_bound_sigma3(omega_o, M):
    """Eqs. 12-14 with bandwidth gains: sup|eta3| <= sigma3 = 3 M / (-lambda), lambda = -omega_o
    the error system's (repeated) eigenvalue and M the bound of |d f_w / dt|."""
    return 3.0 * jnp.asarray(M) / jnp.asarray(omega_o)
