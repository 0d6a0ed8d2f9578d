"""Tracking differentiator (Eqs. 3-6): Han's fhan and the cascaded discrete TD.

`fhan(x1, x2, r, h)` takes x2 already multiplied by the damping factor c, as
in the paper's notation fhan(x1, c x2, r0, h0). With `eps > 0` every sgn()
becomes tanh(./(eps d)) and |y| becomes sqrt(y^2 + (eps d)^2), d = r h^2:
a smooth surrogate for gradients that tends to fhan as eps -> 0.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from drsmc_jax import scalarize


def fhan(x1, x2, r, h, eps: float = 0.0):
    """Eq. 6. x1: position error, x2: c * velocity, r: tracking gain r0, h: speed factor h0."""
    d = r * h * h
    a0 = h * x2
    y = x1 + a0
    if eps > 0:
        w = eps * d
        sgn = lambda x: jnp.tanh(x / w)  # noqa: E731
        absf = lambda x: jnp.sqrt(x * x + w * w)  # noqa: E731
        a1 = jnp.sqrt(d * (d + 8.0 * absf(y)))
        a2 = a0 + sgn(y) * (a1 - d) / 2.0
        s1 = (sgn(y + d) - sgn(y - d)) / 2.0
        a = (a0 + y - a2) * s1 + a2
        s2 = (sgn(a + d) - sgn(a - d)) / 2.0
        return -r * (a / d - sgn(a)) * s2 - r * sgn(a)
    # Eq. 6 as two selects: its s1, s2 are 1 inside |y| < d, |a| < d and 0 outside, and on
    # the lines |y| = d, |a| = d (where they are 1/2) both branches give the same value
    # (a1 = 3d there), so this is the same function with 2 sign() calls instead of 6
    # (Eq. 6 verbatim is tests/refs.fhan; the GPU kernel's step loop is shorter this way)
    a1 = jnp.sqrt(d * (d + 8.0 * jnp.abs(y)))
    a = jnp.where(jnp.abs(y) < d, a0 + y, a0 + jnp.sign(y) * (a1 - d) / 2.0)
    return jnp.where(jnp.abs(a) < d, -r * (a / d), -r * jnp.sign(a))


class TDParams(NamedTuple):
    r0: jax.Array  # (nj,) tracking gain of stage 1 [rad/s^2]
    h0: jax.Array  # (nj,) speed (filter) factor [s], >= the control period
    c: jax.Array  # (nj,) damping factor of stage 1
    r1: jax.Array  # (nj,) tracking gain of stage 2 [rad/s^3]
    c2: jax.Array  # (nj,) damping factor of stage 2


class TDState(NamedTuple):
    q1: jax.Array  # (nj,) smoothed reference ~q_d
    q2: jax.Array  # (nj,) its velocity
    p2: jax.Array  # (nj,) stage-2 copy of q2 (q'_2 of Eq. 5)
    q3: jax.Array  # (nj,) its acceleration


def td_init(q_d0) -> TDState:
    z = jnp.zeros_like(q_d0)
    return TDState(q_d0, z, z, z)


def td_update(p: TDParams, s: TDState, q_d, h: float, eps: float = 0.0) -> TDState:
    """Eq. 5, one step of period h: stage 1 tracks q_d, stage 2 tracks stage 1's velocity."""
    f = _fhan_call(eps) if SHARE_FHAN else functools.partial(fhan, eps=eps)
    # both stages' arguments first, so the fused kernel can run the two calls as one
    a1 = (s.q1 - q_d, p.c * s.q2, p.r0, p.h0)
    a2 = (s.p2 - s.q2, p.c2 * s.q3, p.r1, p.h0)
    f1, f2 = f(*a1), f(*a2)
    return TDState(s.q1 + h * s.q2, s.q2 + h * f1, s.p2 + h * s.q3, s.q3 + h * f2)


# The fused GPU kernel pairs the two stages' fhan calls into one piece of code
# (scalarize.sharing). Offline sm_90 (DRSMC, batch 1600, BENCHMARKS.md): on two lanes
# (fused.PAIR) the step loop 4,356 -> 4,206 instructions, issue estimate 4.14 -> 3.84 us; in a
# loop of two it changes nothing (4,447 -> 4,448). Unmeasured on a GPU (tools/fused_check.py --share).
SHARE_FHAN = True


@functools.lru_cache(maxsize=None)
def _fhan_call(eps: float):
    def td_fhan(x1, x2, r, h):
        return fhan(x1, x2, r, h, eps)
    return scalarize.shareable(td_fhan)


def size_r0(rated_torque, mass_diag, frac: float = 0.8):
    """Sec. 3.1: r0 "according to the maximum acceleration that the system can actually
    provide": frac x rated_i / D_ii per joint [rad/s^2]. The TD's bang-bang step then
    reaches a step of A in about 1.553 sqrt(A / r0) s, within what the motor can follow."""
    import numpy as np
    if not 0 < frac <= 1:
        raise ValueError(f"r0_frac must be in (0, 1], got {frac}")
    return frac * np.asarray(rated_torque, float) / np.asarray(mass_diag, float)


def td_check(p: TDParams, h: float, who: str) -> None:
    import numpy as np
    for f in ("r0", "h0", "r1", "c", "c2"):
        v = np.asarray(getattr(p, f))
        if not np.all(v > 0):
            raise ValueError(f"{who} gains: TD '{f}' must be > 0, got {v.tolist()}")
    if not np.all(np.asarray(p.h0) >= h - 1e-12):
        raise ValueError(f"{who} gains: TD 'h0' must be >= the control period {h}s, got {np.asarray(p.h0).tolist()}")
