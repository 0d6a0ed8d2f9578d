"""The searched fields: bounds tables, genes <-> params, and the feasibility masks."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from drsmc_jax import eso as eso_lib, ga
from drsmc_jax.config import ConfigError
from drsmc_jax.controllers import base as cbase
from drsmc_jax.controllers.common import Sliding


def space_for(cfg: dict, table: str, params_type, nj: int, bounds: dict | None = None) -> ga.Space:
    """The search space of [tune.bounds.<table>] (or of `bounds`, named `table` in errors)."""
    bounds = cfg["tune"]["bounds"].get(table) if bounds is None else bounds
    if not bounds:
        raise ConfigError(f"config has no [tune.bounds.{table}] table")
    leaves = cbase.leaf_names(params_type)
    unknown = sorted(set(bounds) - set(leaves))
    if unknown:
        raise ConfigError(f"config [tune.bounds.{table}]: {unknown} are not parameters of "
                          f"{params_type.__name__} ({list(leaves)})")
    try:
        return ga.make_space(bounds, nj)
    except ValueError as exc:
        raise ConfigError(f"config [tune.bounds.{table}]: {exc}") from exc


def assemble(base, space: ga.Space, values):
    """base params ((nj,) leaves) with the tuned fields replaced by values (..., nj, d)."""
    lead = values.shape[:-2]
    out = {}
    for f, v in cbase.to_flat(base).items():
        if f in space.names:
            out[f] = values[..., space.names.index(f)]
        else:
            v = jnp.asarray(v)
            out[f] = jnp.broadcast_to(v, lead + v.shape)
    return cbase.from_flat(type(base), out)


def encode(space: ga.Space, params):
    """The genes (nj, d) of params' searched fields, in the space's [0, 1] units
    (the inverse of `assemble` with space.decode)."""
    return space.encode(np.stack([np.asarray(cbase.get(params, n)) for n in space.names], -1))


def stage_params(stage, genes):
    """The stage's base params with genes ((..., nj, d), gene units) in the searched fields."""
    sp = stage.space
    return _decoded(sp.names, stage.base, jnp.asarray(sp.lo), jnp.asarray(sp.hi), jnp.asarray(sp.log),
                    jnp.asarray(genes))


# One program per shape where the eager decode and assembly compiled a dozen small ones (each a
# compile, or a read from the compilation cache, per process; the same numbers).
@functools.partial(jax.jit, static_argnums=0)
def _decoded(names, base, lo, hi, log, genes):
    space = ga.Space(names, lo, hi, log)
    return assemble(base, space, space.decode(genes))


def boundary_layer_gain(params, dt: float):
    """dt (k + xi / phi): the per-step contraction of s inside a sliding-mode law's
    boundary layer (inf for an exact sgn, phi = 0)."""
    g = params.law
    phi = jnp.asarray(g.phi)
    return jnp.where(phi > 0, dt * (g.k + g.xi / jnp.where(phi > 0, phi, 1.0)), jnp.inf)


def _feasible(params, dt: float | None, bl_gain_max: float, eso_dist_bw_min: float):
    """Per-joint feasibility: Remark 1 where the params hold ESO gains, with the observer's
    disturbance bandwidth beta3 / beta2 at least eso_dist_bw_min, and for the sliding-mode
    laws a boundary-layer gain within bl_gain_max (when dt is given)."""
    ok = None
    if hasattr(params, "eso"):
        ep = params.eso
        ok = eso_lib.is_stable(ep)
        if eso_dist_bw_min > 0:
            # float32 slack: the bandwidth-form defaults sit exactly on the 100 rad/s floor
            ok = ok & (eso_lib.disturbance_bandwidth(ep) >= eso_dist_bw_min * (1 - 1e-5))
    if dt is not None and bl_gain_max > 0 and isinstance(getattr(params, "law", None), Sliding):
        bl = boundary_layer_gain(params, dt) <= bl_gain_max
        ok = bl if ok is None else ok & bl
    return ok
