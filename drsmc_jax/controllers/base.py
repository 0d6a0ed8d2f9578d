"""Controller interface and registry.

A controller is an `init`/`update` pair over a `Params` pytree (what is tuned)
and a `State` pytree (what changes each step), built by a factory that closes
over static settings (control period, torque limits, nominal model). `vmap`
over Params is a GA population; `grad` with respect to Params is a gradient
step: one code path for both.

Params are nested: a NamedTuple of parts (td, eso, law, ...), each a NamedTuple
of per-joint (nj,) leaves; parts such as the TD and the ESO are the same types in
every controller that has them. A leaf's name is unique within its controller, so
the boundaries (gains JSON, TOML tables, GA spaces) use the flat leaf names:
`leaf_names`, `get`, `replace`, `to_flat`, `from_flat`.
"""
from __future__ import annotations

import functools
import typing
from typing import Any, Callable, NamedTuple

import jax
import numpy as np


class Obs(NamedTuple):
    """What a controller sees at control step `step` (time t = step * dt)."""
    t: jax.Array  # () s
    step: jax.Array  # () int
    q: jax.Array  # (nj,) measured joint angles [rad] (noisy, delayed)
    q_ref: jax.Array  # (nj,) desired joint angles q_d [rad]
    dq_ref: jax.Array | float = 0.0  # (nj,) its analytic derivative [rad/s]
    ddq_ref: jax.Array | float = 0.0  # (nj,) [rad/s^2]
    ref_ff: jax.Array | float = 0.0  # (nj,) 1: laws use q_d and these derivatives instead of the TD's


class Controller(NamedTuple):
    name: str
    params_type: type  # NamedTuple of parts, each a NamedTuple of per-joint (nj,) arrays
    init: Callable[[Any, jax.Array], Any]  # (params, q0) -> state
    update: Callable[[Any, Any, Obs], tuple[jax.Array, Any, dict]]  # -> (tau_cmd, state, aux)
    check: Callable[[Any], None]  # raises ValueError naming the bad gain


_REGISTRY: dict[str, Callable[..., Controller]] = {}


def register(name: str):
    def deco(factory):
        _REGISTRY[name] = factory
        return factory
    return deco


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def make(name: str, arm, **static) -> Controller:
    """Build the registered controller `name` for `arm`."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown controller {name!r}; registered: {', '.join(_REGISTRY)}")
    return _REGISTRY[name](arm, **static)


@functools.lru_cache(maxsize=None)
def parts(params_type) -> dict:
    """{part name: part type} of a controller's params type, in field order."""
    hints = typing.get_type_hints(params_type)
    return {f: hints[f] for f in params_type._fields}


@functools.lru_cache(maxsize=None)
def _leaf_index(params_type) -> dict:
    out = {}
    for part, typ in parts(params_type).items():
        for f in typ._fields:
            if f in out:
                raise TypeError(f"{params_type.__name__}: leaf {f!r} is in parts {out[f]!r} and {part!r}")
            out[f] = part
    return out


def leaf_names(params_type) -> tuple[str, ...]:
    """The flat leaf names, in pytree order (parts in order, each part's fields in order)."""
    return tuple(_leaf_index(params_type))


def part_of(params_type, name: str) -> str:
    idx = _leaf_index(params_type)
    if name not in idx:
        raise KeyError(f"{params_type.__name__} has no leaf {name!r}; leaves: {list(idx)}")
    return idx[name]


def get(p, name: str):
    """Leaf `name` of params p."""
    return getattr(getattr(p, part_of(type(p), name)), name)


def replace(p, **leaves):
    """p with the named leaves replaced (a new pytree; p is unchanged)."""
    by_part: dict = {}
    for k, v in leaves.items():
        by_part.setdefault(part_of(type(p), k), {})[k] = v
    return p._replace(**{part: getattr(p, part)._replace(**kv) for part, kv in by_part.items()})


def to_flat(p) -> dict:
    """{leaf name: value} of params p, in pytree order."""
    return {f: get(p, f) for f in leaf_names(type(p))}


def from_flat(params_type, values: dict):
    """params_type from {leaf name: value} holding exactly its leaves (unchecked values)."""
    return params_type(**{part: typ(**{f: values[f] for f in typ._fields})
                          for part, typ in parts(params_type).items()})


def params_from_dict(ctrl: Controller, values: dict, nj: int, dtype=None):
    """Build `ctrl.params_type` from {field: scalar or per-joint list}, checking fields and lengths."""
    fields = leaf_names(ctrl.params_type)
    unknown = sorted(set(values) - set(fields))
    missing = [f for f in fields if f not in values]
    if unknown:
        raise ValueError(f"{ctrl.name} gains: unknown field(s) {unknown}; expected {list(fields)}")
    if missing:
        raise ValueError(f"{ctrl.name} gains: missing field(s) {missing}")
    out = {}
    for f in fields:
        a = np.asarray(values[f], dtype=np.float64)
        if a.ndim == 0:
            a = np.full(nj, float(a))
        if a.shape != (nj,):
            raise ValueError(f"{ctrl.name} gains: field '{f}' has {a.size} values, the arm has {nj} joints")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{ctrl.name} gains: field '{f}' is not finite: {a.tolist()}")
        out[f] = a
    p = from_flat(ctrl.params_type, out)
    ctrl.check(p)
    import jax.numpy as jnp
    dt = dtype or jnp.zeros(0).dtype
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, dt), p)


def require(cond, msg: str) -> None:
    if not bool(np.all(cond)):
        raise ValueError(msg)


def combine(members: tuple[Controller, ...]) -> Controller:
    """One controller that runs every member and applies member `params[0]`'s output.

    Params: (index (), tuple of member params). Lets several different laws
    share one compiled, batched rollout (e.g. a side-by-side comparison);
    every member's law is evaluated each step, so use it for small batches.
    """
    import jax.numpy as jnp

    def init(params, q0):
        _, ps = params
        return tuple(c.init(p, q0) for c, p in zip(members, ps))

    def update(params, state, obs):
        idx, ps = params
        outs = [c.update(p, s, obs) for c, p, s in zip(members, ps, state)]
        taus = jnp.stack([o[0] for o in outs])
        tau = taus[idx]
        # the applied member's own reference, so errors can be read in the paper's convention
        pick = lambda key, dflt: jnp.stack([jnp.broadcast_to(o[2].get(key, dflt), tau.shape) for o in outs])[idx]
        aux = {"ref": pick("ref", obs.q_ref), "dref": pick("dref", obs.dq_ref)}
        return tau, tuple(o[1] for o in outs), aux

    def check(params):
        for c, p in zip(members, params[1]):
            c.check(p)

    return Controller("+".join(c.name for c in members), tuple, init, update, check)
