"""Actuator block: commanded torque -> joint torque.

An actuator is an `init`/`apply` pair; its state rides in the scan carry
(the learned actuation network of Sec. 3.2 keeps its history there).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np


class Actuator(NamedTuple):
    name: str
    init: Callable  # (nj, dtype) -> state
    apply: Callable  # (state, tau_cmd, qvel) -> (tau, state)


def ideal(rated_torque) -> Actuator:
    """tau = tau_cmd clipped to the rated torque (the paper's ideal model)."""
    lim = np.asarray(rated_torque, np.float64)

    def init(nj, dtype):
        return ()

    def apply(state, tau_cmd, qvel):
        l = jnp.asarray(lim, tau_cmd.dtype)
        return jnp.clip(tau_cmd, -l, l), state

    return Actuator("ideal", init, apply)
