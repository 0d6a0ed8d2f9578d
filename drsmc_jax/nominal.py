"""Nominal rigid-body model for model-based laws (Eq. 17): D(q) and C0(q,dq)dq + G0(q).

Computed from an MJX model, by default the arm's own; `perturbed_model`
gives one with parameter error so a law can be run on a model it does not
know exactly.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from drsmc_jax import chain
from drsmc_jax.plant import Arm


class Nominal(NamedTuple):
    mass_matrix: object  # q -> D(q), (nj, nj)
    bias: object  # (q, dq) -> C0(q, dq) dq + G0(q), (nj,)
    dynamics: object  # (q, dq) -> (D, C0 dq + G0), one pass
    lists: object  # the same with D indexable per entry (nested lists for the chain), bias (nj,)


NOMINAL_METHODS = ("auto", "chain", "mjx")


def make_nominal(arm: Arm, model=None, method: str = "auto") -> Nominal:
    """The nominal model of `arm`, or of `model` (a mujoco.MjModel, or an mjx.Model).

    method "chain": the serial-chain algorithms of `chain.py` (needs a C model);
    "mjx": MJX's general tree algorithms; "auto" (default): chain where the model
    is a serial hinge chain given as a C model, else MJX. Both give MuJoCo's qM
    and qfrc_bias to round-off. `lists` is what the laws use: for the chain, D
    and the bias as scalars with no stack in between (a straight-line step).
    """
    if method not in NOMINAL_METHODS:
        raise ValueError(f"nominal method must be one of {NOMINAL_METHODS}, got {method!r}")
    c_model = arm.mj_model if model is None else (model if isinstance(model, mujoco.MjModel) else None)
    if method == "chain" and c_model is None:
        raise ValueError("nominal method 'chain' needs a mujoco.MjModel, not an mjx.Model")
    if method == "chain" or (method == "auto" and c_model is not None and chain.supported(c_model) is None):
        dyn = chain.make_dynamics(c_model)
        dyn_lists = chain.make_dynamics(c_model, stacked=False)

        def lists(q, dq):
            D, h = dyn_lists(q, dq)
            return D, jnp.stack([jnp.asarray(x, q.dtype) for x in h])

        return Nominal(lambda q: dyn(q, jnp.zeros_like(q))[0], lambda q, dq: dyn(q, dq)[1], dyn, lists)
    if model is None:
        m = arm.mjx_model
    else:
        m = mjx.put_model(model) if isinstance(model, mujoco.MjModel) else model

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

    return Nominal(mass_matrix, bias, dynamics, dynamics)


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
