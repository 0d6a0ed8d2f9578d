"""Scenario signals: reference trajectories (Sec. 4), disturbance torque (Eq. 29)
and the sensor (noise + delay, Sec. 4.1).

All parameter pytrees hold per-joint arrays so that `vmap` over scenarios is
plain batching; the trajectory form is data (an integer code), not a Python
branch, so one compiled rollout serves every form.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

DEG = np.pi / 180.0

# ---------------------------------------------------------------- reference
FORMS = {"square": 0, "sine": 1, "triangle": 2, "smooth_step": 3, "hold": 4}


class Reference(NamedTuple):
    """q_d(t) = offset + amp * wave_form((t - t0) * freq + phase), per joint.

    square: 0 before t0, then amp for the first half period, 0 for the second
    (so a step up at t0 and back down at t0 + 1/(2 freq)). sine: amp sin(2 pi .).
    triangle: zero-mean triangle of peak amp, in phase with the sine. smooth_step: a C1 ramp to amp over
    1/freq seconds. hold: offset only.

    ff: 1 where the laws take the reference's own derivatives (reference
    feed-forward, for smooth references whose derivatives are known), 0 where
    the tracking differentiator generates them (the paper's way, right for
    steps). Data, not a static switch, so one compiled rollout serves both.
    """
    offset: jax.Array  # (nj,) rad
    amp: jax.Array  # (nj,) rad
    freq: jax.Array  # (nj,) Hz
    phase: jax.Array  # (nj,) cycles
    t0: jax.Array  # (nj,) s
    form: jax.Array  # (nj,) int, FORMS
    ff: jax.Array  # (nj,) 0/1, reference feed-forward


def reference_value(ref: Reference, t) -> jax.Array:
    tau = t - ref.t0
    on = tau >= 0
    x = tau * ref.freq + ref.phase
    frac = x - jnp.floor(x)
    square = jnp.where(on & (frac < 0.5), 1.0, 0.0)
    sine = jnp.where(on, jnp.sin(2 * jnp.pi * x), 0.0)
    tri = jnp.where(on, (2.0 / jnp.pi) * jnp.arcsin(jnp.sin(2 * jnp.pi * x)), 0.0)
    s = jnp.clip(tau * ref.freq, 0.0, 1.0)
    smooth = s * s * (3.0 - 2.0 * s)
    wave = jnp.select(
        [ref.form == 0, ref.form == 1, ref.form == 2, ref.form == 3],
        [square, sine, tri, smooth], 0.0)
    return ref.offset + ref.amp * wave


def reference_derivatives(ref: Reference, t) -> tuple[jax.Array, jax.Array]:
    """Analytic dq_d/dt and d^2q_d/dt^2 (zero for steps and holds; the triangle's
    acceleration is zero between its corners)."""
    tau = t - ref.t0
    on = tau >= 0
    x = tau * ref.freq + ref.phase
    w = 2 * jnp.pi * ref.freq
    d_sine = jnp.where(on, w * jnp.cos(2 * jnp.pi * x), 0.0)
    dd_sine = jnp.where(on, -w * w * jnp.sin(2 * jnp.pi * x), 0.0)
    d_tri = jnp.where(on, 4.0 * ref.freq * jnp.sign(jnp.cos(2 * jnp.pi * x)), 0.0)
    s = jnp.clip(tau * ref.freq, 0.0, 1.0)
    inside = (tau * ref.freq > 0) & (tau * ref.freq < 1)
    d_smooth = jnp.where(inside, 6.0 * s * (1.0 - s) * ref.freq, 0.0)
    dd_smooth = jnp.where(inside, (6.0 - 12.0 * s) * ref.freq * ref.freq, 0.0)
    d = jnp.select([ref.form == 1, ref.form == 2, ref.form == 3], [d_sine, d_tri, d_smooth], 0.0)
    dd = jnp.select([ref.form == 1, ref.form == 3], [dd_sine, dd_smooth], 0.0)
    return ref.amp * d, ref.amp * dd


def make_reference(nj: int, form: str, *, amp_deg, freq, phase, t0, offset_deg, ff: bool) -> Reference:
    """One reference for all joints (per-joint values or one for all); the config's
    [scenario_defaults] say what a scenario leaves out."""
    if form not in FORMS:
        raise ValueError(f"reference form must be one of {sorted(FORMS)}, got {form!r}")
    b = lambda v: jnp.broadcast_to(jnp.asarray(v, dtype=jnp.zeros(0).dtype), (nj,))
    return Reference(offset=b(offset_deg) * DEG, amp=b(amp_deg) * DEG, freq=b(freq), phase=b(phase),
                     t0=b(t0), form=jnp.full((nj,), FORMS[form], dtype=jnp.int32), ff=b(1.0 if ff else 0.0))


def random_references(key, n: int, nj: int, amp_deg, freq, forms) -> Reference:
    """n training references with varied amplitude, sign, frequency and form (end of Sec. 3.1).
    Each scenario uses one form for all joints."""
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    dtype = jnp.zeros(0).dtype
    amp = jax.random.uniform(k1, (n, nj), dtype, *amp_deg) * DEG
    amp = amp * jnp.where(jax.random.bernoulli(k2, 0.5, (n, nj)), 1.0, -1.0)
    fr = jnp.exp(jax.random.uniform(k3, (n, 1), dtype, np.log(freq[0]), np.log(freq[1])))
    codes = jnp.asarray([FORMS[f] for f in forms], jnp.int32)
    form = codes[jax.random.randint(k4, (n, 1), 0, len(forms))]
    t0 = jax.random.uniform(k5, (n, 1), dtype, 0.0, 0.1)
    z = jnp.zeros((n, nj), dtype)
    return Reference(offset=z, amp=amp, freq=jnp.broadcast_to(fr, (n, nj)), phase=z,
                     t0=jnp.broadcast_to(t0, (n, nj)), form=jnp.broadcast_to(form, (n, nj)), ff=z)


# ---------------------------------------------------------------- disturbance
class Disturbance(NamedTuple):
    """External joint torque [Nm]:
    Eq. 29 (t >= t1): tq + tq sin(2 pi f (t - t1)); plus const (t >= t1);
    plus sum_k ms_amp[k] sin(2 pi ms_freq[k] t + ms_phase[k]) (t >= t1)."""
    tq: jax.Array  # (nj,) Nm
    freq: jax.Array  # (nj,) Hz
    t1: jax.Array  # () s
    const: jax.Array  # (nj,) Nm
    ms_amp: jax.Array  # (nj, K) Nm
    ms_freq: jax.Array  # (nj, K) Hz
    ms_phase: jax.Array  # (nj, K) rad


def disturbance_value(dist: Disturbance, t) -> jax.Array:
    on = t >= dist.t1
    eq29 = dist.tq + dist.tq * jnp.sin(2 * jnp.pi * dist.freq * (t - dist.t1))
    ms = jnp.sum(dist.ms_amp * jnp.sin(2 * jnp.pi * dist.ms_freq * t + dist.ms_phase), axis=-1)
    return jnp.where(on, eq29 + dist.const + ms, 0.0)


def make_disturbance(nj: int, *, tq, freq, t1, const, ms_amp=None, ms_freq=None, ms_phase=None) -> Disturbance:
    dtype = jnp.zeros(0).dtype
    b = lambda v: jnp.broadcast_to(jnp.asarray(v, dtype), (nj,))
    if ms_amp is None:
        ms_amp = ms_freq = ms_phase = np.zeros((nj, 1))
    ms_amp = jnp.asarray(ms_amp, dtype)
    k = ms_amp.shape[-1]
    bk = lambda v: jnp.broadcast_to(jnp.asarray(0.0 if v is None else v, dtype), (nj, k))
    return Disturbance(tq=b(tq), freq=b(freq), t1=jnp.asarray(t1, dtype), const=b(const),
                       ms_amp=bk(ms_amp), ms_freq=bk(ms_freq), ms_phase=bk(ms_phase))


def no_disturbance(nj: int) -> Disturbance:
    return make_disturbance(nj, tq=0.0, freq=0.0, t1=0.0, const=0.0)
