"""Plants as data: link masses and friction that vary across one batched rollout.

The robustness study (mass +-10 %, friction +-30 %) and the hardware twin use
plants that differ only in body masses/inertias/centres, Eq. 28's friction
coefficients and the Stribeck excess. Passing those as arrays (`PlantParams`)
instead of building one `Arm` per plant lets a single compiled rollout vmap
over every plant, so a grid of plants costs one compile, not one per plant.
The controller's nominal model stays the arm it was built with: it does not
learn about the perturbation.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from drsmc_jax.loop import make_rollout
from drsmc_jax.plant import Arm


class PlantParams(NamedTuple):
    body_mass: jax.Array  # (nbody,) kg
    body_inertia: jax.Array  # (nbody, 3) kg m^2, principal
    body_ipos: jax.Array  # (nbody, 3) m, centre of mass in the body frame
    fc1: jax.Array  # (nj,) Nm, Coulomb
    fc2: jax.Array  # (nj,) Nm s/rad, viscous
    fs: jax.Array  # (nj,) Nm, static excess (Stribeck); zeros: none


def plant_params(arm: Arm, model: mujoco.MjModel | None = None) -> PlantParams:
    """The plant of `arm` (or of `model`, a C model of the same arm) as data."""
    m = arm.mj_model if model is None else model
    fs = np.zeros(arm.nj) if arm.fs is None else np.asarray(arm.fs, float)
    return PlantParams(np.array(m.body_mass), np.array(m.body_inertia), np.array(m.body_ipos),
                       np.asarray(arm.fc1, float).copy(), np.asarray(arm.fc2, float).copy(), fs)


def perturb(base: PlantParams, mass_scale: float = 1.0, friction_scale: float = 1.0) -> PlantParams:
    """Every link's mass and inertia times `mass_scale` (a density error), every friction
    coefficient (Coulomb, viscous, Stribeck) times `friction_scale`."""
    if mass_scale <= 0 or friction_scale < 0:
        raise ValueError(f"need mass_scale > 0 and friction_scale >= 0, got {mass_scale}, {friction_scale}")
    bm = np.array(base.body_mass)
    bi = np.array(base.body_inertia)
    bm[1:] *= mass_scale  # body 0 is the world
    bi[1:] *= mass_scale
    return base._replace(body_mass=bm, body_inertia=bi, fc1=np.asarray(base.fc1) * friction_scale,
                         fc2=np.asarray(base.fc2) * friction_scale, fs=np.asarray(base.fs) * friction_scale)


def stack(plants) -> PlantParams:
    return PlantParams(*(np.stack(xs) for xs in zip(*plants)))


def grid(base: PlantParams, mass_scales=(0.9, 1.0, 1.1), friction_scales=(0.7, 1.0, 1.3)):
    """All (mass, friction) combinations: (labels, stacked PlantParams)."""
    labels, pls = [], []
    for ms in mass_scales:
        for fs in friction_scales:
            labels.append({"mass_scale": float(ms), "friction_scale": float(fs)})
            pls.append(perturb(base, ms, fs))
    return labels, stack(pls)


def make_plant_rollout(arm: Arm, controller, horizon: int, **kw):
    """`run(params, scenario, plant: PlantParams) -> Trace`, like `loop.make_rollout` but
    with the plant's masses and friction as traced inputs (vmap over plants).

    `arm` supplies everything static (dt, friction mode, rated torque, Stribeck
    velocity); Stribeck friction is always on here, zeros in `plant.fs` turn it off.
    """
    if "mjx_model" in kw:
        raise ValueError("make_plant_rollout takes the plant from its `plant` argument, not mjx_model")

    def run(params, scenario, plant: PlantParams):
        dtype = scenario.q0.dtype
        f = lambda x: jnp.asarray(x, dtype)
        arm_p = dataclasses.replace(arm, fc1=f(plant.fc1), fc2=f(plant.fc2), fs=f(plant.fs))
        m = arm.mjx_model.replace(body_mass=f(plant.body_mass), body_inertia=f(plant.body_inertia),
                                  body_ipos=f(plant.body_ipos), dof_damping=f(plant.fc2))
        return make_rollout(arm_p, controller, horizon, mjx_model=m, **kw)(params, scenario)

    return run
