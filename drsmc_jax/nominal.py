"""Nominal rigid-body model for model-based laws (Eq. 17): D(q) and C0(q,dq)dq + G0(q).

Computed from an MJX model, by default the arm's own; `perturbed_model`
gives one with parameter error so a law can be run on a model it does not
know exactly.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from drsmc_jax.plant import Arm


class Nominal(NamedTuple):
    mass_matrix: object  # q -> D(q), (nj, nj)
    bias: object  # (q, dq) -> C0(q, dq) dq + G0(q), (nj,)
    dynamics: object  # (q, dq) -> (D, C0 dq + G0), one pass


def make_nominal(arm: Arm, mjx_model: mjx.Model | None = None) -> Nominal:
    m = arm.mjx_model if mjx_model is None else mjx_model

    def _pos(q):
        d = mjx.make_data(m).replace(qpos=q)
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)
        return d

    def dynamics(q, dq):
        d = _pos(q)
        d = mjx.crb(m, d)
        d = d.replace(qvel=dq)
        d = mjx.com_vel(m, d)
        d = mjx.rne(m, d)
        return mjx.full_m(m, d), d.qfrc_bias

    def mass_matrix(q):
        d = mjx.crb(m, _pos(q))
        return mjx.full_m(m, d)

    def bias(q, dq):
        return dynamics(q, dq)[1]

    return Nominal(mass_matrix, bias, dynamics)


def perturbed_model(arm: Arm, mass_scale=1.0, inertia_scale=1.0, payload: float = 0.0) -> mujoco.MjModel:
    """Copy of the arm's C model with scaled link masses/inertias and a point payload [kg]
    added to the last link (at its frame origin)."""
    m = arm.mj_model.__copy__()
    nb = m.nbody
    ms = np.broadcast_to(np.asarray(mass_scale, float), (nb - 1,)) if np.ndim(mass_scale) == 0 else np.asarray(mass_scale, float)
    js = np.broadcast_to(np.asarray(inertia_scale, float), (nb - 1,)) if np.ndim(inertia_scale) == 0 else np.asarray(inertia_scale, float)
    if ms.shape != (nb - 1,) or js.shape != (nb - 1,):
        raise ValueError(f"mass_scale/inertia_scale need one value or {nb - 1} (one per body)")
    m.body_mass[1:] *= ms
    m.body_inertia[1:] *= js[:, None]
    if payload:
        b = nb - 1
        m0, c0 = m.body_mass[b], m.body_ipos[b].copy()
        m1 = m0 + payload
        c1 = c0 * m0 / m1  # payload sits at the body origin
        # parallel-axis shift of the link inertia (diagonal frame approximation)
        shift = m0 * np.sum((c0 - c1) ** 2) + payload * np.sum(c1 ** 2)
        m.body_mass[b] = m1
        m.body_ipos[b] = c1
        m.body_inertia[b] += shift
    return m
