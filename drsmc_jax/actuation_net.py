"""The actuation network of Sec. 3.2: one MLP per joint (4 hidden layers of 16,
ELU) from the last `history` commanded torques and joint velocities of that
joint to the delivered torque; trained on logged data, used as the actuator
block of the closed loop (its history in the scan carry, differentiable).

Weights file (NPZ): stacked per-joint parameters (`p/<layer>/<kernel|bias>`,
leading axis = joint), normalisation (`x_mean`, `x_std` of the 2*history
inputs, `y_mean`, `y_std`), `history`, `rate_hz`, `joint_names`, `meta` (JSON).
"""
from __future__ import annotations

import json
import pathlib
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from drsmc_jax import scalarize
from drsmc_jax.actuator import Actuator
from drsmc_jax.io_util import load_npz, save_npz_atomic

HISTORY = 10
HIDDEN = (16, 16, 16, 16)


class MLP(nn.Module):
    hidden: tuple = HIDDEN

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.elu(nn.Dense(h)(x))
        return nn.Dense(1)(x)[..., 0]


class Norm(NamedTuple):
    x_mean: jax.Array  # (nj, 2H)
    x_std: jax.Array
    y_mean: jax.Array  # (nj,)
    y_std: jax.Array


class ActuationNet(NamedTuple):
    params: dict  # flax params, leaves with a leading joint axis
    norm: Norm
    history: int
    rate_hz: float
    joint_names: tuple


def init_params(key, nj: int, history: int = HISTORY):
    model = MLP()
    keys = jax.random.split(key, nj)
    return jax.vmap(lambda k: model.init(k, jnp.zeros((2 * history,)))["params"])(keys)


def untrained(nj: int, joint_names, rate_hz: float, x_std: float = 1.0, weights_seed: int = 0) -> ActuationNet:
    """A network of the trained one's shape with initial weights and a plain normalisation
    (x_std for every input, output unscaled): for kernels and tests that need its code, not
    its torques."""
    norm = Norm(jnp.zeros((nj, 2 * HISTORY)), x_std * jnp.ones((nj, 2 * HISTORY)), jnp.zeros(nj), jnp.ones(nj))
    return ActuationNet(init_params(jax.random.PRNGKey(weights_seed), nj), norm, HISTORY, float(rate_hz), tuple(joint_names))


def predict(net: ActuationNet, tau_hist, qvel_hist):
    """tau_hist, qvel_hist: (..., H, nj), oldest first -> delivered torque (..., nj)."""
    x = jnp.concatenate([jnp.swapaxes(tau_hist, -1, -2), jnp.swapaxes(qvel_hist, -1, -2)], -1)  # (..., nj, 2H)
    xn = (x - net.norm.x_mean) / net.norm.x_std
    return _mlp_op(_layers(net.params), xn) * net.norm.y_std + net.norm.y_mean


def _layers(params) -> list:
    """[kernel_0, bias_0, kernel_1, ...] (leading joint axis), in the MLP's layer order."""
    names = sorted(params, key=lambda k: int(k.rsplit("_", 1)[1]))
    return [params[n][w] for n in names for w in ("kernel", "bias")]


def _mlp_all(layers, xn):
    """The per-joint MLPs on normalised inputs xn (..., nj, 2H) -> (..., nj); layers as
    `_layers` lists them."""
    model = MLP()
    names = [f"Dense_{i}" for i in range(len(layers) // 2)]
    params = {n: {"kernel": layers[2 * i], "bias": layers[2 * i + 1]} for i, n in enumerate(names)}
    f = jax.vmap(lambda p, xi: model.apply({"params": p}, xi), in_axes=(0, -2), out_axes=-1)
    return f(params, xn)


# The MLPs as one op: a GPU kernel may run them its own way (fused.NET_KERNEL: a loop over
# the joints, the weights read from memory); elsewhere `_mlp_all` as written.
_mlp_op = scalarize.kernel_op("mlp", _mlp_all)


def mlp_actuator(net: ActuationNet, rated_torque) -> Actuator:
    """The learned actuator block: history of (clipped) commands and velocities in the carry."""
    rated = np.asarray(rated_torque, np.float64)
    H = net.history

    def init(nj, dtype):
        z = jnp.zeros((H, nj), dtype)
        return (z, z)

    def apply(state, tau_cmd, qvel):
        r = jnp.asarray(rated, tau_cmd.dtype)
        th, vh = state
        th = jnp.concatenate([th[1:], jnp.clip(tau_cmd, -r, r)[None]], 0)
        vh = jnp.concatenate([vh[1:], qvel[None]], 0)
        def as_dtype(a):  # concrete weights cast on the host: constants a kernel can hold in memory
            try:
                return np.asarray(a, tau_cmd.dtype)
            except jax.errors.TracerArrayConversionError:
                return a.astype(tau_cmd.dtype)
        cast = lambda t: jax.tree_util.tree_map(as_dtype, t)  # noqa: E731
        tau = predict(net._replace(params=cast(net.params), norm=cast(net.norm)), th, vh)
        return jnp.clip(tau, -r, r), (th, vh)

    return Actuator("mlp", init, apply)


def save(path, net: ActuationNet, meta: dict | None = None) -> pathlib.Path:
    flat = {"p/" + "/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(net.params).items()}
    arrays = dict(flat, x_mean=np.asarray(net.norm.x_mean), x_std=np.asarray(net.norm.x_std),
                  y_mean=np.asarray(net.norm.y_mean), y_std=np.asarray(net.norm.y_std),
                  history=np.asarray(net.history), rate_hz=np.asarray(net.rate_hz),
                  joint_names=np.asarray(net.joint_names), meta=np.asarray(json.dumps(meta or {})))
    return save_npz_atomic(path, **arrays)


def load(path, n_joints: int | None = None) -> ActuationNet:
    p = pathlib.Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"actuation network file not found: '{p}'")
    try:
        z = load_npz(p)
        flat = {tuple(k[2:].split("/")): jnp.asarray(z[k]) for k in z.files if k.startswith("p/")}
        norm = Norm(*(jnp.asarray(z[k]) for k in ("x_mean", "x_std", "y_mean", "y_std")))
        net = ActuationNet(traverse_util.unflatten_dict(flat), norm, int(z["history"]), float(z["rate_hz"]),
                           tuple(str(s) for s in z["joint_names"]))
    except (KeyError, ValueError, OSError) as exc:
        raise ValueError(f"'{p}' is not an actuation network file: {exc}") from exc
    if n_joints is not None and len(net.joint_names) != n_joints:
        raise ValueError(f"actuation network '{p}' has {len(net.joint_names)} joints, the arm has {n_joints}")
    return net
